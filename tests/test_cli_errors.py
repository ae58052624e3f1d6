"""Errors a person can act on (issue 21, part 4): each case below ends with ONE line on stderr, ``error: PATH:
what is wrong; what to do``, no traceback, and the documented exit code (2: bad input, 1: a failed file
operation). docs/reliability.md, section 5, lists the messages.

No simulator: small LIBERO-layout demo files of random values (tests/synthetic_demos.py), a latent store
encoded from them with the untrained ``tiny`` checkpoint, and faults made by monkeypatching the lowest write
(zarr's ``_put``, ``torch.save``, ``mkdir``/``mkstemp``) to raise what the system would.
"""

from __future__ import annotations

import errno
import os
import pathlib
import shutil
import tempfile
from pathlib import Path

import pytest
from stage_fakes import recording_launcher
from synthetic_demos import write_demo_dir, write_demo_file

from featurestore.episodes import EpisodeMeta
from featurestore.errors import StoreError
from featurestore.store import FeatureStore
from pipeline import cli
from pipeline.encode import EncodeConfig, run_encode
from pipeline.encoders import EncoderSpec
from train.protocols import DemoCounts, get_protocol, task_name

PROTOCOL = get_protocol("libero_object")
BASE, LIFELONG = task_name(PROTOCOL.base[0]), task_name(PROTOCOL.lifelong[0])
DEMOS, STEPS = 3, 3
COUNTS = DemoCounts(base=None, lifelong=DEMOS)


def demo_path(data: Path, task: str) -> Path:
    return data / "libero_object" / f"{task}_demo.hdf5"


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    return write_demo_dir(tmp_path_factory.mktemp("demos"), (BASE, LIFELONG), DEMOS, STEPS)


@pytest.fixture(scope="module")
def store(tiny_checkpoint, data, tmp_path_factory) -> Path:
    """A complete latent store of one base and one lifelong task (read only by the tests: copy to change)."""
    path = tmp_path_factory.mktemp("stores") / "latents.zarr"
    run_encode(encode_config(tiny_checkpoint, data, path))
    return path


def encode_config(checkpoint: Path, data: Path, store: Path) -> EncodeConfig:
    spec = EncoderSpec("latents", str(checkpoint), batch=16)
    return EncodeConfig(spec, str(data), str(store), "libero_object", (), workers=0, demos=COUNTS)


def encode_argv(checkpoint: Path, data: Path, store: Path) -> list[str]:
    return ["encode", "--checkpoint", str(checkpoint), "--data", str(data), "--store", str(store)] + [
        "--workers",
        "0",
        "--demos-lifelong",
        str(DEMOS),
    ]


def lifelong_argv(store: Path, checkpoint: Path, out: Path) -> list[str]:
    return ["lifelong", "--store", str(store), "--checkpoint", str(checkpoint), "--algo", "mlr"] + [
        "--preset",
        "tiny",
        "--tasks",
        f"{BASE},{LIFELONG}",
        "--epochs",
        "1",
        "--out",
        str(out),
    ]


def fails(capsys, argv: list[str], code: int, *expected: object) -> str:
    """Run ``pipeline ARGV`` in-process; assert the exit code, exactly one ``error:`` line holding every
    ``expected`` text (paths included), and no traceback; return that line."""
    got = cli.main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert got == code, err
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.startswith("error: ")]
    assert len(lines) == 1, err
    for text in expected:
        assert str(text) in lines[0], lines[0]
    return lines[0]


# ------------------------------------------------------------------ 1. a regular file where a store should be
@pytest.fixture
def a_file(tmp_path) -> Path:
    path = tmp_path / "notes.txt"
    path.write_text("not a store\n")
    return path


@pytest.mark.parametrize(
    "argv",
    [
        ["store", "verify", "{file}"],
        ["store", "verify", "--no-data", "{file}"],
        ["store", "info", "{file}"],
        ["store", "repair", "{file}"],
        ["store", "export-index", "{file}", "{tmp}/index"],
        ["similarity", "--store", "{file}", "--new-tasks", "1"],
        ["store", "verify", "{file}/latents.zarr"],  # a file as a parent of the store path
    ],
    ids=lambda argv: " ".join(a for a in argv if "{" not in a) + (" (parent)" if "/" in argv[-1] else ""),
)
def test_reading_a_store_at_a_regular_file_exits_2_naming_it(capsys, tmp_path, a_file, argv):
    argv = [a.format(file=a_file, tmp=tmp_path) for a in argv]
    line = fails(capsys, argv, 2, a_file, "no feature store there", "regular file", "pipeline encode --store")
    assert "NotADirectoryError" not in line


