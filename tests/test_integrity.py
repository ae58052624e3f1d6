"""A feature store detects its own damage: chunk crc32c, per-episode checksums, attribute digests.

Small stores (2 rows per inner chunk, 16 per shard, 7 episodes over 3 shards) damaged on disk the way the
issue lists: a deleted shard, 64 flipped bytes, a truncated shard, a corrupted actions chunk, an edited
fingerprint. For each: ``verify`` names every damaged episode (id, task, source file) and nothing else, the
readers raise ``StoreDamaged`` naming the store and the array, and un-committing the damaged episodes then
re-writing them gives a store identical byte for byte to the undamaged one.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import zarr

from featurestore import integrity
from featurestore.episodes import EpisodeMeta
from featurestore.errors import InputError, StoreDamaged
from featurestore.schema import ArraySpec, TaskInfo
from featurestore.store import FeatureStore
from featurestore.verify import scan, verify
from pipeline.cli import main

M, E = 4, 8
SPECS = {"latents": ArraySpec((M, E), "float16"), "actions": ArraySpec((7,), "float32")}
LENGTHS = (5, 3, 4, 6, 7, 2, 9)  # starts 0, 5, 8, 12, 18, 25, 27; 36 rows; shards of 16 rows
CHUNK_BYTES = 2 * M * E * 2  # 2 latent rows per inner chunk (actions: 4 rows, 32 per shard)


def episode_data(d: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(d)
    n = LENGTHS[d]
    return {"latents": rng.normal(size=(n, M, E)), "actions": rng.uniform(-1, 1, (n, 7))}


def make_store(path: Path) -> FeatureStore:
    store = FeatureStore.create(
        path,
        SPECS,
        {"E": E, "M": M, "token_layout": ["agentview", "eye_in_hand", "state", "language"]},
        fingerprint="fp-a",
        language_dim=E,
        chunk_bytes=CHUNK_BYTES,
    )
    tasks = [
        store.add_task(TaskInfo(f"task{k}", "libero_object", f"do {k}", "base"), np.ones(E)) for k in (0, 1)
    ]
    for d in range(len(LENGTHS)):
        meta = EpisodeMeta(tasks[d % 2], LENGTHS[d], f"task{d % 2}_demo.hdf5", f"demo_{d}", success=True)
        store.append_episode(meta, episode_data(d))
    store.add_sources({"task0_demo.hdf5": "0" * 64, "task1_demo.hdf5": "1" * 64})
    return store


def tree_digest(root: Path) -> dict[str, str]:
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture
def store_path(tmp_path) -> Path:
    path = tmp_path / "s.zarr"
    make_store(path)
    return path


def flip(path: Path, offset: int = 20, count: int = 64) -> None:
    data = bytearray(path.read_bytes())
    for i in range(offset, min(offset + count, len(data))):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))


def damaged_ids(path: Path) -> list[int]:
    return scan(FeatureStore.open(path)).episode_ids


def repair_in_place(path: Path) -> list[int]:
    """What `pipeline store repair` does, with the episodes' known data instead of an encoder."""
    store = FeatureStore.open(path, mode="a")
    ids = store.invalidate(scan(store).episode_ids)
    for i in ids:
        store.write_episode(i, episode_data(i))
    return ids


def test_a_clean_store_verifies_and_records_a_checksum_per_episode(store_path):
    store = FeatureStore.open(store_path)
    assert verify(store) == []
    assert (store.checksums != integrity.NO_CHECKSUM).all()
    assert store.array("latents").shards[0] == 16 and store.array("latents").chunks[0] == 2
    expected = integrity.checksum(episode_data(3)["latents"].astype("float16"))
    assert store.checksums[3, 0] == expected
    np.testing.assert_array_equal(store.load("latents")[12:18], episode_data(3)["latents"].astype("float16"))


