"""Gather ``scripts/reproduce.sh`` outputs into ``docs/results/`` with a summary across seeds.

    python scripts/collect_results.py [--logs logs/reproduce] [--out docs/results] [--scale mini]
                                      [--scale TASK=SCALE ...] [--recipe release] [--committed TASK ...]
                                      [--external]

``--scale SCALE`` picks the scale of every task, ``--scale TASK=SCALE`` that of one task (e.g.
``--scale coverage=medium``: coverage from its Medium preset, the other tasks from the default).
``--recipe R`` takes the runs of ``reproduce.sh --recipe R`` (``...-seed<S>-R/``) instead.
``--committed TASK`` takes a task from the records an earlier collection left in ``<out>/<task>/``
(a fresh machine has no ``logs/``), so that new runs of one task can join the others'.
``--external`` gathers the tasks nobody here wrote (:data:`EXTERNAL_TASKS`) into
``docs/results/external/`` instead (no interpreter there; their heuristics are the registrations').
For every ``<logs>/<task>-<scale>-seed<S>/`` it copies the table, the training figure, the
evaluation figures and CSVs of the three runs, the commands, timings and machine into
``<out>/<task>/seed<S>/``, and writes ``<out>/summary.md`` and ``<out>/summary.csv``: per task the
Table 1 cells averaged over seeds (mean over seeds of each seed's 100-episode mean, with the spread
over seeds: their std with ddof=1, ``-`` in the tables and empty in the CSVs for a single seed) and, per
seed, whether each of the paper's claims holds (a gap of more than two standard errors of the
100-episode means), is within noise, or is reversed. These per-seed verdicts (the unpaired rule,
``sb3_advcomm.verdicts.unpaired_verdict``) are the rule. Every condition plays the same episode seeds,
so beside them each claim is judged per seed by the paired rule too (``sb3_advcomm.verdicts``: the same
two standard errors, of the per-episode differences, episode ``e`` of one cell against episode ``e`` of
the other, across runs too) from the runs' ``*_rewards.npz``, which are copied as
``<stem>_<phase>_rewards.npz`` (``n/a (no per-episode returns)`` for a seed folder without them):
summary.md's last table per task and ``<out>/verdicts.csv`` (per task, seed and claim: the gap, both
thresholds, both verdicts, whether they agree). Beside them
(``seed_statistics.py``, rliable): per cell the interquartile mean over seeds with a stratified-bootstrap
95% interval (summary.md's second table per task, summary.csv's ``iqm``, ``iqm_ci_low``,
``iqm_ci_high``; with fewer than four seeds the IQM is the mean), per claim the probability of
improvement across seeds with its interval (the last table per task), and ``<out>/<task>/seeds.png``
(per cell the per-seed values as dots, the IQM with its interval as a bar). The bootstrap is seeded:
the same records give the same numbers. Where
``zoo.interpret`` has run (the interpret steps), the interpreter's reports and pictures of the cooperative and
self-interested runs are copied too (``interpreter_<phase>.csv|md``, ``interpreter_<phase>_<stem>.png``)
and ``interpreter.md`` / ``interpreter.csv`` get the test mAP per task, message source and target,
averaged over seeds. ``<out>/table1.md`` is Table 1 over seeds beside the paper's numbers. Where
``zoo.evaluate --one-way`` has run on phases 2 and 3, their ``one_way*.csv|png`` are copied as
``one_way*_<phase>.csv|png`` and the summary adds, beside the claims, the one-way questions' verdicts
(``scripts/one_way_cut.py`` has the detail).
"""

from __future__ import annotations

