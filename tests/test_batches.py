"""Batch composition of a lifelong stage (``train.lifelong.batches``): pooled, or a fixed replayed share."""

from __future__ import annotations

import numpy as np
import pytest

from train.lifelong.batches import StageBatches


def _epochs(batches: StageBatches, count: int) -> list[list[np.ndarray]]:
    return [list(batches.epoch()) for _ in range(count)]


def test_pooled_batches_are_one_shuffled_pass_over_both_groups():
    batches = StageBatches(70, 30, 32, None, np.random.default_rng(0))
    (epoch,) = _epochs(batches, 1)
    assert batches.batches_per_epoch == len(epoch) == 4
    assert sorted(np.concatenate(epoch).tolist()) == list(range(100))
    # the trainer's earlier stream: one permutation of the union per epoch, cut into batches
    order = np.random.default_rng(0).permutation(100)
    assert all(np.array_equal(b, order[i * 32 : (i + 1) * 32]) for i, b in enumerate(epoch))


def test_a_share_fixes_each_batchs_replayed_windows_and_an_epoch_passes_over_the_current_ones():
    n_current, n_replay = 50, 7
    batches = StageBatches(n_current, n_replay, 10, 0.5, np.random.default_rng(1))
    assert batches.batches_per_epoch == 10
    epochs = _epochs(batches, 3)
    for epoch in epochs:
        current = np.concatenate([b[b < n_current] for b in epoch])
        assert sorted(current.tolist()) == list(range(n_current))  # each current window once
        assert all((b >= n_current).sum() == 5 for b in epoch)
    replayed = np.concatenate([b[b >= n_current] for e in epochs for b in e]) - n_current
    # a shuffled cycle: every consecutive run of 7 draws is the whole buffer once
    assert all(sorted(replayed[i : i + n_replay].tolist()) == list(range(n_replay)) for i in range(0, 147, 7))


@pytest.mark.parametrize(("n_replay", "share"), [(0, 0.5), (20, None)])
def test_a_stage_without_replay_or_share_draws_pooled_batches(n_replay, share):
    batches = StageBatches(40, n_replay, 16, share, np.random.default_rng(2))
    assert batches.pooled
    assert batches.batches_per_epoch == int(np.ceil((40 + n_replay) / 16))


def test_every_batch_keeps_a_current_window():
    batches = StageBatches(5, 100, 4, 0.99, np.random.default_rng(3))
    assert batches.replay_per_batch == 3 and batches.batches_per_epoch == 5
