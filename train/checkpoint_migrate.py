"""Upgrade a policy checkpoint in place to the format this code writes (``train.checkpoint.SCHEMA_VERSION``).

Version 1 (``version: 1``, no ``schema_version``) kept the render LOD of the training frames in ``meta``, and
none at all in checkpoints made before the LOD was recorded (their frames were all rendered at full detail:
``full``); its config lacks the fields added since (the text-LoRA fields, ``state.inputs``, ...), which read as
their defaults, what the code of that time did. Version 2 has ``render_lod`` in the header and the whole config.

Both forms of a checkpoint, ``X.pt`` (with the resume state) and ``X.safetensors`` (with its readable copy
``X.json``), are upgraded in memory before the first is written, then each is written atomically with its own
version, the .pt last: a stopped migration is finished by running it again, and a current checkpoint is left
untouched. The tensors are written back unchanged.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from featurestore.errors import InputError
from featurestore.persist import atomic_path, to_dict
from train.checkpoint import FORMAT, SCHEMA_VERSION, read_any_version
from train.config import policy_config_from_dict
from train.weights import SUFFIX as WEIGHTS_SUFFIX
from train.weights import header_path, save_weights

#: The LOD a version-1 checkpoint without a record was trained at.
V1_RENDER_LOD = "full"


def _v1_to_v2(state: dict[str, Any]) -> dict[str, Any]:
    """The render LOD out of ``meta`` into the header (``full`` where none was recorded), the config whole."""
    meta = {k: v for k, v in state["meta"].items() if k != "render_lod"}
    return {
        "format": FORMAT,
        "schema_version": 2,
        "config": to_dict(policy_config_from_dict(state["config"])),
        "render_lod": state["meta"].get("render_lod", V1_RENDER_LOD),
        **({"state_dict": state["state_dict"]} if "state_dict" in state else {}),
        "pretrained_digest": state["pretrained_digest"],
        "front_fingerprint": state["front_fingerprint"],
        "meta": meta,
    }


#: version -> the step that upgrades a checkpoint's state of that version to the next.
STEPS: dict[int, Callable[[dict[str, Any]], dict[str, Any]]] = {1: _v1_to_v2}


def upgraded_state(state: dict[str, Any], where: Path) -> dict[str, Any]:
    """``state`` (a checkpoint's dict of any known version) in the current version."""
    version = state.get("schema_version", 1)
    if version != SCHEMA_VERSION and version not in STEPS:
        raise InputError(
            f"checkpoint {where}: format version {version!r} is not one this code knows (1 to {SCHEMA_VERSION}); "
            "use the code that made it"
        )
    while version < SCHEMA_VERSION:
        state = STEPS[version](state)
        version = state["schema_version"]
    return state


def checkpoint_files(path: str | os.PathLike) -> list[Path]:
    """The forms of the checkpoint ``path`` names (``X.pt``, ``X.safetensors`` or ``X.json``) that exist: the
    .safetensors first, the .pt last."""
    path = Path(path)
    files = [path.with_suffix(suffix) for suffix in (WEIGHTS_SUFFIX, ".pt")]
    found = [f for f in files if f.is_file()]
    if not found:
        raise InputError(f"checkpoint {path}: neither {files[0].name} nor {files[1].name} exists")
    return found


def migrate_checkpoint(path: str | os.PathLike) -> list[Path]:
    """Upgrade the checkpoint ``path`` (either form) in place; the files rewritten (none: already current)."""
    upgraded: dict[Path, dict[str, Any]] = {}
    for file in checkpoint_files(path):
        state = read_any_version(file)
        if state.get("schema_version", 1) != SCHEMA_VERSION:
            upgraded[file] = upgraded_state(state, file)
    written: list[Path] = []
    for file, state in upgraded.items():
        if file.suffix == WEIGHTS_SUFFIX:
            header = {k: v for k, v in state.items() if k != "state_dict"}
            save_weights(file, state["state_dict"], header, readable_copy=True)
            written += [file, header_path(file)]
        else:
            with atomic_path(file) as tmp, open(tmp, "wb") as f:
                torch.save(state, f)
            written.append(file)
    return written
