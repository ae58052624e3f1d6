"""The report's default films (``eval.films``, ``pipeline report``): which episodes are chosen, the runs that
cannot be filmed, and (sim) a real evaluated run's film: an mp4 of the replayed episode, linked from report.md;
``--no-video`` skips them."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_rollout import tiny_policy as tiny_policy  # noqa: F401 (a fixture)
from test_rollout import tiny_run as tiny_run  # noqa: F401 (a fixture)

from eval.films import choose_films
from eval.records import EpisodeLog, EpisodeRecord
from eval.run_result import RunResult
from pipeline.cli import main as cli_main
from train.lifelong.rundir import FORMAT_VERSION, RUN_FILE, stage_checkpoint_path

TASKS = ["butter", "milk"]


def _record(stage: int, task: str, episode: int, success: bool) -> EpisodeRecord:
    return EpisodeRecord(stage, "libero_object", task, "lifelong", episode, episode, 7, 10, success, 1.0)


def _run(root: Path, name: str, algo: str, seed: int, records: list[EpisodeRecord], config: bool = True):
    """A run directory with what filming needs (run file, pretraining and stage checkpoints, eval config and
    episode log; the files only need to exist for the choice) and its ``RunResult``."""
    run = root / name
    (run / "eval").mkdir(parents=True)
    (run / "stages").mkdir()
    checkpoint = root / "policy.pt"
    checkpoint.write_bytes(b"")
    meta = {
        "schema_version": FORMAT_VERSION,
        "suite": "libero_object",
        "algo": algo,
        "config": {"seed": seed},
        "stages": [[t] for t in TASKS],
        "lifelong_tasks": TASKS,
        "base_tasks": [],
        "pretrain_checkpoint": str(checkpoint),
        "trainable": ["back.decoder", "back.head"],
    }
    (run / RUN_FILE).write_text(json.dumps(meta))
    for stage in (0, 1):
        stage_checkpoint_path(run, stage).write_bytes(b"")
    if config:
        (run / "eval" / "eval_config.json").write_text("{}")
    log = EpisodeLog(run / "eval" / "episodes.jsonl")
    for record in records:
        log.append(record)
    return RunResult(run, algo, "libero_object", seed, TASKS, [], [], None)


def test_one_failure_and_one_success_of_each_methods_last_stage(tmp_path):
    mixed = [
        _record(0, "butter", 0, True),  # an earlier stage: never chosen
        _record(1, "milk", 0, True),
        _record(1, "milk", 1, False),
        _record(1, "butter", 1, True),  # butter comes first in the run's task order, milk after
        _record(1, "butter", 0, False),
    ]
    results = [
        _run(tmp_path, "mlr1", "mlr", 1, [_record(1, "butter", 0, False)]),
        _run(tmp_path, "mlr0", "mlr", 0, mixed),  # the lowest seed is filmed
        _run(tmp_path, "seq0", "sequential", 0, [_record(1, "milk", 0, False)]),  # no success: one film
        _run(tmp_path, "er0", "er", 0, mixed, config=False),
    ]
    choices, notes = choose_films(results)
    chosen = [(c.algo, c.seed, c.record.key, c.record.success) for c in choices]
    assert chosen == [
        ("mlr", 0, (1, "butter", 0), False),
        ("mlr", 0, (1, "butter", 1), True),
        ("sequential", 0, (1, "milk", 0), False),
    ]
    assert choices[1].file_name == "film_mlr_libero_object_seed0_stage2_success.mp4"
    assert notes == [f"er (libero_object, seed 0): not filmed, no {tmp_path / 'er0/eval/eval_config.json'}"]


def test_a_run_whose_checkpoint_is_gone_is_not_filmed(tmp_path):
    result = _run(tmp_path, "mlr0", "mlr", 0, [_record(1, "butter", 0, False)])
    (tmp_path / "policy.pt").unlink()
    choices, notes = choose_films([result])
    assert choices == [] and notes == [
        f"mlr (libero_object, seed 0): not filmed, its pretraining checkpoint {tmp_path / 'policy.pt'} is gone"
    ]


@pytest.mark.sim
def test_the_report_films_a_real_run_and_no_video_skips_it(tiny_run, tmp_path):
    import av

    _ckpt, run, _lifelong = tiny_run
    assert cli_main(["eval", "--run", str(run), "--episodes", "2", "--max-steps", "3"]) == 0
    out = tmp_path / "report"
    assert cli_main(["report", str(run), "--out", str(out), "--no-umap"]) == 0
    doc = json.loads((out / "report.json").read_text())
    (film,) = doc["films"]  # the untrained policy fails everywhere: no success to film
    assert (film["algo"], film["stage"], film["episode"], film["success"]) == ("sequential", 1, 0, False)
    assert film["matches_record"] and film["steps"] == 3 and doc["film_notes"] == []
    assert doc["films_seconds"] > 0
    with av.open(str(out / film["file"])) as container:
        frames = [f.to_ndarray(format="rgb24") for f in container.decode(container.streams.video[0])]
    assert len(frames) == 3 and frames[0].shape == (128, 256, 3) and np.ptp(frames[0]) > 0
    assert f"[{film['file']}]({film['file']})" in (out / "report.md").read_text()
    quiet = tmp_path / "quiet"
    assert cli_main(["report", str(run), "--out", str(quiet), "--no-umap", "--no-video"]) == 0
    assert "films" not in json.loads((quiet / "report.json").read_text()) and not list(quiet.glob("*.mp4"))
