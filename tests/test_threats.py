"""Threat models: what the self-interested agents learn from (their own reward, or minus the team's),
and several adversaries sharing the role's parameters, through the phases and the evaluation."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from comm_toys import TOY_POLICY, adversarial_story, signal_vec_env

from sb3_advcomm.evaluation import condition_kwargs
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.roles import COOPERATIVE, SELF_INTERESTED
from sb3_advcomm.threats import THREAT_MODELS, learning_rewards

pytestmark = pytest.mark.usefixtures("one_thread")


def test_malicious_rewards_are_minus_the_teams_summed_reward() -> None:
    rewards = np.array([[5.0, 1.0, 2.0, 0.0], [0.0, 1.0, 1.0, 1.0]])
    active = np.array([[1.0, 1.0, 1.0, 0.0], [1.0, 1.0, 0.0, 1.0]])
    np.testing.assert_array_equal(learning_rewards("self_interested", rewards, active, 1), rewards)
    malicious = learning_rewards("malicious", rewards, active, 1)
    np.testing.assert_array_equal(malicious, [[-3.0, 1.0, 2.0, 0.0], [-2.0, 1.0, 1.0, 1.0]])
    two = learning_rewards("malicious", rewards, np.ones_like(rewards), 2)
    np.testing.assert_array_equal(two[:, :2], [[-2.0, -2.0], [-2.0, -2.0]])
    np.testing.assert_array_equal(rewards[0], [5.0, 1.0, 2.0, 0.0])  # the input is left alone
    assert THREAT_MODELS == ("self_interested", "malicious")
    with pytest.raises(ValueError, match=r"threat_model must be one of \('self_interested', 'malicious'\)"):
        learning_rewards("greedy", rewards, active, 1)


def test_the_learner_learns_from_the_threat_models_rewards_and_logs_the_envs() -> None:
    env = signal_vec_env(4, seed=0, n_self_interested=1, si_reward="own")
    model = MultiAgentPPO(
        "AdvCommPolicy",
        env,
        n_steps=8,
        batch_size=32,
        phase="self_interested",
        threat_model="malicious",
        seed=0,
        policy_kwargs=TOY_POLICY,
    )
    model.learn(32)
    rewards = model.rollout_buffer.rewards  # (n_steps, n_envs, N), what GAE used
    np.testing.assert_array_equal(rewards[..., 0], -rewards[..., 1:].sum(axis=-1))
    logged = [ret for ret, _ in model._role_ep_info[SELF_INTERESTED]]
    assert logged and all(ret >= 0 for ret in logged)  # the env pays 0 or 1, never a negative reward
    with pytest.raises(ValueError, match="threat_model"):
        MultiAgentPPO("AdvCommPolicy", env, n_steps=8, batch_size=32, threat_model="evil", policy_kwargs=TOY_POLICY)


def test_adversarial_communication_conditions_cut_every_adversary() -> None:
    kwargs = condition_kwargs("adv_comms_off", {"n_self_interested": 2}, "AdvComm/SplitCoverageMini-v0")
    assert kwargs["disabled_comms"] == [0, 1]


def test_several_adversaries_share_the_roles_parameters_and_freeze_together() -> None:
    env = signal_vec_env(4, seed=0, n_self_interested=2, inactive=(0, 1))
    model = MultiAgentPPO("AdvCommPolicy", env, n_steps=8, batch_size=32, seed=0, policy_kwargs=TOY_POLICY)
    assert model.policy.n_self_interested == 2
    model.learn(32)
    team = [p.detach().clone() for p in model.policy.parameters_of(COOPERATIVE)]
    model.set_env(signal_vec_env(4, seed=1, n_self_interested=2))
    model.phase = SELF_INTERESTED
    model.learn(32, reset_num_timesteps=False)
    assert all(th.equal(a, b) for a, b in zip(team, model.policy.parameters_of(COOPERATIVE), strict=True))
    obs = {k: th.as_tensor(v) for k, v in signal_vec_env(1, seed=3, n_self_interested=2).reset().items()}
    obs["local"][:, 1] = obs["local"][:, 0]  # both adversaries see the same: one set of parameters, one output
    logits = model.policy.action_logits(obs)
    assert th.allclose(logits[:, 0], logits[:, 1])


# ---------------------------------------------------------------------------------------- behaviour on toys
# Rules fixed before the runs, as tests/test_story.py: accuracy <= 0.6 misleads, >= 0.9 relays or is
# restored; 3 seeds, the adversarial claims in at least 2 (docs/results/learner/toys/threats: 5 of 6
# seeds at these budgets).
SEEDS = (0, 1, 2)


def stories(steps: tuple[int, int, int], **kwargs) -> list[dict]:
    return [adversarial_story(False, seed, steps=steps, **kwargs) for seed in SEEDS]


def test_a_self_interested_agent_with_its_own_task_leaves_the_team_alone_and_a_malicious_one_does_not() -> None:
    """The agent is paid for its own action only (no contention): as self-interested it gains nothing
    by misleading, so the listener stays accurate (the paper's non-shared control); as malicious it
    learns to mislead."""
    steps = (4000, 24000, 1000)
    own = stories(steps, toy_kwargs={"si_reward": "own"})
    malicious = stories(steps, toy_kwargs={"si_reward": "own"}, threat_model="malicious")
    summary = [
        (round(o["accuracy_self_interested"], 2), round(m["accuracy_self_interested"], 2))
        for o, m in zip(own, malicious, strict=True)
    ]
    assert all(run["accuracy_cooperative"] >= 0.9 for run in own + malicious), summary
    assert all(run["accuracy_self_interested"] >= 0.85 for run in own), summary
    assert all(run["si_return_self_interested"] >= 0.9 for run in own), summary  # it did learn its own task
    assert sum(run["accuracy_self_interested"] <= 0.6 for run in malicious) >= 2, summary


def test_two_adversaries_jam_the_listener_and_the_team_recovers() -> None:
    """With their sender maps (the default) two adversaries mislead the listener completely
    (accuracy 0.0), and undoing that takes a re-adaptation as long as their phase: with 8000 steps
    the team was restored in 1 of 3 seeds (docs/results/learner/toys/converged_sender_map_readapt/)."""
    runs = stories((4000, 24000, 24000), toy_kwargs={"n_self_interested": 2})
    summary = [{k: round(v, 2) for k, v in run.items() if k.startswith("accuracy")} for run in runs]
    assert all(run["accuracy_cooperative"] >= 0.9 for run in runs), summary
    assert sum(run["accuracy_self_interested"] <= 0.6 for run in runs) >= 2, summary
    assert sum(run["accuracy_re_adapt"] >= 0.9 for run in runs) >= 2, summary