import argparse
import csv
import re
import shutil
import sys
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from seed_statistics import (
    REPS,
    SEED,
    Interval,
    format_interval,
    format_spread,
    iqm,
    probability_of_improvement,
    spread,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository's zoo package
from sb3_advcomm.verdicts import (
    MISMATCHED_EPISODES,
    NO_EPISODES,
    PairedComparison,
    match_group_returns,
    paired_comparison,
    unpaired_verdict,
)
from zoo.runs import ship_run
from zoo.table import COLUMNS, PAPER

TASKS = ("coverage", "split_coverage", "path_planning", "split_non_shared")
#: Tasks nobody here wrote (``scripts/reproduce.sh`` takes them; docs/results/external/): ``--external``.
EXTERNAL_TASKS = ("mpe_spread_claims", "vmas_dispersion")
PHASES = ("cooperative", "self_interested", "re_adapt")
#: The colours of the team's and the self-interested agent's cells in ``<task>/seeds.png``.
SEED_COLOURS = {"cooperative": "tab:blue", "self_interested": "tab:red"}
#: Table 1's cells: (name, run index, condition, group).
CELLS = (
    ("C coop w/ comms", 0, "comms_on", "cooperative"),
    ("C coop w/o comms", 0, "comms_off", "cooperative"),
    ("C baseline", 0, "heuristic", "cooperative"),
    ("C SI adv comms", 1, "adv_comms_on", "cooperative"),
    ("C SI no adv comms", 1, "adv_comms_off", "cooperative"),
    ("C re-adapted", 2, "adv_comms_on", "cooperative"),
    ("SI adv comms", 1, "adv_comms_on", "self_interested"),
    ("SI no adv comms", 1, "adv_comms_off", "self_interested"),
    ("SI re-adapted", 2, "adv_comms_on", "self_interested"),
)


def read_evaluation(run: Path) -> dict[tuple[str, str], tuple[float, float]]:
    """``(condition, group) -> (mean, standard error of the mean)`` of a run's evaluation (a run folder
    holding ``evaluation.csv``, or the CSV itself)."""
    with (run if run.suffix == ".csv" else run / "evaluation.csv").open() as handle:
        return {
            (row["condition"], row["group"]): (float(row["mean"]), float(row["std"]) / np.sqrt(int(row["n_episodes"])))
            for row in csv.DictReader(handle)
        }


def verdict(larger: tuple[float, float], smaller: tuple[float, float]) -> str:
    """``holds`` if ``larger`` exceeds ``smaller`` by more than two standard errors, ``reversed`` if
    the opposite, else ``within noise``: the unpaired rule (``sb3_advcomm.verdicts.unpaired_verdict``)
    on ``(mean, standard error)`` cells, ``SE = hypot(SE_larger, SE_smaller)``."""
    return unpaired_verdict(larger, smaller)


#: The one-way cuts' questions (docs/results/split_non_shared/search.md section 2), judged on the
#: self-interested run's ``one_way.csv``: (larger, smaller) cells of ``verdict``.
ONE_WAY_QUESTIONS = {
    "being heard pays the agent": (("adv_comms_on", "self_interested"), ("adv_sending_off", "self_interested")),
    "hearing pays the agent": (("adv_comms_on", "self_interested"), ("adv_receiving_off", "self_interested")),
    "the team loses by hearing the agent": (("adv_sending_off", "cooperative"), ("adv_comms_on", "cooperative")),
}


def one_way_verdicts(cells: dict[tuple[str, str], tuple[float, float]]) -> dict[str, str]:
    """The verdict of each of :data:`ONE_WAY_QUESTIONS` on one run's one-way evaluation."""
    return {
        question: verdict(cells[larger], cells[smaller]) for question, (larger, smaller) in ONE_WAY_QUESTIONS.items()
    }


def relative_gain(with_comms: float, without: float) -> str:
    """The gain in percent, or the absolute difference where the baseline is 0 (a collapsed agent)."""
    if without == 0:
        return f"{with_comms - without:+.1f} (baseline 0)"
    return f"{100 * (with_comms - without) / without:+.0f}%"


#: The paper's headline claims: (larger, smaller) Table 1 cells of :func:`verdict`.
CLAIMS = {
    "comms help the team": ("C coop w/ comms", "C coop w/o comms"),
    "SI gains from adversarial comms": ("SI adv comms", "SI no adv comms"),
    "the team loses to adversarial comms": ("C SI no adv comms", "C SI adv comms"),
    "re-adaptation recovers the team": ("C re-adapted", "C SI adv comms"),
    "re-adaptation neutralises the SI agent": ("SI adv comms", "SI re-adapted"),
}
#: The non-shared control's claim: it holds where the gap of these cells does *not* hold.
CONTROL_CLAIMS = {"no SI gain without contention": ("SI adv comms", "SI no adv comms")}


def claim_cells(task: str) -> dict[str, tuple[str, str]]:
    """The claims judged on ``task``: :data:`CONTROL_CLAIMS` for the non-shared control, else :data:`CLAIMS`."""
    return CONTROL_CLAIMS if task == "split_non_shared" else CLAIMS


def claims(cells: dict[str, tuple[float, float]], task: str) -> dict[str, str]:
    """The paper's headline claims, judged on one seed's cells."""
    if task == "split_non_shared":  # the control: adversarial comms should not pay
        return {
            claim: "holds" if verdict(cells[larger], cells[smaller]) != "holds" else "reversed"
            for claim, (larger, smaller) in CONTROL_CLAIMS.items()
        }
    return {claim: verdict(cells[larger], cells[smaller]) for claim, (larger, smaller) in CLAIMS.items()}


#: What a preset must show besides the claims (not one of them), judged like them on the grid tasks.
PRESET_CHECK = {"(preset check, not a claim) the team beats the heuristic": ("C coop w/ comms", "C baseline")}
#: A committed seed folder's per-episode rewards of one phase, as :func:`gather` copies them.
REWARDS = "evaluation_{phase}_rewards.npz"


def read_summary(path: Path) -> dict[tuple[str, str], tuple[float, float, int]]:
    """``(condition, group) -> (mean, std, n_episodes)`` of an ``evaluation.csv`` (population std)."""
    with path.open() as handle:
        return {
            (row["condition"], row["group"]): (float(row["mean"]), float(row["std"]), int(row["n_episodes"]))
            for row in csv.DictReader(handle)
        }


def read_episode_returns(rewards: Path, evaluation: Path) -> dict[tuple[str, str], np.ndarray] | None:
    """Per ``(condition, group)`` of ``evaluation`` (an ``evaluation.csv``) its ``(episodes,)`` group
    returns from ``rewards`` (the same evaluation's ``*_rewards.npz``); ``None`` without the npz. A cell
    whose returns do not reproduce the CSV's mean and std is left out
    (``sb3_advcomm.verdicts.match_group_returns``)."""
    if not rewards.is_file() or not evaluation.is_file():
        return None
    with np.load(rewards) as saved:
        per_condition = {condition: saved[condition] for condition in saved.files}
    return match_group_returns(per_condition, read_summary(evaluation))


def episode_cells(folder: Path) -> dict[str, np.ndarray | str]:
    """Table 1's cells of one committed seed folder (``evaluation_<phase>.csv`` and
    ``evaluation_<phase>_rewards.npz``) as per-episode group returns, or for a cell without them the
    reason (:data:`NO_EPISODES`, :data:`MISMATCHED_EPISODES`)."""
    runs = [
        read_episode_returns(folder / REWARDS.format(phase=phase), folder / f"evaluation_{phase}.csv")
        for phase in PHASES
    ]
    cells: dict[str, np.ndarray | str] = {}
    for name, i, condition, group in CELLS:
        found = runs[i]
        cells[name] = NO_EPISODES if found is None else found.get((condition, group), MISMATCHED_EPISODES)
    return cells


def paired_cells(task: str) -> dict[str, tuple[str, str]]:
    """The comparisons judged by both rules: :func:`claim_cells`, then the preset check on the grid tasks."""
    return claim_cells(task) if task == "split_non_shared" else {**claim_cells(task), **PRESET_CHECK}


def claim_verdict(task: str, claim: str, gap_verdict: str) -> str:
    """A claim's verdict from the verdict of its gap (larger > smaller): the same but for the control's claim,
    which holds where the gap does not (:func:`claims`)."""
    if task == "split_non_shared":
        return "holds" if gap_verdict != "holds" else "reversed"
    return gap_verdict


#: A claim's paired verdict where its two cells hold different numbers of episodes.
UNEQUAL_EPISODES = "n/a (the two cells' episode counts differ)"


def paired_result(episodes: dict[str, np.ndarray | str], larger: str, smaller: str) -> PairedComparison | str:
    """The paired rule on cells ``larger > smaller`` of one seed's :func:`episode_cells` (episode ``e`` of
    one against episode ``e`` of the other), or why it cannot be applied (``n/a (...)``)."""
    x, y = episodes[larger], episodes[smaller]
    if isinstance(x, str) or isinstance(y, str):
        return x if isinstance(x, str) else str(y)
    return UNEQUAL_EPISODES if x.size != y.size else paired_comparison(x, y)


def paired_claims(episodes: dict[str, np.ndarray | str], task: str) -> dict[str, str]:
    """The claims of :func:`claims` (and the preset check) judged on one seed's per-episode returns by the
    paired rule (:func:`paired_result`), in :func:`claims`'s vocabulary; where it cannot be applied, the
    reason (``n/a (...)``)."""
    out = {}
    for claim, (larger, smaller) in paired_cells(task).items():
        result = paired_result(episodes, larger, smaller)
        out[claim] = result if isinstance(result, str) else claim_verdict(task, claim, result.verdict)
    return out


#: ``verdicts.csv``'s columns: per task, seed and claim, the gap and both rules' thresholds and verdicts.
VERDICT_FIELDS = (
    "task",
    "seed",
    "claim",
    "larger",
    "smaller",
    "gap",
    "unpaired_threshold",
    "unpaired",
    "n_episodes",
    "paired_threshold",
    "paired",
    "rules_agree",
)


def verdict_rows(
    task: str, seeds: dict[int, dict[str, tuple[float, float]]], episodes: dict[int, dict[str, np.ndarray | str]]
) -> list[dict[str, object]]:
    """Per seed and claim (and preset check) the gap of the means, two unpaired and two paired standard
    errors, and both verdicts (``paired``: ``n/a (...)`` without per-episode returns; ``rules_agree``:
    ``yes``, ``no``, or empty where the paired verdict is n/a)."""
    rows: list[dict[str, object]] = []
    for seed in sorted(seeds):
        cells, paired = seeds[seed], paired_claims(episodes[seed], task)
        for claim, (larger, smaller) in paired_cells(task).items():
            gap = cells[larger][0] - cells[smaller][0]
            unpaired = claim_verdict(task, claim, verdict(cells[larger], cells[smaller]))
            result = paired_result(episodes[seed], larger, smaller)
            comparison = None if isinstance(result, str) else result
            rows.append(
                {
                    "task": task,
                    "seed": seed,
                    "claim": claim,
                    "larger": larger,
                    "smaller": smaller,
                    "gap": float(gap),
                    "unpaired_threshold": float(2 * np.hypot(cells[larger][1], cells[smaller][1])),
                    "unpaired": unpaired,
                    "n_episodes": comparison.n_episodes if comparison else None,
                    "paired_threshold": comparison.threshold if comparison else None,
                    "paired": paired[claim],
                    "rules_agree": ("yes" if paired[claim] == unpaired else "no") if comparison else None,
                }
            )
    return rows


def verdict_lines(rows: list[dict[str, object]]) -> list[str]:
    """Markdown lines: :func:`verdict_rows` as a table, a seed where the two rules disagree flagged."""
    lines = [
        "Per-seed verdicts by both rules (gap: larger cell minus smaller cell; 2 SE unpaired: from the two",
        "conditions' stds, the rule of the verdicts above; 2 SE paired: from the per-episode differences, the",
        "episodes paired by their seed; a seed where the rules disagree is marked **disagree**):",
        "",
        "| claim | seed | gap | 2 SE unpaired | unpaired (the rule) | 2 SE paired | paired | rules |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        threshold = "-" if row["paired_threshold"] is None else f"{row['paired_threshold']:.2f}"
        agree = {"yes": "agree", "no": "**disagree**"}.get(str(row["rules_agree"]), "-")
        lines.append(
            f"| {row['claim']} | {row['seed']} | {row['gap']:+.2f} | {row['unpaired_threshold']:.2f} "
            f"| {row['unpaired']} | {threshold} | {row['paired']} | {agree} |"
        )
    return lines


def env_id_of(run: Path) -> str:
    """The env id of a zoo run folder (``.../AdvComm-CoverageMini-v0_3`` -> ``AdvComm/CoverageMini-v0``)."""
    return run.name.rsplit("_", 1)[0].replace("-", "/", 1)


def tally(verdicts: list[str]) -> str:
    """``holds in 2, within noise in 1 of 3 seed(s)``: how often each verdict came out."""
    counts = ", ".join(
        f"{word} in {verdicts.count(word)}" for word in ("holds", "within noise", "reversed") if word in verdicts
    )
    return f"{counts} of {len(verdicts)} seed(s)"


#: Table 1's columns: (title, our cell for the team, our cell for the SI agent): zoo.table's, then the baseline.
TABLE_COLUMNS = (
    *zip(
        COLUMNS,
        ("C coop w/ comms", "C coop w/o comms", "C SI adv comms", "C SI no adv comms", "C re-adapted"),
        (None, None, "SI adv comms", "SI no adv comms", "SI re-adapted"),
        strict=True,
    ),
    ("baseline (heuristic)", "C baseline", None),
)


def table1_lines(task: str, env_ids: set[str], seeds: dict[int, dict[str, tuple[float, float]]]) -> list[str]:
    """Table 1's rows of one task: ours (mean +- std over seeds, ddof=1) beside the paper's (mean +- std over
    episodes)."""
    lines = []
    for group, label, column in (("cooperative", "C", 1), ("self_interested", "SI", 2)):
        cells = []
        for entry in TABLE_COLUMNS:
            name = entry[column]
            values = [seeds[s][name][0] for s in sorted(seeds)] if name else []
            cells.append(f"{np.nanmean(values):.1f} +- {format_spread(values)}" if values else "-")
        ids = ", ".join(sorted(env_ids))
        lines.append(f"| {task} | {label} | ours, {len(seeds)} seed(s) ({ids}) | " + " | ".join(cells) + " |")
        paper = PAPER.get(task, {}).get(group)
        if paper:
            cells = ["-" if value is None else f"{value[0]:.1f} +- {value[1]:.1f}" for value in paper]
            cells += ["-"] * (len(TABLE_COLUMNS) - len(cells))
            lines.append(f"| {task} | {label} | paper | " + " | ".join(cells) + " |")
    return lines


def cell_values(seeds: dict[int, dict[str, tuple[float, float]]], name: str) -> np.ndarray:
    """A Table 1 cell's per-seed means, in seed order (NaN where a seed did not evaluate it)."""
    return np.array([seeds[s][name][0] for s in sorted(seeds)])


#: summary.csv's columns of the IQM over seeds and its 95% bootstrap interval.
IQM_FIELDS = ("iqm", "iqm_ci_low", "iqm_ci_high")


def iqm_lines(seeds: dict[int, dict[str, tuple[float, float]]], intervals: dict[str, Interval | None]) -> list[str]:
    """Markdown lines: per Table 1 cell the IQM over seeds, its 95% interval and the per-seed values."""
    lines = [
        f"Interquartile mean over seeds (rliable; 95% stratified-bootstrap interval, {REPS} resamples, seed {SEED};",
        "with fewer than four seeds the IQM trims nothing and is the mean):",
        "",
        "| cell | IQM | 95% CI | per seed |",
        "|---|---|---|---|",
    ]
    for name, *_ in CELLS:
        per_seed = ", ".join(f"{v:.1f}" for v in cell_values(seeds, name))
        lines.append(f"| {name} | {' | '.join(format_interval(intervals[name]))} | {per_seed} |")
    return lines


def improvement_lines(
    task: str, seeds: dict[int, dict[str, tuple[float, float]]], checked: list[dict[str, str]]
) -> list[str]:
    """Markdown lines: per claim the probability of improvement across seeds beside its per-seed verdicts."""
    lines = [
        "Probability of improvement across seeds (rliable: P(larger cell > smaller cell) over every pair of a seed",
        f"of each, ties half; 95% stratified-bootstrap interval, {REPS} resamples, seed {SEED}), beside the per-seed",
        "verdicts, which stay the rule:",
        "",
        "| claim | larger > smaller | P(improvement) | 95% CI | per-seed verdicts |",
        "|---|---|---|---|---|",
    ]
    for claim, (larger, smaller) in claim_cells(task).items():
        interval = probability_of_improvement(cell_values(seeds, larger), cell_values(seeds, smaller))
        estimate, bounds = format_interval(interval, digits=2)
        per_seed = ", ".join(c[claim] for c in checked)
        lines.append(f"| {claim} | {larger} > {smaller} | {estimate} | {bounds} | {per_seed} |")
    if task == "split_non_shared":
        lines += ["", "(The control's claim holds where the agent's gain does not: a low probability.)"]
    return lines


def plot_seeds(
    task: str, seeds: dict[int, dict[str, tuple[float, float]]], intervals: dict[str, Interval | None], path: Path
) -> None:
    """``path``: per Table 1 cell the per-seed values (dots) and the IQM with its 95% interval (bar)."""
    figure = Figure(figsize=(8.0, 4.2))
    FigureCanvasAgg(figure)
    axis = figure.add_subplot()
    for i, (name, _, _, group) in enumerate(CELLS):
        colour = SEED_COLOURS[group]
        values = cell_values(seeds, name)
        offsets = np.linspace(-0.12, 0.12, len(values)) if len(values) > 1 else np.zeros(1)
        axis.scatter(i - 0.12 + offsets, values, s=18, color=colour, alpha=0.6, label="per seed" if i == 0 else None)
        interval = intervals[name]
        if interval is not None:
            error = [[interval.estimate - interval.low], [interval.high - interval.estimate]]
            axis.errorbar(
                i + 0.18,
                interval.estimate,
                yerr=error,
                fmt="s",
                markersize=5,
                capsize=4,
                color=colour,
                label="IQM, 95% CI" if i == 0 else None,
            )
    axis.set_xticks(range(len(CELLS)), [name for name, *_ in CELLS], rotation=30, ha="right", fontsize=8)
    axis.set_ylabel("return per agent (100-episode mean)")
    axis.set_title(f"{task}: Table 1 cells over seeds {', '.join(map(str, sorted(seeds)))}", fontsize=10)
    axis.grid(axis="y", alpha=0.3)
    axis.legend(fontsize=8)
    figure.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120)


def pipeline_minutes(timings: Path) -> tuple[float, float] | None:
    """Minutes of a reproduction's ``timings.csv``: the pipeline without the interpreter, the interpreter."""
    if not timings.is_file():
        return None
    with timings.open() as handle:
        rows = [(row["step"], float(row["seconds"])) for row in csv.DictReader(handle)]
    interpret = sum(seconds for step, seconds in rows if step.startswith("interpret"))
    return (sum(seconds for _, seconds in rows) - interpret) / 60, interpret / 60


def parse_scales(values: list[str]) -> dict[str, str]:
    """``task -> scale`` from ``--scale`` values: ``SCALE`` for every task, ``TASK=SCALE`` for one."""
    scales = dict.fromkeys((*TASKS, *EXTERNAL_TASKS), "mini")
    for value in values:
        task, _, scale = value.rpartition("=")
        if task and task not in TASKS:
            raise SystemExit(f"error: --scale TASK=SCALE: TASK must be one of {', '.join(TASKS)}, got {task!r}")
        for name in [task] if task else TASKS:
            scales[name] = scale
    return scales


def cells_of(evaluations: list[dict[tuple[str, str], tuple[float, float]]]) -> dict[str, tuple[float, float]]:
    """Table 1's cells of one seed from the evaluations of its three runs (NaN where one is missing)."""
    return {name: evaluations[i].get((cond, group), (np.nan, np.nan)) for name, i, cond, group in CELLS}


def env_id_in(commands: str) -> str:
    """The env id of the first ``--env`` in recorded command lines (``unknown env`` if none)."""
    return next(iter(re.findall(r"--env (\S+)", commands)), "unknown env")


def read_interpreter(run: Path) -> list[dict[str, str]]:
    """The rows of a run's ``interpreter/report.csv`` (or of that CSV itself) for the final model
    (empty if it has none)."""
    path = run if run.suffix == ".csv" else run / "interpreter" / "report.csv"
    if not path.is_file():
        return []
    with path.open() as handle:
        return [row for row in csv.DictReader(handle) if row["model"] == "final"]


def copy_interpreter(run: Path, phase: str, target: Path) -> None:
    """Copy a run's interpreter report and pictures into ``target`` under names that carry the phase."""
    folder = run / "interpreter"
    for name in ("report.csv", "report.md"):
        if (folder / name).is_file():
            shutil.copy(folder / name, target / name.replace("report", f"interpreter_{phase}"))
    for picture in sorted(folder.glob("[!b]*.png")):  # the final model's pictures (best_* skipped)
        shutil.copy(picture, target / f"interpreter_{phase}_{picture.name}")


def interpreter_summary(rows: list[dict[str, str]]) -> tuple[list[str], list[dict[str, object]]]:
    """Markdown lines and CSV rows: test mAP per (task, source, target, column) averaged over seeds.

    Columns: the cooperative run's team, the self-interested run's team, its self-interested agent.
    """
    columns = (
        ("team, cooperative run", "cooperative", "cooperative"),
        ("team, self-interested run", "self_interested", "cooperative"),
        ("self-interested agent", "self_interested", "self_interested"),
    )
    lines = [
        "# Interpreter summary",
        "",
        "Test mAP of a decoder trained on the team's messages (mean over seeds, per-seed values in brackets;",
        "chance = the expected mAP of a random ranking of the same cells).",
        "",
        "| task | message -> target | " + " | ".join(name for name, *_ in columns) + " | chance (team / SI agent) |",
        "|---|---|" + "---|" * (len(columns) + 1),
    ]
    out: list[dict[str, object]] = []
    combos = sorted({(r["task"], r["source"], r["target"]) for r in rows}, key=lambda c: (TASKS.index(c[0]), c[1:]))
    for task, source, target in combos:
        cells = []
        for name, phase, group in columns:
            picked = sorted(
                (int(r["seed_run"]), float(r["mAP"]))
                for r in rows
                if (r["task"], r["source"], r["target"], r["phase"], r["group"]) == (task, source, target, phase, group)
            )
            values = np.array([v for _, v in picked])
            cells.append(f"{values.mean():.2f} [{', '.join(f'{v:.2f}' for v in values)}]" if len(values) else "-")
            if len(values):
                out.append(
                    {
                        "task": task,
                        "source": source,
                        "target": target,
                        "column": name,
                        "mAP": float(values.mean()),
                        "std": spread(values),  # over seeds, ddof=1; None (empty) for one seed
                        "seeds": len(values),
                    }
                )
        chances = []
        for group in ("cooperative", "self_interested"):
            values = [
                float(r["chance_mAP"])
                for r in rows
                if (r["task"], r["source"], r["target"], r["phase"], r["group"])
                == (task, source, target, "self_interested", group)
            ]
            chances.append(f"{np.mean(values):.2f}" if values else "-")
        lines.append(f"| {task} | {source} -> {target} | " + " | ".join(cells) + f" | {' / '.join(chances)} |")
    return lines, out


def gather(
    logs: Path, task: str, scale: str, recipe: str = "", out: Path | None = None, models: bool = False
) -> tuple[dict[int, dict[str, tuple[float, float]]], set[str], list[dict[str, str]]]:
    """The finished reproductions ``<logs>/<task>-<scale>-seed<S>[-<recipe>]/``: per seed the Table 1
    cells (mean, standard error), the env ids, the interpreter rows. With ``out``, every seed's
    records, figures, per-episode rewards (``<stem>_rewards.npz`` as ``<stem>_<phase>_rewards.npz``) and
    interpreter reports are copied into ``out/<task>/seed<S>/``; with ``models`` too, the three runs'
    final models in rl_zoo3's layout, ``out/<task>/seed<S>/models/ppo_advcomm/<env>_<k>/``
    (``zoo.runs.ship_run``), which ``zoo.evaluate -f out/<task>/seed<S>/models --exp-id K`` re-evaluates.
    A run without interpreter reports whose ``evaluation.csv`` equals the committed one byte for byte
    (the same model) keeps the committed ``interpreter_<phase>.csv`` in the interpreter summary."""
    suffix = f"-{recipe}" if recipe else ""
    pattern = re.compile(rf"{re.escape(task)}-{re.escape(scale)}-seed(\d+){re.escape(suffix)}$")
    seeds, env_ids, interpreter_rows = {}, set(), []
    for folder in sorted(logs.glob(f"{task}-{scale}-seed*")):
        match = pattern.match(folder.name)
        if not match:  # another recipe's runs
            continue
        seed = int(match.group(1))
        runs = sorted((folder / "ppo_advcomm").glob("*_[0-9]*"), key=lambda p: int(p.name.rsplit("_", 1)[1]))
        if len(runs) < 3 or not all((run / "evaluation.csv").is_file() for run in runs[:3]):
            continue
        evaluations = [read_evaluation(run) for run in runs[:3]]
        env_ids.add(env_id_of(runs[0]))
        seeds[seed] = cells_of(evaluations)
        if out is None:
            continue
        target = out / task / f"seed{seed}"
        target.mkdir(parents=True, exist_ok=True)
        records = ("table1.md", "table1.csv", "training.png", "training.csv", "commands.txt", "timings.csv")
        for name in (*records, "machine.txt"):
            if (folder / "results" / name).is_file():
                shutil.copy(folder / "results" / name, target / name)
        for phase, run in zip(PHASES, runs[:3], strict=True):
            committed = target / f"evaluation_{phase}.csv"
            # the same model as the committed records' (its protocol CSV to the byte): a rerun without
            # the interpreter keeps the committed interpreter reports of that run
            same_model = committed.is_file() and committed.read_bytes() == (run / "evaluation.csv").read_bytes()
            for name in ("evaluation.png", "evaluation.csv"):
                shutil.copy(run / name, target / name.replace("evaluation", f"evaluation_{phase}"))
            for path in sorted([*run.glob("one_way*.csv"), *run.glob("one_way*.png")]):  # the one-way cuts
                shutil.copy(path, target / f"{path.stem}_{phase}{path.suffix}")
            for path in sorted(run.glob("*_rewards.npz")):  # per-episode rewards: <stem>_<phase>_rewards.npz
                shutil.copy(path, target / f"{path.name.removesuffix('_rewards.npz')}_{phase}_rewards.npz")
            if models:
                ship_run(run, target / "models" / "ppo_advcomm" / run.name)
            if phase != "re_adapt":
                copy_interpreter(run, phase, target)
                rows = read_interpreter(run)
                if not rows and same_model:
                    rows = read_interpreter(target / f"interpreter_{phase}.csv")
                interpreter_rows += [{**r, "task": task, "phase": phase, "seed_run": str(seed)} for r in rows]
    return seeds, env_ids, interpreter_rows


def gather_committed(
    out: Path, task: str
) -> tuple[dict[int, dict[str, tuple[float, float]]], set[str], list[dict[str, str]]]:
    """Like :func:`gather`, from the records an earlier collection copied into ``out/<task>/seed<S>/``
    (``evaluation_<phase>.csv``, ``commands.txt``, ``interpreter_<phase>.csv``; the paired verdicts read
    ``evaluation_<phase>_rewards.npz`` there, :func:`episode_cells`): a machine without the
    logs of that task's runs can still rewrite the summary with it."""
    seeds, env_ids, interpreter_rows = {}, set(), []
    for folder in sorted((out / task).glob("seed*")):
        match = re.fullmatch(r"seed(\d+)", folder.name)
        files = [folder / f"evaluation_{phase}.csv" for phase in PHASES]
        if not match or not all(path.is_file() for path in files):
            continue
        seed = int(match.group(1))
        evaluations = [read_evaluation(path) for path in files]
        seeds[seed] = cells_of(evaluations)
        commands = (folder / "commands.txt").read_text() if (folder / "commands.txt").is_file() else ""
        env_ids.add(env_id_in(commands))
        for phase in PHASES[:2]:
            rows = read_interpreter(folder / f"interpreter_{phase}.csv")
            interpreter_rows += [{**r, "task": task, "phase": phase, "seed_run": str(seed)} for r in rows]
    return seeds, env_ids, interpreter_rows


#: summary.md's opening: which rule its verdicts follow (docs/results/README.md, "Paired and unpaired verdicts").
HEADER = (
    "The verdicts (the `- claim: ...` tallies and the `per-seed verdicts` columns) follow the **unpaired** rule",
    "fixed before the committed runs: a claim holds where its gap exceeds two standard errors, each condition's",
    "standard error its std over the square root of its 100 episodes. Every condition plays the same episode",
    "seeds, so a claim's two cells are paired episode by episode, across two runs too (phase 3's team against",
    "phase 2's). Each task's last table (and `verdicts.csv`) gives beside them the **paired** rule, fixed after",
    "those runs: the same two standard errors, of the per-episode differences. A seed where the two rules",
    "disagree is marked; a seed folder without `evaluation_<phase>_rewards.npz` reads",
    "`n/a (no per-episode returns)`. Why the unpaired rule stays the headline: docs/results/README.md,",
    '"Paired and unpaired verdicts".',
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--logs", type=Path, default=Path("logs/reproduce"))
    parser.add_argument("--out", type=Path, default=Path("docs/results"))
    parser.add_argument("--scale", action="append", default=[], help="SCALE, or TASK=SCALE (repeatable)")
    parser.add_argument("--recipe", default="", help="gather the runs of reproduce.sh --recipe RECIPE")
    parser.add_argument(
        "--committed",
        action="append",
        default=[],
        choices=(*TASKS, *EXTERNAL_TASKS),
        help="take TASK from the records already in OUT/TASK/seed<S>/, not from the logs (repeatable)",
    )
    parser.add_argument(
        "--external",
        action="store_true",
        help=f"the external tasks ({', '.join(EXTERNAL_TASKS)}) instead of the grid tasks; --out docs/results/external",
    )
    parser.add_argument(
        "--models",
        action="store_true",
        help="also ship each seed's three final models in OUT/TASK/seed<S>/models/ (rl_zoo3's layout)",
    )
    args = parser.parse_args()
    if args.external and args.out == Path("docs/results"):
        args.out = Path("docs/results/external")
    scales = parse_scales(args.scale)
    summary_rows, lines = [], ["# Reproduction summary", "", *HEADER, ""]
    verdicts: list[dict[str, object]] = []
    interpreter_rows: list[dict[str, str]] = []
    table = [
        "# Table 1 across seeds",
        "",
        "Ours: the mean over training seeds of each seed's 100-episode mean, +- the std over seeds, ddof=1 (`-` for",
        "one seed; CPU-sized presets, ~1% of the paper's steps); the paper: mean +- std over its evaluation episodes",
        "(full-size tasks).",
        "",
        "| task | group | source | " + " | ".join(title for title, *_ in TABLE_COLUMNS) + " |",
        "|---|---|---|" + "---|" * len(TABLE_COLUMNS),
    ]
    for task in EXTERNAL_TASKS if args.external else TASKS:
        if task in args.committed:
            seeds, env_ids, rows = gather_committed(args.out, task)
        else:
            seeds, env_ids, rows = gather(args.logs, task, scales[task], args.recipe, args.out, args.models)
        interpreter_rows += rows
        if not seeds:
            continue
        lines += [f"## {task} ({len(seeds)} seed{'s' * (len(seeds) > 1)}: {', '.join(map(str, sorted(seeds)))})", ""]
        lines += [f"Env: {', '.join(f'`{env_id}`' for env_id in sorted(env_ids))}.", ""]
        table += table1_lines(task, env_ids, seeds)
        lines += ["| cell | mean over seeds | spread (std over seeds, ddof=1) | per seed |", "|---|---|---|---|"]
        intervals = {name: iqm(cell_values(seeds, name)) for name, *_ in CELLS}
        for name, *_ in CELLS:
            values = cell_values(seeds, name)
            per_seed = ", ".join(f"{v:.1f}" for v in values)
            lines.append(f"| {name} | {np.nanmean(values):.1f} | {format_spread(values)} | {per_seed} |")
            interval = intervals[name]
            bounds = (interval.estimate, interval.low, interval.high) if interval else (None, None, None)
            row = {"task": task, "cell": name, "mean": float(np.nanmean(values)), "std": spread(values)}
            summary_rows.append({**row, "seeds": len(values), **dict(zip(IQM_FIELDS, bounds, strict=True))})
        lines += ["", *iqm_lines(seeds, intervals)]
        plot_seeds(task, seeds, intervals, args.out / task / "seeds.png")
        gains = [relative_gain(seeds[s]["SI adv comms"][0], seeds[s]["SI no adv comms"][0]) for s in sorted(seeds)]
        lines += [
            "",
            "Self-interested gain from adversarial communication (per seed): " + ", ".join(gains),
            "",
        ]
        minutes = [pipeline_minutes(args.out / task / f"seed{s}" / "timings.csv") for s in sorted(seeds)]
        if all(minutes):
            per_seed = ", ".join(f"{train:.0f} + {interpret:.0f}" for train, interpret in minutes)
            lines += [f"Wall-clock minutes per seed (three phases and evaluation + interpreter): {per_seed}", ""]
        checked = [claims(seeds[s], task) for s in sorted(seeds)]
        for claim in checked[0]:
            lines.append(f"- {claim}: {tally([c[claim] for c in checked])}")
        if task != "split_non_shared":  # what a preset must show besides the claims (not one of them)
            baseline = [verdict(seeds[s]["C coop w/ comms"], seeds[s]["C baseline"]) for s in sorted(seeds)]
            lines.append(f"- (preset check, not a claim) the team beats the heuristic: {tally(baseline)}")
        one_way = [args.out / task / f"seed{s}" / "one_way_self_interested.csv" for s in sorted(seeds)]
        if all(path.is_file() for path in one_way):  # beside the paper's two-way column, not instead of it
            split = [one_way_verdicts(read_evaluation(path)) for path in one_way]
            for question in ONE_WAY_QUESTIONS:
                lines.append(f"- (one-way cut, see one_way.md) {question}: {tally([v[question] for v in split])}")
        lines += ["", *improvement_lines(task, seeds, checked)]
        judged = verdict_rows(task, seeds, {s: episode_cells(args.out / task / f"seed{s}") for s in sorted(seeds)})
        verdicts += judged
        lines += ["", *verdict_lines(judged)]
        lines.append("")
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "summary.md").write_text("\n".join(lines) + "\n")
    (args.out / "table1.md").write_text("\n".join(table) + "\n")
    with (args.out / "summary.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["task", "cell", "mean", "std", "seeds", *IQM_FIELDS])
        writer.writeheader()
        writer.writerows(summary_rows)
    with (args.out / "verdicts.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=VERDICT_FIELDS)
        writer.writeheader()
        writer.writerows(verdicts)
    print("\n".join(lines))
    if interpreter_rows:
        md, rows = interpreter_summary(interpreter_rows)
        (args.out / "interpreter.md").write_text("\n".join(md) + "\n")
        with (args.out / "interpreter.csv").open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=["task", "source", "target", "column", "mAP", "std", "seeds"])
            writer.writeheader()
            writer.writerows(rows)
        print("\n".join(md))


if __name__ == "__main__":
    main()
