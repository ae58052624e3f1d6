"""Task-to-task similarity per token (modality) and the IFA task-pair selection (paper Sec. 3.3).

Sim_e(T_i, T_j) = 1/(N_i N_j) sum_{t1, t2} cos(h_t1^(e)(T_i), h_t2^(e)(T_j)). Since the cosine is the dot
product of unit vectors, this equals u_i . u_j with u_i the mean of the unit vectors of task i: computed
exactly from per-task means, accumulated in float64 over blocks of steps so memory stays bounded.
A zero vector has no direction: it contributes 0 to every cosine (its unit vector is taken as 0).

Pair selection: over the off-diagonal pairs {i, j} (i < j) of the tasks considered, rank by similarity,
highest first, ties broken by (i, j) ascending; a pair is in the top ``proportion`` of a modality when its rank
(0-based) is below ceil(proportion * n_pairs). IFA pairs are those in the top of EVERY given modality that
contain one new and one old task, returned as (old, new).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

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


def top_pairs(similarity: np.ndarray, proportion: float) -> set[tuple[int, int]]:
    """Row/column positions (i < j) of the pairs in the top ``proportion`` (ranking in the module docstring)."""
    if not 0.0 < proportion <= 1.0:
        raise InputError(f"pair proportion must be in (0, 1], got {proportion}")
    similarity = np.asarray(similarity)
    if similarity.ndim != 2 or similarity.shape[0] != similarity.shape[1]:
        raise InputError(f"similarity must be a square matrix, got shape {similarity.shape}")
    rows, cols = np.triu_indices(similarity.shape[0], k=1)
    if not len(rows):
        return set()
    order = np.lexsort((cols, rows, -similarity[rows, cols]))
    keep = math.ceil(proportion * len(rows))
    return {(int(rows[k]), int(cols[k])) for k in order[:keep]}


def select_ifa_pairs(
    similarities: Mapping[str, np.ndarray],
    task_ids: Sequence[int],
    new_tasks: Sequence[int],
    proportion: float = 0.5,
) -> list[tuple[int, int]]:
    """IFA pairs (old task id, new task id), sorted, from matrices indexed like ``task_ids``."""
    if not similarities:
        raise InputError("pair selection needs at least one similarity matrix")
    task_ids = list(task_ids)
    if unknown := set(new_tasks) - set(task_ids):
        raise InputError(f"new task(s) {sorted(unknown)} are not among the tasks {task_ids}")
    for name, sim in similarities.items():
        if np.shape(sim) != (len(task_ids), len(task_ids)):
            raise InputError(f"similarity {name!r} has shape {np.shape(sim)}, expected {len(task_ids)} tasks")
    common = set.intersection(*(top_pairs(sim, proportion) for sim in similarities.values()))
    new = set(new_tasks)
    pairs = []
    for i, j in common:
        a, b = task_ids[i], task_ids[j]
        if (a in new) != (b in new):
            pairs.append((b, a) if a in new else (a, b))
    return sorted(pairs)


def ifa_pairs(
    store: FeatureStore,
    old_tasks: Sequence[int],
    new_tasks: Sequence[int],
    modalities: Sequence[str] = DEFAULT_MODALITIES,
    proportion: float = 0.5,
    steps_by_task: Mapping[int, np.ndarray] | None = None,
) -> list[tuple[int, int]]:
    """Similarity matrices over old + new tasks from the store, then ``select_ifa_pairs``.

    ``steps_by_task`` may give the steps to use per task (the paper: the replay buffer's steps for old tasks,
    the current data for new ones); by default every committed step of each task.
    """
    task_ids = list(old_tasks) + [t for t in new_tasks if t not in old_tasks]
    sims = {m: similarity_matrix(store, m, task_ids, steps_by_task) for m in modalities}
    return select_ifa_pairs(sims, task_ids, new_tasks, proportion)
