"""Digests of demonstrations and pretrained fronts, to tell whether two VMs made the same files.

SHA-256 over each demo file's ``actions`` and over its ``obs/agentview_rgb``, demo by demo in index order (the
first ``--first`` demos, so a larger set compares with a smaller one made with the same seed), and over a
checkpoint's ``state_dict``: each tensor's name then its bytes, sorted by name. docs/policy.md ("Is a front
reproducible?") lists the digests of earlier VMs.

    python bench/digests.py --demos DIR --suite libero_object [--first 10] [--checkpoint RUN/policy.pt ...]
"""

from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import h5py
import numpy as np

from pipeline.demos.schema import demo_index, task_name_of
from train.checkpoint import read_checkpoint

SHORT = 12  # hex digits shown per demo digest


def demo_digests(path: Path, first: int | None) -> tuple[str, str, int]:
    """(actions digest, agent-view frames digest, demos hashed) of one demo file."""
    actions, frames = hashlib.sha256(), hashlib.sha256()
    with h5py.File(path, "r") as f:
        keys = sorted(f["data"].keys(), key=demo_index)[:first]
        for key in keys:
            demo = f["data"][key]
            actions.update(np.ascontiguousarray(demo["actions"][()]).tobytes())
            frames.update(np.ascontiguousarray(demo["obs/agentview_rgb"][()]).tobytes())
    return actions.hexdigest()[:SHORT], frames.hexdigest()[:SHORT], len(keys)


def state_dict_digest(checkpoint: str) -> str:
    """Digest of a checkpoint's weights: names and tensor bytes, sorted by name."""
    state = read_checkpoint(checkpoint)["state_dict"]
    digest = hashlib.sha256()
    for name in sorted(state):
        digest.update(name.encode())
        digest.update(state[name].detach().contiguous().cpu().numpy().tobytes())
    return digest.hexdigest()[:16]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--demos", help="demo directory (DIR/<suite>/<task>_demo.hdf5)")
    parser.add_argument("--suite", default="libero_object")
    parser.add_argument("--first", type=int, default=None, help="hash only the first N demos of each file")
    parser.add_argument("--checkpoint", action="append", default=[], help="a policy checkpoint (repeatable)")
    args = parser.parse_args()
    if args.demos:
        print("| file | demos | actions | agent-view frames |\n|---|---:|---|---|")
        for path in sorted((Path(args.demos) / args.suite).glob("*_demo.hdf5")):
            acts, frames, n = demo_digests(path, args.first)
            print(f"| {task_name_of(path.name)} | {n} | {acts} | {frames} |")
    for checkpoint in args.checkpoint:
        print(f"{checkpoint}: state_dict {state_dict_digest(checkpoint)}")


if __name__ == "__main__":
    main()
