"""``python -m zoo.arms_race``: both roles' returns, round by round, of an arms race.

    python -m zoo.arms_race COOP SI_1 RE_1 [SI_2 RE_2 ...] [-o DIR]

An arms race (``python -m zoo.grid --arms-race K``) starts from one cooperative run and alternates the other
two phases: round ``r`` is a self-interested run trained from round ``r - 1``'s re-adapted model
(round 1: from the cooperative run), then a re-adapt run trained from it. The RUNs are those run
folders in training order, each evaluated by ``python -m zoo.evaluate``; they must be of one env
and chain (phases ``cooperative, self_interested, re_adapt, self_interested, ...``, each run's
``-i`` the model of the run before), else one ``error:`` line and exit status 2.

Writes into DIR (default: the cooperative run's parent folder):

- ``arms_race.csv``: a row per run, group and condition of its evaluation (``round, phase, exp_id,
  group, condition, mean, std, n_episodes``; round 0 is the cooperative run);
- ``arms_race.md``: a row per run: the team's return with communication on, the self-interested
  agent's with and without its adversarial communication, and its gain from it;
- ``arms_race.png``: the team's and the self-interested agent's mean return per agent with
  communication on (``comms_on`` in the cooperative run, ``adv_comms_on`` after), 1-sigma error
  bars, against the round: the self-interested phase of round ``r`` at ``r - 1/2``, its re-adapt
  phase at ``r``.

A command of its own, not a ``--rounds`` mode of ``zoo.table``: ``zoo.table`` is the paper's
Table 1 (three fixed runs beside the paper's numbers), this takes any number of rounds, checks
that they chain, has no paper to compare with and draws a figure. Both read ``evaluation.csv``
through ``zoo.runs.read_evaluation``.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path
from typing import Any, NamedTuple

import matplotlib.pyplot as plt

from sb3_advcomm.evaluation import CONDITIONS, GROUPS
from sb3_advcomm.plotting import GROUP_COLOURS
from sb3_advcomm.roles import COOPERATIVE, RE_ADAPT, SELF_INTERESTED
from zoo.errors import ZooError, user_errors
from zoo.plot_training import PHASE_SHADES
from zoo.runs import dashed, read_args, read_evaluation

#: Columns of ``arms_race.csv``.
FIELDS = ("round", "phase", "exp_id", "group", "condition", "mean", "std", "n_episodes")
#: The condition with the self-interested agent's communication on, per phase ("comms on" in the figure).
COMMS_ON = {COOPERATIVE: "comms_on", SELF_INTERESTED: "adv_comms_on", RE_ADAPT: "adv_comms_on"}
PHASE_LABEL = {COOPERATIVE: "coop", SELF_INTERESTED: "SI", RE_ADAPT: "re-adapt"}

Evaluation = dict[tuple[str, str], tuple[float, float, int]]


class RoundRun(NamedTuple):
    """One run of an arms race: its round, phase, rl_zoo3 id, folder and evaluation."""

    round: int
    phase: str
    exp_id: int
    folder: Path
    evaluation: Evaluation

    @property
    def x(self) -> float:
        """Where the run stands on the round axis: a self-interested phase half a round early."""
        return self.round - 0.5 if self.phase == SELF_INTERESTED else float(self.round)

    def comms_on(self, group: str) -> tuple[float, float, int] | None:
        return self.evaluation.get((COMMS_ON[self.phase], group))


def expected_phase(index: int) -> str:
    """The phase of the ``index``-th run (from 0) of an arms race."""
    return COOPERATIVE if index == 0 else SELF_INTERESTED if index % 2 else RE_ADAPT


def exp_id_of(folder: Path, env_id: str) -> int:
    """The id in an rl_zoo3 run folder's name ``<env>_<id>``."""
    prefix, _, suffix = folder.name.rpartition("_")
    if prefix != dashed(env_id) or not suffix.isdigit():
        raise ZooError(f"{folder} is not named like an rl_zoo3 run folder of {env_id} ({dashed(env_id)}_<id>)")
    return int(suffix)


