"""Generate demonstrations with the scripted experts, in parallel worker processes, into LIBERO HDF5 files.

Each attempt is one episode: reset to a fixed init state, run the expert with cameras on (frames recorded as
they are rendered, so every step is simulated once), keep it only if it succeeds within the step limit.
Workers keep one env per task (at most two alive); the parent owns every file write.
"""

from __future__ import annotations

import concurrent.futures as cf
import json
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from featurestore.errors import InputError, require
from featurestore.lru import LRUCache
from featurestore.persist import to_dict, write_json_atomic
from featurestore.processes import process_pool
from pipeline.demos import schema
from pipeline.demos.perturb import ActionPusher, PushConfig
from pipeline.demos.writer import GENERATION_ATTR, DemoFileWriter, Episode
from sim.envs import EnvConfig
from sim.render_lod import lod_identity
from train.protocols import lifelong_indices

log = logging.getLogger(__name__)

SUMMARY_NAME = "demos_summary.json"


@dataclass(frozen=True)
class DemoGenConfig:
    """What ``pipeline demos`` generates. ``per_task_lifelong`` (the protocols' lifelong tasks,
    ``train.protocols.lifelong_indices``) defaults to ``per_task``."""

    suite: str  # LIBERO suite: libero_object, libero_goal, ...
    #: comma-separated task indices or names of the suite, or 'all' (default: every one with a scripted expert)
    tasks: tuple[int | str, ...]
    out: str  # output data directory: OUT/<suite>/<task>_demo.hdf5
    per_task: int = 20  # demos per task (default: 20)
    #: demos per lifelong task (a protocol's lifelong tasks: 6-9 of LIBERO-OBJECT and LIBERO-GOAL); default
    #: --per-task
    per_task_lifelong: int | None = None
    workers: int = 1  # parallel worker processes (default: 1)
    seed: int = 0  # base seed of the experts' perturbations (default: 0)
    init_offset: int = 20  # first fixed init state used (default: 20: states 0-19 stay unseen for evaluation)
    max_steps: int | None = None  # episode step limit (default: the suite's)
    max_attempt_factor: float = 2.0  # attempts per task: this many times its demos, plus 5 (default: 2)
    env: EnvConfig = field(default_factory=EnvConfig)
    push: PushConfig = field(default_factory=PushConfig)

    def __post_init__(self) -> None:
        """The range checks, naming the `pipeline demos` option that sets each field."""
        from sim.envs import SUITES

        require(self.suite in SUITES, "--suite", f"one of {', '.join(SUITES)}", self.suite)
        require(self.per_task >= 1, "--per-task", ">= 1", self.per_task)
        require(
            self.per_task_lifelong is None or self.per_task_lifelong >= 1,
            "--per-task-lifelong",
            ">= 1",
            self.per_task_lifelong,
        )
        require(self.workers >= 1, "--workers", ">= 1", self.workers)
        require(self.seed >= 0, "--seed", ">= 0", self.seed)
        require(self.init_offset >= 0, "--init-offset", ">= 0", self.init_offset)
        require(self.max_steps is None or self.max_steps >= 1, "--max-steps", ">= 1", self.max_steps)
        require(self.max_attempt_factor >= 1, "max_attempt_factor", ">= 1", self.max_attempt_factor)

    def task_indices(self) -> tuple[int, ...]:
        """``tasks`` as indices into the suite (LIBERO's task list)."""
        from sim.envs import resolve_task
        from sim.experts import supported_tasks

        if any(str(t).strip() == "all" for t in self.tasks):
            return tuple(supported_tasks(self.suite))
        return tuple(
            t if isinstance(t, int) else resolve_task(self.suite, t.strip()).index for t in self.tasks
        )

    def wanted(self, task_index: int) -> int:
        if self.per_task_lifelong is not None and task_index in lifelong_indices(self.suite):
            return self.per_task_lifelong
        return self.per_task

    def max_attempts(self, task_index: int) -> int:
        return math.ceil(self.wanted(task_index) * self.max_attempt_factor) + 5


@dataclass(frozen=True)
class Attempt:
    suite: str
    task_index: int
    attempt: int
    init_index: int | None  # None: a new placement from LIBERO's samplers, seeded by ``seed``
    seed: int
    max_steps: int
    push: PushConfig = PushConfig()


@dataclass
class AttemptResult:
    attempt: Attempt
    success: bool
    steps: int
    env_steps: int
    wall_s: float
    reason: str | None = None
    episode: Episode | None = None


# -- worker side --------------------------------------------------------------------------------------------
_ENVS: LRUCache[tuple[str, int], Any] = LRUCache(capacity=2, on_evict=lambda env: env.close())


