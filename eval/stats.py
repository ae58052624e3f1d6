"""Uncertainty of FWT / NBT / AUC: 95% intervals over seeds and episodes, paired method differences, and the
number of seeds or episodes that would resolve a difference (docs/statistics.md).

Every metric is a fixed linear combination of the success matrix's cells (``eval.metrics``): ``metric = sum_c
w_c r_c``. The weights come from ``compute_metrics`` itself, applied to one-hot matrices, so the formulas stay
the tested ones.

The interval is a two-level percentile bootstrap: each draw resamples the seeds with replacement, then, in
each drawn run, resamples every cell's ``n`` episodes, and takes the mean metric over the drawn runs. A cell
with ``k`` successes is resampled as ``k* ~ Binomial(n, p~)`` at the Agresti-Coull rate ``p~ = (k + 2) / (n +
4)``, shifted to centre on the observed ``k / n`` (plain resampling at ``k / n`` would give a cell at 0/n or n/n
no uncertainty at all). The interval is then clipped to the values the metric can take. A paired difference
(method A minus method B on the same seeds) draws the seeds once for both, and each method's cells
independently.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from eval.metrics import compute_metrics

METRIC_NAMES = ("fwt", "nbt", "auc")
DRAWS = 10_000
Z95 = 1.959964  # two-sided 95% quantile of the standard normal
BOOTSTRAP_SEED = 0  # fixed: a report rebuilt from the same runs gives the same intervals


@dataclass(frozen=True)
class RunCounts:
    """One evaluated run's successes and episodes per cell [stages x tasks] (episodes 0: not evaluated)."""

    seed: int
    successes: np.ndarray
    episodes: np.ndarray

    @property
    def rates(self) -> np.ndarray:
        return _per_episode(self.successes, self.episodes)

    def episodes_per_cell(self, weights: np.ndarray) -> int:
        """The most common episode count among the cells ``weights`` uses."""
        used = self.episodes[weights != 0].astype(int)
        values, counts = np.unique(used, return_counts=True)
        return int(values[np.argmax(counts)])


@dataclass(frozen=True)
class Interval:
    """A point estimate and its 95% interval, in the metric's units."""

    mean: float
    low: float
    high: float

    def excludes_zero(self) -> bool:
        return self.low > 0 or self.high < 0


@dataclass(frozen=True)
class Resolution:
    """What would make a difference's 95% interval exclude a threshold, from the observed variance (normal
    approximation): ``seeds`` at the current episodes per cell, ``episodes`` per cell at the current seeds
    (None: no episode count suffices, the seed-to-seed spread alone is too wide)."""

    seeds: int
    episodes: int | None
    seed_sd: float  # spread of the per-seed difference beyond its episode noise
    episode_sd: float  # one seed's episode noise in the difference


@dataclass(frozen=True)
class Difference:
    """Method A minus method B on their common seeds: the interval, and what it rests on."""

    interval: Interval
    seeds: tuple[int, ...]
    episodes_per_cell: int
    per_seed: tuple[float, ...]  # each seed's difference
    episode_var: tuple[float, ...]  # each seed's difference's variance from its episodes alone

    def resolution(self, threshold: float = 0.0) -> Resolution | None:
        """Plug-in sample sizes for the interval to exclude ``threshold`` (None when the observed mean is at
        it: no sample size resolves that). The variance of a mean over S seeds at E episodes per cell is
        ``(seed_var + episode_var * E0 / E) / S``; solve ``Z95 * sd < |mean - threshold|`` for S, then E."""
        gap = float(np.mean(self.per_seed)) - threshold
        if gap == 0:
            return None
        target = (gap / Z95) ** 2  # the largest variance of the mean that excludes the threshold
        noise = float(np.mean(self.episode_var))
        spread = float(np.var(self.per_seed, ddof=1)) if len(self.per_seed) > 1 else 0.0
        seed_var = max(0.0, spread - noise)
        seeds = max(1, math.ceil((seed_var + noise) / target))
        room = len(self.per_seed) * target - seed_var  # what episode noise may take at the current seeds
        episodes = max(1, math.ceil(self.episodes_per_cell * noise / room)) if room > 0 else None
        return Resolution(seeds, episodes, math.sqrt(seed_var), math.sqrt(noise))


def _per_episode(values: np.ndarray, episodes: np.ndarray) -> np.ndarray:
    """``values / episodes`` per cell; 0 where a cell has no episode (it carries no weight)."""
    return np.divide(values, episodes, out=np.zeros(np.shape(episodes)), where=episodes > 0)


