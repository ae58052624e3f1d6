"""An empty latent store laid out as `pipeline encode --kind latents` writes one, for tests that fill it, and the
records `pipeline encode` keeps in every store it makes (``ENCODE_RECORDS``), for tests' stores of any kind."""

from __future__ import annotations

from typing import Any

from featurestore.schema import ArraySpec
from featurestore.store import FeatureStore
from train.config import PROPRIO_PARTS, PROPRIO_WIDTH
from train.policy import NUM_TOKENS, TOKEN_LAYOUT

#: What `pipeline encode` records of HDF5 demonstrations rendered at full detail, every demo of each file.
ENCODE_RECORDS: dict[str, Any] = {
    "demos": {"base": None, "lifelong": None},
    "demo_format": {"format": "hdf5"},
    "proprio_parts": list(PROPRIO_PARTS),
    "render_lod": "full",
}


def empty_latent_store(url: Any, policy: Any) -> FeatureStore:
    """A new latent store at ``url`` for ``policy``'s front (its fingerprint; E = its embed dim)."""
    E = policy.config.embed_dim
    return FeatureStore.create(
        url,
        {
            "latents": ArraySpec((NUM_TOKENS, E), "float16"),
            "proprio": ArraySpec((PROPRIO_WIDTH,), "float32"),
            "actions": ArraySpec((7,), "float32"),
        },
        {"E": E, "M": NUM_TOKENS, "token_layout": list(TOKEN_LAYOUT), "kind": "latents", **ENCODE_RECORDS},
        fingerprint=policy.front.fingerprint(),
        language_dim=E,
    )
