"""The kill harness (bench/kill_harness.py, issue 42) without the simulator: the plan covers every stage, and the
comparison finds what a kill could leave behind. Its short version with real runs (three kills) is in
tests/test_run_e2e.py, against that module's uninterrupted run; the recorded run with N >= 30 kills is
bench/results/kill_harness.md.
"""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

from kill_compare import compare_runs  # noqa: E402
from kill_plan import RUN_START, STAGE_KINDS, StageSpan, draw_kills, thinned  # noqa: E402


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


def test_the_comparison_finds_changed_values_and_leftovers_not_times_nor_paths(tmp_path):
    import json

    import torch
    from safetensors.torch import save_file

    got, want = tmp_path / "got", tmp_path / "want"
    for root, value, wall in ((got, 0.5, 9.1), (want, 0.25, 3.2)):
        (root / "logs").mkdir(parents=True)
        (root / "logs" / "x.log").write_text(f"took {wall} s")  # logs are left out
        summary = {
            "rate": 1.0,
            "wall_s": wall,
            "cells": [{"n": 1}],
            "out": str(root / "eval"),
        }  # its own path
        (root / "summary.json").write_text(json.dumps(summary))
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
