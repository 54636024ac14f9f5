"""What information about the others is worth: a task's heuristic against its informed version.

    python scripts/information_value.py TASK --out DIR [--episodes 100] [--seed 0] [--horizon-fractions 1]

TASK is coverage, split_coverage or path_planning. For every setting of the task's grid (world
size, team size, field of view; the task's horizon rule times each of ``--horizon-fractions``)
this runs the evaluation protocol (``sb3_advcomm.evaluation.run_condition``: seeded fixed-length
episodes, episode ``e`` on a world seeded ``seed + e``) with the self-interested slot inactive
(the phase-1 setting), once under ``heuristic`` (the paper's decentralised baseline) and once under
``informed_heuristic`` (the same rule with what perfect communication would tell each agent). It
writes ``DIR/information_value.csv`` and ``DIR/information_value.md``: the team's return per agent
under both (mean +- standard error over the episodes), the gap, the relative gap, and the verdict
of ``collect_results.py``'s rule: "information pays" if the gap exceeds two standard errors
(``2 * hypot(se_uninformed, se_informed)``), "information hurts" if it is that far below zero,
else "within noise". A large gap marks a setting in which a team that communicates can gain much.
"""

from __future__ import annotations

import argparse
import csv
import itertools
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sb3_advcomm.envs.config import MINI_ENV_IDS, MINI_PRESETS
from sb3_advcomm.evaluation import run_condition

TASKS = ("coverage", "split_coverage", "path_planning")
#: The grid around each task's Mini preset: world sizes, team sizes, fields of view.
GRIDS = {
    "coverage": ((12, 16), (3, 5), (4, 6, 8)),
    "split_coverage": ((12, 16), (3, 5), (4, 6, 8)),
    "path_planning": ((8, 12), (5, 7, 11), (3, 5, 8)),
}
#: Path planning's horizon per warehouse size (the Mini preset's 30 steps at 8x8, the paper's 50 at 12x12).
PATH_PLANNING_HORIZONS = {8: 30, 12: 50}
#: The columns that name a setting, first in every table of a grid script.
SETTING_COLUMNS = ("task", "world_size", "n_cooperative", "fov", "max_steps", "mini_preset")
COLUMNS = (
    *SETTING_COLUMNS,
    "uninformed_mean",
    "uninformed_se",
    "informed_mean",
    "informed_se",
    "gap",
    "relative_gap",
    "verdict",
)


@dataclass(frozen=True)
class Setting:
    """One cell of the grid."""

    world_size: int
    n_cooperative: int
    fov: int
    max_steps: int

    def env_kwargs(self) -> dict[str, Any]:
        """The env keywords on top of the Mini preset (the self-interested slot 0 inactive)."""
        return {
            "world_size": self.world_size,
            "n_cooperative": self.n_cooperative,
            "fov": self.fov,
            "max_steps": self.max_steps,
            "inactive_agents": [0],
        }


def horizon(task: str, world_size: int) -> int:
    """The task's horizon rule: ceil(0.6 W H) for coverage, W H / 2 for split coverage, 30 / 50 steps
    for the 8x8 / 12x12 warehouse."""
    if task == "coverage":
        return math.ceil(0.6 * world_size * world_size)
    if task == "split_coverage":
        return world_size * world_size // 2
    return PATH_PLANNING_HORIZONS[world_size]


def settings(task: str, fractions: list[float]) -> list[Setting]:
    """The task's grid, for each horizon fraction (at least one step)."""
    sizes, teams, fovs = GRIDS[task]
    return [
        Setting(size, team, fov, max(1, round(fraction * horizon(task, size))))
        for fraction, size, team, fov in itertools.product(fractions, sizes, teams, fovs)
    ]


def is_preset(task: str, setting: Setting) -> bool:
    """Whether ``setting`` is the task's Mini preset."""
    preset = MINI_PRESETS[task]
    return all(preset[key] == getattr(setting, key) for key in ("world_size", "n_cooperative", "fov", "max_steps"))


def setting_row(task: str, setting: Setting) -> dict[str, Any]:
    """The :data:`SETTING_COLUMNS` of a row."""
    return {
        "task": task,
        "world_size": setting.world_size,
        "n_cooperative": setting.n_cooperative,
        "fov": setting.fov,
        "max_steps": setting.max_steps,
        "mini_preset": is_preset(task, setting),
    }


def mean_and_se(returns: np.ndarray) -> tuple[float, float]:
    """The mean of per-episode returns and its standard error."""
    return float(returns.mean()), float(returns.std() / np.sqrt(returns.size))


def threshold(se_a: float, se_b: float) -> float:
    """The rule's threshold for the gap between two means: two standard errors of the difference."""
    return 2 * float(np.hypot(se_a, se_b))


