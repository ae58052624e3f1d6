"""Weights as safetensors: tensors plus a JSON header in one file, written atomically, read without unpickling.

The header (config, fingerprints, provenance) is stored as the file's ``__metadata__`` under ``HEADER_KEY`` and,
where the caller asks, also written as indented JSON beside it (``X.safetensors`` -> ``X.json``) for people and
tools; loading reads only the safetensors file, so the two cannot disagree about what was loaded.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save as serialize

from featurestore.errors import InputError
from featurestore.persist import atomic_path, jsonable, write_json_atomic

HEADER_KEY = "mlr_ifa"
SUFFIX = ".safetensors"


def header_path(path: str | os.PathLike) -> Path:
    """The readable JSON copy of a weights file's header."""
    return Path(path).with_suffix(".json")


def save_weights(
    path: str | os.PathLike,
    tensors: dict[str, torch.Tensor],
    header: dict[str, Any],
    *,
    readable_copy: bool,
) -> Path:
    """Write ``tensors`` and the JSON-able ``header`` to ``path`` (a ``.safetensors`` file) atomically, then
    (``readable_copy``) the header's readable copy beside it; explicit, as ``X.json`` may be another file's
    name (a lifelong stage's summary)."""
    path = Path(path)
    if path.suffix != SUFFIX:
        raise ValueError(f"{path}: a weights file ends in {SUFFIX}")
    header = jsonable(header)
    text = json.dumps(header, sort_keys=True)
    # safetensors refuses views and shared storage: each tensor is written from its own contiguous copy.
    owned = {k: v.detach().to("cpu").contiguous().clone() for k, v in tensors.items()}
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        # Written through a Python file: a full disk is an OSError that atomic_path names the file in.
        f.write(serialize(owned, metadata={HEADER_KEY: text}))
    if readable_copy:
        write_json_atomic(header_path(path), header)
    return path


def load_weights(path: str | os.PathLike) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """(tensors, header) of a file written by ``save_weights``; ``InputError`` naming the file otherwise."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"weights file {path} does not exist")
    try:
        with safe_open(str(path), framework="pt", device="cpu") as f:
            metadata = f.metadata() or {}
            tensors = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open has no __iter__)
    except (SafetensorError, OSError) as err:
        raise InputError(f"{path}: not a safetensors file ({err})") from err
    if HEADER_KEY not in metadata:
        raise InputError(f"{path}: safetensors file without this project's {HEADER_KEY!r} header")
    try:
        header = json.loads(metadata[HEADER_KEY])
    except json.JSONDecodeError as err:
        raise InputError(f"{path}: unreadable {HEADER_KEY!r} header ({err})") from err
    return tensors, header
