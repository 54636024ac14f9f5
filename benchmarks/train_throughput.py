"""End-to-end training throughput of MultiAgentPPO against the compute floor, per phase and recipe.

For each recipe (``paper``, ``release``) and phase (``cooperative`` with the self-interested slot
inactive, ``self_interested``, ``re_adapt``), on a task with the paper network: ``learn``, env steps
per second of ``MultiAgentPPO.learn`` (after one warm-up iteration); ``floor``, in the same process,
the time the same policy needs for the same work on synthetic tensors and nothing else: ``n_steps``
rollout inference calls on a batch of ``n_envs`` observations plus every PPO minibatch pass (loss,
backward, gradient clipping, Adam step). Both evaluate only the critics the phase's loss uses
(``MultiAgentPPO.critic_roles``: the paper recipe skips the frozen role's critic, the release recipe
uses every critic), so the ratio compares like with like. Efficiency = floor time / learn time (goal:
>= 0.7), by wall clock and by process CPU time (the latter is robust to other processes sharing the
cores; with one torch thread it is the better measure on a busy machine). ``--baseline`` also times
``learn`` with every critic evaluated (the instance setting ``skip_unused_critics`` off). Peak RSS is
the process's maximum resident set size (goal: < 2 GB for the paper-sized run).

The default is small (16 worlds x 64 steps, minibatch 256, 5 epochs; a few minutes on one thread);
the paper's batch is ``--n-steps 312 --batch-size 1000`` (16 x 312 = 4992).

    python benchmarks/train_throughput.py [--env AdvComm/Coverage-v0] [--device cpu] [--threads 1]
        [--recipes paper,release] [--phases cooperative,self_interested,re_adapt] [--baseline]
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
import warnings

import numpy as np
import torch as th

import sb3_advcomm
from sb3_advcomm.buffers import MultiAgentRolloutBufferSamples
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.recipes import check_recipe_name
from sb3_advcomm.roles import COOPERATIVE, PHASES, check_phase


def synthetic_obs(model: MultiAgentPPO, batch: int, rng: np.random.Generator) -> dict[str, th.Tensor]:
    """Random observations of the right shapes and dtypes (0/1 maps, a random graph)."""
    out = {}
    for key, space in model.observation_space.spaces.items():
        values = rng.integers(0, 2, size=(batch, *space.shape)).astype(space.dtype)
        out[key] = th.as_tensor(values, device=model.device)
    adjacency = out["adjacency"]
    out["adjacency"] = th.triu(adjacency, 1) + th.triu(adjacency, 1).transpose(1, 2)
    return out


def compute_floor(model: MultiAgentPPO, active: np.ndarray, repeats: int) -> dict[str, float]:
    """Seconds per iteration of pure policy compute: rollout inference and PPO minibatch passes."""
    rng = np.random.default_rng(0)
    policy = model.policy
    n_envs, n_steps, batch_size = model.n_envs, model.n_steps, model.batch_size
    total = n_envs * n_steps
    step_obs = synthetic_obs(model, n_envs, rng)
    minibatches = []
    for start in range(0, total, batch_size):
        size = min(batch_size, total - start)
        obs = synthetic_obs(model, size, rng)
        with th.no_grad():
            actions, out = policy.act(obs, value_roles=model.critic_roles())
        shape = (size, policy.n_agents)
        minibatches.append(
            MultiAgentRolloutBufferSamples(
                observations=obs,
                actions=actions,
                old_values=out.values,
                old_log_prob=out.log_prob,
                old_logits=out.logits,
                advantages=th.randn(shape, device=model.device),
                credited_advantages=th.randn(shape, device=model.device),
                returns=th.randn(shape, device=model.device),
                active=th.as_tensor(np.broadcast_to(active, shape).copy(), dtype=th.float32, device=model.device),
            )
        )
    max_grad_norm = model.recipe.max_grad_norm
    trainable = [p for p in policy.parameters() if p.requires_grad]

    def sync() -> None:
        if model.device.type == "cuda":
            th.cuda.synchronize()

    policy.set_training_mode(False)
    value_roles = model.critic_roles()  # as the rollout: only the critics the phase's loss uses
    with th.no_grad():
        policy.act(step_obs, value_roles=value_roles)
        sync()
        start, cpu_start = time.perf_counter(), time.process_time()
        for _ in range(n_steps * repeats):
            actions, _ = policy.act(step_obs, value_roles=value_roles)
            actions.cpu()
        sync()
    inference = (time.perf_counter() - start) / repeats
    inference_cpu = (time.process_time() - cpu_start) / repeats
    policy.set_training_mode(True)
    state = {k: v.clone() for k, v in policy.state_dict().items()}
    optimizer_state = policy.optimizer.state_dict()
    start, cpu_start = time.perf_counter(), time.process_time()
    for _ in range(repeats):
        for _ in range(model.n_epochs):
            for data in minibatches:
                loss, _ = model.compute_loss(data, 0.2, model.value_clip_range())
                policy.optimizer.zero_grad()
                loss.backward()
                if max_grad_norm is not None:
                    th.nn.utils.clip_grad_norm_(trainable, max_grad_norm)
                policy.optimizer.step()
    sync()
    update = (time.perf_counter() - start) / repeats
    update_cpu = (time.process_time() - cpu_start) / repeats
    policy.load_state_dict(state)
    policy.optimizer.load_state_dict(optimizer_state)
    return {
        "inference_s": inference,
        "update_s": update,
        "floor_s": inference + update,
        "floor_cpu_s": inference_cpu + update_cpu,
    }


def build(args: argparse.Namespace, recipe: str, phase: str) -> MultiAgentPPO:
    """A model in ``phase`` under ``recipe`` on its env (phase 1: the self-interested slot inactive)."""
    inactive = [0] if phase == COOPERATIVE else []
    env = sb3_advcomm.make_vec_env(args.env, args.n_envs, seed=0, inactive_agents=inactive)
    return MultiAgentPPO(
        "AdvCommPolicy",
        env,
        phase=phase,
        recipe=recipe,
        learning_rate=5e-4,
        n_steps=args.n_steps,
        batch_size=args.batch_size,
        n_epochs=args.n_epochs,
        gamma=0.9,
        ent_coef=0.01,
        seed=0,
        device=args.device,
    )


def time_learn(model: MultiAgentPPO, iterations: int) -> tuple[float, float]:
    """Wall-clock and process CPU seconds per rollout+update iteration of ``learn``, after a warm-up one."""
    per_iteration = model.n_steps * model.n_envs
    model.learn(per_iteration)  # warm-up: one rollout and update
    start, cpu_start = time.perf_counter(), time.process_time()
    model.learn(per_iteration * iterations, reset_num_timesteps=False)
    if model.device.type == "cuda":
        th.cuda.synchronize()
    return (time.perf_counter() - start) / iterations, (time.process_time() - cpu_start) / iterations


def measure(args: argparse.Namespace, recipe: str, phase: str) -> dict[str, object]:
    """One row: learn and floor env-steps/s of ``phase`` under ``recipe``."""
    model = build(args, recipe, phase)
    per_iteration = args.n_steps * args.n_envs
    learn_s, learn_cpu_s = time_learn(model, args.iterations)
    active = np.ones(model.policy.n_agents, dtype=np.float32)
    if phase == COOPERATIVE:
        active[0] = 0.0  # the self-interested slot is inactive in the cooperative phase
    floor = compute_floor(model, active, repeats=1)
    row: dict[str, object] = {
        "recipe": recipe,
        "phase": phase,
        "critics": "+".join(model.critic_roles()),
        "learn_steps_per_s": per_iteration / learn_s,
        "floor_steps_per_s": per_iteration / floor["floor_s"],
        "learn_s_per_iteration": learn_s,
        "floor_inference_s": floor["inference_s"],
        "floor_update_s": floor["update_s"],
        "efficiency": floor["floor_s"] / learn_s,
        "efficiency_cpu_time": floor["floor_cpu_s"] / learn_cpu_s,
    }
    if args.baseline:
        every = build(args, recipe, phase)
        every.skip_unused_critics = False
        every_s, _ = time_learn(every, args.iterations)
        row["learn_every_critic_steps_per_s"] = per_iteration / every_s
    return row


def table(rows: list[dict[str, object]], baseline: bool) -> str:
    """The rows as a markdown table."""
    header = (
        "| recipe | phase | critics evaluated | learn env-steps/s | floor env-steps/s | efficiency (wall) "
        "| efficiency (CPU time) |"
    )
    rule = "|---|---|---|---|---|---|---|"
    if baseline:
        header += " learn, every critic |"
        rule += "---|"
    lines = [header, rule]
    for row in rows:
        line = (
            f"| {row['recipe']} | {row['phase']} | {row['critics']} | {row['learn_steps_per_s']:,.0f} | "
            f"{row['floor_steps_per_s']:,.0f} | {row['efficiency']:.2f} | {row['efficiency_cpu_time']:.2f} |"
        )
        if baseline:
            line += f" {row['learn_every_critic_steps_per_s']:,.0f} |"
        lines.append(line)
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, object]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="AdvComm/Coverage-v0")
    parser.add_argument("--n-envs", type=int, default=16)
    parser.add_argument("--n-steps", type=int, default=64, help="per world (the paper's batch: 312, 16 x 312 = 4992)")
    parser.add_argument("--batch-size", type=int, default=256, help="minibatch (the paper's: 1000)")
    parser.add_argument("--n-epochs", type=int, default=5)
    parser.add_argument("--iterations", type=int, default=2, help="timed rollout+update iterations")
    parser.add_argument("--recipes", default="paper,release")
    parser.add_argument("--phases", default=",".join(PHASES))
    parser.add_argument("--baseline", action="store_true", help="also time learn with every critic evaluated")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    args = parser.parse_args(argv)
    if args.threads is not None:
        th.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", message="You have specified a mini-batch size")
    recipes = [check_recipe_name(name) for name in args.recipes.split(",")]
    phases = [check_phase(name) for name in args.phases.split(",")]

    rows = [measure(args, recipe, phase) for recipe in recipes for phase in phases]
    peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    result: dict[str, object] = {
        "env": args.env,
        "device": args.device,
        "threads": th.get_num_threads(),
        "n_envs": args.n_envs,
        "batch": args.n_steps * args.n_envs,
        "minibatch": args.batch_size,
        "epochs": args.n_epochs,
        "rows": rows,
        "peak_rss_mb": peak_rss_mb,
    }
    print(
        f"{args.env}, {args.n_envs} worlds x {args.n_steps} steps = batch {result['batch']}, minibatch "
        f"{args.batch_size}, {args.n_epochs} epochs, {result['threads']} torch thread(s), {args.device}"
    )
    print(table(rows, args.baseline))
    print(
        "efficiency (floor / learn time), wall clock and process CPU time (goal >= 0.7); "
        f"peak RSS {peak_rss_mb:.0f} MB (goal < 2048)"
    )
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main(sys.argv[1:])
