"""Compute FWT / NBT / AUC from a success-matrix JSON file.

MATRIX.json is {"r": [[...], ...]} with r[i][j] the success rate on lifelong task j after stage i (entries
j > i ignored; may be null), a success rate in [0, 1]. Optional keys: "tasks" (column names) and "stages"
(list, per stage, of the task columns it learns, for stages with several new tasks). The table is in percent,
as eval and report print it; --json gives fractions. NBT is n/a (null in JSON) when undefined (a single task).
"""

from __future__ import annotations

import argparse
import json
import math


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("matrix", help="success-matrix JSON file, e.g. RUN/eval/success_matrix.json")
    parser.add_argument(
        "--json", action="store_true", help='print {"fwt": ..., "nbt": ..., "auc": ...} as JSON'
    )


def main(args: argparse.Namespace) -> int:
    from eval.metrics import load_matrix, metrics_of_file

    metrics = metrics_of_file(args.matrix)
    if args.json:
        print(json.dumps(metrics.summary()))
        return 0
    _, _, doc = load_matrix(args.matrix)
    names = doc.get("tasks") or [f"task {j}" for j in range(len(metrics.fwt_per_task))]
    width = max(len(n) for n in [*names, "mean"])
    print(f"{'task':<{width}}  {'FWT %':>8}  {'NBT %':>8}  {'AUC %':>8}")
    for name, f, n, a in zip(
        names, metrics.fwt_per_task, metrics.nbt_per_task, metrics.auc_per_task, strict=True
    ):
        print(f"{name:<{width}}  {_fmt(f)}  {_fmt(n)}  {_fmt(a)}")
    print(f"{'mean':<{width}}  {_fmt(metrics.fwt)}  {_fmt(metrics.nbt)}  {_fmt(metrics.auc)}")
    return 0


def _fmt(x: float | None) -> str:
    return f"{'n/a':>8}" if x is None or math.isnan(x) else f"{100 * x:z8.1f}"
