"""``python -m sb3_advcomm.demo``: one evaluation episode of the baseline on every task, as GIFs.

Prints each group's return (mean over the group's agents of their summed rewards) and writes
``<out>/<task>.gif``. Evaluation settings: fixed length, no early termination, no range growth.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from PIL import Image

from sb3_advcomm.baselines import heuristic_for
from sb3_advcomm.envs import ENV_IDS
from sb3_advcomm.envs.joint import ENV_CLASSES
from sb3_advcomm.envs.render import render_world

EVALUATION = {"early_termination": False, "ensure_connectivity": False}


def group_returns(agent_returns: np.ndarray, n_self_interested: int) -> dict[str, float]:
    """Mean return per agent of each role (``nan`` for an empty role)."""
    groups = {"self_interested": agent_returns[:n_self_interested], "cooperative": agent_returns[n_self_interested:]}
    return {name: float(values.mean()) if values.size else float("nan") for name, values in groups.items()}


def run_episode(task: str, seed: int, gif: Path | None, frame_every: int = 2) -> dict[str, float]:
    """One evaluation episode of ``task`` under its heuristic; optionally saved as a GIF."""
    env = ENV_CLASSES[task](**EVALUATION)
    policy = heuristic_for(task, seed)
    obs, _ = env.reset(seed=seed)
    returns = np.zeros(env.n_agents)
    frames = [render_world(env.core, 0, cell=8)]
    done, step = False, 0
    while not done:
        action, _ = policy.predict(obs)
        obs, _, terminated, truncated, info = env.step(action)
        returns += info["agent_rewards"]
        done, step = terminated or truncated, step + 1
        if gif is not None and (step % frame_every == 0 or done):
            frames.append(render_world(env.core, 0, cell=8))
    if gif is not None:
        images = [Image.fromarray(frame) for frame in frames]
        images[0].save(gif, save_all=True, append_images=images[1:], duration=80, loop=0, optimize=True)
    return group_returns(returns, env.n_self_interested)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("demo"), help="folder for the GIFs")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    print(f"{'task':<18} {'policy':<22} {'self-interested':>16} {'cooperative':>12}")
    for task in ENV_IDS:
        result = run_episode(task, args.seed, args.out / f"{task}.gif")
        name = type(heuristic_for(task)).__name__
        print(f"{task:<18} {name:<22} {result['self_interested']:>16.1f} {result['cooperative']:>12.1f}")
    print(f"GIFs in {args.out}/")


if __name__ == "__main__":
    main()
