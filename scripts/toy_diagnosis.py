"""The phase-2 diagnostics of a ``toy_story.py --diagnose`` folder as one Markdown table.

    python scripts/toy_diagnosis.py docs/results/learner/toys/converged_40k

Means over seeds of ``diagnostics.csv``'s per-rollout rows (``tests/comm_toys.py``'s
``PhaseDiagnostics``), per variant and toy, for phase-2 rollouts 1-5, 6-21 and 22 on.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pandas as pd

COLUMNS = ["team_error", "si_entropy", "si_update_norm", "si_adv_mean", "si_adv_std", "accuracy"]


def table(folder: Path) -> str:
    rows = pd.read_csv(folder / "diagnostics.csv")
    rows["rollouts"] = pd.cut(rows.rollout, [-1, 4, 20, 10**9], labels=["1-5", "6-21", "22+"])
    means = rows.groupby(["variant", "toy", "rollouts"], observed=True)[COLUMNS].mean()
    lines = ["| variant | toy | phase-2 rollouts | " + " | ".join(COLUMNS) + " |", "|---" * (3 + len(COLUMNS)) + "|"]
    for (variant, toy, rollouts), row in means.iterrows():
        lines.append(f"| {variant} | {toy} | {rollouts} | " + " | ".join(f"{row[c]:.4f}" for c in COLUMNS) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", type=Path)
    print(table(parser.parse_args(argv).folder))


if __name__ == "__main__":
    main()