def metric_weights(stage_of_task: Sequence[int], n_stages: int) -> dict[str, np.ndarray | None]:
    """``{metric: w}`` with ``metric(r) = sum(w * r)`` for every success matrix ``r`` [n_stages x tasks];
    None for NBT when no task has a later stage (undefined)."""
    n_tasks = len(stage_of_task)
    zero = np.zeros((n_stages, n_tasks))
    weights = {name: np.zeros((n_stages, n_tasks)) for name in METRIC_NAMES}
    for j, s in enumerate(stage_of_task):
        for i in range(s, n_stages):  # the cells the metrics read: a task's own stage and every later one
            unit = zero.copy()
            unit[i, j] = 1.0
            m = compute_metrics(unit, stage_of_task)
            for name in METRIC_NAMES:
                weights[name][i, j] = getattr(m, name)
    nbt_defined = not math.isnan(compute_metrics(zero, stage_of_task).nbt)
    return {**weights, "nbt": weights["nbt"] if nbt_defined else None}


def _draw_means(
    runs: Sequence[RunCounts], weights: np.ndarray, picks: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """The mean metric over the runs ``picks`` [draws x seeds] names, each cell's episodes resampled (cells
    without episodes carry no weight)."""
    k = np.stack([r.successes for r in runs])[picks]
    n = np.stack([r.episodes for r in runs])[picks]
    adjusted = (k + 2) / (n + 4)
    rates = _per_episode(k, n) + (_per_episode(rng.binomial(n, adjusted), n) - adjusted)
    return (rates * weights).sum(axis=(-2, -1)).mean(axis=1)


def _range(weights: np.ndarray) -> tuple[float, float]:
    """The least and greatest value of ``sum(weights * r)`` over success matrices ``r`` in [0, 1]."""
    return float(np.minimum(weights, 0).sum()), float(np.maximum(weights, 0).sum())


def _percentile_interval(mean: float, draws: np.ndarray, bounds: tuple[float, float]) -> Interval:
    low, high = np.clip(np.percentile(draws, [2.5, 97.5]), *bounds)
    return Interval(mean, float(low), float(high))


def method_interval(runs: Sequence[RunCounts], weights: np.ndarray, draws: int = DRAWS) -> Interval:
    """Mean of the metric over ``runs`` (one per seed) with its two-level bootstrap 95% interval."""
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    mean = float(np.mean([(r.rates * weights).sum() for r in runs]))
    picks = rng.integers(len(runs), size=(draws, len(runs)))
    return _percentile_interval(mean, _draw_means(runs, weights, picks, rng), _range(weights))


def paired_difference(
    runs_a: Sequence[RunCounts],
    runs_b: Sequence[RunCounts],
    weights_a: np.ndarray,
    weights_b: np.ndarray,
    draws: int = DRAWS,
) -> Difference | None:
    """A minus B on the seeds both have (None without one), with its bootstrap interval."""
    by_seed_a, by_seed_b = {r.seed: r for r in runs_a}, {r.seed: r for r in runs_b}
    seeds = tuple(sorted(set(by_seed_a) & set(by_seed_b)))
    if not seeds:
        return None
    a, b = [by_seed_a[s] for s in seeds], [by_seed_b[s] for s in seeds]
    per_seed = np.array(
        [(x.rates * weights_a).sum() - (y.rates * weights_b).sum() for x, y in zip(a, b, strict=True)]
    )
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    picks = rng.integers(len(seeds), size=(draws, len(seeds)))
    draws_diff = _draw_means(a, weights_a, picks, rng) - _draw_means(b, weights_b, picks, rng)
    (low_a, high_a), (low_b, high_b) = _range(weights_a), _range(weights_b)
    interval = _percentile_interval(float(per_seed.mean()), draws_diff, (low_a - high_b, high_a - low_b))
    episode_var = [
        _episode_variance(x, weights_a) + _episode_variance(y, weights_b) for x, y in zip(a, b, strict=True)
    ]
    episodes = a[0].episodes_per_cell(weights_a)
    return Difference(interval, seeds, episodes, tuple(per_seed.tolist()), tuple(episode_var))


def _episode_variance(run: RunCounts, weights: np.ndarray) -> float:
    """Variance of one run's metric from its episodes alone, each cell binomial at its Agresti-Coull rate."""
    adjusted = (run.successes + 2) / (run.episodes + 4)
    cell = _per_episode(adjusted * (1 - adjusted), run.episodes)
    return float((weights**2 * cell).sum())
