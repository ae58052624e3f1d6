"""``m2distill``: M2Distill (Roy et al. 2025), adapted to the frozen front: latent replay plus distillation of the
previous stage's back on the replayed windows.

M2Distill trains on the new task and an ER buffer with two distillation terms towards the previous step's
policy: L2 between the old and new models' latents of every modality (image encoders, language, proprio), and
the KL divergence of the old GMM policy from the new one, estimated by Monte Carlo. Behind a frozen front the
modality encoders cannot drift (the new and old tokens H are the same), so the latent term moves to the first
place they can: the decoder's per-step latents (its output at each step's language token, which attends to every
modality of the window). On each batch's replayed windows:

    latent_weight * mean (z_new - z_old)^2 + policy_weight * mean_{a ~ pi_old} [log pi_old(a) - log pi_new(a)]

(the terms ``distill_latent`` and ``distill_policy``, recorded apart, each with its weight) with pi at the
window's last step and ``samples`` draws per window from a generator seeded by (run seed, stage).
The teacher is the back as the stage starts (the previous stage's weights, restored from its checkpoint on
resume), so no state is saved. Settings: ``M2DistillConfig``, the subtree ``lifelong.m2distill``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from featurestore.errors import require
from train.lifelong.algorithms.base import Batch, Stage, StagePlan
from train.lifelong.algorithms.mlr import LatentReplay
from train.lifelong.algorithms.registry import register
from train.policy import Back
from train.policy.gmm import GMMParams

#: The sampling generator of stage k of seed s starts at s * SAMPLE_SEED_STRIDE + k.
SAMPLE_SEED_STRIDE = 1_000


@dataclass(frozen=True)
class M2DistillConfig:
    """M2Distill's distillation on the replayed windows (``train.lifelong.algorithms.m2distill``): the weights of
    the latent L2 and of the Monte Carlo KL of the GMM policies, and the draws per window. Untuned defaults."""

    latent_weight: float = 1.0  # --algo m2distill: weight of the latent L2 to the last stage's (default: 1)
    policy_weight: float = 1.0  # --algo m2distill: weight of the KL to the previous stage's GMM (default: 1)
    samples: int = 8  # --algo m2distill: Monte Carlo draws per window of that KL (default: 8)

    def __post_init__(self) -> None:
        """The range checks, naming the key that sets each field."""
        require(self.latent_weight >= 0, "lifelong.m2distill.latent_weight", ">= 0", self.latent_weight)
        require(self.policy_weight >= 0, "lifelong.m2distill.policy_weight", ">= 0", self.policy_weight)
        require(self.samples >= 1, "lifelong.m2distill.samples", ">= 1", self.samples)


@register
class M2Distill(LatentReplay):
    name = "m2distill"
    table_position = 60
    loss_terms = {
        "distill_latent": "M2Distill latent distillation",
        "distill_policy": "M2Distill policy KL",
    }
    config_type = M2DistillConfig

    def start_stage(self, stage: Stage) -> StagePlan:
        self.teacher: Back = copy.deepcopy(stage.policy.back).eval().requires_grad_(False)
        self.settings = stage.config.m2distill
        self.generator = torch.Generator().manual_seed(stage.config.seed * SAMPLE_SEED_STRIDE + stage.index)
        return super().start_stage(stage)

    def extra_loss(self, batch: Batch) -> dict[str, tuple[torch.Tensor, float]]:
        replay = batch.is_replay
        if not bool(replay.any()):
            return {}
        with torch.no_grad():
            old_latents = self.teacher.step_latents(batch.windows[replay])
        latent = F.mse_loss(batch.step_latents[replay], old_latents)
        # the student's heads at the replayed windows' last step, and the teacher's at the same windows
        rows = replay[batch.heads.window] & (batch.heads.step == batch.windows.shape[1] - 1)
        position = (torch.cumsum(replay.long(), 0) - 1)[batch.heads.window[rows]]
        with torch.no_grad():
            old = _rows(self.teacher.head(old_latents[:, -1]), position)
        policy = monte_carlo_kl(old, _rows(batch.heads.gmm, rows), self.settings.samples, self.generator)
        s = self.settings
        return {"distill_latent": (latent, s.latent_weight), "distill_policy": (policy, s.policy_weight)}


def monte_carlo_kl(old: GMMParams, new: GMMParams, samples: int, generator: torch.Generator) -> torch.Tensor:
    """KL(old || new) of two GMMs row by row, averaged: ``samples`` draws per row from ``old`` (no grad)."""
    old_k, new_k = _repeated(old, samples), _repeated(new, samples)
    with torch.no_grad():
        actions = old_k.sample(generator)
        log_old = old_k.log_prob(actions)
    return (log_old - new_k.log_prob(actions)).mean()


def _rows(gmm: GMMParams, rows: torch.Tensor) -> GMMParams:
    return GMMParams(gmm.means[rows], gmm.stds[rows], gmm.logits[rows])


def _repeated(gmm: GMMParams, times: int) -> GMMParams:
    return GMMParams(gmm.means.repeat(times, 1, 1), gmm.stds.repeat(times, 1, 1), gmm.logits.repeat(times, 1))
