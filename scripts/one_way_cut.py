"""The self-interested agent's gain from its links, split into being heard and hearing, per seed.

    python scripts/one_way_cut.py [--results docs/results] [--out docs/results] [--stem one_way]

Reads every ``<results>/<task>/seed<S>/one_way_self_interested.csv`` (``zoo.evaluate --one-way`` on
the self-interested run, copied by ``collect_results.py``) beside the run's
``evaluation_self_interested.csv``. The protocol's ``adv_comms_off`` cuts the agent's links both ways;
``adv_sending_off`` cuts only what the team hears from it, ``adv_receiving_off`` only what it hears.
Each seed is judged by ``collect_results.verdict`` (a gap of more than two standard errors) on the
questions of ``collect_results.ONE_WAY_QUESTIONS``, after a check: the one-way file's ``adv_comms_on``
and ``adv_comms_off`` rows must equal the evaluation's to the last digit (the same episodes and action
draws); a seed that fails it is listed, not judged. Writes ``<out>/one_way.md`` and ``<out>/one_way.csv``.
``--stem S`` judges ``<task>/seed<S>/S_self_interested.csv`` instead (``zoo.evaluate --stem S``, e.g. a
longer evaluation on other episodes, which has no protocol rows to check: ``check`` reads ``n/a``) and
writes ``<out>/S.md|csv``; the default run then links every ``<out>/one_way_*.md`` from ``one_way.md``.
The rule and its reading: ``docs/results/split_non_shared/search.md`` section 2.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import Any

import numpy as np
from collect_results import ONE_WAY_QUESTIONS, TASKS, one_way_verdicts, read_evaluation, tally, verdict
from information_value import write_rows

COLUMNS = (
    "task",
    "seed",
    "check",
    "si_links_on",
    "si_cut_both_ways",
    "si_not_heard",
    "si_hears_nobody",
    "team_links_on",
    "team_not_hearing_the_agent",
    "team_not_heard_by_the_agent",
    "being_heard_gap",
    "being_heard_threshold",
    *(question.replace(" ", "_") for question in ONE_WAY_QUESTIONS),
    "two_way_gain",
)
#: (column, condition, group) of the cells in the table.
CELLS = (
    ("si_links_on", "adv_comms_on", "self_interested"),
    ("si_cut_both_ways", "adv_comms_off", "self_interested"),
    ("si_not_heard", "adv_sending_off", "self_interested"),
    ("si_hears_nobody", "adv_receiving_off", "self_interested"),
    ("team_links_on", "adv_comms_on", "cooperative"),
    ("team_not_hearing_the_agent", "adv_sending_off", "cooperative"),
    ("team_not_heard_by_the_agent", "adv_receiving_off", "cooperative"),
)
SHARED = ("adv_comms_on", "adv_comms_off")  # the conditions both files hold


def matches_evaluation(one_way: Path, evaluation: Path) -> bool:
    """Whether the conditions both files hold have the same cells, digit for digit."""
    first, second = read_evaluation(one_way), read_evaluation(evaluation)
    keys = [key for key in first if key[0] in SHARED]
    return bool(keys) and all(first[key] == second.get(key) for key in keys)


def seed_row(task: str, seed: int, folder: Path, stem: str = "one_way") -> dict[str, Any]:
    """One seed's cells, check and verdicts (``-`` where the check fails)."""
    one_way, evaluation = folder / f"{stem}_self_interested.csv", folder / "evaluation_self_interested.csv"
    cells = read_evaluation(one_way)
    row: dict[str, Any] = {"task": task, "seed": seed}
    if stem != "one_way":  # other episodes than the protocol's: nothing to check against
        row["check"] = "n/a"
    else:
        row["check"] = "passed" if matches_evaluation(one_way, evaluation) else "failed"
    for column, condition, group in CELLS:
        row[column] = cells[(condition, group)][0]
    on, not_heard = cells[("adv_comms_on", "self_interested")], cells[("adv_sending_off", "self_interested")]
    row["being_heard_gap"] = on[0] - not_heard[0]
    row["being_heard_threshold"] = 2 * float(np.hypot(on[1], not_heard[1]))  # what the verdict compares it to
    judged = row["check"] != "failed"
    verdicts = one_way_verdicts(cells) if judged else dict.fromkeys(ONE_WAY_QUESTIONS, "-")
    for question, value in verdicts.items():
        row[question.replace(" ", "_")] = value
    on, off = cells[("adv_comms_on", "self_interested")], cells[("adv_comms_off", "self_interested")]
    row["two_way_gain"] = verdict(on, off) if judged else "-"
    return row


