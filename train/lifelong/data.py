"""Where a lifelong batch's windows come from, for a window index [B, L] of global steps of the run's latent
store (``FeatureStore.window_index``, which pads windows at episode starts): H [B, L, M, E] float32.

- ``LatentWindows``: slices of the store's ``latents`` (the frozen-front algorithms).
- ``RawFrameWindows``: raw frames re-read from the demonstration files through the frozen front (``er_frozen``).
- ``FrontWindows``: the front's inputs (cached frozen-backbone features, or frames with a LoRA backbone, plus
  proprio and language) read from an input store and run through the current, trainable front with grad
  (``sequential`` and ``er``). The latent store stays the run's step index (tasks, episodes, actions, replay
  buffer); its latents are not read, since they are stale once the front trains.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch

from featurestore.errors import InputError
from featurestore.store import FeatureStore
from train.gripper_hold import GripperHold
from train.policy.front import STATE_TOKEN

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
    """Windows sliced from the store's ``latents`` (held in RAM: CPU-scale stores are a few hundred MB), and
    the store's actions and gripper flips (``hold``). ``latents=False``: only the actions are loaded (an
    algorithm that never reads latents). ``proprio=True`` loads the store's proprio too, which
    ``with_held_fingers`` rebuilds state tokens from.
    """

    def __init__(self, store: FeatureStore, window: int, latents: bool = True, proprio: bool = False) -> None:
        self.store = store
        self.window = window
        if latents:
            store.load("latents")
        episodes = store.episodes()
        proprio_rows = None
        if proprio:
            if "proprio" not in store.specs:
                raise InputError(
                    f"store {store.url}: holds no proprio (encoded before latent stores kept it), which the "
                    "held fingers (--gripper-hold-steps) need; re-encode it (pipeline encode --kind latents) or "
                    "pass --gripper-hold-steps 0"
                )
            proprio_rows = torch.from_numpy(store.load("proprio"))
            self.task_of_row = torch.from_numpy(store.task_of_steps())
        self.hold = GripperHold(store.load("actions"), episodes.start, proprio_rows)

    def actions(self, steps: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(self.store.read("actions", steps).astype(np.float32))

    def windows(self, index: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(self.store.read("latents", index).astype(np.float32))

    def with_held_fingers(
        self,
        front: torch.nn.Module,
        index: np.ndarray,
        H: torch.Tensor,
        held: np.ndarray,
        language: torch.Tensor,
    ) -> torch.Tensor:
        """``H`` [*index.shape, M, E] with the state token of every ``held`` step rebuilt by the frozen
        ``front`` from the step's proprio, its fingers held at the last flip (pretraining's augmentation;
        ``language`` [T, D_lang] per store task id), rounded to float16 as the stored tokens are."""
        mask = np.isin(index, held)
        if not mask.any():
            return H
        rows = index[mask]
        proprio = self.hold.hold_fingers(rows, self.hold.proprio[rows], held)
        with torch.no_grad():
            state = front.state_token(proprio, language[self.task_of_row[rows]])
        H = H.clone()
        H[torch.from_numpy(mask), STATE_TOKEN] = state.half().float()
        return H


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


class FrontWindows:
    """Windows of latent-store steps built by the policy's current front from an input store.

    ``index_store``: the run's latent store, whose global steps the trainer samples; ``input_store``: a backbone
    store (``pipeline encode --kind backbone``) or a frames store holding the same demonstrations of
    ``task_names``. Each latent-store episode is matched to the input store's episode of the same task and demo
    key (equal length and equal actions, checked), so a window index maps row by row, start padding included.
    The front runs once per distinct step of a batch (``train.pretrain.window_tokens``, as in pretraining).
    """

    def __init__(
        self, index_store: FeatureStore, input_store: FeatureStore, task_names: list[str], window: int
    ) -> None:
        from train.pretrain import StepData, TaskLanguage

        self.input_store = input_store
        missing = [n for n in task_names if n not in {t.name for t in input_store.tasks}]
        if missing:
            raise InputError(
                f"--input-store {input_store.url}: task(s) {missing} not in the store; encode their demos "
                "(pipeline encode --kind backbone --checkpoint CKPT --tasks ...)"
            )
        self.data = StepData(input_store, [input_store.task_id(n) for n in task_names], window)
        self.row_map = _row_map(index_store, input_store, task_names)
        self.language = TaskLanguage([t.instruction for t in input_store.tasks])
        self.steps_encoded = 0

    @property
    def kind(self) -> str:
        """``backbone`` (cached features) or ``frames`` (the backbone runs on every batch)."""
        return str(self.data.kind)

    def rows(self, index: np.ndarray) -> np.ndarray:
        """Input-store rows of latent-store steps (same shape)."""
        rows = self.row_map[index]
        if (rows < 0).any():
            raise InputError(f"{self.input_store.url}: a window step has no matching input-store step")
        return rows

    def windows(
        self, policy: torch.nn.Module, index: np.ndarray, held: np.ndarray | None = None
    ) -> torch.Tensor:
        """H [*index.shape, M, E] through ``policy.front`` (with grad where the front trains); the ``held``
        latent-store steps see their fingers held at the last flip (``train.gripper_hold``)."""
        from train.pretrain import window_tokens

        rows = self.rows(index)
        self.steps_encoded += len(np.unique(rows))
        held_rows = None if held is None else self.rows(held)
        return window_tokens(policy, self.data, rows, self.language(policy, self.data, rows), held=held_rows)


def _row_map(index_store: FeatureStore, input_store: FeatureStore, task_names: list[str]) -> np.ndarray:
    """[index_store.n_steps] input-store row of each latent-store step of ``task_names`` (-1 elsewhere)."""
    row_map = np.full(index_store.n_steps, -1, dtype=np.int64)
    index_eps, input_eps = index_store.episodes(), input_store.episodes()
    for name in task_names:
        mine = index_eps.select(index_eps.task_id == index_store.task_id(name))
        theirs = input_eps.select(input_eps.task_id == input_store.task_id(name))
        by_key = {
            str(k): (int(s), int(n))
            for k, s, n in zip(theirs.demo_key, theirs.start, theirs.length, strict=True)
        }
        for key, start, length in zip(mine.demo_key, mine.start, mine.length, strict=True):
            found = by_key.get(str(key))
            if found is None or found[1] != int(length):
                raise InputError(
                    f"{input_store.url}: no {int(length)}-step episode {key!r} of task {name!r} (the latent store "
                    f"{index_store.url} holds one); encode the same demonstrations into both stores"
                )
            row_map[int(start) : int(start) + int(length)] = np.arange(found[0], found[0] + int(length))
    mapped = np.flatnonzero(row_map >= 0)
    if not np.array_equal(index_store.read("actions", mapped), input_store.read("actions", row_map[mapped])):
        raise InputError(
            f"{input_store.url}: its actions differ from the latent store's {index_store.url} for the same demo "
            "keys; the two stores were encoded from different demonstration files"
        )
    return row_map
