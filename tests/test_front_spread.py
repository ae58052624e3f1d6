"""bench/front_spread.py: a front's base-task successes, counted whole or within a shorter horizon."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from eval.records import EpisodeLog, EpisodeRecord

SCRIPT = Path(__file__).resolve().parents[1] / "bench" / "front_spread.py"


def _module():
    spec = importlib.util.spec_from_file_location("front_spread", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _eval_dir(tmp_path: Path, episodes: list[tuple[str, int, bool]]) -> Path:
    """An eval --out directory holding ``episodes`` as (task, steps, success)."""
    log = EpisodeLog(tmp_path / "episodes.jsonl")
    cells: dict[str, list[int]] = {}
    for number, (task, steps, success) in enumerate(episodes):
        log.append(
            EpisodeRecord(-1, "libero_goal", task, "base", number, number, number, steps, success, 1.0)
        )
        cell = cells.setdefault(task, [0, 0])
        cell[0] += success
        cell[1] += 1
    cells_json = [{"task": t, "successes": s, "episodes": n} for t, (s, n) in cells.items()]
    (tmp_path / "summary.json").write_text(json.dumps({"cells": cells_json}))
    return tmp_path


def test_successes_within_a_horizon_count_only_the_earlier_ones(tmp_path: Path) -> None:
    spread = _module()
    runs = [("wine", 282, True), ("wine", 461, True), ("wine", 600, False), ("plate", 130, True)]
    eval_dir = _eval_dir(tmp_path, runs)
    assert spread.base_successes(eval_dir) == {"wine": (2, 3), "plate": (1, 1)}
    assert spread.base_successes(eval_dir, within=300) == {"wine": (1, 3), "plate": (1, 1)}


def test_a_horizon_beyond_the_evaluations_is_refused(tmp_path: Path) -> None:
    spread = _module()
    eval_dir = _eval_dir(tmp_path, [("wine", 282, True), ("wine", 300, False)])
    with pytest.raises(SystemExit, match="stopped at 300 steps, before --within 600"):
        spread.base_successes(eval_dir, within=600)
