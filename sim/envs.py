"""LIBERO environment factory and observation adapter.

``make_env(suite, task, config)`` builds one LIBERO task environment (robosuite 1.4 + MuJoCo 3, rendered
headless with EGL) wrapped in :class:`TaskEnv`: ``reset(init_index)`` loads the suite's fixed init state and
settles, ``step(action)`` returns ``(obs, success)`` where ``obs`` has LIBERO's dataset keys (see
docs/ARCHITECTURE.md). Building an env costs seconds, so build one per task and reuse it across episodes;
each worker process builds its own.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from featurestore.errors import InputError
from sim.osc_step import OscStepper, supported
from sim.render_lod import lod_level, robosuite_lod
from sim.runtime import prepare_simulator
from train.config import ACTION_DIM
from train.protocols import libero_benchmark

log = logging.getLogger(__name__)

#: Suites with a fixed task list in the installed package; ``libero_100`` is ``libero_90`` then ``libero_10``.
SUITES = ("libero_object", "libero_goal", "libero_spatial", "libero_10", "libero_90", "libero_100")

#: Step limits per suite used by later LIBERO work (LIBERO's own code uses 600 everywhere).
DEFAULT_MAX_STEPS = {
    "libero_object": 280,
    "libero_goal": 300,
    "libero_spatial": 220,
    "libero_10": 520,
    "libero_90": 400,
    "libero_100": 520,
}

#: Task names expected at the lifelong indices 6-9 (LOTUS's protocol keeps LIBERO's default order).
EXPECTED_LIFELONG_TASKS = {
    "libero_object": (
        "pick_up_the_butter_and_place_it_in_the_basket",
        "pick_up_the_milk_and_place_it_in_the_basket",
        "pick_up_the_chocolate_pudding_and_place_it_in_the_basket",
        "pick_up_the_orange_juice_and_place_it_in_the_basket",
    ),
    "libero_goal": (
        "put_the_cream_cheese_in_the_bowl",
        "turn_on_the_stove",
        "put_the_bowl_on_the_plate",
        "put_the_wine_bottle_on_the_rack",
    ),
}

#: Robosuite camera names, in the order of the dataset keys they fill.
CAMERAS = {"agentview_rgb": "agentview", "eye_in_hand_rgb": "robot0_eye_in_hand"}


@dataclass(frozen=True)
class RenderConfig:
    """Offscreen rendering settings (applied to the MuJoCo render context).

    Defaults are the cheapest that keep LIBERO's images: the scenes cast no visible shadows or reflections
    (turning them off changes no pixel, measured), and no multisampling only changes edge anti-aliasing
    (mean |diff| ~2/255). LIBERO's own settings are ``RenderConfig.libero_default()``.
    See bench/results/sim.md for what each costs.
    """

    multisamples: int = 0  # render multisampling (default: 0)
    shadows: bool = False  # render shadows
    reflections: bool = False  # render reflections
    skybox: bool = False  # render the skybox
    #: visual mesh/texture level of detail, fast (default) or full (as shipped); recorded in the files
    lod: str = "fast"

    def __post_init__(self) -> None:
        lod_level(self.lod)  # refuses an unknown level by name
        if self.multisamples < 0:
            raise InputError(f"--multisamples must be >= 0, got {self.multisamples}")

    @staticmethod
    def libero_default() -> RenderConfig:
        """MuJoCo's defaults, as LIBERO renders: 4x multisampling, shadows, reflections, skybox."""
        return RenderConfig(multisamples=4, shadows=True, reflections=True, skybox=True, lod="full")


@dataclass(frozen=True)
class EnvConfig:
    """How a task environment is built and reset."""

    camera_size: int = 128  # side of the square camera images, pixels (default: 128)
    cameras: bool = True  # render the cameras (False: proprio observations only)
    settle_steps: int = 5  # zero-action steps after a reset, before the first observation (default: 5)
    max_steps: int | None = None  # episode step limit (default: the suite's, sim.envs.DEFAULT_MAX_STEPS)
    control_freq: int = 20  # control steps per simulated second (default: 20, LIBERO's)
    render: RenderConfig = field(default_factory=RenderConfig)

    def max_steps_for(self, suite: str) -> int:
        return self.max_steps if self.max_steps is not None else DEFAULT_MAX_STEPS[suite]


