"""A policy checkpoint as the code of format version 1 wrote it, made from a current one, for the tests of
`pipeline migrate`: ``version: 1`` and no ``schema_version``, the render LOD in ``meta`` (or none: made before
the record), and a config without the fields added since (the text-LoRA fields, ``state.inputs``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from train.weights import load_weights, save_weights

#: Config fields version 1 checkpoints of that time lacked: (section, field).
LATER_FIELDS = (
    ("language", "lora_rank"),
    ("language", "lora_alpha"),
    ("language", "lora_dropout"),
    ("language", "lora_targets"),
    ("state", "inputs"),
)


def state_v1(state: dict[str, Any], render_lod: bool) -> dict[str, Any]:
    """A current checkpoint's dict as version 1 wrote it; ``render_lod=False``: made before the LOD record."""
    config = {k: dict(v) if isinstance(v, dict) else v for k, v in state["config"].items()}
    for section, field in LATER_FIELDS:
        del config[section][field]
    meta = {**state["meta"], **({"render_lod": state["render_lod"]} if render_lod else {})}
    old = {"format": state["format"], "version": 1, "config": config}
    if "state_dict" in state:
        old["state_dict"] = state["state_dict"]
    return {
        **old,
        "pretrained_digest": state["pretrained_digest"],
        "front_fingerprint": state["front_fingerprint"],
        "meta": meta,
    }


def rewrite_as_v1(pt: Path, render_lod: bool = True) -> None:
    """Rewrite both forms of the checkpoint ``pt`` (``X.pt``; ``X.safetensors`` and ``X.json``) in version 1."""
    torch.save(state_v1(torch.load(pt, weights_only=True), render_lod), pt)
    tensors, header = load_weights(pt.with_suffix(".safetensors"))
    save_weights(pt.with_suffix(".safetensors"), tensors, state_v1(header, render_lod), readable_copy=True)
