"""A full disk (issue 42, item 4): `pipeline encode`, `pretrain`, `lifelong` and `eval` on a small tmpfs that a
filler file has left nearly full each fail with one line naming the path (exit 1), leave nothing a resume
would take as done, and once the filler is removed the same command resumes to what a run on a roomy disk
writes: the same store array by array, the same weights, the same episode records.

Needs ``mount -t tmpfs`` (root); skipped elsewhere. No simulator: the demo files are synthetic
(tests/synthetic_demos.py), the encoder and policy the untrained ``tiny`` preset; `eval`'s rollouts are
replaced by a deterministic record per episode (what is tested is what eval writes, not the episodes).
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from store_arrays import assert_same_arrays
from synthetic_demos import write_demo_dir
from test_cli_errors import BASE, DEMOS, LIFELONG, STEPS, encode_argv, fails, lifelong_argv

from featurestore.store import FeatureStore
from featurestore.verify import verify
from pipeline import cli

ENOSPC = "No space left on device"


class Disk:
    """A tmpfs at ``root``; ``fill(leave)`` leaves about ``leave`` bytes free, ``free()`` gives the space back;
    ``fill_after(...)`` fills it at a chosen moment of a command (after its N-th checkpoint, episode, ...), so
    that the kernel's ENOSPC comes where the test wants it, whatever the sizes of the files."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.filler = root / "filler"

    def fill(self, leave: int) -> None:
        stat = os.statvfs(self.root)
        size = stat.f_bavail * stat.f_frsize - leave
        fd = os.open(self.filler, os.O_WRONLY | os.O_CREAT, 0o644)
        try:
            os.posix_fallocate(fd, 0, size)
        finally:
            os.close(fd)

    def free(self) -> None:
        self.filler.unlink()

    def fill_after(self, monkeypatch, owner: object, name: str, calls: int) -> None:
        """Fill the disk (nothing left) once ``owner.name`` has returned ``calls`` times (0: before its first)."""
        real, done = getattr(owner, name), [0]

        def call(*args, **kwargs):
            if done[0] == calls:
                self.fill(leave=0)
            done[0] += 1
            return real(*args, **kwargs)

        monkeypatch.setattr(owner, name, call)


@pytest.fixture
def disk(tmp_path: Path):
    root = tmp_path / "fs"
    root.mkdir()
    mounted = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", "size=32m", "tmpfs", str(root)], capture_output=True
    )
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {mounted.stderr.decode().strip()}")
    try:
        yield Disk(root)
    finally:
        subprocess.run(["umount", "-l", str(root)], check=True)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return write_demo_dir(tmp_path_factory.mktemp("demos"), (BASE, LIFELONG), DEMOS, STEPS)


def test_encode_on_a_full_disk_names_the_store_keeps_only_whole_episodes_and_resumes(
    capsys, monkeypatch, tmp_path, disk, data, tiny_checkpoint
):
    reference = tmp_path / "reference.zarr"
    assert cli.main(encode_argv(tiny_checkpoint, data, reference)) == 0
    path = disk.root / "latents.zarr"
    disk.fill_after(monkeypatch, FeatureStore, "write_episode", calls=2)
    line = fails(capsys, encode_argv(tiny_checkpoint, data, path), 1, f"error: {path}: {ENOSPC}", "re-run")
    assert "(writing episode 2 (task " in line
    left = FeatureStore.open(path)
    assert not left.complete and len(left.episodes()) == 2  # the two written before the disk filled
    # what it kept is whole (every committed episode matches its checksum); the rest is planned, not committed
    assert verify(left) == [
        "4 planned episode(s) not committed (interrupted encode? re-run it): ids [2, 3, 4, 5]"
    ]
    disk.free()
    monkeypatch.undo()
    assert cli.main(encode_argv(tiny_checkpoint, data, path)) == 0
    assert verify(FeatureStore.open(path)) == [] and FeatureStore.open(path).complete
    assert_same_arrays(path, reference)


