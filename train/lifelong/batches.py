"""Which windows each optimizer step of a lifelong stage draws (``LifelongConfig.batch_mix``).

Two compositions of a stage's batches from its current-task windows and its replayed ones:

- ``pooled``: one shuffled pass over the union per epoch, so each batch's replayed fraction is, on average, the
  buffer's share of the stage's windows;
- ``fixed``, with a replayed share ``s``: every batch holds ``round(s * B)`` replayed windows beside the rest
  current ones; an epoch is one shuffled pass over the current windows, and the replayed ones are drawn from a
  shuffled cycle that reshuffles when spent. ``s = 0.5`` is LIBERO's ER (an equal-size replay batch concatenated to each
  new-task batch, epochs counted over the new task's data).

A stage without replayed windows (the first, ``multitask``) draws pooled batches either way.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np


class StageBatches:
    """Batch index arrays into ``concat([current, replay])`` for each epoch of a stage, from the stage's rng."""

    def __init__(
        self,
        n_current: int,
        n_replay: int,
        batch_size: int,
        replay_share: float | None,
        rng: np.random.Generator,
    ) -> None:
        self.n_current, self.n_replay, self.batch_size, self.rng = n_current, n_replay, batch_size, rng
        replayed = (
            0 if replay_share is None or not n_replay or not n_current else round(replay_share * batch_size)
        )
        # at least one current window per batch: an epoch is a pass over them
        self.replay_per_batch = min(replayed, batch_size - 1)
        self._cycle = np.empty(0, np.int64)

    @property
    def pooled(self) -> bool:
        return self.replay_per_batch == 0

    @property
    def batches_per_epoch(self) -> int:
        if self.pooled:
            return int(np.ceil((self.n_current + self.n_replay) / self.batch_size))
        return int(np.ceil(self.n_current / (self.batch_size - self.replay_per_batch)))

    def epoch(self) -> Iterator[np.ndarray]:
        """One epoch's batches, in order."""
        if self.pooled:
            order = self.rng.permutation(self.n_current + self.n_replay)
            for b in range(self.batches_per_epoch):
                yield order[b * self.batch_size : (b + 1) * self.batch_size]
            return
        current_per_batch = self.batch_size - self.replay_per_batch
        order = self.rng.permutation(self.n_current)
        for b in range(self.batches_per_epoch):
            current = order[b * current_per_batch : (b + 1) * current_per_batch]
            yield np.concatenate([current, self.n_current + self._replayed(self.replay_per_batch)])

    def _replayed(self, count: int) -> np.ndarray:
        """The next ``count`` replayed windows of the shuffled cycle (0-based among the replayed ones)."""
        taken: list[np.ndarray] = []
        while count:
            if not len(self._cycle):
                self._cycle = self.rng.permutation(self.n_replay)
            head, self._cycle = self._cycle[:count], self._cycle[count:]
            taken.append(head)
            count -= len(head)
        return np.concatenate(taken)
