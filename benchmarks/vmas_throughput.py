"""Env-steps per second of ``VmasVecEnv`` against VMAS's own vectorised step, in one run.

    python benchmarks/vmas_throughput.py [--scenario dispersion] [--num-envs 32 256 1024] [--n-steps 100]

Both sides simulate the same scenario, worlds, seed and random discrete actions, so they do the
same work: the same episodes and the same resets (all worlds at once when all finished, else one
``reset_at`` per finished world, then the observations once). The VMAS side is ``env.step`` on
pre-made action tensors; the adapter side is ``VmasVecEnv.step`` on a numpy action array (what
SB3 hands it), with its joint observations, links, numpy conversion and infos list.

A step of ``B`` worlds counts ``B`` env-steps. After ``--warmup`` untimed steps, the sides take
turns running ``--n-steps`` steps, ``--repeats`` times, each on its own VMAS random state (VMAS
keeps one generator for all its envs), so a busy machine slows them alike. Prints a Markdown table:
env-steps/s over all turns, and the ratio adapter/VMAS, the median over turns of the speed ratio
in the same turn (turn ``k`` of every side runs the same steps).
"""

from __future__ import annotations

import argparse
import platform
import time
from collections.abc import Callable

import numpy as np
import torch
import vmas
from vmas.simulator.environment.environment import Environment

from sb3_advcomm.wrappers.vmas import VmasVecEnv


class VmasSide:
    """VMAS used directly, as a careful user would: step, reset the finished worlds, observe."""

    def __init__(self, args: argparse.Namespace, num_envs: int) -> None:
        self.device = args.device
        self.env = vmas.make_env(
            args.scenario,
            num_envs=num_envs,
            device=args.device,
            continuous_actions=False,
            seed=0,
            max_steps=args.max_steps,
            terminated_truncated=True,
            n_agents=args.n_agents,
        )
        self.early_termination = not args.no_early_termination
        self.actions: list[list[torch.Tensor]] = []
        self.step_count = self.worlds_reset = 0

    def set_actions(self, actions: np.ndarray) -> None:
        """One (num_envs, 1) tensor per agent per step, made before the clock starts."""
        self.actions = [[torch.as_tensor(a[:, [i]], device=self.device) for i in range(a.shape[1])] for a in actions]

    def reset(self) -> None:
        self.env.reset(seed=0)

    def run(self, n_steps: int) -> None:
        env = self.env
        for _ in range(n_steps):
            _, _, terminated, truncated, _ = env.step(self.actions[self.step_count % len(self.actions)])
            self.step_count += 1
            done = terminated | truncated if self.early_termination else truncated
            if done.any():
                if done.all():
                    env.reset(return_observations=False)
                else:
                    for world in torch.nonzero(done).flatten().tolist():
                        env.reset_at(world, return_observations=False)
                env.get_from_scenario(get_observations=True, get_rewards=False, get_infos=False, get_dones=False)
                self.worlds_reset += int(done.sum())


class AdapterSide:
    """``VmasVecEnv``: the same steps through SB3's VecEnv API."""

    def __init__(self, args: argparse.Namespace, num_envs: int, as_tensor: bool) -> None:
        self.env = VmasVecEnv(
            args.scenario,
            num_envs,
            device=args.device,
            seed=0,
            comm_range=args.comm_range,
            max_steps=args.max_steps,
            as_tensor=as_tensor,
            early_termination=not args.no_early_termination,
            n_agents=args.n_agents,
        )
        self.actions = np.zeros((1, num_envs, self.env.n_agents), dtype=np.int64)
        self.step_count = self.worlds_reset = 0

    def set_actions(self, actions: np.ndarray) -> None:
        self.actions = actions

    def reset(self) -> None:
        self.env.reset()  # seeds VMAS with the constructor's seed, 0

    def run(self, n_steps: int) -> None:
        for _ in range(n_steps):
            _, _, dones, _ = self.env.step(self.actions[self.step_count % len(self.actions)])
            self.step_count += 1
            self.worlds_reset += int(dones.sum())


