"""The config trees of the training stages and their named command-line options (``pipeline.config_layers``).

Each stage is a frozen dataclass: where its inputs and outputs are, what it may use of the machine, and the
domain config it runs (``PolicyConfig`` for pretraining, ``LifelongConfig`` for the lifelong stages). A named
option is a shorthand for one key of the tree; every key can also be set with ``--set`` or in ``--config``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any

from featurestore.errors import InputError, require
from featurestore.persist import to_dict
from pipeline.config_layers import Option
from train.config import PolicyConfig
from train.lifelong.config import LIFELONG_PRESETS, LifelongConfig

SUITE_HELP = "protocol: libero_object, libero_goal, libero_50"
THREADS_HELP = "torch threads for training (default 1)"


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


def pretrain_preset(name: str) -> dict[str, Any]:
    """The preset layer of a ``PretrainStage``: the named policy preset."""
    from train.config import preset

    return {"policy": to_dict(preset(name))}


_TRAIN = "policy.train"
PRETRAIN_OPTIONS = (
    Option("--data", "data", "demo directory (DIR/<suite>/<task>_demo.hdf5) or a LeRobot LIBERO dataset"),
    Option("--out", "out", "run directory (checkpoint, loss curve, stores)"),
    Option("--suite", "suite", SUITE_HELP),
    Option("--preset", "preset", "policy preset: cpu (default), paper, tiny"),
    Option("--tasks", "tasks", "comma list of base task names or positions 0..5 (default: every base task)"),
    Option("--store", "store", "step store to train from (default RUN/backbone.zarr or RUN/frames.zarr)"),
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
        " (default 0: none)",
    ),
    Option(
        "--gripper-switch-weight",
        f"{_TRAIN}.gripper_switch_weight",
        "loss weight of the steps where the demonstrated gripper command flips (default 1: plain mean)",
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
        "--state-inputs",
        "policy.state.inputs",
        "comma list of the proprio parts the state token reads: joint_states, gripper_states, ee_pos (default"
        " joint_states,gripper_states; gripper_states alone leaves the arm's joint angles out)",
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


def lifelong_preset(name: str) -> dict[str, Any]:
    """The preset layer of a ``LifelongStage``: the named lifelong preset."""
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
        Option("--seed", "lifelong.seed", "seed of the run (default 0)"),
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
            "comma-separated LIBERO names of the protocol tasks to keep (default all): base and lifelong tasks "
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
        Option("--alpha", "lifelong.ifa.alpha", "IFA margin scale (default per suite: 0.3 / 0.7 / 0.1)"),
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
    )


LIFELONG_OPTIONS = _lifelong_options()
