"""eval.stats: the metrics' cell weights, bootstrap intervals over seeds and episodes, paired differences, the
sample sizes that would resolve one."""

import math

import numpy as np
import pytest

from eval.metrics import compute_metrics
from eval.stats import (
    RunCounts,
    method_interval,
    metric_weights,
    paired_difference,
)

SQUARE = [0, 1, 2, 3]  # one new task per stage, as LIBERO-OBJECT and LIBERO-GOAL


def _run(seed: int, successes: list[list[int]], episodes: int = 10) -> RunCounts:
    k = np.array(successes)
    n = np.where(np.tril(np.ones_like(k)) > 0, episodes, 0)  # cells above the diagonal are not evaluated
    return RunCounts(seed, k * (n > 0), n)


@pytest.mark.parametrize("stage_of_task", [SQUARE, [0, 0, 1, 1, 1]])
def test_weights_reproduce_the_metric_formulas(stage_of_task):
    n_stages = max(stage_of_task) + 1
    weights = metric_weights(stage_of_task, n_stages)
    rng = np.random.default_rng(1)
    for _ in range(5):
        r = rng.random((n_stages, len(stage_of_task)))
        m = compute_metrics(r, stage_of_task)
        for name in ("fwt", "nbt", "auc"):
            assert (weights[name] * r).sum() == pytest.approx(getattr(m, name))


def test_nbt_has_no_weights_when_undefined():
    assert metric_weights([0], 1)["nbt"] is None


def test_a_perfect_cell_still_has_an_interval_below_it():
    runs = [_run(s, [[10, 0, 0, 0], [10, 10, 0, 0], [10, 10, 10, 0], [10, 10, 10, 10]]) for s in range(3)]
    interval = method_interval(runs, metric_weights(SQUARE, 4)["auc"], draws=2000)
    # the observed rate is the top of the interval; below it, what 10/10 episodes cannot rule out
    assert interval.mean == interval.high == 1.0 and 0.85 < interval.low < 0.97


def test_interval_widens_with_episode_noise_and_covers_the_mean():
    half = [[5, 0, 0, 0], [5, 5, 0, 0], [5, 5, 5, 0], [5, 5, 5, 5]]
    w = metric_weights(SQUARE, 4)["fwt"]
    few = method_interval([_run(s, half) for s in range(3)], w, draws=4000)
    many = method_interval(
        [_run(s, [[2 * x for x in row] for row in half], 20) for s in range(3)], w, draws=4000
    )
    assert few.low < 0.5 < few.high and few.mean == pytest.approx(0.5)
    # FWT averages 4 cells over 3 identical seeds, each cell binomial at 7/14 over 10 episodes
    assert (few.high - few.low) / 2 == pytest.approx(1.96 * math.sqrt(0.25 / 10 / 4 / 3), rel=0.1)
    assert many.high - many.low < few.high - few.low


def test_paired_difference_resolves_a_large_gap_and_not_a_tiny_one():
    good = [[9, 0, 0, 0], [9, 9, 0, 0], [9, 9, 9, 0], [9, 9, 9, 9]]
    bad = [[9, 0, 0, 0], [1, 9, 0, 0], [1, 1, 9, 0], [1, 1, 1, 9]]
    w = metric_weights(SQUARE, 4)["auc"]
    a = [_run(s, good) for s in range(3)]
    b = [_run(s, bad) for s in range(3)]
    diff = paired_difference(a, b, w, w, draws=2000)
    assert diff is not None and diff.seeds == (0, 1, 2) and diff.episodes_per_cell == 10
    assert diff.interval.excludes_zero() and diff.interval.low > 0

    nudged = [[9, 0, 0, 0], [8, 9, 0, 0], [9, 9, 9, 0], [9, 9, 9, 9]]
    close = paired_difference(a, [_run(s, nudged) for s in range(3)], w, w, draws=2000)
    assert close is not None and not close.interval.excludes_zero()
    # the observed difference is 1/10 of one of 10 AUC cells over 4 tasks: more episodes or seeds resolve it
    resolution = close.resolution()
    assert resolution is not None and resolution.seeds > 3 and resolution.episodes > 10


def test_paired_difference_pairs_by_seed_and_needs_a_common_one():
    w = metric_weights(SQUARE, 4)["fwt"]
    full = [[10, 0, 0, 0], [10, 10, 0, 0], [10, 10, 10, 0], [10, 10, 10, 10]]
    assert paired_difference([_run(0, full)], [_run(1, full)], w, w) is None
    same = paired_difference([_run(0, full), _run(1, full)], [_run(1, full)], w, w, draws=100)
    assert same is not None and same.seeds == (1,) and same.interval.mean == 0 and same.resolution() is None


def test_resolution_says_no_episode_count_suffices_when_seeds_disagree():
    w = metric_weights(SQUARE, 4)["fwt"]
    zero = [[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0]]
    full = [[10, 0, 0, 0], [10, 10, 0, 0], [10, 10, 10, 0], [10, 10, 10, 10]]
    # per-seed differences +1, -1, +1: a mean of 1/3 against a seed spread of sd 1.15
    a = [_run(0, full), _run(1, zero), _run(2, full)]
    b = [_run(0, zero), _run(1, full), _run(2, zero)]
    diff = paired_difference(a, b, w, w, draws=500)
    assert diff is not None and (resolution := diff.resolution()) is not None
    assert resolution.episodes is None and resolution.seeds == math.ceil(1.959964**2 * 4 / 3 / (1 / 9))
    # against a threshold it is further from, fewer seeds do
    assert diff.resolution(threshold=-1.0).seeds < resolution.seeds
