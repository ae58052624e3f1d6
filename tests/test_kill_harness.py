"""The kill harness's short version (bench/kill_harness.py, issue 42): the tiny protocol's `pipeline run`, once
uninterrupted, then SIGKILLed (the whole process group) at 3 seeded points and resumed after each, ends with the
same stores, checkpoints, tables, success matrices and metrics as the uninterrupted run. Seed 7 draws a kill in
the middle of the lifelong tasks' backbone encode, one right after the sequential run's lifelong process has
exited but before `pipeline run` has recorded it done, and one during the report. The recorded run with N >= 30
kills is bench/results/kill_harness.md.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from kill_harness import run_harness, write_results  # noqa: E402

pytestmark = pytest.mark.sim

SEED, KILLS = 7, 3
TIME_LIMIT_S = 2400  # a hang guard; ~7 min un-niced on the 2-core VM (two tiny runs and the kills' resumes)


def test_a_run_killed_three_times_and_resumed_ends_as_the_uninterrupted_run(tmp_path):
    report = run_harness(tmp_path / "work", SEED, uniform=10, count=KILLS, time_limit=TIME_LIMIT_S)
    write_results(report, tmp_path / "kill_harness.md", ["test_kill_harness"], (0.0, 0.0, 0.0))
    assert [k.kill.kind for k in report.kills] == ["mid", "exited", "uniform"], tmp_path / "kill_harness.md"
    assert report.differences == []
    assert report.failed == [] and report.final.code == 0 and not report.not_run
    assert all(k.survivors == [] for k in report.kills)  # the process group died with the run
    assert report.rerun.code == 0 and report.rerun.started == []  # every stage was recorded done
    exited = report.kills[1]
    assert exited.hit == "lifelong:sequential:seed0"
    assert (
        report.compared["zarr"] == 3 and report.compared[".safetensors"] == 3 and report.compared[".pt"] == 1
    )
