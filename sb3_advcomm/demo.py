"""``python -m sb3_advcomm.demo``: train a cooperative team briefly and evaluate it.

The main job on a small default: a cooperative team (phase 1, the self-interested slot inactive)
learns a CPU-sized SplitCoverage (12x12, 3 team members) with ``MultiAgentPPO`` for
``--timesteps`` steps; then it is evaluated on seeded fixed-length episodes with communication,
without communication (all links cut), and against the random heuristic. Writes into ``--out``:
``evaluation.csv``/``.md`` (each group's mean return per agent), ``evaluation.png`` (cumulative
reward over the episode), ``team.gif`` (one episode of the trained team), ``model.zip``, and with
``--baselines`` one GIF per task of its hand-written baseline.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch as th
from PIL import Image

from sb3_advcomm.baselines import heuristic_for
from sb3_advcomm.envs import ENV_IDS
from sb3_advcomm.envs.joint import ENV_CLASSES
from sb3_advcomm.envs.render import cell_for_width, render_world
from sb3_advcomm.envs.vec_env import make_vec_env
from sb3_advcomm.evaluation import EVALUATION_SETTINGS, evaluate_conditions, markdown_table, summary_rows, write_summary
from sb3_advcomm.plotting import plot_cumulative_rewards
from sb3_advcomm.ppo import MultiAgentPPO

ENV_ID = "AdvComm/SplitCoverage-v0"
#: A CPU-sized SplitCoverage: the paper's rules on a 12x12 world with 3 team members.
MINI_SPLIT = {"world_size": 12, "fov": 8, "comm_range": 8.0, "max_steps": 72, "n_cooperative": 3}
#: Phase 1 trains the team alone: the self-interested slot stays in the observation, inactive.
PHASE_1 = {"inactive_agents": [0]}
PPO_SETTINGS = dict(n_steps=64, batch_size=256, n_epochs=5, learning_rate=1e-3, gamma=0.9, ent_coef=0.01)
POLICY_KWARGS = {"gnn_features": 32}


#: The GIFs' least width in pixels: a size one can watch (a 12x12 world at 34 pixels per cell).
GIF_WIDTH = 400


def save_gif(frames: list[np.ndarray], path: Path) -> None:
    images = [Image.fromarray(frame) for frame in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=80, loop=0, optimize=True)


def record_episode(policy, task: str, env_kwargs: dict, seed: int, path: Path, frame_every: int = 1) -> np.ndarray:
    """One evaluation episode of ``policy`` as a GIF; returns the per-agent returns."""
    env = ENV_CLASSES[task](**{**env_kwargs, **EVALUATION_SETTINGS})
    obs, _ = env.reset(seed=seed)
    returns = np.zeros(env.n_agents)
    cell = cell_for_width(env.core.size, GIF_WIDTH)
    frames = [render_world(env.core, 0, cell=cell)]
    done, step = False, 0
    while not done:
        action, _ = policy.predict(obs, deterministic=False)
        obs, _, terminated, truncated, info = env.step(action)
        returns += info["agent_rewards"]
        done, step = terminated or truncated, step + 1
        if step % frame_every == 0 or done:
            frames.append(render_world(env.core, 0, cell=cell))
    save_gif(frames, path)
    return returns


def train_team(timesteps: int, seed: int, progress_bar: bool) -> MultiAgentPPO:
    env = make_vec_env(ENV_ID, 16, seed=seed, **MINI_SPLIT, **PHASE_1)
    model = MultiAgentPPO("AdvCommPolicy", env, seed=seed, policy_kwargs=POLICY_KWARGS, **PPO_SETTINGS)
    model.learn(timesteps, progress_bar=progress_bar)
    return model


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("demo"), help="output folder")
    parser.add_argument("--timesteps", type=int, default=64_000, help="training env steps")
    parser.add_argument("--episodes", type=int, default=32, help="evaluation episodes per condition")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on 2 cores)")
    parser.add_argument("--baselines", action="store_true", help="also write a baseline GIF for every task")
    parser.add_argument("--no-progress", action="store_true", help="hide progress bars")
    args = parser.parse_args(argv)
    if args.timesteps < 1 or args.episodes < 1:
        parser.error("--timesteps and --episodes must be >= 1")
    th.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)

    start = time.perf_counter()
    print(f"Training a cooperative team on a mini {ENV_ID} ({MINI_SPLIT}) for {args.timesteps} steps...")
    model = train_team(args.timesteps, args.seed, progress_bar=not args.no_progress)
    model.save(args.out / "model.zip")
    trained_s = time.perf_counter() - start

    env_kwargs = {**MINI_SPLIT, **PHASE_1}
    results = evaluate_conditions(
        model,
        ENV_ID,
        ["comms_on", "comms_off", "heuristic"],
        env_kwargs,
        n_episodes=args.episodes,
        seed=10_000 + args.seed,  # held-out layouts
        progress_bar=not args.no_progress,
    )
    rows = summary_rows(results)
    write_summary(rows, args.out)
    plot_cumulative_rewards(results, args.out / "evaluation.png", title=f"mini {ENV_ID}, cooperative team")
    record_episode(model, "split_coverage", env_kwargs, 10_000 + args.seed, args.out / "team.gif")
    print(f"\nTrained in {trained_s:.0f} s. Team return per agent over {args.episodes} seeded episodes:\n")
    print(markdown_table(rows))
    if args.baselines:
        for task in ENV_IDS:
            returns = record_episode(heuristic_for(task, args.seed), task, {}, args.seed, args.out / f"{task}.gif", 2)
            print(f"baseline {task}: mean return per agent {returns.mean():.1f} -> {args.out / (task + '.gif')}")
    print(f"Wrote evaluation.csv, evaluation.md, evaluation.png, team.gif and model.zip to {args.out}/")


if __name__ == "__main__":
    main()
