"""The config trees of the stage commands, their flags' short aliases and bottom layers (``pipeline.config_layers``).

Each command's tree is a frozen dataclass: where its inputs and outputs are, what it may use of the machine,
and the domain config it runs (``DemoGenConfig``; ``PolicyConfig`` inside ``PretrainStage``; ``EncodeConfig``;
``LifelongConfig`` inside ``LifelongStage``; ``EvalConfig`` inside ``EvalStage``; ``ReportStage``). Every leaf
is a flag named by its dotted key, documented by the field (``pipeline.schema_flags``); an alias is a short
name of one of them. ``STAGE_COMMANDS`` maps each command to its tree, aliases and bottom layer: the CLI
resolves a command line with it, `pipeline run` builds each stage's tree with it (docs/configuration.md).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Any, Literal

from eval.plan import EvalConfig
from featurestore.errors import InputError, require
from featurestore.persist import to_dict
from pipeline.config_layers import ConfigCommand
from pipeline.demos.generate import DemoGenConfig
from pipeline.encode import EncodeConfig
from pipeline.schema_flags import SET_NONE
from train.config import PolicyConfig
from train.lifelong.algorithms import config_subtrees
from train.lifelong.config import LIFELONG_PRESETS, LifelongConfig


@dataclass(frozen=True)
class PretrainStage:
    """`pipeline pretrain`: multi-task BC on a protocol's base tasks."""

    data: str  # demo directory (DIR/<suite>/<task>_demo.hdf5) or a LeRobot LIBERO dataset
    out: str  # run directory: checkpoint, loss curve, step store
    suite: str = "libero_object"  # protocol: libero_object, libero_goal, libero_50
    #: the policy preset the tree starts from, of train.config.PRESETS: cpu (default), paper, tiny
    preset: str = "cpu"
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    tasks: tuple[str, ...] = ()  # base task names or positions 0..5 (default: every base task)
    #: the step store trained from (default: OUT/backbone.zarr, or OUT/frames.zarr for a LoRA backbone)
    store: str | None = None
    workers: int | None = None  # encode worker processes (default: the machine's cores)
    threads: int = 1  # torch threads for training (default: 1)
    resume: bool = False  # continue OUT/policy.pt where it stopped
    no_progress: bool = False  # no progress bars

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
PRETRAIN_ALIASES = {
    "--epochs": f"{_TRAIN}.epochs",
    "--seed": f"{_TRAIN}.seed",
    "--batch-size": f"{_TRAIN}.batch_size",
    "--max-windows": f"{_TRAIN}.max_windows_per_epoch",
    "--clip": "policy.vision.clip_model",
    "--text-lora-rank": "policy.language.lora_rank",
    "--loss-steps": f"{_TRAIN}.loss_steps",
    "--proprio-noise": f"{_TRAIN}.proprio_noise",
    "--gripper-switch-weight": f"{_TRAIN}.gripper_switch_weight",
    "--gripper-hold-steps": f"{_TRAIN}.gripper_hold_steps",
    "--gripper-hold-weight": f"{_TRAIN}.gripper_hold_weight",
    "--start-fit-min": f"{_TRAIN}.start_fit_min",
    "--reseeds": f"{_TRAIN}.reseeds",
    "--state-inputs": "policy.state.inputs",
    "--feature-block": "policy.vision.feature_block",
    "--no-progress": "no_progress",
}


@dataclass(frozen=True)
class LifelongStage:
    """`pipeline lifelong`: the lifelong stages of a protocol, trained from a latent store."""

    store: str  # latent store written by `pipeline encode`
    checkpoint: str  # the pretrained policy checkpoint
    out: str  # run directory
    #: the lifelong preset the tree starts from, of LIFELONG_PRESETS: cpu (default), paper, tiny
    preset: str = "cpu"
    lifelong: LifelongConfig = field(default_factory=LifelongConfig)
    #: demo directory (raw frames: er_frozen's replay, the size of er's and er_frozen's buffer)
    data: str | None = None
    #: for sequential and er (the front trains): the front's inputs for the lifelong tasks' demos, a backbone
    #: store (pipeline encode --kind backbone --checkpoint CKPT), or a frames store with a LoRA backbone (--kind
    #: frames)
    input_store: str | None = None
    #: LIBERO names of the protocol tasks to keep (default: all): base and lifelong tasks left out are dropped,
    #: with the stages they leave empty
    tasks: tuple[str, ...] = ()
    stages: int | None = None  # train only the first N stages (after --tasks)
    threads: int = 1  # torch threads for training (default: 1)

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


_SELECTION = "lifelong.selection"
LIFELONG_ALIASES = {
    "--algo": "lifelong.algo",
    "--suite": "lifelong.suite",
    "--seed": "lifelong.seed",
    "--input-store": "input_store",
    "--epochs": "lifelong.epochs",
    "--batch-size": "lifelong.batch_size",
    "--lr": "lifelong.lr",
    "--loss-steps": "lifelong.loss_steps",
    "--replay-p": "lifelong.replay_probability",
    "--batch-mix": "lifelong.batch_mix",
    "--replay-share": "lifelong.replay_share",
    "--gripper-hold-steps": "lifelong.gripper_hold_steps",
    "--gripper-hold-weight": "lifelong.gripper_hold_weight",
    "--keep": f"{_SELECTION}.rule",
    "--validate-every": f"{_SELECTION}.validate_every",
    "--validate-from": f"{_SELECTION}.validate_from",
    "--validate-episodes": f"{_SELECTION}.validate_episodes",
    "--validate-max-steps": f"{_SELECTION}.validate_max_steps",
    # each algorithm's own (``config_aliases``: IFA's --alpha, EWC's --ewc-lambda, ...)
    **{
        flag: f"lifelong.{subtree.key}.{key}"
        for subtree in config_subtrees()
        for flag, key in subtree.aliases.items()
    },
}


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