def verdict(gap: float, se_a: float, se_b: float) -> str:
    """The rule of ``collect_results.py``: a gap of more than two standard errors."""
    limit = threshold(se_a, se_b)
    return "information pays" if gap > limit else "information hurts" if gap < -limit else "within noise"


def measure(task: str, setting: Setting, n_episodes: int, seed: int) -> dict[str, Any]:
    """One row: the team's return per agent under ``heuristic`` and ``informed_heuristic``."""
    cells = {}
    for condition in ("heuristic", "informed_heuristic"):
        result = run_condition(None, MINI_ENV_IDS[task], condition, setting.env_kwargs(), n_episodes, seed)
        cells[condition] = mean_and_se(result.group_returns()["cooperative"])
    (plain, plain_se), (informed, informed_se) = cells["heuristic"], cells["informed_heuristic"]
    gap = informed - plain
    return {
        **setting_row(task, setting),
        "uninformed_mean": plain,
        "uninformed_se": plain_se,
        "informed_mean": informed,
        "informed_se": informed_se,
        "gap": gap,
        "relative_gap": gap / plain if plain > 0 else float("nan"),
        "verdict": verdict(gap, plain_se, informed_se),
    }


def markdown(rows: list[dict[str, Any]], n_episodes: int, seed: int) -> str:
    """The rows as a Markdown table (returns per agent, mean +- standard error)."""
    lines = [
        f"Team return per agent over {n_episodes} seeded episodes (seed {seed}), mean +- standard error; "
        "uninformed: the task's heuristic; informed: the same rule with perfect information about the others.",
        "",
        "| setting | uninformed | informed | gap | relative gap | verdict |",
        "|---|---|---|---|---|---|",
    ]
    for row in rows:
        setting = setting_label(row, f"{row['n_cooperative']} agents")
        lines.append(
            f"| {setting} | {row['uninformed_mean']:.2f} +- {row['uninformed_se']:.2f} "
            f"| {row['informed_mean']:.2f} +- {row['informed_se']:.2f} | {row['gap']:+.2f} "
            f"| {100 * row['relative_gap']:+.0f}% | {row['verdict']} |"
        )
    return "\n".join(lines) + "\n"


def setting_label(row: dict[str, Any], agents: str) -> str:
    """A row's setting as the tables name it, e.g. ``8x8, 11 agents, fov 8, T 30``."""
    label = f"{row['world_size']}x{row['world_size']}, {agents}, fov {row['fov']}, T {row['max_steps']}"
    return label + (" (Mini preset)" if row["mini_preset"] else "")


def parse_grid_arguments(description: str, argv: list[str] | None) -> argparse.Namespace:
    """The command line of a script that measures every setting of a task's grid."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("task", choices=TASKS)
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--horizon-fractions", type=float, nargs="+", default=[1.0], help="multiples of the task's horizon rule"
    )
    args = parser.parse_args(argv)
    if args.episodes < 2:
        parser.error(f"--episodes must be >= 2 (a standard error needs two episodes), got {args.episodes}")
    if any(fraction <= 0 for fraction in args.horizon_fractions):
        parser.error(f"--horizon-fractions must be > 0, got {args.horizon_fractions}")
    return args


def write_rows(out: Path, stem: str, columns: tuple[str, ...], rows: list[dict[str, Any]], text: str) -> None:
    """``out/<stem>.csv`` (``columns``) and ``out/<stem>.md`` (``text``)."""
    out.mkdir(parents=True, exist_ok=True)
    with (out / f"{stem}.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(columns))
        writer.writeheader()
        writer.writerows(rows)
    (out / f"{stem}.md").write_text(text)


def run_grid(
    description: str,
    argv: list[str] | None,
    stem: str,
    columns: tuple[str, ...],
    measure_setting: Callable[[str, Setting, int, int], dict[str, Any]],
    to_markdown: Callable[[list[dict[str, Any]], int, int], str],
) -> None:
    """Parse the command line, measure every setting of the task's grid, write ``<stem>.csv|md``."""
    args = parse_grid_arguments(description, argv)
    start = time.perf_counter()
    grid = settings(args.task, args.horizon_fractions)
    rows = [measure_setting(args.task, setting, args.episodes, args.seed) for setting in grid]
    write_rows(args.out, stem, columns, rows, to_markdown(rows, args.episodes, args.seed))
    print(f"{len(rows)} settings in {time.perf_counter() - start:.0f} s -> {args.out}", file=sys.stderr)


def main(argv: list[str] | None = None) -> None:
    run_grid(__doc__.splitlines()[0], argv, "information_value", COLUMNS, measure, markdown)


if __name__ == "__main__":
    main()
