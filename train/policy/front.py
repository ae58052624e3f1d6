"""The front of the policy: observation + instruction -> the M=4 tokens of one step, H_t [M, E].

Two parts: the backbone (pretrained image network and language encoder; cacheable outputs) and the head of
the front (feature pooling/projections, state MLP, FiLM), trained in pretraining and frozen after. The
pretrained weights stay frozen; LoRA adapters on the CLIP towers (``vision.lora_rank``, ``language.lora_rank``)
train in pretraining and are frozen with the rest of the front after it.
"""

from __future__ import annotations

import hashlib
import json

import torch
from torch import nn

from featurestore.errors import InputError
from featurestore.persist import to_dict
from train.config import JOINTS_AND_GRIPPER, PROPRIO_PARTS, PolicyConfig
from train.policy.language import build_language_encoder
from train.policy.modulation import FiLM, StateEncoder
from train.policy.vision import build_backbone, build_feature_head

TOKEN_LAYOUT = ("agentview", "eye_in_hand", "state", "language")
LANGUAGE_TOKEN = TOKEN_LAYOUT.index("language")
STATE_TOKEN = TOKEN_LAYOUT.index("state")
NUM_TOKENS = len(TOKEN_LAYOUT)
# State-dict prefixes of the pretrained encoders: rebuilt from their packages, not saved in checkpoints
# (LoRA weights inside them are saved).
PRETRAINED_PREFIXES = ("backbone.net.", "backbone.tower.", "language.model.")
# LanguageConfig fields that only matter with text LoRA: left out of the fingerprints when it is off, since they
# change nothing in such a front (the `cpu` preset's): fronts that differ only in them are the same front.
TEXT_LORA_FIELDS = ("lora_rank", "lora_alpha", "lora_dropout", "lora_targets")


