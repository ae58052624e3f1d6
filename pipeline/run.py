"""`pipeline run`: demos -> pretrain -> encode -> lifelong (per algorithm and seed) -> eval -> report.

Each stage is the corresponding `pipeline` subcommand, run as a subprocess (``pipeline.stage_runner``) on its
config tree (``pipeline.configs``), composed from one ``RunConfig`` and written to ``OUT/configs/<stage>.yaml``
(``pipeline <command> --config FILE`` runs it alone); stages that do not depend on each other run side by side,
up to ``--workers`` at once. Each stage resumes on its own when interrupted. ``OUT/progress.json`` records
finished stages with their config tree and wall time (``pipeline.run_progress``), so a re-run skips them. An
OUT made with other settings is refused, except for other algorithms or seeds, which only add runs.
"""

from __future__ import annotations

import copy
import json
import logging
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from featurestore.errors import InputError, require
from featurestore.persist import to_dict, write_json_atomic
from pipeline.config_layers import write_config
from pipeline.run_layout import RunLayout
from pipeline.run_progress import read_progress, write_progress
from pipeline.schema_flags import comma_list
from pipeline.stage_runner import Launcher, Stage, launch_subprocess, run_stages
from train.lifelong.algorithms import ALGORITHMS, get_algorithm
from train.protocols import DemoCounts, Protocol, TaskRef, get_protocol, task_name

log = logging.getLogger(__name__)

#: ``--fronts``: ``shared``, one pretrained front (pretraining seed 0) under every seed's lifelong runs;
#: ``per-seed``, one front pretrained per seed, so the seeds' spread includes the front's.
FRONTS = ("shared", "per-seed")


@dataclass(frozen=True)
class RunScale:
    """A named size of the generated-data job: what it costs and how finely it measures."""

    demos_base: int  # generated demos per base task
    demos_lifelong: int  # generated (and trained-on) demos per lifelong task
    pretrain_epochs: int | None  # None: the preset's
    lifelong_epochs: int | None  # epochs per lifelong stage; None: the preset's
    episodes: int  # eval episodes per (stage, task)
    #: True: episodes stop at the shorter limits of later LIBERO work (sim.envs.DEFAULT_MAX_STEPS) instead of
    #: LIBERO's 600 steps (eval.plan.LIBERO_MAX_STEPS)
    short_horizon: bool = False
    #: lifelong --batch-mix of the `cpu` preset's runs; None: the preset's (pooled)
    batch_mix: str | None = None
    #: lifelong --replay-share of a fixed mix; None: the lifelong config's (0.5)
    replay_share: float | None = None
    #: --fronts: one front pretrained with seed 0 for every seed, or one per seed (FRONTS)
    fronts: str = "shared"


#: ``hour``: the default, sized to end within an hour on 2 cores (README "Main job: sizes and times"): 16
#: pretraining epochs on 10 demos per base task, the paper's 10 demos per lifelong task at the preset's 10
#: epochs per stage, the shorter horizons of later LIBERO work; ``comparison``: the policy that does the base
#: tasks (the `cpu` preset's 24 epochs on 20 demos per base task, docs/policy.md), the paper's 10 demos per
#: lifelong task at 40 epochs per stage (where the learning curve reaches the paper's FWT) from batches a third
#: replayed (the fixed mix at which every lifelong task was learned at its stage in every seed; both measured
#: in docs/lifelong.md), 10 episodes per cell at LIBERO's 600 steps (many hours on 2 cores).
RUN_SCALES = {
    "hour": RunScale(
        demos_base=10,
        demos_lifelong=10,
        pretrain_epochs=16,
        lifelong_epochs=None,
        episodes=5,
        short_horizon=True,
    ),
    "comparison": RunScale(
        demos_base=20,
        demos_lifelong=10,
        pretrain_epochs=None,
        lifelong_epochs=40,
        episodes=10,
        batch_mix="fixed",
        replay_share=0.33,
        fronts="per-seed",
    ),
}


