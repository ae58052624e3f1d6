"""`pipeline migrate` on feature stores and policy checkpoints (run directories: tests/test_lifelong.py).

Per kind, an artefact of the old format (tests/store_v1.py, tests/checkpoint_v1.py rewrite a current one as the
old code left it) is refused by every reader with the command that upgrades it; migrated, it holds what this
code writes and reads back the same data; a second migration changes nothing; a newer version is refused.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from checkpoint_v1 import rewrite_as_v1 as checkpoint_as_v1
from store_v1 import rewrite_as_v1 as store_as_v1
from synthetic_stores import ENCODE_RECORDS

import featurestore.migrate
from featurestore.episodes import EpisodeMeta
from featurestore.errors import InputError, StoreError
from featurestore.schema import ArraySpec, TaskInfo
from featurestore.store import FeatureStore
from featurestore.verify import verify
from pipeline.cli import main
from pipeline.run_layout import PROGRESS_FILE
from pipeline.run_progress import read_progress
from train.checkpoint import load_checkpoint, read_checkpoint, trained_render_lod

SPECS = {"latents": ArraySpec((4, 8), "float16"), "actions": ArraySpec((7,), "float32")}
LENGTHS = (5, 3, 4, 6, 7)


def episode(d: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(d)
    return {"latents": rng.normal(size=(LENGTHS[d], 4, 8)), "actions": rng.uniform(-1, 1, (LENGTHS[d], 7))}


def make_store(path: Path, attrs: dict | None = None) -> FeatureStore:
    """A latent store as `pipeline encode` makes one (its records), 5 episodes of 2 tasks, 2 rows per chunk."""
    store = FeatureStore.create(
        path,
        SPECS,
        {"kind": "latents", "E": 8, "M": 4, **ENCODE_RECORDS} if attrs is None else attrs,
        fingerprint="fp",
        language_dim=8,
        chunk_bytes=2 * 4 * 8 * 2,
    )
    tasks = [
        store.add_task(TaskInfo(f"t{k}", "libero_object", f"do {k}", "base"), np.ones(8)) for k in (0, 1)
    ]
    for d in range(len(LENGTHS)):
        store.append_episode(EpisodeMeta(tasks[d % 2], LENGTHS[d], f"t{d % 2}.hdf5", f"demo_{d}"), episode(d))
    store.add_sources({"t0.hdf5": "0" * 64, "t1.hdf5": "1" * 64})
    return store


def tree(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def data(path: Path) -> dict[str, np.ndarray]:
    store = FeatureStore.open(path)
    return {name: store.load(name) for name in store.specs} | {"checksums": store.checksums}


@pytest.mark.parametrize("checksums", [True, False], ids=["with_checksums", "before_checksums"])
def test_a_version_1_store_is_refused_then_migrated_to_what_this_code_writes(tmp_path, capsys, checksums):
    """A version-1 store (made with checksums, or before them and before `pipeline encode`'s records) is refused
    with `pipeline migrate STORE`; migrated, its attributes (digests included) and checksums are a current store's,
    its arrays unchanged, and a second migration changes nothing."""
    current = make_store(tmp_path / "current.zarr")
    path = make_store(tmp_path / "old.zarr").url
    store_as_v1(Path(path), checksums=checksums, without=() if checksums else ENCODE_RECORDS)
    for read in (FeatureStore.open, lambda p: FeatureStore.open(p, mode="a")):
        with pytest.raises(
            StoreError, match=rf"{path}: feature store of schema version 1.*`pipeline migrate {path}`"
        ):
            read(path)
    assert main(["store", "verify", path]) == 2
    assert f"`pipeline migrate {path}`" in capsys.readouterr().err

    assert main(["migrate", path]) == 0
    out = capsys.readouterr().out
    hashed = 0 if checksums else len(LENGTHS)
    assert f"{path}: feature store upgraded (checksums of {hashed} episode(s) recorded" in out
    if not checksums:
        assert "records demo_format, demos, proprio_parts, render_lod added" in out
    migrated = FeatureStore.open(path)
    assert migrated.attrs == current.attrs and verify(migrated) == []
    for name, values in data(Path(current.url)).items():
        np.testing.assert_array_equal(data(Path(path))[name], values, err_msg=name)
    before = tree(Path(path))
    assert main(["migrate", path]) == 0
    assert f"{path}: feature store already current" in capsys.readouterr().out
    assert tree(Path(path)) == before


def test_a_damaged_store_of_version_1_is_migrated_with_its_damaged_episodes_uncommitted(tmp_path, capsys):
    """An episode that does not read intact gets no checksum: it is un-committed, so re-encoding rewrites it, and
    the migration says so."""
    path = Path(make_store(tmp_path / "old.zarr").url)
    store_as_v1(path, checksums=False)
    chunk = path / "actions" / "c" / "0" / "0"
    raw = bytearray(chunk.read_bytes())
    raw[8:16] = bytes(b ^ 0xFF for b in raw[8:16])
    chunk.write_bytes(bytes(raw))
    assert main(["migrate", str(path)]) == 0
    out = capsys.readouterr().out
    assert "checksums of 4 episode(s) recorded" in out and "1 damaged episode(s) un-committed, ids [0]" in out
    store = FeatureStore.open(path)
    assert not store.committed[0] and store.committed[1:].all()
    assert verify(store, check_data=False) == [
        "1 planned episode(s) not committed (interrupted encode? re-run it): ids [0]"
    ]


def test_a_migration_stopped_before_its_last_write_leaves_a_version_1_store_that_a_rerun_finishes(
    tmp_path, monkeypatch
):
    current = make_store(tmp_path / "current.zarr")
    path = make_store(tmp_path / "old.zarr").url
    store_as_v1(Path(path), checksums=False, without=("demos",))
    real = featurestore.migrate._group

    def stopped(url):
        group = real(url)
        index = group["index"]
        if "checksum" in index and index["checksum"][:].min() >= 0:  # recorded: the root attributes are next
            raise KeyboardInterrupt
        return group

    monkeypatch.setattr(featurestore.migrate, "_group", stopped)
    with pytest.raises(KeyboardInterrupt):
        featurestore.migrate.migrate_store(path)
    monkeypatch.undo()
    with pytest.raises(StoreError, match="schema version 1"):
        FeatureStore.open(path)
    assert main(["migrate", path]) == 0
    assert FeatureStore.open(path).attrs == current.attrs


def test_newer_and_unknown_store_versions_are_refused_and_left_as_they_are(tmp_path, capsys):
    path = make_store(tmp_path / "new.zarr").url
    group = zarr.open_group(path, mode="r+")
    group.attrs["schema_version"] = 3
    before = tree(Path(path))
    with pytest.raises(
        StoreError, match=r"schema version 3, newer than this code's 2: made by a newer version"
    ):
        FeatureStore.open(path)
    assert main(["migrate", path]) == 2
    assert "newer than this code's 2" in capsys.readouterr().err and tree(Path(path)) == before


def test_a_store_pipeline_encode_did_not_make_gets_no_records(tmp_path, capsys):
    path = make_store(tmp_path / "plain.zarr", attrs={"E": 8}).url
    store_as_v1(Path(path))
    assert main(["migrate", path]) == 0
    assert "records" not in capsys.readouterr().out
    assert not set(ENCODE_RECORDS) & set(FeatureStore.open(path).attrs)


@pytest.mark.parametrize("render_lod", [True, False], ids=["lod_recorded", "before_the_lod_record"])
def test_a_version_1_checkpoint_is_refused_then_migrated_to_what_this_code_writes(
    tmp_path, tiny_checkpoint, capsys, render_lod
):
    """Both forms of a version-1 checkpoint (the LOD in meta or none, a config without the fields added since)
    are refused by name with `pipeline migrate`; migrated, they hold the header this code writes (the readable
    copy byte for byte), the same weights and the LOD (``full`` where none was recorded)."""
    source = tiny_checkpoint
    pt = tmp_path / "pre" / "policy.pt"
    pt.parent.mkdir()
    for suffix in (".pt", ".safetensors", ".json"):
        pt.with_suffix(suffix).write_bytes(Path(source).with_suffix(suffix).read_bytes())
    current = {
        s: torch.load(pt, weights_only=True) if s == ".pt" else pt.with_suffix(s).read_bytes()
        for s in (".pt", ".json")
    }
    checkpoint_as_v1(pt, render_lod=render_lod)
    for form in (pt, pt.with_suffix(".safetensors")):
        with pytest.raises(
            InputError, match=rf"checkpoint {form}: format version 1.*`pipeline migrate {form}`"
        ):
            load_checkpoint(form)

    assert main(["migrate", str(pt.with_suffix(".safetensors"))]) == 0  # either file names the checkpoint
    assert (
        f"{pt.with_suffix('.safetensors')}: policy checkpoint upgraded (3 files)" in capsys.readouterr().out
    )
    assert pt.with_suffix(".json").read_bytes() == current[".json"]
    upgraded = torch.load(pt, weights_only=True)
    assert upgraded.keys() == current[".pt"].keys()
    for key in ("format", "schema_version", "config", "render_lod", "pretrained_digest", "front_fingerprint"):
        assert upgraded[key] == current[".pt"][key], key
    assert json.dumps(upgraded["meta"], default=str) == json.dumps(current[".pt"]["meta"], default=str)
    for name, tensor in current[".pt"]["state_dict"].items():
        assert torch.equal(upgraded["state_dict"][name], tensor), name
    policy, _, _ = load_checkpoint(pt.with_suffix(".safetensors"))
    assert trained_render_lod(pt) == "full" and read_checkpoint(pt)["meta"] == current[".pt"]["meta"]
    before = tree(pt.parent)
    assert main(["migrate", str(pt)]) == 0 and "already current" in capsys.readouterr().out
    assert tree(pt.parent) == before


def test_a_newer_checkpoint_is_refused_and_left_as_it_is(tmp_path, tiny_checkpoint, capsys):
    source = tiny_checkpoint
    pt = tmp_path / "policy.pt"
    state = torch.load(source, weights_only=True)
    torch.save({**state, "schema_version": 3}, pt)
    with pytest.raises(
        InputError, match=r"format version 3, newer than this code's 2: made by a newer version"
    ):
        read_checkpoint(pt)
    before = pt.read_bytes()
    assert main(["migrate", str(pt)]) == 2
    assert (
        "format version 3 is not one this code knows" in capsys.readouterr().err and pt.read_bytes() == before
    )


def test_migrate_upgrades_every_artefact_below_a_directory(tmp_path, tiny_checkpoint, capsys):
    """A `pipeline run` output: its record of finished stages, checkpoint and stores are found and upgraded by
    one command; a directory without any artefact is refused by name."""
    source = tiny_checkpoint
    out = tmp_path / "out"
    (out / "pretrain").mkdir(parents=True)
    for suffix in (".pt", ".safetensors", ".json"):
        (out / "pretrain" / "policy").with_suffix(suffix).write_bytes(
            Path(source).with_suffix(suffix).read_bytes()
        )
    checkpoint_as_v1(out / "pretrain" / "policy.pt")
    for name in ("latents.zarr", "pretrain/backbone.zarr"):
        store_as_v1(Path(make_store(out / name).url))
    (out / "notes.txt").write_text("not an artefact")
    finished = {"command": "report", "config": {"runs": ["r"], "out": "report"}, "seconds": 1.0}
    (out / PROGRESS_FILE).write_text(json.dumps({"report": finished}))  # version 1: the stages themselves
    assert main(["migrate", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert read_progress(out) == {"report": finished}
    assert [line.split(": ")[0] for line in lines] == [
        str(out),
        str(out / "latents.zarr"),
        str(out / "pretrain" / "backbone.zarr"),
        str(out / "pretrain" / "policy.safetensors"),
    ]
    assert all("upgraded" in line for line in lines)
    load_checkpoint(out / "pretrain" / "policy.pt")
    FeatureStore.open(out / "pretrain" / "backbone.zarr")
    assert main(["migrate", str(out)]) == 0
    assert capsys.readouterr().out.count("already current") == 4
    (tmp_path / "empty").mkdir()
    assert main(["migrate", str(tmp_path / "empty")]) == 2
    assert (
        "no lifelong run directory (run.json), feature store (zarr), policy checkpoint (.pt / .safetensors) or "
        "`pipeline run` output (progress.json)" in capsys.readouterr().err
    )
