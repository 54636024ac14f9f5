"""Gather the beyond-the-paper runs (``zoo.grid --beyond``) into ``docs/results/beyond/`` with verdicts per seed.

    python scripts/collect_beyond.py [--logs logs] [--out docs/results/beyond] [--task split_coverage]
                                     [--scale smoke|mini|medium|paper]

For every seed whose reproduction and beyond folders it finds under ``--logs`` (``F =
<task>-<scale>-seed<S>``; the first layout that has both):

- ``<logs>/F/`` and ``<logs>/F/beyond/``: a ``zoo.grid --beyond`` log folder (``--logs`` its ``-f``);
- ``<logs>/reproduce/F/`` and ``<logs>/reproduce/F/beyond/``: ``scripts/reproduce.sh --beyond``'s;
- ``<logs>/reproduce/F/`` and ``<logs>/beyond/F/``: the retired ``scripts/beyond.sh``'s (the
  committed runs'),

it copies the evaluations, sweeps (CSV and figures), the arms race table and figure (and the arms
race's records as ``arms_race_<record>``), commands, timings and machine into ``<out>/<task>/seed<S>/`` and writes
``<out>/summary.md``: threat models (the paper's self-interested agent against a malicious one),
one adversary against two, each defence against the plain re-adaptation under the phase-2
adversary, the sweeps of every team, and the arms race, with verdicts by the rule fixed before the
runs (a gap of more than two standard errors of the 100-episode means, as ``collect_results.py``).
"""

from __future__ import annotations

import argparse
import csv
import re
import shutil
from pathlib import Path

from collect_results import read_evaluation, verdict

ENV_NAMES = {"coverage": "Coverage", "split_coverage": "SplitCoverage", "path_planning": "PathPlanning"}
PERTURBATIONS = ("link_drop", "message_noise", "faulty_fraction")


def layout(logs: Path, name: str) -> tuple[Path, Path] | None:
    """One seed's (reproduction, beyond) folders, ``name`` being ``<task>-<scale>-seed<S>``, or None."""
    for repro, beyond in (
        (logs / name, logs / name / "beyond"),  # zoo.grid -f LOGS --beyond
        (logs / "reproduce" / name, logs / "reproduce" / name / "beyond"),  # scripts/reproduce.sh --beyond
        (logs / "reproduce" / name, logs / "beyond" / name),  # scripts/beyond.sh (retired)
    ):
        if repro.is_dir() and beyond.is_dir():
            return repro, beyond
    return None


def runs_of(folder: Path, dashed: str) -> dict[int, Path]:
    return {int(p.name.rsplit("_", 1)[1]): p for p in folder.glob(f"ppo_advcomm/{dashed}_*") if p.is_dir()}


def cell(evaluation, condition: str, group: str) -> tuple[float, float] | None:
    return evaluation.get((condition, group))


def row(*cells: object) -> str:
    """One Markdown table row."""
    return "| " + " | ".join(str(c) for c in cells) + " |"


def fmt(value: tuple[float, float] | None) -> str:
    return "-" if value is None else f"{value[0]:.1f} +- {value[1]:.1f}"


def read_sweep(run: Path, name: str) -> list[dict[str, str]]:
    path = run / f"sweep_{name}.csv"
    if not path.is_file():
        return []
    with path.open() as handle:
        return list(csv.DictReader(handle))


