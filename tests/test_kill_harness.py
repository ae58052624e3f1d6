"""The kill harness (bench/kill_harness.py, issue 42). Its short version (`sim`): the tiny protocol's `pipeline
run`, once uninterrupted, then SIGKILLed (the whole process group) at 3 seeded points and resumed after each, ends
with the same stores, checkpoints, tables, success matrices and metrics as the uninterrupted run. Seed 7 draws a
kill in the middle of the lifelong tasks' backbone encode, one right after the sequential run's lifelong process
has exited but before `pipeline run` has recorded it done, and one during the report. The recorded run with
N >= 30 kills is bench/results/kill_harness.md. Without the simulator: the plan covers every stage, and the
comparison finds what a kill could leave behind.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from kill_compare import compare_runs  # noqa: E402
from kill_harness import run_harness, write_results  # noqa: E402
from kill_plan import RUN_START, STAGE_KINDS, StageSpan, draw_kills, thinned  # noqa: E402

SEED, KILLS = 7, 3
TIME_LIMIT_S = 2400  # a hang guard; ~7 min un-niced on the 2-core VM (two tiny runs and the kills' resumes)


@pytest.mark.sim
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


def test_the_plan_hits_every_stage_with_every_kind_and_is_seeded():
    spans = [StageSpan("a", 5.0, 20.0), StageSpan("b", 20.0, 21.0), StageSpan("c", 21.0, 60.0)]
    plan = draw_kills(spans, total=61.0, seed=3, uniform=20)
    for span in spans:
        assert {k.kind for k in plan if k.anchor == span.name} >= set(STAGE_KINDS)
    uniform = [k for k in plan if k.kind == "uniform"]
    assert len(uniform) == 20 and all(k.offset >= 0 for k in uniform)
    assert all(k.offset < 5.0 for k in uniform if k.anchor == RUN_START)
    order = [RUN_START, "a", "b", "c"]
    assert [order.index(k.anchor) for k in plan] == sorted(order.index(k.anchor) for k in plan)
    ends = [k for k in plan if k.kind == "end"]
    assert all(
        span.seconds - 1.5 <= k.offset <= span.seconds + 0.3 for k, span in zip(ends, spans, strict=True)
    )
    assert draw_kills(spans, 61.0, 3, 20) == plan and draw_kills(spans, 61.0, 4, 20) != plan
    assert len(draw_kills(spans, 61.0, 3, 20, count=3)) == 3
    kept, dropped = thinned(plan, 4)  # what fits a time limit: the exited kills, then the first mid one
    assert [k.kind for k in kept] == ["mid", "exited", "exited", "exited"] and len(dropped) == len(plan) - 4
    assert kept == [k for k in plan if k in kept]  # in the plan's order


def test_the_comparison_finds_changed_values_and_leftovers_not_times(tmp_path):
    import json

    import torch
    from safetensors.torch import save_file

    got, want = tmp_path / "got", tmp_path / "want"
    for root, value, wall in ((got, 0.5, 9.1), (want, 0.25, 3.2)):
        (root / "logs").mkdir(parents=True)
        (root / "logs" / "x.log").write_text(f"took {wall} s")  # logs are left out
        (root / "summary.json").write_text(json.dumps({"rate": 1.0, "wall_s": wall, "cells": [{"n": 1}]}))
        (root / "m.json").write_text(json.dumps({"r": [[value]], "seconds": wall}))
        save_file({"w": torch.full((2,), value)}, root / "w.safetensors")
    (got / "episodes.jsonl").write_text('{"episode": 0}\n{"episode": 0}\n')
    (want / "episodes.jsonl").write_text('{"episode": 0}\n')
    (got / ".w.safetensors.tmp").write_bytes(b"half")
    differences, counts = compare_runs(got, want)
    assert counts == {".json": 2, ".jsonl": 1, ".safetensors": 1}
    assert sorted(d.split(":")[0] for d in differences) == [
        ".w.safetensors.tmp",
        "episodes.jsonl",
        "m.json.r[0][0]",
        "w.safetensors.w",
    ]
