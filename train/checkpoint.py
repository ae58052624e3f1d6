"""Policy checkpoints: config, trained weights, seed and training state, written atomically.

``save_checkpoint(X.pt)`` writes two forms of one checkpoint: ``X.pt`` (torch, with the optimizer and scheduler
state ``--resume`` needs) and, beside it, ``X.safetensors`` (the weights, with config, fingerprints and
provenance in its header; read without unpickling) plus ``X.json`` (that header, readable). ``load_checkpoint``
takes either file; both carry the format's ``schema_version`` (``SCHEMA_VERSION``): ``read_checkpoint`` refuses
another, ``pipeline migrate`` upgrades an older one (``train.checkpoint_migrate``). The pretrained encoder
weights (EfficientNet-Lite0, MiniLM, CLIP towers) are not stored: they are rebuilt from their
packages/directories and checked against the digest recorded at save time. LoRA adapters are stored.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import Any

import torch

from featurestore.errors import InputError, version_refusal
from featurestore.persist import atomic_path, to_dict
from train.config import PolicyConfig, policy_config_from_dict
from train.policy import Policy
from train.policy.front import is_pretrained_key
from train.weights import SUFFIX as WEIGHTS_SUFFIX
from train.weights import load_weights, save_weights

log = logging.getLogger(__name__)

FORMAT = "mlr-ifa-policy"
#: The checkpoint format this code writes and reads (``schema_version``). Version 2 records the render LOD of the
#: training frames in the header (``render_lod``) and the whole config; version 1 (``version: 1``) kept the LOD in
#: ``meta``, or none (``train.checkpoint_migrate``).
SCHEMA_VERSION = 2
#: ``meta`` entries only ``--resume`` needs: kept in the .pt, left out of the safetensors header.
RESUME_KEYS = ("optimizer", "scheduler")


def save_checkpoint(
    path: str | os.PathLike,
    policy: Policy,
    config: PolicyConfig,
    meta: dict[str, Any] | None = None,
    *,
    render_lod: str = "full",
) -> Path:
    """Write ``policy`` (trained weights only), ``config`` and ``meta`` to ``path`` atomically, with the render LOD
    (``sim.render_lod.lod_identity``) of the frames the front was trained on, ``full`` (the assets as shipped)
    unless said: evaluation renders at it by default.

    ``meta`` is free-form (torch-serialisable: numbers, strings, lists, dicts, tensors), e.g. seed, epoch,
    step, ``optimizer``/``scheduler`` state dicts for ``--resume``, data provenance.
    """
    state = {
        "format": FORMAT,
        "schema_version": SCHEMA_VERSION,
        "config": to_dict(config),
        "render_lod": render_lod,
        "state_dict": {f"front.{k}": v for k, v in trained_front_state(policy.front).items()}
        | {f"back.{k}": v for k, v in policy.back.state_dict().items()},
        "pretrained_digest": policy.front.pretrained_digest,
        "front_fingerprint": policy.front.fingerprint(),
        "meta": dict(meta or {}),
    }
    path = Path(path)
    header = {k: v for k, v in state.items() if k != "state_dict"}
    header["meta"] = {k: v for k, v in state["meta"].items() if k not in RESUME_KEYS}
    # The weights first, the .pt (what --resume reads) last: a kill between the two leaves the earlier .pt, whose
    # resume re-makes these weights (resumed training is deterministic), never a .pt newer than its weights.
    save_weights(path.with_suffix(WEIGHTS_SUFFIX), state["state_dict"], header, readable_copy=True)
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        torch.save(state, f)  # through a Python file: a full disk is an OSError naming the path, not
        # torch's RuntimeError("unexpected pos ...")
    log.info("saved checkpoint %s (weights also as %s)", path, path.with_suffix(WEIGHTS_SUFFIX).name)
    return path


def trained_front_state(front: torch.nn.Module) -> dict[str, torch.Tensor]:
    """The front's state dict without the pretrained encoder weights (those are rebuilt from their packages):
    the head of the front, the state normalisation and any LoRA adapters."""
    return {k: v for k, v in front.state_dict().items() if not is_pretrained_key(k)}


def load_trained_front_state(front: torch.nn.Module, state: dict[str, torch.Tensor], where: str) -> None:
    """Load ``trained_front_state`` output into ``front``; ``InputError`` naming ``where`` when it does not fit
    (a missing trained weight or an unexpected key)."""
    result = front.load_state_dict(state, strict=False)
    missing = [k for k in result.missing_keys if not is_pretrained_key(k)]
    if missing or result.unexpected_keys:
        raise InputError(
            f"{where}: front weights do not fit the policy (missing {missing[:5]}, "
            f"unexpected {result.unexpected_keys[:5]})"
        )


def trained_render_lod(path: str | os.PathLike) -> str:
    """The render LOD of the frames the checkpoint's front was trained on, as recorded."""
    return str(read_checkpoint(path)["render_lod"])