def test_lifelong_store_at_a_regular_file_exits_2_before_the_policy_is_built(
    capsys, monkeypatch, tmp_path, a_file, tiny_checkpoint
):
    import train.checkpoint

    monkeypatch.setattr(train.checkpoint, "load_checkpoint", lambda *a: pytest.fail("policy built"))
    fails(capsys, lifelong_argv(a_file, tiny_checkpoint, tmp_path / "run"), 2, a_file, "regular file")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("below", [False, True], ids=["the file", "a file as parent"])
def test_encode_into_a_regular_file_exits_2_and_leaves_it(
    capsys, tmp_path, a_file, data, tiny_checkpoint, below
):
    target = a_file / "latents.zarr" if below else a_file
    fails(capsys, encode_argv(tiny_checkpoint, data, target), 2, a_file, "a regular file, not a directory")
    assert a_file.read_text() == "not a store\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["notes.txt"]  # no temporary store left beside it


@pytest.mark.parametrize(
    "argv",
    [
        ["store", "export-index", "{store}", "{file}"],
        ["store", "export-index", "{store}", "{file}/index"],
        ["similarity", "--store", "{store}", "--new-tasks", "1", "--parquet", "{file}"],
        ["similarity", "--store", "{store}", "--new-tasks", "1", "--png", "{file}/sim.png"],
    ],
    ids=lambda argv: " ".join(a for a in argv if "{" not in a) + (" (parent)" if "/" in argv[-1] else ""),
)
def test_an_output_directory_at_a_regular_file_exits_1_naming_it(capsys, store, a_file, argv):
    argv = [a.format(file=a_file, store=store) for a in argv]
    fails(capsys, argv, 1, f"error: {a_file}: a regular file is where a directory is needed", "remove it")


def test_lifelong_out_at_a_regular_file_exits_1_naming_it(capsys, store, a_file, tiny_checkpoint):
    fails(capsys, lifelong_argv(store, tiny_checkpoint, a_file), 1, f"error: {a_file}: a regular file")
    fails(
        capsys, lifelong_argv(store, tiny_checkpoint, a_file / "run"), 1, f"error: {a_file}: a regular file"
    )


# ------------------------------------------------------------------ 2. a read-only output directory
@pytest.fixture
def read_only(tmp_path, monkeypatch) -> Path:
    """A directory of mode 0555. Root ignores the mode, so creating anything in it is also made to fail as the
    kernel would for another user: ``mkdir`` and ``mkstemp`` there raise PermissionError (EACCES)."""
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    real_mkdir, real_mkstemp = pathlib.Path.mkdir, tempfile.mkstemp

    def mkdir(self, *args, **kwargs):
        if self.parent == ro and not self.exists():
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(self))
        return real_mkdir(self, *args, **kwargs)

    def mkstemp(*args, dir=None, **kwargs):
        if dir is not None and Path(dir) == ro:
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(ro / ".tmpXXXXXX"))
        return real_mkstemp(*args, dir=dir, **kwargs)

    if os.geteuid() == 0:
        monkeypatch.setattr(pathlib.Path, "mkdir", mkdir)
        monkeypatch.setattr(tempfile, "mkstemp", mkstemp)
    yield ro
    ro.chmod(0o755)


@pytest.mark.parametrize(
    ("argv", "named"),
    [
        (["store", "export-index", "{store}", "{ro}/index"], "{ro}/index"),
        (["store", "export-index", "{store}", "{ro}"], "{ro}/store_episodes.parquet"),
        (["similarity", "--store", "{store}", "--new-tasks", "1", "--parquet", "{ro}/sim"], "{ro}/sim"),
        (["similarity", "--store", "{store}", "--new-tasks", "1", "--png", "{ro}/sim.png"], "{ro}/sim.png"),
    ],
    ids=["export-index DIR", "export-index into it", "similarity --parquet", "similarity --png"],
)
def test_a_read_only_output_directory_exits_1_naming_the_path(capsys, store, read_only, argv, named):
    argv = [a.format(store=store, ro=read_only) for a in argv]
    fails(capsys, argv, 1, f"error: {named.format(ro=read_only)}: Permission denied", "permissions")
    assert list(read_only.iterdir()) == []


