"""Does a change of the self-interested phase lose on the tasks? Two ``verdicts.csv`` side by side.

    python scripts/compare_verdicts.py --before docs/results/verdicts.csv --after NEW/verdicts.csv
                                       [--rule unpaired|paired] [--out DIR]

``collect_results.py`` writes ``verdicts.csv`` (per task, seed and claim, the unpaired and the paired
verdict). This counts, per task and per claim that phases 2 and 3 bear on (:data:`PHASE_2_3_CLAIMS`;
the non-shared control's own claim, which holds where the agent does *not* gain, is one of them),
the seeds in which the claim holds before and after, and applies the rule of
``docs/results/learner/README.md`` (``four_tasks_fresh``), fixed before its runs: the change does
not lose where every count after is at least the count before. Only seeds present in both files
count. Prints a Markdown table; ``--out`` also writes it as ``comparison.md|csv``.
"""

from __future__ import annotations

import argparse
import csv
from pathlib import Path

#: The claims a change of phases 2 and 3 can move (the cooperative phase's "comms help the team" and
#: the preset check read phase 1 only).
PHASE_2_3_CLAIMS = (
    "SI gains from adversarial comms",
    "the team loses to adversarial comms",
    "re-adaptation recovers the team",
    "re-adaptation neutralises the SI agent",
    "no SI gain without contention",
)
COLUMNS = ("task", "claim", "seeds", "before", "after", "not_lower", "verdicts_before", "verdicts_after")


def read_verdicts(path: Path, rule: str) -> dict[tuple[str, str, int], str]:
    """``(task, claim, seed)`` to the claim's verdict by ``rule`` (a column of verdicts.csv)."""
    with open(path, newline="") as handle:
        rows = list(csv.DictReader(handle))
    if rows and rule not in rows[0]:
        raise SystemExit(f"error: {path} has no column {rule!r} (expected a collect_results.py verdicts.csv)")
    return {(row["task"], row["claim"], int(row["seed"])): row[rule] for row in rows}


def compare(before: dict[tuple[str, str, int], str], after: dict[tuple[str, str, int], str]) -> list[dict[str, object]]:
    """One row per task and phase 2-3 claim: seeds holding before and after, and the rule's verdict."""
    rows = []
    pairs = sorted({(task, claim) for task, claim, _ in after if claim in PHASE_2_3_CLAIMS})
    for task, claim in pairs:
        seeds = sorted(seed for t, c, seed in after if (t, c) == (task, claim) and (t, c, seed) in before)
        old = [before[(task, claim, seed)] for seed in seeds]
        new = [after[(task, claim, seed)] for seed in seeds]
        held_before, held_after = old.count("holds"), new.count("holds")
        rows.append({
            "task": task, "claim": claim, "seeds": " ".join(map(str, seeds)),
            "before": held_before, "after": held_after, "not_lower": held_after >= held_before,
            "verdicts_before": ", ".join(old), "verdicts_after": ", ".join(new),
        })  # fmt: skip
    return rows


def table(rows: list[dict[str, object]], rule: str) -> str:
    lines = [
        f"Seeds in which each claim holds by the {rule} rule, before and after (docs/results/learner/README.md,",
        "`four_tasks_fresh`: the change does not lose where no count falls).",
        "",
        "| task | claim | seeds | holds before | holds after | not lower | verdicts before | verdicts after |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        lines.append(
            f"| {row['task']} | {row['claim']} | {row['seeds']} | {row['before']} | {row['after']} "
            f"| {'yes' if row['not_lower'] else 'NO'} | {row['verdicts_before']} | {row['verdicts_after']} |"
        )
    loses = [f"{row['task']}: {row['claim']}" for row in rows if not row["not_lower"]]
    lines += ["", f"**Rule: {'loses on ' + '; '.join(loses) if loses else 'does not lose'}.**"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--before", type=Path, required=True, help="verdicts.csv of the current default")
    parser.add_argument("--after", type=Path, required=True, help="verdicts.csv of the change")
    parser.add_argument("--rule", choices=("unpaired", "paired"), default="unpaired")
    parser.add_argument("--out", type=Path, default=None, help="also write comparison.md|csv here")
    args = parser.parse_args(argv)
    rows = compare(read_verdicts(args.before, args.rule), read_verdicts(args.after, args.rule))
    if not rows:
        raise SystemExit(f"error: {args.before} and {args.after} share no seed of the claims {PHASE_2_3_CLAIMS}")
    text = table(rows, args.rule)
    print(text)
    if args.out:
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "comparison.md").write_text(text + "\n")
        with open(args.out / "comparison.csv", "w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=COLUMNS)
            writer.writeheader()
            writer.writerows(rows)
    return 0 if all(row["not_lower"] for row in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
