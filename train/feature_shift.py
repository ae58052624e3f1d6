"""Random translation of cached spatial backbone maps: the feature-space twin of LIBERO's image-shift
augmentation, for fronts trained from a backbone cache where the frames themselves are gone."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def translate(features: torch.Tensor, max_shift_px: float, image_size: int) -> torch.Tensor:
    """``features`` [N, C, h, w] each moved by its own uniform random (dx, dy) of at most ``max_shift_px``
    pixels of the ``image_size`` frame the map was computed from, by bilinear resampling with the border
    repeated (as LIBERO pads before its random crop). A pooled feature [N, D] has no positions and is
    returned as it is."""
    if max_shift_px <= 0 or features.dim() != 4:
        return features
    n = features.shape[0]
    # affine_grid's coordinates span [-1, 1] over the map, which covers the frame: a pixel is 2 / image_size
    shift = (torch.rand(n, 2) * 2 - 1) * (2 * max_shift_px / image_size)
    theta = torch.eye(2, 3).repeat(n, 1, 1)  # the identity, then each sample's translation
    theta[:, :, 2] = shift
    grid = F.affine_grid(theta, list(features.shape), align_corners=False)
    return F.grid_sample(features.float(), grid, mode="bilinear", padding_mode="border", align_corners=False)
