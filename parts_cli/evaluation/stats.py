"""Confidence intervals for the evaluation figures.

- Rates (full-task success, per-stage and per-bottleneck success): the Wilson score
  interval, which stays inside [0, 1] and is sensible at 0/n and n/n, where the normal
  approximation collapses to a point.
- Progress (a mean of per-episode scores in [0, 1]): a percentile bootstrap of the mean,
  seeded, so the same episodes always give the same interval.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

Z_95 = 1.959963984540054  # two-sided 95% normal quantile
BOOTSTRAP_RESAMPLES = 10_000


def wilson_interval(successes: int, trials: int, z: float = Z_95) -> tuple[float, float]:
    """95% Wilson score interval of a binomial rate; (0, 1) when there are no trials."""
    if trials < 0 or successes < 0 or successes > trials:
        raise ValueError(
            f"wilson_interval: need 0 <= successes <= trials, got {successes}/{trials}"
        )
    if trials == 0:
        return (0.0, 1.0)
    rate = successes / trials
    z2 = z * z
    denominator = 1.0 + z2 / trials
    centre = (rate + z2 / (2 * trials)) / denominator
    half = z * math.sqrt(rate * (1.0 - rate) / trials + z2 / (4 * trials * trials)) / denominator
    low, high = max(0.0, centre - half), min(1.0, centre + half)
    # At 0/n and n/n the bound on that side is exact (rounding can leave 1e-17 either way).
    if successes == 0:
        low = 0.0
    if successes == trials:
        high = 1.0
    return (low, high)


def bootstrap_mean_interval(
    values: Sequence[float],
    seed: int = 0,
    resamples: int = BOOTSTRAP_RESAMPLES,
    level: float = 0.95,
) -> tuple[float, float]:
    """Percentile-bootstrap interval of the mean of `values` (seeded; a point when all equal)."""
    data = np.asarray(values, dtype=np.float64)
    if data.size == 0:
        raise ValueError("bootstrap_mean_interval: no values")
    if np.all(data == data[0]):
        return (float(data[0]), float(data[0]))
    rng = np.random.default_rng(seed)
    rows = rng.integers(0, data.size, size=(resamples, data.size))
    means = data[rows].mean(axis=1)  # (resamples,)
    tail = (1.0 - level) / 2.0
    low, high = np.quantile(means, [tail, 1.0 - tail])
    return (float(low), float(high))


def mean_and_spread(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for a single value) across training seeds."""
    data = np.asarray(values, dtype=np.float64)
    if data.size == 0:
        raise ValueError("mean_and_spread: no values")
    spread = float(data.std(ddof=1)) if data.size > 1 else 0.0
    return float(data.mean()), spread
