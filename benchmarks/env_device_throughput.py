"""Env-steps per second of the torch core against the numpy core, per task and world count, in one run.

    python benchmarks/env_device_throughput.py [--task all] [--worlds 64,256,1024,4096] [--device cpu|cuda]
        [--seconds 1.5] [--mini] [--policy] [--autocast bf16] [--threads N] [--quick] [--json PATH]

Random actions, resets and observation building included, on the paper's worlds (``--mini``: the
CPU-sized presets). One step of ``B`` worlds counts ``B`` env-steps. Per task and world count:

- ``numpy``: ``make_vec_env(env_id, B)`` stepped through SB3's API (numpy actions in, numpy
  observations and infos out): today's env.
- ``torch, tensors``: ``make_vec_env(env_id, B, device=D).step_tensors(actions)``: actions and
  observations stay on ``D`` (what a device-resident rollout would do).
- ``torch, numpy API``: the same env through SB3's API (the observations copied to the host every step).
- with ``--policy``: ``env + policy fp32`` (and ``bf16`` with ``--autocast bf16``): the tensor step
  driven by the paper network's inference (``AdvCommPolicy`` with the task's ``policy_kwargs`` from
  ``hyperparams/ppo_advcomm.yml``; actions sampled, the cooperative critics evaluated, under
  ``torch.autocast`` for bf16): a rollout's env-steps/s without its buffer.

The sides of a row (numpy, torch, ...) take turns, ``--rounds`` turns of ``--seconds / --rounds``
each after 3 warm-up steps, so a busy machine slows them alike; a ratio is the median over turns
of the side's speed against numpy's in the same turn, and on cpu also the ratio of env-steps per
second of process CPU time (robust to other processes, with one torch thread the better measure).
Peak memory of a side, from before its env is built to the end of its warm-up: on cpu the process's
peak resident set (``VmHWM``, reset by writing 5 to ``/proc/self/clear_refs`` after handing freed
heap back with ``malloc_trim``) minus the resident set at the start; on cuda
``torch.cuda.max_memory_allocated`` above the allocation at the start. Prints a Markdown table
and, last, one JSON line of every number.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import gc
import json
import platform
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

import sb3_advcomm
from sb3_advcomm.envs.config import ENV_IDS, MINI_ENV_IDS, TASKS
from sb3_advcomm.envs.torch_world import check_device

CONF_FILE = Path(__file__).resolve().parents[1] / "hyperparams" / "ppo_advcomm.yml"
ACTION_RING = 32  # distinct random action batches, cycled


# ------------------------------------------------------------------------------------------------ memory
def _status_mb(key: str) -> float | None:
    """``VmRSS`` / ``VmHWM`` of this process in MB (None where /proc is missing)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith(key + ":"):
                    return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def _trim_heap() -> None:
    """Hand freed heap memory back to the system (glibc), so that the next peak counts what is new."""
    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL("libc.so.6").malloc_trim(0)


class PeakMemory:
    """Peak memory from now on: the cuda allocator's peak, or the process's peak RSS above the RSS now."""

    def __init__(self, device: torch.device):
        self.device = device
        gc.collect()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
            torch.cuda.empty_cache()
            torch.cuda.reset_peak_memory_stats(device)
            self.start = torch.cuda.memory_allocated(device) / 2**20
            return
        _trim_heap()
        try:
            with open("/proc/self/clear_refs", "w") as clear:
                clear.write("5")  # resets VmHWM to the current RSS
            self.resettable = True
        except OSError:
            self.resettable = False
        self.start = _status_mb("VmRSS") or 0.0

    def peak_mb(self) -> float:
        """MB above the start (cuda: allocated; cpu: resident; NaN if it cannot be read)."""
        if self.device.type == "cuda":
            return torch.cuda.max_memory_allocated(self.device) / 2**20 - self.start
        peak = _status_mb("VmHWM")
        return float("nan") if peak is None or not self.resettable else peak - self.start


# ------------------------------------------------------------------------------------------------ timing
def _sync_of(device: torch.device) -> Callable[[], None]:
    return (lambda: torch.cuda.synchronize(device)) if device.type == "cuda" else (lambda: None)


class Side:
    """One way of stepping ``n_worlds`` worlds: a step function, the device to wait for, running totals."""

    def __init__(self, name: str, step: Callable[[int], None], device: torch.device, memory: PeakMemory):
        self.name, self.step, self.sync = name, step, _sync_of(device)
        for i in range(3):  # warm-up: allocator, lazy blocks, first resets
            step(i)
        self.sync()
        self.peak_mb = memory.peak_mb()
        self.steps, self.wall, self.cpu, self.turn_rates = 0, 0.0, 0.0, []

    def turn(self, seconds: float) -> None:
        """Step for ``seconds`` (at least one step), adding to the totals."""
        steps, start, cpu_start = 0, time.perf_counter(), time.process_time()
        while True:
            self.step(self.steps + steps)
            steps += 1
            if steps % 4 == 0 or steps < 4:
                self.sync()
                if time.perf_counter() - start >= seconds:
                    break
        self.sync()
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu_start
        self.steps, self.wall, self.cpu = self.steps + steps, self.wall + wall, self.cpu + cpu
        self.turn_rates.append(steps / wall)


