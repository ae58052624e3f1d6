"""The spread of pretrained fronts: base-task successes per front, the median and worst front, by factor.

Reads the ``summary.json`` that ``pipeline eval --checkpoint FRONT/policy.pt`` wrote for each front, labelled
``LABEL=EVAL_DIR`` where the label names the factors as ``demos<D>_seed<S>`` (any other label is shown as is
and left out of the by-factor rows).

    python bench/front_spread.py demos0_seed0=runs/i38/front_d0_s0/eval_base ... [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
from collections import defaultdict
from pathlib import Path

FACTORS = re.compile(r"demos(?P<demos>\w+?)_seed(?P<seed>\w+)$")


def base_successes(eval_dir: Path) -> dict[str, tuple[int, int]]:
    """task -> (successes, episodes) of one checkpoint evaluation."""
    summary = json.loads((eval_dir / "summary.json").read_text())
    return {c["task"]: (c["successes"], c["episodes"]) for c in summary["cells"]}


def short(task: str) -> str:
    """``pick_up_the_cream_cheese_and_place_it_in_the_basket`` -> ``cream cheese``."""
    words = task.removeprefix("pick_up_the_").split("_and_place")[0]
    return words.replace("_", " ")


def table(fronts: dict[str, dict[str, tuple[int, int]]]) -> str:
    tasks = sorted({t for cells in fronts.values() for t in cells})
    head = "| front | " + " | ".join(short(t) for t in tasks) + " | all |"
    lines = [head, "|---|" + "---:|" * (len(tasks) + 1)]
    totals = {}
    for label, cells in fronts.items():
        s = sum(cells[t][0] for t in tasks if t in cells)
        n = sum(cells[t][1] for t in tasks if t in cells)
        totals[label] = s
        row = " | ".join(f"{cells[t][0]}/{cells[t][1]}" if t in cells else "-" for t in tasks)
        lines.append(f"| {label} | {row} | **{s}/{n}** |")
    for name, pick in (("median", statistics.median), ("worst", min)):
        per_task = " | ".join(f"{pick(c[t][0] for c in fronts.values() if t in c):g}" for t in tasks)
        lines.append(f"| {name} | {per_task} | **{pick(totals.values()):g}** |")
    by: dict[str, dict[str, list[int]]] = {"demos": defaultdict(list), "seed": defaultdict(list)}
    for label, total in totals.items():
        if m := FACTORS.match(label):
            for factor in by:
                by[factor][m[factor]].append(total)
    rows = [
        f"| {factor} {level} | {len(v)} | {statistics.mean(v):.1f} | {min(v)}-{max(v)} |"
        for factor, levels in by.items()
        for level, v in sorted(levels.items())
    ]
    if rows:
        lines += ["", "| factor level | fronts | mean successes | range |", "|---|---:|---:|---|", *rows]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("fronts", nargs="+", help="LABEL=EVAL_DIR (an eval --out directory)")
    parser.add_argument("--out", help="also write the table to this file")
    args = parser.parse_args()
    fronts = {}
    for item in args.fronts:
        label, _, path = item.partition("=")
        fronts[label] = base_successes(Path(path))
    text = table(fronts)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