def continues(start: str, previous: Path, env_id: str) -> bool:
    """Whether ``-i start`` names the final or the best model of the run folder ``previous``.

    Judged by the model's folder and file name (the path in ``args.yml`` is as the user typed it,
    perhaps relative to another folder); where both files exist, they must be the same file.
    """
    if not start:
        return False
    path = Path(start)
    if path.parent.name != previous.name or path.name not in (f"{dashed(env_id)}.zip", "best_model.zip"):
        return False
    model = previous / path.name
    return not (path.is_file() and model.is_file()) or path.samefile(model)


def read_rounds(runs: list[Path]) -> tuple[str, list[RoundRun]]:
    """The env id and the runs of an arms race, checked to be one env's chained phases and evaluated."""
    if len(runs) < 3 or len(runs) % 2 == 0:
        raise ZooError(
            "give the cooperative run, then each round's self-interested and re-adapt runs "
            f"(1 + 2 x rounds folders, at least 3); got {len(runs)}"
        )
    missing = [str(folder) for folder in runs if not folder.is_dir()]
    if missing:
        raise ZooError(f"no run folder {', '.join(missing)}")
    env_id = read_args(runs[0])["env"]
    rounds = []
    for index, folder in enumerate(runs):
        args = read_args(folder)
        if args["env"] != env_id:
            raise ZooError(f"{folder} is a run of {args['env']}, not of {env_id} like {runs[0]}")
        phase, expected = str(args.get("phase", COOPERATIVE)), expected_phase(index)
        if phase != expected:
            raise ZooError(
                f"{folder} is a {phase} run, but run {index + 1} of an arms race is {expected} "
                "(cooperative, then self_interested and re_adapt per round)"
            )
        if index > 0 and not continues(str(args.get("trained_agent") or ""), runs[index - 1], env_id):
            start = args.get("trained_agent") or "nothing (no -i)"
            raise ZooError(
                f"the rounds do not chain: {folder} was trained from {start}, not from the model of {runs[index - 1]}"
            )
        evaluation = read_evaluation(folder)
        groups = (COOPERATIVE,) if phase == COOPERATIVE else GROUPS
        for group in groups:
            if (COMMS_ON[phase], group) not in evaluation:
                raise ZooError(
                    f"{folder / 'evaluation.csv'} has no {COMMS_ON[phase]} return of the {group} group "
                    f"(a {phase} run): run python -m zoo.evaluate on it again"
                )
        rounds.append(RoundRun((index + 1) // 2, phase, exp_id_of(folder, env_id), folder, evaluation))
    return env_id, rounds


def _order(key: tuple[str, str]) -> tuple[int, str, int]:
    condition, group = key
    known = CONDITIONS.index(condition) if condition in CONDITIONS else len(CONDITIONS)
    return known, condition, GROUPS.index(group) if group in GROUPS else len(GROUPS)


def table_rows(rounds: list[RoundRun]) -> list[dict[str, Any]]:
    """The rows of ``arms_race.csv``: every (condition, group) of every run's evaluation."""
    return [
        {
            "round": run.round,
            "phase": run.phase,
            "exp_id": run.exp_id,
            "group": group,
            "condition": condition,
            "mean": mean,
            "std": std,
            "n_episodes": n,
        }
        for run in rounds
        for (condition, group), (mean, std, n) in sorted(run.evaluation.items(), key=lambda item: _order(item[0]))
    ]


def cell(value: tuple[float, float, int] | None) -> str:
    return "-" if value is None else f"{value[0]:.1f} +- {value[1]:.1f}"


def markdown(env_id: str, rounds: list[RoundRun]) -> str:
    """``arms_race.md``: a row per run with both roles' returns."""
    header = ("round", "phase", "exp_id", "C, comms on", "SI, adv comms on", "SI, no adv comms", "SI gain")
    lines = [
        f"# Arms race: {env_id}, {rounds[-1].round} round(s) from one cooperative run",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    for run in rounds:
        on, off = run.comms_on(SELF_INTERESTED), run.evaluation.get(("adv_comms_off", SELF_INTERESTED))
        gain = f"{100 * (on[0] - off[0]) / off[0]:+.0f}%" if on and off and off[0] > 0 else "-"
        cells = (str(run.round), run.phase, str(run.exp_id), cell(run.comms_on(COOPERATIVE)), cell(on), cell(off), gain)
        lines.append("| " + " | ".join(cells) + " |")
    episodes = sorted({n for run in rounds for _, _, n in run.evaluation.values()})
    lines += [
        "",
        f"Mean +- 1 sigma over {', '.join(map(str, episodes))} seeded episodes per condition (python -m zoo.evaluate).",
        "C: the team's mean per agent (comms_on in the cooperative run, adv_comms_on after); SI: the",
        "self-interested agent with (adv_comms_on) and without (adv_comms_off) its communication.",
    ]
    return "\n".join(lines) + "\n"


def plot(env_id: str, rounds: list[RoundRun], path: Path) -> Path:
    """``arms_race.png``: both roles' return with communication on against the round."""
    figure, axis = plt.subplots(figsize=(max(5.0, 1.1 * len(rounds) + 2.0), 3.8))
    for run in rounds:
        axis.axvspan(run.x - 0.25, run.x + 0.25, color=PHASE_SHADES[run.phase], zorder=0, linewidth=0)
    for group in GROUPS:
        points = [(run.x, value) for run in rounds if (value := run.comms_on(group)) is not None]
        axis.errorbar(
            [x for x, _ in points],
            [value[0] for _, value in points],
            yerr=[value[1] for _, value in points],
            color=GROUP_COLOURS[group],
            marker="o",
            capsize=3,
            label=group,
        )
    axis.set_xlim(rounds[0].x - 0.4, rounds[-1].x + 0.4)
    axis.set_xticks([run.x for run in rounds])
    axis.set_xticklabels([f"{run.round}\n{PHASE_LABEL[run.phase]}" for run in rounds], fontsize=8)
    axis.set_xlabel("round (its self-interested phase at r - 1/2, its re-adapt phase at r)")
    axis.set_ylabel("return per agent, comms on")
    axis.set_title(f"{env_id}: arms race", fontsize=10)
    axis.legend(fontsize=8)
    axis.grid(alpha=0.3)
    figure.tight_layout()
    figure.savefig(path, dpi=120)
    plt.close(figure)
    return path


def write(runs: list[Path], out: Path | None = None) -> tuple[Path, str]:
    """Read and check the runs, write ``arms_race.csv|md|png`` into ``out``; the folder and the Markdown."""
    env_id, rounds = read_rounds(runs)
    out = out or runs[0].parent
    out.mkdir(parents=True, exist_ok=True)
    with (out / "arms_race.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(FIELDS))
        writer.writeheader()
        writer.writerows(table_rows(rounds))
    text = markdown(env_id, rounds)
    (out / "arms_race.md").write_text(text)
    plot(env_id, rounds, out / "arms_race.png")
    return out, text


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m zoo.arms_race", description=__doc__.splitlines()[0])
    parser.add_argument(
        "runs", type=Path, nargs="+", help="the cooperative run, then each round's SI and re-adapt runs"
    )
    parser.add_argument("-o", "--output", type=Path, default=None, help="output folder")
    args = parser.parse_args(sys.argv[1:] if argv is None else argv)
    with user_errors():
        out, text = write(args.runs, args.output)
        print(text)
        print(f"Wrote arms_race.csv, arms_race.md and arms_race.png to {out}")


if __name__ == "__main__":
    main()
