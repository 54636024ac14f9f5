"""Env-steps per second of ``MultiAgentPPO.learn`` on the device-resident rollout against the host one, in one run.

    python benchmarks/device_train_throughput.py [--env AdvComm/Coverage-v0] [--device cpu|cuda]
        [--worlds 64,256,1024] [--net tiny,paper] [--n-steps 16] [--n-epochs 2] [--minibatches 4]
        [--rounds 3] [--phase cooperative] [--recipe default] [--host-torch-env] [--threads N] [--json PATH]

Per network and world count ``B``, two models of the same settings and seed learn on the same device:

- ``host``: the host loop (``MultiAgentPPO.collect_rollouts``, numpy per step) on the env a host run
  uses: the numpy grid worlds (``make_vec_env(env_id, B)``); for a wrapped env (VMAS) the same env
  through its numpy face (``model.device_rollouts = False``);
- ``device``: the device-resident loop (``sb3_advcomm.device_rollouts``) on the env stepping on the
  device (``make_vec_env(env_id, B, device=D)``; VMAS: ``device=D``);
- with ``--host-torch-env`` (grid tasks): also the host loop on the torch env's numpy face, which
  isolates the loop from the env core.

An iteration is one ``learn`` call of one rollout (``--n-steps`` per world) and one update
(``--n-epochs`` epochs of ``--minibatches`` minibatches); the sides take turns, ``--rounds`` timed
iterations each after one warm-up iteration, so a busy machine slows them alike, and a rate is the
median over its turns (a ratio: the median of the per-turn ratios). ``tiny``: a few-unit network
(where the rollout's own cost shows); ``paper``: the task's ``policy_kwargs`` from
``hyperparams/ppo_advcomm.yml``. Peak memory of a side, from before its env is built to the end of
its warm-up iteration: on cpu the process's peak resident set above the resident set at the start,
on cuda ``torch.cuda.max_memory_allocated`` above the allocation at the start
(``benchmarks/env_device_throughput.py``'s ``PeakMemory``), after one small warm-up model per side
has taken the process's one-time costs. Prints a Markdown table and, last, one JSON line of every number.
"""

from __future__ import annotations

import argparse
import gc
import importlib.util
import json
import platform
import statistics
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import torch as th

import sb3_advcomm
from sb3_advcomm.device_rollouts import uses_device_rollouts
from sb3_advcomm.envs.torch_world import check_device
from sb3_advcomm.envs.vec_env import is_grid_task
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.roles import COOPERATIVE, check_phase

HERE = Path(__file__).resolve().parent
TINY = dict(
    gnn_features=8, cnn_filters=[(4, 2, 2)], critic_cnn_filters=[(4, 2, 2)], actor_hidden=[8], critic_hidden=[8]
)
TINY_WRAPPED = dict(gnn_features=8, actor_hidden=[8], critic_hidden=[8])  # vector observations: no CNN
NETS = ("tiny", "paper")
SIDES = ("host", "device")


