"""One attempt of bench/kill_harness.py: start `pipeline run`, SIGKILL its whole process group at the next planned
kill point (bench/kill_plan.py), and tell which stage the kill hit and whether anything outlived it.

The run's own log lines (``[k/n] STAGE: pipeline ...``, ``... finished (``, ``... finished earlier``) tell when
each stage starts and ends; a stage's log (``OUT/logs/STAGE.log``) tells when it printed its last line; its
process, a child of the run, when it exited. A planned kill whose stage this attempt skips (finished earlier)
or finishes before the kill is due (a resumed stage is often shorter) is passed over (``missed``), never carried
into a later stage, and the next one is tried in the same attempt.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import psutil
from kill_plan import RUN_START, Kill

from pipeline.run_layout import RunLayout
from pipeline.run_progress import read_progress

STARTED = re.compile(r"\[\d+/\d+\] (\S+): pipeline ")
FINISHED = re.compile(r"\[\d+/\d+\] (\S+): finished \(")
SKIPPED = re.compile(r"\[\d+/\d+\] (\S+): finished earlier")
_POLL_S = 0.005
_SURVIVOR_WAIT_S = 5.0


def last_line_key(line: str, out: Path) -> str:
    """A log line without what changes run to run (digits: times, sizes, pids; the output path)."""
    return re.sub(r"\d+", "#", line.strip().replace(str(out), "OUT"))


def last_line(log: Path, out: Path) -> str:
    """The key of the last non-empty line of a stage's log."""
    lines = [line for line in log.read_text(errors="replace").splitlines() if line.strip()]
    return last_line_key(lines[-1], out) if lines else ""


@dataclass
class Outcome:
    """What one attempt did: killed (at ``at`` s, hitting ``hit``) or ended by itself (``code``)."""

    kill: Kill | None = None
    code: int | None = None  # the run's exit code when it ended by itself; None when killed
    at: float | None = None  # seconds into the attempt at the kill
    hit: str = ""  # the stage running at the kill, or where the run was between stages
    into: float | None = None  # seconds into that stage (as this attempt saw it start)
    recorded: bool | None = None  # whether progress.json held the hit stage right after the kill
    survivors: list[str] = field(default_factory=list)  # processes alive 5 s after the kill
    missed: list[tuple[Kill, str]] = field(default_factory=list)
    started: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    seconds: float = 0.0
    timed_out: bool = False


class _LogTail:
    """The complete lines appended to a file since the tail was made."""

    def __init__(self, path: Path) -> None:
        self.path, self.offset, self.rest = path, path.stat().st_size if path.exists() else 0, ""

    def lines(self) -> list[str]:
        if not self.path.exists():
            return []
        with self.path.open("rb") as f:
            f.seek(self.offset)
            data = f.read()
        self.offset += len(data)
        *complete, self.rest = (self.rest + data.decode(errors="replace")).split("\n")
        return complete


@dataclass
class _Run:
    """A run's stages as its log shows them: when each started (monotonic), which finished or were skipped."""

    began: float
    starts: dict[str, float] = field(default_factory=dict)
    finished: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)

    def read(self, lines: list[str], now: float) -> None:
        for line in lines:
            if m := STARTED.search(line):
                self.starts[m.group(1)] = now
            elif m := FINISHED.search(line):
                self.finished.append(m.group(1))
            elif m := SKIPPED.search(line):
                self.skipped.append(m.group(1))

    def running(self) -> list[str]:
        return [s for s in self.starts if s not in self.finished]

    def where(self, now: float) -> tuple[str, float | None]:
        """The stage under way (and seconds into it), else where the run is between stages."""
        if running := self.running():
            return running[-1], now - self.starts[running[-1]]
        if self.finished:
            return f"between stages (after {self.finished[-1]})", None
        return "run start (no stage started)", now - self.began


