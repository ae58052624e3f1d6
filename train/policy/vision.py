"""Vision backbones (frozen, cacheable output) and the trainable heads that turn a feature into a token."""

from __future__ import annotations

import logging
from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from featurestore.errors import InputError
from train.config import VisionConfig
from train.policy.efficientnet_lite import INPUT_MEAN, INPUT_STD, fold_batch_norm, load_pretrained_lite0
from train.policy.images import to_upright_float
from train.policy.lora import with_lora

log = logging.getLogger(__name__)

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def _drop_folded_copy(module: EfficientNetBackbone, _incompatible_keys: object) -> None:
    """After ``load_state_dict``: fold again from the loaded weights on the next call (a module-level function,
    so the backbone still pickles)."""
    module._folded.clear()


class EfficientNetBackbone(nn.Module):
    """Frozen ImageNet EfficientNet-Lite0 cut after MBConv block ``feature_block``: a spatial map [C, h, w].

    ``net`` holds the packaged weights (what the fingerprints hash); images run through an inference copy with
    the batch norms folded into the convolutions (``fold_batch_norm``), ``CPU_CHUNK`` images at a time on a
    CPU, in channels-last memory format. Each of the three is faster on this CPU and equal to the plain network
    up to float32 rounding (~1e-4; timed by `bench/bench_backbone.py`): a chunk's feature maps stay in cache,
    where a 32-image batch's 6x-expanded maps do not (15 vs 5 ms per image).
    """

    is_frozen = True
    CPU_CHUNK = 8

    def __init__(self, config: VisionConfig) -> None:
        super().__init__()
        self.config = config
        self.net = load_pretrained_lite0().to(memory_format=torch.channels_last)
        self.net.requires_grad_(False)
        self._folded: list[nn.Module] = []  # a list, so the copy is not a submodule: not in the state dict
        self.register_load_state_dict_post_hook(_drop_folded_copy)
        with torch.no_grad():
            probe = self.net.features(
                torch.zeros(1, 3, config.image_size, config.image_size), config.feature_block
            )
        self.feature_shape: tuple[int, ...] = tuple(probe.shape[1:])

    def train(self, mode: bool = True) -> EfficientNetBackbone:
        """Stays in eval mode: batch-norm statistics are part of the frozen backbone."""
        return super().train(False)

    def _apply(
        self, fn: Callable[[torch.Tensor], torch.Tensor], recurse: bool = True
    ) -> EfficientNetBackbone:
        self._folded.clear()  # moved or cast: fold again from ``net`` on the next call
        return super()._apply(fn, recurse)

    def _inference_net(self) -> nn.Module:
        if not self._folded:
            self._folded.append(fold_batch_norm(self.net).to(memory_format=torch.channels_last))
        return self._folded[0]

    @staticmethod
    def preprocess(images: torch.Tensor, config: VisionConfig) -> torch.Tensor:
        """uint8 [B, H, W, 3] as stored -> the network's input [B, 3, S, S] (upright, TF-Lite scaling)."""
        return (to_upright_float(images, config.orientation, config.image_size) - INPUT_MEAN) / INPUT_STD

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.preprocess(images, self.config).contiguous(memory_format=torch.channels_last)
        net = self._inference_net()
        chunk = self.CPU_CHUNK if x.device.type == "cpu" else max(1, len(x))
        with torch.no_grad():
            maps = [net.features(part, self.config.feature_block) for part in x.split(chunk)]
        return (torch.cat(maps) if len(maps) > 1 else maps[0]).contiguous()


class ClipBackbone(nn.Module):
    """CLIP vision tower (shared by both cameras) with optional rank-r LoRA on its attention projections.

    Output: the tower's pooled feature [hidden]. With LoRA the tower is trained in pretraining, so its features
    are only cacheable after that.
    """

    def __init__(self, config: VisionConfig) -> None:
        super().__init__()
        from transformers import CLIPVisionModel

        self.config = config
        tower = load_pretrained(CLIPVisionModel, config.clip_model, "vision.clip_model")
        tower.requires_grad_(False)
        self.image_size = int(tower.config.image_size)
        self.feature_shape = (int(tower.config.hidden_size),)
        self.is_frozen = config.lora_rank == 0
        if not self.is_frozen:
            tower = with_lora(tower, config)
        self.tower = tower
        self.register_buffer("mean", torch.tensor(CLIP_MEAN).view(1, 3, 1, 1) * 255.0, persistent=False)
        self.register_buffer("std", torch.tensor(CLIP_STD).view(1, 3, 1, 1) * 255.0, persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = to_upright_float(images, self.config.orientation, self.image_size, mode="bicubic")
        x = (x.clamp(0, 255) - self.mean) / self.std
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.is_frozen):
            return self.tower(pixel_values=x).pooler_output


def load_pretrained(cls: type, name: str | None, option: str) -> nn.Module:
    """``cls.from_pretrained`` from a local dir or a hub id already in the local cache (never downloads)."""
    if not name:
        raise InputError(f"{option} is not set")
    try:
        return cls.from_pretrained(name, local_files_only=True)
    except (OSError, ValueError) as err:
        raise InputError(f"{option}={name!r}: cannot load {cls.__name__} offline: {err}") from err


def build_backbone(config: VisionConfig) -> nn.Module:
    """The backbone named by ``config.backbone``."""
    if config.backbone == "efficientnet_lite0":
        return EfficientNetBackbone(config)
    return ClipBackbone(config)


class SpatialSoftmaxHead(nn.Module):
    """Learned pooling of a spatial map [C, h, w] to a token [E].

    K keypoints (1x1 conv -> softmax over positions with a learned temperature -> expected x, y) keep where
    things are; the mean-pooled map keeps what they are. Both go through a 2-layer GELU MLP to E.
    """

    def __init__(self, feature_shape: tuple[int, ...], keypoints: int, embed_dim: int) -> None:
        super().__init__()
        channels, height, width = feature_shape
        self.norm = nn.GroupNorm(1, channels)
        self.keypoint_conv = nn.Conv2d(channels, keypoints, 1)
        self.log_temperature = nn.Parameter(torch.zeros(()))
        ys = torch.linspace(-1.0, 1.0, height)
        xs = torch.linspace(-1.0, 1.0, width)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        self.register_buffer(
            "grid", torch.stack([grid_x.reshape(-1), grid_y.reshape(-1)], dim=1), persistent=False
        )
        self.mlp = nn.Sequential(
            nn.Linear(2 * keypoints + channels, embed_dim), nn.GELU(), nn.Linear(embed_dim, embed_dim)
        )

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        x = self.norm(feature.float())
        logits = self.keypoint_conv(x).flatten(2) / self.log_temperature.exp()
        attention = F.softmax(logits, dim=-1)  # [B, K, h*w]
        keypoints = (attention @ self.grid).flatten(1)  # [B, 2K]
        return self.mlp(torch.cat([keypoints, x.mean(dim=(2, 3))], dim=1))


class LinearHead(nn.Module):
    """Projection of a pooled feature [D] to a token [E]."""

    def __init__(self, feature_shape: tuple[int, ...], embed_dim: int) -> None:
        super().__init__()
        self.proj = nn.Linear(feature_shape[0], embed_dim)

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        return self.proj(feature.float())


def build_feature_head(feature_shape: tuple[int, ...], config: VisionConfig, embed_dim: int) -> nn.Module:
    """Spatial-softmax head for a spatial map, a linear projection for a pooled vector."""
    if len(feature_shape) == 3:
        return SpatialSoftmaxHead(feature_shape, config.keypoints, embed_dim)
    return LinearHead(feature_shape, embed_dim)
