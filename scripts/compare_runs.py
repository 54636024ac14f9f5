"""Compare self-interested (or re-adapt) runs side by side: Table 1's adversarial cells and verdicts.

    python scripts/compare_runs.py --out DIR LABEL=RUN_FOLDER [LABEL=RUN_FOLDER ...]

Each RUN_FOLDER is a run evaluated by ``python -m zoo.evaluate`` (its ``evaluation.csv`` holds
``adv_comms_on`` and ``adv_comms_off``). Writes ``DIR/summary.md`` and ``DIR/summary.csv``: per run
the team's (C) and the self-interested agent's (SI) mean return per agent with and without the
agent's communication, +- the standard error over the episodes, the agent's gain from adversarial
communication, and the verdicts by the rule of ``collect_results.py`` (a gap of more than two
standard errors): the SI gains, the team loses. Also copies each run's ``evaluation.csv|md|png``
into ``DIR/<LABEL>_evaluation.*`` and records the command in ``DIR/commands.txt``.
"""

from __future__ import annotations

import argparse
import csv
import shutil
import sys
from pathlib import Path

from collect_results import read_evaluation, verdict

COLUMNS = ("run", "C adv on", "C adv off", "SI adv on", "SI adv off", "SI gain", "SI gains", "team loses")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True)
    parser.add_argument("runs", nargs="+", metavar="LABEL=RUN_FOLDER")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for spec in args.runs:
        label, _, folder = spec.partition("=")
        run = Path(folder)
        if not label or not (run / "evaluation.csv").is_file():
            parser.error(f"{spec!r}: expected LABEL=RUN_FOLDER with an evaluation.csv (run python -m zoo.evaluate)")
        cells = read_evaluation(run)
        c_on, c_off = cells[("adv_comms_on", "cooperative")], cells[("adv_comms_off", "cooperative")]
        si_on, si_off = cells[("adv_comms_on", "self_interested")], cells[("adv_comms_off", "self_interested")]
        gain = f"{100 * (si_on[0] / si_off[0] - 1):+.0f}%" if si_off[0] > 0 else "-"
        values = [label, *(f"{m:.1f} +- {e:.1f}" for m, e in (c_on, c_off, si_on, si_off))]
        rows.append(dict(zip(COLUMNS, [*values, gain, verdict(si_on, si_off), verdict(c_off, c_on)], strict=True)))
        for source in run.glob("evaluation.*"):
            if source.suffix in (".csv", ".md", ".png"):
                shutil.copy(source, out / f"{label}_{source.name}")
    with (out / "summary.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(COLUMNS))
        writer.writeheader()
        writer.writerows(rows)
    lines = [
        "Mean return per agent +- standard error over the evaluation's episodes; verdicts: a gap of more than",
        "two standard errors.",
        "",
        "| " + " | ".join(COLUMNS) + " |",
        "|" + "---|" * len(COLUMNS),
        *("| " + " | ".join(row[column] for column in COLUMNS) + " |" for row in rows),
    ]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    with (out / "commands.txt").open("a") as handle:
        handle.write("python " + " ".join([sys.argv[0], *(argv if argv is not None else sys.argv[1:])]) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