class _Trigger:
    """Decides, poll by poll, whether the kill ``kill`` is due in the run ``run``, or can no longer happen."""

    def __init__(self, kill: Kill, out: Path, run_pid: int, last_lines: dict[str, str]) -> None:
        self.kill, self.out, self.run_pid = kill, out, run_pid
        self.target = last_lines.get(kill.anchor, "")
        self.tail: _LogTail | None = None
        self.stage_proc: psutil.Process | None = None

    def due(self, run: _Run, now: float) -> bool | str:
        """True: kill now; a string: why it cannot happen in this attempt; False: not yet."""
        kill = self.kill
        if kill.anchor == RUN_START:
            return now - run.began >= kill.offset
        if kill.anchor in run.skipped:
            return "its stage had finished earlier"
        if kill.anchor not in run.starts:
            return False
        # a resumed stage can be shorter than the reference's: a kill is never carried into the next stage
        if kill.kind in ("uniform", "mid", "end"):
            if now - run.starts[kill.anchor] >= kill.offset:
                return True
            return "the stage ended first" if kill.anchor in run.finished else False
        if kill.anchor in run.finished:
            return "the stage ended before the event was seen"
        if kill.kind == "written":
            return (self.out / kill.path).exists()
        return self._last_line_seen() if kill.kind == "last-line" else self._exited()

    def _last_line_seen(self) -> bool:
        if self.tail is None:  # made when the stage starts: the log holds only earlier attempts' lines
            self.tail = _LogTail(RunLayout(self.out).log(self.kill.anchor))
        return any(last_line_key(line, self.out) == self.target for line in self.tail.lines() if line.strip())

    def _exited(self) -> bool:
        if self.stage_proc is None:
            config = RunLayout(self.out).stage_config(self.kill.anchor).name
            try:
                children = psutil.Process(self.run_pid).children()
            except psutil.NoSuchProcess:
                return False
            for child in children:
                try:
                    if any(arg.endswith(config) for arg in child.cmdline()):
                        self.stage_proc = child
                except psutil.Error:  # gone (or a zombie) before it was read: it is not started yet
                    continue
            return False
        try:
            return self.stage_proc.status() == psutil.STATUS_ZOMBIE
        except psutil.NoSuchProcess:
            return True


def survivors(pgid: int, out: Path) -> list[psutil.Process]:
    """Live processes of the killed group, or naming the output directory (a stage that left the group)."""
    found = []
    for proc in psutil.process_iter(["pid", "cmdline", "status"]):
        try:
            if proc.pid == os.getpid() or proc.info["status"] == psutil.STATUS_ZOMBIE:
                continue
            if os.getpgid(proc.pid) == pgid or str(out) in " ".join(proc.info["cmdline"] or ()):
                found.append(proc)
        except (psutil.Error, ProcessLookupError):
            continue
    return found


def attempt(
    command: list[str],
    out: Path,
    log: Path,
    pending: list[Kill],
    last_lines: dict[str, str],
    env: dict[str, str],
    cwd: Path,
    timeout: float,
) -> Outcome:
    """Run ``command`` (output to ``log``) until the first of ``pending`` that can happen is due, then SIGKILL the
    process group; kills passed over or done are removed from ``pending``."""
    outcome = Outcome()
    with log.open("w") as sink:  # a file, not a pipe: a full pipe would block the run
        proc = subprocess.Popen(command, cwd=cwd, env=env, stdout=sink, stderr=sink, start_new_session=True)
    run, tail = _Run(time.monotonic()), _LogTail(log)
    trigger = _Trigger(pending[0], out, proc.pid, last_lines) if pending else None
    while True:
        now = time.monotonic()
        run.read(tail.lines(), now)
        if trigger is not None:
            due = trigger.due(run, now)
            if isinstance(due, str):
                outcome.missed.append((pending.pop(0), due))
                trigger = _Trigger(pending[0], out, proc.pid, last_lines) if pending else None
                continue
            if due:
                outcome.kill = pending.pop(0)
                break
        if proc.poll() is not None:
            break
        if now - run.began > timeout:
            outcome.timed_out = True
            break
        time.sleep(_POLL_S)
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
        killed = time.monotonic()
        proc.wait()
        run.read(tail.lines(), killed)  # what the run had logged before it died
        outcome.at = killed - run.began
        outcome.hit, outcome.into = run.where(killed)
        recorded = read_progress(out)
        outcome.recorded = outcome.hit in recorded
        outcome.survivors = _reap(proc.pid, out)
    else:
        outcome.code = proc.returncode
        run.read(tail.lines(), time.monotonic())
        if trigger is not None:
            outcome.missed.append((pending.pop(0), "the run ended first"))
    outcome.started, outcome.skipped = list(run.starts), run.skipped
    outcome.seconds = time.monotonic() - run.began
    return outcome


def _reap(pgid: int, out: Path) -> list[str]:
    """Wait up to 5 s for the killed group to be gone; SIGKILL and name what is left."""
    deadline = time.monotonic() + _SURVIVOR_WAIT_S
    while (left := survivors(pgid, out)) and time.monotonic() < deadline:
        time.sleep(0.1)
    names = []
    for proc in left:
        try:
            names.append(f"{proc.pid} {' '.join(proc.cmdline())[:120]}")
            proc.kill()
        except psutil.Error:
            continue
    return names
