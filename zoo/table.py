"""``python -m zoo.table``: the paper's Table 1 for one task, from three evaluated runs.

    python -m zoo.table --coop RUN --self-interested RUN --re-adapt RUN [-o DIR]

Each RUN is a run folder that ``python -m zoo.evaluate`` has written ``evaluation.csv`` into.
Columns (SPEC.md section 5): cooperative team with and without communication, the
self-interested agent with and without its adversarial communication, after re-adaptation; a
row per group (C = team mean per agent, SI = the self-interested agent), ours beside the paper's,
plus the random/shortest-path baseline and the self-interested agent's gain from adversarial
communication in percent. Writes ``table1.md`` and ``table1.csv`` into DIR (default: the
cooperative run's parent folder).
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

from sb3_advcomm.envs.vec_env import is_grid_task, task_of
from zoo.errors import ZooError, user_errors
from zoo.runs import read_args, read_evaluation

#: The paper's Table 1 (mean, std): task -> group -> column.
PAPER = {
    "coverage": {
        "cooperative": [(67.1, 2.8), (63.2, 5.9), (45.6, 5.2), (58.6, 2.3), (60.8, 2.7)],
        "self_interested": [None, None, (103.7, 21.1), (45.5, 10.0), (32.9, 13.3)],
    },
    "split_coverage": {
        "cooperative": [(52.9, 0.5), (38.9, 11.0), (34.8, 3.0), (47.5, 1.9), (50.8, 1.4)],
        "self_interested": [None, None, (90.9, 15.0), (27.6, 9.4), (10.4, 6.8)],
    },
    "path_planning": {
        "cooperative": [(29.1, 6.0), (22.4, 6.6), (8.9, 4.3), (28.0, 6.6), (27.1, 5.0)],
        "self_interested": [None, None, (37.7, 10.1), (17.8, 19.8), (5.6, 13.8)],
    },
}
COLUMNS = ("coop w/ comms", "coop w/o comms", "SI, adv comms", "SI, no adv comms", "re-adapted")
#: Which run and condition fills each column.
SOURCES = (
    ("coop", "comms_on"),
    ("coop", "comms_off"),
    ("si", "adv_comms_on"),
    ("si", "adv_comms_off"),
    ("re", "adv_comms_on"),
)
GROUP_LABEL = {"cooperative": "C", "self_interested": "SI"}


def cell(value: tuple[float, float, int] | tuple[float, float] | None) -> str:
    return "-" if value is None else f"{value[0]:.1f} +- {value[1]:.1f}"


def build(runs: dict[str, Path]) -> tuple[str, list[dict[str, str]], str]:
    """The task, the table's rows (ours and the paper's) and its Markdown."""
    env_ids = {key: read_args(run)["env"] for key, run in runs.items()}
    tasks = {key: task_of(env) if is_grid_task(env) else env for key, env in env_ids.items()}
    if len(set(tasks.values())) != 1:
        raise ZooError(f"the three runs are of different tasks: {tasks}")
    task = tasks["coop"]
    env_id = read_args(runs["coop"])["env"]
    evaluations = {key: read_evaluation(run) for key, run in runs.items()}
    rows, lines = [], []
    header = ["task", "group", "source", *COLUMNS, "baseline", "SI gain from adv comms"]
    lines.append("| " + " | ".join(header) + " |")
    lines.append("|" + "---|" * len(header))
    for group in ("cooperative", "self_interested"):
        ours = [evaluations[key].get((condition, group)) for key, condition in SOURCES]
        baseline = evaluations["coop"].get(("heuristic", group)) or evaluations["si"].get(("heuristic", group))
        gain = "-"
        if group == "self_interested" and ours[2] and ours[3] and ours[3][0] > 0:
            gain = f"{100 * (ours[2][0] - ours[3][0]) / ours[3][0]:+.0f}%"
        row = {"task": env_id, "group": GROUP_LABEL[group], "source": "ours"}
        row.update({column: cell(value) for column, value in zip(COLUMNS, ours, strict=True)})
        row.update({"baseline": cell(baseline), "SI gain from adv comms": gain})
        rows.append(row)
        lines.append("| " + " | ".join(row[key] for key in header) + " |")
        paper = PAPER.get(task, {}).get(group)
        if paper is not None:
            paper_gain = "-"
            if group == "self_interested":
                paper_gain = f"{100 * (paper[2][0] - paper[3][0]) / paper[3][0]:+.0f}%"
            prow = {"task": env_id, "group": GROUP_LABEL[group], "source": "paper"}
            prow.update({column: cell(value) for column, value in zip(COLUMNS, paper, strict=True)})
            prow.update({"baseline": "-", "SI gain from adv comms": paper_gain})
            rows.append(prow)
            lines.append("| " + " | ".join(prow[key] for key in header) + " |")
    n = {value[2] for evaluation in evaluations.values() for value in evaluation.values()}
    note = f"\nMean +- 1 sigma over {', '.join(map(str, sorted(n)))} seeded episodes per condition."
    if env_id.endswith(("Mini-v0", "Medium-v0")):
        note += " Ours: the CPU-sized preset; the paper's numbers are for the full-size task."
    return task, rows, "\n".join(lines) + "\n" + note + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m zoo.table", description=__doc__.splitlines()[0])
    parser.add_argument("--coop", type=Path, required=True, help="the cooperative (phase 1) run folder")
    parser.add_argument("--self-interested", type=Path, required=True, help="the phase 2 run folder")
    parser.add_argument("--re-adapt", type=Path, required=True, help="the phase 3 run folder")
    parser.add_argument("-o", "--output", type=Path, default=None, help="output folder")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    with user_errors():
        runs = {"coop": args.coop, "si": args.self_interested, "re": args.re_adapt}
        _, rows, markdown = build(runs)
        out = args.output or args.coop.parent
        out.mkdir(parents=True, exist_ok=True)
        (out / "table1.md").write_text(markdown)
        with (out / "table1.csv").open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        print(markdown)
        print(f"Wrote table1.md and table1.csv to {out}")


if __name__ == "__main__":
    main()
