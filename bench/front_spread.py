"""The spread of pretrained fronts: base-task successes per front, the median and worst front, by factor.

Reads the ``summary.json`` that ``pipeline eval --checkpoint FRONT/policy.pt`` wrote for each front, labelled
``LABEL=EVAL_DIR`` where the label names the factors as ``demos<D>_seed<S>`` (any other label is shown as is
and left out of the by-factor rows). ``--within N`` counts, from the episode records, only the successes within
N steps: an evaluation made at LIBERO's 600 steps then also gives its success at a shorter horizon.

    python bench/front_spread.py demos0_seed0=runs/i38/front_d0_s0/eval_base ... [--within 300] [--out FILE]
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import sys
from collections import defaultdict
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eval.records import EpisodeLog  # noqa: E402

FACTORS = re.compile(r"demos(?P<demos>\w+?)_seed(?P<seed>\w+)$")


def base_successes(eval_dir: Path, within: int | None = None) -> dict[str, tuple[int, int]]:
    """task -> (successes, episodes) of one checkpoint evaluation; with ``within``, only the successes within
    that many steps (read from the episode records; refused when the evaluation stopped episodes earlier)."""
    summary = json.loads((eval_dir / "summary.json").read_text())
    if within is None:
        return {c["task"]: (c["successes"], c["episodes"]) for c in summary["cells"]}
    records = EpisodeLog(eval_dir / "episodes.jsonl").read()
    longest = max(r.steps for r in records)
    if longest < within and any(not r.success for r in records):
        raise SystemExit(f"{eval_dir}: its episodes stopped at {longest} steps, before --within {within}")
    cells: dict[str, tuple[int, int]] = {}
    for r in records:
        s, n = cells.get(r.task, (0, 0))
        cells[r.task] = (s + (r.success and r.steps <= within), n + 1)
    return cells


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
    parser.add_argument("--within", type=int, help="count only the successes within this many steps")
    parser.add_argument("--out", help="also write the table to this file")
    args = parser.parse_args()
    fronts = {}
    for item in args.fronts:
        label, _, path = item.partition("=")
        fronts[label] = base_successes(Path(path), args.within)
    text = table(fronts)
    print(text)
    if args.out:
        Path(args.out).write_text(text + "\n")


if __name__ == "__main__":
    main()
