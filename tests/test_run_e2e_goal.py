"""`pipeline run` end to end on a tiny LIBERO-GOAL protocol with generated demos, as the console command.

Its own module so that pytest-xdist (``--dist loadfile``) runs it beside ``test_run_e2e.py``.
"""

from __future__ import annotations

import json

import pytest
from e2e_common import MAX_STEPS, pretrained_checkpoint, run_cli

from train.protocols import get_protocol, task_name

pytestmark = pytest.mark.sim


def test_generated_goal_protocol_runs_the_chosen_tasks_and_names_the_ones_left_out(tmp_path):
    """`pipeline run --suite libero_goal --tasks 1,6,8` with generated demos: one base and two lifelong tasks,
    so two stages, and the report names the lifelong tasks left out."""
    out = tmp_path / "goal"
    argv = ["run", "--suite", "libero_goal", "--preset", "tiny", "--demos-base", "1", "--demos-lifelong", "1"]
    argv += ["--tasks", "1,6,8", "--algos", "mlr", "--episodes", "1", "--max-steps", str(MAX_STEPS)]
    # one worker: no pool or cluster start-ups (test_rollout and test_encode cover those)
    run_cli([*argv, "--workers", "1"], out)
    goal = get_protocol("libero_goal")
    names = {t.index: task_name(t) for t in goal.base + goal.lifelong}
    assert pretrained_checkpoint(out)["meta"]["task_names"] == [names[1]]
    run = out / "lifelong" / "mlr_seed0"
    lifelong = [names[6], names[8]]
    assert json.loads((run / "run.json").read_text())["stages"] == [[t] for t in lifelong]
    matrix = json.loads((run / "eval" / "success_matrix.json").read_text())
    assert matrix["tasks"] == lifelong and len(matrix["r"]) == 2 and matrix["metrics"] is not None
    report = (out / "report" / "report.md").read_text()
    missing = f"not covered: {names[7]}, {names[9]}"
    assert f"LIBERO-GOAL: these runs cover 2 of the protocol's 4 lifelong tasks; {missing}" in report
