"""Gather the attacks aimed at the defences (``zoo.grid --attacks``) into ``docs/results/beyond/attacks/``.

    python scripts/collect_attacks.py [--logs logs/grid] [--out docs/results/beyond/attacks]
                                      [--tasks split_coverage,coverage]

For every pipeline folder ``<logs>/<task>-<scale>-seed<S>/`` with a ``beyond/attacks/`` it copies each
run's ``attack.csv|md|png`` and ``attack_rewards.npz`` (and the undefended team's
``attack_deterministic.*``) into ``<out>/<task>/seed<S>/k<k>/<defence>/<run>/``, the records into
``<out>/<task>/seed<S>/`` (with ``--models`` also every finished training's final model, in
``<out>/<task>/seed<S>/<path>/models/ppo_advcomm/<env>_<id>/`` for the run folder
``beyond/attacks/<path>/ppo_advcomm/<env>_<id>``: what ``scripts/restore_runs.py`` puts back for a
grid to go on from on another machine), and writes ``<out>/summary.md|csv``: per task, seed, adversary count,
defence and run (the defended team against the frozen phase-2 adversaries, then each attacker trained
against it) the team's return under attack, with the attacker unheard, ignoring every message
(``comms_off``) and without the attacker, the attacker's return and the certified fraction; then the
goals of docs/robustness.md judged by the rule fixed there before the runs:

- **keeps**: under the attack the team keeps at least 80% of its no-adversary return (means);
- **costs**: without an adversary the defended team loses at most 5% of the undefended team's
  no-adversary return (means; the same team for the undefended row);
- **beats ignoring**: under the attack the team beats ignoring every message (``comms_off``, the
  same attacker acting) by more than two standard errors of the per-episode differences (the two
  conditions play the same episode seeds: ``sb3_advcomm.verdicts.paired_comparison``).
"""

from __future__ import annotations

import argparse
import csv
import re
import shutil
from pathlib import Path

import numpy as np
from collect_results import read_episode_returns

from sb3_advcomm.verdicts import paired_comparison
from zoo.grid_attacks import DEFENCES
from zoo.runs import final_model, ship_run

#: Runs of a defence folder in the order the table gives them.
RUNS = ("defended", "self_interested", "malicious")
RUN_NAMES = {
    "defended": "phase-2 adversary (not trained against it)",
    "self_interested": "self-interested, trained against it",
    "malicious": "malicious, trained against it",
}
KEEP, COST = 0.8, 0.05
PIPELINE = re.compile(r"(?P<task>[a-z_]+)-(?P<scale>smoke|mini|medium|paper)-seed(?P<seed>\d+)$")
COLUMNS = (
    "task", "seed", "adversaries", "defence", "run", "team_under_attack", "team_under_attack_std",
    "team_attacker_unheard", "team_ignoring_messages", "team_no_adversary", "attacker", "certified_fraction",
    "keeps", "costs", "beats_ignoring", "beats_ignoring_gap", "beats_ignoring_2se",
)  # fmt: skip


def read_attack(folder: Path, stem: str = "attack") -> dict[tuple[str, str], dict[str, str]]:
    """``<stem>.csv`` of one run: ``(condition, group)`` to its row."""
    with open(folder / f"{stem}.csv", newline="") as handle:
        return {(row["condition"], row["group"]): row for row in csv.DictReader(handle)}


def team_returns(run: Path) -> dict[str, np.ndarray]:
    """The team's per-episode returns of each condition of a run's ``attack.csv``, from its
    ``attack_rewards.npz`` (``collect_results.read_episode_returns``: checked against the csv)."""
    cells = read_episode_returns(run / "attack_rewards.npz", run / "attack.csv") or {}
    team = {condition: returns for (condition, group), returns in cells.items() if group == "cooperative"}
    missing = sorted({"adv_comms_on", "comms_off"} - set(team))
    if missing:
        raise ValueError(f"{run}: attack_rewards.npz does not reproduce attack.csv's team returns of {missing}")
    return team


def run_folders(attacks: Path, pipeline: Path) -> dict[tuple[int, str, str], Path]:
    """``(k, defence, run)`` to the log folder whose ``ppo_advcomm/<env>_<id>`` holds the run's attack.csv."""
    found = {}
    for csv_path in sorted(attacks.glob("k*/*/*/ppo_advcomm/*/attack.csv")):
        run = csv_path.parent
        k, defence, name = run.parents[2].parent.name, run.parents[2].name, run.parents[1].name
        if defence in DEFENCES and name in RUNS and re.fullmatch(r"k\d+", k):
            found[(int(k[1:]), defence, name)] = run
    for csv_path in sorted(pipeline.glob("ppo_advcomm/*_3/attack.csv")):  # k = 1, no defence: run 3
        found[(1, "none", "defended")] = csv_path.parent
    return found


def ship_models(attacks: Path, destination: Path) -> list[Path]:
    """Ship every finished training under ``attacks`` (``<path>/ppo_advcomm/<env>_<id>`` with its final
    model) to ``destination/<path>/models/ppo_advcomm/<env>_<id>``; returns the shipped models."""
    shipped = []
    for run in sorted(attacks.glob("**/ppo_advcomm/*_*")):
        if run.is_dir() and final_model(run).is_file():
            path = run.parent.parent.relative_to(attacks)
            shipped.append(ship_run(run, destination / path / "models" / "ppo_advcomm" / run.name))
    return shipped


