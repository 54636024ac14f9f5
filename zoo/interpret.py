"""``python -m zoo.interpret``: the white-box message interpreter on a trained run (paper section 4.4).

    python -m zoo.interpret --env AdvComm/Coverage-v0 -f logs --exp-id N [--n-samples 65000] [--epochs 200] \\
        [--source encoder|gnn] [--target local|global] [--seed 0]

Collects (message, target) samples from seeded rollouts of the run's model (``comms_on`` for a
cooperative run, ``adv_comms_on`` once a self-interested agent is present; sampled actions), trains a
decoder on the team's messages and reports its test mAP on the team's and on the self-interested
agent's messages. Writes into ``<run>/interpreter/``: ``report.csv`` and ``report.md`` (one set of
rows per model/source/target, a rerun replaces its own), and per combination ``<stem>.png`` (true
and decoded maps over one episode), ``<stem>_training.csv`` and ``<stem>_decoder.pt``, with
``<stem> = <source>_<target>`` (``best_<source>_<target>`` with ``--load-best``). docs/interpreter.md.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

from zoo.errors import ZooError, user_errors
from zoo.runs import load_run

#: What each target's picture shows.
TARGET_WORDS = {"local": "own task channel", "global": "local estimate of global coverage"}


def parse(argv: list[str]) -> argparse.Namespace:
    from sb3_advcomm.envs.vec_env import is_grid_task
    from sb3_advcomm.interpreter import KEEP_PROB, SOURCES, TARGETS, check_target
    from zoo.registration import import_gym_packages

    parser = argparse.ArgumentParser(prog="python -m zoo.interpret", description=__doc__.splitlines()[0])
    parser.add_argument("--algo", default="ppo_advcomm", choices=["ppo_advcomm"])
    parser.add_argument("--env", required=True, help="env id of the run")
    parser.add_argument("-f", "--folder", default="logs", help="log folder")
    parser.add_argument("--exp-id", type=int, default=0, help="run id (0: the latest)")
    parser.add_argument("--n-samples", type=int, default=65_000, help="cooperative samples, split 50:10:5")
    parser.add_argument("--epochs", type=int, default=200, help="decoder training epochs")
    parser.add_argument("--source", default="encoder", choices=SOURCES, help="which message is decoded")
    parser.add_argument("--target", default="local", choices=TARGETS, help="what it is decoded into")
    parser.add_argument("--seed", type=int, default=0, help="episodes, kept steps, split and decoder")
    parser.add_argument("--keep-prob", type=float, default=KEEP_PROB, help="probability of keeping a step")
    parser.add_argument("--n-envs", type=int, default=16, help="episodes run side by side")
    parser.add_argument("--device", default="auto", help="where the decoder trains: auto, cpu, cuda, ...")
    parser.add_argument("--num-threads", type=int, default=-1, help="torch threads (-1: torch's default)")
    parser.add_argument("--load-best", action="store_true", help="interpret best_model.zip")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument(
        "--gym-packages", nargs="+", default=[], help="modules to import first (e.g. one registering your own env)"
    )
    args = parser.parse_args(argv)
    import_gym_packages(args.gym_packages)
    if args.num_threads == 0 or args.num_threads < -1:
        raise ZooError(f"--num-threads must be >= 1 (or -1 for torch's default), got {args.num_threads}")
    if args.epochs < 1:
        raise ZooError(f"--epochs must be >= 1, got {args.epochs}")
    if args.n_samples < 1 or args.n_envs < 1:
        raise ZooError(f"--n-samples and --n-envs must be >= 1, got {args.n_samples} and {args.n_envs}")
    if not 0.0 < args.keep_prob <= 1.0:
        raise ZooError(f"--keep-prob must lie in (0, 1], got {args.keep_prob}")
    if not is_grid_task(args.env):
        raise ZooError(
            f"--env {args.env} is a wrapped env (sb3_advcomm.wrappers): the interpreter decodes messages into grid "
            "views, which only the grid tasks have"
        )
    try:
        check_target(args.target, args.env)
    except ValueError as error:
        raise ZooError(f"--target {args.target}: {error}") from error
    return args


def main(argv: list[str] | None = None) -> None:
    with user_errors():
        args = parse(list(sys.argv[1:] if argv is None else argv))
        import torch as th

        if args.num_threads > 0:
            th.set_num_threads(args.num_threads)
        from sb3_advcomm.envs.vec_env import make_config
        from sb3_advcomm.evaluation import condition_kwargs
        from sb3_advcomm.interpreter import (
            check_n_samples,
            interpret,
            markdown_report,
            picture_steps,
            plot_decoded_sequence,
            team_size,
            update_report,
        )
        from sb3_advcomm.roles import COOPERATIVE, SELF_INTERESTED

        run, trained, path, model = load_run(args.folder, args.env, args.exp_id, args.load_best)
        condition = "comms_on" if model.phase == COOPERATIVE else "adv_comms_on"
        env_kwargs = dict(trained.get("env_kwargs") or {})
        try:
            config = make_config(args.env, **condition_kwargs(condition, env_kwargs, args.env))
            check_n_samples(args.n_samples, team_size(config))
        except ValueError as error:
            raise ZooError(f"--n-samples {args.n_samples}: {error}") from error
        device = ("cuda" if th.cuda.is_available() else "cpu") if args.device == "auto" else args.device
        print(
            f"Interpreting {path} (phase {model.phase}, condition {condition}): {args.source} messages -> "
            f"{args.target} target, {args.n_samples} cooperative samples, {args.epochs} epochs on {device}"
        )
        result = interpret(
            model.policy,
            args.env,
            condition,
            env_kwargs,
            n_samples=args.n_samples,
            source=args.source,
            target=args.target,
            epochs=args.epochs,
            seed=args.seed,
            keep_prob=args.keep_prob,
            n_envs=args.n_envs,
            device=device,
            progress_bar=not args.no_progress,
        )
        model_name = "best" if args.load_best else "final"
        for row in result.rows:
            row["model"] = model_name
        folder = Path(run) / "interpreter"
        stem = f"{'best_' if args.load_best else ''}{args.source}_{args.target}"
        update_report(result.rows, folder)
        with (folder / f"{stem}_training.csv").open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=["epoch", "loss", "validation_map"])
            writer.writeheader()
            writer.writerows(result.fit.history)
        th.save(result.fit.decoder.state_dict(), folder / f"{stem}_decoder.pt")
        episode = result.episode
        title = (
            f"{args.env}, phase {model.phase} ({condition}): {args.source} messages decoded into the "
            f"{TARGET_WORDS[args.target]} (episode seed {int(episode.episode[0])})"
        )
        steps = picture_steps(int(episode.step.max()) + 1)
        plot_decoded_sequence(episode, result.decoded, steps, folder / f"{stem}.png", title=title)
        sizes = ", ".join(
            f"{name} {counts[COOPERATIVE]} (+{counts[SELF_INTERESTED]} self-interested)"
            for name, counts in result.sizes.items()
        )
        per_epoch = result.train_seconds / len(result.fit.history)
        print(f"Samples: {sizes}; collected in {result.collect_seconds:.1f} s")
        print(
            f"Trained {len(result.fit.history)} epochs in {result.train_seconds:.1f} s ({per_epoch:.2f} s per epoch, "
            f"validation included); best validation mAP {result.fit.best_validation.map:.4f} at epoch "
            f"{result.fit.best_epoch}"
        )
        print(markdown_report(result.rows))
        print(f"Wrote report.csv, report.md, {stem}.png, {stem}_training.csv and {stem}_decoder.pt to {folder}")


if __name__ == "__main__":
    main()
