"""Gather ``scripts/search_setting.sh`` attempts into a table of what each setting gave.

    python scripts/collect_search.py TASK [--logs logs/search] [--out docs/results/TASK/search]

Every ``<logs>/<task>-<name>/`` that holds a finished attempt (its ``attempt.txt`` and the
cooperative run's ``evaluation.csv``) is copied into ``<out>/<name>/``; the attempts already
there (copied by an earlier collection, whose logs a fresh machine does not have) keep their rows.
``<out>/attempts.md`` and
``attempts.csv`` list per attempt the command's settings, the team's return with links, with links
cut and the heuristic's (mean +- standard error over the 100 seeded episodes; a wrapped env has no
heuristic: "-") and two verdicts by the rule of ``collect_results.py`` (a gap of more than two
standard errors): communication helps the team, the team beats the heuristic.
"""

from __future__ import annotations

import argparse
import csv
import re
import shutil
from pathlib import Path

from collect_results import env_id_in, env_id_of, read_evaluation, verdict

REPO = Path(__file__).resolve().parents[1]


def settings(command: str) -> str:
    """The attempt's own settings: the ``--env-kwargs``, ``-params``, ``-n``, ``--seed`` and ``--conf-file``
    of its command (a file inside the repository by its relative path)."""
    found = re.findall(r"(--env-kwargs|-params|-n|--seed|--conf-file) ((?:(?!--| -[a-z]).)+)", command)
    return "; ".join(f"{flag} {value.strip().replace(f'{REPO}/', '')}" for flag, value in found)


def row(name: str, lines: list[str], evaluation: Path, env_id: str) -> dict[str, str]:
    """An attempt's row: its settings, the three returns and the two verdicts."""
    seconds = next((line.split()[-1] for line in lines if line.startswith("seconds:")), "-")
    cells = read_evaluation(evaluation)
    on, off = (cells[(c, "cooperative")] for c in ("comms_on", "comms_off"))
    heuristic = cells.get(("heuristic", "cooperative"))  # a wrapped env has none
    return {
        "attempt": name,
        "env": env_id,
        "settings": settings(lines[0]),
        "comms_on": f"{on[0]:.2f} +- {on[1]:.2f}",
        "comms_off": f"{off[0]:.2f} +- {off[1]:.2f}",
        "heuristic": "-" if heuristic is None else f"{heuristic[0]:.2f} +- {heuristic[1]:.2f}",
        "comms help": verdict(on, off),
        "beats heuristic": "-" if heuristic is None else verdict(on, heuristic),
        "seconds": seconds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("task")
    parser.add_argument("--logs", type=Path, default=Path("logs/search"))
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    out = args.out or Path("docs/results") / args.task / "search"
    rows = {}
    for folder in sorted(out.glob("*/")):  # attempts collected before
        if (folder / "attempt.txt").is_file() and (folder / "evaluation.csv").is_file():
            lines = (folder / "attempt.txt").read_text().splitlines()
            rows[folder.name] = row(folder.name, lines, folder / "evaluation.csv", env_id_in(lines[0]))
    for folder in sorted(args.logs.glob(f"{args.task}-*")):
        runs = sorted(folder.glob("ppo_advcomm/*_1"))
        if not (folder / "attempt.txt").is_file() or not runs or not (runs[0] / "evaluation.csv").is_file():
            continue
        name = folder.name[len(args.task) + 1 :]
        rows[name] = row(name, (folder / "attempt.txt").read_text().splitlines(), runs[0], env_id_of(runs[0]))
        target = out / name
        target.mkdir(parents=True, exist_ok=True)
        shutil.copy(folder / "attempt.txt", target / "attempt.txt")
        for file in ("evaluation.csv", "evaluation.md", "evaluation.png"):
            if (runs[0] / file).is_file():
                shutil.copy(runs[0] / file, target / file)
    rows = [rows[name] for name in sorted(rows)]
    if not rows:
        raise SystemExit(f"error: no finished attempt under {args.logs}/{args.task}-*")
    out.mkdir(parents=True, exist_ok=True)
    with (out / "attempts.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    header = list(rows[0])
    table = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    table += ["| " + " | ".join(str(row[key]) for key in header) + " |" for row in rows]
    (out / "attempts.md").write_text("\n".join(table) + "\n")
    print("\n".join(table))


if __name__ == "__main__":
    main()