def _actions(n_worlds: int, n_agents: int) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 5, (ACTION_RING, n_worlds, n_agents))


def numpy_side(env_id: str, n_worlds: int) -> Side:
    """The numpy env through SB3's API."""
    memory = PeakMemory(torch.device("cpu"))
    env = sb3_advcomm.make_vec_env(env_id, n_worlds, seed=0, monitor=False)
    env.reset()
    actions = _actions(n_worlds, env.action_space.shape[0])
    return Side("numpy", lambda i: env.step(actions[i % ACTION_RING]), torch.device("cpu"), memory)


def torch_sides(env_id: str, n_worlds: int, device: torch.device) -> list[Side]:
    """One torch env, stepped by ``step_tensors`` on device actions and through SB3's API on numpy actions."""
    memory = PeakMemory(device)
    env = sb3_advcomm.make_vec_env(env_id, n_worlds, seed=0, monitor=False, device=str(device))
    env.reset()
    host = _actions(n_worlds, env.action_space.shape[0])
    actions = torch.as_tensor(host, device=device)
    tensors = Side("torch_tensors", lambda i: env.step_tensors(actions[i % ACTION_RING], check=False), device, memory)
    api = Side("torch_numpy_api", lambda i: env.step(host[i % ACTION_RING]), device, PeakMemory(device))
    return [tensors, api]


def policy_kwargs_of(env_id: str) -> dict[str, Any]:
    """The yml entry's ``policy_kwargs`` for ``env_id`` (the paper network of the task)."""
    with open(CONF_FILE) as file:
        table = yaml.safe_load(file)
    return dict(table[env_id].get("policy_kwargs") or {})


def policy_side(env_id: str, n_worlds: int, device: torch.device, dtype: torch.dtype | None) -> Side:
    """Tensor steps driven by the task's network: sampled actions and the cooperative critics, per step."""
    from sb3_advcomm.policies import AdvCommPolicy
    from sb3_advcomm.roles import COOPERATIVE

    memory = PeakMemory(device)
    env = sb3_advcomm.make_vec_env(env_id, n_worlds, seed=0, monitor=False, device=str(device))
    policy = AdvCommPolicy(
        env.observation_space,
        env.action_space,
        lambda _: 5e-4,
        n_self_interested=env.get_attr("n_self_interested")[0],
        **policy_kwargs_of(env_id),
    ).to(device)
    policy.set_training_mode(False)
    obs = {"obs": env.reset_tensors()}

    def step(_: int) -> None:
        with torch.no_grad(), torch.autocast(device.type, dtype=dtype or torch.float32, enabled=dtype is not None):
            actions, _ = policy.act(obs["obs"], value_roles=[COOPERATIVE])
        obs["obs"] = env.step_tensors(actions, check=False).obs

    return Side("policy_bf16" if dtype is not None else "policy_fp32", step, device, memory)


def measure(args: argparse.Namespace, env_id: str, n_worlds: int, device: torch.device) -> dict[str, Any]:
    """Every side of one task and world count, taking ``--rounds`` turns each (a busy machine slows all alike)."""
    sides = [numpy_side(env_id, n_worlds), *torch_sides(env_id, n_worlds, device)]
    if args.policy:
        sides.append(policy_side(env_id, n_worlds, device, None))
        if args.autocast:
            sides.append(policy_side(env_id, n_worlds, device, torch.bfloat16))
    for _ in range(args.rounds):
        for side in sides:
            side.turn(args.seconds / args.rounds)
    base = sides[0]
    row: dict[str, Any] = {}
    for side in sides:
        row[side.name] = {
            "steps_per_s": side.steps * n_worlds / side.wall,
            "steps_per_cpu_s": side.steps * n_worlds / max(side.cpu, 1e-9),
            # median over turns of the speed against numpy's in the same turn
            "ratio": float(np.median(np.asarray(side.turn_rates) / np.asarray(base.turn_rates))),
            "ratio_cpu_time": (side.steps / max(side.cpu, 1e-9)) / (base.steps / max(base.cpu, 1e-9)),
            "peak_mb": side.peak_mb,
        }
    return row