def pretrain_argv(data: Path, out: Path, *extra: str) -> list[str]:
    return [
        "pretrain",
        "--suite",
        "libero_object",
        "--data",
        str(data),
        "--tasks",
        BASE,
        "--preset",
        "tiny",
    ] + [
        "--epochs",
        "2",
        "--out",
        str(out),
        "--workers",
        "0",
        "--no-progress",
        *extra,
    ]


def weights(checkpoint: Path) -> dict[str, torch.Tensor]:
    from train.checkpoint import load_checkpoint

    policy, _, meta = load_checkpoint(checkpoint)
    assert meta["complete"]
    return policy.state_dict()


def test_pretrain_on_a_full_disk_names_the_file_and_resumes_to_the_same_weights(
    capsys, monkeypatch, tmp_path, disk, data
):
    import train.pretrain
    from train.checkpoint import load_checkpoint

    reference = tmp_path / "reference"
    assert cli.main(pretrain_argv(data, reference)) == 0
    out = disk.root / "pretrain"
    disk.fill_after(monkeypatch, train.pretrain, "save_checkpoint", calls=1)  # epoch 1 saved, then full
    policy = out / "policy.pt"
    weights_file = policy.with_suffix(".safetensors")  # written before the .pt (what --resume reads)
    fails(capsys, pretrain_argv(data, out), 1, f"error: {weights_file}: {ENOSPC}", "free disk space")
    meta = load_checkpoint(policy)[2]  # the first epoch's checkpoint, whole, not taken as the end
    assert meta["epoch"] == 1 and not meta["complete"]
    assert not [p for p in out.rglob("*.tmp")]  # no temporary file left
    disk.free()
    monkeypatch.undo()
    assert cli.main(pretrain_argv(data, out, "--resume")) == 0
    want = weights(reference / "policy.pt")
    for name, tensor in weights(policy).items():
        torch.testing.assert_close(tensor, want[name], rtol=1e-4, atol=1e-5, msg=name)