@dataclass(frozen=True)
class RunConfig:
    """Everything `pipeline run` needs; saved to OUT/run_config.json."""

    suite: str = "libero_object"  # protocol: libero_object, libero_goal, libero_50
    preset: str = "cpu"  # cpu (default, this machine) or paper (GPU, official data)
    #: lifelong algorithms, of train.lifelong.algorithms (default: sequential,mlr,mlr_ifa); er is opt-in (it and
    #: sequential train the front: docs/lifelong.md); er_frozen re-encodes every replayed frame (36x slower per
    #: step than latents, bench/results/lifelong.md)
    algos: tuple[str, ...] = ("sequential", "mlr", "mlr_ifa")
    seeds: tuple[int, ...] = (0,)  # seeds (default: 0)
    out: str = "runs/libero_object"  # output directory (default: runs/<suite>)
    #: use these demos (e.g. official LIBERO files) instead of generating them into OUT/demos
    data: str | None = None
    #: named size of the run (RUN_SCALES), where every sizing option below is left unset: hour (default, about an
    #: hour on 2 cores) or comparison (README "Main job: sizes and times")
    scale: str = "hour"
    #: generated demos per base task (default: the scale's); pretraining and the store use every demo of a base
    #: task (the protocol's)
    demos_per_base_task: int | None = None
    #: demos per lifelong task: generated, and the first N of each file trained on (default: the scale's; with
    #: --data the protocol's, the paper's 10)
    demos_per_lifelong_task: int | None = None
    #: tasks to generate demos for: comma-separated indices or names, or 'all' (default); pretraining uses the
    #: base tasks among them
    demo_tasks: str = "all"
    workers: int = 2  # stages run side by side, and the cores they share (default: 2)
    #: eval episodes per task and stage (default: the scale's; 20 for --preset paper)
    episodes: int | None = None
    #: CLIP model (local directory or cached hub id) for --preset paper; never downloads
    clip: str | None = None
    #: eval (and --keep best validation) episode step limit (default: the scale's: hour the shorter limits of
    #: later LIBERO work, 280 OBJECT / 300 GOAL; comparison LIBERO's 600)
    max_steps: int | None = None
    #: pretraining epochs (default: the scale's for --preset cpu, else the preset's)
    pretrain_epochs: int | None = None
    #: pretraining's --state-inputs (default: the preset's; LeRobot LIBERO data has no joint angles:
    #: gripper_states,ee_pos, docs/lerobot.md)
    state_inputs: str | None = None
    #: epochs per lifelong stage (default: the scale's for --preset cpu, else the preset's)
    lifelong_epochs: int | None = None
    #: which epoch of each lifelong stage is kept: last (default), or best by closed-loop validation on sampled
    #: placements (pipeline lifelong --keep; train.lifelong.settings.SelectionConfig)
    keep: str | None = None
    #: how lifelong batches mix new and replayed windows, pooled or fixed (pipeline lifelong --batch-mix;
    #: default: the scale's for --preset cpu: hour pooled, comparison fixed; else the preset's)
    batch_mix: str | None = None
    #: replayed fraction of every lifelong batch with --batch-mix fixed (pipeline lifelong --replay-share;
    #: default: the scale's for --preset cpu: comparison 0.33, else 0.5)
    replay_share: float | None = None
    #: shared: one front (pretraining seed 0) under every seed's lifelong runs; per-seed: one front pretrained
    #: per seed, so the seeds' spread includes the front's (default: the scale's: hour shared, comparison
    #: per-seed; FRONTS)
    fronts: str | None = None
    stages: int | None = None  # only the first N lifelong stages
    eval_base: bool = False  # also evaluate the base tasks

    def __post_init__(self) -> None:
        """Every option checked, naming it, before anything is written (a stage would refuse it later)."""
        from train.config import PRESETS, preset
        from train.lifelong.config import LIFELONG_PRESETS

        get_protocol(self.suite)  # InputError naming --suite
        if self.scale not in RUN_SCALES:
            raise InputError(f"--scale: unknown size {self.scale!r}; choose one of {sorted(RUN_SCALES)}")
        if self.preset not in PRESETS or self.preset not in LIFELONG_PRESETS:
            choices = sorted(set(PRESETS) & set(LIFELONG_PRESETS))
            raise InputError(f"--preset: unknown preset {self.preset!r}; choose one of {choices}")
        require(len(self.algos) > 0, "--algos", "a comma list of algorithms", ",".join(self.algos))
        for algo in self.algos:
            if algo not in ALGORITHMS:
                raise InputError(f"--algos: unknown algorithm {algo!r}; choose from {sorted(ALGORITHMS)}")
        require(len(self.seeds) > 0, "--seeds", "a comma list of seeds", ",".join(map(str, self.seeds)))
        for seed in self.seeds:
            require(seed >= 0, "--seeds", ">= 0", seed)
        DemoCounts(self.base_demos(), self.demos_per_lifelong_task)  # InputError naming a bad count
        require(self.workers >= 1, "--workers", ">= 1", self.workers)
        for option, value in (
            ("--episodes", self.episodes),
            ("--max-steps", self.max_steps),
            ("--pretrain-epochs", self.pretrain_epochs),
            ("--lifelong-epochs", self.lifelong_epochs),
            ("--stages", self.stages),
        ):
            require(value is None or value >= 1, option, ">= 1", value)
        if self.keep is not None:
            from train.lifelong.settings import CHECKPOINT_RULES

            require(self.keep in CHECKPOINT_RULES, "--keep", " or ".join(CHECKPOINT_RULES), self.keep)
        if self.batch_mix is not None:
            from train.lifelong.settings import BATCH_MIXES

            require(self.batch_mix in BATCH_MIXES, "--batch-mix", " or ".join(BATCH_MIXES), self.batch_mix)
        if self.replay_share is not None:
            require(0.0 < self.replay_share < 1.0, "--replay-share", "in (0, 1)", self.replay_share)
            mix = self.lifelong_batch_mix()
            require(
                mix == "fixed", "--replay-share", "a fixed batch mix (--batch-mix fixed)", mix or "pooled"
            )
        if self.fronts is not None:
            require(self.fronts in FRONTS, "--fronts", " or ".join(FRONTS), self.fronts)
        if self.clip is not None and preset(self.preset).vision.backbone != "clip":
            raise InputError(f"--clip: preset {self.preset!r} has no CLIP backbone (use --preset paper)")
        if self.state_inputs is not None:
            from train.config import PROPRIO_PARTS

            parts = [p.strip() for p in self.state_inputs.split(",") if p.strip()]
            require(
                bool(parts) and set(parts) <= set(PROPRIO_PARTS),
                "--state-inputs",
                f"a comma list of {', '.join(PROPRIO_PARTS)}",
                self.state_inputs,
            )

    @property
    def layout(self) -> RunLayout:
        """Where the run keeps everything below ``out``."""
        return RunLayout(Path(self.out))

    @property
    def sizes(self) -> RunScale:
        return RUN_SCALES[self.scale]

    def eval_episodes(self) -> int:
        if self.episodes is not None:
            return self.episodes
        return PAPER_EVAL_EPISODES if self.preset == "paper" else self.sizes.episodes

    def base_demos(self) -> int:
        """Generated demos per base task."""
        return self.demos_per_base_task if self.demos_per_base_task is not None else self.sizes.demos_base

    def lifelong_demos(self) -> int | None:
        """Demos per lifelong task (None: every demo of the file)."""
        if self.demos_per_lifelong_task is not None:
            return self.demos_per_lifelong_task
        return self.sizes.demos_lifelong if self.data is None else get_protocol(self.suite).demos.lifelong

    def pretraining_epochs(self) -> int | None:
        """Pretraining's --epochs (None: the preset's); a scale sizes the `cpu` preset's only."""
        if self.pretrain_epochs is not None or self.preset != "cpu":
            return self.pretrain_epochs
        return self.sizes.pretrain_epochs

    def lifelong_stage_epochs(self) -> int | None:
        """Lifelong --epochs (None: the preset's); a scale sizes the `cpu` preset's only."""
        if self.lifelong_epochs is not None or self.preset != "cpu":
            return self.lifelong_epochs
        return self.sizes.lifelong_epochs

    def lifelong_batch_mix(self) -> str | None:
        """Lifelong --batch-mix (None: the preset's); a scale sets the `cpu` preset's only."""
        if self.batch_mix is not None or self.preset != "cpu":
            return self.batch_mix
        return self.sizes.batch_mix

    def lifelong_replay_share(self) -> float | None:
        """Lifelong --replay-share (None: the lifelong config's); a scale sets the `cpu` preset's only, and only
        where its own batch mix is the one the run uses."""
        if (
            self.replay_share is not None
            or self.preset != "cpu"
            or self.batch_mix not in (None, self.sizes.batch_mix)
        ):
            return self.replay_share
        return self.sizes.replay_share

    def front_per_seed(self) -> bool:
        """Whether each seed's lifelong runs sit on a front pretrained with that seed (--fronts, else the
        scale's)."""
        return (self.fronts if self.fronts is not None else self.sizes.fronts) == "per-seed"

    def eval_max_steps(self) -> int | None:
        """Steps per evaluation (and validation) episode: --max-steps, else the scale's (None: LIBERO's)."""
        if self.max_steps is not None or not self.sizes.short_horizon:
            return self.max_steps
        from sim.envs import DEFAULT_MAX_STEPS

        return max(DEFAULT_MAX_STEPS[suite] for suite in get_protocol(self.suite).suites)


