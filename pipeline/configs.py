"""The config trees of the stage commands and their named command-line options (``pipeline.config_layers``).

Each command's tree is a frozen dataclass: where its inputs and outputs are, what it may use of the machine,
and the domain config it runs (``DemoGenConfig``; ``PolicyConfig`` inside ``PretrainStage``; ``EncodeConfig``;
``LifelongConfig`` inside ``LifelongStage``; ``EvalConfig`` inside ``EvalStage``; ``ReportStage``).
``STAGE_COMMANDS`` maps each command to its tree, options and bottom layer: the CLI resolves a command line
with it, `pipeline run` builds each stage's tree with it. A named option is a shorthand for one key of the
tree; every key can also be set with ``--set`` or in ``--config`` (docs/configuration.md).
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from eval.plan import EvalConfig
from featurestore.errors import InputError, require
from featurestore.persist import to_dict
from pipeline.config_layers import SET_NONE, Option, add_config_arguments, build, resolve
from pipeline.demos.generate import DemoGenConfig
from pipeline.encode import EncodeConfig
from train.config import PolicyConfig
from train.lifelong.config import LIFELONG_PRESETS, LifelongConfig

SUITE_HELP = "protocol: libero_object, libero_goal, libero_50"
THREADS_HELP = "torch threads for training (default: 1)"


@dataclass(frozen=True)
class PretrainStage:
    """`pipeline pretrain`: multi-task BC on a protocol's base tasks."""

    data: str  # demo directory (DIR/<suite>/<task>_demo.hdf5) or a LeRobot LIBERO dataset
    out: str  # run directory: checkpoint, loss curve, step store
    suite: str = "libero_object"
    preset: str = "cpu"  # the policy preset the tree starts from (train.config.PRESETS)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    tasks: tuple[str, ...] = ()  # base task names or positions; () every base task
    store: str | None = None  # the step store trained from; None: OUT/backbone.zarr or OUT/frames.zarr
    workers: int | None = None  # encode worker processes; None: the machine's cores
    threads: int = 1
    resume: bool = False  # continue OUT/policy.pt where it stopped
    no_progress: bool = False

    def __post_init__(self) -> None:
        require(self.threads >= 1, "--threads", ">= 1", self.threads)
        require(
            self.workers is None or self.workers >= 0,
            "--workers",
            ">= 0 (0 or 1: in this process)",
            self.workers,
        )
        vision = self.policy.vision
        if vision.backbone != "clip" and vision.clip_model is not None:
            raise InputError(
                f"--clip (policy.vision.clip_model): preset {self.preset!r} has no CLIP backbone (use --preset "
                "paper)"
            )


def pretrain_preset(given: dict[str, Any]) -> dict[str, Any]:
    """The bottom layer of a ``PretrainStage``: the policy preset it names."""
    from train.config import preset

    return {"policy": to_dict(preset(str(given.get("preset", PretrainStage.preset))))}


