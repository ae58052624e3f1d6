"""Benchmark lifelong training: steps/s from store latents (MLR) vs from raw frames through the frozen front (ER).

Same model, same batches, same optimiser; only where the windows come from differs. Reports optimizer steps/s,
the share of step time spent producing the batch (data), and the ratio.

    nice -n 10 .venv/bin/python bench/bench_lifelong.py --store runs/object/latents.zarr \
        --checkpoint runs/object/pretrain/policy.pt --data data/demos --out bench/results/lifelong.md
"""

from __future__ import annotations

import argparse
import shlex
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from featurestore.persist import write_lines_atomic  # noqa: E402
from featurestore.store import FeatureStore  # noqa: E402
from pipeline.raw_frames import HDF5FrameLoader  # noqa: E402
from train.checkpoint import load_checkpoint  # noqa: E402
from train.lifelong.data import LatentWindows, RawFrameWindows  # noqa: E402


def parse() -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--store", required=True)
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--steps", type=int, default=20, help="optimizer steps timed per source")
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--out", default="bench/results/lifelong.md")
    return p.parse_args()


def time_source(name, windows, latent, policy, batches) -> dict[str, float]:
    back = policy.back
    optimizer = torch.optim.AdamW(back.parameters(), lr=1e-4)
    data_s = total_s = 0.0
    for steps in batches:
        start = time.perf_counter()
        H = windows.windows(latent.store.window_index(steps, latent.window))
        actions = latent.actions(steps)
        loaded = time.perf_counter()
        loss = back.nll(H, actions)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        end = time.perf_counter()
        data_s += loaded - start
        total_s += end - start
    return {"source": name, "steps_per_s": len(batches) / total_s, "data_share": data_s / total_s}


def main() -> None:
    args = parse()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    policy, _config, _meta = load_checkpoint(args.checkpoint)
    policy.freeze_front()
    store = FeatureStore.open(args.store)
    latent = LatentWindows(store, policy.config.window)
    with torch.no_grad():
        language = policy.front.language_features([t.instruction for t in store.tasks])
    raw = RawFrameWindows(store, policy.front, HDF5FrameLoader(args.data), language)
    rng = np.random.default_rng(0)
    all_steps = store.steps_of()
    batches = [rng.choice(all_steps, size=args.batch, replace=False) for _ in range(args.steps)]
    state = {k: v.clone() for k, v in policy.back.state_dict().items()}
    results = []
    for name, source in (("latents (MLR)", latent), ("raw frames -> frozen front (ER)", raw)):
        policy.back.load_state_dict(state)
        policy.back.train()
        time_source(name, source, latent, policy, batches[:2])  # warm-up
        results.append(time_source(name, source, latent, policy, batches))
    ratio = results[0]["steps_per_s"] / results[1]["steps_per_s"]
    lines = [
        "# Lifelong training throughput: latents vs raw frames",
        "",
        f"Command: `{' '.join(shlex.quote(a) for a in ['.venv/bin/python', *sys.argv])}`",
        "",
        f"Store `{args.store}` ({store.n_steps} steps), batch {args.batch}, window {policy.config.window}, "
        f"{args.steps} optimizer steps per source, torch threads {args.threads}, 2-core CPU VM.",
        "",
        "| source | optimizer steps/s | share of step time producing the batch |",
        "|---|---:|---:|",
        *[f"| {r['source']} | {r['steps_per_s']:.2f} | {100 * r['data_share']:.1f}% |" for r in results],
        "",
        f"Latent replay trains **{ratio:.1f}x** faster per step than raw replay with the same model and batches.",
        "",
    ]
    write_lines_atomic(args.out, lines)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
