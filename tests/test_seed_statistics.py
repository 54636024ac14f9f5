"""scripts/seed_statistics.py: the spread, the IQM and the probability of improvement over seeds."""

from __future__ import annotations

import math

import numpy as np
import pytest


@pytest.fixture
def stats(monkeypatch):
    monkeypatch.syspath_prepend("scripts")
    import seed_statistics

    return seed_statistics


def test_the_spread_over_seeds_has_ddof_1_and_none_for_one_seed(stats) -> None:
    assert stats.spread([1.0, 2.0, 3.0]) == 1.0  # not 0.816 (ddof=0)
    assert stats.spread([1.0, np.nan, 3.0]) == pytest.approx(math.sqrt(2))  # a missing cell is left out
    assert stats.spread([5.0]) is None and stats.spread([]) is None
    assert stats.format_spread([1.0, 2.0, 3.0]) == "1.0" and stats.format_spread([5.0]) == "-"


def test_the_iqm_trims_a_quarter_each_side_and_its_interval_contains_it(stats) -> None:
    values = [8.0, 1.0, 7.0, 2.0, 6.0, 3.0, 5.0, 4.0]
    interval = stats.iqm(values)
    assert interval.estimate == 4.5  # the mean of 3, 4, 5, 6
    assert interval.low <= interval.estimate <= interval.high and interval.low < interval.high
    assert stats.iqm([1.0, 2.0, 6.0]).estimate == 3.0  # fewer than four seeds: nothing trimmed
    assert stats.iqm([2.0]) == stats.Interval(2.0, 2.0, 2.0)
    assert stats.iqm([np.nan]) is None
    assert stats.format_interval(interval) == ("4.5", f"[{interval.low:.1f}, {interval.high:.1f}]")
    assert stats.format_interval(None) == ("-", "-")


def test_the_bootstrap_is_reproducible_with_its_seed(stats) -> None:
    values, other = np.random.default_rng(1).normal(size=9), np.random.default_rng(2).normal(size=7)
    assert stats.iqm(values, seed=3) == stats.iqm(values, seed=3)
    assert stats.iqm(values, seed=3) != stats.iqm(values, seed=4)
    pair = stats.probability_of_improvement(values, other, seed=3)
    assert pair == stats.probability_of_improvement(values, other, seed=3)
    assert pair.low <= pair.estimate <= pair.high


def test_the_probability_of_improvement_on_known_seeds(stats) -> None:
    assert stats.probability_of_improvement([4.0, 5.0, 6.0], [1.0, 2.0, 3.0]) == stats.Interval(1.0, 1.0, 1.0)
    assert stats.probability_of_improvement([1.0, 2.0, 3.0], [4.0, 5.0, 6.0]).estimate == 0.0
    assert stats.probability_of_improvement([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]).estimate == 0.5
    assert stats.probability_of_improvement([2.0, 2.0], [2.0]).estimate == 0.5  # ties count half
    assert stats.probability_of_improvement([3.0, 1.0], [2.0, 2.0]).estimate == 0.5
    assert stats.probability_of_improvement([], [1.0]) is None


def test_the_vectorised_improvement_is_rliables(stats) -> None:
    from rliable import metrics

    rng = np.random.default_rng(0)
    x, y = rng.integers(0, 4, size=(50, 3)).astype(float), rng.integers(0, 4, size=(50, 4)).astype(float)
    expected = [metrics.probability_of_improvement(a[:, None], b[:, None]) for a, b in zip(x, y, strict=True)]
    assert stats._improvement(x, y).tolist() == expected


@pytest.mark.parametrize("sizes", [(3,), (3, 3), (4, 3)])
def test_the_resamples_are_drawn_as_rliables_bootstrap_draws_them(stats, sizes: tuple[int, ...]) -> None:
    """Per resample, each method's ``choice(size, (size, 1), replace=True)`` in turn from one generator."""
    rng = np.random.RandomState(5)
    expected = [[rng.choice(size, (size, 1), replace=True)[:, 0] for size in sizes] for _ in range(20)]
    drawn = stats._draws(np.random.RandomState(5), sizes, 20)
    for i in range(len(sizes)):
        assert np.array_equal(drawn[i], np.stack([row[i] for row in expected]))


def test_the_intervals_are_those_of_rliables_library_after_np_random_seed(stats) -> None:
    try:
        from rliable import library, metrics
    except Exception as error:  # arch < 8 (rliable 1.2's pin) does not import beside pandas 3
        pytest.skip(f"rliable.library does not import here: {error}")
    values, other = np.random.default_rng(1).normal(size=6), np.random.default_rng(2).normal(size=5)
    np.random.seed(7)
    _, intervals = library.get_interval_estimates(
        {"x": values[:, None]}, lambda scores: np.array([metrics.aggregate_iqm(scores)]), reps=300
    )
    interval = stats.iqm(values, reps=300, seed=7)
    assert (interval.low, interval.high) == tuple(intervals["x"].ravel())
    np.random.seed(7)
    _, intervals = library.get_interval_estimates(
        {"x": [values[:, None], other[:, None]]}, metrics.probability_of_improvement, reps=300
    )
    interval = stats.probability_of_improvement(values, other, reps=300, seed=7)
    assert (interval.low, interval.high) == tuple(intervals["x"].ravel())