_TRAIN = "policy.train"
PRETRAIN_OPTIONS = (
    Option("--data", "data", "demo directory (DIR/<suite>/<task>_demo.hdf5) or a LeRobot LIBERO dataset"),
    Option("--out", "out", "run directory (checkpoint, loss curve, stores)"),
    Option("--suite", "suite", SUITE_HELP),
    Option("--preset", "preset", "policy preset: cpu (default), paper, tiny"),
    Option("--tasks", "tasks", "comma list of base task names or positions 0..5 (default: every base task)"),
    Option("--store", "store", "step store to train from (default: RUN/backbone.zarr or RUN/frames.zarr)"),
    Option("--epochs", f"{_TRAIN}.epochs", "override the preset's epochs"),
    Option("--seed", f"{_TRAIN}.seed", "override the preset's seed"),
    Option("--batch-size", f"{_TRAIN}.batch_size", "override the preset's batch size"),
    Option("--max-windows", f"{_TRAIN}.max_windows_per_epoch", "at most this many windows per epoch"),
    Option(
        "--clip",
        "policy.vision.clip_model",
        "CLIP model (local directory or cached hub id) for a CLIP preset",
    ),
    Option(
        "--text-lora-rank",
        "policy.language.lora_rank",
        "LoRA rank on the CLIP text tower (paper preset: 8; 0 = frozen text tower, the ablation)",
    ),
    Option("--loss-steps", f"{_TRAIN}.loss_steps", "BC loss on the window's last step or on every step"),
    Option(
        "--proprio-noise",
        f"{_TRAIN}.proprio_noise",
        "std (in standard deviations of each dimension) of Gaussian noise on the proprio inputs while training"
        " (default: 0: none)",
    ),
    Option(
        "--gripper-switch-weight",
        f"{_TRAIN}.gripper_switch_weight",
        "loss weight of the steps where the demonstrated gripper command flips (default: 1: plain mean)",
    ),
    Option(
        "--gripper-hold-steps",
        f"{_TRAIN}.gripper_hold_steps",
        "hold the fingers' proprio at its value at each gripper flip for 0..N steps after it, drawn per flip and"
        " batch (default: the preset's; cpu 12)",
    ),
    Option(
        "--gripper-hold-weight",
        f"{_TRAIN}.gripper_hold_weight",
        "loss weight of the steps whose fingers --gripper-hold-steps holds (default: the preset's; cpu 3)",
    ),
    Option(
        "--start-fit-min",
        f"{_TRAIN}.start_fit_min",
        "set a front aside and train again from another seed when its open-loop fit of the demonstrations' first"
        " 10 steps is below this (default: the preset's; cpu 0.95; 0: keep every front)",
    ),
    Option(
        "--reseeds", f"{_TRAIN}.reseeds", "at most this many re-trainings by --start-fit-min (default: 2)"
    ),
    Option(
        "--state-inputs",
        "policy.state.inputs",
        "comma list of the proprio parts the state token reads: joint_states, gripper_states, ee_pos (default: "
        "joint_states,gripper_states; gripper_states alone leaves the arm's joint angles out)",
    ),
    Option(
        "--feature-block",
        "policy.vision.feature_block",
        "EfficientNet-Lite0 block whose spatial map the front pools (0..15; cpu preset: 10, 8x8 at 128 px; 4 "
        "gives 16x16)",
    ),
    Option("--workers", "workers", "encode worker processes (default: cores)"),
    Option("--threads", "threads", THREADS_HELP),
    Option("--resume", "resume", "continue RUN/policy.pt where it stopped"),
    Option("--no-progress", "no_progress", "no progress bars"),
)


@dataclass(frozen=True)
class LifelongStage:
    """`pipeline lifelong`: the lifelong stages of a protocol, trained from a latent store."""

    store: str  # latent store written by `pipeline encode`
    checkpoint: str  # the pretrained policy
    out: str  # run directory
    preset: str = "cpu"  # the lifelong preset the tree starts from (LIFELONG_PRESETS)
    lifelong: LifelongConfig = field(default_factory=LifelongConfig)
    data: str | None = None  # demo directory: er's buffer size, er_frozen's raw frames
    input_store: str | None = None  # the front's inputs for sequential and er
    tasks: tuple[str, ...] = ()  # LIBERO names of the protocol tasks kept; () all
    stages: int | None = None  # only the first N stages
    threads: int = 1

    def __post_init__(self) -> None:
        if self.preset not in LIFELONG_PRESETS:
            raise InputError(
                f"--preset: unknown preset {self.preset!r}; choose one of {sorted(LIFELONG_PRESETS)}"
            )
        require(self.threads >= 1, "--threads", ">= 1", self.threads)
        require(self.stages is None or self.stages >= 1, "--stages", ">= 1", self.stages)


def lifelong_preset(given: dict[str, Any]) -> dict[str, Any]:
    """The bottom layer of a ``LifelongStage``: the lifelong preset it names."""
    name = str(given.get("preset", LifelongStage.preset))
    if name not in LIFELONG_PRESETS:
        raise InputError(f"--preset: unknown preset {name!r}; choose one of {sorted(LIFELONG_PRESETS)}")
    return {"lifelong": to_dict(copy.deepcopy(LIFELONG_PRESETS[name]))}


