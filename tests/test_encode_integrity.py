"""`pipeline encode` and `pipeline store repair` on damaged stores and non-finite demos (no simulator).

Hand-built demo files in LIBERO's layout (random frames, 3 steps per demo) for LIBERO-OBJECT base tasks 0 and
1, encoded with the ``tiny`` preset saved as a checkpoint. Non-finite actions or joint states are refused
before anything is written, naming file, demo and key; a damaged store is repaired by re-encoding exactly the
damaged episodes, which gives the undamaged store back byte for byte.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
import zarr
from encode_jobs import encode_frames
from synthetic_demos import write_demo_file as _write

import pipeline.encode
from featurestore.errors import StoreDamaged
from featurestore.store import FeatureStore
from featurestore.verify import verify
from pipeline.cli import main
from pipeline.demos import DemoFormatError, open_demo_file
from pipeline.encode import EncodeConfig, run_encode
from pipeline.encoders import EncoderSpec
from train.protocols import DemoCounts, get_protocol, task_name

STEPS = 3
PROTOCOL = get_protocol("libero_object")
TASKS = [task_name(PROTOCOL.base[0]), task_name(PROTOCOL.base[1])]


def write_demo_file(path: Path, demos: int, seed: int, bad: tuple[str, int, float] | None = None) -> Path:
    return _write(path, demos, seed, STEPS, bad)


def demo_path(root: Path, task: int) -> Path:
    return root / "libero_object" / f"{TASKS[task]}_demo.hdf5"


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("demos")
    for task in (0, 1):
        write_demo_file(demo_path(root, task), demos=3, seed=task)
    return root


@pytest.fixture(scope="module")
def checkpoint(tiny_checkpoint: Path) -> Path:
    return tiny_checkpoint


def config(checkpoint: Path, data: Path, store: Path) -> EncodeConfig:
    spec = EncoderSpec("latents", str(checkpoint), batch=16)
    return EncodeConfig(
        spec, str(data), str(store), "libero_object", tuple(TASKS), workers=0, demos=DemoCounts()
    )


@pytest.fixture(scope="module")
def clean_store(checkpoint, data_dir, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("stores") / "latents.zarr"
    run_encode(config(checkpoint, data_dir, path))
    return path


def tree(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def copy_store(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


@pytest.fixture
def encoded(monkeypatch) -> list[int]:
    """Ids of the episodes `pipeline encode` encodes from now on (inline runs)."""
    seen: list[int] = []
    real = pipeline.encode.encode_episode

    def spy(spec, job):
        seen.append(job.episode_id)
        return real(spec, job)

    monkeypatch.setattr(pipeline.encode, "encode_episode", spy)
    return seen


# ------------------------------------------------------------------------------------------- non-finite demos
@pytest.mark.parametrize(
    ("dataset", "value", "shown"),
    [
        ("actions", np.nan, "nan"),
        ("obs/joint_states", np.inf, "inf"),
        ("obs/gripper_states", -np.inf, "-inf"),
    ],
)
def test_non_finite_demo_values_are_refused_naming_file_demo_and_key(tmp_path, capsys, dataset, value, shown):
    data = tmp_path / "demos"
    write_demo_file(demo_path(data, 0), demos=3, seed=0)
    bad = write_demo_file(demo_path(data, 1), demos=3, seed=1, bad=(dataset, 2, value))
    store = tmp_path / "backbone.zarr"
    argv = ["encode", "--kind", "backbone", "--preset", "tiny", "--data", str(data), "--store", str(store)]
    assert main([*argv, "--tasks", "0,1", "--workers", "0"]) == 2
    err = capsys.readouterr().err
    assert f"{bad}: demo_2: dataset '{dataset}' holds non-finite values ({shown} at step 1, column 0;" in err
    assert "Traceback" not in err and not store.exists()  # nothing written, not even the store
    with pytest.raises(DemoFormatError, match=rf"demo_2: dataset '{dataset}' holds non-finite"):
        open_demo_file(bad).demo("demo_2")
    open_demo_file(bad).demo("demo_1")  # the other demos still read


def test_non_finite_demos_leave_an_existing_store_untouched(clean_store, checkpoint, data_dir, tmp_path):
    store = copy_store(clean_store, tmp_path / "s.zarr")
    before = tree(store)
    data = tmp_path / "demos"
    write_demo_file(demo_path(data, 0), demos=3, seed=0)
    write_demo_file(demo_path(data, 1), demos=3, seed=1, bad=("actions", 0, np.nan))
    with pytest.raises(DemoFormatError, match="demo_0: dataset 'actions' holds non-finite"):
        run_encode(config(checkpoint, data, store))
    assert tree(store) == before


# ------------------------------------------------------------------------------------------- repair
def test_store_repair_reencodes_exactly_the_damaged_episodes(
    clean_store, data_dir, tmp_path, capsys, encoded
):
    store = copy_store(clean_store, tmp_path / "s.zarr")
    clean = tree(store)
    raw = zarr.open_group(str(store), mode="r+")
    # episode 1 (steps 3..5): still decodes, but is not what was written
    raw["actions"][4] = raw["actions"][4] * 0.5
    raw["latents"][16] = 0  # episode 5 (steps 15..17)
    assert main(["store", "verify", str(store)]) == 1
    out = capsys.readouterr().out
    assert f"problem: episode 1 (task '{TASKS[0]}', {demo_path(data_dir, 0)}:demo_1): array 'actions'" in out
    assert f"problem: episode 5 (task '{TASKS[1]}', {demo_path(data_dir, 1)}:demo_2): array 'latents'" in out
    assert "2 damaged episode(s), ids [1, 5]" in out
    with pytest.raises(StoreDamaged, match=r"array 'latents': the data of 1 episode\(s\) differs"):
        FeatureStore.open(store).load("latents")
    assert main(["store", "repair", "--dry-run", str(store)]) == 1 and encoded == []
    assert main(["store", "repair", str(store)]) == 0
    assert "re-encoding 2 damaged episode(s), ids [1, 5]" in capsys.readouterr().out
    assert sorted(encoded) == [1, 5]
    assert tree(store) == clean


def test_rerunning_encode_reencodes_a_deleted_shard(clean_store, checkpoint, data_dir, tmp_path, encoded):
    store = copy_store(clean_store, tmp_path / "s.zarr")
    clean = tree(store)
    (store / "actions" / "c" / "0" / "0").unlink()  # the only actions shard: every episode
    assert len(verify(FeatureStore.open(store))) == 7
    run_encode(config(checkpoint, data_dir, store))
    assert sorted(encoded) == list(range(6))
    assert tree(store) == clean


def test_a_frames_store_is_repaired_by_re_encoding_its_damaged_episodes(data_dir, tmp_path, capsys):
    """A frames store records its encode job like the other kinds, so `pipeline store repair` rebuilds it."""
    path = tmp_path / "frames.zarr"
    encode_frames(str(data_dir), "libero_object", TASKS[:1], str(path), DemoCounts())
    clean = tree(path)
    raw = zarr.open_group(str(path), mode="r+")
    raw["proprio"][7] = 0.0  # episode 2
    assert main(["store", "repair", str(path)]) == 0
    assert "re-encoding 1 damaged episode(s), ids [2]" in capsys.readouterr().out
    assert tree(path) == clean and verify(FeatureStore.open(path)) == []


def test_the_pretraining_frames_store_refuses_non_finite_demos_before_writing(tmp_path):
    data = tmp_path / "demos"
    bad = write_demo_file(demo_path(data, 0), demos=3, seed=0, bad=("obs/joint_states", 1, np.nan))
    path = tmp_path / "frames.zarr"
    with pytest.raises(DemoFormatError, match=rf"{bad}: demo_1: dataset 'obs/joint_states' holds non-finite"):
        encode_frames(str(data), "libero_object", TASKS[:1], str(path), DemoCounts())
    assert not path.exists()


def test_raw_frame_replay_refuses_non_finite_proprio(tmp_path):
    from pipeline.raw_frames import HDF5FrameLoader

    bad = write_demo_file(tmp_path / "x_demo.hdf5", demos=2, seed=0, bad=("obs/joint_states", 1, np.inf))
    loader = HDF5FrameLoader()
    assert loader(str(bad), "demo_0", np.array([0, 2]))["joint_states"].shape == (2, 7)
    with pytest.raises(DemoFormatError, match=rf"{bad}: demo_1: dataset 'obs/joint_states' .*inf at step 1"):
        loader(str(bad), "demo_1", np.array([2, 1, 1]))
    loader.close()
