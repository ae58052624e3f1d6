"""How well each stage's decoder fits each lifelong task's demonstrations: the mean BC NLL (last step of each
window, nats) on every stored step of every task learned so far, per stage of each run. Separates a task the
training did not fit from one it fits but fails in closed loop (compare with the run's success matrix).

    python bench/task_fit.py runs/cmp_goal/lifelong/{sequential,mlr}_seed0 --out bench/results/task_fit.md
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eval.labels import short_task_names  # noqa: E402
from featurestore.persist import write_lines_atomic  # noqa: E402
from featurestore.store import FeatureStore  # noqa: E402


def task_nll(store: FeatureStore, back: torch.nn.Module, window: int, task: str, batch: int = 512) -> float:
    """Mean last-step NLL of ``back`` over every stored step of ``task``."""
    steps = store.steps_of(task_ids=[store.task_id(task)])
    total = 0.0
    for start in range(0, len(steps), batch):
        chunk = steps[start : start + batch]
        H = torch.from_numpy(store.read_windows("latents", chunk, window).astype(np.float32))
        actions = torch.from_numpy(store.read("actions", chunk).astype(np.float32))
        with torch.inference_mode():
            total += float(back.nll(H, actions)) * len(chunk)
    return total / len(steps)


def run_table(run_dir: str) -> list[str]:
    """The run's [stage x task] NLL table in markdown."""
    from eval.umap_plot import stage_back
    from train.lifelong.rundir import LifelongRunDir

    run = LifelongRunDir(run_dir)
    store = FeatureStore.open(run.meta["store"], mode="r")
    tasks = run.tasks_learned_by(run.stages[-1].index)
    short = short_task_names(tasks)
    lines = [
        f"## {run_dir}",
        "",
        "| after stage | " + " | ".join(short) + " |",
        "|---" * (len(tasks) + 1) + "|",
    ]
    for stage in run.stages:
        back, window = stage_back(run, stage.index)
        learned = set(run.tasks_learned_by(stage.index))
        cells = [f"{task_nll(store, back, window, t):.2f}" if t in learned else "-" for t in tasks]
        lines.append(f"| {stage.index + 1} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", nargs="+", help="lifelong run directories with a frozen front")
    parser.add_argument("--out", type=Path, required=True, help="markdown results file")
    args = parser.parse_args()
    torch.set_num_threads(1)
    lines = [
        "# Fit of each lifelong task per stage: mean BC NLL (nats, lower is better)",
        "",
        f"Command: `python bench/task_fit.py {' '.join(args.runs)} --out {args.out}`",
        "",
        "Every stored step of the task's demonstrations (the training data: this is fit, not generalisation),",
        "last-step NLL of the window ending there, the stage's decoder + head on the store's latents.",
        "",
    ]
    for run_dir in args.runs:
        lines += run_table(run_dir)
    write_lines_atomic(args.out, lines)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
