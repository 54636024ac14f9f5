"""Robustness sweeps: the evaluation protocol at each level of a perturbation (docs/robustness.md).

For every condition of a run in which somebody talks (``comms_on``, ``adv_comms_on``,
``adv_comms_off``), the sweep runs the clean protocol once (recording the clean messages'
statistics that ``message_noise`` and random faulty messages are scaled by), then the protocol
under the perturbation at each level; ``comms_off`` (every link cut) is run once as the reference
floor, which no perturbation of received messages can change. Every run draws its actions from
torch's generator reseeded with ``seed`` (``evaluation.run_condition``), so the levels share their
action noise as they share their layouts, and the level-0 row is exactly the clean protocol, the
numbers ``zoo.evaluate`` writes to ``evaluation.csv``.
"""

from __future__ import annotations

import csv
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sb3_advcomm.evaluation import CERTIFICATE_COLUMNS, ConditionResult, phase_env_kwargs, run_condition, summary_rows
from sb3_advcomm.perturbations import FAULTY_KINDS, PERTURBATIONS, Calibration, make_perturbation, needs_stats
from sb3_advcomm.rollouts import Predictor

#: Conditions in which nobody receives a message: sweeping them changes nothing.
SILENT_CONDITIONS = ("comms_off", "heuristic", "informed_heuristic")
#: The reference floor drawn beside every sweep.
REFERENCE_OFF = "comms_off"
SWEEP_COLUMNS = ("level", "condition", "group", "mean", "std", "n_episodes")


@dataclass
class Sweep:
    """One perturbation at several levels: ``results[level][condition]``, the clean runs of the
    swept conditions (``clean``) and of ``comms_off`` (``off``)."""

    name: str
    levels: tuple[float, ...]
    faulty: str | None
    results: dict[float, dict[str, ConditionResult]]
    clean: dict[str, ConditionResult]
    off: ConditionResult

    @property
    def stem(self) -> str:
        """The file name stem: ``sweep_<name>``, with ``_<kind>`` for a faulty kind other than
        ``random`` (so sweeps of several kinds sit side by side)."""
        suffix = f"_{self.faulty}" if self.faulty not in (None, "random") else ""
        return f"sweep_{self.name}{suffix}"

    def rows(self) -> list[dict[str, Any]]:
        """Rows ``level, condition, group, mean, std, n_episodes`` (population std); ``comms_off``
        repeats its one clean run at every level."""
        return [
            {"level": level, **row}
            for level in self.levels
            for row in summary_rows({**self.results[level], REFERENCE_OFF: self.off})
        ]


def swept_conditions(conditions: Iterable[str]) -> list[str]:
    """The conditions in which somebody talks."""
    return [condition for condition in conditions if condition not in SILENT_CONDITIONS]


def run_sweeps(
    policy: Predictor,
    env_id: str,
    conditions: Iterable[str],
    sweeps: Mapping[str, Sequence[float]],
    env_kwargs: Mapping[str, Any] | None = None,
    n_episodes: int = 100,
    seed: int = 0,
    n_envs: int = 16,
    deterministic: bool = False,
    faulty: str = "random",
    progress_bar: bool = False,
) -> dict[str, Sweep]:
    """Each of ``sweeps`` (``{name: levels}``, names from ``PERTURBATIONS``) over the conditions of
    ``conditions`` in which somebody talks, on the protocol's episodes (:func:`run_condition`).

    :param faulty: the kind of message a faulty team member sends (``FAULTY_KINDS``)
    """
    for name in sweeps:
        if name not in PERTURBATIONS:
            raise ValueError(f"perturbation must be one of {PERTURBATIONS}, got {name!r}")
    if faulty not in FAULTY_KINDS:
        raise ValueError(f"faulty must be one of {FAULTY_KINDS}, got {faulty!r}")
    swept = swept_conditions(conditions)
    if not swept:
        raise ValueError(f"none of the conditions {list(conditions)} has communication to perturb")
    env_kwargs = phase_env_kwargs(policy, swept, env_kwargs)  # the reference comms_off plays the same agents

    def run(condition: str, perturbation: Any = None) -> ConditionResult:
        return run_condition(
            policy,
            env_id,
            condition,
            env_kwargs,
            n_episodes,
            seed,
            n_envs,
            deterministic,
            progress_bar,
            perturbation=perturbation,
        )

    clean, calibrations = {}, {}
    for condition in swept:
        calibrations[condition] = Calibration()
        clean[condition] = run(condition, calibrations[condition])
    off = run(REFERENCE_OFF)
    out = {}
    for name, levels in sweeps.items():
        results: dict[float, dict[str, ConditionResult]] = {}
        for level in levels:
            results[float(level)] = {}
            for condition in swept:
                if level == 0:  # the perturbation at level 0 is the clean protocol (tests/test_sweeps.py)
                    results[float(level)][condition] = clean[condition]
                    continue
                stats = calibrations[condition].stats if needs_stats(name, faulty) else None
                perturbation = make_perturbation(name, level, faulty, stats, seed)
                results[float(level)][condition] = run(condition, perturbation)
        kind = faulty if name == "faulty_fraction" else None
        out[name] = Sweep(name, tuple(float(level) for level in levels), kind, results, clean, off)
    return out


def write_sweep(sweep: Sweep, folder: str | Path) -> Path:
    """Write ``<sweep.stem>.csv`` (columns ``SWEEP_COLUMNS``, then the ablation defence's certificate
    columns where its rows carry them) into ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{sweep.stem}.csv"
    rows = sweep.rows()
    certified = any(CERTIFICATE_COLUMNS[0] in row for row in rows)
    columns = [*SWEEP_COLUMNS, *(CERTIFICATE_COLUMNS if certified else ())]
    with path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    return path
