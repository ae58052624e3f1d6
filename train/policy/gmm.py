"""Gaussian-mixture action head: g [B, E] -> K modes with tanh means, softplus std + floor, mixture logits."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from featurestore.errors import InputError
from train.config import ACT_MODES, SAMPLED_ACT_MODES, HeadConfig


@dataclass
class GMMParams:
    """Mixture of K diagonal Gaussians over A-D actions."""

    means: torch.Tensor  # [B, K, A]
    stds: torch.Tensor  # [B, K, A]
    logits: torch.Tensor  # [B, K]

    def log_prob(self, actions: torch.Tensor) -> torch.Tensor:
        """log p(actions) [B] (log-sum-exp over modes of diagonal Gaussian densities)."""
        z = (actions.unsqueeze(1) - self.means) / self.stds
        component = -0.5 * z.pow(2) - self.stds.log() - 0.5 * math.log(2 * math.pi)
        return torch.logsumexp(component.sum(-1) + F.log_softmax(self.logits, dim=-1), dim=-1)

    def distribution(self) -> torch.distributions.MixtureSameFamily:
        """The same mixture as a ``torch.distributions`` object."""
        d = torch.distributions
        components = d.Independent(d.Normal(self.means, self.stds), 1)
        return d.MixtureSameFamily(d.Categorical(logits=self.logits), components)

    def mode_mean(self) -> torch.Tensor:
        """Mean of the most likely mode [B, A]."""
        return self._mean_of(self.logits.argmax(dim=-1))

    def _mean_of(self, mode: torch.Tensor) -> torch.Tensor:
        """Mean of mode ``mode[b]`` of each row b [B, A]."""
        return self.means[torch.arange(len(mode), device=mode.device), mode]

    def gripper_vote(self) -> torch.Tensor:
        """Mean of the most likely mode [B, A] among those on the gripper side (closing: mean of the last action
        > 0) whose modes together weigh more. The gripper command is binary (the env reads its sign), so it is
        the mixture's marginal that should decide it: with the closing weight split over several modes, the
        single most likely mode can be an opening one although closing is likelier."""
        weights = F.softmax(self.logits, dim=-1)
        closing = self.means[..., -1] > 0  # [B, K]
        close = (weights * closing).sum(-1) > 0.5  # [B]
        on_side = closing == close.unsqueeze(1)
        return self._mean_of(
            torch.where(on_side, self.logits, torch.finfo(self.logits.dtype).min).argmax(dim=-1)
        )

    def action(self, mode: str, generator: torch.Generator | None = None) -> torch.Tensor:
        """Action per row [B, A] by ``mode`` (``train.config.ACT_MODES``): the most likely mode's mean
        (``mean``), a draw from the mixture (``sample``), the mean of a mode drawn by the weights
        (``mode_sample``), or the most likely mode's mean on the gripper side the mixture favours
        (``gripper_vote``)."""
        if mode == "mean":
            return self.mode_mean()
        if mode == "gripper_vote":
            return self.gripper_vote()
        if mode in SAMPLED_ACT_MODES:
            return self.sample(generator, noise=mode == "sample")
        raise InputError(f"act mode must be one of {ACT_MODES}, got {mode!r}")

    def sample(self, generator: torch.Generator | None = None, noise: bool = True) -> torch.Tensor:
        """One draw per row [B, A]; ``noise=False``: the drawn mode's mean (robomimic's low-noise evaluation
        of GMM policies, which LIBERO's use)."""
        mode = torch.multinomial(F.softmax(self.logits, dim=-1), 1, generator=generator).squeeze(1)
        rows = torch.arange(len(mode), device=mode.device)
        if not noise:
            return self.means[rows, mode]
        draw = torch.randn(self.means[rows, mode].shape, generator=generator, device=self.means.device)
        return self.means[rows, mode] + self.stds[rows, mode] * draw


class GMMHead(nn.Module):
    """MLP trunk (ReLU) then three linear outputs: means, scales, logits."""

    def __init__(self, embed_dim: int, config: HeadConfig) -> None:
        super().__init__()
        self.modes, self.action_dim, self.min_std = config.modes, config.action_dim, config.min_std
        layers: list[nn.Module] = []
        width = embed_dim
        for hidden in config.hidden:
            layers += [nn.Linear(width, hidden), nn.ReLU()]
            width = hidden
        self.trunk = nn.Sequential(*layers)
        self.mean = nn.Linear(width, config.modes * config.action_dim)
        self.scale = nn.Linear(width, config.modes * config.action_dim)
        self.logits = nn.Linear(width, config.modes)

    def forward(self, g: torch.Tensor) -> GMMParams:
        x = self.trunk(g)
        shape = (g.shape[0], self.modes, self.action_dim)
        means = torch.tanh(self.mean(x)).view(shape)
        stds = F.softplus(self.scale(x)).view(shape) + self.min_std
        return GMMParams(means=means, stds=stds, logits=self.logits(x))
