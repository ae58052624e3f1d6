"""SIGTERM/SIGINT stop every worker process of a command and exit 143/130 (no MuJoCo: sleeping workers).

Each test runs a small script in a subprocess: it calls ``pipeline.cli.run_command`` (what every `pipeline`
command runs through), which starts workers through the real code paths: ``eval.workers._run_on_pool`` (the
spawn process pool that `pipeline demos` and `pipeline eval` use, ``featurestore.processes.process_pool``) or
``pipeline.encode._client`` (encode's dask ``LocalCluster``); in ``run`` mode it is a `pipeline run` whose one
stage (``pipeline.stage_runner``) is the script again in pool mode. The workers touch a file and sleep; the
test signals the script's process only (as a batch scheduler does) once every worker is busy, then checks the
exit status and that no process the script started is still alive.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import psutil
import pytest

REPO = Path(__file__).resolve().parents[1]

SCRIPT = textwrap.dedent(
    """
    import os, sys, time
    from pathlib import Path

    from pipeline.cli import run_command

    MODE, OUT = sys.argv[1], Path(sys.argv[2])


    def busy(i):
        (OUT / f"started-{i}").write_text(str(os.getpid()))
        time.sleep(600)


    def pool(_):
        from eval.workers import _run_on_pool

        _run_on_pool([(busy, (i,)) for i in range(4)], 2, print)


    def dask(_):
        import types

        from pipeline.encode import _client

        with _client(types.SimpleNamespace(scheduler=None, workers=2)) as client:
            client.gather(client.map(busy, [0, 1]))


    def run(_):  # `pipeline run` -> a stage process (this script in pool mode) -> its workers
        from functools import partial

        from pipeline.stage_runner import Stage, launch_subprocess, run_stages

        launch = partial(launch_subprocess, command=(sys.executable, __file__))
        stage = Stage("stage", ["pool", str(OUT)])
        run_stages([stage], parallel=1, log_dir=OUT, on_start=print, on_done=print, launch=launch)


    if __name__ == "__main__":
        from featurestore.processes import die_with_parent
        from pipeline.stage_runner import DIE_WITH_PARENT_ENV

        if parent := os.environ.pop(DIE_WITH_PARENT_ENV, None):  # as `pipeline.cli.main` does for a stage
            die_with_parent(int(parent))
        sys.exit(run_command({"pool": pool, "dask": dask, "run": run}[MODE], None))
    """
)


def _start(tmp_path: Path, mode: str) -> subprocess.Popen:
    script = tmp_path / "job.py"
    script.write_text(SCRIPT)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    log = (tmp_path / "job.log").open("w")
    return subprocess.Popen(
        [sys.executable, str(script), mode, str(tmp_path)],
        cwd=REPO,
        env=env,
        stdout=log,
        stderr=subprocess.STDOUT,
        start_new_session=True,
    )


def _wait_busy(proc: subprocess.Popen, tmp_path: Path, workers: int = 2, timeout: float = 180) -> list:
    """Wait until ``workers`` workers run their task; returns every descendant process of ``proc``."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        if proc.poll() is not None:
            pytest.fail(f"the job exited early ({proc.returncode}): {(tmp_path / 'job.log').read_text()}")
        if len(list(tmp_path.glob("started-*"))) >= workers:
            return psutil.Process(proc.pid).children(recursive=True)
        time.sleep(0.1)
    pytest.fail("the workers did not start in time")


def _alive(procs: list, timeout: float = 10.0) -> list[int]:
    """Pids of ``procs`` still running after up to ``timeout`` s (zombies count as gone)."""
    deadline = time.time() + timeout
    while True:
        alive = []
        for p in procs:
            try:
                if p.status() != psutil.STATUS_ZOMBIE:
                    alive.append(p.pid)
            except psutil.NoSuchProcess:
                pass
        if not alive or time.time() > deadline:
            return alive
        time.sleep(0.1)


def _run_and_signal(tmp_path: Path, mode: str, signum: int) -> tuple[int, list, str]:
    proc = _start(tmp_path, mode)
    try:
        children = _wait_busy(proc, tmp_path)
        workers = {int(p.read_text()) for p in tmp_path.glob("started-*")}
        assert workers <= {c.pid for c in children}
        os.kill(proc.pid, signum)
        code = proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
    return code, children, (tmp_path / "job.log").read_text()


def test_sigterm_stops_the_process_pool_and_exits_143(tmp_path):
    code, children, log = _run_and_signal(tmp_path, "pool", signal.SIGTERM)
    assert code == 143, log
    assert "interrupted by SIGTERM" in log and "Traceback" not in log
    assert _alive(children) == []


def test_sigint_stops_the_process_pool_and_exits_130(tmp_path):
    code, children, log = _run_and_signal(tmp_path, "pool", signal.SIGINT)
    assert code == 130, log
    assert _alive(children) == []


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_to_pipeline_run_stops_its_stages_and_their_workers(tmp_path, signum):
    """Signalled, `pipeline run` stops each running stage process with SIGTERM; the stage stops its own pool
    and exits; the run exits with 128 + the signal's number and leaves nothing alive."""
    code, children, log = _run_and_signal(tmp_path, "run", signum)
    assert code == 128 + signum, log
    assert "[stage] interrupted by SIGTERM: worker processes stopped" in log, log  # the run stopped it
    assert _alive(children) == []


@pytest.mark.parametrize("mode", ["pool", "run"])
def test_sigkill_of_the_parent_leaves_no_orphan_worker(tmp_path, mode):
    """No clean-up code runs on SIGKILL: the pool's workers die with their parent, a `pipeline run`'s stage
    process with the run and its workers with it (PR_SET_PDEATHSIG)."""
    proc = _start(tmp_path, mode)
    try:
        children = _wait_busy(proc, tmp_path)
        # Read the command lines while they are alive: a worker killed with its parent is a zombie.
        workers = [c for c in children if "resource_tracker" not in " ".join(c.cmdline())]
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
        assert _alive(workers) == []
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, signal.SIGKILL)


def test_sigterm_stops_the_dask_local_cluster_and_exits_143(tmp_path):
    code, children, log = _run_and_signal(tmp_path, "dask", signal.SIGTERM)
    assert code == 143, log
    assert _alive(children) == []
