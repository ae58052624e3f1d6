"""Multi-task BC pretraining of the policy on a protocol's base tasks (resumable).

With a frozen backbone (the `cpu` preset) the demos are first encoded once into a backbone store
(``pipeline encode --kind backbone``, resumable) and training reads cached features; with LoRA on the backbone
(the `paper` preset) raw frames are copied into a frames store and the backbone runs in the training loop;
with LoRA on the CLIP text tower (`paper`; `--text-lora-rank 0` turns it off) the language features are
recomputed in every batch.
Writes RUN/policy.pt (atomic, every epoch; config, weights, seed, optimizer/scheduler state) and RUN/loss.png.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from train.config import LOSS_STEPS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--suite", default="libero_object", help="protocol: libero_object, libero_goal, libero_50"
    )
    parser.add_argument(
        "--data",
        required=True,
        help="demo directory (DIR/<suite>/<task>_demo.hdf5) or a LeRobot LIBERO dataset",
    )
    parser.add_argument("--preset", default="cpu", help="policy preset: cpu (default), paper, tiny")
    parser.add_argument("--out", required=True, help="run directory (checkpoint, loss curve, stores)")
    parser.add_argument(
        "--tasks",
        default="",
        help="comma list of base task names or positions 0..5 (default: every base task)",
    )
    parser.add_argument(
        "--store", help="step store to train from (default RUN/backbone.zarr or RUN/frames.zarr)"
    )
    parser.add_argument("--epochs", type=int, help="override the preset's epochs")
    parser.add_argument("--seed", type=int, help="override the preset's seed")
    parser.add_argument("--batch-size", type=int, help="override the preset's batch size")
    parser.add_argument("--max-windows", type=int, help="at most this many windows per epoch")
    parser.add_argument(
        "--clip", help="CLIP model (local directory or cached hub id) for a CLIP preset such as paper"
    )
    parser.add_argument(
        "--text-lora-rank",
        type=int,
        help="LoRA rank on the CLIP text tower (paper preset: 8; 0 = frozen text tower, the ablation)",
    )
    parser.add_argument(
        "--loss-steps", choices=LOSS_STEPS, help="BC loss on the window's last step or on every step"
    )
    parser.add_argument(
        "--proprio-noise",
        type=float,
        help="std (in standard deviations of each dimension) of Gaussian noise on the proprio inputs while"
        " training (default 0: none)",
    )
    parser.add_argument(
        "--gripper-switch-weight",
        type=float,
        help="loss weight of the steps where the demonstrated gripper command flips (default 1: plain mean)",
    )
    parser.add_argument(
        "--gripper-hold-steps",
        type=int,
        help="hold the fingers' proprio at its value at each gripper flip for 0..N steps after it, drawn per"
        " flip and batch (default 0: off)",
    )
    parser.add_argument(
        "--gripper-hold-weight",
        type=float,
        help="loss weight of the steps whose fingers --gripper-hold-steps holds (default 1)",
    )
    parser.add_argument(
        "--state-inputs",
        help="comma list of the proprio parts the state token reads: joint_states, gripper_states, ee_pos"
        " (default joint_states,gripper_states; gripper_states alone leaves the arm's joint angles out)",
    )
    parser.add_argument(
        "--feature-block",
        type=int,
        help="EfficientNet-Lite0 block whose spatial map the front pools (0..15; cpu preset: 10, 8x8 at 128 px;"
        " 4 gives 16x16)",
    )
    parser.add_argument("--workers", type=int, default=None, help="encode worker processes (default: cores)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads for training (default 1)")
    parser.add_argument("--resume", action="store_true", help="continue RUN/policy.pt where it stopped")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")


def main(args: argparse.Namespace) -> int:
    import dataclasses
    import logging

    import torch

    from featurestore.errors import InputError, require
    from featurestore.store import FeatureStore
    from train.config import preset
    from train.pretrain import CHECKPOINT_NAME, pretrain
    from train.protocols import get_protocol, task_name

    log = logging.getLogger(__name__)
    config = preset(args.preset)
    overrides = {
        "epochs": args.epochs,
        "seed": args.seed,
        "batch_size": args.batch_size,
        "max_windows_per_epoch": args.max_windows,
    }
    require(args.threads >= 1, "--threads", ">= 1", args.threads)
    # The options' range checks are PolicyConfig's (train.config.validate, naming each option).
    train = dataclasses.replace(config.train, **{k: v for k, v in overrides.items() if v is not None})
    if args.loss_steps:
        train = dataclasses.replace(train, loss_steps=args.loss_steps)
    if args.proprio_noise is not None:  # PolicyConfig validation names train.proprio_noise if negative
        train = dataclasses.replace(train, proprio_noise=args.proprio_noise)
    if args.gripper_switch_weight is not None:
        train = dataclasses.replace(train, gripper_switch_weight=args.gripper_switch_weight)
    if args.gripper_hold_steps is not None:
        train = dataclasses.replace(train, gripper_hold_steps=args.gripper_hold_steps)
    if args.gripper_hold_weight is not None:
        train = dataclasses.replace(train, gripper_hold_weight=args.gripper_hold_weight)
    config = dataclasses.replace(config, train=train)
    if args.clip:
        if config.vision.backbone != "clip":
            raise InputError(f"--clip: preset {args.preset!r} has no CLIP backbone (use --preset paper)")
        config = dataclasses.replace(config, vision=dataclasses.replace(config.vision, clip_model=args.clip))
    if args.text_lora_rank is not None:  # PolicyConfig validation names language.lora_rank if it cannot apply
        language = dataclasses.replace(config.language, lora_rank=args.text_lora_rank)
        config = dataclasses.replace(config, language=language)
    if args.state_inputs is not None:  # PolicyConfig validation names state.inputs if unknown
        inputs = tuple(part.strip() for part in args.state_inputs.split(",") if part.strip())
        config = dataclasses.replace(config, state=dataclasses.replace(config.state, inputs=inputs))
    if args.feature_block is not None:
        if config.vision.backbone != "efficientnet_lite0":
            raise InputError(f"--feature-block: preset {args.preset!r} has no EfficientNet backbone")
        vision = dataclasses.replace(config.vision, feature_block=args.feature_block)
        config = dataclasses.replace(config, vision=vision)
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    protocol = get_protocol(args.suite)
    base = [task_name(ref) for ref in protocol.base]
    if args.tasks:
        base = [_base_task(t.strip(), base) for t in args.tasks.split(",") if t.strip()]
    if (out / CHECKPOINT_NAME).exists() and not args.resume:  # refused now, not after encoding the demos
        raise InputError(
            f"{out / CHECKPOINT_NAME} exists: pass --resume to continue it or choose another --out"
        )
    store_path = args.store or str(default_step_store(out, config.vision.frozen))
    from pipeline.encode import EncodeConfig, EncoderSpec, default_workers, run_encode

    # a frozen backbone's features are cached once; a LoRA backbone changes in every step, so its frames are
    kind = "backbone" if config.vision.frozen else "frames"
    run_encode(
        EncodeConfig(
            EncoderSpec(
                kind, preset=args.preset, feature_block=args.feature_block if config.vision.frozen else None
            ),
            data=args.data,
            store=store_path,
            suite=args.suite,
            tasks=tuple(base),
            workers=default_workers() if args.workers is None else args.workers,
            demos=protocol.demos,
        )
    )
    store = FeatureStore.open(store_path)
    task_ids = [store.task_id(name) for name in base]
    log.info("training on %d base tasks of %s from %s", len(task_ids), args.suite, store_path)
    result = pretrain(
        config,
        store,
        task_ids,
        out,
        resume=args.resume,
        progress=not args.no_progress,
        meta={"suite": args.suite, "data": str(args.data), "preset": args.preset},
    )
    print(
        f"{result.checkpoint}: {len(result.epoch_losses)} epochs, final mean NLL {result.epoch_losses[-1]:.4f}, "
        f"training wall time {result.wall_s:.0f} s; loss curve {out / 'loss.png'}"
    )
    return 0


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
