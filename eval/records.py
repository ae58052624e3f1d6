"""Append-only episode records (JSON lines) from which eval results are derived, and resume bookkeeping.

One line per finished episode. A line is written whole (a short write on a nearly full disk is continued until
the disk refuses) and fsync'd, so a crash or a full disk loses at most the episode in flight; a torn last line
(no newline) is cut off when the file is next opened for appending.
The success matrix and per-task rates are computed from the records, never kept separately, so any result
can be audited back to its episodes.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
from collections import defaultdict
from collections.abc import Iterable
from pathlib import Path

from featurestore.errors import InputError, naming

log = logging.getLogger(__name__)

#: Stage label of an eval of a checkpoint given directly (``pipeline eval --checkpoint``), not a lifelong stage.
CHECKPOINT_STAGE = -1


@dataclasses.dataclass(frozen=True)
class EpisodeSpec:
    """What to run: which policy (stage), task, episode number, init state and seed."""

    stage: int
    suite: str
    task: str
    split: str  # "lifelong" | "base"
    episode: int
    init_index: int
    seed: int

    @property
    def key(self) -> tuple[int, str, int]:
        return (self.stage, self.task, self.episode)


@dataclasses.dataclass(frozen=True)
class EpisodeRecord:
    """A finished episode: its spec plus outcome, length, wall time and where it ran."""

    stage: int
    suite: str
    task: str
    split: str
    episode: int
    init_index: int
    seed: int
    steps: int
    success: bool
    wall_s: float
    worker: str = ""

    @property
    def key(self) -> tuple[int, str, int]:
        return (self.stage, self.task, self.episode)

    @classmethod
    def of(cls, spec: EpisodeSpec, steps: int, success: bool, wall_s: float, worker: str) -> EpisodeRecord:
        return cls(**dataclasses.asdict(spec), steps=steps, success=success, wall_s=wall_s, worker=worker)


_FIELDS = {f.name for f in dataclasses.fields(EpisodeRecord)}


class EpisodeLog:
    """The append-only JSONL file of episode records at ``path``."""

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)

    def read(self) -> list[EpisodeRecord]:
        """All complete records, first occurrence of each key kept; a torn last line is skipped."""
        if not self.path.exists():
            return []
        text = self.path.read_text()
        lines = text.split("\n")
        complete, tail = lines[:-1], lines[-1]
        if tail:
            log.warning("%s: ignoring a torn last line (%d bytes)", self.path, len(tail))
        seen: dict[tuple[int, str, int], EpisodeRecord] = {}
        for number, line in enumerate(complete, start=1):
            if not line.strip():
                continue
            record = self._parse(line, number)
            if record.key in seen:
                log.warning(
                    "%s:%d: duplicate record for %s, keeping the first", self.path, number, record.key
                )
                continue
            seen[record.key] = record
        return list(seen.values())

    def _parse(self, line: str, number: int) -> EpisodeRecord:
        try:
            data = json.loads(line)
        except json.JSONDecodeError as err:
            raise InputError(f"{self.path}:{number}: not a JSON record ({err})") from None
        if not isinstance(data, dict) or set(data) != _FIELDS:
            got = sorted(data) if isinstance(data, dict) else type(data).__name__
            raise InputError(f"{self.path}:{number}: record keys {got}, expected {sorted(_FIELDS)}")
        return EpisodeRecord(**data)

    def done_keys(self) -> set[tuple[int, str, int]]:
        return {r.key for r in self.read()}

    def append(self, record: EpisodeRecord) -> None:
        """Append one record durably (one write + fsync). On a nearly full disk ``write`` may take part of the
        line: the rest is written until the disk refuses with ENOSPC (an ``OSError`` naming this file), so a
        record that is not whole is never taken as written; its torn part is cut by the next append."""
        self._cut_torn_tail()
        line = (json.dumps(dataclasses.asdict(record), sort_keys=True) + "\n").encode()
        with naming(self.path, "appending an episode record"):
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
            try:
                written = 0
                while written < len(line):
                    written += os.write(fd, line[written:])
                os.fsync(fd)
            finally:
                os.close(fd)

    def _cut_torn_tail(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if not self.path.exists() or self.path.stat().st_size == 0:
            return
        with open(self.path, "rb+") as f:
            f.seek(-1, os.SEEK_END)
            if f.read(1) == b"\n":
                return
            f.seek(0)
            data = f.read()
            keep = data.rfind(b"\n") + 1
            log.warning("%s: cutting a torn last line (%d bytes)", self.path, len(data) - keep)
            f.truncate(keep)


def success_rates(records: Iterable[EpisodeRecord]) -> dict[tuple[int, str], tuple[int, int]]:
    """(stage, task) -> (successes, episodes)."""
    counts: dict[tuple[int, str], list[int]] = defaultdict(lambda: [0, 0])
    for r in records:
        c = counts[(r.stage, r.task)]
        c[0] += int(r.success)
        c[1] += 1
    return {k: (v[0], v[1]) for k, v in counts.items()}


def success_matrix(
    records: Iterable[EpisodeRecord], stages: list[int], tasks: list[str]
) -> list[list[float | None]]:
    """``r[i][j]`` = success rate of task ``tasks[j]`` under stage ``stages[i]``; ``None`` where not evaluated."""
    rates = success_rates(records)
    rows = []
    for stage in stages:
        row: list[float | None] = []
        for task in tasks:
            s, n = rates.get((stage, task), (0, 0))
            row.append(s / n if n else None)
        rows.append(row)
    return rows
