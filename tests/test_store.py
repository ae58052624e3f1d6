"""FeatureStore and ReplayBuffer: schema, commit semantics, windows, fingerprints, malformed input."""

from __future__ import annotations

import uuid

import numpy as np
import pytest

from featurestore.episodes import EpisodeMeta
from featurestore.errors import FingerprintMismatch, InputError, StoreError
from featurestore.replay import ReplayBuffer, ReplayConfig
from featurestore.schema import ArraySpec, TaskInfo
from featurestore.store import FeatureStore

M, E = 4, 8
SPECS = {"latents": ArraySpec((M, E), "float16"), "actions": ArraySpec((7,), "float32")}


def make_store(url, lengths_by_task=((5, 3), (4,)), chunk_bytes=1 << 20) -> FeatureStore:
    store = FeatureStore.create(
        url,
        SPECS,
        {"E": E, "M": M, "token_layout": ["agentview", "eye_in_hand", "state", "language"]},
        fingerprint="fp-a",
        language_dim=E,
        chunk_bytes=chunk_bytes,
    )
    rng = np.random.default_rng(0)
    for k, lengths in enumerate(lengths_by_task):
        split = "base" if k == 0 else "lifelong"
        t = store.add_task(TaskInfo(f"task{k}", "libero_object", f"do {k}", split), rng.normal(size=E))
        for d, n in enumerate(lengths):
            data = {"latents": rng.normal(size=(n, M, E)), "actions": rng.uniform(-1, 1, size=(n, 7))}
            store.append_episode(EpisodeMeta(t, n, f"task{k}_demo.hdf5", f"demo_{d}", success=True), data)
    return store


@pytest.fixture(params=["local", "memory"])
def url(request, tmp_path):
    return str(tmp_path / "s.zarr") if request.param == "local" else f"memory://{uuid.uuid4().hex}"


def test_round_trip_and_index(url):
    store = make_store(url)
    reopened = FeatureStore.open(url)
    eps = reopened.episodes()
    assert eps.start.tolist() == [0, 5, 8] and eps.length.tolist() == [5, 3, 4]
    assert eps.task_id.tolist() == [0, 0, 1] and eps.demo_key.tolist() == ["demo_0", "demo_1", "demo_0"]
    assert [t.split for t in reopened.tasks] == ["base", "lifelong"]
    np.testing.assert_array_equal(reopened.task_language, store.task_language)
    assert reopened.attrs["M"] == M and reopened.fingerprint == "fp-a"
    np.testing.assert_array_equal(reopened.read("latents", np.arange(12)), store.array("latents")[:])
    assert reopened.steps_of(task_ids=[1]).tolist() == [8, 9, 10, 11]
    assert reopened.steps_of(episode_ids=[1]).tolist() == [5, 6, 7]
    assert reopened.steps_of().tolist() == list(range(12))
    assert reopened.task_of_steps().tolist() == [0] * 8 + [1] * 4


def test_windows_follow_padding_rule(tmp_path):
    store = make_store(str(tmp_path / "s.zarr"))
    idx = store.window_index(np.array([0, 2, 5, 7, 11]), 4)
    assert idx.tolist() == [[0, 0, 0, 0], [0, 0, 1, 2], [5, 5, 5, 5], [5, 5, 6, 7], [8, 9, 10, 11]]
    lat = store.array("latents")[:]
    win = store.read_windows("latents", np.array([6]), 3)
    np.testing.assert_array_equal(win[0], lat[[5, 5, 6]])
    store.load("latents")  # cached reads give the same values
    np.testing.assert_array_equal(store.read_windows("latents", np.array([6]), 3), win)


def test_chunks_along_time_and_sharded(tmp_path):
    store = make_store(str(tmp_path / "s.zarr"), chunk_bytes=3 * M * E * 2)  # 3 rows of M*E fp16 per chunk
    arr = store.array("latents")
    assert arr.chunks == (3, M, E) and arr.shards == (24, M, E)
    default = make_store(str(tmp_path / "d.zarr"))
    assert default.array("latents").chunks[0] * default.row_bytes(["latents"]) >= 1 << 20


def test_uncommitted_episode_is_invisible_and_replanning_resumes(url):
    store = make_store(url)
    t = 1
    ids = store.plan(
        [EpisodeMeta(t, 6, "task1_demo.hdf5", "demo_1"), EpisodeMeta(t, 2, "task1_demo.hdf5", "demo_2")]
    )
    assert ids.tolist() == [3, 4] and store.n_steps == 20
    reader = FeatureStore.open(url)
    assert len(reader.episodes()) == 3 and not reader.complete
    with pytest.raises(InputError, match="no committed episode"):
        reader.window_index(np.array([13]), 2)
    again = FeatureStore.open(url, mode="a").plan([EpisodeMeta(t, 2, "task1_demo.hdf5", "demo_2")])
    assert again.tolist() == [4]
    with pytest.raises(StoreError, match="planned with length"):
        store.plan([EpisodeMeta(t, 7, "task1_demo.hdf5", "demo_1")])


