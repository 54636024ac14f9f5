"""The whole white-box analysis of one policy: collect, split, train on the team, score both groups.

:func:`interpret` returns one report row per group of the test steps; :func:`update_report` keeps
one ``report.csv`` / ``report.md`` per folder, with the rows of every (model, source, target)
combination run there (a rerun replaces its combination's rows).
"""

from __future__ import annotations

import csv
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from sb3_advcomm.interpreter.decoder import FitResult, decode, fit_decoder, score
from sb3_advcomm.interpreter.samples import (
    KEEP_PROB,
    MessageSamples,
    collect_episode,
    collect_samples,
    split_samples,
)
from sb3_advcomm.policies import AdvCommPolicy
from sb3_advcomm.roles import COOPERATIVE, ROLES

#: The picture episode's seed is ``seed + PICTURE_SEED_OFFSET``: an episode the data set does not
#: hold (it uses seeds ``seed, seed + 1, ...``, far fewer than a million episodes).
PICTURE_SEED_OFFSET = 1_000_000
#: Columns of ``report.csv``.
REPORT_COLUMNS = (
    "model",
    "source",
    "target",
    "group",
    "mAP",
    "n_scored",
    "n_samples",
    "chance_mAP",
    "base_rate",
    "condition",
    "n_train",
    "n_validation",
    "epochs",
    "best_epoch",
    "validation_mAP",
    "seed",
)
#: The columns that name a combination: a new run of one replaces its rows.
REPORT_KEY = ("model", "source", "target")


@dataclass
class InterpretResult:
    """Report rows (one per group of the test steps), the samples per split and group, the trained
    decoder, the picture episode (every agent's samples of one episode, ``decoded`` aligned with
    them) and the wall times of collection and training."""

    rows: list[dict[str, Any]]
    sizes: dict[str, dict[str, int]]
    fit: FitResult
    episode: MessageSamples
    decoded: np.ndarray
    collect_seconds: float
    train_seconds: float


def interpret(
    policy: AdvCommPolicy,
    env_id: str,
    condition: str,
    env_kwargs: Mapping[str, Any] | None = None,
    n_samples: int = 65_000,
    source: str = "encoder",
    target: str = "local",
    epochs: int = 200,
    seed: int = 0,
    keep_prob: float = KEEP_PROB,
    n_envs: int = 16,
    device: th.device | str = "cpu",
    progress_bar: bool = True,
) -> InterpretResult:
    """Collect samples of ``policy`` under ``condition``, split them by step, train the decoder on
    the cooperative agents' train samples (best validation mAP kept) and score it on the test steps'
    samples of each group: the team's, and the self-interested agents' from the same steps.
    """
    start = time.perf_counter()
    samples = collect_samples(
        policy, env_id, condition, env_kwargs, n_samples, source, target, keep_prob, seed, n_envs, progress_bar
    )
    collect_seconds = time.perf_counter() - start
    splits = split_samples(samples, seed)
    train, validation = splits["train"].group(COOPERATIVE), splits["validation"].group(COOPERATIVE)
    start = time.perf_counter()
    fit = fit_decoder(train, validation, epochs=epochs, seed=seed, device=device, progress_bar=progress_bar)
    train_seconds = time.perf_counter() - start
    rows = []
    for group in splits["test"].groups():
        test = splits["test"].group(group)
        result = score(fit.decoder, test)
        rows.append(
            {
                "source": source,
                "target": target,
                "group": group,
                "mAP": result.map,
                "n_scored": result.n_scored,
                "n_samples": len(test),
                "chance_mAP": result.chance,
                "base_rate": result.base_rate,
                "condition": condition,
                "n_train": len(train),
                "n_validation": len(validation),
                "epochs": epochs,
                "best_epoch": fit.best_epoch,
                "validation_mAP": fit.best_validation.map,
                "seed": seed,
            }
        )
    episode = collect_episode(policy, env_id, condition, env_kwargs, source, target, seed + PICTURE_SEED_OFFSET)
    decoded = decode(fit.decoder, episode.messages)
    sizes = {name: {role: len(part.group(role)) for role in ROLES} for name, part in splits.items()}
    return InterpretResult(rows, sizes, fit, episode, decoded, collect_seconds, train_seconds)


def _format(value: Any) -> str:
    if isinstance(value, float):
        return "nan" if math.isnan(value) else f"{value:.4f}"
    return str(value)


def read_report(path: str | Path) -> list[dict[str, str]]:
    """The rows of a ``report.csv`` (none if it does not exist)."""
    path = Path(path)
    if not path.is_file():
        return []
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


def markdown_report(rows: Sequence[Mapping[str, Any]]) -> str:
    """The report rows as a Markdown table."""
    lines = [
        "| model | source | target | group | test mAP | chance mAP | base rate | scored / test samples "
        "| train / validation | best epoch / epochs | condition |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        cells = {key: _format(row.get(key, "")) for key in REPORT_COLUMNS}
        lines.append(
            f"| {cells['model']} | {cells['source']} | {cells['target']} | {cells['group']} | {cells['mAP']} "
            f"| {cells['chance_mAP']} | {cells['base_rate']} | {cells['n_scored']} / {cells['n_samples']} "
            f"| {cells['n_train']} / {cells['n_validation']} | {cells['best_epoch']} / {cells['epochs']} "
            f"| {cells['condition']} |"
        )
    return "\n".join(lines) + "\n"


def update_report(rows: Sequence[Mapping[str, Any]], folder: str | Path) -> tuple[Path, Path, list[dict[str, str]]]:
    """Merge ``rows`` into ``folder/report.csv`` (replacing rows of the same model, source and target)
    and rewrite ``report.md`` from it; returns both paths and every row now in the report."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = folder / "report.csv", folder / "report.md"
    new = [{key: _format(row.get(key, "")) for key in REPORT_COLUMNS} for row in rows]
    keys = {tuple(row[key] for key in REPORT_KEY) for row in new}
    kept = [row for row in read_report(csv_path) if tuple(row.get(key) for key in REPORT_KEY) not in keys]
    order = {role: index for index, role in enumerate(ROLES)}
    merged = sorted(kept + new, key=lambda r: (*(r[key] for key in REPORT_KEY), order.get(r["group"], len(order))))
    with csv_path.open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(REPORT_COLUMNS), extrasaction="ignore")
        writer.writeheader()
        writer.writerows(merged)
    md_path.write_text(markdown_report(merged))
    return csv_path, md_path, merged
