"""IFA's effect on the representation: mean cosine similarity between each lifelong task's global latents g and
every lifelong task's language reference, after a stage, per algorithm (the paper's supplementary table of
"average cosine similarity between task 8 and references from other tasks"). Lower off-diagonal values mean the
tasks' representations are further from the other tasks' anchors.

    python bench/ifa_separation.py runs/cmp/lifelong/mlr_seed0 runs/cmp/lifelong/mlr_ifa_seed0 \\
        --out bench/results/ifa_separation.md
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from featurestore.persist import write_lines_atomic  # noqa: E402
from featurestore.store import FeatureStore  # noqa: E402
from train.lifelong.ifa import language_references  # noqa: E402


def separation(
    run_dir: str, stage: int | None, per_task: int, seed: int
) -> tuple[list[str], np.ndarray, dict]:
    """Lifelong task names, the [task, reference] mean-cosine matrix, and the run's IFA pairs per stage."""
    from eval.umap_plot import global_latents, stage_back
    from train.lifelong.rundir import LifelongRunDir, stage_summary_path

    run = LifelongRunDir(run_dir)
    stage = run.stages[-1].index if stage is None else stage
    store = FeatureStore.open(run.meta["store"], mode="r")
    back, window = stage_back(run, stage)
    g, labels = global_latents(store, back, window, per_task, seed)
    refs = torch.nn.functional.normalize(language_references(store), dim=1).numpy()
    g = g / np.linalg.norm(g, axis=1, keepdims=True)
    learned = run.tasks_learned_by(stage)
    ids = [store.task_id(name) for name in learned]
    matrix = np.array([[float((g[labels == k] @ refs[j]).mean()) for j in ids] for k in ids])
    pairs = {
        s.index + 1: json.loads(stage_summary_path(run.path, s.index).read_text()).get("ifa_pairs", [])
        for s in run.stages
        if s.index <= stage
    }
    return learned, matrix, pairs


def _short(task: str) -> str:
    """LIBERO-OBJECT task name without its shared wording ("butter" for pick_up_the_butter_and_place_...)."""
    return task.removeprefix("pick_up_the_").removesuffix("_and_place_it_in_the_basket")


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("runs", nargs="+", help="lifelong run directories")
    parser.add_argument("--stage", type=int, help="1-based stage (default: each run's last)")
    parser.add_argument("--per-task", type=int, default=300, help="windows sampled per task")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, required=True, help="markdown results file")
    args = parser.parse_args()
    torch.set_num_threads(1)
    lines = [
        "# IFA and task separation: cos(g of task, language reference of task)",
        "",
        f"Command: `python bench/ifa_separation.py {' '.join(args.runs)} --out {args.out}"
        + (f" --stage {args.stage}" if args.stage else "")
        + "`",
        "",
        f"Rows: task whose g is averaged ({args.per_task} random windows); columns: reference. Diagonal: own",
        "reference (IFA pulls it up); off-diagonal: other tasks' references (IFA pushes the selected pairs down).",
    ]
    for run_dir in args.runs:
        names, matrix, pairs = separation(
            run_dir, None if args.stage is None else args.stage - 1, args.per_task, args.seed
        )
        short = [_short(n) for n in names]
        lines += [
            "",
            f"## {run_dir}",
            "",
            "IFA pairs (old, new) per stage: "
            + "; ".join(
                f"{k}: {', '.join('(' + ', '.join(map(_short, p)) + ')' for p in v) or 'none'}"
                for k, v in pairs.items()
            ),
            "",
            "| g of \\ ref | " + " | ".join(short) + " |",
            "|---" * (len(short) + 1) + "|",
        ]
        for name, row in zip(short, matrix, strict=True):
            lines.append(f"| {name} | " + " | ".join(f"{v:.4f}" for v in row) + " |")
    write_lines_atomic(args.out, [*lines, ""])
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
