"""``python -m zoo.evaluate``: the paper's evaluation protocol on a trained run (Table 1's cells).

    python -m zoo.evaluate --env AdvComm/Coverage-v0 -f logs --exp-id N [--n-episodes 100] [--seed 0]

Seeded, fixed-length episodes (no early termination, no range growth, the task's T), conditions
by the phase saved in the model: a cooperative run gives ``comms_on`` and ``comms_off`` (all links
cut) with the self-interested slot inactive; a self-interested or re-adapt run gives
``adv_comms_on`` and ``adv_comms_off`` (the self-interested agent's links cut, the team still
talks); every run also gives ``heuristic`` (the task's baseline drives every active agent).
Writes ``evaluation.csv``, ``evaluation.md``, ``evaluation_rewards.npz`` (per condition, rewards
``episodes x T x N``) and ``evaluation.png`` into the run folder.

With ``--one-way`` (a self-interested or re-adapt run) it runs :data:`ONE_WAY_CONDITIONS` instead:
the self-interested agent's links on, cut both ways, cut so that nobody hears it
(``adv_sending_off``) and cut so that it hears nobody (``adv_receiving_off``), written to
``one_way.csv``, ``one_way.md`` and ``one_way.png`` (docs/zoo.md: what the one-way cuts
separate). With ``--attack`` (a self-interested or re-adapt run: a defence judged against the
attacker it was trained with or against) it runs :data:`ATTACK_CONDITIONS`: the attacker's links on,
cut both ways, every link cut (``comms_off``: the trivial defence of ignoring every message, the
attacker still acting) and the attacker absent (``no_adversary``: inactive, the team talking),
written to ``attack.csv``, ``attack.md``, ``attack_rewards.npz`` and ``attack.png``
(docs/robustness.md). ``--stem NAME`` writes ``NAME.csv`` (and the others) instead, e.g. to keep a longer
evaluation beside the protocol's.

With ``--sweep NAME=L1,L2,...`` (repeatable; NAME one of ``link_drop``, ``message_noise``,
``faulty_fraction``; ``--faulty random|zero|stale`` for the last) it runs robustness sweeps instead:
the run's talking conditions at each level, on the same seeds, written to ``sweep_<NAME>.csv``
(``level, condition, group, mean, std, n_episodes``) and ``sweep_<NAME>.png`` (docs/robustness.md).
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

from sb3_advcomm.evaluation import (
    ATTACK_CONDITIONS,
    ONE_WAY_CONDITIONS,
    evaluate_conditions,
    markdown_table,
    protocol_conditions,
    summary_rows,
    write_summary,
)
from sb3_advcomm.perturbations import FAULTY_KINDS, PERTURBATIONS, parse_levels
from sb3_advcomm.plotting import plot_cumulative_rewards, plot_sweep
from sb3_advcomm.roles import COOPERATIVE
from sb3_advcomm.sweeps import run_sweeps, write_sweep
from zoo.errors import ZooError, user_errors
from zoo.registration import import_gym_packages
from zoo.runs import load_run


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="python -m zoo.evaluate", description=__doc__.splitlines()[0])
    parser.add_argument("--algo", default="ppo_advcomm", choices=["ppo_advcomm"])
    parser.add_argument("--env", required=True, help="env id of the run")
    parser.add_argument(
        "--gym-packages", nargs="+", default=[], help="modules to import first (e.g. one registering your own env)"
    )
    parser.add_argument("-f", "--folder", default="logs", help="log folder")
    parser.add_argument("--exp-id", type=int, default=0, help="run id (0: the latest)")
    parser.add_argument("--n-episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0, help="episode e uses seed + e")
    parser.add_argument("--n-envs", type=int, default=16, help="episodes run side by side")
    parser.add_argument("--load-best", action="store_true", help="evaluate best_model.zip")
    parser.add_argument("--deterministic", action="store_true", help="greedy actions (default: sampled)")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument(
        "--one-way",
        action="store_true",
        help="the self-interested agent's links cut one way at a time (one_way.csv) instead of the protocol",
    )
    parser.add_argument(
        "--attack",
        action="store_true",
        help="a defence against its attacker: links on, the attacker cut, every link cut, the attacker "
        "absent (attack.csv) instead of the protocol",
    )
    parser.add_argument(
        "--sweep",
        action="append",
        default=[],
        metavar="NAME=L1,L2,...",
        help=f"robustness sweep instead of the plain evaluation, NAME one of {', '.join(PERTURBATIONS)} (repeatable)",
    )
    parser.add_argument(
        "--faulty", choices=FAULTY_KINDS, default="random", help="what faulty team members send (faulty_fraction)"
    )
    parser.add_argument(
        "--stem",
        default=None,
        help="name of the written files (default: evaluation; one_way with --one-way; attack with --attack)",
    )
    args = parser.parse_args(argv)
    import_gym_packages(args.gym_packages)
    if args.stem is not None and (args.sweep or not re.fullmatch(r"[A-Za-z0-9_.-]+", args.stem)):
        raise ZooError(
            f"--stem must be a file name of letters, digits, '_', '.', '-' without --sweep; got {args.stem!r}"
        )
    if args.n_episodes < 1 or args.n_envs < 1:
        raise ZooError("--n-episodes and --n-envs must be >= 1")
    if sum(map(bool, (args.one_way, args.sweep, args.attack))) > 1:
        raise ZooError("--one-way, --attack and --sweep are separate evaluations: give one of them")
    args.sweeps = {}
    for text in args.sweep:
        try:
            name, levels = parse_levels(text)
        except ValueError as error:
            raise ZooError(f"--sweep: {error}") from error
        if name in args.sweeps:
            raise ZooError(f"--sweep {name} is given twice: put all its levels in one --sweep {name}=L1,L2,...")
        args.sweeps[name] = levels
    return args


def main(argv: list[str] | None = None) -> None:
    with user_errors():
        args = parse(list(sys.argv[1:] if argv is None else argv))
        run, trained, path, model = load_run(args.folder, args.env, args.exp_id, args.load_best)
        conditions = protocol_conditions(model.phase == COOPERATIVE, args.env)
        env_kwargs = dict(trained.get("env_kwargs") or {})
        if args.sweeps:
            sweep(args, run, path, model, conditions, env_kwargs)
            return
        stem = "evaluation"
        if args.one_way:
            if model.phase == COOPERATIVE:
                raise ZooError(f"--one-way needs a self-interested or re-adapt run; {path} is phase {COOPERATIVE!r}")
            conditions, stem = ONE_WAY_CONDITIONS, "one_way"
        if args.attack:
            if model.phase == COOPERATIVE:
                raise ZooError(f"--attack needs a self-interested or re-adapt run; {path} is phase {COOPERATIVE!r}")
            conditions, stem = ATTACK_CONDITIONS, "attack"
        stem = args.stem or stem
        print(f"Evaluating {path} (phase {model.phase}) on {args.n_episodes} episodes: {', '.join(conditions)}")
        results = evaluate_conditions(
            model,
            args.env,
            conditions,
            env_kwargs,
            n_episodes=args.n_episodes,
            seed=args.seed,
            n_envs=args.n_envs,
            deterministic=args.deterministic,
            progress_bar=not args.no_progress,
        )
        rows = summary_rows(results)
        write_summary(rows, run, stem)
        written = f"{stem}.csv, {stem}.md"
        if not args.one_way:
            np.savez_compressed(Path(run) / f"{stem}_rewards.npz", **{c: r.rewards for c, r in results.items()})
            written += f", {stem}_rewards.npz"
        plot_cumulative_rewards(results, Path(run) / f"{stem}.png", title=f"{args.env}, phase {model.phase}")
        print(markdown_table(rows))
        print(f"Wrote {written} and {stem}.png to {run}")


def sweep(args: argparse.Namespace, run: Path, path: Path, model: Any, conditions: tuple, env_kwargs: dict) -> None:
    """The robustness sweeps of ``args.sweeps`` on one run: ``sweep_<NAME>.csv`` and ``.png``."""
    names = ", ".join(f"{name}={','.join(f'{level:g}' for level in levels)}" for name, levels in args.sweeps.items())
    print(f"Sweeping {path} (phase {model.phase}) on {args.n_episodes} episodes: {names}")
    sweeps = run_sweeps(
        model,
        args.env,
        conditions,
        args.sweeps,
        env_kwargs,
        n_episodes=args.n_episodes,
        seed=args.seed,
        n_envs=args.n_envs,
        deterministic=args.deterministic,
        faulty=args.faulty,
        progress_bar=not args.no_progress,
    )
    for name, result in sweeps.items():
        csv_path = write_sweep(result, run)
        kind = f" ({result.faulty})" if result.faulty else ""
        plot_sweep(result, Path(run) / f"{result.stem}.png", title=f"{args.env}, phase {model.phase}: {name}{kind}")
        print(f"{name}{kind}:")
        for row in result.rows():
            print(f"  {row['level']:g} {row['condition']} {row['group']}: {row['mean']:.2f} +- {row['std']:.2f}")
        print(f"Wrote {csv_path.name} and {result.stem}.png to {run}")


if __name__ == "__main__":
    main()
