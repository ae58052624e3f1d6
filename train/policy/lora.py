"""Rank-r LoRA adapters (peft) on a frozen transformers tower, as both CLIP towers use them."""

from __future__ import annotations

from typing import Protocol

from torch import nn


class LoraSettings(Protocol):
    lora_rank: int
    lora_alpha: int
    lora_dropout: float
    lora_targets: tuple[str, ...]


def with_lora(model: nn.Module, settings: LoraSettings) -> nn.Module:
    """``model`` wrapped with trainable adapters on ``settings.lora_targets`` (its own weights stay frozen)."""
    from peft import LoraConfig, get_peft_model

    lora = LoraConfig(
        r=settings.lora_rank,
        lora_alpha=settings.lora_alpha,
        lora_dropout=settings.lora_dropout,
        target_modules=list(settings.lora_targets),
    )
    return get_peft_model(model, lora)
