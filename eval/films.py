"""Which episodes ``pipeline report`` films by default: one failing and one succeeding episode of each method's
last evaluated stage, so that a cell of the success matrix can be understood from what the robot did.

Per method and suite the run of the lowest seed is filmed; of its records at its last evaluated stage, the first
failure and the first success in task order (its lifelong tasks in matrix order, then any base tasks by name)
and episode order. A run that cannot be re-run (no ``eval_config.json`` or lifelong run file, a missing
checkpoint) is not filmed, and the report says why. The filming itself is ``eval.report.episode_video``.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from eval.records import EpisodeLog, EpisodeRecord
from eval.run_result import RunResult


@dataclasses.dataclass(frozen=True)
class FilmChoice:
    """A recorded episode to re-run and film, and the method it shows."""

    run: Path
    algo: str
    suite: str
    seed: int
    record: EpisodeRecord

    @property
    def file_name(self) -> str:
        outcome = "success" if self.record.success else "failure"
        return f"film_{self.algo}_{self.suite}_seed{self.seed}_stage{self.record.stage + 1}_{outcome}.mp4"


def choose_films(results: list[RunResult]) -> tuple[list[FilmChoice], list[str]]:
    """The episodes to film (``FilmChoice``) and, per method not filmed, a line saying why."""
    first: dict[tuple[str, str], RunResult] = {}
    for res in sorted(results, key=lambda r: r.seed):
        first.setdefault((res.suite, res.algo), res)
    choices: list[FilmChoice] = []
    notes: list[str] = []
    for (suite, algo), res in first.items():
        reason = unfilmable(res.path)
        if reason:
            notes.append(f"{algo} ({suite}, seed {res.seed}): not filmed, {reason}")
            continue
        records = EpisodeLog(Path(res.path) / "eval" / "episodes.jsonl").read()
        if not records:
            notes.append(f"{algo} ({suite}, seed {res.seed}): not filmed, no recorded episode")
            continue
        last = max(r.stage for r in records)
        order = {task: j for j, task in enumerate(res.tasks)}
        at_last = sorted(
            (r for r in records if r.stage == last),
            key=lambda r: (order.get(r.task, len(order)), r.task, r.episode),
        )
        for outcome in (False, True):
            record = next((r for r in at_last if r.success == outcome), None)
            if record is not None:
                choices.append(FilmChoice(Path(res.path), algo, suite, res.seed, record))
    return choices, notes


def unfilmable(run: str | Path) -> str | None:
    """Why the episodes of ``run`` cannot be re-run as recorded, or None when they can."""
    from train.lifelong.rundir import RUN_FILE, LifelongRunDir

    run = Path(run)
    for needed in (run / RUN_FILE, run / "eval" / "eval_config.json", run / "eval" / "episodes.jsonl"):
        if not needed.is_file():
            return f"no {needed}"
    lifelong = LifelongRunDir(run)
    checkpoint = Path(lifelong.meta["pretrain_checkpoint"])
    if not checkpoint.is_file():
        return f"its pretraining checkpoint {checkpoint} is gone"
    if not lifelong.stages:
        return "no finished stage"
    return None
