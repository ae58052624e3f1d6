"""Benchmark the frozen EfficientNet-Lite0 backbone: ms per 128x128 image, default vs channels-last layout.

The backbone runs over every frame in `pipeline encode`, in every raw-replay batch of ER and at every rollout
step of `pipeline eval`, so its per-image cost bounds all three. Layouts are timed interleaved (A, B, A, B, ...)
so that load from other jobs affects both alike; the median over repeats is reported.

    .venv/bin/python bench/bench_backbone.py --out bench/results/backbone.md
"""

from __future__ import annotations

import argparse
import os
import shlex
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from featurestore.persist import write_lines_atomic  # noqa: E402
from train.config import PRESETS  # noqa: E402
from train.policy.efficientnet_lite import load_pretrained_lite0  # noqa: E402

LAYOUTS = {"default (NCHW)": torch.contiguous_format, "channels-last (NHWC)": torch.channels_last}


def parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", default="1,64", help="batch sizes to time")
    p.add_argument("--threads", default="1,2", help="torch thread counts to time")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default="bench/results/backbone.md")
    return p.parse_args()


def ms_per_image(net: torch.nn.Module, x: torch.Tensor, block: int) -> float:
    start = time.perf_counter()
    with torch.inference_mode():
        net.features(x, block)
    return (time.perf_counter() - start) / len(x) * 1000


def main() -> None:
    args = parse()
    vision = PRESETS["cpu"].vision
    nets = {name: load_pretrained_lite0().to(memory_format=fmt) for name, fmt in LAYOUTS.items()}
    rows = []
    for threads in (int(t) for t in args.threads.split(",")):
        torch.set_num_threads(threads)
        for batch in (int(b) for b in args.batches.split(",")):
            x = torch.rand(batch, 3, vision.image_size, vision.image_size)
            inputs = {name: x.contiguous(memory_format=fmt) for name, fmt in LAYOUTS.items()}
            times: dict[str, list[float]] = {name: [] for name in LAYOUTS}
            for _ in range(args.repeats + 1):  # first round is warm-up
                for name, net in nets.items():
                    times[name].append(ms_per_image(net, inputs[name], vision.feature_block))
            medians = {name: statistics.median(t[1:]) for name, t in times.items()}
            rows.append((threads, batch, *medians.values()))
            print(
                f"threads {threads} batch {batch}: "
                + ", ".join(f"{k} {v:.1f} ms" for k, v in medians.items())
            )
    with torch.inference_mode():
        x = torch.rand(8, 3, vision.image_size, vision.image_size)
        a, b = (
            nets[n].features(x.contiguous(memory_format=f), vision.feature_block) for n, f in LAYOUTS.items()
        )
    names = list(LAYOUTS)
    lines = [
        "# Frozen backbone: ms per image, default vs channels-last layout",
        "",
        f"Command: `{' '.join(shlex.quote(a) for a in ['.venv/bin/python', *sys.argv])}`",
        "",
        f"EfficientNet-Lite0 cut after block {vision.feature_block}, {vision.image_size}x{vision.image_size} "
        f"input (`cpu` preset), 2-core CPU VM, median of {args.repeats} interleaved repeats; load average "
        f"{os.getloadavg()[0]:.1f} at the end (above 0 means other jobs shared the cores).",
        "",
        f"| torch threads | batch | {names[0]} ms/image | {names[1]} ms/image | speed-up |",
        "|---:|---:|---:|---:|---:|",
        *[f"| {t} | {b} | {x:.1f} | {y:.1f} | {x / y:.2f}x |" for t, b, x, y in rows],
        "",
        f"Largest difference between the two layouts' features: {float((a - b).abs().max()):.1e}.",
        "",
    ]
    write_lines_atomic(args.out, lines)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
