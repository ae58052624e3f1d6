"""An empty latent store laid out as `pipeline encode --kind latents` writes one, for tests that fill it; a small
backbone store whose actions a policy can learn (``learnable_backbone_store``); and the records `pipeline
encode` keeps in every store it makes (``ENCODE_RECORDS``), for tests' stores of any kind."""

from __future__ import annotations

from typing import Any

import numpy as np

from featurestore.episodes import EpisodeMeta
from featurestore.schema import ArraySpec, TaskInfo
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
FEATURE = (112, 8, 8)  # EfficientNet-Lite0 after block 10 at 128x128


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


def learnable_backbone_store(
    path,
    episodes_per_task: int = 2,
    length: int = 12,
    proprio_width: int = PROPRIO_WIDTH,
    grasp: bool = False,
) -> FeatureStore:
    """A real zarr backbone store with 3 tasks whose actions depend on the features (learnable); ``grasp``
    makes every episode's gripper command open, close from step 3, open again from step 9."""
    rng = np.random.default_rng(0)
    store = FeatureStore.create(
        path,
        {
            "backbone/agentview": ArraySpec(FEATURE, "float16"),
            "backbone/eye_in_hand": ArraySpec(FEATURE, "float16"),
            "proprio": ArraySpec((proprio_width,), "float32"),
            "actions": ArraySpec((7,), "float32"),
        },
        {"kind": "backbone", **ENCODE_RECORDS},
        fingerprint="test",
        language_dim=384,
    )
    instructions = ["pick up the bowl", "open the top drawer", "turn on the stove"]
    direction = rng.normal(size=(FEATURE[0], 7)) / np.sqrt(FEATURE[0])
    for t, instruction in enumerate(instructions):
        task = store.add_task(TaskInfo(f"task{t}", "libero_object", instruction, "base"), np.zeros(384))
        for e in range(episodes_per_task):
            av = rng.random((length, *FEATURE), dtype=np.float32)
            actions = np.tanh(av.mean(axis=(2, 3)) @ direction * 4 + (t - 1) * 0.5).astype(np.float32)
            if grasp:
                actions[:, 6] = np.where((np.arange(length) >= 3) & (np.arange(length) < 9), 1.0, -1.0)
            store.append_episode(
                EpisodeMeta(task, length, f"task{t}.hdf5", f"demo_{e}"),
                {
                    "backbone/agentview": av.astype(np.float16),
                    "backbone/eye_in_hand": rng.random((length, *FEATURE), dtype=np.float32).astype(
                        np.float16
                    ),
                    "proprio": rng.normal(size=(length, proprio_width)).astype(np.float32),
                    "actions": actions,
                },
            )
    return store