def _sibling(name: str) -> Any:
    """A module of this folder by file (the benchmarks are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(f"_bench_{name}", HERE / f"{name}.py")
    module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
    spec.loader.exec_module(module)  # type: ignore[union-attr]
    return module


_ENV_BENCH = _sibling("env_device_throughput")
PeakMemory = _ENV_BENCH.PeakMemory


def policy_kwargs(net: str, env_id: str) -> dict[str, Any]:
    """The network of ``net``: the tiny one, or the yml entry's ``policy_kwargs`` (Coverage's if it has none)."""
    if net == "tiny":
        return dict(TINY if is_grid_task(env_id) else TINY_WRAPPED)
    try:
        return _ENV_BENCH.policy_kwargs_of(env_id)
    except KeyError:
        return _ENV_BENCH.policy_kwargs_of("AdvComm/Coverage-v0")


def build(args: argparse.Namespace, side: str, worlds: int, net: str) -> MultiAgentPPO:
    """The model of one side (see the module docstring) at ``worlds`` worlds."""
    kwargs: dict[str, Any] = {"inactive_agents": [0]} if args.phase == COOPERATIVE else {}
    grid = is_grid_task(args.env)
    if side == "device" or side == "host_torch_env" or not grid:
        kwargs["device"] = str(args.device)
    env = sb3_advcomm.make_vec_env(args.env, worlds, seed=0, **kwargs)
    total = worlds * args.n_steps
    model = MultiAgentPPO(
        "AdvCommPolicy",
        env,
        phase=args.phase,
        recipe=args.recipe,
        learning_rate=5e-4,
        n_steps=args.n_steps,
        batch_size=max(total // args.minibatches, 1),
        n_epochs=args.n_epochs,
        gamma=0.9,
        ent_coef=0.01,
        seed=0,
        device=args.device,
        policy_kwargs=policy_kwargs(net, args.env),
        _init_setup_model=False,
    )
    model.device_rollouts = side == "device"
    model._setup_model()
    expected = side == "device"
    if uses_device_rollouts(model) != expected:
        raise RuntimeError(f"the {side} side's model would not take the {side} loop: check the env and device")
    return model


def learn_once(model: MultiAgentPPO, first: bool) -> tuple[float, float]:
    """Wall-clock and process CPU seconds of one ``learn`` call of one iteration (rollout and update)."""
    sync = (lambda: th.cuda.synchronize(model.device)) if model.device.type == "cuda" else (lambda: None)
    sync()
    start, cpu_start = time.perf_counter(), time.process_time()
    model.learn(model.n_steps * model.n_envs, reset_num_timesteps=first)
    sync()
    return time.perf_counter() - start, time.process_time() - cpu_start


def measure(args: argparse.Namespace, worlds: int, net: str, sides: tuple[str, ...]) -> dict[str, Any]:
    """One row: each side's median env-steps/s, its ratio to the host side's, and its peak memory."""
    models, peaks = {}, {}
    for side in sides:
        memory = PeakMemory(args.device)
        models[side] = build(args, side, worlds, net)
        learn_once(models[side], first=True)  # warm-up: first allocations, first resets
        peaks[side] = memory.peak_mb()
    seconds: dict[str, list[float]] = {side: [] for side in sides}
    cpu_seconds: dict[str, list[float]] = {side: [] for side in sides}
    for turn in range(args.rounds):
        order = sides if turn % 2 == 0 else sides[::-1]
        for side in order:
            wall, cpu = learn_once(models[side], first=False)
            seconds[side].append(wall)
            cpu_seconds[side].append(cpu)
    per_iteration = worlds * args.n_steps
    row: dict[str, Any] = {"net": net, "worlds": worlds, "env_steps_per_iteration": per_iteration}
    for side in sides:
        row[f"{side}_steps_per_s"] = per_iteration / statistics.median(seconds[side])
        row[f"{side}_peak_mb"] = peaks[side]
        row[f"{side}_seconds"] = seconds[side]
        row[f"{side}_cpu_seconds"] = cpu_seconds[side]
    for side in sides[1:]:
        ratios = [h / d for h, d in zip(seconds["host"], seconds[side], strict=True)]
        cpu_ratios = [h / d for h, d in zip(cpu_seconds["host"], cpu_seconds[side], strict=True)]
        row[f"{side}_ratio"] = statistics.median(ratios)
        row[f"{side}_cpu_ratio"] = statistics.median(cpu_ratios)
    for model in models.values():
        model.env.close()
    return row


def table_header(sides: tuple[str, ...]) -> str:
    """The Markdown table's header and rule."""
    names = {"host": "host", "device": "device", "host_torch_env": "host, torch env"}
    header = ["net", "worlds", *[f"{names[s]} env-steps/s" for s in sides]]
    header += [f"{names[s]} / host" for s in sides[1:]] + [f"{names[s]} / host (CPU time)" for s in sides[1:]]
    header += [f"{names[s]} peak MB" for s in sides]
    return "| " + " | ".join(header) + " |\n|" + "---|" * len(header)