def _worker_env(suite: str, task_index: int, env_config: EnvConfig) -> Any:
    from sim.envs import make_env

    return _ENVS.get((suite, task_index), lambda: make_env(suite, task_index, env_config))


def record_episode(
    env: Any,
    expert: Any,
    init_index: int | None,
    max_steps: int,
    seed: int = 0,
    push: PushConfig | None = None,
) -> tuple[Episode | None, int, str | None]:
    """Run ``expert`` from fixed init state ``init_index`` (None: a placement sampled with ``seed``); return
    (episode if it succeeded, steps, failure reason). With ``push`` enabled the executed actions are pushed
    (``pipeline.demos.perturb``) and the expert's own actions are the recorded labels."""
    obs = env.reset(init_index) if init_index is not None else env.reset_sampled(seed)
    expert.reset(env)
    pusher = ActionPusher(push or PushConfig(), seed)
    frames: dict[str, list[np.ndarray]] = {k: [] for k in obs}
    actions, executed, states, robot_states = [], [], [], []
    model_file = env.model_xml()
    for t in range(max_steps):
        for k, v in obs.items():
            frames[k].append(v)
        states.append(env.sim_state())
        robot_states.append(env.robot_state())
        action = expert.act(env)
        if expert.failed:
            return None, len(actions), "expert gave up"
        actions.append(action)
        executed.append(pusher(t, action))
        obs, success = env.step(executed[-1])
        if success:
            episode = Episode(
                obs={k: np.stack(v) for k, v in frames.items()},
                actions=np.stack(actions),
                states=np.stack(states),
                robot_states=np.stack(robot_states),
                model_file=model_file,
                executed_actions=np.stack(executed) if pusher.pushes else None,
                meta={"pushes": pusher.pushes, "pushed_steps": pusher.pushed_steps} if pusher.pushes else {},
            )
            return episode, len(actions), None
    return None, len(actions), f"no success within {max_steps} steps"


def run_attempt(attempt: Attempt, env_config: Any) -> AttemptResult:
    """One episode in this process (module-level so worker processes can run it)."""
    from sim.experts import make_expert

    t0 = time.perf_counter()
    env = _worker_env(attempt.suite, attempt.task_index, env_config)
    expert = make_expert(env.task, attempt.seed)
    episode, steps, reason = record_episode(
        env, expert, attempt.init_index, attempt.max_steps, attempt.seed, attempt.push
    )
    wall = time.perf_counter() - t0
    if episode is not None:
        episode.meta = {
            **episode.meta,
            "suite": attempt.suite,
            "task_index": attempt.task_index,
            "task": env.task.name,
            "attempt": attempt.attempt,
            "init_index": attempt.init_index,
            "placement": "fixed" if attempt.init_index is not None else "sampled",
            "seed": attempt.seed,
            "expert": expert.params,
            "steps": steps,
            "wall_s": round(wall, 3),
        }
    return AttemptResult(
        attempt, episode is not None, steps, steps + env.config.settle_steps, wall, reason, episode
    )


def _init_worker() -> None:
    logging.basicConfig(level=logging.WARNING)


# -- parent side --------------------------------------------------------------------------------------------
@dataclass
class _TaskRun:
    spec: Any
    wanted: int
    final: Path
    writer: DemoFileWriter | None = None
    next_attempt: int = 0
    in_flight: int = 0
    kept: int = 0
    attempts: int = 0
    env_steps: int = 0
    worker_s: float = 0.0
    lengths: list[int] = field(default_factory=list)
    failures: list[dict[str, Any]] = field(default_factory=list)
    status: str = "pending"

    @property
    def needed(self) -> int:
        return self.wanted - self.kept - self.in_flight


def _existing_complete(final: Path, wanted: int) -> bool:
    if not final.is_file():
        return False
    from pipeline.demos.sources import open_demo_file

    try:
        return open_demo_file(final).num_demos >= wanted
    except InputError as err:
        log.warning("%s exists but is not a valid demo file (%s): regenerating", final, err)
        return False