PAPER_EVAL_EPISODES = 20  # paper Sec. 4


@dataclass(frozen=True)
class PlannedStage:
    """One stage of the run: the subcommand, its resolved config tree, and the stages it waits for."""

    name: str
    command: str  # a key of pipeline.configs.STAGE_COMMANDS
    config: Any  # that command's schema instance
    after: tuple[str, ...] = ()

    def work(self) -> dict[str, Any]:
        """The config as a plain dict, without the settings that only size its processes (``_work``)."""
        return _work(to_dict(self.config))


def plan_stages(config: RunConfig) -> list[PlannedStage]:
    """The run's stages, each a subcommand's config tree composed from ``config``, in order, with what each
    must wait for. With ``--workers 2`` or more, what needs no trained policy (the lifelong tasks' demos and
    their backbone store) runs beside pretraining, whose training loop uses one core, and the lifelong runs and
    their evaluations run side by side, one core each."""
    from pipeline.configs import STAGE_COMMANDS

    def stage(name: str, command: str, values: dict[str, Any], after: tuple[str, ...] = ()) -> PlannedStage:
        return PlannedStage(name, command, STAGE_COMMANDS[command].build(values, f"stage {name}"), after)

    protocol, covered = covered_protocol(config)
    layout = config.layout
    data = config.data or str(layout.demos)
    lifelong_demos = config.lifelong_demos()
    side_workers = max(1, config.workers - 1)  # beside pretraining's one training core
    # one core per run while several runs share the machine, all of them for a single run
    run_cores = max(1, config.workers // min(config.workers, len(config.algos) * len(config.seeds)))
    demos = {"lifelong": lifelong_demos}  # the count generated, or the protocol's from --data
    stages = []
    if config.data is None:
        generate = {"suite": config.suite, "out": data, "seed": 0}
        stages.append(
            stage(
                "demos",
                "demos",
                {
                    **generate,
                    "tasks": _names(covered.base),
                    "per_task": config.base_demos(),
                    "workers": config.workers,
                },
            )
        )
        stages.append(
            stage(
                "demos:lifelong",
                "demos",
                {
                    **generate,
                    "tasks": _names(covered.lifelong),
                    "per_task": lifelong_demos,
                    "workers": side_workers,
                },
                after=("demos",),
            )
        )
    inputs = _input_store_stage(config, covered, data, demos, side_workers, stage)
    fronts = _front_stages(config, protocol, covered, data, demos, inputs, stage)
    stages += fronts.stages
    # Seeds outermost and each run's evaluation right after its training: among ready stages the plan's order
    # decides, so an interrupted comparison has whole seeds of every method, not every run trained and none
    # evaluated.
    for seed in config.seeds:
        for algo in config.algos:
            run = str(layout.lifelong_run(algo, seed))
            front = fronts.of_seed(seed)
            lifelong: dict[str, Any] = {
                "store": front.store,
                "checkpoint": front.checkpoint,
                "out": run,
                "preset": config.preset,
                "data": data,
                "threads": run_cores,
                "lifelong": {"algo": algo, "suite": config.suite, "seed": seed},
            }
            if inputs is not None and get_algorithm(algo).trains_front:
                lifelong["input_store"] = inputs.config.store
            if covered != protocol:
                lifelong["tasks"] = _names(covered.base + covered.lifelong)
            if (epochs := config.lifelong_stage_epochs()) is not None:
                lifelong["lifelong"]["epochs"] = epochs
            if (mix := config.lifelong_batch_mix()) is not None:
                lifelong["lifelong"]["batch_mix"] = mix
            if (share := config.lifelong_replay_share()) is not None:
                lifelong["lifelong"]["replay_share"] = share
            if config.stages is not None:
                lifelong["stages"] = config.stages
            if config.keep not in (None, "last"):  # validation episodes as long as the eval's
                lifelong["lifelong"]["selection"] = {
                    "rule": config.keep,
                    "validate_max_steps": config.eval_max_steps(),
                }
            trained = f"lifelong:{algo}:seed{seed}"
            stages.append(stage(trained, "lifelong", lifelong, after=(front.encoded,)))
            evaluate = {"episodes": config.eval_episodes(), "workers": run_cores}
            evaluate["tasks"] = "all" if config.eval_base else "lifelong"
            if (max_steps := config.eval_max_steps()) is not None:
                evaluate["max_steps"] = max_steps
            stages.append(
                stage(f"eval:{Path(run).name}", "eval", {"run": run, "eval": evaluate}, after=(trained,))
            )
    evals = tuple(s.name for s in stages if s.name.startswith("eval:"))
    runs = [str(layout.lifelong_run(algo, seed)) for algo in config.algos for seed in config.seeds]
    stages.append(stage("report", "report", {"runs": runs, "out": str(layout.report)}, after=evals))
    return stages


@dataclass(frozen=True)
class Front:
    """One pretrained front of the run: its checkpoint, the latent store it encodes, and the stage that
    finishes that store."""

    checkpoint: str
    store: str
    encoded: str  # stage name


@dataclass(frozen=True)
class FrontStages:
    """The stages that pretrain the run's fronts and encode their latent stores, and which front each seed's
    lifelong runs use (``None``: the one shared front)."""

    stages: list[PlannedStage]
    fronts: dict[int | None, Front]

    def of_seed(self, seed: int) -> Front:
        return self.fronts[seed] if seed in self.fronts else self.fronts[None]


def _front_stages(
    config: RunConfig,
    protocol: Protocol,
    covered: Protocol,
    data: str,
    demos: dict[str, Any],
    inputs: PlannedStage | None,
    stage: Callable[..., PlannedStage],
) -> FrontStages:
    """Pretraining and latent encoding: once (``pretrain``, ``encode``: OUT/pretrain, OUT/latents.zarr), or per
    seed (``pretrain:seedS``, ``encode:seedS``: OUT/pretrain_seedS, OUT/latents_seedS.zarr, pretraining seed S),
    the seeds' pretrainings then reading one step store that ``encode:base`` makes first."""
    from pipeline.commands.pretrain import default_step_store, step_encoder
    from train.config import preset

    layout = config.layout
    policy: dict[str, Any] = {}
    if (epochs := config.pretraining_epochs()) is not None:
        policy["train"] = {"epochs": epochs}
    if config.clip is not None:
        policy["vision"] = {"clip_model": config.clip}
    if config.state_inputs is not None:
        policy["state"] = {"inputs": list(comma_list(config.state_inputs))}
    pretrain = {
        "suite": config.suite,
        "data": data,
        "preset": config.preset,
        "workers": config.workers,
        "no_progress": True,
        "resume": True,  # a run killed mid-pretraining continues from the last epoch's checkpoint
    }
    if covered.base != protocol.base:
        pretrain["tasks"] = _names(covered.base)
    per_seed = config.front_per_seed()
    first: list[PlannedStage] = []  # the seeds' shared step store, made before any of them pretrains
    step_store: str | None = None
    if per_seed:
        spec = step_encoder(config.preset, preset(config.preset))
        step_store = str(layout.base_step_store(spec.kind))
        base = {
            "encoder": to_dict(spec),
            "data": data,
            "store": step_store,
            "suite": config.suite,
            "workers": config.workers,
            "tasks": _names(covered.base),
            "demos": to_dict(protocol.demos),
        }
        first.append(stage("encode:base", "encode", base, after=("demos",)))
    pretrains: list[PlannedStage] = []
    encodes: list[PlannedStage] = []
    fronts: dict[int | None, Front] = {}
    for seed in config.seeds if per_seed else (None,):
        name = "" if seed is None else f":seed{seed}"
        pretrain_dir = layout.pretrain(seed)
        values, after = {**pretrain, "out": str(pretrain_dir), "policy": policy}, ("demos",)
        if seed is not None:
            values["policy"] = {**policy, "train": {**policy.get("train", {}), "seed": seed}}
            values["store"], after = step_store, ("encode:base",)
        trained = stage(f"pretrain{name}", "pretrain", values, after=after)
        pretrains.append(trained)
        checkpoint = str(layout.checkpoint(seed))
        frozen = trained.config.policy.vision.frozen
        cache = step_store or str(default_step_store(pretrain_dir, frozen))
        encode = {
            "encoder": {"kind": "latents", "checkpoint": checkpoint},
            "data": data,
            "store": str(layout.latents(seed)),
            "suite": config.suite,
            "workers": config.workers,
            "demos": demos,
            "backbone_stores": _backbone_stores(config, cache, inputs),
        }
        fronts[seed] = Front(checkpoint, encode["store"], f"encode{name}")
        encode_after = (trained.name, "demos:lifelong") + ((inputs.name,) if inputs is not None else ())
        encodes.append(stage(f"encode{name}", "encode", encode, after=encode_after))
    # the lifelong tasks' input store before the latents: they reuse its cached features
    stages = [*first, *pretrains, *([inputs] if inputs is not None else []), *encodes]
    return FrontStages(stages, fronts)


def _input_store_stage(
    config: RunConfig,
    covered: Protocol,
    data: str,
    demos: dict[str, Any],
    workers: int,
    stage: Callable[..., PlannedStage],
) -> PlannedStage | None:
    """When an algorithm trains the front (sequential, er): encode the lifelong tasks' demos into the store of
    the front's inputs, cached backbone features (a frozen backbone) or frames (a LoRA backbone). It needs the
    preset's backbone, not the trained policy, so it runs beside pretraining."""
    from train.config import preset

    if not any(get_algorithm(algo).trains_front for algo in config.algos):
        return None
    kind = "backbone" if preset(config.preset).vision.frozen else "frames"
    values = {
        "encoder": {"kind": kind, "preset": config.preset},
        "data": data,
        "store": str(config.layout.lifelong_inputs(kind)),
        "suite": config.suite,
        "workers": workers,
        "tasks": _names(covered.lifelong),
        "demos": demos,
    }
    return stage(f"encode:{kind}", "encode", values, after=("demos:lifelong",))


def _backbone_stores(config: RunConfig, step_store: str, inputs: PlannedStage | None) -> list[str]:
    """The backbone stores the latents can reuse: pretraining's step store of the base tasks and the lifelong
    tasks' input store, when the backbone is frozen (a LoRA backbone caches frames, not features)."""
    from train.config import preset

    if not preset(config.preset).vision.frozen:
        return []
    stores = [step_store]
    if inputs is not None:  # a frozen backbone's input store is backbone features too
        stores.append(inputs.config.store)
    return stores


#: Keys of a stage's config tree that size its processes, not its results: a stage that finished with other
#: values is done (the cores a stage got depend on what runs beside it).
RESOURCE_KEYS = ("workers", "threads", "eval.workers")


def _work(config: dict[str, Any]) -> dict[str, Any]:
    """``config`` (a stage's tree as a dict) without its ``RESOURCE_KEYS``."""
    kept = copy.deepcopy(config)
    for key in RESOURCE_KEYS:
        *parents, leaf = key.split(".")
        node = kept
        for parent in parents:
            node = node.get(parent, {})
        node.pop(leaf, None)
    return kept


def _names(refs: tuple[TaskRef, ...]) -> list[str]:
    return [task_name(ref) for ref in refs]


def covered_protocol(config: RunConfig) -> tuple[Protocol, Protocol]:
    """(the suite's protocol, the part of it this run covers). With ``--data`` that is all of it; generated
    demonstrations cover ``--tasks``, by default every task with a scripted expert (docs/demos.md)."""
    from sim.envs import resolve_task
    from sim.experts import supported_tasks

    protocol = get_protocol(config.suite)
    if config.data is not None:
        return protocol, protocol
    if protocol.suites != (config.suite,):
        raise InputError(
            f"--suite {config.suite}: its tasks (LIBERO suites {list(protocol.suites)}) have no scripted expert "
            "to generate demonstrations; pass --data DIR with the official LIBERO demonstration files"
        )
    if config.demo_tasks == "all":
        indices = supported_tasks(config.suite)
    else:
        indices = [
            resolve_task(config.suite, t.strip()).index for t in config.demo_tasks.split(",") if t.strip()
        ]
    try:
        return protocol, protocol.restricted({TaskRef(config.suite, i) for i in indices})
    except InputError as err:
        raise InputError(f"--tasks {config.demo_tasks}: {err}, nothing to run") from None


#: Settings a finished run may be re-invoked with differently: they only add (or drop) lifelong runs, whose
#: stages are recorded by name and arguments, so earlier ones are still skipped and the report is rebuilt.
EXTENDABLE = ("algos", "seeds")


def _check_same_settings(path: Path, saved: dict[str, Any], wanted: dict[str, Any]) -> None:
    changed = sorted(k for k in set(saved) | set(wanted) if saved.get(k) != wanted.get(k))
    fixed = [k for k in changed if k not in EXTENDABLE]
    if fixed:
        raise InputError(
            f"{path}: {path.parent} was made with other settings ({', '.join(fixed)}); use a new --out or the "
            f"same options (only {' and '.join(EXTENDABLE)} may change, to add runs)"
        )
    if changed:
        log.info(
            "%s: extending the run (%s changed); finished stages are kept", path.parent, ", ".join(changed)
        )


def run_pipeline(config: RunConfig, launch: Launcher | None = None) -> Path:
    """Run every unfinished stage, up to ``--workers`` at once (``plan_stages``); returns the report's
    markdown path. Stage output is also kept in ``OUT/logs``."""
    layout = config.layout
    # The whole plan is checked before the first write: a refused command leaves OUT as it was (no
    # run_config.json with settings that were never run, which would refuse the corrected command).
    if config.data is not None and not Path(config.data).is_dir():
        raise InputError(f"--data {config.data}: no such directory")
    stages = plan_stages(config)
    protocol, covered = covered_protocol(config)
    if config.stages is not None and config.stages > len(covered.stages):
        raise InputError(f"--stages must be in 1..{len(covered.stages)}, got {config.stages}")
    saved = layout.settings
    if saved.is_file():
        _check_same_settings(saved, json.loads(saved.read_text()), to_dict(config))
    progress = read_progress(layout.out)  # before the first write: an older one is refused (pipeline migrate)
    layout.out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(saved, to_dict(config))
    if covered != protocol:
        left_out = [
            task_name(t)
            for t in protocol.base + protocol.lifelong
            if t not in covered.base + covered.lifelong
        ]
        log.info(
            "%s with generated demonstrations: %d of %d base and %d of %d lifelong tasks (those with a scripted "
            "expert, or --tasks); left out: %s",
            config.suite,
            len(covered.base),
            len(protocol.base),
            len(covered.lifelong),
            len(protocol.lifelong),
            ", ".join(left_out),
        )
    number = {stage.name: n for n, stage in enumerate(stages, 1)}
    planned = {stage.name: stage for stage in stages}
    todo = []
    for stage in stages:
        done = progress.get(stage.name)
        if done and _work(done["config"]) == stage.work():
            log.info(
                "[%d/%d] %s: finished earlier (%.0f s), skipped",
                number[stage.name],
                len(stages),
                stage.name,
                done["seconds"],
            )
        else:
            # the stage's command reads its whole tree from OUT/configs (written now: the plan is accepted)
            path = layout.stage_config(stage.name)
            write_config(stage.config, path)
            todo.append(Stage(stage.name, [stage.command, "--config", str(path)], stage.after))

    def started(stage: Stage) -> None:
        log.info("[%d/%d] %s: pipeline %s", number[stage.name], len(stages), stage.name, " ".join(stage.argv))

    def finished(stage: Stage, began: float, ended: float) -> None:
        seconds = round(ended - began, 1)
        progress[stage.name] = {
            "command": stage.argv[0],
            "config": to_dict(planned[stage.name].config),
            "seconds": seconds,
            "started": began,
            "ended": ended,
        }
        write_progress(layout.out, progress)
        log.info("[%d/%d] %s: finished (%.0f s)", number[stage.name], len(stages), stage.name, seconds)

    run_stages(
        todo,
        parallel=config.workers,
        log_dir=layout.logs,
        on_start=started,
        on_done=finished,
        launch=launch or launch_subprocess,  # looked up here, so a test can stand in for it
    )
    report = layout.report_markdown
    times = ", ".join(f"{k} {v['seconds']:.0f}s" for k, v in progress.items())
    log.info("stage wall times: %s", times)
    return report