def measure(args: argparse.Namespace, num_envs: int) -> dict[str, tuple[float, float, int]]:
    """Per side: env-steps/s over all its turns, the median over turns of its speed relative to
    VMAS's in the same turn (the same steps, so the same work), and the worlds it reset."""
    sides: dict[str, VmasSide | AdapterSide] = {"vmas": VmasSide(args, num_envs)}
    sides["numpy"] = AdapterSide(args, num_envs, as_tensor=False)
    if not args.no_tensor:
        sides["tensor"] = AdapterSide(args, num_envs, as_tensor=True)
    space = sides["numpy"].env.action_space
    actions = np.random.default_rng(0).integers(0, space.nvec, (max(args.max_steps, 64), num_envs, len(space.nvec)))
    states: dict[str, list] = {}
    for name, side in sides.items():
        side.set_actions(actions)
        side.reset()
        states[name] = list(Environment.vmas_random_state)

    def turn(name: str, run: Callable[[int], None], n_steps: int) -> float:
        Environment.vmas_random_state[:] = states[name]  # this side's own random stream
        start = time.perf_counter()
        run(n_steps)
        elapsed = time.perf_counter() - start
        states[name] = list(Environment.vmas_random_state)
        return elapsed

    for name, side in sides.items():
        turn(name, side.run, args.warmup)
    times: dict[str, list[float]] = {name: [] for name in sides}
    for _ in range(args.repeats):
        for name, side in sides.items():
            times[name].append(turn(name, side.run, args.n_steps))
    steps = args.repeats * args.n_steps * num_envs
    base = np.array(times["vmas"])
    return {
        name: (steps / sum(elapsed), float(np.median(base / np.array(elapsed))), side.worlds_reset)
        for (name, elapsed), side in zip(times.items(), sides.values(), strict=True)
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default="dispersion")
    parser.add_argument("--n-agents", type=int, default=4)
    parser.add_argument("--num-envs", type=int, nargs="+", default=[32, 256, 1024])
    parser.add_argument("--n-steps", type=int, default=50, help="timed steps per turn")
    parser.add_argument("--repeats", type=int, default=8, help="turns per side")
    parser.add_argument("--warmup", type=int, default=10, help="untimed steps per side first")
    parser.add_argument("--max-steps", type=int, default=100, help="episode length (resets are timed)")
    parser.add_argument("--comm-range", type=float, default=0.5, help="link radius of the adapter (<= 0: full graph)")
    parser.add_argument("--no-early-termination", action="store_true", help="episodes end at max_steps only")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--no-tensor", action="store_true", help="skip the as_tensor=True column")
    args = parser.parse_args()
    if args.comm_range is not None and args.comm_range <= 0:
        args.comm_range = None
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    print(
        f"# VMAS throughput: {args.scenario}, {args.n_agents} agents, max_steps {args.max_steps}, "
        f"early termination {not args.no_early_termination}, comm_range {args.comm_range} "
        f"({platform.processor() or platform.machine()}, {args.device}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, vmas {vmas.__version__})\n"
    )
    header = "| num_envs | worlds reset | VMAS env-steps/s | VmasVecEnv (numpy) env-steps/s | ratio |"
    rule = "|---|---|---|---|---|"
    if not args.no_tensor:
        header += " VmasVecEnv (as_tensor) env-steps/s | ratio |"
        rule += "---|---|"
    print(header)
    print(rule)
    for num_envs in args.num_envs:
        rates = measure(args, num_envs)
        (base, _, resets), (fast, ratio, adapter_resets) = rates["vmas"], rates["numpy"]
        if adapter_resets != resets:  # the sides must have done the same work
            raise RuntimeError(f"VMAS reset {resets} worlds but the adapter {adapter_resets}")
        row = f"| {num_envs} | {resets} | {base:,.0f} | {fast:,.0f} | {ratio:.2f} |"
        if "tensor" in rates:
            row += f" {rates['tensor'][0]:,.0f} | {rates['tensor'][1]:.2f} |"
        print(row, flush=True)


if __name__ == "__main__":
    main()
