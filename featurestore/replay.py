"""Replay buffers as index sets over a feature store (Multimodal Latent Replay without copying latents).

After a lifelong stage, ``add_task`` keeps each step of the finished task with probability ``p`` (the paper's
P, default 0.5). With a ``budget_steps``, allocation is balanced: each task holds at most an equal share
``budget_steps // n_tasks`` and older tasks are subsampled down to it when a new task arrives. Selections are
seeded per task (``seed``, task id), so they do not depend on the order in which tasks were added.
A kept step t is a training target: its window t-L+1..t is read from the store at train time, and only its own
action is supervised (the paper's B = {(H_n, a_n)}; the window's other steps are context).
"""

from __future__ import annotations

import io
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from featurestore.errors import InputError
from featurestore.persist import atomic_path, from_dict, to_dict
from featurestore.store import FeatureStore

log = logging.getLogger(__name__)

_FORMAT = "mlr-ifa-replay-v1"


@dataclass(frozen=True)
class ReplayConfig:
    """How a replay buffer samples steps: keep probability, optional total budget in steps, seed."""

    p: float = 0.5
    budget_steps: int | None = None
    seed: int = 0

    def __post_init__(self) -> None:
        if not 0.0 < self.p <= 1.0:
            raise InputError(f"replay p must be in (0, 1], got {self.p}")
        if self.budget_steps is not None and self.budget_steps < 1:
            raise InputError(f"replay budget_steps must be >= 1, got {self.budget_steps}")


class ReplayBuffer:
    """Sorted global step indices per task id, tied to one store by its fingerprint."""

    def __init__(self, config: ReplayConfig, fingerprint: str) -> None:
        self.config = config
        self.fingerprint = fingerprint
        self._steps: dict[int, np.ndarray] = {}

    @property
    def task_ids(self) -> list[int]:
        """Tasks in the buffer, in the order they were added."""
        return list(self._steps)

    def __len__(self) -> int:
        return sum(len(s) for s in self._steps.values())

    def steps(self, task_ids: list[int] | None = None) -> np.ndarray:
        """Sorted global step indices of ``task_ids`` (default: all tasks)."""
        chosen = self._steps if task_ids is None else {t: self._steps[t] for t in task_ids}
        if not chosen:
            return np.zeros(0, dtype=np.int64)
        return np.sort(np.concatenate(list(chosen.values())))

    def steps_by_task(self) -> dict[int, np.ndarray]:
        return {t: s.copy() for t, s in self._steps.items()}

    def add_task(self, store: FeatureStore, task_id: int) -> np.ndarray:
        """Sample the finished task's steps into the buffer (then rebalance); returns the kept steps."""
        if store.fingerprint != self.fingerprint:
            raise InputError(f"{store.url}: replay buffer belongs to another store (fingerprint differs)")
        if task_id in self._steps:
            raise InputError(f"task {task_id} is already in the replay buffer")
        steps = store.steps_of(task_ids=[task_id])
        if not len(steps):
            raise InputError(f"{store.url}: task {task_id} has no committed steps to replay")
        rng = np.random.default_rng([self.config.seed, task_id])
        kept = steps[rng.random(len(steps)) < self.config.p]
        self._steps[task_id] = kept
        self._rebalance()
        log.info(
            "replay: task %d keeps %d of %d steps; buffer %d steps over %d tasks",
            task_id,
            len(self._steps[task_id]),
            len(steps),
            len(self),
            len(self._steps),
        )
        return self._steps[task_id].copy()

    def _rebalance(self) -> None:
        if self.config.budget_steps is None:
            return
        share = self.config.budget_steps // len(self._steps)
        for task_id, steps in self._steps.items():
            if len(steps) > share:
                rng = np.random.default_rng([self.config.seed, task_id, len(self._steps)])
                self._steps[task_id] = np.sort(rng.choice(steps, size=share, replace=False))

    def nbytes(
        self,
        store: FeatureStore,
        window: int,
        window_arrays: tuple[str, ...] = ("latents",),
        step_arrays: tuple[str, ...] = ("actions",),
        window_row_bytes: int | None = None,
    ) -> dict[str, int]:
        """Bytes the buffer references: ``window_arrays`` over the union of the kept steps' windows
        (what replay must keep to rebuild each window) and ``step_arrays`` at the kept steps only (the actions
        replay supervises).

        ``window_row_bytes`` replaces the per-step size of ``window_arrays`` when replay keeps something else per
        window step (raw replay keeps frames and proprio). Returns ``{"bytes", "steps", "window_steps"}``;
        uncompressed sizes from the store's array specs.
        """
        steps = self.steps()
        window_steps = np.unique(store.window_index(steps, window)) if len(steps) else steps
        per_window_step = store.row_bytes(window_arrays) if window_row_bytes is None else window_row_bytes
        total = len(window_steps) * per_window_step + len(steps) * store.row_bytes(step_arrays)
        return {"bytes": int(total), "steps": int(len(steps)), "window_steps": int(len(window_steps))}

    # ---------------------------------------------------------------- persistence
    def save(self, path: str | os.PathLike) -> None:
        """Write the buffer to one small ``.npz`` file, atomically."""
        meta = {"format": _FORMAT, "config": to_dict(self.config), "fingerprint": self.fingerprint}
        task_ids = np.array(list(self._steps), dtype=np.int64)
        counts = np.array([len(s) for s in self._steps.values()], dtype=np.int64)
        buf = io.BytesIO()
        np.savez(
            buf,
            meta=np.array(json.dumps(meta)),
            task_ids=task_ids,
            counts=counts,
            steps=self.steps_in_order(),
        )
        with atomic_path(path) as tmp:
            tmp.write_bytes(buf.getvalue())

    def steps_in_order(self) -> np.ndarray:
        """All steps concatenated task by task, in insertion order (the saved layout)."""
        if not self._steps:
            return np.zeros(0, dtype=np.int64)
        return np.concatenate(list(self._steps.values())).astype(np.int64)

    @classmethod
    def load(cls, path: str | os.PathLike, store: FeatureStore | None = None) -> ReplayBuffer:
        """Read a saved buffer; with ``store``, refuse one that belongs to another store."""
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                task_ids, counts, steps = data["task_ids"], data["counts"], data["steps"]
        except (OSError, KeyError, ValueError) as err:
            raise InputError(f"{path}: not a replay buffer file ({err})") from err
        if meta.get("format") != _FORMAT:
            raise InputError(f"{path}: unknown replay buffer format {meta.get('format')!r}")
        if counts.sum() != len(steps) or len(counts) != len(task_ids):
            raise InputError(f"{path}: replay buffer file is inconsistent (counts vs steps)")
        buffer = cls(from_dict(ReplayConfig, meta["config"], where=str(path)), meta["fingerprint"])
        parts = np.split(steps, np.cumsum(counts)[:-1]) if len(task_ids) else []
        for task_id, part in zip(task_ids, parts, strict=True):
            buffer._steps[int(task_id)] = part
        if store is not None and store.fingerprint != buffer.fingerprint:
            raise InputError(f"{path}: replay buffer belongs to another store than {store.url}")
        return buffer
