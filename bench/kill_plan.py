"""Where bench/kill_harness.py kills a `pipeline run`: seeded kill points over an uninterrupted run's stage timeline.

A reference run's ``progress.json`` gives each stage's span (seconds since the run started). Kills are placed
relative to a stage's start as the killed run sees it, so that a point drawn on the reference timeline lands in
the same stage however much earlier work a resume skips. Kinds:

- ``uniform``: a time drawn over the reference run's whole duration, as (stage it falls in, time into it);
  before the first stage starts it is measured from the run's own start;
- ``mid``: a time in the middle of a stage (20-80% of its reference duration), so every stage is hit;
- ``end``: bunched around the stage's reference end (END_WINDOW_S), its last writes and the exit;
- ``last-line``: as soon as the stage's log shows its last line in the reference run (its results written, the
  process not yet gone);
- ``exited``: as soon as the stage's process has exited, before the run writes its done marker (progress.json);
- ``written``: as soon as the stage has written a given file (``Kill.path``, relative to the run's directory),
  e.g. its first checkpoint; never drawn, for plans written by hand (the test's).
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from pathlib import Path

#: The anchor of a kill timed from the run's own start (before its first stage).
RUN_START = "(run start)"
KINDS = ("uniform", "mid", "end", "last-line", "exited", "written")
#: Per-stage kinds (``uniform`` draws are counted separately).
STAGE_KINDS = ("mid", "end", "last-line", "exited")
#: The kinds a time-bounded harness keeps longest when the remaining kills do not fit (``thinned``): every stage
#: keeps its ``exited`` kill, then its ``mid`` kill, as long as possible.
KEEP_ORDER = ("exited", "written", "mid", "last-line", "end", "uniform")
#: ``end`` kills fall in [end - 1.5 s, end + 0.3 s] of the stage's reference span.
END_WINDOW_S = (-1.5, 0.3)


@dataclass(frozen=True)
class StageSpan:
    """One stage of the reference run, in seconds since the run started."""

    name: str
    start: float
    end: float

    @property
    def seconds(self) -> float:
        return self.end - self.start


@dataclass(frozen=True)
class Kill:
    """One planned SIGKILL: ``offset`` seconds after ``anchor`` (a stage's start, or RUN_START) starts in the
    killed run, or for the event kinds the moment that event happens in stage ``anchor``."""

    kind: str
    anchor: str
    offset: float = 0.0
    path: str = ""  # the file a ``written`` kill waits for, relative to the run's directory

    def describe(self) -> str:
        if self.kind in ("last-line", "exited"):
            return f"{self.kind} of {self.anchor}"
        if self.kind == "written":
            return f"{self.anchor} wrote {self.path}"
        return f"{self.kind}: {self.anchor} +{self.offset:.2f} s"


def timeline(out: Path, run_started: float) -> list[StageSpan]:
    """The stages of a finished run in the order they started, from its ``progress.json`` (``time.time()``
    stamps) and the wall-clock time its command was started."""
    from pipeline.run_progress import read_progress

    progress = read_progress(out)
    spans = [StageSpan(n, p["started"] - run_started, p["ended"] - run_started) for n, p in progress.items()]
    return sorted(spans, key=lambda s: s.start)


def draw_kills(
    spans: list[StageSpan], total: float, seed: int, uniform: int, count: int | None = None
) -> list[Kill]:
    """Every stage's STAGE_KINDS kills plus ``uniform`` times drawn over ``total`` seconds, in the order a run
    meets them; ``count``: only that many of them, drawn at random (the short version)."""
    rng = random.Random(seed)
    order = {s.name: i for i, s in enumerate(spans)}
    kills = []
    for span in spans:
        kills.append(Kill("mid", span.name, round(rng.uniform(0.2, 0.8) * span.seconds, 2)))
        kills.append(Kill("end", span.name, round(max(0.0, span.seconds + rng.uniform(*END_WINDOW_S)), 2)))
        kills += [Kill("last-line", span.name), Kill("exited", span.name)]
    for _ in range(uniform):
        at = rng.uniform(0.0, total)
        ahead = [s for s in spans if s.start <= at]
        if not ahead:
            kills.append(Kill("uniform", RUN_START, round(at, 2)))
        else:
            kills.append(Kill("uniform", ahead[-1].name, round(at - ahead[-1].start, 2)))
    if count is not None:
        kills = rng.sample(kills, min(count, len(kills)))
    durations = {s.name: s.seconds for s in spans}

    def met_at(kill: Kill) -> tuple[int, float]:
        """(stage, seconds into it) where a run meets the kill; an event near the stage's reference end."""
        stage = order.get(kill.anchor, -1)
        if kill.kind == "last-line":
            return stage, durations[kill.anchor] - 0.05
        if kill.kind == "exited":
            return stage, durations[kill.anchor] + 0.05
        return stage, kill.offset

    return sorted(kills, key=met_at)


def thinned(pending: list[Kill], room: int) -> tuple[list[Kill], list[Kill]]:
    """(kept, dropped): at most ``room`` of ``pending``, in their order, dropping the kinds last in KEEP_ORDER
    first and, among one kind, the later stages' first."""
    if len(pending) <= room:
        return pending, []
    ranked = sorted(range(len(pending)), key=lambda i: (KEEP_ORDER.index(pending[i].kind), i))
    keep = set(ranked[: max(0, room)])
    return (
        [k for i, k in enumerate(pending) if i in keep],
        [k for i, k in enumerate(pending) if i not in keep],
    )
