"""Multi-task BC pretraining of the policy on a protocol's base tasks (resumable).

With a frozen backbone (the `cpu` preset) the demos are first encoded once into a backbone store
(``pipeline encode --kind backbone``, resumable) and training reads cached features; with LoRA on the backbone
(the `paper` preset) raw frames are copied into a frames store and the backbone runs in the training loop;
with LoRA on the CLIP text tower (`paper`; `--text-lora-rank 0` turns it off) the language features are
recomputed in every batch.
Writes RUN/policy.pt (atomic, every epoch; config, weights, seed, optimizer/scheduler state) and RUN/loss.png;
with the start-fit gate (``--start-fit-min``, the cpu preset's 0.95) a front that mis-fits its demonstrations'
first steps is set aside in RUN/rejected/ and trained again from another seed (``train.pretrain_attempts``),
every attempt's fit in RUN/start_fit.json.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from pipeline.configs import PretrainStage
    from pipeline.encoders import EncoderSpec
    from train.config import PolicyConfig


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from pipeline.configs import STAGE_COMMANDS

    STAGE_COMMANDS["pretrain"].add_arguments(parser)


def stage_config(args: argparse.Namespace) -> PretrainStage:
    """The run's ``PretrainStage``: the policy preset, ``--config``, the flags, ``--set``; the values'
    checks are ``PretrainStage``'s and ``PolicyConfig``'s (``train.config.validate``), before anything is
    written."""
    from featurestore.errors import InputError
    from pipeline.configs import STAGE_COMMANDS

    stage = STAGE_COMMANDS["pretrain"].from_args(args)
    if (
        getattr(args, "policy.vision.feature_block") is not None
        and stage.policy.vision.backbone != "efficientnet_lite0"
    ):
        raise InputError(f"--feature-block: preset {stage.preset!r} has no EfficientNet backbone")
    return stage


def main(args: argparse.Namespace) -> int:
    run_pretrain(stage_config(args))
    return 0


def run_pretrain(stage: PretrainStage) -> Path:
    """Encode ``stage``'s base-task demos into its step store (resumable) and pretrain the policy on them;
    returns the checkpoint. The resolved config is written to OUT/config.yaml when pretraining ends."""
    import logging

    import torch

    from featurestore.errors import InputError
    from featurestore.store import FeatureStore
    from pipeline.config_layers import CONFIG_FILE, write_config
    from pipeline.encode import EncodeConfig, default_workers, finished_store, run_encode
    from train.pretrain import CHECKPOINT_NAME
    from train.pretrain_attempts import RECORD_NAME, pretrain_gated
    from train.protocols import get_protocol, task_name

    log = logging.getLogger(__name__)
    config = stage.policy
    torch.set_num_threads(stage.threads)
    out = Path(stage.out)
    protocol = get_protocol(stage.suite)
    base = [task_name(ref) for ref in protocol.base]
    if stage.tasks:
        base = [_base_task(t, base) for t in stage.tasks]
    if (out / CHECKPOINT_NAME).exists() and not stage.resume:  # refused now, not after encoding the demos
        raise InputError(
            f"{out / CHECKPOINT_NAME} exists: pass --resume to continue it or choose another --out"
        )
    # A frozen backbone's features are cached once; a LoRA backbone changes in every step, so its frames are.
    frozen = config.vision.frozen
    store_path = stage.store or str(default_step_store(out, frozen))
    encode = EncodeConfig(
        step_encoder(stage.preset, config),
        data=stage.data,
        store=store_path,
        suite=stage.suite,
        tasks=tuple(base),
        workers=default_workers() if stage.workers is None else stage.workers,
        demos=protocol.demos,
    )
    store = finished_store(encode)  # a finished store is only read: one-front-per-seed runs share it
    if store is None:
        run_encode(encode)
        store = FeatureStore.open(store_path)
    task_ids = [store.task_id(name) for name in base]
    log.info("training on %d base tasks of %s from %s", len(task_ids), stage.suite, store_path)
    result = pretrain_gated(
        config,
        store,
        task_ids,
        out,
        resume=stage.resume,
        progress=not stage.no_progress,
        meta={"suite": stage.suite, "data": str(stage.data), "preset": stage.preset},
    )
    write_config(stage, out / CONFIG_FILE)
    gated = f"; start fit {out / RECORD_NAME}" if config.train.start_fit_min > 0 else ""
    print(
        f"{result.checkpoint}: {len(result.epoch_losses)} epochs, final mean NLL {result.epoch_losses[-1]:.4f}, "
        f"training wall time {result.wall_s:.0f} s; loss curve {out / 'loss.png'}; settings {out / CONFIG_FILE}"
        f"{gated}"
    )
    return result.checkpoint


def step_encoder(preset: str, policy: PolicyConfig) -> EncoderSpec:
    """What pretraining's step store holds: a frozen backbone's cached features, else the frames a LoRA
    backbone reads."""
    from pipeline.encoders import EncoderSpec

    if policy.vision.frozen:
        return EncoderSpec("backbone", preset=preset, feature_block=policy.vision.feature_block)
    return EncoderSpec("frames", preset=preset)


def default_step_store(out: Path, frozen_backbone: bool) -> Path:
    """Pretraining's step store in its run directory: cached backbone features of a frozen backbone, else the
    frames a LoRA backbone reads."""
    return out / ("backbone.zarr" if frozen_backbone else "frames.zarr")


def _base_task(wanted: str, base: list[str]) -> str:
    from featurestore.errors import InputError

    if wanted.isdigit() and int(wanted) < len(base):
        return base[int(wanted)]
    if wanted in base:
        return wanted
    raise InputError(f"--tasks: {wanted!r} is neither a base task name nor a position 0..{len(base) - 1}")