def test_lifelong_and_encode_into_a_read_only_directory_exit_1(
    capsys, store, data, read_only, tiny_checkpoint
):
    fails(
        capsys, lifelong_argv(store, tiny_checkpoint, read_only / "run"), 1, read_only / "run", "Permission"
    )
    fails(
        capsys,
        encode_argv(tiny_checkpoint, data, read_only / "s.zarr"),
        1,
        read_only / "s.zarr",
        "Permission",
    )
    assert list(read_only.iterdir()) == []


# ------------------------------------------------------------------ 3. disk full
def raising(err: BaseException):
    def fail(*args, **kwargs):
        raise err

    return fail


@pytest.fixture
def full_disk(monkeypatch):
    """``fill(pattern, after=0)``: zarr's writes of keys whose path holds ``pattern`` raise ENOSPC, as on a full
    disk (the OSError names no file), after ``after`` of them succeeded."""
    import zarr.storage._local as local

    real = local._put

    def fill(pattern: str, after: int = 0) -> None:
        left = [after]

        def put(path, value, *args, **kwargs):
            if pattern in str(path):
                if left[0] <= 0:
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                left[0] -= 1
            return real(path, value, *args, **kwargs)

        monkeypatch.setattr(local, "_put", put)

    yield fill
    monkeypatch.setattr(local, "_put", real)


def test_disk_full_while_encoding_names_the_store_and_the_rerun_resumes(
    capsys, monkeypatch, tmp_path, data, tiny_checkpoint, full_disk
):
    import zarr.storage._local as local

    real = local._put
    path = tmp_path / "latents.zarr"
    full_disk("/latents/c/", after=2)  # the store is created, two episodes are written, then the disk is full
    line = fails(
        capsys, encode_argv(tiny_checkpoint, data, path), 1, f"error: {path}: No space left on device"
    )
    assert "(writing episode 2 (task " in line and "the episodes committed before it are kept" in line
    assert line.endswith("; free disk space or choose another location, then re-run the same command")
    left = FeatureStore.open(path)
    assert len(left.episodes()) == 2 and not left.complete
    monkeypatch.setattr(local, "_put", real)  # space freed: the same command finishes the store
    assert cli.main(encode_argv(tiny_checkpoint, data, path)) == 0
    assert FeatureStore.open(path).complete


def test_disk_full_while_creating_a_store_names_it_and_leaves_nothing(
    capsys, tmp_path, data, tiny_checkpoint, full_disk
):
    full_disk("zarr.json")
    path = tmp_path / "latents.zarr"
    fails(capsys, encode_argv(tiny_checkpoint, data, path), 1, f"error: {path}: No space left on device")
    assert list(tmp_path.iterdir()) == []


def test_disk_full_while_saving_a_lifelong_checkpoint_names_it(
    capsys, monkeypatch, tmp_path, store, tiny_checkpoint
):
    from train import weights

    monkeypatch.setattr(weights, "serialize", raising(OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))))
    out = tmp_path / "run"
    checkpoint = out / "stages" / "stage_00.safetensors"
    fails(
        capsys, lifelong_argv(store, tiny_checkpoint, out), 1, f"error: {checkpoint}: No space left on device"
    )
    assert not checkpoint.exists() and not [p for p in checkpoint.parent.iterdir() if p.suffix == ".tmp"]


def test_disk_full_while_saving_a_policy_checkpoint_names_it(capsys, monkeypatch, tmp_path):
    """`pipeline pretrain` saves through ``save_checkpoint`` (run here without the training around it)."""
    import torch

    from train.checkpoint import read_checkpoint, save_checkpoint
    from train.config import PRESETS
    from train.policy import Policy

    monkeypatch.setattr(torch, "save", raising(OSError(errno.ENOSPC, "No space")))
    path = tmp_path / "run" / "policy.pt"
    policy = Policy(PRESETS["tiny"])
    capsys.readouterr()
    code = cli.run_command(lambda args: save_checkpoint(path, policy, PRESETS["tiny"]), None)
    err = capsys.readouterr().err
    assert code == 1 and "Traceback" not in err
    assert (
        err.strip()
        == f"error: {path}: No space (writing it); free disk space or choose another location, "
        + ("then re-run the same command")
    )
    # no .pt (what --resume trusts) and no temporary; the weights, written before it, are whole
    assert sorted(p.name for p in path.parent.iterdir()) == ["policy.json", "policy.safetensors"]
    assert read_checkpoint(path.with_suffix(".safetensors"))["meta"] == {}