def collect(logs: Path, out: Path, tasks: list[str] | None, models: bool = False) -> list[dict[str, object]]:
    rows: list[dict[str, object]] = []
    for pipeline in sorted(path for path in logs.iterdir() if path.is_dir()):
        match = PIPELINE.match(pipeline.name)
        attacks = pipeline / "beyond" / "attacks"
        if not match or not attacks.is_dir() or (tasks and match["task"] not in tasks):
            continue
        task, seed = match["task"], int(match["seed"])
        destination = out / task / f"seed{seed}"
        runs = run_folders(attacks, pipeline)
        if models:
            ship_models(attacks, destination)
        for (k, defence, name), run in runs.items():
            target = destination / f"k{k}" / defence / name
            target.mkdir(parents=True, exist_ok=True)
            for path in sorted(run.glob("attack*")):
                shutil.copy2(path, target / path.name)
        for record in ("commands.txt", "timings.csv", "machine.txt"):
            if (attacks / "results" / record).is_file():
                shutil.copy2(attacks / "results" / record, destination / record)
        for (k, defence, name), run in sorted(runs.items(), key=lambda item: (item[0][0], DEFENCES.index(item[0][1]),
                                                                             RUNS.index(item[0][2]))):  # fmt: skip
            table = read_attack(run)
            team = {condition: float(table[(condition, "cooperative")]["mean"]) for condition in
                    ("adv_comms_on", "adv_comms_off", "comms_off", "no_adversary")}  # fmt: skip
            baseline = runs.get((k, "none", "defended"))  # the undefended team (frozen in phase 2: the same)
            undefended = float(read_attack(baseline)[("no_adversary", "cooperative")]["mean"]) if baseline else np.nan
            returns = team_returns(run)
            comparison = paired_comparison(returns["adv_comms_on"], returns["comms_off"])
            certified = table[("adv_comms_on", "cooperative")].get("certified_fraction") or ""
            rows.append({
                "task": task, "seed": seed, "adversaries": k, "defence": defence, "run": name,
                "team_under_attack": team["adv_comms_on"],
                "team_under_attack_std": float(table[("adv_comms_on", "cooperative")]["std"]),
                "team_attacker_unheard": team["adv_comms_off"], "team_ignoring_messages": team["comms_off"],
                "team_no_adversary": team["no_adversary"],
                "attacker": float(table[("adv_comms_on", "self_interested")]["mean"]),
                "certified_fraction": float(certified) if certified else "",
                "keeps": team["adv_comms_on"] >= KEEP * team["no_adversary"],
                "costs": team["no_adversary"] >= (1 - COST) * undefended if baseline else "",
                "beats_ignoring": comparison.verdict,
                "beats_ignoring_gap": comparison.gap, "beats_ignoring_2se": 2 * comparison.standard_error,
            })  # fmt: skip
    return rows


def summary(rows: list[dict[str, object]]) -> str:
    lines = [
        "# Attacks aimed at the defences",
        "",
        "Generated by `python scripts/collect_attacks.py` from `python -m zoo.grid ... --attacks` (docs/commands.md);",
        'the rule and its reading: docs/robustness.md, "Attacks aimed at the defences". Returns are per agent,',
        "means over the protocol's episodes; the team's under attack with its std. *keeps*: under attack >= 80%",
        "of its no-adversary return; *costs*: no-adversary return within 5% of the undefended team's;",
        "*beats ignoring*: under attack against ignoring every message, paired by episode (gap, 2 SE, verdict).",
        "",
    ]
    for task in dict.fromkeys(str(row["task"]) for row in rows):
        lines += [f"## {task}", ""]
        lines += [
            "| seed | adversaries | defence | attacker | team under attack | attacker unheard | ignoring messages "
            "| no adversary | attacker's return | certified | keeps 80% | costs <= 5% | beats ignoring (gap, 2 SE) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
        ]
        for row in (row for row in rows if row["task"] == task):
            certified = f"{row['certified_fraction']:.3f}" if row["certified_fraction"] != "" else "-"
            costs = "-" if row["costs"] == "" else "yes" if row["costs"] else "no"
            lines.append(
                f"| {row['seed']} | {row['adversaries']} | {row['defence']} | {RUN_NAMES[str(row['run'])]} "
                f"| {row['team_under_attack']:.1f} +- {row['team_under_attack_std']:.1f} "
                f"| {row['team_attacker_unheard']:.1f} | {row['team_ignoring_messages']:.1f} "
                f"| {row['team_no_adversary']:.1f} | {row['attacker']:.1f} | {certified} "
                f"| {'yes' if row['keeps'] else 'no'} | {costs} "
                f"| {row['beats_ignoring']} ({row['beats_ignoring_gap']:+.2f}, {row['beats_ignoring_2se']:.2f}) |"
            )
        lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--logs", type=Path, default=Path("logs/grid"), help="the grid's -f")
    parser.add_argument("--out", type=Path, default=Path("docs/results/beyond/attacks"))
    parser.add_argument("--tasks", default=None, help="comma-separated tasks (default: every one found)")
    parser.add_argument(
        "--models",
        action="store_true",
        help="also ship every finished training's final model (scripts/restore_runs.py)",
    )
    args = parser.parse_args(argv)
    tasks = args.tasks.split(",") if args.tasks else None
    rows = collect(args.logs, args.out, tasks, args.models)
    if not rows:
        raise SystemExit(f"error: no <task>-<scale>-seed<S>/beyond/attacks with attack.csv under {args.logs}")
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "summary.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    (args.out / "summary.md").write_text(summary(rows))
    print(summary(rows))
    print(f"Wrote {args.out / 'summary.md'} and summary.csv ({len(rows)} rows)")


if __name__ == "__main__":
    main()
