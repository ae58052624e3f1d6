"""Encode demonstrations into a feature store with the frozen front (dask job, resumable).

--kind latents: the M tokens of a pretrained policy's front per step (--checkpoint), for lifelong training.
--kind backbone: cached backbone features + proprio + actions for pretraining (--preset or --checkpoint), or
  for the lifelong algorithms that train the front (sequential, er: --input-store of `pipeline lifelong`).
--kind frames: raw frames + proprio + actions (no encoder), the input store of a LoRA backbone.
Each frame is encoded once; episodes are committed to the index after their data, so a re-run resumes.
Per task the first N demos in demo-key order are encoded: by default the protocol's counts (every base demo,
10 per lifelong task: the paper's), recorded in the store; a re-run with other counts is refused.
"""

from __future__ import annotations

import argparse

from train.protocols import DemoCounts


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--kind", choices=("latents", "backbone", "frames"), default="latents")
    parser.add_argument("--checkpoint", help="pretrained policy checkpoint (required for --kind latents)")
    parser.add_argument("--preset", help="policy preset for --kind backbone without a checkpoint (e.g. cpu)")
    parser.add_argument(
        "--data",
        required=True,
        help="demo directory (DIR/<suite>/<task>_demo.hdf5) or a LeRobot LIBERO dataset",
    )
    parser.add_argument("--store", required=True, help="output store path or URL")
    parser.add_argument(
        "--suite", default="libero_object", help="protocol: libero_object, libero_goal, libero_50"
    )
    parser.add_argument(
        "--tasks", default="", help="comma list of task names or protocol positions (default all)"
    )
    parser.add_argument(
        "--workers", type=int, default=None, help="worker processes (default: cores; 0 or 1: in this process)"
    )
    parser.add_argument(
        "--backbone-store",
        action="append",
        default=[],
        help="--kind latents: a backbone store of the same frozen backbone (e.g. pretraining's RUN/backbone.zarr) "
        "whose cached features are used for the demos it holds, instead of running the backbone on their frames "
        "(repeatable)",
    )
    parser.add_argument("--scheduler", help="dask scheduler address (default: a LocalCluster)")
    parser.add_argument("--batch", type=int, default=32, help="frames per encoder call")
    parser.add_argument("--torch-threads", type=int, default=1, help="torch threads per worker")
    for split in ("base", "lifelong"):
        default = DemoCounts().of(split)
        parser.add_argument(
            f"--demos-{split}",
            type=demo_count,
            help=f"demos per {split} task, the first N of each file, or 'all' (default: the protocol's, "
            f"{'all' if default is None else default})",
        )


def demo_count(text: str) -> int | str:
    """A demo count option's value: ``N`` or ``"all"``."""
    if text == "all":
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number or 'all', got {text!r}") from None


def resolve_count(value: int | str | None, default: int | None) -> int | None:
    """A parsed demo count: not given -> ``default``, ``"all"`` -> None (every demo), ``N`` -> N."""
    if value is None:
        return default
    return None if value == "all" else int(value)


def main(args: argparse.Namespace) -> int:
    from featurestore.verify import summary
    from train.protocols import get_protocol

    protocol = get_protocol(args.suite).demos
    demos = DemoCounts(
        base=resolve_count(args.demos_base, protocol.base),
        lifelong=resolve_count(args.demos_lifelong, protocol.lifelong),
    )
    tasks = tuple(t.strip() for t in args.tasks.split(",") if t.strip())
    store = _encode(args, demos, tasks)
    info = summary(store)
    print(
        f"{args.store}: {info['episodes']} episodes, {info['steps']} steps, "
        f"{info['stored_bytes_per_step']:.0f} stored bytes/step, {info['total_stored_bytes'] / 2**20:.1f} MiB"
    )
    return 0


def _encode(args: argparse.Namespace, demos: DemoCounts, tasks: tuple[str, ...]):
    from pipeline.encode import EncodeConfig, EncoderSpec, default_workers, run_encode

    config = EncodeConfig(
        encoder=EncoderSpec(args.kind, args.checkpoint, args.preset, args.batch, args.torch_threads),
        data=args.data,
        store=args.store,
        suite=args.suite,
        tasks=tasks,
        workers=default_workers() if args.workers is None else args.workers,
        scheduler=args.scheduler,
        demos=demos,
        backbone_stores=tuple(args.backbone_store),
    )
    return run_encode(config)
