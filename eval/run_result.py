"""One evaluated lifelong run as the report, the comparison and the seed tables read it (``RunResult``), in a
module of its own so that each of them can name it without importing another."""

from __future__ import annotations

import dataclasses
from pathlib import Path


@dataclasses.dataclass
class RunResult:
    """One evaluated run: where it is, what it is, its success matrix and metrics (None if incomplete)."""

    path: Path
    algo: str
    suite: str
    seed: int
    tasks: list[str]
    r: list[list[float | None]]
    stages: list[list[int]]
    metrics: dict[str, float | None] | None
    # successes and episodes per cell (None inside: not evaluated); None where the files recorded no counts
    successes: list[list[int | None]] | None = None
    episodes: list[list[int | None]] | None = None

    @property
    def label(self) -> str:
        return f"{self.algo}/{self.suite}/seed{self.seed}"
