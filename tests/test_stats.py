"""Wilson and bootstrap intervals: edge cases and known values."""

from __future__ import annotations

import math

import pytest

from parts_cli.evaluation.stats import bootstrap_mean_interval, mean_and_spread, wilson_interval


def test_wilson_known_value() -> None:
    # 10/20: centre 0.5, half-width 1.96 * sqrt(.25/20 + 1.96^2/1600) / (1 + 1.96^2/20)
    low, high = wilson_interval(10, 20)
    assert low == pytest.approx(0.2993, abs=1e-3)
    assert high == pytest.approx(0.7007, abs=1e-3)


def test_wilson_edges_are_exact_and_inside_unit_interval() -> None:
    assert wilson_interval(0, 20)[0] == 0.0
    assert 0.0 < wilson_interval(0, 20)[1] < 0.2
    assert wilson_interval(20, 20)[1] == 1.0
    assert 0.8 < wilson_interval(20, 20)[0] < 1.0
    assert wilson_interval(0, 0) == (0.0, 1.0)
    for successes in range(0, 8):
        low, high = wilson_interval(successes, 7)
        assert 0.0 <= low <= successes / 7 <= high <= 1.0


def test_wilson_one_trial_and_bad_input() -> None:
    low, high = wilson_interval(1, 1)
    assert high == 1.0 and low == pytest.approx(1 / (1 + 1.959963984540054**2))
    for successes, trials in ((3, 2), (-1, 2), (0, -1), (-2, -1)):
        with pytest.raises(ValueError, match="need 0 <= successes <= trials"):
            wilson_interval(successes, trials)


def test_bootstrap_is_seeded_and_brackets_the_mean() -> None:
    values = [0.1, 0.4, 0.5, 0.7, 0.9, 0.3, 0.6, 1.0]
    first = bootstrap_mean_interval(values, seed=3)
    assert first == bootstrap_mean_interval(values, seed=3)
    mean = sum(values) / len(values)
    assert first[0] < mean < first[1]
    assert first[0] >= 0.0 and first[1] <= 1.0
    other = bootstrap_mean_interval(values, seed=4)  # the seed really draws the resamples
    assert other != first and other[0] < mean < other[1]


def test_bootstrap_constant_values_give_a_point() -> None:
    assert bootstrap_mean_interval([0.6] * 5) == (0.6, 0.6)
    with pytest.raises(ValueError):
        bootstrap_mean_interval([])


def test_mean_and_spread() -> None:
    assert mean_and_spread([0.5]) == (0.5, 0.0)
    mean, spread = mean_and_spread([0.2, 0.4, 0.6])
    assert mean == pytest.approx(0.4) and spread == pytest.approx(0.2)
    assert not math.isnan(spread)
