"""Benchmark the frozen EfficientNet-Lite0 backbone: ms per 128x128 image, from the plain network to the one
the policy runs (channels-last layout, batch norms folded into the convolutions, chunks of 8 images).

The backbone runs over every frame in `pipeline encode`, in every raw-replay batch of ER and at every rollout
step of `pipeline eval`, so its per-image cost bounds all three. Variants are timed interleaved (A, B, C, ...)
so that load from other jobs affects all alike; the median over repeats is reported.

    .venv/bin/python bench/bench_backbone.py --out bench/results/backbone.md
"""

from __future__ import annotations

import argparse
import os
import shlex
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from featurestore.persist import write_lines_atomic  # noqa: E402
from train.config import PRESETS  # noqa: E402
from train.policy.efficientnet_lite import fold_batch_norm, load_pretrained_lite0  # noqa: E402
from train.policy.vision import EfficientNetBackbone  # noqa: E402

Variant = Callable[[torch.Tensor], torch.Tensor]  # uint8 images [B, H, W, 3] -> feature maps


def parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", default="1,2,8,32,64", help="batch sizes to time")
    p.add_argument("--threads", default="1", help="torch thread counts to time")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default="bench/results/backbone.md")
    return p.parse_args()


def variants() -> dict[str, Variant]:
    """Each step of the way from the plain network to the shipped backbone, on the same preprocessing."""
    vision = PRESETS["cpu"].vision
    backbone = EfficientNetBackbone(vision)
    plain = load_pretrained_lite0()
    channels_last = load_pretrained_lite0().to(memory_format=torch.channels_last)
    folded = fold_batch_norm(channels_last).to(memory_format=torch.channels_last)

    def run(net: torch.nn.Module, layout: torch.memory_format) -> Variant:
        def call(images: torch.Tensor) -> torch.Tensor:
            x = EfficientNetBackbone.preprocess(images, vision).contiguous(memory_format=layout)
            return net.features(x, vision.feature_block)

        return call

    return {
        "plain (NCHW)": run(plain, torch.contiguous_format),
        "channels-last": run(channels_last, torch.channels_last),
        "+ folded batch norm": run(folded, torch.channels_last),
        f"+ chunks of {EfficientNetBackbone.CPU_CHUNK} (shipped)": backbone,
    }


def ms_per_image(variant: Variant, images: torch.Tensor) -> float:
    start = time.perf_counter()
    with torch.inference_mode():
        variant(images)
    return (time.perf_counter() - start) / len(images) * 1000


def main() -> None:
    args = parse()
    size = PRESETS["cpu"].vision.image_size
    nets = variants()
    names = list(nets)
    rows = []
    for threads in (int(t) for t in args.threads.split(",")):
        torch.set_num_threads(threads)
        for batch in (int(b) for b in args.batches.split(",")):
            images = torch.randint(0, 256, (batch, size, size, 3), dtype=torch.uint8)
            times: dict[str, list[float]] = {name: [] for name in names}
            for _ in range(args.repeats + 1):  # first round is warm-up
                for name, variant in nets.items():
                    times[name].append(ms_per_image(variant, images))
            medians = [statistics.median(times[name][1:]) for name in names]
            rows.append((threads, batch, medians))
            print(f"threads {threads} batch {batch}: " + ", ".join(f"{m:.1f}" for m in medians) + " ms/image")
    with torch.inference_mode():
        images = torch.randint(0, 256, (20, size, size, 3), dtype=torch.uint8)
        reference = nets[names[0]](images)
        diffs = [float((nets[name](images) - reference).abs().max()) for name in names[1:]]
    lines = [
        "# Frozen backbone: ms per image, plain network to the shipped one",
        "",
        f"Command: `{' '.join(shlex.quote(a) for a in ['.venv/bin/python', *sys.argv])}`",
        "",
        f"EfficientNet-Lite0 cut after block {PRESETS['cpu'].vision.feature_block}, {size}x{size} input (`cpu` "
        f"preset), uint8 images in, 2-core CPU VM, median of {args.repeats} interleaved repeats; load average "
        f"{os.getloadavg()[0]:.1f} at the end (above 0 means other jobs shared the cores).",
        "",
        "| torch threads | batch | " + " | ".join(f"{n} ms/image" for n in names) + " | shipped vs plain |",
        "|---:|---:|" + "---:|" * (len(names) + 1),
        *[
            f"| {t} | {b} | " + " | ".join(f"{m:.2f}" for m in ms) + f" | {ms[0] / ms[-1]:.2f}x |"
            for t, b, ms in rows
        ],
        "",
        "Largest difference from the plain network's features (20 images): "
        + ", ".join(f"{name} {d:.1e}" for name, d in zip(names[1:], diffs, strict=True))
        + ".",
        "",
    ]
    write_lines_atomic(args.out, lines)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
