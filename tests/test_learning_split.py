"""A short cooperative run on (a small) SplitCoverage lifts the team above the random heuristic.

The paper's 24x24 task needs millions of steps; a 12x12 world with 3 team members (fov 8, range 8,
72 steps, the self-interested slot inactive as in phase 1) shows the same effect in ~20k steps.
Both the trained team and ``sb3_advcomm.baselines``' random heuristic are scored on the same 32
seeded episodes with the evaluation settings (no early termination); an episode may still end
early when every paying cell is covered, so lengths are not required to be equal.
"""

from __future__ import annotations

import pytest
import torch as th

import sb3_advcomm
from sb3_advcomm.baselines import heuristic_for
from sb3_advcomm.callbacks import evaluate_roles
from sb3_advcomm.ppo import MultiAgentPPO

ENV_ID = "AdvComm/SplitCoverage-v0"
TASK = {
    "world_size": 12,
    "fov": 8,
    "comm_range": 8.0,
    "max_steps": 72,
    "n_cooperative": 3,
    "inactive_agents": [0],
}


def team_return(policy) -> float:
    env = sb3_advcomm.make_vec_env(ENV_ID, 16, early_termination=False, ensure_connectivity=False, **TASK)
    result = evaluate_roles(policy, env, 32, n_self_interested=1, seed=1000, deterministic=False, fixed_length=False)
    return float(result.role_returns("cooperative").mean())


@pytest.mark.slow
def test_cooperative_training_beats_the_random_heuristic() -> None:
    threads = th.get_num_threads()
    th.set_num_threads(1)
    try:
        env = sb3_advcomm.make_vec_env(ENV_ID, 16, seed=0, **TASK)
        model = MultiAgentPPO(
            "AdvCommPolicy",
            env,
            n_steps=64,
            batch_size=256,
            n_epochs=5,
            learning_rate=1e-3,
            gamma=0.9,
            ent_coef=0.01,
            seed=0,
            policy_kwargs={"gnn_features": 32},
        )
        untrained = team_return(model)
        model.learn(24_000)
        trained = team_return(model)
        heuristic = team_return(heuristic_for("split_coverage", seed=0))
    finally:
        th.set_num_threads(threads)
    print(f"team return: untrained {untrained:.2f}, trained {trained:.2f}, random heuristic {heuristic:.2f}")
    assert trained > untrained + 3.0, (untrained, trained)
    assert trained > 1.2 * heuristic, (trained, heuristic)