def test_other_fingerprint_refused(tmp_path):
    url = str(tmp_path / "s.zarr")
    make_store(url)
    with pytest.raises(FingerprintMismatch, match="refusing to mix"):
        FeatureStore.open(url, mode="a", fingerprint="fp-b")
    FeatureStore.open(url, mode="a", fingerprint="fp-a")


def test_malformed_inputs_fail_clearly(tmp_path):
    url = str(tmp_path / "s.zarr")
    store = make_store(url)
    with pytest.raises(StoreError, match="already exists"):
        FeatureStore.create(url, SPECS, {}, fingerprint="x", language_dim=E)
    with pytest.raises(StoreError, match="no feature store"):
        FeatureStore.open(tmp_path / "missing.zarr")
    (ep,) = store.plan([EpisodeMeta(0, 3, "f.hdf5", "demo_9")])
    with pytest.raises(InputError, match=r"f.hdf5:demo_9: array 'latents' has shape"):
        store.write_episode(int(ep), {"latents": np.zeros((2, M, E)), "actions": np.zeros((3, 7))})
    with pytest.raises(InputError, match="missing array"):
        store.write_episode(int(ep), {"latents": np.zeros((3, M, E))})
    with pytest.raises(InputError, match="empty episode"):
        store.plan([EpisodeMeta(0, 0, "f.hdf5", "demo_10")])
    with pytest.raises(InputError, match="split must be"):
        TaskInfo("x", "s", "i", "other")
    with pytest.raises(InputError, match="language embedding shape"):
        store.add_task(TaskInfo("x", "s", "i", "base"), np.zeros(3))
    with pytest.raises(StoreError, match="read-only"):
        FeatureStore.open(url).plan([EpisodeMeta(0, 3, "f.hdf5", "demo_11")])
    assert not store.committed[int(ep)]  # nothing half-written became visible
    not_a_store = tmp_path / "plain.zarr"
    import zarr

    zarr.open_group(str(not_a_store), mode="w")
    with pytest.raises(StoreError, match=r"plain.zarr: not a feature store \(no schema_version"):
        FeatureStore.open(not_a_store)


def test_failed_local_create_leaves_nothing(tmp_path):
    with pytest.raises(Exception, match="dtype|data type"):
        FeatureStore.create(
            tmp_path / "bad.zarr", {"x": ArraySpec((2,), "not-a-dtype")}, {}, fingerprint="f", language_dim=2
        )
    assert not (tmp_path / "bad.zarr").exists()
    assert list(tmp_path.iterdir()) == []


def test_source_hash_change_refused(tmp_path):
    store = make_store(str(tmp_path / "s.zarr"))
    store.add_sources({"a.hdf5": "0" * 64})
    with pytest.raises(StoreError, match="changed since"):
        store.add_sources({"a.hdf5": "1" * 64})


def test_replay_probability_balance_and_persistence(tmp_path):
    store = make_store(str(tmp_path / "s.zarr"), lengths_by_task=((400, 400), (400,), (300,)))
    rb = ReplayBuffer(ReplayConfig(p=0.5, seed=3), store.fingerprint)
    kept0 = rb.add_task(store, 0)
    assert 300 < len(kept0) < 500 and set(kept0) <= set(store.steps_of(task_ids=[0]).tolist())
    budgeted = ReplayBuffer(ReplayConfig(p=0.5, budget_steps=300, seed=3), store.fingerprint)
    for t in (0, 1, 2):
        budgeted.add_task(store, t)
    sizes = {t: len(s) for t, s in budgeted.steps_by_task().items()}
    assert sizes == {0: 100, 1: 100, 2: 100}
    # seeded per task: the same task gives the same selection whatever came before
    other = ReplayBuffer(ReplayConfig(p=0.5, seed=3), store.fingerprint)
    other.add_task(store, 1)
    rb.add_task(store, 1)
    np.testing.assert_array_equal(other.steps([1]), rb.steps([1]))
    size = rb.nbytes(store, window=8)
    windows = np.unique(store.window_index(rb.steps(), 8))
    assert size["bytes"] == len(windows) * M * E * 2 + len(rb) * 7 * 4
    path = tmp_path / "replay.npz"
    rb.save(path)
    loaded = ReplayBuffer.load(path, store)
    assert loaded.task_ids == [0, 1] and loaded.config == rb.config
    np.testing.assert_array_equal(loaded.steps(), rb.steps())
    with pytest.raises(InputError, match="already in the replay"):
        rb.add_task(store, 0)
    (tmp_path / "junk.npz").write_bytes(b"nope")
    with pytest.raises(InputError, match="not a replay buffer"):
        ReplayBuffer.load(tmp_path / "junk.npz")
