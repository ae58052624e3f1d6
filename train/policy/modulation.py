"""State encoder and FiLM conditioning on the language feature."""

from __future__ import annotations

import torch
from torch import nn


class StateEncoder(nn.Module):
    """2-layer MLP: proprioception [9] -> token [E]."""

    def __init__(self, input_dim: int, hidden: int, embed_dim: int) -> None:
        super().__init__()
        self.input_dim = input_dim
        self.mlp = nn.Sequential(nn.Linear(input_dim, hidden), nn.GELU(), nn.Linear(hidden, embed_dim))

    def forward(self, proprio: torch.Tensor) -> torch.Tensor:
        return self.mlp(proprio.float())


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
