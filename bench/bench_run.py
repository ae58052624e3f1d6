"""Benchmark the main job: per-stage wall times of `pipeline run`, from the run's own OUT/progress.json.

Runs `pipeline run` with the options given after ``--`` (nothing: the default main job), then tabulates every
recorded stage in run order. ``--from-run OUT`` only tabulates a finished run. Take it on an otherwise idle
machine; the load averages before and after go into the results file.

    .venv/bin/python bench/bench_run.py --out bench/results/pipeline_run.md -- --suite libero_object
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from featurestore.persist import from_dict, write_lines_atomic  # noqa: E402
from pipeline.cli import build_parser  # noqa: E402
from pipeline.cli import main as cli_main  # noqa: E402
from pipeline.commands.run import run_config  # noqa: E402
from pipeline.run import RunConfig, plan_stages  # noqa: E402
from pipeline.run_layout import RunLayout  # noqa: E402
from pipeline.run_progress import read_progress  # noqa: E402


def parse() -> tuple[argparse.Namespace, list[str]]:
    argv = sys.argv[1:]
    run_args = argv[argv.index("--") + 1 :] if "--" in argv else []
    own = argv[: argv.index("--")] if "--" in argv else argv
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="bench/results/pipeline_run.md", help="results markdown file")
    p.add_argument("--from-run", help="tabulate this finished run directory instead of running")
    return p.parse_args(own), run_args


def run_dir(run_args: list[str]) -> Path:
    """OUT of the `pipeline run` invocation, as the command itself resolves it."""
    return Path(run_config(build_parser().parse_args(["run", *run_args])).out)


def table(out_dir: Path) -> list[str]:
    """Markdown rows of the run's recorded stages, in the order the run plans them: when each started and
    ended (minutes from the first start; stages overlap where the run ran them side by side) and its wall
    time. The total is the span from the first start to the last end."""
    progress = read_progress(out_dir)
    config = from_dict(RunConfig, json.loads(RunLayout(out_dir).settings.read_text()))
    order = [s.name for s in plan_stages(config) if s.name in progress]
    timed = all("started" in progress[name] for name in order)
    t0 = min(progress[name]["started"] for name in order) if timed else 0.0
    lines = ["| stage | start (min) | end (min) | wall time (s) |", "|---|---:|---:|---:|"]
    for name in order:
        v = progress[name]
        span = f"{(v['started'] - t0) / 60:.1f} | {(v['ended'] - t0) / 60:.1f}" if timed else "- | -"
        lines.append(f"| {name} | {span} | {v['seconds']:.0f} |")
    total = (
        max(progress[n]["ended"] for n in order) - t0
        if timed
        else sum(v["seconds"] for v in progress.values())
    )
    summed = sum(progress[n]["seconds"] for n in order)
    lines.append(f"| **total (first start to last end)** | | **{total / 60:.1f}** | **{total:.0f}** |")
    lines.append(f"| sum of the stages' wall times | | | {summed:.0f} |")
    return lines


def main() -> int:
    args, run_args = parse()
    if args.from_run:
        out_dir, header = Path(args.from_run), [f"Tabulated from the finished run `{args.from_run}`."]
    else:
        load_before = os.getloadavg()
        started = time.perf_counter()
        code = cli_main(["run", *run_args])
        if code != 0:
            return code
        out_dir = run_dir(run_args)
        header = [
            f"Command: `.venv/bin/python bench/bench_run.py --out {args.out} -- {shlex.join(run_args)}`",
            f"(run directory `{out_dir}`; this invocation took {time.perf_counter() - started:.0f} s, stages it "
            "skipped keep their recorded times)",
            "",
            f"Machine: {os.cpu_count()} cores, {platform.processor() or platform.machine()}; "
            f"load average before {load_before[0]:.2f}, after {os.getloadavg()[0]:.2f} (1 min).",
        ]
    lines = ["# `pipeline run`: per-stage wall times", "", *header, "", *table(out_dir), ""]
    write_lines_atomic(args.out, lines)
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
