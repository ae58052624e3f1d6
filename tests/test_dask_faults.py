"""A dask worker killed mid-job (issue 42, item 2): `pipeline encode --workers 2` on its LocalCluster, one worker
process SIGKILLed once the first episodes are in the store: the job finishes (the nanny starts a new worker, the
scheduler re-runs the episodes the dead one held), the store verifies and equals, array by array, one encoded
in-process without the fault. No simulator: synthetic demo files and the untrained ``tiny`` encoder.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest
from store_arrays import assert_same_arrays
from synthetic_demos import write_demo_dir
from test_cli_errors import BASE, LIFELONG, encode_argv

from featurestore.store import FeatureStore
from featurestore.verify import verify
from pipeline import cli

REPO = Path(__file__).resolve().parents[1]
DEMOS, STEPS = 4, 6  # 8 episodes: enough in flight on both workers when one is killed


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return write_demo_dir(tmp_path_factory.mktemp("demos"), (BASE, LIFELONG), DEMOS, STEPS)


def argv(checkpoint: Path, data: Path, store: Path, workers: int) -> list[str]:
    line = encode_argv(checkpoint, data, store)
    line[line.index("--workers") + 1] = str(workers)
    line[line.index("--demos-lifelong") + 1] = str(DEMOS)
    return line


def dask_workers(pid: int) -> list[psutil.Process]:
    """The worker processes of the encode's LocalCluster (multiprocessing spawn children, not its tracker)."""
    found = []
    for child in psutil.Process(pid).children(recursive=True):
        try:
            if "spawn_main" in " ".join(child.cmdline()):
                found.append(child)
        except psutil.Error:
            continue
    return found


def committed(store: Path) -> int:
    try:
        return len(FeatureStore.open(store).episodes())
    except Exception:  # not created yet, or its index being rewritten as we read
        return -1


def test_a_worker_killed_mid_encode_the_job_finishes_to_the_same_store(tmp_path, data, tiny_checkpoint):
    reference = tmp_path / "reference.zarr"
    assert cli.main(argv(tiny_checkpoint, data, reference, workers=0)) == 0
    store = tmp_path / "faulted.zarr"
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", *argv(tiny_checkpoint, data, store, workers=2)],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        deadline = time.monotonic() + 600  # a loaded 2-core VM took over 2 min to start
        while committed(store) < 1:  # the cluster is up and encoding
            assert proc.poll() is None, proc.communicate()[0]
            assert time.monotonic() < deadline, "no episode committed in time"
            time.sleep(0.2)
        workers = dask_workers(proc.pid)
        assert len(workers) == 2, workers
        at_kill = committed(store)
        workers[0].send_signal(signal.SIGKILL)
        output, _ = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, output
    assert 1 <= at_kill < 2 * DEMOS, at_kill  # the worker died mid-job
    assert not psutil.pid_exists(workers[0].pid) or workers[0].status() == psutil.STATUS_ZOMBIE
    faulted = FeatureStore.open(store)
    assert faulted.complete and verify(faulted) == []
    assert_same_arrays(store, reference)