def _lifelong_options() -> tuple[Option, ...]:
    from train.lifelong.algorithms import algorithm_names

    return (
        Option("--store", "store", "latent store written by `pipeline encode`"),
        Option("--checkpoint", "checkpoint", "pretrained policy checkpoint"),
        Option(
            "--algo",
            "lifelong.algo",
            f"lifelong algorithm: {', '.join(algorithm_names())} (docs/lifelong.md)",
        ),
        Option("--out", "out", "run directory"),
        Option("--suite", "lifelong.suite", SUITE_HELP),
        Option("--preset", "preset", "optimisation preset: cpu, paper, tiny"),
        Option("--seed", "lifelong.seed", "seed of the run (default: 0)"),
        Option(
            "--data",
            "data",
            "demo directory (raw frames: er_frozen's replay, the size of er's and er_frozen's buffer)",
        ),
        Option(
            "--input-store",
            "input_store",
            "for sequential and er (the front trains): the front's inputs for the lifelong tasks' demos, a backbone"
            " store (pipeline encode --kind backbone --checkpoint CKPT), or a frames store with a LoRA backbone "
            "(--kind frames)",
        ),
        Option(
            "--tasks",
            "tasks",
            "comma-separated LIBERO names of the protocol tasks to keep (default: all): base and lifelong tasks "
            "left out are dropped, with the stages they leave empty",
        ),
        Option("--stages", "stages", "train only the first N stages (after --tasks)"),
        Option("--epochs", "lifelong.epochs", "epochs per stage (default: the preset's)"),
        Option("--batch-size", "lifelong.batch_size", "batch size (default: the preset's)"),
        Option("--lr", "lifelong.lr", "peak learning rate (default: the preset's)"),
        Option("--loss-steps", "lifelong.loss_steps", "BC loss on the window's last step or on every step"),
        Option("--threads", "threads", THREADS_HELP),
        Option(
            "--replay-p", "lifelong.replay_probability", "probability a finished task's step is kept (0.5)"
        ),
        Option(
            "--batch-mix",
            "lifelong.batch_mix",
            "how batches mix the new task's windows with replayed ones: pooled (default: drawn from both, an epoch a"
            " pass over both) or fixed (--replay-share of every batch replayed, an epoch a pass over the new task's:"
            " LIBERO's ER)",
        ),
        Option(
            "--replay-share",
            "lifelong.replay_share",
            "--batch-mix fixed: replayed fraction of every batch (0.5)",
        ),
        Option(
            "--gripper-hold-steps",
            "lifelong.gripper_hold_steps",
            "hold the fingers in the state token for 0..N steps after each gripper flip of the current tasks' "
            "windows, as pretraining does (default: the preset's; cpu 12, paper 0 = plain BC)",
        ),
        Option(
            "--gripper-hold-weight",
            "lifelong.gripper_hold_weight",
            "loss weight of the held steps (default: the preset's; cpu 3)",
        ),
        Option(
            "--keep",
            "lifelong.selection.rule",
            "which epoch of each stage is kept: last, or best (LIBERO's rule: the stage's new tasks rolled out on "
            "validation placements every --validate-every epochs from --validate-from of the stage on, the best kept)",
        ),
        Option(
            "--validate-every",
            "lifelong.selection.validate_every",
            "--keep best: epochs between validations (5)",
        ),
        Option(
            "--validate-from",
            "lifelong.selection.validate_from",
            "--keep best: first validated epoch as a fraction of the stage's epochs (0.7; the last is always one)",
        ),
        Option(
            "--validate-episodes",
            "lifelong.selection.validate_episodes",
            "--keep best: validation episodes per new task (5)",
        ),
        Option(
            "--validate-max-steps",
            "lifelong.selection.validate_max_steps",
            "--keep best: steps per validation episode (default: the suite's evaluation horizon)",
        ),
        Option("--alpha", "lifelong.ifa.alpha", "IFA margin scale (default: per suite, 0.3 / 0.7 / 0.1)"),
        Option("--lam", "lifelong.ifa.lam", "IFA loss weight (0.1)"),
        Option("--distance", "lifelong.ifa.distance", "IFA distance between features"),
        Option("--reference", "lifelong.ifa.reference", "IFA reference feature"),
        Option(
            "--pair-proportion",
            "lifelong.ifa.pair_proportion",
            "top proportion of pairs in every modality (0.5)",
        ),
        Option(
            "--modalities",
            "lifelong.ifa.modalities",
            "similarity modalities, comma separated (agentview,language)",
        ),
        Option("--ewc-lambda", "lifelong.ewc.strength", "--algo ewc: penalty strength (LIBERO's 5e4)"),
        Option(
            "--ewc-gamma", "lifelong.ewc.gamma", "--algo ewc: decay of earlier stages' Fisher (LIBERO's 0.9)"
        ),
    )