ENCODE_ALIASES = {
    "--kind": "encoder.kind",
    "--checkpoint": "encoder.checkpoint",
    "--preset": "encoder.preset",
    "--backbone-store": "backbone_stores",
    "--batch": "encoder.batch",
    "--torch-threads": "encoder.torch_threads",
    "--demos-base": "demos.base",
    "--demos-lifelong": "demos.lifelong",
}
#: ``--demos-base`` / ``--demos-lifelong`` also take ``all``: every demo of a file.
ENCODE_PARSERS = {"demos.base": demo_count, "demos.lifelong": demo_count}


@dataclass(frozen=True)
class EvalStage:
    """`pipeline eval`: rollouts of every stage of a lifelong run, or of one checkpoint."""

    run: str | None = None  # lifelong run directory (train.lifelong.rundir layout)
    #: a policy checkpoint (e.g. the pretrain checkpoint), evaluated on --suite's tasks
    checkpoint: str | None = None
    #: the protocol of --checkpoint: libero_object, libero_goal, libero_50 (a run records its own)
    suite: str | None = None
    eval: EvalConfig = field(default_factory=EvalConfig)
    only: tuple[str, ...] = ()  # task names: evaluate only these of the chosen tasks (default: all of them)
    scheduler: str | None = None  # dask scheduler address: run the episodes on that cluster
    #: render level of detail (default: the one the policy's training frames were rendered at)
    lod: Literal["fast", "full"] | None = None
    out: str | None = None  # output directory (default: RUN/eval, or CKPT_DIR/eval_<ckpt name>)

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


EVAL_ALIASES = {
    "--tasks": "eval.tasks",
    "--cells": "eval.cells",
    "--episodes": "eval.episodes",
    "--workers": "eval.workers",
    "--batch": "eval.batch",
    "--max-steps": "eval.max_steps",
    "--seed": "eval.seed",
    "--mode": "eval.mode",
    "--env-cache": "eval.env_cache",
    "--render-lod": "lod",
}


def demos_defaults(given: dict[str, Any]) -> dict[str, Any]:
    """The bottom layer of a ``DemoGenConfig``: every task of the suite that has a scripted expert."""
    return {"tasks": ["all"]}


DEMOS_ALIASES = {
    "--per-task": "per_task",
    "--per-task-lifelong": "per_task_lifelong",
    "--init-offset": "init_offset",
    "--max-steps": "max_steps",
    "--multisamples": "env.render.multisamples",
    "--render-lod": "env.render.lod",
    "--push-rate": "push.rate",
    "--push-magnitude": "push.magnitude",
}


@dataclass(frozen=True)
class ReportStage:
    """`pipeline report`: tables, plots and statistics of evaluated lifelong runs."""

    runs: tuple[str, ...]  # evaluated lifelong run directories
    out: str = "report"  # output directory (default: ./report)
    no_umap: bool = False  # skip the UMAP plot
    #: run whose decoder embeds the latents (default: the first run whose front is frozen)
    umap_run: str | None = None
    umap_stage: int | None = None  # stage (1-based) whose decoder is used (default: the last)
    umap_store: str | None = None  # latent store (default: the store recorded in the run)
    umap_per_task: int = 200  # windows sampled per task (default: 200)
    seed: int = 0  # seed of the UMAP sampling and embedding (default: 0)
    #: re-run a recorded episode of the first run and save it as a GIF, STAGE:TASK:EPISODE (stage 1-based;
    #: TASK a name or T<j> for lifelong task j); repeatable
    video: tuple[str, ...] = ()
    #: skip the films of one failing and one succeeding episode of each method's last stage (mp4, linked from
    #: report.md; eval.films)
    no_video: bool = False

    def __post_init__(self) -> None:
        require(len(self.runs) > 0, "RUN", "at least one run directory", list(self.runs))
        if self.umap_stage is not None and self.umap_stage < 1:
            raise InputError(f"--umap-stage is 1-based, got {self.umap_stage}")
        require(self.umap_per_task >= 1, "--umap-per-task", ">= 1", self.umap_per_task)
        require(self.seed >= 0, "--seed", ">= 0", self.seed)


REPORT_ALIASES = {
    "runs": "runs",
    "--no-umap": "no_umap",
    "--umap-run": "umap_run",
    "--umap-stage": "umap_stage",
    "--umap-store": "umap_store",
    "--umap-per-task": "umap_per_task",
    "--no-video": "no_video",
}


#: The subcommands `pipeline run` composes, by name.
STAGE_COMMANDS = {
    "demos": ConfigCommand(DemoGenConfig, DEMOS_ALIASES, demos_defaults),
    "pretrain": ConfigCommand(PretrainStage, PRETRAIN_ALIASES, pretrain_preset),
    "encode": ConfigCommand(EncodeConfig, ENCODE_ALIASES, encode_defaults, ENCODE_PARSERS),
    "lifelong": ConfigCommand(LifelongStage, LIFELONG_ALIASES, lifelong_preset),
    "eval": ConfigCommand(EvalStage, EVAL_ALIASES, eval_defaults),
    "report": ConfigCommand(ReportStage, REPORT_ALIASES),
}
