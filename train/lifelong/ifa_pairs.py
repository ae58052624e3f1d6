"""IFA's task-pair selection (paper Sec. 3.3), over the similarity matrices of ``featurestore.similarity``.

Ranking (``top_pairs``): over the off-diagonal pairs {i, j} (i < j) of the tasks considered, by similarity,
highest first, ties broken by (i, j) ascending; a pair is in the top ``proportion`` of a modality when its rank
(0-based) is below ceil(proportion * n_pairs). IFA pairs are those in the top of EVERY given modality that
contain one new and one old task, returned as (old, new). A stage (``stage_pairs``) ranks its new tasks and the
replay buffer's, the old tasks' similarities from their buffered steps (the paper's choice).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from featurestore.errors import InputError
from featurestore.replay import ReplayBuffer
from featurestore.similarity import DEFAULT_MODALITIES, similarity_matrix
from featurestore.store import FeatureStore

log = logging.getLogger(__name__)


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


def buffer_similarities(
    store: FeatureStore, buffer: ReplayBuffer, new_tasks: Sequence[int], modalities: Sequence[str]
) -> tuple[list[int], dict[str, np.ndarray]]:
    """The tasks a stage ranks (the buffer's, then its new ones) and their similarity matrix per modality: an
    old task's from its buffered steps, a new task's from all its steps (the paper's choice). The trainer
    selects from them, and `pipeline report` recomputes them."""
    steps = buffer.steps_by_task() | {t: store.steps_of(task_ids=[t]) for t in new_tasks}
    ids = list(buffer.task_ids) + [t for t in new_tasks if t not in buffer.task_ids]
    return ids, {m: similarity_matrix(store, m, ids, steps) for m in modalities}


def stage_pairs(stage: Any) -> list[tuple[int, int]]:
    """A lifelong stage's IFA pairs as (new task id, old task id); old tasks are those in the replay buffer."""
    settings, names = stage.config.ifa, stage.task_names
    old_tasks = stage.buffer.task_ids
    if not old_tasks:
        log.info(
            "stage %d: no previously learned task in the buffer, so no IFA pair: training without IFA",
            stage.index + 1,
        )
        return []
    ids, sims = buffer_similarities(stage.store, stage.buffer, stage.new_tasks, settings.modalities)
    selected = select_ifa_pairs(sims, ids, stage.new_tasks, settings.pair_proportion)
    if not selected:
        log.info(
            "stage %d: no task pair is in the top %.0f%% of %s: training without IFA",
            stage.index + 1,
            100 * settings.pair_proportion,
            "+".join(settings.modalities),
        )
        return []
    log.info(
        "stage %d: IFA pairs %s", stage.index + 1, ", ".join(f"({names[o]}, {names[n]})" for o, n in selected)
    )
    return [(new, old) for old, new in selected]
