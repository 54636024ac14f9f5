"""Figures of evaluation results (matplotlib; without a display it falls back to a file backend)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from sb3_advcomm.evaluation import ConditionResult
from sb3_advcomm.sweeps import Sweep

GROUP_COLOURS = {"cooperative": "tab:blue", "self_interested": "tab:red"}
#: Solid with communication, dashed without, dotted for the hand-written baseline.
CONDITION_STYLES = {
    "comms_on": "-",
    "adv_comms_on": "-",
    "comms_off": "--",
    "adv_comms_off": "--",
    "adv_sending_off": "-.",
    "adv_receiving_off": (0, (1, 1)),
    "heuristic": ":",
}


def finish(figure, axis, ylabel: str, title: str, path: Path, legend_size: int) -> Path:
    """Label, grid and legend ``axis``, save ``figure`` to ``path`` (120 dpi) and close it."""
    axis.set_ylabel(ylabel)
    axis.set_title(title)
    axis.grid(alpha=0.3)
    axis.legend(fontsize=legend_size)
    figure.tight_layout()
    path = Path(path)
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def plot_cumulative_rewards(results: Mapping[str, ConditionResult], path: Path, title: str = "") -> Path:
    """Cumulative reward per agent of each group over the episode: mean and a 1-sigma band.

    The paper's second column: one curve per (condition, group), solid with communication,
    dashed without.
    """
    figure, axis = plt.subplots(figsize=(6.4, 4.0))
    for condition, result in results.items():
        roles = np.arange(result.rewards.shape[2]) < result.n_self_interested
        for group, members in (("cooperative", ~roles), ("self_interested", roles)):
            members = members & result.active
            if not members.any():
                continue
            curve = result.rewards[:, :, members].mean(axis=2).cumsum(axis=1)  # (episodes, T)
            mean, std = curve.mean(axis=0), curve.std(axis=0)
            steps = np.arange(1, mean.size + 1)
            colour = GROUP_COLOURS[group]
            style = CONDITION_STYLES.get(condition, "-")
            axis.plot(steps, mean, linestyle=style, color=colour, label=f"{group}, {condition}")
            axis.fill_between(steps, mean - std, mean + std, color=colour, alpha=0.12, linewidth=0)
    axis.set_xlabel("time step")
    return finish(figure, axis, "cumulative reward per agent", title, path, legend_size=8)


#: Perturbation levels on the x axis of a sweep.
SWEEP_AXIS = {
    "link_drop": "probability a link is dropped",
    "message_noise": "noise std (x the clean messages' std)",
    "faulty_fraction": "fraction of the team sending faulty messages",
}


def plot_sweep(sweep: Sweep, path: Path, title: str = "") -> Path:
    """Return per agent of each group against the perturbation's level: mean and a 1-sigma band per
    swept condition; the clean comms-on value (dotted) and ``comms_off`` (dashed) as reference lines."""
    figure, axis = plt.subplots(figsize=(6.4, 4.0))
    levels = np.asarray(sweep.levels)
    order = np.argsort(levels)
    for condition in sweep.clean:
        for group in sweep.clean[condition].group_returns():
            returns = [sweep.results[level][condition].group_returns()[group] for level in sweep.levels]
            mean = np.array([r.mean() for r in returns])[order]
            std = np.array([r.std() for r in returns])[order]
            colour = GROUP_COLOURS[group]
            style = "o-" if condition in ("comms_on", "adv_comms_on") else "s--"
            axis.plot(levels[order], mean, style, color=colour, label=f"{group}, {condition}")
            axis.fill_between(levels[order], mean - std, mean + std, color=colour, alpha=0.1, linewidth=0)
    on = next((c for c in ("comms_on", "adv_comms_on") if c in sweep.clean), None)
    for group, returns in sweep.off.group_returns().items():
        colour = GROUP_COLOURS[group]
        if on is not None and group in sweep.clean[on].group_returns():
            clean = float(sweep.clean[on].group_returns()[group].mean())
            axis.axhline(clean, color=colour, linestyle=":", linewidth=1, label=f"{group}, {on} (clean)")
        axis.axhline(
            float(returns.mean()), color=colour, linestyle="--", linewidth=1, alpha=0.6, label=f"{group}, comms_off"
        )
    label = SWEEP_AXIS.get(sweep.name, sweep.name)
    axis.set_xlabel(label + (f" ({sweep.faulty})" if sweep.faulty else ""))
    return finish(figure, axis, "return per agent", title, path, legend_size=7)
