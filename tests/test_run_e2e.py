"""`pipeline run` end to end on a tiny LIBERO-OBJECT protocol, as the console command in subprocesses.

Real scenes and scripted-expert demos made by the run (task 0 as the base task, task 6 as the one lifelong
stage, one demo each), the ``tiny`` preset, one 40-step eval episode per stage. The uninterrupted run happens
once per module; the kill test compares its results with a run killed twice. LIBERO-GOAL's end-to-end run is
in ``test_run_e2e_goal.py`` so that pytest-xdist can run it beside this module.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import signal
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
from e2e_common import (
    ALGOS,
    ENV,
    MAX_STEPS,
    REPO,
    TIMEOUT_S,
    TINY_RUN,
    cli_command,
    pretrained_checkpoint,
    run_cli,
)

from eval.metrics import compute_metrics
from featurestore.persist import from_dict, to_dict
from pipeline.run import PROGRESS_FILE, RunConfig, plan_stages
from train.lifelong.rundir import read_stage_checkpoint

pytestmark = pytest.mark.sim

BASE_TASK = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"  # LIBERO-OBJECT task 0
LIFELONG_TASK = "pick_up_the_butter_and_place_it_in_the_basket"  # task 6, lifelong stage 1
STAGE_START = re.compile(r"\[\d+/\d+\] (\S+): pipeline ")
STAGE_SKIPPED = re.compile(r"\[\d+/\d+\] (\S+): finished earlier \(\d+ s\), skipped")


def _command(out: Path) -> list[str]:
    return cli_command(TINY_RUN, out)


def _run(out: Path) -> subprocess.CompletedProcess:
    return run_cli(TINY_RUN, out)


def _kill_when(out: Path, log: Path, ready: Callable[[], bool]) -> None:
    """Start the run, SIGKILL its process group as soon as ``ready()`` holds; fail if it never does."""
    with log.open("w") as sink:  # a file, not a pipe: a full pipe would block the run
        proc = subprocess.Popen(
            _command(out), cwd=REPO, env=ENV, stdout=sink, stderr=sink, start_new_session=True
        )
        deadline = time.monotonic() + TIMEOUT_S
        try:
            while time.monotonic() < deadline and proc.poll() is None and not ready():
                time.sleep(0.02)
            assert proc.poll() is None, f"the run ended (exit {proc.returncode}) before the kill point"
            assert ready(), "the kill point was not reached in time"
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=60)


def _progress(out: Path) -> dict:
    path = out / PROGRESS_FILE
    return json.loads(path.read_text()) if path.is_file() else {}


def _runs(out: Path) -> list[Path]:
    return [out / "lifelong" / f"{algo}_seed0" for algo in ALGOS]


def _episodes(run: Path) -> list[dict]:
    """The eval's episode records without the fields that describe the machine (wall time, worker)."""
    lines = (run / "eval" / "episodes.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(line).items() if k not in ("wall_s", "worker")} for line in lines]


def _back_weights(run: Path) -> dict[str, torch.Tensor]:
    return read_stage_checkpoint(run / "stages" / "stage_00.safetensors")["back"]


@pytest.fixture(scope="module")
def finished(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess]:
    """The uninterrupted tiny run: its OUT and its process (stdout, stderr)."""
    out = tmp_path_factory.mktemp("e2e") / "run"
    return out, _run(out)


def test_tiny_run_completes_and_a_rerun_skips_every_stage(finished):
    out, first = finished
    config = from_dict(RunConfig, json.loads((out / "run_config.json").read_text()))
    assert config.demo_tasks == "0,6" and config.algos == ALGOS and config.out == str(out)
    planned = plan_stages(config)
    names = [s.name for s in planned]
    assert STAGE_START.findall(first.stderr) == names  # every stage ran, in order
    progress = _progress(out)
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
    assert _progress(out) == progress


def test_killed_twice_then_resumed_ends_where_the_uninterrupted_run_ends(finished, tmp_path):
    """SIGKILL mid-pretraining (after epoch 1 of 2) and mid-eval (an episode under way), then finish: same
    checkpoints, episode records and metrics as the uninterrupted run. The demos are copied from it (saving a
    minute of simulation); the demos stage still runs and must accept the complete files."""
    reference, _ = finished
    out = tmp_path / "run"
    shutil.copytree(reference / "demos", out / "demos")
    policy = out / "pretrain" / "policy.pt"

    _kill_when(out, tmp_path / "kill1.log", policy.is_file)
    meta = pretrained_checkpoint(out)["meta"]
    assert meta["epoch"] == 1 and not meta["complete"], "not killed mid-pretraining"
    assert sorted(_progress(out)) == ["demos", "demos:lifelong"]  # one at a time: planned before pretraining

    sequential, mlr = _runs(out)
    _kill_when(out, tmp_path / "kill2.log", (mlr / "eval" / "eval_config.json").is_file)
    progress = _progress(out)
    assert "eval:sequential_seed0" in progress and "eval:mlr_seed0" not in progress
    assert not (mlr / "eval" / "success_matrix.json").exists(), "not killed mid-eval"

    resumed = _run(out)
    assert STAGE_START.findall(resumed.stderr) == ["eval:mlr_seed0", "report"]
    assert "resuming from" not in resumed.stderr  # pretraining had been resumed by the second run
    assert "resuming from" in (tmp_path / "kill2.log").read_text()

    expected, got = pretrained_checkpoint(reference), pretrained_checkpoint(out)
    assert got["meta"]["epoch_losses"] == expected["meta"]["epoch_losses"]
    assert expected["state_dict"].keys() == got["state_dict"].keys()
    assert all(torch.equal(v, got["state_dict"][k]) for k, v in expected["state_dict"].items())
    for run, ref in zip(_runs(out), _runs(reference), strict=True):
        weights, ref_weights = _back_weights(run), _back_weights(ref)
        assert weights.keys() == ref_weights.keys()
        assert all(torch.equal(v, weights[k]) for k, v in ref_weights.items()), run.name
        assert _episodes(run) == _episodes(ref)
        matrix = json.loads((run / "eval" / "success_matrix.json").read_text())
        assert matrix == json.loads((ref / "eval" / "success_matrix.json").read_text())
    table = json.loads((out / "report" / "report.json").read_text())["table"]
    assert table == json.loads((reference / "report" / "report.json").read_text())["table"]


def test_a_front_per_seed_pretrains_two_fronts_from_one_step_store(finished, tmp_path):
    """`--fronts per-seed` (the finished run's demos copied in: the demos stages accept them as they are): the
    base tasks' backbone features are encoded once, each seed pretrains its own front from them (different
    weights), encodes its own latents, and its lifelong run trains from both; a report over the two seeds."""
    out = tmp_path / "run"
    shutil.copytree(finished[0] / "demos", out / "demos")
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
