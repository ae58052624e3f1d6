"""When does a policy decide to close the gripper? Open loop on a training demonstration, the probability the
GMM gives its closing modes (those whose gripper mean is > 0) at the steps around the demo's own first close,
with the demo's inputs and with one input changed at a time: another task's instruction, the gripper 3 cm
lower or higher (``ee_pos`` z), the fingers held at their opening before the close (as in a rollout that has
not closed). A policy that grasps on sight of the object switches sharply at the close step and moves with the
height and the instruction; one that copies the arm's own motion moves with the fingers. Writes bench/results/grasp_decision.md.

    .venv/bin/python bench/grasp_decision.py --checkpoint RUN/policy.pt --data DIR --task bbq_sauce [--demo 0]
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eval.rollout import PolicyRunner  # noqa: E402
from featurestore.persist import write_lines_atomic  # noqa: E402
from pipeline.demos.sources import find_demo_files, open_demo_file  # noqa: E402
from train.checkpoint import load_checkpoint  # noqa: E402
from train.config import PROPRIO_PARTS  # noqa: E402

OBS_KEYS = ("agentview_rgb", "eye_in_hand_rgb", *PROPRIO_PARTS)
BEFORE, AFTER, EVERY = 10, 8, 2  # steps shown around the demo's close step


def close_probability(
    policy, window: int, instruction: str, obs: dict[str, np.ndarray], steps: range
) -> list:
    """(P(closing modes), whether the most likely mode closes) at ``steps``, the policy fed ``obs`` open loop
    from step 0."""
    windows: list[torch.Tensor] = []
    runner = PolicyRunner(policy, window, on_window=lambda H: windows.append(H.clone()))
    runner.start(instruction)
    for t in range(steps[-1] + 1):
        runner.act({k: v[t] for k, v in obs.items()})
    out = []
    with torch.no_grad():
        for t in steps:
            gmm = policy.back(windows[t].unsqueeze(0)).gmm  # the ring's window [L, M, E], as a batch of one
            weights = torch.softmax(gmm.logits[0], -1)
            closing = gmm.means[0, :, 6] > 0
            out.append((float(weights[closing].sum()), bool(closing[weights.argmax()])))
    return out


def variants(obs: dict[str, np.ndarray], first: int) -> dict[str, Callable[[], dict[str, np.ndarray]]]:
    """Inputs with one part changed; ``first``: the first step shown, where the fingers are still open."""

    def shifted(key: str, column: int, delta: float) -> dict[str, np.ndarray]:
        array = np.array(obs[key], dtype=np.float64)
        array[:, column] += delta
        return {**obs, key: array}

    return {
        "gripper 3 cm lower (ee_pos z)": lambda: shifted("ee_pos", 2, -0.03),
        "gripper 3 cm higher": lambda: shifted("ee_pos", 2, 0.03),
        "fingers held open (their opening at the first step shown)": lambda: {
            **obs,
            "gripper_states": np.repeat(
                obs["gripper_states"][first : first + 1], len(obs["gripper_states"]), 0
            ),
        },
    }


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--data", required=True, help="the demo directory the checkpoint was trained on")
    parser.add_argument("--task", required=True, help="a substring of the task's name, e.g. bbq_sauce")
    parser.add_argument("--demo", type=int, default=0, help="which demo of the task's file")
    parser.add_argument("--suite", default="libero_object")
    parser.add_argument("--out", default=str(Path(__file__).parent / "results" / "grasp_decision.md"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    policy, config, _ = load_checkpoint(args.checkpoint)
    files = find_demo_files(args.data, args.suite)
    matches = [name for name in files if args.task in name]
    if len(matches) != 1:
        raise SystemExit(f"--task {args.task!r} matches {matches or 'no task'} in {args.data}")
    name = matches[0]
    demo_file = open_demo_file(files[name])
    demo = demo_file.demo(demo_file.demo_keys[args.demo], OBS_KEYS)
    close = int(np.argmax(demo.actions[:, 6] > 0))
    steps = range(max(0, close - BEFORE), min(len(demo.actions), close + AFTER + 1), EVERY)
    own = demo_file.problem_info["language_instruction"]
    rows = [("own inputs", close_probability(policy, config.window, own, demo.obs, steps))]
    for label, make in variants(demo.obs, steps[0]).items():
        rows.append((label, close_probability(policy, config.window, own, make(), steps)))
    for other, path in files.items():
        if other != name:
            instruction = open_demo_file(path).problem_info["language_instruction"]
            rows.append(
                (
                    f"instruction: {instruction}",
                    close_probability(policy, config.window, instruction, demo.obs, steps),
                )
            )
    header = " | ".join(f"{t - close:+d}" for t in steps)
    lines = [
        "# When the policy closes the gripper (bench/grasp_decision.py)",
        "",
        f"Command: `.venv/bin/python bench/grasp_decision.py --checkpoint {args.checkpoint} --data {args.data}"
        f" --task {args.task} --demo {args.demo}`; load average {os.getloadavg()[0]:.1f} at the end.",
        "",
        f"{name}, {demo_file.demo_keys[args.demo]}: the expert closes at step {close}, the gripper at"
        f" z = {demo.obs['ee_pos'][close][2]:.3f} m. P(closing modes) of the policy, open loop, at steps relative"
        " to that close (`*`: the most likely mode closes, so the `mean` action would close; `gripper_vote`"
        " closes where P > 0.5):",
        "",
        f"| inputs | {header} |",
        "|---|" + "---:|" * len(steps),
        *(
            f"| {label} | " + " | ".join(f"{p:.2f}{'*' * best}" for p, best in probs) + " |"
            for label, probs in rows
        ),
    ]
    write_lines_atomic(Path(args.out), lines)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