# ------------------------------------------------------------------------------------------------ report
def table(rows: list[dict[str, Any]], device: torch.device, policy: bool, autocast: bool) -> str:
    """The rows as a Markdown table (env-steps/s, ratios to numpy, peak memory in MB)."""
    on_cpu = device.type == "cpu"
    mem = "peak GPU MB" if not on_cpu else "peak RSS MB"
    cpu_col = " ratio (CPU time) |" if on_cpu else ""
    header = (
        f"| task | worlds | numpy steps/s | torch {device.type}, tensors steps/s | ratio |{cpu_col} "
        f"torch {device.type}, numpy API steps/s | ratio | numpy RSS MB | torch {mem} |"
    )
    rule = "|---|---|---|---|---|" + ("---|" if on_cpu else "") + "---|---|---|---|"
    if policy:
        header += " env + policy fp32 steps/s |"
        rule += "---|"
        if autocast:
            header += " env + policy bf16 steps/s |"
            rule += "---|"
    lines = [header, rule]
    for row in rows:
        base, tensors, api = row["numpy"], row["torch_tensors"], row["torch_numpy_api"]
        cpu_cell = f" {tensors['ratio_cpu_time']:.2f}x |" if on_cpu else ""
        line = (
            f"| {row['task']} | {row['worlds']} | {base['steps_per_s']:,.0f} | {tensors['steps_per_s']:,.0f} | "
            f"{tensors['ratio']:.2f}x |{cpu_cell} {api['steps_per_s']:,.0f} | {api['ratio']:.2f}x | "
            f"{base['peak_mb']:.0f} | {tensors['peak_mb']:.0f} |"
        )
        if policy:
            line += f" {row['policy_fp32']['steps_per_s']:,.0f} |"
            if autocast:
                line += f" {row['policy_bf16']['steps_per_s']:,.0f} |"
        lines.append(line)
    return "\n".join(lines)


def parse_tasks(text: str) -> list[str]:
    tasks = list(TASKS) if text == "all" else [name.strip() for name in text.split(",") if name.strip()]
    unknown = [name for name in tasks if name not in TASKS]
    if unknown or not tasks:
        raise SystemExit(f"error: --task must be 'all' or a comma list of {', '.join(TASKS)}, got {text!r}")
    return tasks


def parse_worlds(text: str) -> list[int]:
    try:
        worlds = [int(value) for value in text.split(",") if value.strip()]
    except ValueError:
        worlds = []
    if not worlds or min(worlds) < 1:
        raise SystemExit(f"error: --worlds must be a comma list of integers >= 1, e.g. 64,256,1024,4096, got {text!r}")
    return worlds


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="all", help=f"'all' or a comma list of {', '.join(TASKS)}")
    parser.add_argument("--worlds", default="64,256,1024,4096", help="comma list of world counts")
    parser.add_argument("--device", default="cpu", help="torch core's device: cpu, cuda, cuda:<index>")
    parser.add_argument("--seconds", type=float, default=1.5, help="time per side (numpy, torch, ...) and row")
    parser.add_argument("--rounds", type=int, default=3, help="turns the sides take within --seconds")
    parser.add_argument("--mini", action="store_true", help="the CPU-sized presets (AdvComm/<Task>Mini-v0)")
    parser.add_argument("--policy", action="store_true", help="also time the tensor step driven by the network")
    parser.add_argument("--autocast", choices=("bf16",), default=None, help="with --policy: also under bf16 autocast")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--quick", action="store_true", help="a short run: --worlds 64,256 --seconds 0.5")
    parser.add_argument("--json", default=None, help="also write the numbers to this file")
    args = parser.parse_args(argv)
    if args.quick:
        args.worlds, args.seconds = "64,256", min(args.seconds, 0.5)
    try:
        device = check_device(args.device)
    except ValueError as error:
        raise SystemExit(f"error: --device: {error}") from error
    tasks, world_counts = parse_tasks(args.task), parse_worlds(args.worlds)
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    ids = MINI_ENV_IDS if args.mini else ENV_IDS
    rows = []
    for task in tasks:
        for n_worlds in world_counts:
            row: dict[str, Any] = {"task": task, "env_id": ids[task], "worlds": n_worlds}
            row.update(measure(args, ids[task], n_worlds, device))
            rows.append(row)
            print(f"# row {json.dumps(row)}", file=sys.stderr, flush=True)  # kept if a time limit stops the run
    machine = platform.processor() or platform.machine()
    if device.type == "cuda":
        machine = torch.cuda.get_device_name(device)
    result = {
        "device": str(device),
        "machine": machine,
        "torch": torch.__version__,
        "numpy": np.__version__,
        "threads": torch.get_num_threads(),
        "seconds": args.seconds,
        "worlds": "mini presets" if args.mini else "paper",
        "rows": rows,
    }
    print(
        f"# env throughput, torch core on {device} ({machine}) vs numpy core; torch {torch.__version__}, "
        f"numpy {np.__version__}, {result['threads']} torch thread(s), {result['worlds']} worlds, "
        f"{args.seconds:g} s per side in {args.rounds} turns\n"
    )
    print(table(rows, device, args.policy, args.autocast is not None))
    print()
    print(json.dumps(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
