"""Image preprocessing shared by the backbones: uint8 [B, H, W, 3] as stored -> float [B, 3, S, S]."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from featurestore.errors import InputError


def to_upright_float(
    images: torch.Tensor, orientation: str, size: int, mode: str = "bilinear"
) -> torch.Tensor:
    """Check, orient and resize stored frames; returns float32 [B, 3, size, size] with pixel values 0..255."""
    if images.dtype != torch.uint8 or images.ndim != 4 or images.shape[-1] != 3:
        raise InputError(
            f"images must be uint8 [B, H, W, 3] as stored, got {tuple(images.shape)} {images.dtype}"
        )
    x = images.permute(0, 3, 1, 2).float()
    if orientation == "flip_vertical":
        x = x.flip(2)
    elif orientation == "rotate_180":
        x = x.flip(2, 3)
    if x.shape[-2:] != (size, size):
        x = F.interpolate(x, size=(size, size), mode=mode, align_corners=False, antialias=True)
    return x
