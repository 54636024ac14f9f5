"""Statistics over training seeds: the spread (ddof=1), the interquartile mean with a stratified-bootstrap
95% confidence interval, and the probability of improvement (rliable, Agarwal et al., NeurIPS 2021).

The point estimates are rliable's own (``rliable.metrics.aggregate_iqm``,
``rliable.metrics.probability_of_improvement``). The bootstrap is
``rliable.library.get_interval_estimates``'s (percentile intervals; per resample, each method's seeds
drawn with replacement, those of the two methods of a probability of improvement independently), with
one difference: the resamples come from a ``numpy.random.RandomState(seed)`` of this module's, drawn
in the library's order, so that the intervals are the library's after ``np.random.seed(seed)``. The
library itself is not called: its resamples come from NumPy's global generator whatever
``random_state`` it is given, and it imports ``arch``, whose releases that rliable 1.2 accepts
(``<8``) do not import beside pandas 3 (arch 7.2 with pandas 3.1: ``deprecate_kwarg()`` changed).

A cell's values are per-seed means; NaN (a condition a seed did not evaluate) is left out. With
fewer than four seeds the IQM trims nothing: it is the mean.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.stats
from numpy.typing import ArrayLike
from rliable import metrics

#: Bootstrap resamples, the generator's seed, and the confidence of the intervals.
REPS = 2000
SEED = 0
CONFIDENCE = 0.95


@dataclass(frozen=True)
class Interval:
    """A point estimate with the bounds of its bootstrap confidence interval."""

    estimate: float
    low: float
    high: float


def finite(values: ArrayLike) -> np.ndarray:
    """The values as a 1-D float array, NaNs left out."""
    array = np.asarray(values, dtype=float).ravel()
    return array[~np.isnan(array)]


def spread(values: ArrayLike) -> float | None:
    """The std over seeds with ddof=1; ``None`` for fewer than two seeds (it is not defined)."""
    array = finite(values)
    return float(np.std(array, ddof=1)) if array.size > 1 else None


def format_spread(values: ArrayLike, digits: int = 1) -> str:
    """:func:`spread` with ``digits`` decimals, ``-`` for fewer than two seeds."""
    value = spread(values)
    return "-" if value is None else f"{value:.{digits}f}"


def _draws(rng: np.random.RandomState, sizes: tuple[int, ...], reps: int) -> list[np.ndarray]:
    """Per method of ``sizes`` seeds, ``(reps, size)`` indices drawn with replacement in rliable's order (per
    resample, each method's ``choice(size, (size, 1))`` in turn, which is ``randint(0, size, size)``)."""
    if len(set(sizes)) == 1:  # one bound: the same stream in one call
        block = rng.randint(0, sizes[0], (reps, len(sizes), sizes[0]))
        return [block[:, i] for i in range(len(sizes))]
    draws = [[rng.randint(0, size, size) for size in sizes] for _ in range(reps)]
    return [np.stack(column) for column in zip(*draws, strict=True)]


def _percentiles(statistics: np.ndarray) -> tuple[float, float]:
    tail = 100 * (1 - CONFIDENCE) / 2
    low, high = np.percentile(statistics, [tail, 100 - tail])
    return float(low), float(high)


def iqm(values: ArrayLike, reps: int = REPS, seed: int = SEED) -> Interval | None:
    """The interquartile mean over seeds with its 95% bootstrap interval; ``None`` without a value."""
    array = finite(values)
    if not array.size:
        return None
    (indices,) = _draws(np.random.RandomState(seed), (array.size,), reps)
    resampled = array[indices]
    statistics = scipy.stats.trim_mean(resampled, proportiontocut=0.25, axis=1)  # aggregate_iqm per resample
    return Interval(float(metrics.aggregate_iqm(array[:, None])), *_percentiles(statistics))


def _improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """P(X > Y) of each row pair, ties counted half: rliable's Mann-Whitney U / (n_x n_y), vectorised."""
    greater = (x[:, :, None] > y[:, None, :]).sum(axis=(1, 2))
    ties = (x[:, :, None] == y[:, None, :]).sum(axis=(1, 2))
    return (greater + 0.5 * ties) / (x.shape[1] * y.shape[1])


def probability_of_improvement(x: ArrayLike, y: ArrayLike, reps: int = REPS, seed: int = SEED) -> Interval | None:
    """P(a seed's X > a seed's Y), over every pair of seeds (unpaired), with its 95% bootstrap interval;
    ``None`` where either side has no value."""
    a, b = finite(x), finite(y)
    if not a.size or not b.size:
        return None
    x_indices, y_indices = _draws(np.random.RandomState(seed), (a.size, b.size), reps)
    resampled_a, resampled_b = a[x_indices], b[y_indices]
    estimate = float(metrics.probability_of_improvement(a[:, None], b[:, None]))
    return Interval(estimate, *_percentiles(_improvement(resampled_a, resampled_b)))


def format_interval(interval: Interval | None, digits: int = 1) -> tuple[str, str]:
    """``(estimate, "[low, high]")`` with ``digits`` decimals, ``("-", "-")`` for ``None``."""
    if interval is None:
        return "-", "-"
    return f"{interval.estimate:.{digits}f}", f"[{interval.low:.{digits}f}, {interval.high:.{digits}f}]"
