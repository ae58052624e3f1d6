"""The policy: frozen front (backbone + head of the front) and trainable back (GPT-2 decoder + GMM head)."""

from __future__ import annotations

import torch
from torch import nn

from train.config import PolicyConfig
from train.policy.back import Back, BackOutput
from train.policy.front import LANGUAGE_TOKEN, NUM_TOKENS, STATE_TOKEN, TOKEN_LAYOUT, Front, proprio_from_obs
from train.policy.gmm import GMMParams

__all__ = [
    "LANGUAGE_TOKEN",
    "NUM_TOKENS",
    "STATE_TOKEN",
    "TOKEN_LAYOUT",
    "Back",
    "BackOutput",
    "Front",
    "GMMParams",
    "Policy",
    "proprio_from_obs",
]


class Policy(nn.Module):
    """``front`` maps a step to tokens [M, E]; ``back`` maps a window [L, M, E] to an action distribution."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        self.front = Front(config)
        self.back = Back(config)

    def trainable_parameters(self) -> list[nn.Parameter]:
        """Parameters with ``requires_grad`` (pretrained encoders are frozen; LoRA adapters are not)."""
        return [p for p in self.parameters() if p.requires_grad]

    def freeze_front(self) -> None:
        """Freeze the whole front (as in every lifelong stage)."""
        self.front.requires_grad_(False)

    def forward(self, H: torch.Tensor) -> BackOutput:
        return self.back(H)
