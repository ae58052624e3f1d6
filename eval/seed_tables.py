"""Every seed of every method side by side, per suite: the success matrices (one row per stage, one column per
method, the seeds' cells in one table cell) and FWT / NBT / AUC per seed. What a reader compares across seeds
without opening one matrix per run."""

from __future__ import annotations

from collections import defaultdict
from typing import TYPE_CHECKING

from eval.comparison import METRICS
from eval.labels import in_suite_order, ordered, short_task_names, suite_title

if TYPE_CHECKING:
    from eval.run_result import RunResult


def _by_suite_and_method(
    results: list[RunResult], algo_order: tuple[str, ...]
) -> dict[str, dict[str, list[RunResult]]]:
    """suite -> algo -> its runs by seed, suites and methods in the table's order."""
    groups: dict[str, dict[str, list[RunResult]]] = defaultdict(lambda: defaultdict(list))
    for res in results:
        groups[res.suite][res.algo].append(res)
    return {
        suite: {
            algo: sorted(groups[suite][algo], key=lambda r: r.seed)
            for algo in ordered(set(groups[suite]), algo_order)
        }
        for suite in in_suite_order(set(groups))
    }


def _stage_cell(res: RunResult, stage: int) -> str:
    """The evaluated cells of one stage row of a run, ``a / b / c``: successes where the run counted
    episodes, else percent; ``-`` for a stage the run did not reach."""
    if stage >= len(res.r):
        return "-"
    values = []
    for j, rate in enumerate(res.r[stage]):
        if rate is None:
            continue
        counted = res.successes is not None and res.successes[stage][j] is not None
        values.append(str(res.successes[stage][j]) if counted else f"{100 * rate:.0f}%")
    return " / ".join(values) or "-"


def _episodes_note(runs: list[RunResult]) -> str:
    counts = {e for res in runs if res.episodes for row in res.episodes for e in row if e}
    if len(counts) == 1:
        return f"successes of {counts.pop()} episodes per cell"
    return "successes per cell (episode counts differ between cells)" if counts else "success % per cell"


def seed_tables_markdown(results: list[RunResult], algo_order: tuple[str, ...]) -> list[str]:
    """Per suite: the success matrices of every seed side by side, and each seed's FWT / NBT / AUC."""
    lines: list[str] = []
    for suite, methods in _by_suite_and_method(results, algo_order).items():
        runs = [res for group in methods.values() for res in group]
        seeds = sorted({res.seed for res in runs})
        tasks = max((res.tasks for res in runs), key=len)
        legend = ", ".join(f"T{j + 1} {name}" for j, name in enumerate(short_task_names(tasks)))
        stages = max(len(res.r) for res in runs)
        seed_order = " \\| seed ".join(map(str, seeds))
        lines += [
            f"### {suite_title(suite)}, every seed",
            "",
            f"{_episodes_note(runs)}; in each cell seed {seed_order}, "
            f"and within a seed the tasks learned so far ({legend}).",
            "",
            "| after stage | " + " | ".join(methods) + " |",
            "|---|" + "---|" * len(methods),
        ]
        for i in range(stages):
            cells = [" \\| ".join(_stage_cell(res, i) for res in group) for group in methods.values()]
            lines.append(f"| {i + 1} | " + " | ".join(cells) + " |")
        lines += [
            "",
            "FWT / NBT / AUC per seed, percent:",
            "",
            "| Method | " + " | ".join(f"seed {s}" for s in seeds) + " |",
            "|---|" + "---|" * len(seeds),
        ]
        for algo, group in methods.items():
            by_seed = {res.seed: res for res in group}
            cells = [_metrics_cell(by_seed.get(s)) for s in seeds]
            lines.append(f"| {algo} | " + " | ".join(cells) + " |")
        lines.append("")
    return lines


def _metrics_cell(res: RunResult | None) -> str:
    if res is None:
        return "n/a"
    if res.metrics is None:
        return "incomplete"
    return " / ".join("n/a" if res.metrics[k] is None else f"{100 * res.metrics[k]:z.1f}" for k in METRICS)
