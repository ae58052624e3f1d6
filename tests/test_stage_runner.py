"""`pipeline.stage_runner`: dependencies and the parallel limit are kept, a failure stops the rest, and a real
stage subprocess's output reaches the run's log and its own file."""

from __future__ import annotations

from pathlib import Path

import pytest

from pipeline import stage_runner
from pipeline.stage_runner import Stage, StageFailed, launch_subprocess, run_stages


class SlowStage:
    """Exits with ``code`` after ``polls`` polls; records what was running when it started."""

    def __init__(self, code: int, polls: int) -> None:
        self.code, self.polls, self.terminated = code, polls, False

    def poll(self) -> int | None:
        self.polls -= 1
        return self.code if self.polls <= 0 or self.terminated else None

    def terminate(self) -> None:
        self.terminated = True

    def kill(self) -> None:
        self.terminated = True

    def wait(self, timeout: float | None = None) -> int:
        return self.code


class Recorder:
    """Fake stage processes for ``run_stages``: what started when, the peak concurrency, what finished."""

    def __init__(self, exit_codes=None, polls=None) -> None:
        self.exit_codes, self.polls = exit_codes or {}, polls or {}
        self.running, self.started, self.finished, self.procs, self.peak = set(), [], [], {}, 0

    def launch(self, stage, log_path):
        self.running.add(stage.name)
        self.peak = max(self.peak, len(self.running))
        self.started.append((stage.name, set(self.finished)))
        proc = SlowStage(self.exit_codes.get(stage.name, 0), self.polls.get(stage.name, 2))
        self.procs[stage.name] = proc
        return proc

    def done(self, stage, began, ended):
        assert ended >= began
        self.running.discard(stage.name)
        self.finished.append(stage.name)

    def run(self, stages, parallel):
        run_stages(
            stages,
            parallel=parallel,
            log_dir=Path("unused"),
            on_start=lambda s: None,
            on_done=self.done,
            launch=self.launch,
        )
        return self


PLAN = [
    Stage("demos", ["demos"]),
    Stage("demos:lifelong", ["demos"], after=("demos",)),
    Stage("pretrain", ["pretrain"], after=("demos",)),
    Stage("encode", ["encode"], after=("pretrain", "demos:lifelong", "encode:backbone")),  # one not planned
    Stage("lifelong:a", ["lifelong"], after=("encode",)),
    Stage("lifelong:b", ["lifelong"], after=("encode",)),
    Stage("eval:a", ["eval"], after=("lifelong:a",)),
    Stage("eval:b", ["eval"], after=("lifelong:b",)),
    Stage("report", ["report"], after=("eval:a", "eval:b")),
]


@pytest.mark.parametrize("parallel", [1, 2, 3])
def test_every_stage_starts_after_what_it_needs_and_no_more_than_parallel_run(parallel, monkeypatch):
    monkeypatch.setattr(stage_runner, "_POLL_S", 0.0)
    run = Recorder(polls={"pretrain": 6, "lifelong:a": 4}).run(PLAN, parallel)
    started = run.started
    assert sorted(run.finished) == sorted(s.name for s in PLAN)
    assert run.peak == min(parallel, 2)  # this plan never has more than two stages ready at once
    needs = {s.name: set(s.after) & {p.name for p in PLAN} for s in PLAN}
    for name, done_before in started:
        assert needs[name] <= done_before, name
    if parallel == 1:
        assert [name for name, _ in started] == [s.name for s in PLAN]  # plan order, one at a time
    else:  # the lifelong demos ran beside pretraining, and eval:a beside lifelong:b's tail
        overlap = dict(started)
        assert "pretrain" not in overlap["demos:lifelong"] and "demos:lifelong" not in overlap["pretrain"]


def test_a_failed_stage_stops_the_others_and_raises_its_exit_code(monkeypatch):
    monkeypatch.setattr(stage_runner, "_POLL_S", 0.0)
    run = Recorder(exit_codes={"demos:lifelong": 3}, polls={"pretrain": 50})
    with pytest.raises(StageFailed, match="stage demos:lifelong failed \\(exit 3\\)") as failed:
        run.run(PLAN, 2)
    assert failed.value.code == 3
    assert run.procs["pretrain"].terminated and "pretrain" not in run.finished
    assert "encode" not in run.procs  # nothing after the failure started


def test_a_stage_subprocess_logs_to_the_run_and_to_its_file(tmp_path, capfd):
    """A real `pipeline` subprocess: exit 0 is recorded, a refusal (exit 2) raises; its stdout reaches the
    run's stdout as printed, its stderr the run's with each line prefixed by the stage, both its file."""
    finished = []
    ok = Stage("metrics:ok", ["--version"])
    run_stages(
        [ok],
        parallel=2,
        log_dir=tmp_path,
        on_start=lambda s: None,
        on_done=lambda s, a, b: finished.append(s.name),
        launch=launch_subprocess,
    )
    assert finished == ["metrics:ok"]
    version = (tmp_path / "metrics_ok.log").read_text()
    assert version.startswith("pipeline ")
    bad = Stage("metrics:bad", ["metrics", str(tmp_path / "missing.json")])
    with pytest.raises(StageFailed, match="exit 2"):
        run_stages([bad], parallel=1, log_dir=tmp_path, on_start=lambda s: None, on_done=lambda *a: None)
    refusal = (tmp_path / "metrics_bad.log").read_text()
    assert "missing.json" in refusal
    out, err = capfd.readouterr()
    assert version.splitlines()[0] in out.splitlines()  # results (stdout) as the command printed them
    assert all(line.startswith("[metrics:bad] ") for line in err.splitlines() if "missing.json" in line)
