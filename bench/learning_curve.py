"""Own-stage success against the lifelong budget: for lifelong runs that differ in epochs per stage, each
evaluated on its own-stage cells (``pipeline eval --run RUN --cells own``), the success of every lifelong task
right after the stage that learned it, at each horizon of ``--horizons`` (an episode of an eval made at the
longest horizon counts as a success at a shorter one if it succeeded within that many steps), beside each
stage's final BC loss and training time. Writes a markdown table and a figure.

    python bench/learning_curve.py runs/curve/mlr_e{5,10,20,40} --horizons 280,600 \
        --out bench/results/learning_curve.md --png docs/results/learning_curve.png
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eval.labels import short_task_names  # noqa: E402
from eval.records import EpisodeLog  # noqa: E402
from featurestore.persist import write_lines_atomic  # noqa: E402
from train.lifelong.rundir import LifelongRunDir, stage_summary_path  # noqa: E402


def own_stage_rows(run_dir: str, horizons: list[int]) -> list[dict]:
    """Per stage of the run: its task, successes within each horizon, episodes, BC loss, seconds."""
    run = LifelongRunDir(run_dir)
    records = EpisodeLog(Path(run_dir) / "eval" / "episodes.jsonl").read()
    longest = max(r.steps for r in records) if records else 0
    if longest > max(horizons):
        raise SystemExit(f"{run_dir}: episodes ran {longest} steps, beyond --horizons {max(horizons)}")
    rows = []
    for stage in run.stages:
        summary = json.loads(stage_summary_path(run.path, stage.index).read_text())
        for task in stage.new_tasks:
            mine = [r for r in records if r.stage == stage.index and r.task == task]
            rows.append(
                {
                    "epochs": len(summary["epoch_bc_loss"]),
                    "stage": stage.index + 1,
                    "task": task,
                    "episodes": len(mine),
                    "success": {h: sum(r.success and r.steps <= h for r in mine) for h in horizons},
                    "bc": summary["epoch_bc_loss"][-1],
                    "train_s": summary["wall_seconds"] - summary.get("validation_seconds", 0.0),
                    "steps": summary["optimizer_steps"],
                }
            )
    return rows


def table(rows: list[dict], horizons: list[int]) -> list[str]:
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    short = dict(zip(tasks, short_task_names(tasks), strict=True))
    head = (
        "| epochs per stage | horizon | " + " | ".join(short[t] for t in tasks) + " | mean own-stage (FWT) |"
    )
    lines = [head, "|---" * (len(tasks) + 3) + "|"]
    for epochs in sorted({r["epochs"] for r in rows}):
        mine = {r["task"]: r for r in rows if r["epochs"] == epochs}
        for h in horizons:
            cells = [f"{mine[t]['success'][h]}/{mine[t]['episodes']}" if t in mine else "-" for t in tasks]
            rates = [mine[t]["success"][h] / mine[t]["episodes"] for t in tasks if t in mine]
            lines.append(f"| {epochs} | {h} | " + " | ".join(cells) + f" | {100 * np.mean(rates):.1f} |")
    lines += ["", "| epochs per stage | " + " | ".join(f"{short[t]} BC / s" for t in tasks) + " | steps/s |"]
    lines.append("|---" * (len(tasks) + 2) + "|")
    for epochs in sorted({r["epochs"] for r in rows}):
        mine = {r["task"]: r for r in rows if r["epochs"] == epochs}
        cells = [f"{mine[t]['bc']:.3f} / {mine[t]['train_s']:.0f}" if t in mine else "-" for t in tasks]
        rate = sum(r["steps"] for r in mine.values()) / sum(r["train_s"] for r in mine.values())
        lines.append(f"| {epochs} | " + " | ".join(cells) + f" | {rate:.1f} |")
    return lines


def plot(rows: list[dict], horizons: list[int], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r["task"] for r in rows))
    short = dict(zip(tasks, short_task_names(tasks), strict=True))
    fig, axes = plt.subplots(1, len(horizons), figsize=(5 * len(horizons), 3.6), sharey=True, squeeze=False)
    for ax, h in zip(axes[0], horizons, strict=True):
        for task in tasks:
            mine = sorted((r["epochs"], r["success"][h] / r["episodes"]) for r in rows if r["task"] == task)
            ax.plot(
                *zip(*mine, strict=True), marker="o", label=f"stage {rows_stage(rows, task)}: {short[task]}"
            )
        means = {}
        for r in rows:
            means.setdefault(r["epochs"], []).append(r["success"][h] / r["episodes"])
        xs = sorted(means)
        ax.plot(xs, [np.mean(means[x]) for x in xs], "k--", lw=2, label="mean (FWT)")
        ax.set_xscale("log", base=2)
        ax.set_xticks(xs, [str(x) for x in xs])
        ax.set_xlabel("epochs per stage")
        ax.set_title(f"own-stage success, horizon {h} steps")
        ax.set_ylim(-0.05, 1.05)
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("success rate")
    axes[0][-1].legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def rows_stage(rows: list[dict], task: str) -> int:
    return next(r["stage"] for r in rows if r["task"] == task)


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", nargs="+", help="lifelong run directories evaluated with --cells own")
    parser.add_argument("--horizons", default="280,600", help="comma list of episode lengths to count within")
    parser.add_argument("--out", type=Path, required=True, help="markdown results file")
    parser.add_argument("--png", type=Path, help="figure of success against epochs per stage")
    parser.add_argument("--note", default="", help="a paragraph on the conditions (front, machine, load)")
    args = parser.parse_args()
    horizons = sorted(int(h) for h in args.horizons.split(","))
    rows = [row for run in args.runs for row in own_stage_rows(run, horizons)]
    lines = [
        "# Own-stage success against epochs per lifelong stage",
        "",
        f"Command: `python bench/learning_curve.py {shlex.join(sys.argv[1:])}`",
        "",
        *([args.note, ""] if args.note else []),
        *table(rows, horizons),
        "",
    ]
    write_lines_atomic(args.out, lines)
    if args.png:
        plot(rows, horizons, args.png)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
