"""`pipeline encode` demo counts per split: the first N demos in key order, recorded in the store, a changed
count refused, a file holding fewer than asked refused by option name before anything is written.

Hand-built demo files in LIBERO's layout (random frames, 2 steps per demo; no simulator): LIBERO-OBJECT base
task 0 with 3 demos and lifelong task 6 with 11 (demo_10 sorts after demo_9, not after demo_1).
"""

from __future__ import annotations

from pathlib import Path

import pytest
from encode_jobs import encode_frames
from synthetic_demos import write_demo_file

from featurestore.errors import InputError
from featurestore.store import FeatureStore
from pipeline.cli import main
from pipeline.encode import EncodeConfig, run_encode
from pipeline.encoders import EncoderSpec
from train.protocols import DemoCounts, get_protocol, task_name

STEPS = 2
PROTOCOL = get_protocol("libero_object")
BASE, LIFELONG = task_name(PROTOCOL.base[0]), task_name(PROTOCOL.lifelong[0])


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("demos")
    write_demo_file(root / "libero_object" / f"{BASE}_demo.hdf5", demos=3, seed=0, steps=STEPS)
    write_demo_file(root / "libero_object" / f"{LIFELONG}_demo.hdf5", demos=11, seed=1, steps=STEPS)
    return root


@pytest.fixture(scope="module")
def checkpoint(tiny_checkpoint: Path) -> Path:
    return tiny_checkpoint


def _config(checkpoint: Path, data: Path, store: Path, demos: DemoCounts) -> EncodeConfig:
    spec = EncoderSpec("latents", str(checkpoint), batch=16)
    return EncodeConfig(
        spec, str(data), str(store), "libero_object", (BASE, LIFELONG), workers=0, demos=demos
    )


def _keys(store: FeatureStore, name: str) -> list[str]:
    episodes = store.episodes(committed_only=False)
    return [str(k) for k in episodes.demo_key[episodes.task_id == store.task_id(name)]]


def _digest(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_paper_counts_take_every_base_demo_and_the_first_ten_lifelong_ones(checkpoint, data_dir, tmp_path):
    assert PROTOCOL.demos == DemoCounts(base=None, lifelong=10)
    path = tmp_path / "latents.zarr"
    store = run_encode(_config(checkpoint, data_dir, path, PROTOCOL.demos))
    assert _keys(store, BASE) == ["demo_0", "demo_1", "demo_2"]
    assert _keys(store, LIFELONG) == [f"demo_{i}" for i in range(10)]  # file order: demo_10 comes last
    assert store.attrs["demos"] == {"base": None, "lifelong": 10} == store.attrs["encode"]["demos"]
    before = _digest(path)
    run_encode(_config(checkpoint, data_dir, path, PROTOCOL.demos))  # same counts: resumes, nothing to do
    assert _digest(path) == before
    with pytest.raises(InputError, match="--demos-lifelong"):
        run_encode(_config(checkpoint, data_dir, path, DemoCounts(lifelong=5)))
    assert _digest(path) == before


def test_a_store_made_before_the_record_holds_every_demo_once_migrated(checkpoint, data_dir, tmp_path):
    """A version-1 store without the ``demos`` record is refused with `pipeline migrate`; migrated, it records
    what the code of that time encoded, every demo of each file, and a job with other counts is refused by them."""
    from store_v1 import rewrite_as_v1

    path = tmp_path / "all.zarr"
    run_encode(_config(checkpoint, data_dir, path, DemoCounts(base=None, lifelong=None)))
    rewrite_as_v1(path, without=("demos",))
    with pytest.raises(InputError, match=f"`pipeline migrate {path}`"):
        run_encode(_config(checkpoint, data_dir, path, PROTOCOL.demos))
    assert main(["migrate", str(path)]) == 0
    assert FeatureStore.open(path).attrs["demos"] == {"base": None, "lifelong": None}
    before = _digest(path)
    with pytest.raises(InputError, match=r"holds all / all demonstrations .* selects all / 10"):
        run_encode(_config(checkpoint, data_dir, path, PROTOCOL.demos))
    store = run_encode(_config(checkpoint, data_dir, path, DemoCounts(base=None, lifelong=None)))
    assert len(_keys(store, LIFELONG)) == 11 and _digest(path) == before


def test_the_same_demo_files_given_by_a_relative_path_are_the_same_files(
    checkpoint, data_dir, tmp_path, monkeypatch
):
    path = tmp_path / "rel.zarr"
    run_encode(_config(checkpoint, data_dir, path, DemoCounts(lifelong=None)))
    monkeypatch.chdir(data_dir.parent)
    store = run_encode(_config(checkpoint, Path(data_dir.name), path, DemoCounts(lifelong=None)))
    assert len(_keys(store, LIFELONG)) == 11


def test_a_file_with_fewer_demos_than_asked_is_refused_by_option_name(checkpoint, data_dir, tmp_path, capsys):
    store = tmp_path / "s.zarr"
    argv = ["encode", "--checkpoint", str(checkpoint), "--data", str(data_dir), "--store", str(store)]
    argv += ["--tasks", f"{BASE},{LIFELONG}", "--workers", "0"]
    assert main([*argv, "--demos-lifelong", "12"]) == 2
    assert "--demos-lifelong 12" in capsys.readouterr().err and not store.exists()
    assert main([*argv, "--demos-base", "4"]) == 2
    assert "--demos-base 4" in capsys.readouterr().err and not store.exists()
    assert main([*argv, "--demos-base", "2", "--demos-lifelong", "all"]) == 0
    written = FeatureStore.open(store)
    assert written.attrs["demos"] == {"base": 2, "lifelong": None} and len(_keys(written, BASE)) == 2


def test_pretraining_frames_store_selects_and_records_the_same_way(data_dir, tmp_path):
    path = tmp_path / "frames.zarr"
    encode_frames(str(data_dir), "libero_object", [BASE], str(path), DemoCounts(base=2))
    store = FeatureStore.open(path)
    assert _keys(store, BASE) == ["demo_0", "demo_1"] and store.attrs["demos"]["base"] == 2
    with pytest.raises(InputError, match="--demos-base"):
        encode_frames(str(data_dir), "libero_object", [BASE], str(path), PROTOCOL.demos)
