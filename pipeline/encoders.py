"""The encoders of `pipeline encode`: how one demonstration episode becomes a store's per-step arrays, one
``StepEncoder`` class per ``--kind`` (``ENCODERS``), built from a picklable ``EncoderSpec`` so that each dask
worker rebuilds it. The job that runs them over a store is ``pipeline.encode``.

Kinds: ``latents`` (tokens of a pretrained front: ``latents`` [N, M, E] float16, ``proprio``, ``actions`` [N, 7]
float32; the proprio lets the lifelong stages hold the fingers (``train.gripper_hold``); task language = the
language token, the IFA reference), ``backbone`` (pretraining cache: ``backbone/agentview``,
``backbone/eye_in_hand`` float16, ``proprio`` [N, PROPRIO_WIDTH] float32 (the parts of
``train.config.PROPRIO_PARTS``), ``actions``; task language = the frozen language encoder's output) and
``frames`` (raw frames, no network: a LoRA backbone's input store).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from featurestore.errors import InputError, require
from featurestore.persist import file_sha256, to_dict
from featurestore.schema import ArraySpec
from pipeline.cached_backbone import FEATURE_ARRAYS
from pipeline.source_tasks import SourceTask, refuse_missing_parts
from train.config import ACTION_DIM, PROPRIO_PARTS, PROPRIO_WIDTH

KINDS = ("latents", "backbone", "frames")
IMAGE_KEYS = ("agentview_rgb", "eye_in_hand_rgb")


@dataclass(frozen=True)
class EncoderSpec:
    """Everything a worker needs to rebuild the encoder (picklable, hashable: the worker-side cache key)."""

    kind: str  # latents (default), backbone or frames
    checkpoint: str | None = None  # pretrained policy checkpoint (required for --kind latents)
    preset: str | None = None  # policy preset for --kind backbone without a checkpoint (e.g. cpu)
    batch: int = 32  # frames per encoder call (default: 32)
    torch_threads: int = 1  # torch threads per worker (default: 1)
    #: With ``preset``: the EfficientNet block whose map is kept (None: the preset's ``vision.feature_block``).
    feature_block: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise InputError(f"--kind must be one of {KINDS}, got {self.kind!r}")
        if self.kind == "latents" and not self.checkpoint:
            raise InputError("--kind latents needs --checkpoint (a pretrained policy)")
        if self.kind == "backbone" and not self.checkpoint and not self.preset:
            raise InputError("--kind backbone needs --preset or --checkpoint")
        require(self.batch >= 1, "--batch", ">= 1", self.batch)
        require(self.torch_threads >= 1, "--torch-threads", ">= 1", self.torch_threads)


class StepEncoder:
    """What one kind of store holds per step, and how a demonstration episode becomes it: one subclass per
    ``--kind`` (``ENCODERS``). Every kind stores the step's proprio and action beside its own arrays."""

    kind: ClassVar[str]

    def __init__(self, spec: EncoderSpec) -> None:
        self.spec = spec

    @property
    def fingerprint(self) -> str:
        """What a store of this kind was made by: reopening it with another encoder is refused."""
        raise NotImplementedError

    def step_arrays(self) -> dict[str, ArraySpec]:
        raise NotImplementedError

    def arrays(self) -> dict[str, ArraySpec]:
        return {
            **self.step_arrays(),
            "proprio": ArraySpec((PROPRIO_WIDTH,), "float32"),
            "actions": ArraySpec((ACTION_DIM,), "float32"),
        }

    def attrs(self) -> dict[str, Any]:
        return {"kind": self.kind}

    @property
    def reference_dim(self) -> int:
        """Width of the task table's language embedding."""
        raise NotImplementedError

    def language(self, instructions: list[str]) -> tuple[np.ndarray, np.ndarray]:
        """(the language features [T, D] an episode is encoded with, task-table references [T, reference_dim])."""
        raise NotImplementedError

    def encode_steps(
        self, obs: dict[str, np.ndarray], proprio: np.ndarray, language: np.ndarray
    ) -> dict[str, np.ndarray]:
        """One episode's observations (and its proprio rows, [T, PROPRIO_WIDTH]) -> this kind's own arrays."""
        raise NotImplementedError

    def encode(
        self, obs: dict[str, np.ndarray], actions: np.ndarray, language: np.ndarray
    ) -> dict[str, np.ndarray]:
        """One episode's observations -> the store's arrays for it."""
        proprio = np.concatenate([np.asarray(obs[k], dtype=np.float32) for k in PROPRIO_PARTS], axis=1)
        return {**self.encode_steps(obs, proprio, language), **_step_inputs(proprio, actions)}

    def check_inputs(self, proprio_parts: Sequence[str]) -> None:
        """Refuse demonstrations without what this encoder reads (before anything is written)."""

    def inspect_data(
        self, tasks: Sequence[SourceTask], selected: Sequence[Sequence[tuple[str, int]]]
    ) -> None:
        """Learn from the job's demonstrations what ``arrays`` needs (before the store is created)."""


