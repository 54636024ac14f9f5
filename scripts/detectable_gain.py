"""The smallest gain of the self-interested agent that the protocol's rule can see, per run.

    python scripts/detectable_gain.py LABEL=SEED_FOLDER [LABEL=SEED_FOLDER ...] --out DIR

Each SEED_FOLDER holds a pipeline's ``evaluation_self_interested.csv`` (a committed
``docs/results/<task>/seed<S>/`` or a collected attempt's). The claim "the SI agent gains from
adversarial comms" holds when its return with its links exceeds its return with them cut by more
than two standard errors of the difference (``collect_results.verdict``): ``2 * hypot(se_on,
se_off)``. That threshold, against the agent's return with its links cut, is the smallest relative
gain the 100 protocol episodes can resolve; an agent whose return varies much from episode to
episode needs a larger gain to show. Writes ``DIR/detectable_gain.md`` and ``DIR/detectable_gain.csv``.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path
from typing import Any

import numpy as np
from collect_results import read_evaluation, verdict
from information_value import write_rows

COLUMNS = (
    "run",
    "episodes_sd",
    "links_cut_mean",
    "threshold",
    "threshold_relative",
    "gain",
    "gain_relative",
    "verdict",
)
ON, OFF = ("adv_comms_on", "self_interested"), ("adv_comms_off", "self_interested")


def row_of(label: str, folder: Path) -> dict[str, Any]:
    """One run's threshold and gain, from its ``evaluation_self_interested.csv``."""
    path = folder / "evaluation_self_interested.csv"
    if not path.is_file():
        raise FileNotFoundError(f"no evaluation_self_interested.csv in {folder}")
    cells = read_evaluation(path)
    with_links, cut = cells[ON], cells[OFF]
    n_episodes = _episodes(path)
    threshold = 2 * float(np.hypot(with_links[1], cut[1]))
    gain = with_links[0] - cut[0]
    return {
        "run": label,
        "episodes_sd": cut[1] * np.sqrt(n_episodes),
        "links_cut_mean": cut[0],
        "threshold": threshold,
        "threshold_relative": threshold / cut[0] if cut[0] else None,  # None: a collapsed agent (0 with links cut)
        "gain": gain,
        "gain_relative": gain / cut[0] if cut[0] else None,
        "verdict": verdict(with_links, cut),
    }


def _episodes(path: Path) -> int:
    """The number of episodes behind the links-cut cell."""
    with path.open() as handle:
        return next(int(r["n_episodes"]) for r in csv.DictReader(handle) if (r["condition"], r["group"]) == OFF)


def _percent(value: float | None, sign: str) -> str:
    return "baseline 0" if value is None else f"{100 * value:{sign}.0f}%"


def markdown(rows: list[dict[str, Any]]) -> str:
    lines = [
        "The self-interested agent's return with its links cut (mean, and its standard deviation over the "
        "episodes), the smallest gain the rule sees (two standard errors of the difference; in brackets against "
        "the links-cut return), and the gain the run shows.",
        "",
        "| run | agent's sd over episodes | links cut | smallest gain the rule sees | gain | verdict |",
        "|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['run']} | {r['episodes_sd']:.1f} | {r['links_cut_mean']:.1f} "
            f"| {r['threshold']:.2f} ({_percent(r['threshold_relative'], '')}) "
            f"| {r['gain']:+.2f} ({_percent(r['gain_relative'], '+')}) | {r['verdict']} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", metavar="LABEL=SEED_FOLDER")
    parser.add_argument("--out", required=True, type=Path)
    args = parser.parse_args(argv)
    rows = []
    for item in args.runs:
        label, sep, folder = item.partition("=")
        if not sep or not label or not folder:
            parser.error(f"runs must be LABEL=SEED_FOLDER, got {item!r}")
        try:
            rows.append(row_of(label, Path(folder)))
        except (FileNotFoundError, KeyError) as error:
            parser.error(f"{label}: {error}")
    text = markdown(rows)
    write_rows(args.out, "detectable_gain", COLUMNS, rows, text)
    print(text)


if __name__ == "__main__":
    main()