def _header(env_spec: Any, cfg: DemoGenConfig) -> dict[str, Any]:
    """``data`` attributes as LIBERO writes them, plus the generation settings."""
    from sim.envs import DEFAULT_MAX_STEPS
    from sim.runtime import prepare_simulator

    prepare_simulator()  # before robosuite's first import
    import robosuite.macros as macros

    problem_info = {
        "problem_name": env_spec.problem_name,
        "domain_name": env_spec.domain_name,
        "language_instruction": env_spec.instruction,
    }
    env_kwargs = {
        "bddl_file_name": str(env_spec.bddl_file),
        "robots": ["Panda"],
        "controller": "OSC_POSE",
        "camera_heights": cfg.env.camera_size,
        "camera_widths": cfg.env.camera_size,
        "camera_names": ["agentview", "robot0_eye_in_hand"],
        "control_freq": cfg.env.control_freq,
    }
    env_name = "".join(p.capitalize() + "_" for p in env_spec.problem_name.split("_")).rstrip("_")
    generation = {
        "generator": "mlr-ifa pipeline demos (scripted experts)",
        "config": {k: v for k, v in to_dict(cfg).items() if k not in ("tasks",)},
        "max_steps": cfg.max_steps or DEFAULT_MAX_STEPS[cfg.suite],
        "render_lod": lod_identity(cfg.env.render.lod),
    }
    return {
        "problem_info": json.dumps(problem_info),
        "bddl_file_name": str(env_spec.bddl_file),
        "bddl_file_content": Path(env_spec.bddl_file).read_text(),
        "env_name": env_name,
        "env_args": json.dumps(
            {
                "type": 1,
                "env_name": env_name,
                "problem_name": env_spec.problem_name,
                "bddl_file": str(env_spec.bddl_file),
                "env_kwargs": env_kwargs,
            }
        ),
        "macros_image_convention": macros.IMAGE_CONVENTION,
        GENERATION_ATTR: json.dumps(generation, sort_keys=True),
    }


def _attempt_seed(seed: int, task_index: int, attempt: int) -> int:
    return int(np.random.SeedSequence([seed, task_index, attempt]).generate_state(1)[0])


def generate_demos(cfg: DemoGenConfig) -> dict[str, Any]:
    """Generate (or complete) the demo files of ``cfg``; return the summary (also written as JSON)."""
    from sim.envs import DEFAULT_MAX_STEPS, suite_tasks
    from sim.experts import make_expert

    specs = suite_tasks(cfg.suite)
    max_steps = cfg.max_steps or DEFAULT_MAX_STEPS[cfg.suite]
    folder = Path(cfg.out) / cfg.suite
    runs: list[_TaskRun] = []
    for i in cfg.task_indices():
        if not 0 <= i < len(specs):
            raise InputError(f"--tasks: index {i} out of range for {cfg.suite} (0..{len(specs) - 1})")
        make_expert(specs[i], 0)  # raises UnsupportedTaskError before any work starts
        runs.append(_TaskRun(specs[i], cfg.wanted(i), folder / schema.demo_file_name(specs[i].name)))
    folder.mkdir(parents=True, exist_ok=True)  # only once every task is known good
    summary_path = folder / SUMMARY_NAME

    def finish(r: _TaskRun) -> None:
        """Finish ``r`` if it is due (``_maybe_finish``), its summary entry written at once: a command killed
        later keeps its attempt statistics."""
        if _maybe_finish(r, cfg):
            _write_summary(summary_path, _summary(cfg, [r], 0.0, max_steps), record_run=False)

    n_init = {r.spec.index: len(r.spec.init_states()) for r in runs}
    for r in runs:
        if _existing_complete(r.final, r.wanted):
            r.status = "skipped (complete)"
            log.info("%s: complete, skipping", r.final.name)
            continue
        r.writer = DemoFileWriter(r.final, _header(r.spec, cfg))
        done_meta = r.writer.episode_meta()
        r.kept = len(done_meta)
        r.lengths = [int(m.get("steps", 0)) for m in done_meta]
        r.next_attempt = 1 + max((int(m.get("attempt", -1)) for m in done_meta), default=-1)
        r.status = "running"
        # a partial holding every demo wanted (killed while another attempt was in flight): published now
        finish(r)

    def next_attempt() -> Attempt | None:
        for r in runs:
            if r.status == "running" and r.needed > 0:
                if r.next_attempt >= cfg.max_attempts(r.spec.index):
                    continue
                a = r.next_attempt
                r.next_attempt += 1
                r.in_flight += 1
                # Fixed init states from the offset on, then new sampled placements: never wrap round to
                # the states below the offset, which evaluation uses.
                k = cfg.init_offset + a
                init_index = k if k < n_init[r.spec.index] else None
                return Attempt(
                    cfg.suite,
                    r.spec.index,
                    a,
                    init_index,
                    _attempt_seed(cfg.seed, r.spec.index, a),
                    max_steps,
                    cfg.push,
                )
        return None

    by_index = {r.spec.index: r for r in runs}
    total_needed = sum(max(r.wanted - r.kept, 0) for r in runs if r.status == "running")
    bar = tqdm(total=total_needed, desc=f"demos {cfg.suite}", unit="demo", disable=None)
    t_start = time.perf_counter()

    def handle(res: AttemptResult) -> None:
        r = by_index[res.attempt.task_index]
        r.in_flight -= 1
        r.attempts += 1
        r.env_steps += res.env_steps
        r.worker_s += res.wall_s
        if res.success and r.kept < r.wanted:
            r.writer.append(res.episode)
            r.kept += 1
            r.lengths.append(res.steps)
            bar.update(1)
        elif not res.success:
            r.failures.append(
                {
                    "attempt": res.attempt.attempt,
                    "init_index": res.attempt.init_index,
                    "seed": res.attempt.seed,
                    "steps": res.steps,
                    "reason": res.reason,
                }
            )
        bar.set_postfix(
            task=r.spec.index,
            attempts=sum(x.attempts for x in runs),
            failed=sum(len(x.failures) for x in runs),
        )
        finish(r)

    try:
        if cfg.workers <= 1:
            while (a := next_attempt()) is not None:
                handle(run_attempt(a, cfg.env))
        else:
            # on an exception (SIGTERM/SIGINT included) the workers are terminated, not waited for
            with process_pool(cfg.workers, initializer=_init_worker) as pool:
                pending: set[cf.Future] = set()
                while True:
                    while len(pending) < cfg.workers and (a := next_attempt()) is not None:
                        pending.add(pool.submit(run_attempt, a, cfg.env))
                    if not pending:
                        break
                    finished, pending = cf.wait(pending, return_when=cf.FIRST_COMPLETED)
                    for fut in finished:
                        handle(fut.result())
    finally:
        bar.close()
        for r in runs:
            if r.writer is not None and r.status == "running":
                r.status = "incomplete" if r.kept < r.wanted else r.status
                r.writer.close()
    wall = time.perf_counter() - t_start
    summary = _summary(cfg, runs, wall, max_steps)
    _write_summary(summary_path, summary)
    return summary