LIFELONG_OPTIONS = _lifelong_options()


def demo_count(text: str) -> Any:
    """A demo count option's value: ``N``, or ``all`` (every demo: the key set to None)."""
    import argparse

    if text == "all":
        return SET_NONE
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'all', got {text!r}") from None


def encode_defaults(given: dict[str, Any]) -> dict[str, Any]:
    """The bottom layer of an ``EncodeConfig``: latents, the suite's demo counts (every base demo, the paper's
    10 per lifelong task), one worker process per core."""
    from pipeline.encode import default_workers
    from train.protocols import get_protocol

    suite = str(given.get("suite", "libero_object"))
    return {
        "encoder": {"kind": "latents"},
        "suite": suite,
        "demos": to_dict(get_protocol(suite).demos),
        "workers": default_workers(),
    }


def _encode_options() -> tuple[Option, ...]:
    from train.protocols import DemoCounts

    counts = tuple(
        Option(
            f"--demos-{split}",
            f"demos.{split}",
            f"demos per {split} task, the first N of each file, or 'all' (default: the protocol's, "
            f"{'all' if DemoCounts().of(split) is None else DemoCounts().of(split)})",
            parse=demo_count,
        )
        for split in ("base", "lifelong")
    )
    return (
        Option("--kind", "encoder.kind", "latents (default), backbone or frames"),
        Option(
            "--checkpoint", "encoder.checkpoint", "pretrained policy checkpoint (required for --kind latents)"
        ),
        Option(
            "--preset", "encoder.preset", "policy preset for --kind backbone without a checkpoint (e.g. cpu)"
        ),
        Option("--data", "data", "demo directory (DIR/<suite>/<task>_demo.hdf5) or a LeRobot LIBERO dataset"),
        Option("--store", "store", "output store path or URL"),
        Option("--suite", "suite", SUITE_HELP),
        Option("--tasks", "tasks", "comma list of task names or protocol positions (default: all)"),
        Option("--workers", "workers", "worker processes (default: cores; 0 or 1: in this process)"),
        Option(
            "--backbone-store",
            "backbone_stores",
            "--kind latents: a backbone store of the same frozen backbone (e.g. pretraining's RUN/backbone.zarr) "
            "whose cached features are used for the demos it holds, instead of running the backbone on their "
            "frames (repeatable)",
            repeat=True,
        ),
        Option("--scheduler", "scheduler", "dask scheduler address (default: a LocalCluster)"),
        Option("--batch", "encoder.batch", "frames per encoder call (default: 32)"),
        Option("--torch-threads", "encoder.torch_threads", "torch threads per worker (default: 1)"),
        *counts,
    )


ENCODE_OPTIONS = _encode_options()


@dataclass(frozen=True)
class EvalStage:
    """`pipeline eval`: rollouts of every stage of a lifelong run, or of one checkpoint."""

    run: str | None = None  # lifelong run directory
    checkpoint: str | None = None  # a policy checkpoint, evaluated on --suite's tasks
    suite: str | None = None  # the protocol of --checkpoint (a run records its own)
    eval: EvalConfig = field(default_factory=EvalConfig)
    only: tuple[str, ...] = ()  # evaluate only these of the chosen tasks; () all of them
    scheduler: str | None = None  # dask scheduler address
    lod: Literal["fast", "full"] | None = None  # render level of detail; None: the training frames' LOD
    out: str | None = None  # None: RUN/eval, or CKPT_DIR/eval_<ckpt name>

    def __post_init__(self) -> None:
        if (self.run is None) == (self.checkpoint is None):
            raise InputError("give one of --run (a lifelong run) and --checkpoint (a policy checkpoint)")
        if self.run is not None and self.suite is not None:
            raise InputError("--suite is for --checkpoint; a run directory records its own suite")
        if self.checkpoint is not None and self.suite is None:
            raise InputError("--checkpoint needs --suite (libero_object, libero_goal or libero_50)")


def eval_defaults(given: dict[str, Any]) -> dict[str, Any]:
    """The bottom layer of an ``EvalStage``: a run's lifelong tasks, a checkpoint's base tasks."""
    return {"eval": {"tasks": "base" if given.get("checkpoint") is not None else "lifelong"}}


