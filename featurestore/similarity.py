"""Task-to-task similarity per token (modality) (paper Sec. 3.3), and the similarity table's rows.

Sim_e(T_i, T_j) = 1/(N_i N_j) sum_{t1, t2} cos(h_t1^(e)(T_i), h_t2^(e)(T_j)). Since the cosine is the dot
product of unit vectors, this equals u_i . u_j with u_i the mean of the unit vectors of task i: computed
exactly from per-task means, accumulated in float64 over blocks of steps so memory stays bounded.
A zero vector has no direction: it contributes 0 to every cosine (its unit vector is taken as 0).

IFA's pair selection over these matrices is IFA's (``train.lifelong.ifa_pairs``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from featurestore.errors import InputError
from featurestore.store import FeatureStore

DEFAULT_MODALITIES = ("agentview", "language")


def token_index(store: FeatureStore, modality: str) -> int:
    """Position of ``modality`` in the store's token layout (attribute ``token_layout``)."""
    layout = store.attrs.get("token_layout")
    if not layout:
        raise InputError(f"{store.url}: no token_layout attribute; similarity needs a latent store")
    if modality not in layout:
        raise InputError(f"modality {modality!r} is not in the store's token layout {layout}")
    return list(layout).index(modality)


def mean_directions(
    store: FeatureStore,
    token: int,
    steps_by_task: Mapping[int, np.ndarray],
    array: str = "latents",
    block: int = 8192,
) -> np.ndarray:
    """[T, E] float64: per task (in ``steps_by_task`` order) the mean unit vector of token ``token``."""
    spec = store.specs.get(array)
    if spec is None or len(spec.shape_tail) != 2:
        raise InputError(f"{store.url}: array {array!r} must exist with shape [N, M, E]")
    if not 0 <= token < spec.shape_tail[0]:
        raise InputError(f"token index {token} out of range for {array!r} with M={spec.shape_tail[0]}")
    means = np.zeros((len(steps_by_task), spec.shape_tail[1]), dtype=np.float64)
    for row, (task_id, steps) in enumerate(steps_by_task.items()):
        steps = np.asarray(steps, dtype=np.int64)
        if not len(steps):
            raise InputError(f"{store.url}: task {task_id} has no steps for similarity")
        total = np.zeros(spec.shape_tail[1], dtype=np.float64)
        for lo in range(0, len(steps), block):
            vectors = store.read(array, steps[lo : lo + block])[:, token].astype(np.float64)
            norms = np.linalg.norm(vectors, axis=1, keepdims=True)
            total += np.divide(vectors, norms, out=np.zeros_like(vectors), where=norms > 0).sum(axis=0)
        means[row] = total / len(steps)
    return means


def similarity_matrix(
    store: FeatureStore,
    modality: str,
    task_ids: Sequence[int] | None = None,
    steps_by_task: Mapping[int, np.ndarray] | None = None,
) -> np.ndarray:
    """[T, T] Sim_e over ``task_ids`` (default: every task), from ``steps_by_task`` or all committed steps."""
    if steps_by_task is None:
        ids = list(range(len(store.tasks))) if task_ids is None else list(task_ids)
        steps_by_task = {t: store.steps_of(task_ids=[t]) for t in ids}
    elif task_ids is not None:
        steps_by_task = {t: steps_by_task[t] for t in task_ids}
    means = mean_directions(store, token_index(store, modality), steps_by_task)
    return means @ means.T


def similarity_rows(
    prefix: Mapping[str, Any], store: FeatureStore, ids: Sequence[int], sims: Mapping[str, Any]
) -> list[dict[str, Any]]:
    """Long-form rows of ``sims`` (modality -> [T, T] over store task ``ids``), each starting with ``prefix``
    (the identity, stage and store columns): the ``similarity`` table's (``eval.tables``, docs/tables.md)."""
    names = [store.tasks[t].name for t in ids]
    return [
        {
            **prefix,
            "modality": modality,
            "task_a_id": a,
            "task_a": names[i],
            "task_b_id": b,
            "task_b": names[j],
            "similarity": float(sim[i][j]),
        }
        for modality, sim in sims.items()
        for i, a in enumerate(ids)
        for j, b in enumerate(ids)
    ]
