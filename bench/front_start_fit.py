"""How well a pretrained front fits its own demonstrations, by phase of the episode, open loop and without a
simulator: for the first steps, the next steps and the rest, the share of steps whose most likely GMM mode moves
within 60 degrees of the demonstrated translation and has the demonstrated gripper sign.

A front that solves no base task in closed loop although its mean NLL is as low as a good one's can be told
from this (docs/policy.md, "The spread of the comparison recipe's fronts"): it mis-fits the episodes' starts.

    python bench/front_start_fit.py --checkpoint RUN/policy.pt --store RUN/backbone.zarr
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from featurestore.store import FeatureStore  # noqa: E402
from train.checkpoint import load_checkpoint  # noqa: E402
from train.pretrain import StepData, window_tokens  # noqa: E402

PHASES = (
    ("steps 0-9", range(0, 10)),
    ("steps 10-24", range(10, 25)),
    ("steps 25+ (every 5th)", range(25, 10**6, 5)),
)
BATCH = 256
AGREE_COSINE = 0.5  # 60 degrees


def phase_rows(store: FeatureStore, offsets: range) -> np.ndarray:
    """Global rows at ``offsets`` from every committed episode's start (within the episode)."""
    episodes = store.episodes()
    return np.array(
        [int(s) + o for s, n in zip(episodes.start, episodes.length, strict=True) for o in offsets if o < n]
    )


def agreement(policy, data: StepData, store: FeatureStore, rows: np.ndarray, language: torch.Tensor):
    """(translation agreement, gripper-sign agreement) of the most likely mode at ``rows``."""
    moves, grips = [], []
    window = policy.config.window
    for b in range(0, len(rows), BATCH):
        batch = rows[b : b + BATCH]
        with torch.no_grad():
            gmm = policy.back(window_tokens(policy, data, store.window_index(batch, window), language)).gmm
        mean = gmm.means[torch.arange(len(batch)), gmm.logits.argmax(-1)]
        demo = data.actions[batch].float()
        moves.append(torch.nn.functional.cosine_similarity(mean[:, :3], demo[:, :3], dim=-1) > AGREE_COSINE)
        grips.append(torch.sign(mean[:, 6]) == torch.sign(demo[:, 6]))
    return float(torch.cat(moves).float().mean()), float(torch.cat(grips).float().mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, help="a pretrained policy (RUN/policy.pt)")
    parser.add_argument("--store", required=True, help="the step store it was pretrained on")
    args = parser.parse_args()
    torch.set_num_threads(1)
    policy, _, _ = load_checkpoint(args.checkpoint)
    store = FeatureStore.open(args.store, mode="r")
    data = StepData(store, sorted({int(t) for t in store.episodes().task_id}), policy.config.window)
    with torch.no_grad():
        language = policy.front.language_features([t.instruction for t in store.tasks]).float()
    print(
        f"{args.checkpoint} on {args.store}\n\n| phase | steps | translation agrees | gripper sign agrees |"
    )
    print("|---|---:|---:|---:|")
    for name, offsets in PHASES:
        rows = phase_rows(store, offsets)
        move, grip = agreement(policy, data, store, rows, language)
        print(f"| {name} | {len(rows)} | {move:.3f} | {grip:.3f} |")


if __name__ == "__main__":
    main()