def table_row(row: dict[str, Any], sides: tuple[str, ...]) -> str:
    """One row of the Markdown table."""
    cells = [row["net"], str(row["worlds"])]
    cells += [f"{row[f'{s}_steps_per_s']:,.0f}" for s in sides]
    cells += [f"{row[f'{s}_ratio']:.2f}x" for s in sides[1:]]
    cells += [f"{row[f'{s}_cpu_ratio']:.2f}x" for s in sides[1:]]
    cells += [f"{row[f'{s}_peak_mb']:,.0f}" for s in sides]
    return "| " + " | ".join(cells) + " |"


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="AdvComm/Coverage-v0", help="a grid task or a wrapped env with step_tensors")
    parser.add_argument("--device", default="cpu", help="the learner's and the env's device (cpu, cuda, cuda:<i>)")
    parser.add_argument("--worlds", default="64,256,1024", help="world counts, comma-separated")
    parser.add_argument("--net", default="tiny,paper", help="networks: tiny, paper, or both")
    parser.add_argument("--n-steps", type=int, default=16, help="rollout steps per world")
    parser.add_argument("--n-epochs", type=int, default=2)
    parser.add_argument("--minibatches", type=int, default=4, help="minibatches per epoch")
    parser.add_argument("--rounds", type=int, default=3, help="timed iterations per side")
    parser.add_argument("--phase", default=COOPERATIVE)
    parser.add_argument("--recipe", default="default")
    parser.add_argument("--host-torch-env", action="store_true", help="also the host loop on the torch env")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--json", default=None, help="also write the JSON result here")
    args = parser.parse_args(argv)
    args.device = check_device(args.device)
    check_phase(args.phase)
    worlds = [int(w) for w in args.worlds.split(",")]
    nets = [n.strip() for n in args.net.split(",")]
    unknown = [n for n in nets if n not in NETS]
    if unknown:
        parser.error(f"--net takes {', '.join(NETS)}, got {', '.join(unknown)}")
    sides = SIDES + (("host_torch_env",) if args.host_torch_env and is_grid_task(args.env) else ())
    if args.threads is not None:
        th.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", message="You have specified a mini-batch size")
    start = time.perf_counter()
    print(
        f"# {args.env} on {args.device}: learn env-steps/s, {args.n_steps} steps per world, {args.n_epochs} epochs x "
        f"{args.minibatches} minibatches, phase {args.phase}, recipe {args.recipe}, {th.get_num_threads()} torch "
        f"thread(s); median of {args.rounds} alternating iterations per side"
    )
    print(table_header(sides), flush=True)
    for side in sides:  # one-time costs (lazy imports, first kernels) before any side's memory is measured
        learn_once(build(args, side, 2, "tiny"), first=True)
    rows = []
    for net in nets:
        for count in worlds:
            try:
                rows.append(measure(args, count, net, sides))
            except (th.cuda.OutOfMemoryError, MemoryError) as error:  # "where memory allows"
                print(f"| {net} | {count} | out of memory: {type(error).__name__} |", flush=True)
                rows.append({"net": net, "worlds": count, "error": "out of memory"})
                gc.collect()
                if args.device.type == "cuda":
                    th.cuda.empty_cache()
                continue
            print(table_row(rows[-1], sides), flush=True)  # row by row: a time-boxed run keeps what it measured
    result = {
        "env": args.env,
        "device": str(args.device),
        "threads": th.get_num_threads(),
        "n_steps": args.n_steps,
        "n_epochs": args.n_epochs,
        "minibatches": args.minibatches,
        "rounds": args.rounds,
        "phase": args.phase,
        "recipe": args.recipe,
        "torch": th.__version__,
        "python": platform.python_version(),
        "rows": rows,
        "seconds": time.perf_counter() - start,
    }
    print(json.dumps(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