@pytest.fixture(scope="module")
def store(tiny_checkpoint, data, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("stores") / "latents.zarr"
    assert cli.main(encode_argv(tiny_checkpoint, data, path)) == 0
    return path


def stage_weights(run: Path) -> dict[str, dict[str, np.ndarray]]:
    from safetensors.numpy import load_file

    return {p.name: load_file(p) for p in sorted((run / "stages").glob("*.safetensors"))}


def test_lifelong_on_a_full_disk_names_the_checkpoint_and_resumes_to_the_same_weights(
    capsys, monkeypatch, tmp_path, disk, store, tiny_checkpoint
):
    import train.lifelong.trainer

    reference = tmp_path / "reference"
    assert cli.main(lifelong_argv(store, tiny_checkpoint, reference)) == 0
    out = disk.root / "run"
    disk.fill_after(monkeypatch, train.lifelong.trainer, "save_weights", calls=0)  # full at the stage's end
    checkpoint = out / "stages" / "stage_00.safetensors"
    fails(capsys, lifelong_argv(store, tiny_checkpoint, out), 1, f"error: {checkpoint}: {ENOSPC}")
    assert not checkpoint.exists() and not [p for p in out.rglob("*.tmp")]
    assert not (out / "config.yaml").exists()  # the run is not marked finished
    disk.free()
    monkeypatch.undo()
    assert cli.main(lifelong_argv(store, tiny_checkpoint, out)) == 0
    got, want = stage_weights(out), stage_weights(reference)
    assert sorted(got) == sorted(want) and want
    for stage, tensors in want.items():
        for name, tensor in tensors.items():
            np.testing.assert_array_equal(got[stage][name], tensor, err_msg=f"{stage}: {name}")


def fake_run_job(job):
    """A deterministic record per episode, as `eval.workers.run_job` returns after a rollout."""
    from eval.records import EpisodeRecord

    success = (job.spec.episode + job.spec.init_index) % 2 == 0
    return EpisodeRecord.of(job.spec, steps=job.max_steps, success=success, wall_s=0.0, worker="test")


def eval_argv(checkpoint: Path, out: Path) -> list[str]:
    """One env in this process: the fake episodes are patched in here, not in worker processes or batches."""
    return ["eval", "--checkpoint", str(checkpoint), "--suite", "libero_object", "--tasks", "base"] + [
        "--episodes",
        "40",
        "--max-steps",
        "5",
        "--workers",
        "1",
        "--batch",
        "1",
        "--out",
        str(out),
    ]


def test_eval_on_a_full_disk_names_the_file_and_resumes_without_losing_or_repeating_an_episode(
    capsys, monkeypatch, tmp_path, disk, tiny_checkpoint
):
    import eval.workers
    from eval.records import EpisodeLog

    monkeypatch.setattr(eval.workers, "run_job", fake_run_job)
    monkeypatch.setattr(eval.workers, "init_worker", lambda: None)
    real_append = EpisodeLog.append
    reference = tmp_path / "reference"
    assert cli.main(eval_argv(tiny_checkpoint, reference)) == 0
    records = reference / "episodes.jsonl"
    out = disk.root / "eval"
    # full after 5 records: the next appends fill the log's last page, then one is cut short by the kernel
    disk.fill_after(monkeypatch, EpisodeLog, "append", calls=5)
    line = fails(capsys, eval_argv(tiny_checkpoint, out), 1, ENOSPC, "free disk space")
    assert line.startswith(f"error: {out}/")
    kept = EpisodeLog(out / "episodes.jsonl").read()
    assert 5 <= len(kept) < len(EpisodeLog(records).read())
    assert not (out / "summary.json").exists()  # no results from part of the episodes
    disk.free()
    monkeypatch.setattr(EpisodeLog, "append", real_append)
    assert cli.main(eval_argv(tiny_checkpoint, out)) == 0
    got, want = EpisodeLog(out / "episodes.jsonl").read(), EpisodeLog(records).read()
    assert sorted(r.key for r in got) == sorted(r.key for r in want)  # none lost, none twice
    assert len((out / "episodes.jsonl").read_text().splitlines()) == len(want)
    for name in ("summary.json", "success_matrix.json"):
        if (reference / name).exists():
            assert (out / name).read_text() == (reference / name).read_text().replace(
                str(reference), str(out)
            )


def test_a_record_cut_short_by_a_full_disk_is_an_error_naming_the_log_not_a_lost_episode(disk):
    """On a nearly full disk ``write`` takes part of a line and returns: taken as written, the episode would be
    missing from the results without a word. The append goes on until the kernel refuses, naming the log."""
    import errno

    from eval.records import EpisodeLog, EpisodeRecord, EpisodeSpec

    def record(i: int) -> EpisodeRecord:
        spec = EpisodeSpec(0, "libero_object", BASE, "base", episode=i, init_index=i, seed=i)
        return EpisodeRecord.of(spec, steps=5, success=True, wall_s=0.0, worker="test")

    log = EpisodeLog(disk.root / "episodes.jsonl")
    log.append(record(0))
    disk.fill(leave=0)  # what is left is the slack of the log's last page
    appended = 1
    with pytest.raises(OSError) as refused:
        for i in range(1, 1000):
            log.append(record(i))
            appended += 1
    assert refused.value.errno == errno.ENOSPC and refused.value.filename == str(log.path)
    assert not log.path.read_bytes().endswith(b"\n")  # the kernel did cut a line short
    assert [r.episode for r in log.read()] == list(range(appended))  # every append that returned is whole
    disk.free()
    log.append(record(appended))  # the torn part is cut, the record follows the whole ones
    assert [r.episode for r in log.read()] == list(range(appended + 1))
