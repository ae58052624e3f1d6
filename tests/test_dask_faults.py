"""A dask worker killed mid-job (issue 42, item 2), on a LocalCluster of two single-threaded worker processes, one
SIGKILLed once the first results are written; the job finishes (the nanny starts a new worker, the scheduler
re-runs what the dead one held) and equals the same job run in one process without the fault.
`pipeline encode --workers 2`: the store verifies and equals, array by array (no simulator: synthetic demo files
and the untrained ``tiny`` encoder). `pipeline eval --scheduler ADDR`: every planned episode is recorded exactly
once, with the records of the fault-free run (real LIBERO episodes of the untrained ``tiny`` policy).
"""

from __future__ import annotations

import json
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

from eval.records import EpisodeLog
from featurestore.store import FeatureStore
from featurestore.verify import verify
from pipeline import cli

REPO = Path(__file__).resolve().parents[1]
DEMOS, STEPS = 12, 6  # 24 episodes: work left on both workers when one is killed (8 could finish
# within the 0.2 s poll on a loaded machine, the workers gone before the kill)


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


def start_cli(args: list[str]) -> subprocess.Popen:
    """``pipeline ARGS`` in a subprocess of its own, its output (stdout and stderr) in one pipe."""
    return subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", *args],
        cwd=REPO,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def stop(proc: subprocess.Popen) -> None:
    """Kill ``proc`` if it is still running (a failed assertion left it)."""
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def committed(store: Path) -> int:
    try:
        return len(FeatureStore.open(store).episodes())
    except Exception:  # not created yet, or its index being rewritten as we read
        return -1


def test_a_worker_killed_mid_encode_the_job_finishes_to_the_same_store(tmp_path, data, tiny_checkpoint):
    reference = tmp_path / "reference.zarr"
    assert cli.main(argv(tiny_checkpoint, data, reference, workers=0)) == 0
    store = tmp_path / "faulted.zarr"
    proc = start_cli(argv(tiny_checkpoint, data, store, workers=2))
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
        stop(proc)
    assert proc.returncode == 0, output
    assert 1 <= at_kill < 2 * DEMOS, at_kill  # the worker died mid-job
    assert not psutil.pid_exists(workers[0].pid) or workers[0].status() == psutil.STATUS_ZOMBIE
    faulted = FeatureStore.open(store)
    assert faulted.complete and verify(faulted) == []
    assert_same_arrays(store, reference)


EVAL_TASK = "pick_up_the_alphabet_soup_and_place_it_in_the_basket"
EVAL_EPISODES = 4  # 3 to run, one in flight on the other worker, when the first is recorded


def eval_argv(checkpoint: Path, out: Path) -> list[str]:
    """A tiny real evaluation: the untrained policy on 4 episodes of one task, 30 steps each (~5 s apiece)."""
    return [
        "eval",
        *("--checkpoint", str(checkpoint), "--suite", "libero_object", "--only", EVAL_TASK),
        *("--episodes", str(EVAL_EPISODES), "--max-steps", "30", "--out", str(out)),
    ]


def ran_on(worker: psutil.Process) -> str:
    """An episode record's ``worker`` field for episodes run by ``worker`` (``eval.rollout``: host:pid)."""
    return f"{os.uname().nodename}:{worker.pid}"


def episode_lines(out: Path) -> list[dict]:
    """Every line of the episode log as written (duplicates included, which ``EpisodeLog.read`` drops), without
    where and how long each ran."""
    lines = (out / "episodes.jsonl").read_text().splitlines()
    return [{k: v for k, v in json.loads(line).items() if k not in ("wall_s", "worker")} for line in lines]


@pytest.mark.sim
def test_a_worker_killed_mid_eval_records_every_episode_once(tmp_path, tiny_checkpoint):
    from distributed import LocalCluster

    reference = tmp_path / "reference"
    assert cli.main(eval_argv(tiny_checkpoint, reference)) == 0  # in this process
    out = tmp_path / "faulted"
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        proc = start_cli([*eval_argv(tiny_checkpoint, out), "--scheduler", cluster.scheduler_address])
        try:
            episode_log = EpisodeLog(out / "episodes.jsonl")
            deadline = time.monotonic() + 600
            while not episode_log.read():  # the first episode is recorded
                assert proc.poll() is None, proc.communicate()[0]
                assert time.monotonic() < deadline, "no episode recorded in time"
                time.sleep(0.1)
            workers = dask_workers(os.getpid())
            assert len(workers) == 2, workers
            recorded = episode_log.read()
            # the worker that recorded nothing yet: its first episode is in flight
            busy = [w for w in workers if all(r.worker != ran_on(w) for r in recorded)]
            assert len(busy) == 1, recorded
            busy[0].send_signal(signal.SIGKILL)
            output, _ = proc.communicate(timeout=600)
        finally:
            stop(proc)
    assert proc.returncode == 0, output
    assert 1 <= len(recorded) < EVAL_EPISODES, recorded  # the worker died mid-job
    assert all(r.worker != ran_on(busy[0]) for r in episode_log.read())  # its episode was re-run elsewhere
    faulted, fault_free = episode_lines(out), episode_lines(reference)
    # each planned episode once: none lost, none counted twice
    assert sorted(r["episode"] for r in faulted) == list(range(EVAL_EPISODES))
    # the same records; the reference's order is its workers' finishing order (`pipeline eval` runs one worker per
    # idle core), so both are compared in episode order
    assert sorted(faulted, key=lambda r: r["episode"]) == sorted(fault_free, key=lambda r: r["episode"])


def _mark_worker() -> None:
    os.environ["RUN_AT_START_MARK"] = str(os.getpid())


def _marked() -> bool:
    return os.environ.get("RUN_AT_START_MARK") == str(os.getpid())


def test_the_workers_set_up_reaches_a_worker_that_starts_later():
    """``run_on_every_worker`` (how encode makes its workers die with the command, and eval sets their threads):
    a worker that joins after the call, as one the nanny restarts after a crash does, runs it too."""
    import cloudpickle
    from distributed import Client, LocalCluster

    from featurestore.dask_workers import run_on_every_worker

    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test module
    try:
        with (
            LocalCluster(
                n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None
            ) as cluster,
            Client(cluster) as client,
        ):
            run_on_every_worker(client, _mark_worker)
            cluster.scale(2)
            client.wait_for_workers(2, timeout=120)
            assert list(client.run(_marked).values()) == [True, True]
    finally:
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