def _eval_options() -> tuple[Option, ...]:
    from eval.plan import CELL_CHOICES, TASK_CHOICES
    from train.config import ACT_MODES

    return (
        Option("--run", "run", "lifelong run directory (train.lifelong.rundir layout)"),
        Option("--checkpoint", "checkpoint", "a policy checkpoint (e.g. the pretrain checkpoint)"),
        Option("--suite", "suite", "protocol for --checkpoint: libero_object, libero_goal, libero_50"),
        Option(
            "--tasks",
            "eval.tasks",
            f"which tasks, of {', '.join(TASK_CHOICES)} (default: lifelong for --run, base for --checkpoint)",
        ),
        Option("--only", "only", "comma-separated task names: evaluate only these of the chosen tasks"),
        Option(
            "--cells",
            "eval.cells",
            f"for --run, of {', '.join(CELL_CHOICES)}: every (stage, task) cell (default), each task at the stage"
            " that learned it only (own: the cells FWT reads), or the last stage only (last); records are shared,"
            " so a later --cells all evaluates only what is missing",
        ),
        Option("--episodes", "eval.episodes", "episodes per task and stage (default: 20)"),
        Option(
            "--workers",
            "eval.workers",
            "parallel worker processes (default: one per idle core, at most one per episode, fewer where memory"
            " is short)",
        ),
        Option(
            "--batch",
            "eval.batch",
            "envs each worker steps in lockstep, with one batched policy forward per step (default: 4 where each"
            " worker has at least 8 episodes and the memory for them, else 1)",
        ),
        Option("--scheduler", "scheduler", "dask scheduler address: run the episodes on that cluster"),
        Option(
            "--max-steps",
            "eval.max_steps",
            "max env steps per episode (default: LIBERO's 600 in every suite)",
        ),
        Option("--seed", "eval.seed", "eval seed (per-episode seeds derive from it; default 0)"),
        Option(
            "--mode",
            "eval.mode",
            f"GMM action, of {', '.join(ACT_MODES)}: the most likely mode's mean (default), a sample, the mean of"
            " a mode drawn by the mixture weights (mode_sample, robomimic's low-noise evaluation), or the most"
            " likely mode's mean on the gripper side (open/close) whose modes weigh more in total (gripper_vote)",
        ),
        Option(
            "--env-cache",
            "eval.env_cache",
            "envs kept per lockstep slot, one per task (default: 4; a worker at --batch N keeps up to 4N)",
        ),
        Option(
            "--render-lod",
            "lod",
            "render level of detail (default: the one the policy's training frames were rendered at)",
        ),
        Option("--out", "out", "output directory (default: RUN/eval, or CKPT_DIR/eval_<ckpt name>)"),
    )


EVAL_OPTIONS = _eval_options()


def demos_defaults(given: dict[str, Any]) -> dict[str, Any]:
    """The bottom layer of a ``DemoGenConfig``: every task of the suite that has a scripted expert."""
    return {"tasks": ["all"]}


DEMOS_OPTIONS = (
    Option("--suite", "suite", "LIBERO suite: libero_object, libero_goal, ..."),
    Option("--tasks", "tasks", "comma-separated task indices or names, or 'all' (default: all supported)"),
    Option("--per-task", "per_task", "demos per task (default: 20)"),
    Option(
        "--per-task-lifelong",
        "per_task_lifelong",
        "demos per lifelong task (a protocol's lifelong tasks: 6-9 of LIBERO-OBJECT and LIBERO-GOAL); default "
        "--per-task",
    ),
    Option("--out", "out", "output data directory"),
    Option("--workers", "workers", "parallel worker processes (default: 1)"),
    Option("--seed", "seed", "base seed of the experts' perturbations (default: 0)"),
    Option(
        "--init-offset",
        "init_offset",
        "first fixed init state used (default: 20: states 0-19 stay unseen for evaluation)",
    ),
    Option("--max-steps", "max_steps", "episode step limit (default: the suite's)"),
    Option("--multisamples", "env.render.multisamples", "render multisampling (default: 0)"),
    Option(
        "--render-lod",
        "env.render.lod",
        "visual mesh/texture level of detail, fast (default) or full (as shipped); recorded in the files",
    ),
    Option(
        "--push-rate",
        "push.rate",
        "per-step probability of starting an execution push while the gripper is open: the expert's action is "
        "recorded, a pushed one executed (DART; default 0 = clean demonstrations)",
    ),
    Option(
        "--push-magnitude",
        "push.magnitude",
        "push speed in action units, 1.0 = 0.05 m per step (default: 0.5)",
    ),
)


