"""`pipeline run` end to end on a tiny LIBERO-OBJECT protocol, as the console command in subprocesses.

Real scenes and scripted-expert demos made by the run (task 0 as the base task, task 6 as the one lifelong
stage, one demo each), the ``tiny`` preset, one 40-step eval episode per stage. The uninterrupted run happens
once per module; the kill harness's short version (bench/kill_harness.py) kills a second run three times and
compares its results with it. LIBERO-GOAL's end-to-end run is in ``test_run_e2e_goal.py`` so that pytest-xdist
can run it beside this module.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import NamedTuple

import pytest
import torch
from e2e_common import ALGOS, MAX_STEPS, REPO, TIMEOUT_S, TINY_RUN, pretrained_checkpoint, run_cli

from eval.metrics import compute_metrics
from featurestore.persist import from_dict, to_dict
from pipeline.run import RunConfig, plan_stages
from pipeline.run_progress import read_progress

sys.path.insert(0, str(REPO / "bench"))
from kill_harness import Reference, run_harness, write_results  # noqa: E402
from kill_plan import Kill  # noqa: E402

pytestmark = pytest.mark.sim

BASE_TASK = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"  # LIBERO-OBJECT task 0
LIFELONG_TASK = "pick_up_the_butter_and_place_it_in_the_basket"  # task 6, lifelong stage 1
STAGE_START = re.compile(r"\[\d+/\d+\] (\S+): pipeline ")
STAGE_SKIPPED = re.compile(r"\[\d+/\d+\] (\S+): finished earlier \(\d+ s\), skipped")


def _run(out: Path) -> subprocess.CompletedProcess:
    return run_cli(TINY_RUN, out)


def _runs(out: Path) -> list[Path]:
    return [out / "lifelong" / f"{algo}_seed0" for algo in ALGOS]


def _episodes(run: Path) -> list[dict]:
    """The eval's episode records without the fields that describe the machine (wall time, worker)."""
    lines = (run / "eval" / "episodes.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(line).items() if k not in ("wall_s", "worker")} for line in lines]


class Finished(NamedTuple):
    """The uninterrupted tiny run: its OUT, its process (stdout, stderr), when it started (``time.time()``) and
    how long it took."""

    out: Path
    process: subprocess.CompletedProcess
    started: float
    seconds: float


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> Finished:
    out = tmp_path_factory.mktemp("e2e") / "run"
    started, began = time.time(), time.monotonic()
    process = _run(out)
    return Finished(out, process, started, time.monotonic() - began)


def test_tiny_run_completes_and_a_rerun_skips_every_stage(finished):
    out, first = finished.out, finished.process
    config = from_dict(RunConfig, json.loads((out / "run_config.json").read_text()))
    assert config.demo_tasks == "0,6" and config.algos == ALGOS and config.out == str(out)
    planned = plan_stages(config)
    names = [s.name for s in planned]
    assert STAGE_START.findall(first.stderr) == names  # every stage ran, in order
    progress = read_progress(out)
    assert sorted(progress) == sorted(names)
    assert all(progress[s.name]["config"] == to_dict(s.config) for s in planned)
    assert sorted(p.stem for p in (out / "configs").glob("*.yaml")) == sorted(
        n.replace(":", "_") for n in names
    )
    assert pretrained_checkpoint(out)["meta"]["task_names"] == [BASE_TASK]  # the base task that has demos

    report = out / "report" / "report.md"
    assert first.stdout.rstrip().endswith(f"report: {report}")
    text = report.read_text()
    table = json.loads((out / "report" / "report.json").read_text())["table_markdown"]
    assert table in first.stdout and table in text
    for algo in ALGOS:
        assert re.search(rf"^\| {algo} \| ", table, re.M)
    for run in _runs(out):
        matrix = json.loads((run / "eval" / "success_matrix.json").read_text())
        records = _episodes(run)
        assert len(records) == 1 and records[0]["stage"] == 0
        assert records[0]["task"] == matrix["tasks"][0] == LIFELONG_TASK
        assert 1 <= records[0]["steps"] <= MAX_STEPS and (
            records[0]["success"] or records[0]["steps"] == MAX_STEPS
        )
        assert matrix["r"] == [[float(records[0]["success"])]]
        expected = compute_metrics(matrix["r"])
        fwt, nbt, auc = (matrix["metrics"][k] for k in ("fwt", "nbt", "auc"))
        assert math.isfinite(fwt) and math.isfinite(auc) and 0.0 <= fwt <= 1.0
        assert (fwt, auc) == (expected.fwt, expected.auc) == (matrix["r"][0][0],) * 2
        assert nbt is None and math.isnan(expected.nbt)  # one lifelong task: NBT is undefined
        assert f"{run.name.split('_seed')[0]}/libero_object/seed0" in text

    outputs = [
        out / "demos" / "libero_object" / f"{LIFELONG_TASK}_demo.hdf5",
        out / "pretrain" / "policy.pt",
        out / "latents.zarr" / "zarr.json",
        *[run / "stages" / "stage_00.safetensors" for run in _runs(out)],
        *[run / "eval" / "episodes.jsonl" for run in _runs(out)],
        report,
    ]
    before = {p: p.stat().st_mtime_ns for p in outputs}
    again = _run(out)
    assert STAGE_START.findall(again.stderr) == []
    assert STAGE_SKIPPED.findall(again.stderr) == names
    assert again.stdout.strip() == f"report: {report}"
    assert {p: p.stat().st_mtime_ns for p in outputs} == before
    assert read_progress(out) == progress


def test_killed_three_times_and_resumed_ends_as_the_uninterrupted_run(finished, tmp_path):
    """The kill harness's short version (bench/kill_harness.py, issue 42) against the finished run: SIGKILLed
    (the whole process group) mid-pretraining (as its first epoch's checkpoint appears), right after the
    sequential lifelong process has exited but before the run has recorded it done, and once the mlr eval has
    logged its last line; resumed after each. Its stores, checkpoints, tables, success matrices and metrics equal
    the uninterrupted run's, nothing outlives a kill, and one more run skips every stage. Event kills, not times,
    so that a busy or idle machine hits the same points."""
    reference = Reference(finished.out, finished.started, finished.seconds)
    planned = [
        Kill("written", "pretrain", path="pretrain/policy.pt"),  # its first epoch's checkpoint
        Kill("exited", "lifelong:sequential:seed0"),
        Kill("last-line", "eval:mlr_seed0"),
    ]
    report = run_harness(tmp_path / "work", reference, planned, time_limit=TIMEOUT_S)
    write_results(report, tmp_path / "kill_harness.md", ["test_run_e2e"], (0.0, 0.0, 0.0))
    assert [k.kill for k in report.kills] == planned, tmp_path / "kill_harness.md"
    assert [k.hit for k in report.kills] == [k.anchor for k in planned]
    assert report.kills[1].recorded is False  # killed between the stage's exit and its done marker
    assert report.differences == []
    assert report.failed == [] and report.final.code == 0 and not report.not_run
    assert all(k.survivors == [] for k in report.kills)  # the process group died with the run
    assert "resuming from" in (tmp_path / "work" / "logs" / "attempt_002.log").read_text()  # the pretraining
    assert report.rerun.code == 0 and report.rerun.started == []  # every stage was recorded done
    assert (
        report.compared["zarr"] == 3 and report.compared[".safetensors"] == 3 and report.compared[".pt"] == 1
    )


def test_a_front_per_seed_pretrains_two_fronts_from_one_step_store(finished, tmp_path):
    """`--fronts per-seed` (the finished run's demos copied in: the demos stages accept them as they are): the
    base tasks' backbone features are encoded once, each seed pretrains its own front from them (different
    weights), encodes its own latents, and its lifelong run trains from both; a report over the two seeds."""
    out = tmp_path / "run"
    shutil.copytree(finished.out / "demos", out / "demos")
    argv = [*TINY_RUN, "--fronts", "per-seed"]
    argv[argv.index("--seeds") + 1], argv[argv.index("--algos") + 1] = "0,1", "mlr"
    done = run_cli(argv, out)
    config = from_dict(RunConfig, json.loads((out / "run_config.json").read_text()))
    assert STAGE_START.findall(done.stderr) == [s.name for s in plan_stages(config)]
    assert (out / "base_backbone.zarr" / "zarr.json").is_file()
    fronts = {}
    for seed in (0, 1):
        front = out / f"pretrain_seed{seed}"
        assert not (front / "backbone.zarr").exists()  # trained from the one step store
        checkpoint = torch.load(front / "policy.pt", map_location="cpu", weights_only=False)
        assert checkpoint["config"]["train"]["seed"] == seed
        fronts[seed] = checkpoint["state_dict"]
        run = json.loads((out / "lifelong" / f"mlr_seed{seed}" / "run.json").read_text())
        assert run["pretrain_checkpoint"] == str(front / "policy.pt")
        assert run["store"] == str(out / f"latents_seed{seed}.zarr")
    assert any(not torch.equal(fronts[0][k], fronts[1][k]) for k in fronts[0])
    assert (out / "report" / "report.md").is_file()
