"""Similarity from the store equals the direct all-pairs numpy definition; pair selection on crafted matrices."""

from __future__ import annotations

import numpy as np
import pytest

from featurestore.episodes import EpisodeMeta
from featurestore.errors import InputError
from featurestore.schema import ArraySpec, TaskInfo
from featurestore.similarity import similarity_matrix
from featurestore.store import FeatureStore
from train.lifelong.ifa_pairs import ifa_pairs, select_ifa_pairs, top_pairs

LAYOUT = ["agentview", "eye_in_hand", "state", "language"]


def crafted_store(url: str, seed: int = 0) -> tuple[FeatureStore, dict[int, np.ndarray]]:
    rng = np.random.default_rng(seed)
    store = FeatureStore.create(
        url,
        {"latents": ArraySpec((4, 6), "float16")},
        {"token_layout": LAYOUT},
        fingerprint="f",
        language_dim=6,
    )
    data = {}
    for t in range(4):
        store.add_task(TaskInfo(f"t{t}", "s", f"i{t}", "base"), rng.normal(size=6))
        center = rng.normal(size=(4, 6))
        chunks = []
        for d in range(2):
            n = int(rng.integers(5, 40))
            lat = (center + 0.7 * rng.normal(size=(n, 4, 6))).astype(np.float16)
            store.append_episode(EpisodeMeta(t, n, f"t{t}.hdf5", f"demo_{d}"), {"latents": lat})
            chunks.append(lat)
        data[t] = np.concatenate(chunks)
    return store, data


def direct_similarity(a: np.ndarray, b: np.ndarray) -> float:
    a = a.astype(np.float64) / np.linalg.norm(a.astype(np.float64), axis=1, keepdims=True)
    b = b.astype(np.float64) / np.linalg.norm(b.astype(np.float64), axis=1, keepdims=True)
    return float(np.mean(a @ b.T))


def test_similarity_equals_all_pairs_mean_cosine(tmp_path):
    store, data = crafted_store(str(tmp_path / "s.zarr"))
    for modality in ("agentview", "language"):
        m = LAYOUT.index(modality)
        sim = similarity_matrix(store, modality)
        expected = np.array(
            [[direct_similarity(data[i][:, m], data[j][:, m]) for j in range(4)] for i in range(4)]
        )
        np.testing.assert_allclose(sim, expected, rtol=1e-10, atol=1e-12)


def test_similarity_on_given_steps_is_blockwise_exact(tmp_path):
    store, data = crafted_store(str(tmp_path / "s.zarr"))
    subset = {0: store.steps_of(task_ids=[0])[::3], 2: store.steps_of(task_ids=[2])}
    from featurestore.similarity import mean_directions

    u = mean_directions(store, 0, subset, block=4)
    lat = store.array("latents")[:]
    direct = direct_similarity(lat[subset[0], 0], lat[subset[2], 0])
    assert u[0] @ u[1] == pytest.approx(direct, rel=1e-10)


def test_top_pairs_ranking_and_ties():
    sim = np.array([[1.0, 0.9, 0.1, 0.5], [0.9, 1.0, 0.5, 0.2], [0.1, 0.5, 1.0, 0.3], [0.5, 0.2, 0.3, 1.0]])
    # off-diagonal pairs ranked: (0,1)=.9, (0,3)=.5, (1,2)=.5 (tie: (0,3) first), (2,3)=.3, (1,3)=.2, (0,2)=.1
    assert top_pairs(sim, 0.5) == {(0, 1), (0, 3), (1, 2)}
    assert top_pairs(sim, 0.3) == {(0, 1), (0, 3)}  # ceil(0.3 * 6) = 2
    assert len(top_pairs(sim, 1.0)) == 6
    with pytest.raises(InputError, match="proportion"):
        top_pairs(sim, 0.0)


def test_select_pairs_needs_both_modalities_and_one_new_task():
    ids = [0, 1, 2, 3]
    vision = np.array([[1, 0.9, 0.8, 0.1], [0.9, 1, 0.2, 0.7], [0.8, 0.2, 1, 0.3], [0.1, 0.7, 0.3, 1]])
    language = np.array([[1, 0.9, 0.1, 0.2], [0.9, 1, 0.3, 0.8], [0.1, 0.3, 1, 0.7], [0.2, 0.8, 0.7, 1]])
    # vision top 3: (0,1) (0,2) (1,3); language top 3: (0,1) (1,3) (2,3); both: (0,1) (1,3)
    assert select_ifa_pairs({"agentview": vision, "language": language}, ids, new_tasks=[3]) == [(1, 3)]
    assert select_ifa_pairs({"agentview": vision, "language": language}, ids, new_tasks=[1]) == [
        (0, 1),
        (3, 1),
    ]
    assert select_ifa_pairs({"agentview": vision, "language": language}, ids, new_tasks=[0, 1]) == [(3, 1)]
    with pytest.raises(InputError, match="not among"):
        select_ifa_pairs({"agentview": vision}, ids, new_tasks=[7])


def test_ifa_pairs_from_store(tmp_path):
    store, _ = crafted_store(str(tmp_path / "s.zarr"))
    pairs = ifa_pairs(store, old_tasks=[0, 1, 2], new_tasks=[3])
    sims = {m: similarity_matrix(store, m, [0, 1, 2, 3]) for m in ("agentview", "language")}
    assert pairs == select_ifa_pairs(sims, [0, 1, 2, 3], [3])
    assert all(new == 3 and old in (0, 1, 2) for old, new in pairs)
    with pytest.raises(InputError, match="token layout"):
        similarity_matrix(store, "sound")