@dataclass(frozen=True)
class ReportStage:
    """`pipeline report`: tables, plots and statistics of evaluated lifelong runs."""

    runs: tuple[str, ...]  # evaluated lifelong run directories
    out: str = "report"
    no_umap: bool = False
    umap_run: str | None = None  # None: the first run whose front is frozen
    umap_stage: int | None = None  # 1-based; None: the last
    umap_store: str | None = None  # None: the store the run recorded
    umap_per_task: int = 200
    seed: int = 0  # of the UMAP sampling and embedding
    video: tuple[str, ...] = ()  # STAGE:TASK:EPISODE of the first run, each saved as a GIF
    no_video: bool = False  # True: no films of each method's last stage (eval.films)

    def __post_init__(self) -> None:
        require(len(self.runs) > 0, "RUN", "at least one run directory", list(self.runs))
        if self.umap_stage is not None and self.umap_stage < 1:
            raise InputError(f"--umap-stage is 1-based, got {self.umap_stage}")
        require(self.umap_per_task >= 1, "--umap-per-task", ">= 1", self.umap_per_task)
        require(self.seed >= 0, "--seed", ">= 0", self.seed)


REPORT_OPTIONS = (
    Option("runs", "runs", "evaluated lifelong run directories"),
    Option("--out", "out", "output directory (default: ./report)"),
    Option("--no-umap", "no_umap", "skip the UMAP plot"),
    Option(
        "--umap-run",
        "umap_run",
        "run whose decoder embeds the latents (default: the first RUN whose front is frozen)",
    ),
    Option("--umap-stage", "umap_stage", "stage (1-based) whose decoder is used (default: last)"),
    Option("--umap-store", "umap_store", "latent store (default: the store recorded in the run)"),
    Option("--umap-per-task", "umap_per_task", "windows sampled per task (default: 200)"),
    Option("--seed", "seed", "seed of the UMAP sampling and embedding (default: 0)"),
    Option(
        "--video",
        "video",
        "re-run a recorded episode of the first RUN and save it as a GIF, STAGE:TASK:EPISODE (stage 1-based; TASK"
        " a name or T<j> for lifelong task j); repeatable",
        repeat=True,
    ),
    Option(
        "--no-video",
        "no_video",
        "skip the films of one failing and one succeeding episode of each method's last stage (mp4, linked "
        "from report.md)",
    ),
)


@dataclass(frozen=True)
class StageCommand:
    """A `pipeline` subcommand's config tree: its schema, named options and bottom layer."""

    schema: type
    options: tuple[Option, ...]
    defaults: Callable[[dict[str, Any]], dict[str, Any]] | None = None

    def add_arguments(self, parser: Any) -> None:
        """The command's ``--config``, ``--set`` and named options."""
        add_config_arguments(parser, self.schema, self.options, self.defaults)

    def from_args(self, args: Any) -> Any:
        """The stage config the parsed command line describes (``pipeline.config_layers.resolve``)."""
        return resolve(self.schema, args, self.options, self.defaults)

    def build(self, values: dict[str, Any], source: str = "pipeline run") -> Any:
        """The stage config of ``values`` (a nested dict of keys of the tree) over the defaults."""
        return build(self.schema, [(source, values)], self.defaults, {o.key: o.flag for o in self.options})


#: The subcommands `pipeline run` composes, by name.
STAGE_COMMANDS = {
    "demos": StageCommand(DemoGenConfig, DEMOS_OPTIONS, demos_defaults),
    "pretrain": StageCommand(PretrainStage, PRETRAIN_OPTIONS, pretrain_preset),
    "encode": StageCommand(EncodeConfig, ENCODE_OPTIONS, encode_defaults),
    "lifelong": StageCommand(LifelongStage, LIFELONG_OPTIONS, lifelong_preset),
    "eval": StageCommand(EvalStage, EVAL_OPTIONS, eval_defaults),
    "report": StageCommand(ReportStage, REPORT_OPTIONS),
}
