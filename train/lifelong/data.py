"""Where a lifelong batch's windows come from: the latent store, or raw frames through the frozen front (ER).

Both give the same thing for a window index [B, L] of global store steps (``FeatureStore.window_index``, which
pads windows at episode starts): H [B, L, M, E] float32.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from featurestore.store import FeatureStore

# (source demo file, demo key, time indices within the demo) -> observation arrays with dataset keys.
FrameLoader = Callable[[str, str, np.ndarray], dict[str, np.ndarray]]


class EpisodeFrames:
    """Raw observations of global store steps, read from each step's demonstration file by ``frame_loader``."""

    def __init__(self, store: FeatureStore, frame_loader: FrameLoader) -> None:
        self.store = store
        self.frame_loader = frame_loader
        self._episodes = store.episodes()
        self._row = {int(e): i for i, e in enumerate(self._episodes.id)}

    def read(self, episode: int, steps: np.ndarray) -> tuple[dict[str, np.ndarray], int]:
        """Observation arrays of ``steps`` (global store steps, all of ``episode``) and the episode's task id."""
        row = self._row[int(episode)]
        obs = self.frame_loader(
            str(self._episodes.source_file[row]),
            str(self._episodes.demo_key[row]),
            steps - int(self._episodes.start[row]),
        )
        return obs, int(self._episodes.task_id[row])


def raw_step_bytes(store: FeatureStore, frame_loader: FrameLoader, step: int) -> int:
    """Uncompressed bytes of one step's raw observation (frames + proprio), read from its demonstration file:
    what raw replay keeps per window step where latent replay keeps the step's latents."""
    steps = np.array([step])
    obs, _task = EpisodeFrames(store, frame_loader).read(int(store.episode_of(steps)[0]), steps)
    return int(sum(np.asarray(v).nbytes for v in obs.values()))


class LatentWindows:
    """Windows sliced from the store's ``latents`` (held in RAM: CPU-scale stores are a few hundred MB)."""

    def __init__(self, store: FeatureStore, window: int) -> None:
        self.store = store
        self.window = window
        store.load("latents")
        store.load("actions")

    def actions(self, steps: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(self.store.read("actions", steps).astype(np.float32))

    def windows(self, index: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(self.store.read("latents", index).astype(np.float32))


class RawFrameWindows:
    """ER's replay: re-read each window's raw frames and run them through the frozen front, every time.

    Frames shared by overlapping windows of one batch are encoded once (a batch-level de-duplication, as any
    sensible raw-replay implementation would do); nothing is cached across batches.
    """

    def __init__(
        self,
        store: FeatureStore,
        front: torch.nn.Module,
        frame_loader: FrameLoader,
        language_features: torch.Tensor,
    ) -> None:
        self.store = store
        self.front = front
        self.frames = EpisodeFrames(store, frame_loader)
        self.language_features = language_features  # [T, D_lang] frozen-encoder output per store task id
        self.frames_encoded = 0

    @torch.no_grad()
    def windows(self, index: np.ndarray) -> torch.Tensor:
        unique, inverse = np.unique(index, return_inverse=True)
        episode_ids = self.store.episode_of(unique)
        tokens = torch.empty(0)
        for episode in np.unique(episode_ids):
            mask = episode_ids == episode
            obs, task = self.frames.read(int(episode), unique[mask])
            language = self.language_features[task].expand(int(mask.sum()), -1)
            encoded = self.front.encode_step({k: torch.from_numpy(v) for k, v in obs.items()}, language)
            if tokens.numel() == 0:
                tokens = torch.empty((len(unique), *encoded.shape[1:]), dtype=torch.float32)
            tokens[torch.from_numpy(np.flatnonzero(mask))] = encoded.float()
            self.frames_encoded += int(mask.sum())
        return tokens[torch.from_numpy(inverse.reshape(index.shape))]
