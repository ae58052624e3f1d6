"""Kill harness (issue 42): the tiny protocol's `pipeline run` SIGKILLed at N seeded points across its whole
duration, resumed after each kill by the same command, and its final results compared with an uninterrupted
run's, array by array.

1. An uninterrupted reference run (``WORK/reference``, or any finished run of the command: ``Reference``) gives
   the duration and every stage's span (its ``progress.json``) and each stage's last log line.
2. Kill points are drawn from that timeline (bench/kill_plan.py, seeded): per stage one in its middle, one
   bunched around its end, one when its last line is logged, one when its process has exited but the run has
   not yet recorded it done; plus ``--uniform`` times over the whole run.
3. The killed run (``WORK/run``; recorded paths are compared relative to each run's directory) is started, its
   process group SIGKILLed at the next point (bench/kill_attempt.py), started again, ... until the plan is done
   or ``--time-limit`` nears; then resumed to the end, and run once more (every stage must be skipped).
4. Its results are compared with the reference's (bench/kill_compare.py) and everything goes to ``--results``.

    nice -n 19 .venv/bin/python bench/kill_harness.py --seed 0 --uniform 10

The tiny protocol of the end-to-end tests (``TINY_RUN``, tests/e2e_common.py); tests/test_run_e2e.py runs a
short version (three kills) against its own uninterrupted run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import shutil
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from e2e_common import TINY_RUN  # noqa: E402  (tests/: the tiny protocol of the end-to-end tests)
from kill_attempt import Outcome, attempt, last_line  # noqa: E402
from kill_compare import compare_runs  # noqa: E402
from kill_plan import Kill, StageSpan, draw_kills, thinned, timeline  # noqa: E402

from featurestore.persist import write_lines_atomic  # noqa: E402
from pipeline.run_layout import RunLayout  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"}
#: The reference run's start (``time.time()``) and duration, beside it in the working directory.
REFERENCE_TIMING = "reference.json"
MAX_FAILED_IN_A_ROW = 3  # resumes that fail by themselves before the harness gives up


@dataclass
class Report:
    """What the harness did and found."""

    command: list[str]
    reference_seconds: float
    spans: list[StageSpan]
    planned: list[Kill]
    attempts: list[Outcome] = field(default_factory=list)
    final: Outcome | None = None  # the resume after the last kill, run to the end
    rerun: Outcome | None = None  # one more run of the command: every stage skipped
    differences: list[str] = field(default_factory=list)
    compared: dict[str, int] = field(default_factory=dict)
    not_run: list[Kill] = field(default_factory=list)  # planned kills dropped to fit the time limit
    seconds: float = 0.0

    @property
    def kills(self) -> list[Outcome]:
        return [a for a in self.attempts if a.kill is not None]

    @property
    def failed(self) -> list[Outcome]:
        """Attempts that ended by themselves with a non-zero exit, or hung past the attempt timeout."""
        ended = [*self.attempts, *(a for a in (self.final, self.rerun) if a is not None)]
        return [a for a in ended if _failed(a)]


def _failed(outcome: Outcome) -> bool:
    return outcome.timed_out or outcome.code not in (None, 0)


def _command(out: Path) -> list[str]:
    return [sys.executable, "-m", "pipeline.cli", *TINY_RUN, "--out", str(out)]


@dataclass(frozen=True)
class Reference:
    """An uninterrupted run of the command: its output directory, when its command was started
    (``time.time()``) and how long it took."""

    path: Path
    started: float
    seconds: float

    def spans(self) -> list[StageSpan]:
        return timeline(self.path, self.started)

    def last_lines(self) -> dict[str, str]:
        """Each stage's last log line (its key), which the ``last-line`` kills wait for."""
        layout = RunLayout(self.path)
        return {s.name: last_line(layout.log(s.name), self.path) for s in self.spans()}

    def save(self, path: Path) -> None:
        path.write_text(
            json.dumps({"path": str(self.path), "started": self.started, "seconds": self.seconds})
        )

    @classmethod
    def load(cls, path: Path) -> Reference:
        recorded = json.loads(path.read_text())
        return cls(Path(recorded["path"]), recorded["started"], recorded["seconds"])


def run_reference(work: Path, time_limit: float) -> Reference:
    """The uninterrupted run in ``work/reference`` (``work`` emptied first), recorded in ``work/reference.json``."""
    shutil.rmtree(work, ignore_errors=True)
    (work / "logs").mkdir(parents=True)
    out = work / "reference"
    started = time.time()
    first = attempt(
        _command(out), out, work / "logs" / "reference.log", [], {}, ENV, REPO, timeout=time_limit
    )
    if first.code != 0:
        raise RuntimeError(
            f"the reference run failed (exit {first.code}); see {work / 'logs' / 'reference.log'}"
        )
    reference = Reference(out, started, first.seconds)
    reference.save(work / REFERENCE_TIMING)
    return reference