def test_an_os_error_naming_no_file_keeps_its_traceback():
    """Only file operations a user can act on are turned into one line; anything else is a bug to report."""
    with pytest.raises(OSError, match="socket"):
        cli.run_command(raising(OSError(errno.ECONNRESET, "socket reset")), None)


# ------------------------------------------------------------------ 4. an incomplete store
def incomplete(store: Path, dst: Path, how: str) -> Path:
    shutil.copytree(store, dst)
    s = FeatureStore.open(dst, mode="a")
    if how == "planned":  # an episode planned by an encode that was stopped before it was written
        task = s.task_id(LIFELONG)
        s.plan([EpisodeMeta(task, STEPS, str(dst.parent / f"{LIFELONG}_demo.hdf5"), "demo_9")])
    else:  # every episode of the lifelong task un-committed: this used to say "no steps to train on"
        episodes = s.episodes()
        s.invalidate(episodes.id[episodes.task_id == s.task_id(LIFELONG)])
    return dst


@pytest.mark.parametrize("how", ["planned", "task"])
def test_lifelong_on_an_incomplete_store_exits_2_saying_so(
    capsys, monkeypatch, tmp_path, store, tiny_checkpoint, how
):
    import train.checkpoint

    path = incomplete(store, tmp_path / "inc.zarr", how)
    monkeypatch.setattr(train.checkpoint, "load_checkpoint", lambda *a: pytest.fail("policy built"))
    line = fails(
        capsys,
        lifelong_argv(path, tiny_checkpoint, tmp_path / "run"),
        2,
        f"error: {path}: incomplete store",
        "not committed",
        f"pipeline store verify {path}",
        "pipeline encode",
    )
    assert "no steps to train on" not in line
    assert not (tmp_path / "run").exists()


def test_train_lifelong_refuses_an_incomplete_store(tmp_path, store, tiny_checkpoint):
    import dataclasses

    from train.checkpoint import load_checkpoint
    from train.lifelong.config import LIFELONG_PRESETS
    from train.lifelong.trainer import train_lifelong

    path = incomplete(store, tmp_path / "inc.zarr", "planned")
    policy, _, _ = load_checkpoint(tiny_checkpoint)
    config = dataclasses.replace(LIFELONG_PRESETS["tiny"], algo="mlr")
    with pytest.raises(StoreError, match="incomplete store"):
        train_lifelong(
            FeatureStore.open(path), policy, tiny_checkpoint, config, tmp_path / "run", [[LIFELONG]], [BASE]
        )
    assert not (tmp_path / "run").exists()


# ------------------------------------------------------------------ 5. a demo file of a task the suite lacks
def test_a_demo_file_of_an_unknown_task_is_refused_naming_it_and_the_suites_tasks(
    capsys, tmp_path, data, tiny_checkpoint
):
    from sim.envs import suite_tasks

    mixed = tmp_path / "demos"
    shutil.copytree(data, mixed)
    stray = write_demo_file(mixed / "libero_object" / "pick_up_the_unicorn_demo.hdf5", 2, 9, STEPS)
    path = tmp_path / "latents.zarr"
    line = fails(
        capsys,
        encode_argv(tiny_checkpoint, mixed, path),
        2,
        f"error: {stray}: libero_object has no task 'pick_up_the_unicorn'",
        *[t.name for t in suite_tasks("libero_object")],
        "Rename the file",
    )
    assert line.count("unicorn") == 2  # the file and the task, not listed among the suite's
    assert not path.exists()


# ------------------------------------------------------------------ pipeline run keeps a failed stage's exit code
@pytest.mark.parametrize("stage_code", [1, 2])
def test_pipeline_run_exits_with_the_failed_stages_code(capsys, monkeypatch, tmp_path, data, stage_code):
    # the stage command prints its own error; run adds one line naming the stage and keeps the stage's code
    from pipeline import run as run_module
    from pipeline.commands import run as run_command

    monkeypatch.setattr(run_module, "launch_subprocess", recording_launcher([], lambda argv: stage_code))

    out = tmp_path / "run"
    args = cli.build_parser().parse_args(
        ["run", "--suite", "libero_object", "--data", str(data), "--out", str(out)]
    )
    assert cli.run_command(run_command.main, args) == stage_code
    err = capsys.readouterr().err
    assert f"failed (exit {stage_code}); fix the cause and re-run" in err and "Traceback" not in err, err
