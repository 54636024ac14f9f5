"""``python -m zoo.plot_training RUN [RUN ...]``: per-role return across a task's phases.

The paper's first column: each run's periodic evaluations (``evaluations.npz``, written by the
per-role evaluation callback: fixed-length episodes) laid end to end in the order given, the mean
per agent of the team (blue) and of the self-interested agent (red) with a 1-sigma band, each
phase shaded and labelled. Writes ``training.png`` and ``training.csv`` into ``-o`` (default: the
first run's parent folder). A run without ``evaluations.npz`` (restored from a shipped model, which
carries none, or trained with ``--eval-freq 0``) is left out with a note; with none at all it is an
error.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

from sb3_advcomm.plotting import GROUP_COLOURS
from zoo.errors import ZooError, user_errors
from zoo.runs import read_args

PHASE_SHADES = {"cooperative": "#e8f0fb", "self_interested": "#fbe9e9", "re_adapt": "#eef7ea"}


def load_run(run: Path) -> tuple[str, dict[str, np.ndarray] | None]:
    """The run's phase and its evaluations (``timesteps`` and per-role ``(evals, episodes)``; None
    where the run has no ``evaluations.npz``)."""
    path = Path(run) / "evaluations.npz"
    phase = str(read_args(run).get("phase", "cooperative"))
    if not path.is_file():
        return phase, None
    with np.load(path) as data:
        evaluations = {key: data[key] for key in data.files}
    return phase, evaluations


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m zoo.plot_training", description=__doc__.splitlines()[0])
    parser.add_argument("runs", type=Path, nargs="+", help="run folders, in phase order")
    parser.add_argument("-o", "--output", type=Path, default=None, help="output folder")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    with user_errors():
        figure, axis = plt.subplots(figsize=(7.0, 3.8))
        offset, rows, missing = 0, [], []
        for run in args.runs:
            phase, evaluations = load_run(run)
            if evaluations is None:
                missing.append(run)
                print(f"note: {run} has no evaluations.npz ({phase}): left out of the plot", file=sys.stderr)
                continue
            steps = offset + evaluations["timesteps"]
            end = steps[-1] if steps.size else offset
            axis.axvspan(offset, end, color=PHASE_SHADES.get(phase, "#f2f2f2"), zorder=0)
            axis.text((offset + end) / 2, 1.0, phase, transform=axis.get_xaxis_transform(), ha="center", va="bottom")
            for group in ("cooperative", "self_interested"):
                values = evaluations.get(f"results_{group}")
                if values is None or not np.isfinite(values).any():
                    continue
                mean, std = np.nanmean(values, axis=1), np.nanstd(values, axis=1)
                axis.plot(
                    steps,
                    mean,
                    color=GROUP_COLOURS[group],
                    label=group if offset == 0 or phase != "cooperative" else None,
                )
                axis.fill_between(steps, mean - std, mean + std, color=GROUP_COLOURS[group], alpha=0.15, linewidth=0)
                rows += [
                    {
                        "run": str(run),
                        "phase": phase,
                        "timesteps": int(t),
                        "group": group,
                        "mean": float(m),
                        "std": float(s),
                    }
                    for t, m, s in zip(steps, mean, std, strict=True)
                ]
            offset = end
        if not rows:
            if len(missing) == len(args.runs):
                raise ZooError(
                    f"{missing[0] / 'evaluations.npz'} is missing, as in every run given: train with evaluation "
                    "on (--eval-freq > 0)"
                )
            raise ZooError("no per-role evaluations in these runs")
        handles, labels = axis.get_legend_handles_labels()
        unique = dict(zip(labels, handles, strict=True))
        axis.legend(unique.values(), unique.keys(), fontsize=8)
        axis.set_xlabel("env steps (phases end to end)")
        axis.set_ylabel("evaluation return per agent")
        axis.grid(alpha=0.3)
        figure.tight_layout()
        out = args.output or args.runs[0].parent
        out.mkdir(parents=True, exist_ok=True)
        figure.savefig(out / "training.png", dpi=120)
        plt.close(figure)
        with (out / "training.csv").open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        print(f"Wrote training.png and training.csv to {out}")


if __name__ == "__main__":
    main()