def run_harness(
    work: Path, reference: Reference, planned: list[Kill], time_limit: float, log_dir: Path | None = None
) -> Report:
    """The killed run in ``work/run`` (emptied first), SIGKILLed at ``planned`` (bench/kill_plan.py) and resumed
    after each kill, then compared with ``reference``; logs of every attempt under ``log_dir`` (``work/logs``)."""
    began = time.monotonic()
    out = work / "run"
    command = _command(out)
    shutil.rmtree(out, ignore_errors=True)
    logs = log_dir or work / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    last_lines = reference.last_lines()
    report = Report(command, reference.seconds, reference.spans(), list(planned))
    pending = list(planned)
    attempt_timeout = max(600.0, 4 * report.reference_seconds)
    reserve = (
        report.reference_seconds + 120.0
    )  # the final resume (at most the whole run), the re-run, the comparison
    while pending:
        left = time_limit - reserve - (time.monotonic() - began)
        if len(report.attempts) >= 3:  # as many kills as the attempts so far say still fit
            per_attempt = sum(a.seconds for a in report.attempts) / len(report.attempts)
            pending[:], dropped = thinned(pending, int(left / per_attempt))
            report.not_run += dropped
        if left <= 0 or not pending:
            report.not_run += pending
            break
        log = logs / f"attempt_{len(report.attempts) + 1:03d}.log"
        outcome = attempt(command, out, log, pending, last_lines, ENV, REPO, attempt_timeout)
        report.attempts.append(outcome)
        print(_line(len(report.attempts), outcome), flush=True)
        if outcome.code == 0:  # finished before the next kill: nothing is left to kill
            report.not_run += pending
            break
        recent = report.attempts[-MAX_FAILED_IN_A_ROW:]
        if len(recent) == MAX_FAILED_IN_A_ROW and all(_failed(a) for a in recent):
            raise RuntimeError(f"{MAX_FAILED_IN_A_ROW} resumes in a row failed; see {log}")
    report.final = attempt(command, out, logs / "final.log", [], {}, ENV, REPO, attempt_timeout)
    report.rerun = attempt(command, out, logs / "rerun.log", [], {}, ENV, REPO, attempt_timeout)
    report.differences, report.compared = compare_runs(out, reference.path)
    report.seconds = time.monotonic() - began
    return report


def _line(number: int, o: Outcome) -> str:
    """One attempt as a progress line on stdout."""
    if o.kill is None:
        return f"attempt {number}: ended by itself, exit {o.code}{' (timed out)' if o.timed_out else ''}"
    into = "" if o.into is None else f" +{o.into:.2f} s"
    return f"attempt {number}: {o.kill.describe()} -> killed at {o.at:.2f} s in {o.hit}{into}"