class Front(nn.Module):
    """Backbone (frozen, or LoRA-adapted) + trainable head of the front. See the module docstring."""

    def __init__(self, config: PolicyConfig) -> None:
        super().__init__()
        self.config = config
        e = config.embed_dim
        self.backbone = build_backbone(config.vision)
        self.language = build_language_encoder(config.language, config.vision.clip_model)
        self.backbone_feature_shape: tuple[int, ...] = tuple(self.backbone.feature_shape)
        self.language_dim: int = self.language.dim
        self.agentview_head = build_feature_head(self.backbone_feature_shape, config.vision, e)
        self.eye_in_hand_head = build_feature_head(self.backbone_feature_shape, config.vision, e)
        self.state_encoder = StateEncoder(config.state.input_dim, config.state.hidden, e, config.state.dims())
        self.language_proj = nn.Linear(self.language_dim, e)
        self.film_agentview = FiLM(self.language_dim, config.film.hidden, e)
        self.film_eye_in_hand = FiLM(self.language_dim, config.film.hidden, e)
        self.film_state = FiLM(self.language_dim, config.film.hidden, e)
        self._pretrained_digest = self._digest(self.pretrained_state())

    # --- the backbone (frozen, cacheable) ---------------------------------------------------------------

    def backbone_features(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 [B, H, W, 3] as stored -> [B, *backbone_feature_shape] (orientation, resize, normalisation inside)."""
        return self.backbone(images)

    def language_features(self, instructions: list[str]) -> torch.Tensor:
        """Instructions -> encoder output [T, D_lang] (with text LoRA: differentiable in the adapters)."""
        if isinstance(instructions, str) or not all(isinstance(s, str) for s in instructions):
            raise InputError("language_features expects a list of instruction strings")
        return self.language(list(instructions))

    @property
    def language_trains(self) -> bool:
        """True while the language encoder has adapters that train (text LoRA before ``freeze_front``): its
        features must then be recomputed with grad wherever they are used, not cached."""
        return not self.language.is_frozen and any(p.requires_grad for p in self.language.parameters())

    # --- the head of the front ---------------------------------------------------------------------------

    def tokens(
        self,
        agentview_feat: torch.Tensor,
        eye_in_hand_feat: torch.Tensor,
        proprio: torch.Tensor,
        language_feat: torch.Tensor,
    ) -> torch.Tensor:
        """Backbone features [B, *shape] x2, proprio [B, PROPRIO_WIDTH], language [B, D_lang] -> tokens [B, M, E]."""
        language_feat = language_feat.float()
        agentview = self.film_agentview(self.agentview_head(agentview_feat), language_feat)
        eye_in_hand = self.film_eye_in_hand(self.eye_in_hand_head(eye_in_hand_feat), language_feat)
        state = self.state_token(proprio, language_feat)
        language = self.language_proj(language_feat)
        return torch.stack([agentview, eye_in_hand, state, language], dim=1)

    def state_token(self, proprio: torch.Tensor, language_feat: torch.Tensor) -> torch.Tensor:
        """Proprio [B, PROPRIO_WIDTH], language [B, D_lang] -> the state token [B, E] (``tokens``' third)."""
        return self.film_state(self.state_encoder(proprio), language_feat.float())

    def encode_step(self, obs: dict[str, torch.Tensor], language_feat: torch.Tensor) -> torch.Tensor:
        """Batched observation dict with dataset keys + language [B, D_lang] -> tokens [B, M, E]."""
        missing = [k for k in ("agentview_rgb", "eye_in_hand_rgb", *PROPRIO_PARTS) if k not in obs]
        if missing:
            raise InputError(f"observation is missing key(s) {missing}")
        agentview, eye_in_hand = obs["agentview_rgb"], obs["eye_in_hand_rgb"]
        if agentview.shape == eye_in_hand.shape:  # one backbone call for both cameras: half the per-call cost
            agentview_feat, eye_in_hand_feat = self.backbone_features(
                torch.cat([agentview, eye_in_hand])
            ).chunk(2)
        else:
            agentview_feat, eye_in_hand_feat = (
                self.backbone_features(agentview),
                self.backbone_features(eye_in_hand),
            )
        return self.tokens(agentview_feat, eye_in_hand_feat, proprio_from_obs(obs), language_feat)

    # --- identity ------------------------------------------------------------------------------------------

    def pretrained_state(self) -> dict[str, torch.Tensor]:
        """Weights of the pretrained encoders as loaded from their packages (LoRA weights excluded)."""
        return {k: v for k, v in self.state_dict().items() if is_pretrained_key(k)}

    @property
    def pretrained_digest(self) -> str:
        """Hash of the pretrained encoder weights as loaded at construction."""
        return self._pretrained_digest

    def backbone_fingerprint(self) -> str:
        """Hash of what a backbone store depends on: vision/language config and the pretrained weights.

        Equal for fronts whose cached backbone features and language features are interchangeable, whatever
        their (trainable) head; LoRA adapters (vision and text towers) count, since they change the outputs.
        """
        vision = to_dict(self.config.vision)
        vision.pop("keypoints")  # a head setting: does not change the backbone's output
        config = {"vision": vision, "language": language_identity(self.config)}
        lora = {k: v for k, v in self.state_dict().items() if "lora_" in k}
        digest = hashlib.sha256(json.dumps(config, sort_keys=True).encode())
        digest.update(self._pretrained_digest.encode())
        digest.update(self._digest(lora).encode())
        return digest.hexdigest()

    def fingerprint(self) -> str:
        """Hash of the front config and all front weights: equal fronts give equal fingerprints."""
        state = to_dict(self.config.state)
        # The default inputs are hashed by their absence: the fingerprints' form, which every checkpoint, store
        # and run records (changing it would re-identify every front).
        if tuple(state["inputs"]) == JOINTS_AND_GRIPPER:
            del state["inputs"]
        config = {
            "embed_dim": self.config.embed_dim,
            **{k: to_dict(getattr(self.config, k)) for k in ("vision", "film")},
            "state": state,
            "language": language_identity(self.config),
        }
        trained = {k: v for k, v in self.state_dict().items() if not is_pretrained_key(k)}
        digest = hashlib.sha256(json.dumps(config, sort_keys=True).encode())
        digest.update(self._pretrained_digest.encode())
        digest.update(self._digest(trained).encode())
        return digest.hexdigest()

    @staticmethod
    def _digest(state: dict[str, torch.Tensor]) -> str:
        digest = hashlib.sha256()
        for key in sorted(state):
            tensor = state[key].detach().cpu().contiguous().reshape(-1)
            digest.update(f"{key}:{tensor.dtype}:{tuple(tensor.shape)}".encode())
            digest.update(tensor.view(torch.uint8).numpy().tobytes() if tensor.numel() else b"")
        return digest.hexdigest()


def language_identity(config: PolicyConfig) -> dict:
    """The language config as the fingerprints hash it: without the text-LoRA fields while LoRA is off."""
    language = to_dict(config.language)
    if config.language.lora_rank == 0:
        for name in TEXT_LORA_FIELDS:
            language.pop(name)
    return language


def is_pretrained_key(key: str) -> bool:
    """True for a front state-dict key of a pretrained encoder weight (LoRA adapters are not)."""
    return key.startswith(PRETRAINED_PREFIXES) and "lora_" not in key


def proprio_from_obs(obs: dict[str, torch.Tensor]) -> torch.Tensor:
    """The ``PROPRIO_PARTS`` of an observation, concatenated in order -> [B, PROPRIO_WIDTH] float32."""
    return torch.cat([torch.as_tensor(obs[k]).float() for k in PROPRIO_PARTS], dim=-1)