def _step_inputs(proprio: np.ndarray, actions: np.ndarray) -> dict[str, np.ndarray]:
    return {
        "actions": np.asarray(actions, dtype=np.float32),
        "proprio": np.asarray(proprio, dtype=np.float32),
    }


class FramesEncoder(StepEncoder):
    """Raw frames, no network: the input store of a LoRA backbone, which changes in every training step."""

    kind = "frames"

    def __init__(self, spec: EncoderSpec) -> None:
        super().__init__(spec)
        self.frame_shape: tuple[int, ...] = ()

    def inspect_data(
        self, tasks: Sequence[SourceTask], selected: Sequence[Sequence[tuple[str, int]]]
    ) -> None:
        """The frames' shape, from the job's first demonstration."""
        first_obs, _ = read_episode(str(tasks[0].path), selected[0][0][0])
        self.frame_shape = tuple(first_obs[IMAGE_KEYS[0]].shape[1:])

    @property
    def fingerprint(self) -> str:
        return "raw-frames"

    def step_arrays(self) -> dict[str, ArraySpec]:
        return {
            "frames/agentview": ArraySpec(self.frame_shape, "uint8"),
            "frames/eye_in_hand": ArraySpec(self.frame_shape, "uint8"),
        }

    @property
    def reference_dim(self) -> int:
        return 1

    def language(self, instructions: list[str]) -> tuple[np.ndarray, np.ndarray]:
        zeros = np.zeros((len(instructions), 1), dtype=np.float32)
        return zeros, zeros

    def encode_steps(
        self, obs: dict[str, np.ndarray], proprio: np.ndarray, language: np.ndarray
    ) -> dict[str, np.ndarray]:
        return {"frames/agentview": obs[IMAGE_KEYS[0]], "frames/eye_in_hand": obs[IMAGE_KEYS[1]]}


class _FrontEncoder(StepEncoder):
    """An encoder that runs a policy's frozen front (a checkpoint's, or a preset's freshly built one)."""

    def __init__(self, spec: EncoderSpec) -> None:
        import torch

        super().__init__(spec)
        torch.set_num_threads(spec.torch_threads)
        if spec.checkpoint:
            from train.checkpoint import load_checkpoint

            policy, self.policy_config, _ = load_checkpoint(spec.checkpoint)
        else:
            from train.config import preset
            from train.policy import Policy

            self.policy_config = preset(spec.preset)
            if spec.feature_block is not None:
                self.policy_config = dataclasses.replace(
                    self.policy_config,
                    vision=dataclasses.replace(self.policy_config.vision, feature_block=spec.feature_block),
                )
            torch.manual_seed(self.policy_config.train.seed)
            policy = Policy(self.policy_config)
        self.front = policy.front.eval()
        for p in self.front.parameters():
            p.requires_grad_(False)

    def attrs(self) -> dict[str, Any]:
        attrs: dict[str, Any] = {
            **super().attrs(),
            "policy_config": to_dict(self.policy_config),
            "backbone_feature_shape": list(self.front.backbone_feature_shape),
            "language_encoder_dim": int(self.front.language_dim),
            "window": int(self.policy_config.window),
        }
        if self.spec.checkpoint:
            attrs["checkpoint"] = {
                "path": str(self.spec.checkpoint),
                "sha256": file_sha256(self.spec.checkpoint),
            }
        return attrs

    def references(self, features: Any) -> Any:
        """The task table's language embedding from the frozen language features."""
        raise NotImplementedError

    def language(self, instructions: list[str]) -> tuple[np.ndarray, np.ndarray]:
        import torch

        with torch.no_grad():
            feats = self.front.language_features(instructions).float()
            refs = self.references(feats)
        return feats.numpy(), refs.numpy()

    def encode_steps(
        self, obs: dict[str, np.ndarray], proprio: np.ndarray, language: np.ndarray
    ) -> dict[str, np.ndarray]:
        import torch

        def features(key: str, lo: int, hi: int) -> torch.Tensor:
            return self.front.backbone_features(torch.from_numpy(np.ascontiguousarray(obs[key][lo:hi])))

        return self._encode_batches(features, proprio, language)

    def batch_arrays(self, av: Any, eih: Any, proprio: Any, language: Any) -> dict[str, np.ndarray]:
        """One batch's backbone features -> this kind's arrays."""
        raise NotImplementedError

    def _encode_batches(
        self, features: Callable[[str, int, int], Any], proprio: np.ndarray, language: np.ndarray
    ) -> dict[str, np.ndarray]:
        """``features(image_key, lo, hi)`` -> backbone features of frames lo..hi; fixed batch boundaries, so an
        episode's bytes do not depend on what else the job encodes."""
        import torch

        n = len(proprio)
        out: dict[str, list[np.ndarray]] = {}
        with torch.no_grad():
            for lo in range(0, n, self.spec.batch):
                hi = min(n, lo + self.spec.batch)
                av = features("agentview_rgb", lo, hi)
                eih = features("eye_in_hand_rgb", lo, hi)
                lang = torch.from_numpy(language).float().expand(hi - lo, -1)
                for name, value in self.batch_arrays(av, eih, torch.from_numpy(proprio[lo:hi]), lang).items():
                    out.setdefault(name, []).append(value)
        return {name: np.concatenate(values) for name, values in out.items()}