def read_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """The raw checkpoint dict (``config``, ``state_dict``, ``meta``, digests) of a .pt or .safetensors
    checkpoint, checked for format and version; ``InputError`` naming the file otherwise."""
    state = read_any_version(path)
    check_schema_version(Path(path), state.get("schema_version", 1))
    return state


def check_schema_version(path: Path, version: Any) -> None:
    """``InputError`` naming ``path`` unless ``version`` is ``SCHEMA_VERSION``: an older one says how to
    upgrade the checkpoint, a newer one that a newer version of this code made it."""
    if why := version_refusal(f"checkpoint {path}", path, "format version", version, SCHEMA_VERSION):
        raise InputError(why)


def read_any_version(path: str | os.PathLike) -> dict[str, Any]:
    """``read_checkpoint`` without the version check (``train.checkpoint_migrate`` reads older ones)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"checkpoint {path} does not exist")
    if path.suffix == WEIGHTS_SUFFIX:
        tensors, state = load_weights(path)
        state["state_dict"] = tensors
    else:
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as err:
            raise InputError(f"{path}: not a policy checkpoint ({_load_failure(err)})") from err
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise InputError(f"{path}: not a policy checkpoint (no format {FORMAT!r} record)")
    return state


def _load_failure(err: Exception) -> str:
    """One line saying why ``torch.load`` refused a file, without torch's advice on ``weights_only`` (which
    does not apply: a checkpoint of ours always loads with ``weights_only=True``)."""
    text = str(err)
    marker = "WeightsUnpickler error:"
    if marker in text:  # "Weights only load failed. ... WeightsUnpickler error: <reason> ... Check the docs"
        text = text.split(marker, 1)[1]
    reason = next((line.strip() for line in text.splitlines() if line.strip()), "")
    return f"torch.load: {type(err).__name__}" + (f": {reason[:160]}" if reason else "")


def load_checkpoint(path: str | os.PathLike) -> tuple[Policy, PolicyConfig, dict[str, Any]]:
    """Rebuild the policy saved at ``path`` (eval mode) -> (policy, config, meta)."""
    state = read_checkpoint(path)
    config = policy_config_from_dict(state["config"])
    policy = Policy(config)
    if policy.front.pretrained_digest != state["pretrained_digest"]:
        raise InputError(
            f"checkpoint {path}: the pretrained encoders loaded now differ from those it was trained with"
        )
    result = policy.load_state_dict(state["state_dict"], strict=False)
    missing = [k for k in result.missing_keys if not (k.startswith("front.") and is_pretrained_key(k[6:]))]
    if missing or result.unexpected_keys:
        raise InputError(
            f"checkpoint {path}: weights do not fit the config (missing {missing[:5]}, "
            f"unexpected {result.unexpected_keys[:5]})"
        )
    if policy.front.fingerprint() != state["front_fingerprint"]:
        raise InputError(f"checkpoint {path}: front fingerprint mismatch after loading")
    return policy.eval(), config, state["meta"]