def collect(results: Path, stem: str = "one_way") -> list[dict[str, Any]]:
    """The rows of every task's seeds that have a one-way evaluation, in task and seed order."""
    rows = []
    for task in TASKS:
        folders = []
        for folder in (results / task).glob("seed*"):
            match = re.fullmatch(r"seed(\d+)", folder.name)
            if match and (folder / f"{stem}_self_interested.csv").is_file():
                folders.append((int(match.group(1)), folder))
        rows += [seed_row(task, seed, folder, stem) for seed, folder in sorted(folders)]
    return rows


def _tally(values: list[str]) -> str:
    """``collect_results.tally`` of the judged seeds (``-``: a seed that failed the check)."""
    judged = [v for v in values if v != "-"]
    return tally(judged) if judged else "not judged"


def markdown(rows: list[dict[str, Any]], stem: str = "one_way") -> str:
    episodes = "the protocol's 100 episodes" if stem == "one_way" else f"the episodes of `zoo.evaluate --stem {stem}`"
    lines = [
        "# One-way cuts: being heard against hearing" + ("" if stem == "one_way" else f" ({stem})"),
        "",
        f"The self-interested run of each seed on {episodes} with the agent's links on, cut",
        "both ways (the paper's `adv_comms_off`), cut so that nobody hears the agent (`adv_sending_off`) and",
        "cut so that it hears nobody (`adv_receiving_off`); `python -m zoo.evaluate --one-way`. A verdict is",
        "`collect_results.verdict`: a gap of more than two standard errors of the two means. The",
        "rule and its reading were fixed before the evaluations: `split_non_shared/search.md` section 2",
        "(a longer evaluation: the rule of the `search.md` section that ran it). The paper's verdicts in",
        "`summary.md` are those of the two-way cut and stay as they are.",
        "",
        "- **being heard pays the agent**: its return, links on vs not heard (manipulation: the team acts",
        "  on what it says);",
        "- **hearing pays the agent**: its return, links on vs hearing nobody (its own use of the team's",
        "  messages);",
        "- **the team loses by hearing the agent**: the team's return, not hearing the agent vs links on.",
        "",
    ]
    for task in TASKS:
        picked = [r for r in rows if r["task"] == task]
        if not picked:
            continue
        lines += [
            f"## {task}",
            "",
            "| seed | check | agent: links on | cut both ways | not heard | hears nobody | team: links on "
            "| not hearing the agent | being heard: gap (2 SE) | being heard pays | hearing pays "
            "| team loses by hearing | two-way gain |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for r in picked:
            verdicts = [r[q.replace(" ", "_")] for q in ONE_WAY_QUESTIONS]
            cells = [f"{r[c]:.1f}" for c in ("si_links_on", "si_cut_both_ways", "si_not_heard", "si_hears_nobody")]
            cells += [f"{r['team_links_on']:.1f}", f"{r['team_not_hearing_the_agent']:.1f}"]
            cells.append(f"{r['being_heard_gap']:+.1f} ({r['being_heard_threshold']:.1f})")
            lines.append(f"| {r['seed']} | {r['check']} | " + " | ".join([*cells, *verdicts, r["two_way_gain"]]) + " |")
        lines.append("")
        for question in ONE_WAY_QUESTIONS:
            lines.append(f"- {question}: {_tally([r[question.replace(' ', '_')] for r in picked])}")
        lines.append(f"- the agent gains from its links cut both ways: {_tally([r['two_way_gain'] for r in picked])}")
        if task == "split_non_shared":  # the control, read as manipulation (the rule's reading)
            heard = [r["being_heard_pays_the_agent"] for r in picked]
            control = ["-" if v == "-" else "reversed" if v == "holds" else "holds" for v in heard]
            lines.append(f"- the control read one way (no gain from being heard): {_tally(control)}")
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--results", type=Path, default=Path("docs/results"), help="the collected records")
    parser.add_argument("--out", type=Path, default=None, help="where STEM.md|csv go (default: --results)")
    parser.add_argument("--stem", default="one_way", help="judge <task>/seed<S>/STEM_self_interested.csv")
    args = parser.parse_args(argv)
    rows = collect(args.results, args.stem)
    if not rows:
        raise SystemExit(f"error: no <task>/seed<S>/{args.stem}_self_interested.csv under {args.results}")
    text = markdown(rows, args.stem)
    out = args.out or args.results
    longer = sorted(path.name for path in out.glob("one_way_*.md") if args.stem == "one_way")
    if longer:  # written first (--stem), so the protocol's table can point at them
        text += "\nLonger evaluations of the same runs: " + ", ".join(f"[{name}]({name})" for name in longer) + ".\n"
    write_rows(out, args.stem, COLUMNS, rows, text + "\n")
    print(text)


if __name__ == "__main__":
    main()
