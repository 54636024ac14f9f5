"""What each defence costs: evaluation and training env-steps per second, against no defence, in one run.

``evaluation``: the protocol (``sb3_advcomm.evaluation.run_condition``, ``comms_on``: seeded
fixed-length episodes, ``n_envs`` worlds at a time, sampled actions) with each defence switched on
in the same untrained model: none, ``robust_aggregation="attention"``, ``message_dropout`` (which
acts in training only, so its evaluation is the plain one: a check of the timer's noise) and
``robust_aggregation="ablation"`` (``D`` ablated graphs per step plus the plain one, and the
certificate). ``training``: ``MultiAgentPPO.learn`` env-steps per second with each defence, from the
same seed. Each figure is the best of ``--repeats`` timings; every ratio is against the no-defence
baseline measured in this run, by wall clock and by process CPU time (the latter is robust to other
processes sharing the cores).

    python benchmarks/defence_throughput.py [--env AdvComm/Coverage-v0] [--subset 1] [--samples 16]
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
import warnings
from typing import Any

import torch as th

import sb3_advcomm
from sb3_advcomm.defences import switch_defences
from sb3_advcomm.evaluation import run_condition
from sb3_advcomm.ppo import MultiAgentPPO


def defences(subset: int, samples: int, dropout: float) -> dict[str, dict[str, Any]]:
    """The defences compared, each as the settings that switch it on from none."""
    return {
        "none": {},
        "attention": {"robust_aggregation": "attention"},
        "message_dropout": {"message_dropout": dropout},
        "ablation": {"robust_aggregation": "ablation", "ablation_subset": subset, "ablation_samples": samples},
    }


def timed(run, repeats: int) -> tuple[float, float, Any]:
    """The least wall-clock and process CPU seconds of ``repeats`` calls of ``run()``, and its last result."""
    walls, cpus = [], []
    for _ in range(repeats):
        start, cpu_start = time.perf_counter(), time.process_time()
        result = run()
        walls.append(time.perf_counter() - start)
        cpus.append(time.process_time() - cpu_start)
    return min(walls), min(cpus), result


def table(title: str, rows: dict[str, dict[str, float]]) -> str:
    lines = [
        f"{title}:",
        "| defence | env-steps/s | ratio to none (wall) | ratio to none (CPU time) |",
        "|---|---|---|---|",
    ]
    base = rows["none"]
    for name, row in rows.items():
        lines.append(
            f"| {name} | {row['steps_per_s']:.0f} | {row['steps_per_s'] / base['steps_per_s']:.2f} | "
            f"{row['cpu_steps_per_s'] / base['cpu_steps_per_s']:.2f} |"
        )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="AdvComm/Coverage-v0")
    parser.add_argument("--n-envs", type=int, default=16)
    parser.add_argument("--episodes", type=int, default=16, help="evaluation episodes per defence")
    parser.add_argument("--max-steps", type=int, default=64, help="evaluation and training episode length")
    parser.add_argument("--subset", type=int, default=1, help="ablation k")
    parser.add_argument("--samples", type=int, default=16, help="ablation D")
    parser.add_argument("--dropout", type=float, default=0.2)
    parser.add_argument("--gnn-features", type=int, default=128, help="the paper's 128")
    parser.add_argument("--n-steps", type=int, default=32, help="PPO rollout steps per world")
    parser.add_argument("--iterations", type=int, default=2, help="timed PPO iterations per defence")
    parser.add_argument("--repeats", type=int, default=3, help="timings per figure (the best is kept)")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--skip-training", action="store_true")
    args = parser.parse_args(argv)
    th.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", message="You have specified a mini-batch size")
    env_kwargs = {"max_steps": args.max_steps}
    settings = defences(args.subset, args.samples, args.dropout)
    policy_kwargs = {"gnn_features": args.gnn_features}

    def make_model(kwargs: dict[str, Any]) -> MultiAgentPPO:
        env = sb3_advcomm.make_vec_env(args.env, args.n_envs, seed=0, **env_kwargs)
        batch = args.n_steps * args.n_envs
        return MultiAgentPPO(
            "AdvCommPolicy",
            env,
            n_steps=args.n_steps,
            batch_size=batch // 2,
            n_epochs=2,
            seed=0,
            policy_kwargs={**policy_kwargs, **kwargs},
        )

    # evaluation: one model, each defence switched on in turn (none first, and again last)
    model = make_model({})
    run = lambda: run_condition(  # noqa: E731
        model, args.env, "comms_on", env_kwargs, n_episodes=args.episodes, seed=0, n_envs=args.n_envs
    )
    run()  # warm-up
    evaluation: dict[str, dict[str, float]] = {}
    certificate = None
    env_steps = args.episodes * args.max_steps
    for name, kwargs in settings.items():
        switch_defences(model, **{"robust_aggregation": None, "message_dropout": 0.0, **kwargs})
        wall, cpu, result = timed(run, args.repeats)
        if result.certificate is not None:
            stats = result.certificate["cooperative"]
            certificate = {"certified_fraction": stats.certified_fraction, "mean_radius": stats.mean_radius}
        evaluation[name] = {"steps_per_s": env_steps / wall, "cpu_steps_per_s": env_steps / cpu}
    print(
        table(
            f"evaluation ({args.env}, {args.episodes} episodes x {args.max_steps} steps, {args.n_envs} worlds)",
            evaluation,
        )
    )
    if certificate is not None:
        print(
            f"ablation k={args.subset}, D={args.samples} (untrained team): certified fraction "
            f"{certificate['certified_fraction']:.3f}, mean certified radius {certificate['mean_radius']:.3f}"
        )

    training: dict[str, dict[str, float]] = {}
    if not args.skip_training:
        per_iteration = args.n_steps * args.n_envs
        for name, kwargs in settings.items():
            model = make_model(kwargs)
            model.learn(per_iteration)  # warm-up: one rollout and update
            wall, cpu, _ = timed(
                lambda: model.learn(per_iteration * args.iterations, reset_num_timesteps=False),  # noqa: B023
                args.repeats,
            )
            steps = per_iteration * args.iterations
            training[name] = {"steps_per_s": steps / wall, "cpu_steps_per_s": steps / cpu}
        title = f"training (MultiAgentPPO.learn, {args.n_envs} worlds x {args.n_steps} steps, 2 epochs)"
        print(table(title, training))
    result = {
        "env": args.env,
        "machine": platform.processor() or platform.machine(),
        "threads": th.get_num_threads(),
        "gnn_features": args.gnn_features,
        "ablation": {"subset": args.subset, "samples": args.samples},
        "evaluation": evaluation,
        "training": training,
        "certificate": certificate,
    }
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