@dataclass(frozen=True)
class TaskSpec:
    """One LIBERO task as the installed package defines it."""

    suite: str
    index: int
    name: str
    instruction: str
    bddl_file: Path
    problem_folder: str
    problem_name: str
    domain_name: str

    def init_states(self) -> np.ndarray:
        """The suite's fixed init states for this task, [K, S] float64."""
        return libero_benchmark(self.problem_folder).get_task_init_states(
            _package_index(self.problem_folder, self.name)
        )


@contextlib.contextmanager
def _quiet() -> Any:
    """Silence LIBERO's prints (task-order info) on stdout."""
    with contextlib.redirect_stdout(io.StringIO()):
        yield


def _package_index(folder: str, name: str) -> int:
    return libero_benchmark(folder).get_task_names().index(name)


def suite_tasks(suite: str) -> list[TaskSpec]:
    """The tasks of ``suite`` in the package's default order, checked against the installed files."""
    if suite not in SUITES:
        raise InputError(f"--suite: unknown suite {suite!r}; expected one of {', '.join(SUITES)}")
    if suite == "libero_100":
        parts = suite_tasks("libero_90") + suite_tasks("libero_10")
        return [dataclasses.replace(t, suite=suite, index=i) for i, t in enumerate(parts)]
    prepare_simulator()  # LIBERO's envs package imports robosuite
    import libero.libero.envs.bddl_utils as bddl_utils

    bench = libero_benchmark(suite)
    specs = []
    for i in range(bench.get_num_tasks()):
        task = bench.get_task(i)
        bddl = Path(bench.get_task_bddl_file_path(i)).resolve()
        if not bddl.is_file():
            raise InputError(f"{suite} task {i} {task.name}: BDDL file missing: {bddl}")
        info = bddl_utils.get_problem_info(str(bddl))
        specs.append(
            TaskSpec(
                suite=suite,
                index=i,
                name=task.name,
                instruction=info["language_instruction"],
                bddl_file=bddl,
                problem_folder=task.problem_folder,
                problem_name=info["problem_name"],
                domain_name=info["domain_name"],
            )
        )
    expected = EXPECTED_LIFELONG_TASKS.get(suite)
    if expected is not None and tuple(s.name for s in specs[6:10]) != expected:
        raise InputError(
            f"{suite}: installed task order differs from LIBERO's default (tasks 6-9 {expected})"
        )
    return specs


def resolve_task(suite: str, task: int | str) -> TaskSpec:
    """A task of ``suite`` by index or name (a name may also be given with spaces or as its instruction)."""
    specs = suite_tasks(suite)
    if isinstance(task, int) or (isinstance(task, str) and task.isdigit()):
        i = int(task)
        if not 0 <= i < len(specs):
            raise InputError(f"{suite}: task index {i} out of range 0..{len(specs) - 1}")
        return specs[i]
    key = task.strip().replace(" ", "_").lower()
    for spec in specs:
        if key in (spec.name.lower(), spec.instruction.replace(" ", "_").lower()):
            return spec
    raise InputError(f"{suite}: no task named {task!r}")


def adapt_observation(raw: dict[str, Any]) -> dict[str, np.ndarray]:
    """Robosuite observation -> LIBERO dataset keys (images kept as rendered, as LIBERO's files store them)."""
    import robosuite.utils.transform_utils as T

    pos = np.asarray(raw["robot0_eef_pos"], dtype=np.float64)
    ori = np.asarray(T.quat2axisangle(np.array(raw["robot0_eef_quat"], dtype=np.float64)), dtype=np.float64)
    obs = {
        "joint_states": np.asarray(raw["robot0_joint_pos"], dtype=np.float64),
        "gripper_states": np.asarray(raw["robot0_gripper_qpos"], dtype=np.float64),
        "ee_states": np.concatenate([pos, ori]),
        "ee_pos": pos,
        "ee_ori": ori,
    }
    for key, cam in CAMERAS.items():
        image = raw.get(f"{cam}_image")
        if image is not None:
            obs[key] = image
    return obs


