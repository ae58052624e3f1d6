"""Two commands, one output (issue 42, item 3): a second `pipeline run` on an OUT in use, or a stage command
writing below it, is refused at once naming the running process; the run's own stage processes are not; a
SIGKILLed run leaves nothing locked (``pipeline.output_lock``).

The running command is a real `pipeline run` (``pipeline.cli.main``) in a subprocess whose ``run_pipeline``
waits instead of running stages, or launches one real stage process (``pipeline.stage_runner``) that is itself
the CLI, with the stage command's work replaced by a line on stdout. No simulator, no training.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from pipeline import cli
from pipeline.output_lock import OutputInUse, command_output, lock_file, output_lock

REPO = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent(
    """
    import sys, time
    from functools import partial
    from pathlib import Path

    import pipeline.commands.report
    import pipeline.commands.run
    from pipeline import cli
    from pipeline.stage_runner import Stage, launch_subprocess, run_stages


    def wait(config):
        print("holding", flush=True)
        time.sleep(600)


    def one_stage(config):  # `pipeline run` -> a `pipeline report` stage writing OUT/report
        report = Stage("report", ["report", "RUN", "--out", str(Path(config.out) / "report")])
        launch = partial(launch_subprocess, command=(sys.executable, __file__, "stage"))
        run_stages([report], parallel=1, log_dir=Path(config.out) / "logs", on_start=print, on_done=print,
                   launch=launch)
        return Path(config.out)


    def report(args):
        print("stage ran", flush=True)
        return 0


    if __name__ == "__main__":
        mode, argv = sys.argv[1], sys.argv[2:]
        pipeline.commands.run.run_pipeline = {"wait": wait, "one_stage": one_stage}.get(mode)
        pipeline.commands.report.main = report
        sys.exit(cli.main(argv))
    """
)


@pytest.fixture
def script(tmp_path: Path) -> Path:
    path = tmp_path / "holder.py"
    path.write_text(SCRIPT)
    return path


def _popen(script: Path, mode: str, argv: list[str]) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen(
        [sys.executable, str(script), mode, *argv],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def _run_argv(out: Path, data: Path) -> list[str]:
    return ["run", "--out", str(out), "--data", str(data), "--algos", "mlr"]


@pytest.fixture
def holder(tmp_path: Path, script: Path):
    """A `pipeline run --out OUT` that holds OUT (its stages replaced by a wait)."""
    data = tmp_path / "data"
    data.mkdir()
    out = tmp_path / "out"
    proc = _popen(script, "wait", _run_argv(out, data))
    assert proc.stdout is not None
    assert proc.stdout.readline().strip() == "holding", proc.stdout.read()
    yield proc, out, data
    if proc.poll() is None:
        proc.kill()
    proc.wait()


def _refused(capsys, argv: list[str], out: Path, pid: int) -> str:
    started = time.monotonic()
    assert cli.main(argv) == 2
    took = time.monotonic() - started
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1 and "Traceback" not in err, err
    line = lines[0]
    assert line.startswith(f"error: {out}: in use by pid {pid} (")
    assert f"holder.py wait run --out {out}" in line  # the running command's line
    assert "started 20" in line and f"kill {pid}" in line and str(lock_file(out)) in line
    assert took < 5.0, f"refused after {took:.1f} s"
    return line


def test_a_second_run_on_an_out_in_use_is_refused_at_once_naming_the_first(capsys, holder):
    proc, out, data = holder
    before = sorted(p.name for p in out.parent.iterdir())
    _refused(capsys, _run_argv(out, data), out, proc.pid)
    assert sorted(p.name for p in out.parent.iterdir()) == before  # the second run wrote nothing
    assert not out.exists()  # the holder's stand-in writes nothing: nor did the refused run
    assert proc.poll() is None  # the first run keeps running


@pytest.mark.parametrize(
    "argv",
    [
        ["report", "{out}/lifelong/mlr_seed0", "--out", "{out}/report"],
        [
            "encode",
            "--checkpoint",
            "{out}/pretrain/policy.pt",
            "--data",
            "{data}",
            "--store",
            "{out}/latents.zarr",
        ],
        ["eval", "--run", "{out}/lifelong/mlr_seed0"],
        [
            "lifelong",
            "--store",
            "{out}/latents.zarr",
            "--checkpoint",
            "{out}/p.pt",
            "--out",
            "{out}/lifelong/x",
        ],
    ],
    ids=["report", "encode", "eval", "lifelong"],
)
def test_a_stage_command_writing_below_an_out_in_use_is_refused(capsys, holder, argv):
    proc, out, data = holder
    _refused(capsys, [a.format(out=out, data=data) for a in argv], out, proc.pid)
    assert not out.exists()


def test_the_runs_own_stage_processes_write_below_its_out(tmp_path, script):
    """The stage is a child of the run holding OUT: its own lock (OUT/.report.lock) is taken, not refused."""
    data = tmp_path / "data"
    data.mkdir()
    out = tmp_path / "out"
    proc = _popen(script, "one_stage", _run_argv(out, data))
    output, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, output
    assert "stage ran" in output and "in use" not in output
    assert not lock_file(out).exists() and not lock_file(out / "report").exists()  # removed at the end


def test_a_sigkilled_run_leaves_its_out_free(tmp_path, capsys, holder, monkeypatch):
    """The kernel drops a flock with its holder: the stale lock file is taken over at once."""
    import pipeline.commands.run

    proc, out, data = holder
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert json.loads(lock_file(out).read_text())["pid"] == proc.pid  # left behind, no longer held
    ran = []
    monkeypatch.setattr(pipeline.commands.run, "run_pipeline", lambda config: ran.append(config.out) or out)
    assert cli.main(_run_argv(out, data)) == 0, capsys.readouterr().err
    assert ran == [str(out)]
    assert not lock_file(out).exists()


def test_lock_outside_a_cli_command(tmp_path):
    """The lock itself: exclusive in one process tree only for its ancestors; created parents are removed."""
    out = tmp_path / "a" / "b" / "out"
    with output_lock(out):
        holder = json.loads(lock_file(out).read_text())
        assert holder["pid"] == os.getpid()
        with output_lock(out / "stage"):  # this process holds OUT: as a run's stage would be, it is let in
            assert lock_file(out / "stage").is_file()
        child = subprocess.run(
            [
                sys.executable,
                "-c",
                f"from pipeline.output_lock import output_lock\nwith output_lock({str(out)!r}):\n pass",
            ],
            cwd=REPO,
            env={**os.environ, "PYTHONPATH": str(REPO)},
            capture_output=True,
            text=True,
        )
        assert child.returncode == 0, child.stderr  # a child of the holder is let in too
    assert not (tmp_path / "a").exists()  # nothing left: lock files and the parents made for them


def test_an_unrelated_process_is_refused(tmp_path):
    out = tmp_path / "out"
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            f"import time\nfrom pipeline.output_lock import output_lock\nwith output_lock({str(out)!r}):\n"
            " print('held', flush=True)\n time.sleep(600)",
        ],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline().strip() == "held"
        for path in (out, out / "below" / "deeper"):
            with pytest.raises(OutputInUse, match=f"in use by pid {holder.pid} "), output_lock(path):
                pytest.fail("entered")
    finally:
        holder.kill()
        holder.wait()
    with output_lock(out):  # free once its holder is gone
        pass


@pytest.mark.parametrize(
    "argv, locked",
    [
        (["run", "--out", "/o/run"], "/o/run"),
        (["demos", "--suite", "libero_object", "--out", "/o/demos"], "/o/demos"),
        (["pretrain", "--data", "/d", "--out", "/o/pre"], "/o/pre"),
        (["encode", "--checkpoint", "/c.pt", "--data", "/d", "--store", "/o/l.zarr"], "/o/l.zarr"),
        (["encode", "--checkpoint", "/c.pt", "--data", "/d", "--store", "s3://bucket/l.zarr"], None),
        (["lifelong", "--store", "/s", "--checkpoint", "/c.pt", "--out", "/o/ll"], "/o/ll"),
        (["eval", "--run", "/o/ll"], "/o/ll/eval"),
        (["eval", "--checkpoint", "/o/pre/policy.pt", "--suite", "libero_object"], "/o/pre/eval_policy"),
        (["eval", "--run", "/o/ll", "--out", "/o/e"], "/o/e"),
        (["report", "/o/ll", "--out", "/o/rep"], "/o/rep"),
        (["store", "repair", "/o/l.zarr"], "/o/l.zarr"),
        (["store", "verify", "/o/l.zarr"], None),
        (["metrics", "/o/m.json"], None),
    ],
    ids=lambda v: v if isinstance(v, str) or v is None else " ".join(v[:2]),
)
def test_the_output_each_command_locks(argv, locked):
    assert command_output(cli.build_parser().parse_args(argv)) == (None if locked is None else Path(locked))
