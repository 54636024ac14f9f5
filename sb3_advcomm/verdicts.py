"""The protocol's verdict on a claim "larger cell > smaller cell": unpaired and paired by episode seed.

Both rules are "the gap exceeds two standard errors": ``holds`` if ``gap > 2 SE``, ``reversed`` if
``gap < -2 SE``, else ``within noise`` (:data:`VERDICTS`). They differ in the standard error:

- **unpaired** (:func:`unpaired_verdict`, the rule fixed before the committed runs and used by
  ``scripts/collect_results.py``'s ``verdict``): the gap of the two 100-episode means, with
  ``SE = hypot(SE_larger, SE_smaller)``, each condition's ``SE = std / sqrt(n)`` (the population std
  of ``evaluation.csv``);
- **paired** (:func:`paired_verdict`): every condition of the protocol plays the same episode seeds
  (``zoo.evaluate``: episode ``e`` uses ``seed + e``), so the two conditions' returns are paired
  episode by episode, in one run (links on against cut) or across two runs evaluated on the same
  seeds (phase 3's team against phase 2's). The gap is the mean of the per-episode differences
  ``d_e = x_e - y_e`` (equal to the gap of the means), ``SE = std(d, ddof=1) / sqrt(n)``. Where the
  two conditions' episodes correlate (the same layout is easy or hard for both) this SE is smaller;
  where they are independent it is about the unpaired one.

A group's episode return is the mean over its active agents of their summed rewards
(``sb3_advcomm.evaluation``); ``zoo.evaluate`` saves the rewards (``<stem>_rewards.npz``: per
condition ``(episodes, T, N)``) without saying which agents are active or self-interested, so
:func:`match_group_returns` finds the grouping that reproduces the run's ``evaluation.csv`` exactly.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from sb3_advcomm.roles import role_means

#: The verdicts of both rules, in this order wherever they are tallied.
VERDICTS = ("holds", "within noise", "reversed")
#: A claim's paired verdict where a cell's per-episode returns are missing.
NO_EPISODES = "n/a (no per-episode returns)"
#: A claim's paired verdict where the saved rewards do not reproduce the evaluation's means and stds.
MISMATCHED_EPISODES = "n/a (per-episode returns do not match the evaluation)"
#: The two groups of the protocol's cells.
GROUPS = ("cooperative", "self_interested")


def judge(gap: float, standard_error: float) -> str:
    """``holds`` if ``gap > 2 SE``, ``reversed`` if ``gap < -2 SE``, else ``within noise``."""
    error = 2 * standard_error
    return "holds" if gap > error else "reversed" if gap < -error else "within noise"


def unpaired_verdict(larger: tuple[float, float], smaller: tuple[float, float]) -> str:
    """The unpaired rule on two cells given as ``(mean, standard error of the mean)``:
    ``SE = hypot(SE_larger, SE_smaller)``."""
    return judge(larger[0] - smaller[0], float(np.hypot(larger[1], smaller[1])))


@dataclass(frozen=True)
class PairedComparison:
    """The paired rule on one claim: the mean per-episode difference, its standard error, the verdict."""

    gap: float
    standard_error: float
    n_episodes: int
    verdict: str

    @property
    def threshold(self) -> float:
        """Two standard errors: the gap must exceed it (or fall below minus it)."""
        return 2 * self.standard_error


def _episodes(values: ArrayLike, name: str) -> np.ndarray:
    """``values`` as a 1-D float array of finite per-episode returns, else ``ValueError`` naming ``name``."""
    array = np.asarray(values, dtype=np.float64)
    if array.ndim != 1:
        raise ValueError(
            f"{name} must be a 1-D array of per-episode returns (one group, one condition), got shape {array.shape}"
        )
    if not np.isfinite(array).all():
        raise ValueError(f"{name} must hold finite returns, got {int((~np.isfinite(array)).sum())} NaN or inf")
    return array


def paired_comparison(larger: ArrayLike, smaller: ArrayLike) -> PairedComparison:
    """The paired rule on claim ``larger > smaller``, episode ``e`` of one against episode ``e`` of the other.

    ``larger`` and ``smaller`` are ``(episodes,)`` group returns of the same episode seeds, in the
    same order. With ``d = larger - smaller``: ``gap = mean(d)``, ``SE = std(d, ddof=1) / sqrt(n)``,
    and the verdict of :func:`judge`. Raises ``ValueError`` for arrays that are not 1-D, hold NaN,
    differ in length or have fewer than two episodes (no standard error).
    """
    x, y = _episodes(larger, "larger"), _episodes(smaller, "smaller")
    if x.size != y.size:
        raise ValueError(
            "larger and smaller must hold the same episodes (paired by episode seed), "
            f"got {x.size} episodes in larger and {y.size} in smaller"
        )
    if x.size < 2:
        raise ValueError(f"larger and smaller need at least 2 episodes for a standard error, got {x.size}")
    differences = x - y
    gap = float(differences.mean())
    error = float(differences.std(ddof=1) / np.sqrt(differences.size))
    return PairedComparison(gap, error, int(differences.size), judge(gap, error))


def paired_verdict(larger: ArrayLike, smaller: ArrayLike) -> str:
    """The verdict of :func:`paired_comparison`: ``holds``, ``within noise`` or ``reversed``."""
    return paired_comparison(larger, smaller).verdict


def _groupings(returns: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """Candidate ``(n_self_interested, active)`` of ``(episodes, N)`` returns: every role split, with every
    agent active or with the agents that earned nothing in any episode inactive (an inactive slot's
    rewards are zero)."""
    n_agents = returns.shape[-1]
    everyone = np.ones(n_agents, dtype=bool)
    earning = (returns != 0).any(axis=0)
    masks = [everyone] if earning.all() or not earning.any() else [everyone, earning]
    return [(k, mask) for k in range(n_agents) for mask in masks]


def match_group_returns(
    rewards: Mapping[str, np.ndarray], summary: Mapping[tuple[str, str], tuple[float, float, int]]
) -> dict[tuple[str, str], np.ndarray]:
    """Per ``(condition, group)`` of ``summary`` the ``(episodes,)`` group returns of ``rewards``.

    ``rewards`` maps a condition to its ``(episodes, T, N)`` rewards (a ``<stem>_rewards.npz``);
    ``summary`` maps ``(condition, group)`` to ``(mean, std, n_episodes)`` of the same evaluation
    (its ``<stem>.csv``: population std). A cell is kept where exactly one grouping (the number of
    self-interested agents, which agents are active) gives returns whose mean, std and count are the
    summary's: the rewards are then those of the evaluation the summary describes. Cells without
    rewards, or that no grouping (or two different ones) reproduces, are left out.
    """
    out = {}
    for (condition, group), (mean, std, n_episodes) in summary.items():
        if condition not in rewards or group not in GROUPS:
            continue
        per_step = np.asarray(rewards[condition])
        if per_step.ndim != 3 or per_step.shape[0] != n_episodes:
            continue
        returns = per_step.sum(axis=1)  # as ConditionResult.group_returns sums them
        found: list[np.ndarray] = []
        for n_self_interested, active in _groupings(returns):
            if group == "self_interested" and n_self_interested == 0:
                continue
            candidate = role_means(returns, active, n_self_interested)[group]
            if np.isnan(candidate).any():
                continue
            same = np.isclose(candidate.mean(), mean, rtol=1e-9, atol=1e-9)
            same = same and np.isclose(candidate.std(), std, rtol=1e-9, atol=1e-9)
            if same and not any(np.array_equal(candidate, other) for other in found):
                found.append(candidate)
        if len(found) == 1:
            out[condition, group] = found[0]
    return out