@pytest.mark.parametrize(
    ("case", "array", "expected"),
    [
        ("deleted latents shard", "latents", [3, 4, 5, 6]),  # shard 1: rows 16..31
        ("flipped bytes", "latents", [0]),  # the first inner chunk of shard 0: rows 0..1
        ("truncated shard", "latents", [3, 4, 5, 6]),  # its index is gone: every chunk of shard 1
        ("corrupted actions chunk", "actions", [0]),  # actions chunk 0: rows 0..3
    ],
)
def test_damage_is_reported_by_episode_refused_by_readers_and_repaired(store_path, case, array, expected):
    clean = tree_digest(store_path)
    if array == "actions":
        shard = store_path / "actions" / "c" / "0" / "0"
    else:
        shard = store_path / "latents" / "c" / ("0" if case == "flipped bytes" else "1") / "0" / "0"
    if case == "deleted latents shard":
        shard.unlink()
    elif case == "truncated shard":
        shard.write_bytes(shard.read_bytes()[: len(shard.read_bytes()) // 2])
    elif case == "flipped bytes":
        flip(shard)
    else:
        flip(shard, offset=8, count=8)  # inside the first inner chunk's compressed bytes
    store = FeatureStore.open(store_path)
    problems = verify(store)
    assert damaged_ids(store_path) == expected
    for i in expected:  # every damaged episode by id, task and source file; no other
        assert any(
            p.startswith(f"episode {i} (task 'task{i % 2}', task{i % 2}_demo.hdf5:demo_{i})")
            for p in problems
        )
    assert not any(p.startswith(f"episode {i} ") for p in problems for i in set(range(7)) - set(expected))
    assert f"`pipeline store repair {store_path}`" in problems[-1]
    with pytest.raises(StoreDamaged, match=rf"{store_path}: array '{array}'"):
        FeatureStore.open(store_path).load(array)
    steps = store.steps_of(episode_ids=[expected[0]])
    with pytest.raises(StoreDamaged, match=rf"{store_path}: array '{array}'"):
        FeatureStore.open(store_path).read(array, steps)
    # the rest of the store still reads: episode 1 (rows 5..7) is in shard 0, on other chunks
    FeatureStore.open(store_path).read(array, store.steps_of(episode_ids=[1]))
    assert repair_in_place(store_path) == expected
    assert verify(FeatureStore.open(store_path)) == []
    assert tree_digest(store_path) == clean


def test_cli_verify_exits_1_naming_the_damage_and_0_when_clean(store_path, capsys):
    assert main(["store", "verify", str(store_path)]) == 0
    assert "ok (7 episodes" in capsys.readouterr().out
    (store_path / "latents" / "c" / "0" / "0" / "0").unlink()
    assert main(["store", "verify", str(store_path)]) == 1
    out = capsys.readouterr().out
    assert (
        "problem: episode 0 (task 'task0', task0_demo.hdf5:demo_0): array 'latents' shard latents/c/0/0/0"
        in out
    )
    assert "Traceback" not in out


def test_data_changed_under_a_valid_chunk_is_caught_by_its_checksum(store_path):
    """Bytes that decode (written through zarr, bypassing the store) are not what the store committed."""
    raw = zarr.open_group(str(store_path), mode="r+")["actions"]
    raw[9] = raw[9] + 0.5  # episode 2 (rows 8..11)
    assert damaged_ids(store_path) == [2]
    with pytest.raises(StoreDamaged, match=r"array 'actions': the data of 1 episode\(s\) differs.*episode 2"):
        FeatureStore.open(store_path).load("actions")
    assert repair_in_place(store_path) == [2]
    assert verify(FeatureStore.open(store_path)) == []


def test_an_edited_fingerprint_is_reported_and_refused(store_path):
    meta = store_path / "zarr.json"
    doc = json.loads(meta.read_text())
    doc["attributes"]["fingerprint"] = "fp-b"
    meta.write_text(json.dumps(doc))
    problems = verify(FeatureStore.open(store_path))
    assert problems == [
        "attributes: attribute 'fingerprint' differs from the value the store wrote (edited by hand?)"
    ]
    with pytest.raises(StoreDamaged, match="fingerprint attribute differs"):
        FeatureStore.open(store_path, fingerprint="fp-b")


def test_attributes_written_by_the_store_keep_their_digests(store_path):
    store = FeatureStore.open(store_path, mode="a")
    store.set_attrs({"render_lod": "fast"})
    store.add_sources({"task2_demo.hdf5": "2" * 64})
    assert verify(FeatureStore.open(store_path)) == []
    group = zarr.open_group(str(store_path), mode="r+")
    group.attrs["extra"] = 1  # not through the store
    assert verify(FeatureStore.open(store_path)) == [
        "attributes: no digest recorded for ['extra']: written outside the store, not by it (edited by hand?)"
    ]


def test_a_removed_integrity_record_is_reported(store_path):
    group = zarr.open_group(str(store_path), mode="r+")
    group.attrs.put({k: v for k, v in group.attrs.asdict().items() if k != integrity.ATTR})
    store = FeatureStore.open(store_path)
    assert verify(store)[0].startswith("attributes: the integrity record (attribute digests) is missing")
    with pytest.raises(StoreDamaged, match="the integrity record .* is missing or malformed"):
        store.check_fingerprint("fp-a")


def test_non_finite_values_never_enter_a_store(store_path):
    store = FeatureStore.open(store_path, mode="a")
    (ep,) = store.plan([EpisodeMeta(0, 4, "task0_demo.hdf5", "demo_50")])
    data = {"latents": np.zeros((4, M, E)), "actions": np.zeros((4, 7))}
    data["actions"][2, 5] = np.nan
    with pytest.raises(
        InputError,
        match=r"task0_demo.hdf5:demo_50: array 'actions' holds non-finite values \(first at step 2, element \(5,\)",
    ):
        store.write_episode(int(ep), data)
    data["actions"][2, 5] = 0
    data["latents"][1, 0, 0] = np.inf
    with pytest.raises(InputError, match="array 'latents' holds non-finite"):
        store.write_episode(int(ep), data)
    data["latents"][1, 0, 0] = 1e6  # finite, but inf once cast to float16
    with pytest.raises(InputError, match="array 'latents' holds non-finite"):
        store.write_episode(int(ep), data)
    assert not FeatureStore.open(store_path).committed[int(ep)]


def test_an_atomic_write_removes_the_temporaries_a_killed_write_of_it_left(tmp_path):
    """A SIGKILL mid-write leaves ``atomic_path``'s temporary behind (its clean-up never runs); the next write of
    the same file removes it, and leaves another file's temporaries alone."""
    from featurestore.persist import write_json_atomic

    final = tmp_path / "policy.safetensors"
    left = tmp_path / ".policy.safetensors.k1ll3d_0.tmp"  # as tempfile.mkstemp names them
    left.write_text("half")
    (tmp_path / ".policy.safetensors.k1ll3d_0.tmp.d").mkdir()  # not one of them
    others = tmp_path / ".policy.safetensors.json.abcdefgh.tmp"  # another file's (policy.safetensors.json)
    others.write_text("half")
    write_json_atomic(final, {"b": 2})
    assert json.loads(final.read_text()) == {"b": 2}
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        ".policy.safetensors.json.abcdefgh.tmp",
        ".policy.safetensors.k1ll3d_0.tmp.d",
        "policy.safetensors",
    ]
