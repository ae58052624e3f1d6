"""How well a pretrained front fits its own demonstrations, by phase of the episode, open loop and without a
simulator (``train.start_fit``, the measure the pretraining gate reads): a table per checkpoint.

    python bench/front_start_fit.py --checkpoint RUN/policy.pt --store RUN/backbone.zarr
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from featurestore.store import FeatureStore  # noqa: E402
from train.checkpoint import load_checkpoint  # noqa: E402
from train.pretrain import StepData  # noqa: E402
from train.start_fit import gate_value, start_fit  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, help="a pretrained policy (RUN/policy.pt)")
    parser.add_argument("--store", required=True, help="the step store it was pretrained on")
    args = parser.parse_args()
    torch.set_num_threads(1)
    policy, _, state = load_checkpoint(args.checkpoint)
    store = FeatureStore.open(args.store, mode="r")
    data = StepData(store, [int(t) for t in state["task_ids"]], policy.config.window)
    fits = start_fit(policy, data)
    print(
        f"{args.checkpoint} on {args.store}\n\n| phase | steps | translation agrees | gripper sign agrees |"
    )
    print("|---|---:|---:|---:|")
    for fit in fits:
        print(f"| {fit.phase} | {fit.steps} | {fit.translation:.3f} | {fit.gripper:.3f} |")
    print(f"\ngate value (the lower of the first phase's two): {gate_value(fits):.3f}")


if __name__ == "__main__":
    main()
