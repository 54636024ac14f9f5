"""A timed slice of a paper-scale training phase, and the wall clock the paper's whole budget would take.

    python benchmarks/paper_slice.py [--env AdvComm/SplitCoverage-v0] [--phases cooperative]
        [--device cuda] [--env-device numpy|cpu|cuda] [--n-envs N --n-steps M] [--iterations 2]
        [--conf-file hyperparams/ppo_advcomm.yml] [--threads N] [--json PATH]

Per phase: ``MultiAgentPPO`` built from the phase's settings in the hyperparameter file (as
``python -m zoo.train --phase P`` builds it: the entry's keys updated by ``phases[P]``; the network,
PPO settings, ``n_envs``, ``n_steps`` and ``env_kwargs``), on ``make_vec_env(env, n_envs, device=
--env-device)`` (``numpy``: today's numpy env), learns one rollout+update iteration as a warm-up,
then ``--iterations`` timed ones. Env steps per second of that, and the wall clock each phase's
``n_timesteps`` (the paper's budget) and the task's three phases would take at that rate (every
phase at its own measured rate where it was measured, else at the mean of the measured ones).
``--n-envs`` / ``--n-steps`` try a paper-scale layout of the same batch (e.g. 256 worlds x 20 steps
instead of 20 x 250). No evaluation, logging or checkpoints: the learner alone. Prints a Markdown
table and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import torch
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))  # the zoo's folder (zoo/ is not an installed package)

import sb3_advcomm  # noqa: E402
from sb3_advcomm.ppo import MultiAgentPPO  # noqa: E402
from sb3_advcomm.roles import PHASES  # noqa: E402
from zoo.hyperparams import resolve_phase  # noqa: E402

CONF_FILE = REPO / "hyperparams" / "ppo_advcomm.yml"
#: Keys of a phase's settings that are not MultiAgentPPO arguments.
NOT_MODEL_KEYS = ("policy", "n_envs", "n_timesteps", "env_kwargs", "eval_env_kwargs", "defences", "phase")


def hours(seconds: float) -> str:
    return f"{seconds / 3600:.1f} h" if seconds >= 3600 else f"{seconds / 60:.0f} min"


def time_phase(args: argparse.Namespace, entry: dict[str, Any], phase: str) -> dict[str, Any]:
    """One phase's measured env-steps/s and its budget."""
    settings = resolve_phase(entry, phase)
    budget = int(settings["n_timesteps"])
    n_envs = args.n_envs or int(settings["n_envs"])
    kwargs = {key: value for key, value in settings.items() if key not in NOT_MODEL_KEYS}
    if args.n_steps:
        kwargs["n_steps"] = args.n_steps
    if "batch_size" in kwargs:
        kwargs["batch_size"] = min(int(kwargs["batch_size"]), n_envs * int(kwargs["n_steps"]))
    env_device = None if args.env_device == "numpy" else args.env_device
    env = sb3_advcomm.make_vec_env(args.env, n_envs, seed=0, device=env_device, **(settings.get("env_kwargs") or {}))
    model = MultiAgentPPO(
        settings.get("policy", "AdvCommPolicy"), env, phase=phase, seed=0, device=args.device, **kwargs
    )
    per_iteration = model.n_steps * n_envs
    model.learn(per_iteration)  # warm-up: one rollout and update
    if model.device.type == "cuda":
        torch.cuda.synchronize(model.device)
    start = time.perf_counter()
    model.learn(per_iteration * args.iterations, reset_num_timesteps=False)
    if model.device.type == "cuda":
        torch.cuda.synchronize(model.device)
    seconds = time.perf_counter() - start
    rate = per_iteration * args.iterations / seconds
    env.close()
    return {
        "phase": phase,
        "n_envs": n_envs,
        "n_steps": model.n_steps,
        "batch_size": model.batch_size,
        "n_epochs": model.n_epochs,
        "steps_per_s": rate,
        "budget": budget,
        "budget_s": budget / rate,
    }


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="AdvComm/SplitCoverage-v0")
    parser.add_argument("--phases", default="cooperative", help=f"comma list of {', '.join(PHASES)}")
    parser.add_argument("--device", default="cpu", help="the learner's device")
    parser.add_argument("--env-device", default="numpy", help="numpy (today's env), cpu, cuda, cuda:<index>")
    parser.add_argument("--n-envs", type=int, default=None, help="worlds (default: the phase's n_envs)")
    parser.add_argument("--n-steps", type=int, default=None, help="steps per world and rollout (default: the phase's)")
    parser.add_argument("--iterations", type=int, default=2, help="timed rollout+update iterations")
    parser.add_argument("--conf-file", default=str(CONF_FILE))
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--json", default=None, help="also write the numbers to this file")
    args = parser.parse_args(argv)
    phases = [name.strip() for name in args.phases.split(",") if name.strip()]
    unknown = [name for name in phases if name not in PHASES]
    if unknown or not phases:
        raise SystemExit(f"error: --phases must be a comma list of {', '.join(PHASES)}, got {args.phases!r}")
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", message="You have specified a mini-batch size")
    with open(args.conf_file) as file:
        table = yaml.safe_load(file)
    if args.env not in table:
        raise SystemExit(f"error: --env {args.env!r} has no entry in {args.conf_file}; it has {sorted(table)}")
    entry = table[args.env]
    rows = [time_phase(args, entry, phase) for phase in phases]
    mean_rate = sum(row["steps_per_s"] for row in rows) / len(rows)
    measured = {row["phase"]: row["steps_per_s"] for row in rows}
    budgets = {phase: int(resolve_phase(entry, phase)["n_timesteps"]) for phase in PHASES}
    total_s = sum(budget / measured.get(phase, mean_rate) for phase, budget in budgets.items())
    device = torch.cuda.get_device_name(args.device) if torch.device(args.device).type == "cuda" else args.device
    print(
        f"# {args.env}: learner on {args.device} ({device}), env {args.env_device}; torch {torch.__version__}, "
        f"{torch.get_num_threads()} thread(s); {args.iterations} timed iterations after one warm-up\n"
    )
    print("| phase | worlds x steps (batch) | minibatch x epochs | env-steps/s | phase budget | wall clock |")
    print("|---|---|---|---|---|---|")
    for row in rows:
        print(
            f"| {row['phase']} | {row['n_envs']} x {row['n_steps']} ({row['n_envs'] * row['n_steps']}) | "
            f"{row['batch_size']} x {row['n_epochs']} | {row['steps_per_s']:,.0f} | {row['budget'] / 1e6:g}M | "
            f"{hours(row['budget_s'])} |"
        )
    extrapolated = ", ".join(f"{phase} {budget / 1e6:g}M" for phase, budget in budgets.items())
    print(f"\nall three phases ({extrapolated}; unmeasured phases at the measured mean): {hours(total_s)}")
    result = {
        "env": args.env,
        "device": args.device,
        "device_name": device,
        "env_device": args.env_device,
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "rows": rows,
        "budgets": budgets,
        "all_phases_s": total_s,
    }
    print(json.dumps(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
