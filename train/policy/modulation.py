"""State encoder and FiLM conditioning on the language feature."""

from __future__ import annotations

import torch
from torch import nn


class StateEncoder(nn.Module):
    """2-layer MLP over the ``dims`` of standardised proprioception [input_dim] -> token [E].

    The per-dimension mean and std (buffers, saved with the weights) are set from the training data once,
    before pretraining (``set_normalisation``): joint angles span radians, finger positions centimetres.
    """

    def __init__(self, input_dim: int, hidden: int, embed_dim: int, dims: list[int] | None = None) -> None:
        super().__init__()
        self.input_dim = input_dim
        self.dims = list(range(input_dim)) if dims is None else list(dims)
        self.register_buffer("mean", torch.zeros(len(self.dims)))
        self.register_buffer("std", torch.ones(len(self.dims)))
        self.mlp = nn.Sequential(nn.Linear(len(self.dims), hidden), nn.GELU(), nn.Linear(hidden, embed_dim))

    @torch.no_grad()
    def set_normalisation(self, proprio: torch.Tensor, min_std: float = 1e-3) -> None:
        """Standardise with the statistics of ``proprio`` [N, input_dim]."""
        proprio = proprio.float().reshape(-1, self.input_dim)[:, self.dims]
        self.mean.copy_(proprio.mean(0))
        self.std.copy_(proprio.std(0).clamp(min=min_std))

    def forward(self, proprio: torch.Tensor) -> torch.Tensor:
        return self.mlp((proprio.float()[..., self.dims] - self.mean) / self.std)


class FiLM(nn.Module):
    """x -> (1 + gamma(l)) * x + beta(l), gamma and beta from 2-layer GELU MLPs of the language feature l.

    The last layers start at zero, so an untrained FiLM is the identity.
    """

    def __init__(self, language_dim: int, hidden: int, embed_dim: int) -> None:
        super().__init__()
        self.gamma = self._mlp(language_dim, hidden, embed_dim)
        self.beta = self._mlp(language_dim, hidden, embed_dim)

    @staticmethod
    def _mlp(language_dim: int, hidden: int, embed_dim: int) -> nn.Sequential:
        mlp = nn.Sequential(nn.Linear(language_dim, hidden), nn.GELU(), nn.Linear(hidden, embed_dim))
        nn.init.zeros_(mlp[-1].weight)
        nn.init.zeros_(mlp[-1].bias)
        return mlp

    def forward(self, x: torch.Tensor, language: torch.Tensor) -> torch.Tensor:
        return (1.0 + self.gamma(language)) * x + self.beta(language)