def _maybe_finish(r: _TaskRun, cfg: DemoGenConfig) -> bool:
    """Publish ``r``'s file once it holds every demo wanted, or give up once its attempts are spent, both only
    with none of its attempts in flight; return whether ``r`` finished now."""
    if r.status != "running" or r.in_flight:
        return False
    if r.kept >= r.wanted:
        r.writer.finish()
        r.status = "done"
        log.info("%s: %d demos written (%d attempts)", r.final.name, r.kept, r.attempts)
    elif r.next_attempt >= cfg.max_attempts(r.spec.index):
        r.writer.close()
        r.status = "gave up"
        log.error("%s: only %d/%d successes after %d attempts", r.spec.name, r.kept, r.wanted, r.next_attempt)
    else:
        return False
    return True


def _summary(cfg: DemoGenConfig, runs: list[_TaskRun], wall: float, max_steps: int) -> dict[str, Any]:
    tasks = {}
    for r in runs:
        entry: dict[str, Any] = {
            "index": r.spec.index,
            "status": r.status,
            "wanted": r.wanted,
            "kept": r.kept,
        }
        if r.attempts:
            successes = r.attempts - len(r.failures)
            entry.update(
                attempts=r.attempts,
                successes=successes,
                success_rate=round(successes / r.attempts, 4),
                failures=r.failures,
                env_steps=r.env_steps,
                worker_s=round(r.worker_s, 1),
                env_steps_per_s_per_worker=round(r.env_steps / r.worker_s, 2) if r.worker_s else None,
            )
        if r.lengths:
            entry["length"] = {
                "min": min(r.lengths),
                "max": max(r.lengths),
                "mean": round(float(np.mean(r.lengths)), 1),
            }
        tasks[r.spec.name] = entry
    steps = sum(r.env_steps for r in runs)
    attempts = sum(r.attempts for r in runs)
    return {
        "suite": cfg.suite,
        "config": to_dict(cfg),
        "max_steps": max_steps,
        "tasks": tasks,
        "run": {
            "wall_s": round(wall, 1),
            "workers": cfg.workers,
            "attempts": attempts,
            "successes": attempts - sum(len(r.failures) for r in runs),
            "env_steps": steps,
            "env_steps_per_s": round(steps / wall, 2) if wall > 0 and steps else None,
        },
    }


def _write_summary(path: Path, summary: dict[str, Any], record_run: bool = True) -> None:
    """Merge this run's task entries into the summary beside the files (earlier runs' entries are kept); with
    ``record_run`` append the run to the invocation log ``runs`` (left out when a task's entry is written as it
    finishes)."""
    previous: dict[str, Any] = {}
    if path.is_file():
        try:
            previous = json.loads(path.read_text())
        except json.JSONDecodeError:
            log.warning("%s unreadable: overwriting", path)
    tasks = dict(previous.get("tasks", {}))
    for name, entry in summary["tasks"].items():
        if entry["status"].startswith("skipped") and name in tasks:
            continue
        tasks[name] = entry
    runs = previous.get("runs", [])
    if record_run:
        runs = [*runs, summary["run"] | {"config": summary["config"], "max_steps": summary["max_steps"]}]
    write_json_atomic(path, {"suite": summary["suite"], "tasks": tasks, "runs": runs})