class TaskEnv:
    """One LIBERO task environment: fixed-init-state resets, success-reporting steps, dataset-key observations.

    ``raw_obs`` is the last robosuite observation (object poses ``<obj>_pos`` for experts), ``sim`` the MuJoCo
    sim, ``robosuite_env`` the LIBERO problem env (``parsed_problem``, ``object_states_dict``...).
    ``fast_step``: step with ``sim.osc_step.OscStepper`` (robosuite's states, cheaper) where it supports the
    env's controller; False steps through robosuite's own ``env.step``.
    """

    def __init__(self, spec: TaskSpec, config: EnvConfig) -> None:
        prepare_simulator()
        from libero.libero.envs import OffScreenRenderEnv

        self.task = spec
        self.config = config
        self.max_steps = config.max_steps_for(spec.suite)
        self._init_states: np.ndarray | None = None
        kwargs: dict[str, Any] = {
            "bddl_file_name": str(spec.bddl_file),
            "camera_heights": config.camera_size,
            "camera_widths": config.camera_size,
            "control_freq": config.control_freq,
        }
        if not config.cameras:
            kwargs.update(use_camera_obs=False, has_offscreen_renderer=False)
        self.env_kwargs = dict(kwargs)
        lod = lod_level(config.render.lod) if config.cameras else lod_level("full")
        with _quiet(), robosuite_lod(lod):
            self._env = OffScreenRenderEnv(**kwargs)
        # Soft resets: the model never changes between episodes, and a hard reset (model rebuild) costs seconds.
        self._env.env.hard_reset = False
        self._apply_render_config()
        # MuJoCo saves a model's XML from the last model it loaded: take it now, while that is this env's.
        self._model_xml = self.sim.model.get_xml()
        self.raw_obs: dict[str, Any] = {}
        self.steps = 0
        self.fast_step = True
        self._stepper: OscStepper | None = None
        self._stepper_sim: Any = None

    # -- properties -------------------------------------------------------------------------------------
    @property
    def instruction(self) -> str:
        return self.task.instruction

    @property
    def problem_info(self) -> dict[str, str]:
        """LIBERO's ``problem_info``: problem_name, domain_name, language_instruction (from the BDDL file)."""
        return {
            "problem_name": self._env.problem_name,
            "domain_name": self._env.domain_name,
            "language_instruction": self._env.language_instruction,
        }

    @property
    def robosuite_env(self) -> Any:
        return self._env.env

    @property
    def sim(self) -> Any:
        return self._env.env.sim

    @property
    def init_states(self) -> np.ndarray:
        if self._init_states is None:
            self._init_states = self.task.init_states()
        return self._init_states

    # -- episode control --------------------------------------------------------------------------------
    def reset(self, init_index: int = 0, seed: int | None = None) -> dict[str, np.ndarray]:
        """Load fixed init state ``init_index`` (cycled modulo their count), then run the settle steps.

        ``seed`` seeds numpy's global generator first, which LIBERO's placement samplers use (fixture
        placement is the one thing an init state does not fix).
        """
        states = self.init_states
        self.reset_to_state(states[init_index % len(states)], seed=seed)
        return self._settle()

    def reset_sampled(self, seed: int) -> dict[str, np.ndarray]:
        """A new placement drawn by LIBERO's own samplers (the BDDL regions), seeded, then the settle steps:
        for demonstrations beyond the fixed init states, which evaluation uses."""
        self.raw_obs = self._soft_reset(seed % 2**32)
        return self._settle()

    def reset_to_state(self, state: np.ndarray, seed: int | None = None) -> dict[str, np.ndarray]:
        """Reset and set the flattened MuJoCo ``state`` exactly (no settle steps): for replaying a demo."""
        self._soft_reset(seed)
        self.raw_obs = self._env.set_init_state(np.asarray(state, dtype=np.float64))
        self.steps = 0
        return adapt_observation(self.raw_obs)

    def _soft_reset(self, seed: int | None) -> dict[str, Any]:
        """Seed numpy (LIBERO's samplers), reset the sim in place and clear the gripper command."""
        if seed is not None:
            np.random.seed(seed)
        self._make_gl_current()
        raw = self._env.reset()
        for robot in self._env.env.robots:
            # Robosuite keeps the gripper's integrated command across soft resets; a hard reset zeroes it.
            robot.gripper.current_action = np.zeros(robot.gripper.dof)
        return raw

    def _settle(self) -> dict[str, np.ndarray]:
        """LIBERO's zero-action settle steps; the episode's step count starts after them."""
        for _ in range(self.config.settle_steps):
            self._step_raw(np.zeros(7))
        self.steps = 0
        return adapt_observation(self.raw_obs)

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], bool]:
        """Apply one 7-D action; return the new observation and whether the task's goal now holds."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (ACTION_DIM,):
            raise InputError(f"action must have shape ({ACTION_DIM},), got {action.shape}")
        success = self._step_raw(action)
        self.steps += 1
        return adapt_observation(self.raw_obs), success

    def _step_raw(self, action: np.ndarray) -> bool:
        self._make_gl_current()
        stepper = self._osc_stepper() if self.fast_step else None
        if stepper is None:
            self.raw_obs, _reward, done, _info = self._env.step(action)
            return bool(done)
        self.raw_obs, _reward, _done, _info = stepper.step(action)
        return bool(self.robosuite_env._check_success())  # LIBERO's step: done is the task's success

    def _osc_stepper(self) -> OscStepper | None:
        """The stepper of the current sim (a hard reset builds a new one), None where it is unsupported."""
        if self._stepper_sim is not self.sim:
            self._stepper_sim = self.sim
            self._stepper = OscStepper(self.robosuite_env) if supported(self.robosuite_env) is None else None
        return self._stepper

    def _make_gl_current(self) -> None:
        """Robosuite 1.4 never makes an env's GL context current before rendering: with several envs in one
        process (a worker's env cache), an earlier env otherwise renders through the newest env's context
        and its frames come out wrong (measured: mean |diff| 2.1/255 at full LOD, 0 with this switch)."""
        ctx = getattr(self.sim, "_render_context_offscreen", None)
        if ctx is not None:
            ctx.gl_ctx.make_current()

    def check_success(self) -> bool:
        return bool(self._env.check_success())

    def sim_state(self) -> np.ndarray:
        """The flattened MuJoCo state (time, qpos, qvel) as LIBERO's files store it in ``states``."""
        return np.asarray(self._env.get_sim_state(), dtype=np.float64)

    def robot_state(self) -> np.ndarray:
        """LIBERO's ``robot_states`` row: gripper qpos, eef pos, eef quat."""
        return np.asarray(self._env.env.get_robot_state_vector(self.raw_obs), dtype=np.float64)

    def model_xml(self) -> str:
        """The MuJoCo model as XML (LIBERO's ``model_file`` attribute), saved when the env was built: MuJoCo
        can only save the last model it loaded, which is another env's once a second env exists."""
        return self._model_xml

    @property
    def truncated(self) -> bool:
        return self.steps >= self.max_steps

    def close(self) -> None:
        """Close the env. Robosuite frees the render context's GL objects in whichever GL context is current:
        unless it is this env's, another env of the process loses textures and framebuffers with the same ids
        and renders wrong frames from then on (measured: mean |diff| 49/255 on the next frame)."""
        if getattr(self, "_env", None) is None:
            return
        with contextlib.suppress(Exception):
            self._make_gl_current()
        env, self._env = self._env, None
        with contextlib.suppress(Exception):
            env.close()

    def __enter__(self) -> TaskEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- rendering --------------------------------------------------------------------------------------
    def _apply_render_config(self) -> None:
        ctx = getattr(self.sim, "_render_context_offscreen", None)
        if ctx is None:
            return
        import mujoco

        rc = self.config.render
        if self.sim.model.vis.quality.offsamples != rc.multisamples:
            self.sim.model.vis.quality.offsamples = rc.multisamples
            ctx.con.free()
            ctx._set_mujoco_context_and_buffers()
        flags = mujoco.mjtRndFlag
        ctx.scn.flags[flags.mjRND_SHADOW] = int(rc.shadows)
        ctx.scn.flags[flags.mjRND_REFLECTION] = int(rc.reflections)
        ctx.scn.flags[flags.mjRND_SKYBOX] = int(rc.skybox)


def make_env(suite: str, task: int | str, config: EnvConfig | None = None) -> TaskEnv:
    """Build the environment of ``task`` (index or name) of ``suite``."""
    spec = resolve_task(suite, task)
    log.debug("building env %s/%s", suite, spec.name)
    return TaskEnv(spec, config or EnvConfig())
