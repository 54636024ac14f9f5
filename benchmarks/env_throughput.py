"""Env-steps per second of the batched core against the plain reference, in one run.

    python benchmarks/env_throughput.py [--seconds 5] [--n-envs 64]

Random actions, resets included (coverage resets every few dozen steps under random actions with
early termination). The batched side is ``sb3_advcomm.make_vec_env(env_id, 64)``: one step moves
64 worlds, so it counts 64 env-steps. The reference is ``tests/reference.py`` (one world, a Python
loop per agent), reset on layouts drawn by a plain loop version of the same generators. Prints
a Markdown table with the ratio.
"""

from __future__ import annotations

import argparse
import math
import platform
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from reference import ReferenceWorld

import sb3_advcomm

TASKS = {"coverage": "AdvComm/Coverage-v0", "path_planning": "AdvComm/PathPlanning-v0"}


def plain_layout(task: str, world: ReferenceWorld, rng: np.random.Generator) -> dict:
    """A fresh layout drawn with plain loops: the reference's counterpart of ``envs/maps.py``."""
    size, n = world.size, world.n
    if task == "path_planning":
        obstacles = np.zeros((size, size), dtype=bool)
        for row in range(1, size - 2, 2):
            for col in range(size):
                if 1 <= col <= size // 2 - 2 or size // 2 + 1 <= col <= size - 2:
                    obstacles[row, col] = True
        free = [(r, c) for r in range(size) for c in range(size) if not obstacles[r, c]]
        picks = rng.choice(len(free), 2 * n, replace=False)
        cells = np.array([free[i] for i in picks], dtype=np.int64)
        return {"obstacles": obstacles, "positions": cells[:n], "goals": cells[n:]}
    obstacles = np.ones((size, size), dtype=bool)
    r, c = (int(v) for v in rng.integers(0, size, 2))
    obstacles[r, c] = False
    carved, target = 1, math.ceil(0.6 * size * size)
    while carved < target:  # random walk, staying on the map
        dr, dc = ((-1, 0), (1, 0), (0, -1), (0, 1))[rng.integers(4)]
        r, c = min(max(r + dr, 0), size - 1), min(max(c + dc, 0), size - 1)
        if obstacles[r, c]:
            obstacles[r, c] = False
            carved += 1
    free = [(r, c) for r in range(size) for c in range(size) if not obstacles[r, c]]
    centre = free[rng.integers(len(free))]
    positions = []
    for _ in range(n):
        for k in range(32):
            sigma = 1 + 0.5 * k
            cand = (round(centre[0] + sigma * rng.normal()), round(centre[1] + sigma * rng.normal()))
            if 0 <= cand[0] < size and 0 <= cand[1] < size and not obstacles[cand]:
                break
        else:
            cand = free[rng.integers(len(free))]
        positions.append(cand)
    return {"obstacles": obstacles, "positions": np.array(positions, dtype=np.int64)}


def batched_rate(env_id: str, n_envs: int, seconds: float) -> float:
    env = sb3_advcomm.make_vec_env(env_id, n_envs, seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    n_agents = env.action_space.shape[0]
    actions = rng.integers(0, 5, (256, n_envs, n_agents))
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        env.step(actions[steps % 256])
        steps += 1
    return steps * n_envs / (time.perf_counter() - start)


def reference_rate(task: str, seconds: float) -> float:
    rng = np.random.default_rng(0)
    world = ReferenceWorld(task, seed=0)
    world.reset(plain_layout(task, world, rng))
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        _, _, terminated, truncated = world.step(rng.integers(0, 5, world.n))
        steps += 1
        if terminated or truncated:
            world.reset(plain_layout(task, world, rng))
    return steps / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0, help="time per measurement")
    parser.add_argument("--n-envs", type=int, default=64)
    args = parser.parse_args()
    print(f"# env throughput ({platform.processor() or platform.machine()}, numpy {np.__version__})\n")
    print(f"| task | make_vec_env ({args.n_envs} worlds) steps/s | reference steps/s | ratio |")
    print("|---|---|---|---|")
    for task, env_id in TASKS.items():
        fast = batched_rate(env_id, args.n_envs, args.seconds)
        slow = reference_rate(task, args.seconds)
        print(f"| {task} | {fast:,.0f} | {slow:,.0f} | {fast / slow:.1f}x |")


if __name__ == "__main__":
    main()