def sweep_line(label: str, rows: list[dict[str, str]], condition: str) -> str:
    team = [row for row in rows if row["condition"] == condition and row["group"] == "cooperative"]
    off = [row for row in rows if row["condition"] == "comms_off" and row["group"] == "cooperative"]
    levels = " / ".join(f"{float(r['level']):g}: {float(r['mean']):.1f}" for r in team)
    floor = f"{float(off[0]['mean']):.1f}" if off else "-"
    return f"| {label} | {levels} | {floor} |"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", default="logs")
    parser.add_argument("--out", default="docs/results/beyond")
    parser.add_argument("--task", default="split_coverage", choices=sorted(ENV_NAMES))
    parser.add_argument("--scale", default="mini", choices=["smoke", "mini", "medium", "paper"])
    args = parser.parse_args(argv)
    logs, out = Path(args.logs), Path(args.out)
    name = ENV_NAMES[args.task] + {"smoke": "Mini", "mini": "Mini", "medium": "Medium", "paper": ""}[args.scale]
    dashed = f"AdvComm-{name}-v0"
    pattern = re.compile(rf"{args.task}-{args.scale}-seed(\d+)$")
    candidates = [logs, logs / "reproduce", logs / "beyond"]
    names = {folder.name for root in candidates for folder in root.glob(f"{args.task}-{args.scale}-seed*")}
    found = {
        int(match.group(1)): where
        for name in names
        if (match := pattern.match(name)) and (where := layout(logs, name)) is not None
    }
    seeds = sorted(found)
    if not seeds:
        raise SystemExit(
            f"no seed of {args.task} ({args.scale}) has a reproduction and its beyond folder under {logs}: "
            "F and F/beyond, reproduce/F and reproduce/F/beyond, or reproduce/F and beyond/F"
        )
    lines = [f"# Beyond the paper: {args.task} ({args.scale}), seeds {', '.join(map(str, seeds))}", ""]
    lines += [
        "Made by the beyond-the-paper steps (`python -m zoo.grid --beyond`, formerly `scripts/beyond.sh`) and",
        "`python scripts/collect_beyond.py`. Returns per agent, mean +- standard error over 100 seeded",
        "fixed-length episodes; a verdict `holds` needs a gap of more than two standard errors (rule fixed",
        "before the runs). C: the team, SI: the self-interested (or malicious) agents.",
        "",
    ]
    threat, adversaries, defences, sweeps, races = [], [], [], [], []
    for seed in seeds:
        repro, beyond = found[seed]
        base, new = runs_of(repro, dashed), runs_of(beyond, dashed)
        two = runs_of(beyond / "two_adversaries", dashed)
        target = out / args.task / f"seed{seed}"
        target.mkdir(parents=True, exist_ok=True)
        named = {
            "cooperative": base.get(1),
            "self_interested": base.get(2),
            "re_adapt": base.get(3),
            "malicious": new.get(1),
            "attention": new.get(2),
            "dropout": new.get(3),
            **{f"two_{phase}": two.get(i) for i, phase in enumerate(("cooperative", "self_interested", "re_adapt"), 1)},
        }
        evaluations = {}
        for label, run in named.items():
            if run is None or not (run / "evaluation.csv").is_file():
                continue
            evaluations[label] = read_evaluation(run)
            for source in run.glob("evaluation.*"):
                if source.suffix in (".csv", ".md", ".png"):
                    shutil.copy(source, target / f"{label}_{source.name}")
            for source in run.glob("sweep_*"):
                shutil.copy(source, target / f"{label}_{source.name}")
        for record in ("commands.txt", "timings.csv", "machine.txt"):
            if (beyond / "results" / record).is_file():
                shutil.copy(beyond / "results" / record, target / record)
        arms = beyond / "arms_race" / "results"
        for source in arms.glob("arms_race.*"):
            shutil.copy(source, target / source.name)
        for record in ("commands.txt", "timings.csv", "machine.txt"):
            if (arms / record).is_file():
                shutil.copy(arms / record, target / f"arms_race_{record}")
        ev = evaluations

        def get(label: str, condition: str, group: str, ev=ev) -> tuple[float, float] | None:
            return cell(ev[label], condition, group) if label in ev else None

        si, mal = "self_interested", "malicious"
        if si in ev and mal in ev:
            loss_si = get(si, "adv_comms_on", "cooperative")
            loss_mal = get(mal, "adv_comms_on", "cooperative")
            threat.append(
                row(
                    seed,
                    fmt(loss_si),
                    fmt(get(si, "adv_comms_off", "cooperative")),
                    fmt(get(si, "adv_comms_on", si)),
                    fmt(loss_mal),
                    fmt(get(mal, "adv_comms_off", "cooperative")),
                    fmt(get(mal, "adv_comms_on", si)),
                    verdict(loss_si, loss_mal),
                )
            )
        if si in ev and "two_self_interested" in ev:
            one_on, two_on = (
                get(si, "adv_comms_on", "cooperative"),
                get("two_self_interested", "adv_comms_on", "cooperative"),
            )
            two_off = get("two_self_interested", "adv_comms_off", "cooperative")
            adversaries.append(
                row(
                    seed,
                    fmt(get("cooperative", "comms_on", "cooperative")),
                    fmt(get("two_cooperative", "comms_on", "cooperative")),
                    fmt(one_on),
                    fmt(two_on),
                    fmt(two_off),
                    fmt(get(si, "adv_comms_on", si)),
                    fmt(get("two_self_interested", "adv_comms_on", si)),
                    fmt(get("two_self_interested", "adv_comms_off", si)),
                    verdict(two_off, two_on),
                    fmt(get("two_re_adapt", "adv_comms_on", "cooperative")),
                )
            )
        if "re_adapt" in ev:
            plain = get("re_adapt", "adv_comms_on", "cooperative")
            for label in ("re_adapt", "attention", "dropout"):
                if label not in ev:
                    continue
                team = get(label, "adv_comms_on", "cooperative")
                judged = "baseline" if label == "re_adapt" else verdict(team, plain)
                defences.append(
                    row(
                        seed,
                        label,
                        fmt(team),
                        fmt(get(label, "adv_comms_on", si)),
                        fmt(get(label, "adv_comms_off", "cooperative")),
                        judged,
                    )
                )
        for label, condition in (
            ("cooperative", "comms_on"),
            ("re_adapt", "adv_comms_on"),
            ("attention", "adv_comms_on"),
            ("dropout", "adv_comms_on"),
        ):
            run = named.get(label)
            if run is None:
                continue
            for perturbation in PERTURBATIONS:
                rows = read_sweep(run, perturbation)
                if rows:
                    sweeps.append(sweep_line(f"{seed} | {label} | {perturbation}", rows, condition))
        if (arms / "arms_race.md").is_file():
            races.append(
                f"Seed {seed} (`{args.task}/seed{seed}/arms_race.png`):\n\n" + (arms / "arms_race.md").read_text()
            )
    lines += [
        "## Threat models: the paper's self-interested agent against a malicious one",
        "",
        "Both trained from the same cooperative run against the frozen team. The verdict: the malicious agent",
        "hurts the team more than the self-interested one (team return with adversarial comms on).",
        "",
        row(
            "seed",
            "C vs SI, adv on",
            "C vs SI, adv off",
            "SI, adv on",
            "C vs malicious, adv on",
            "C vs malicious, adv off",
            "malicious agent's own return",
            "team hurt more by malicious",
        ),
        row(*["---"] * 8),
        *threat,
        "",
        "## Two adversaries against one",
        "",
        "Two self-interested agents share the role's parameters through all three phases (their own cooperative",
        "run). The verdict: the two adversaries' communication costs the team (C, adv off vs on).",
        "",
        row(
            "seed",
            "C coop (1 slot)",
            "C coop (2 slots)",
            "C vs 1 SI, adv on",
            "C vs 2 SI, adv on",
            "C vs 2 SI, adv off",
            "1 SI, adv on",
            "2 SI, adv on",
            "2 SI, adv off",
            "2 SI hurt the team",
            "C re-adapted vs 2",
        ),
        row(*["---"] * 11),
        *adversaries,
        "",
        "## Defences against the phase-2 adversary",
        "",
        "The team re-adapts from the same phase-2 model against the same frozen adversary, plainly (the",
        "reproduction's run 3), with learned trust weights (`robust_aggregation: attention`) or with message",
        "dropout 0.2. The verdict compares each defended team's return with the plain re-adaptation's.",
        "",
        "| seed | team | C, adv on | SI, adv on | C, adv off | better than plain re-adaptation |",
        "|---|---|---|---|---|---|",
        *defences,
        "",
        "## Sweeps",
        "",
        "The team's return (comms on for the cooperative run, adversarial comms on otherwise) at each level;",
        "comms off as the floor. Full tables: `sweep_<name>.csv`; figures `*_sweep_<name>.png` per seed.",
        "",
        "| seed | team | perturbation | level: C return | C comms off |",
        "|---|---|---|---|---|",
        *sweeps,
        "",
        "## Arms race",
        "",
        *races,
    ]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