def write_results(report: Report, path: Path, argv: list[str], load_before: tuple[float, ...]) -> None:
    """The results file: command, machine, the reference timeline, every kill and resume, the differences."""
    kills = report.kills
    hits = Counter(k.hit for k in kills)
    stage_names = [s.name for s in report.spans]
    lines = [
        "# Kill harness: `pipeline run` SIGKILLed at seeded points, resumed, compared with an uninterrupted run",
        "",
        f"{datetime.now(UTC):%Y-%m-%d %H:%M} UTC, {platform.node()}, {os.cpu_count()} cores, load average "
        f"{' / '.join(f'{x:.1f}' for x in load_before)} before and "
        f"{' / '.join(f'{x:.1f}' for x in os.getloadavg())} after (1 / 5 / 15 min).",
        "",
        f"Harness: `{shlex.join(argv)}` ({report.seconds:.0f} s wall in all).",
        "",
        f"Run (each attempt, from the repository root): `{shlex.join(report.command[2:])}` "
        f"(`{Path(report.command[0]).name} -m pipeline.cli` ...).",
        "",
        "## Summary",
        "",
        "| kills | stages hit | resumes | failed or stuck resumes | processes left after a kill | differences |",
        "|---:|---:|---:|---:|---:|---:|",
        f"| {len(kills)} | {sum(1 for s in stage_names if hits[s])} of {len(stage_names)} | "
        f"{len(report.attempts)} | {len(report.failed)} | {sum(len(k.survivors) for k in kills)} | "
        f"{len(report.differences)} |",
        "",
        f"Resumes: every attempt after the first killed one, and the final one, ran the same command in the "
        f"same directory. The final resume exited {_code(report.final)}; one more run of the "
        f"command exited {_code(report.rerun)} and started "
        f"{len(report.rerun.started) if report.rerun else '?'} stages (skipped "
        f"{len(report.rerun.skipped) if report.rerun else '?'}).",
        "",
        "Kills per stage hit: " + ", ".join(f"{name} {n}" for name, n in hits.most_common()) + ".",
        "",
        "Kills right between a stage's exit and its done marker (kind `exited`, the stage not in progress.json "
        f"after the kill): {sum(1 for k in kills if k.kill.kind == 'exited' and k.recorded is False)} of "
        f"{sum(1 for k in kills if k.kill.kind == 'exited')} `exited` kills.",
        "",
        "Results compared: "
        + ", ".join(f"{n} {kind}" for kind, n in sorted(report.compared.items()))
        + " (zarr: every array, its metadata and the group attributes; checkpoints tensor by tensor; tables, "
        "JSON, YAML and TensorBoard scalars by value; images and videos by decoded pixels; times, pids, workers "
        "and logs left out: bench/kill_compare.py).",
        "",
        "## Differences from the uninterrupted run",
        "",
        *([f"- {d}" for d in report.differences] or ["None."]),
        "",
        f"## Reference run ({report.reference_seconds:.1f} s)",
        "",
        "| stage | start (s) | end (s) | seconds |",
        "|---|---:|---:|---:|",
        *[f"| {s.name} | {s.start:.1f} | {s.end:.1f} | {s.seconds:.1f} |" for s in report.spans],
        "",
        "## Kills",
        "",
        "Planned: the kind and its point (bench/kill_plan.py). Killed: seconds into the attempt. Hit: the stage "
        "under way at the kill and seconds into it as the harness saw it start; done: whether progress.json "
        "recorded that stage right after the kill. Each attempt after a kill is the resume of the one before.",
        "",
        "| attempt | planned | killed at (s) | stage hit | into it (s) | done recorded | left alive | "
        "passed over before it |",
        "|---:|---|---:|---|---:|---|---:|---|",
    ]
    for number, o in enumerate(report.attempts, 1):
        missed = "; ".join(f"{k.describe()} ({why})" for k, why in o.missed)
        if o.kill is None:
            lines.append(f"| {number} | - | ended by itself, exit {o.code} | | | | | {missed} |")
            continue
        into = "" if o.into is None else f"{o.into:.2f}"
        lines.append(
            f"| {number} | {o.kill.describe()} | {o.at:.2f} | {o.hit} | {into} | "
            f"{'yes' if o.recorded else 'no'} | {len(o.survivors)} | {missed} |"
        )
    if report.not_run:
        lines += [
            "",
            f"Not run (dropped to fit --time-limit, or the run was complete): {'; '.join(k.describe() for k in report.not_run)}.",
        ]
    write_lines_atomic(path, lines)


def _code(outcome: Outcome | None) -> str:
    return "?" if outcome is None else str(outcome.code)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument(
        "--work",
        default="runs/kill_harness",
        help="working directory (emptied first, unless --reuse-reference)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--uniform", type=int, default=10, help="kill times drawn over the whole run")
    p.add_argument("--kills", type=int, default=None, help="only this many of the planned kills, at random")
    p.add_argument("--time-limit", type=float, default=75 * 60, help="seconds; the last kills are dropped")
    p.add_argument("--results", default="bench/results/kill_harness.md")
    p.add_argument(
        "--reuse-reference",
        action="store_true",
        help="the reference run that WORK/reference.json names (an earlier harness run's) instead of a new one",
    )
    args = p.parse_args()
    load = os.getloadavg()
    work = Path(args.work).resolve()
    began = time.monotonic()
    if args.reuse_reference:
        reference = Reference.load(work / REFERENCE_TIMING)
    else:
        reference = run_reference(work, args.time_limit)
    planned = draw_kills(reference.spans(), reference.seconds, args.seed, args.uniform, args.kills)
    report = run_harness(work, reference, planned, args.time_limit - (time.monotonic() - began))
    write_results(report, Path(args.results), [Path(sys.argv[0]).as_posix(), *sys.argv[1:]], load)
    summary = {
        "kills": len(report.kills),
        "differences": len(report.differences),
        "failed": len(report.failed),
    }
    print(json.dumps(summary))
    return 0 if not report.differences and not report.failed else 1


if __name__ == "__main__":
    sys.exit(main())