class BackboneEncoder(_FrontEncoder):
    """The frozen backbone's features of both cameras: pretraining's cache, and the trainable-front
    algorithms' input store (the front head runs on them in every step)."""

    kind = "backbone"

    @property
    def fingerprint(self) -> str:
        return self.front.backbone_fingerprint()

    def step_arrays(self) -> dict[str, ArraySpec]:
        shape = tuple(self.front.backbone_feature_shape)
        return {
            "backbone/agentview": ArraySpec(shape, "float16"),
            "backbone/eye_in_hand": ArraySpec(shape, "float16"),
        }

    @property
    def reference_dim(self) -> int:
        return int(self.front.language_dim)

    def references(self, features: Any) -> Any:
        return features

    def batch_arrays(self, av: Any, eih: Any, proprio: Any, language: Any) -> dict[str, np.ndarray]:
        return {"backbone/agentview": av.half().numpy(), "backbone/eye_in_hand": eih.half().numpy()}


class LatentEncoder(_FrontEncoder):
    """The front's M tokens per step: the lifelong stages' latent store."""

    kind = "latents"

    @property
    def fingerprint(self) -> str:
        return self.front.fingerprint()

    def step_arrays(self) -> dict[str, ArraySpec]:
        from train.policy.front import NUM_TOKENS

        return {"latents": ArraySpec((NUM_TOKENS, self.policy_config.embed_dim), "float16")}

    def attrs(self) -> dict[str, Any]:
        from train.policy.front import TOKEN_LAYOUT

        return {
            **super().attrs(),
            "E": int(self.policy_config.embed_dim),
            "M": len(TOKEN_LAYOUT),
            "token_layout": list(TOKEN_LAYOUT),
        }

    @property
    def reference_dim(self) -> int:
        return int(self.policy_config.embed_dim)

    def references(self, features: Any) -> Any:
        return self.front.language_proj(features)

    def check_inputs(self, proprio_parts: Sequence[str]) -> None:
        refuse_missing_parts(self.policy_config.state.inputs, proprio_parts, self.spec.checkpoint)

    def batch_arrays(self, av: Any, eih: Any, proprio: Any, language: Any) -> dict[str, np.ndarray]:
        return {"latents": self.front.tokens(av, eih, proprio, language).half().numpy()}

    def encode_cached(self, cached: Mapping[str, np.ndarray], language: np.ndarray) -> dict[str, np.ndarray]:
        """One episode's latents from its cached backbone features (``pipeline.cached_backbone``)."""
        import torch

        names = dict(zip(IMAGE_KEYS, FEATURE_ARRAYS, strict=True))

        def features(key: str, lo: int, hi: int) -> torch.Tensor:
            return torch.from_numpy(np.asarray(cached[names[key]][lo:hi], dtype=np.float32))

        latents = self._encode_batches(features, cached["proprio"], language)
        return {**latents, **_step_inputs(cached["proprio"], cached["actions"])}


ENCODERS: dict[str, type[StepEncoder]] = {e.kind: e for e in (LatentEncoder, BackboneEncoder, FramesEncoder)}


def make_encoder(spec: EncoderSpec) -> StepEncoder:
    return ENCODERS[spec.kind](spec)


def read_episode(path: str, demo_key: str) -> tuple[dict[str, np.ndarray], np.ndarray]:
    """The observation arrays the encoder needs and the actions of one demo (via ``pipeline.demos``)."""
    from pipeline.demos import open_demo_file

    demo = open_demo_file(path).demo(demo_key, obs_keys=(*IMAGE_KEYS, *PROPRIO_PARTS))
    obs = {k: np.asarray(demo.obs[k]) for k in (*IMAGE_KEYS, *PROPRIO_PARTS)}
    return obs, np.asarray(demo.actions)
