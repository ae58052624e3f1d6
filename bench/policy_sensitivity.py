"""Does a policy look? Open loop on its own training demonstrations, per task: the actions for demo_0 with its
own frames and proprio, with demo_1's frames at the same steps, and with demo_1's proprio, against how much the
two demonstrations' expert actions differ. Writes bench/results/policy_sensitivity.md.

    .venv/bin/python bench/policy_sensitivity.py --checkpoint RUN/policy.pt --data DIR [--suite S] [--steps 100]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eval.rollout import PolicyRunner  # noqa: E402
from featurestore.persist import write_lines_atomic  # noqa: E402
from pipeline.demos.sources import find_demo_files, open_demo_file  # noqa: E402
from train.checkpoint import load_checkpoint  # noqa: E402
from train.config import PROPRIO_PARTS  # noqa: E402

FRAMES = ("agentview_rgb", "eye_in_hand_rgb")
PROPRIO = tuple(PROPRIO_PARTS)  # every part a front can read, so a swap covers whichever it reads
OBS_KEYS = (*FRAMES, *PROPRIO)


def open_loop(policy, window: int, instruction: str, obs: dict[str, np.ndarray], steps: int) -> np.ndarray:
    runner = PolicyRunner(policy, window)
    runner.start(instruction)
    return np.array([runner.act({k: v[t] for k, v in obs.items()}) for t in range(steps)])


def xyz_diff(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a[:, :3] - b[:, :3]).mean())


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--data", required=True, help="the demo directory the checkpoint was trained on")
    parser.add_argument("--suite", default="libero_object")
    parser.add_argument("--steps", type=int, default=100, help="first steps of each demo compared")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "policy_sensitivity.md"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    policy, config, _ = load_checkpoint(args.checkpoint)
    policy_tasks = _trained_tasks(args.checkpoint)
    names = set(policy_tasks)
    rows = []
    for name, path in find_demo_files(args.data, args.suite).items():
        if name not in names:
            continue
        demo_file = open_demo_file(path)
        instruction = demo_file.problem_info["language_instruction"]
        a, b = (demo_file.demo(k, OBS_KEYS) for k in demo_file.demo_keys[:2])
        n = min(len(a.actions), len(b.actions), args.steps)
        own = open_loop(policy, config.window, instruction, a.obs, n)
        frames = open_loop(policy, config.window, instruction, {**a.obs, **{k: b.obs[k] for k in FRAMES}}, n)
        proprio = open_loop(
            policy, config.window, instruction, {**a.obs, **{k: b.obs[k] for k in PROPRIO}}, n
        )
        rows.append(
            f"| {name} | {xyz_diff(own, a.actions[:n]):.3f} | {xyz_diff(a.actions[:n], b.actions[:n]):.3f} "
            f"| {xyz_diff(own, frames):.3f} | {xyz_diff(own, proprio):.3f} |"
        )
        print(rows[-1], flush=True)
    lines = [
        "# Policy sensitivity to its inputs (bench/policy_sensitivity.py)",
        "",
        f"Command: `.venv/bin/python bench/policy_sensitivity.py --checkpoint {args.checkpoint} --data {args.data}"
        f" --suite {args.suite} --steps {args.steps}`; load average {os.getloadavg()[0]:.1f} at the end.",
        "",
        f"Per task, demo_0 and demo_1 of its file, first {args.steps} steps, open loop through the eval's "
        "`PolicyRunner`; mean |difference| of the x/y/z action. Trained tasks: "
        + ", ".join(policy_tasks)
        + ".",
        "",
        "| task | policy vs expert (demo_0) | expert demo_0 vs demo_1 | with demo_1's frames | with demo_1's proprio |",
        "|---|---:|---:|---:|---:|",
        *rows,
    ]
    write_lines_atomic(Path(args.out), lines)
    print(f"wrote {args.out}")
    return 0


def _trained_tasks(checkpoint: str) -> list[str]:
    from train.checkpoint import read_checkpoint

    return list(read_checkpoint(checkpoint)["meta"]["task_names"])


if __name__ == "__main__":
    sys.exit(main())
