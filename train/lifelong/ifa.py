"""Incremental Feature Adjustment (paper Sec. 3.2, supplementary "Extended details for MLR and IFA").

For a new task k and a selected old task j, on the current task's global latents g:
    L = max(0, d(g, ref_k) - d(g, ref_j) + delta),   delta = alpha * d(ref_k, ref_j),
averaged over the selected pairs (and over the samples of task k in the batch). With the angular distance
d(a, b) = arccos(cos(a, b)), the spherical triangle inequality bounds d(g, ref_k) - d(g, ref_j) by
d(ref_k, ref_j), so any alpha < 1 leaves the margin satisfiable.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F

from featurestore.errors import require
from train.lifelong.ifa_pairs import stage_pairs

log = logging.getLogger(__name__)

Distance = Literal["angle", "cosine"]
# Paper, supplementary "Influence of the Angular Scaling Parameter": best alpha per suite.
DEFAULT_ALPHA = {"libero_object": 0.3, "libero_goal": 0.7, "libero_50": 0.1}


@dataclass(frozen=True)
class IFAConfig:
    """Incremental Feature Adjustment settings (paper defaults)."""

    alpha: float | None = None  # IFA margin scale (default: per suite, DEFAULT_ALPHA: 0.3 / 0.7 / 0.1)
    lam: float = 0.1  # IFA loss weight (default: 0.1)
    distance: Distance = "angle"  # IFA distance between features
    reference: Literal["language", "mean-global"] = "language"  # IFA reference feature
    pair_proportion: float = 0.5  # top proportion of pairs in every modality (default: 0.5)
    modalities: tuple[str, ...] = ("agentview", "language")  # similarity modalities (agentview,language)

    def __post_init__(self) -> None:
        """The range checks, naming the `pipeline lifelong` option that sets each field."""
        require(self.alpha is None or self.alpha >= 0, "--alpha", ">= 0", self.alpha)
        require(self.lam >= 0, "--lam", ">= 0", self.lam)
        require(self.distance in ("angle", "cosine"), "--distance", "angle or cosine", self.distance)
        require(
            self.reference in ("language", "mean-global"),
            "--reference",
            "language or mean-global",
            self.reference,
        )
        require(0.0 < self.pair_proportion <= 1.0, "--pair-proportion", "in (0, 1]", self.pair_proportion)
        require(
            len(self.modalities) > 0 and all(self.modalities),
            "--modalities",
            "a comma list of token names",
            self.modalities,
        )

    def resolved_alpha(self, suite: str) -> float:
        return self.alpha if self.alpha is not None else DEFAULT_ALPHA.get(suite, 0.3)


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


class IFATerm:
    """One stage's IFA term: its (new, old) task pairs, chosen from the store's similarity matrices among the
    buffer's tasks, their references, and the hinge on a batch (``extra_loss`` of ``mlr_ifa``)."""

    def __init__(self, pairs: list[tuple[int, int]], references: torch.Tensor, config: Any) -> None:
        self.pairs = pairs  # (new task id, old task id)
        self.references = references
        self.alpha = config.ifa.resolved_alpha(config.suite)
        self.distance: Distance = config.ifa.distance
        self.weight = config.ifa.lam
        self.mean_global = config.ifa.reference == "mean-global"
        self.running: dict[int, list[Any]] = {}

    @classmethod
    def for_stage(cls, stage: Any) -> IFATerm:
        pairs = stage_pairs(stage)
        return cls(pairs, stage_references(stage) if pairs else torch.zeros(0, 0), stage.config)

    def start_epoch(self) -> None:
        """Mean-global references of the new tasks restart from nothing each epoch."""
        self.running = {
            t: [torch.zeros(self.references.shape[1]), 0] for t in sorted({n for n, _ in self.pairs})
        }

    def loss(self, g: torch.Tensor, tasks: torch.Tensor) -> torch.Tensor | None:
        if not self.pairs:
            return None
        refs = (
            _running_references(self.references, self.running, g, tasks)
            if self.mean_global
            else self.references
        )
        return ifa_loss(g, tasks, refs, self.pairs, alpha=self.alpha, distance=self.distance)


def stage_references(stage: Any) -> torch.Tensor:
    """[T, E] IFA references per store task id.

    ``language``: the task's language token h^(l) exactly as the decoder sees it (read from one stored step;
    it is the same on every step of a task). ``mean-global``: old tasks use the centroid of their replayed
    global latents under the stage's starting weights; new tasks' references are updated during training.
    """
    store, back, window = stage.store, stage.policy.back, stage.policy.config.window
    refs = language_references(store)
    if stage.config.ifa.reference == "language":
        return refs
    back.eval()
    with torch.no_grad():
        for task, steps in stage.buffer.steps_by_task().items():
            g = []
            for lo in range(0, len(steps), 256):
                H = store.read_windows("latents", steps[lo : lo + 256], window)
                g.append(back(torch.from_numpy(H.astype(np.float32))).g)
            refs[task] = torch.cat(g).mean(0)
    return refs


def _running_references(
    references: torch.Tensor, running: dict[int, list[Any]], g: torch.Tensor, tasks: torch.Tensor
) -> torch.Tensor:
    """Mean-global variant: a new task's reference is the mean of its g since the start of the epoch."""
    refs = references.clone()
    for task, acc in running.items():
        mask = tasks == task
        if bool(mask.any()):
            acc[0] = acc[0] + g[mask].detach().sum(0)
            acc[1] += int(mask.sum())
        if acc[1]:
            refs[task] = acc[0] / acc[1]
    return refs
