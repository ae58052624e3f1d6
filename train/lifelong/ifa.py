"""Incremental Feature Adjustment (paper Sec. 3.2, supplementary "Extended details for MLR and IFA").

For a new task k and a selected old task j, on the current task's global latents g:
    L = max(0, d(g, ref_k) - d(g, ref_j) + delta),   delta = alpha * d(ref_k, ref_j),
averaged over the selected pairs (and over the samples of task k in the batch). With the angular distance
d(a, b) = arccos(cos(a, b)), the spherical triangle inequality bounds d(g, ref_k) - d(g, ref_j) by
d(ref_k, ref_j), so any alpha < 1 leaves the margin satisfiable.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F

Distance = Literal["angle", "cosine"]

# arccos has an infinite derivative at +-1; clamping keeps gradients finite for (anti-)parallel vectors.
_COS_EPS = 1e-6


def pairwise_distance(a: torch.Tensor, b: torch.Tensor, kind: Distance = "angle") -> torch.Tensor:
    """Row-wise distance between ``a`` [..., E] and ``b`` [..., E]: angle (radians) or cosine distance."""
    cos = F.cosine_similarity(a, b, dim=-1)
    if kind == "angle":
        return torch.arccos(cos.clamp(-1.0 + _COS_EPS, 1.0 - _COS_EPS))
    if kind == "cosine":
        return 1.0 - cos
    raise ValueError(f"unknown distance {kind!r}; expected 'angle' or 'cosine'")


def ifa_loss(
    g: torch.Tensor,
    task_ids: torch.Tensor,
    references: torch.Tensor,
    pairs: Sequence[tuple[int, int]],
    alpha: float,
    distance: Distance = "angle",
) -> torch.Tensor | None:
    """IFA hinge loss over ``pairs`` of (new task k, old task j) row indices into ``references``.

    ``g`` [B, E] are global latents, ``task_ids`` [B] the task row of each sample (samples of other tasks are
    ignored). Each pair contributes the mean hinge over the batch's samples of its new task; the loss is the mean
    over pairs that have samples in the batch. Returns None when no pair applies to this batch.
    """
    terms = []
    for new_task, old_task in pairs:
        mask = task_ids == new_task
        if not bool(mask.any()):
            continue
        g_k = g[mask]
        ref_k = references[new_task].expand_as(g_k)
        ref_j = references[old_task].expand_as(g_k)
        delta = alpha * pairwise_distance(references[new_task], references[old_task], distance)
        hinge = pairwise_distance(g_k, ref_k, distance) - pairwise_distance(g_k, ref_j, distance) + delta
        terms.append(hinge.clamp_min(0.0).mean())
    if not terms:
        return None
    return torch.stack(terms).mean()


def language_references(store: Any) -> torch.Tensor:
    """[T, E] the language token h^(l) of every store task exactly as the decoder sees it (read from one stored
    step: it is the same on every step of a task); zeros for a task with no step."""
    from train.policy import TOKEN_LAYOUT

    token = TOKEN_LAYOUT.index("language")
    refs = torch.zeros(len(store.tasks), store.specs["latents"].shape_tail[-1])
    for task in range(len(store.tasks)):
        steps = store.steps_of(task_ids=[task])
        if len(steps):
            refs[task] = torch.from_numpy(store.read("latents", steps[:1])[0, token].astype(np.float32))
    return refs
