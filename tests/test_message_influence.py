"""scripts/message_influence.py: how far the self-interested agent's messages can move the team."""

from __future__ import annotations

import pytest
import torch as th

from sb3_advcomm.envs.vec_env import make_vec_env
from sb3_advcomm.ppo import MultiAgentPPO

pytestmark = pytest.mark.usefixtures("one_thread")
ENV_ID = "AdvComm/PathPlanningMini-v0"
SMALL_POLICY = dict(gnn_features=16, actor_hidden=[16], critic_hidden=[16])


@pytest.fixture
def influence(monkeypatch):
    monkeypatch.syspath_prepend("scripts")
    import message_influence

    return message_influence


@pytest.fixture
def states(influence):
    model = MultiAgentPPO(
        "AdvCommPolicy", make_vec_env(ENV_ID, 2), phase="self_interested", seed=0, policy_kwargs=SMALL_POLICY
    )
    obs, config = influence.collect_states(model.policy, ENV_ID, {}, n_episodes=2, seed=0)
    return model.policy, obs, config


def test_a_louder_message_reaches_further_and_never_past_the_agents_links(influence, states) -> None:
    policy, obs, config = states
    trainable = [param.requires_grad for param in policy.parameters()]
    assert any(trainable) and not all(trainable)  # the self-interested phase: the team is frozen
    assert obs["adjacency"].shape[0] == 2 * config.max_steps  # every step of both episodes
    row = influence.measure(policy, obs, config.n_self_interested, loudness=(1, 16), iterations=20, restarts=2)
    assert row["n_states"] > 0 and row["linked_per_state"] > 0
    for name in ("actual", "reach_x1", "reach_x16"):
        assert 0 <= row[f"{name}_mean"] <= 1 and 0 <= row[f"{name}_flips"] <= 1
    assert row["reach_x16_mean"] > row["reach_x1_mean"] > 0
    assert row["unlinked_max"] == 0.0  # the channel is local: a member the agent is not linked to never moves
    assert [param.requires_grad for param in policy.parameters()] == trainable  # left as it was
    again = influence.measure(policy, obs, config.n_self_interested, loudness=(1, 16), iterations=20, restarts=2)
    assert again == row  # seeded starts: the same row


def test_a_team_that_ignores_its_neighbours_cannot_be_moved(influence, states) -> None:
    policy, obs, config = states
    with th.no_grad():
        for layer in policy.gnn.filters:
            layer.weight["cooperative"][1:] = 0.0  # the team's taps on what neighbours send
    row = influence.measure(policy, obs, config.n_self_interested, loudness=(1, 100), iterations=10, restarts=2)
    for name in ("actual", "reach_x1", "reach_x100"):
        assert row[f"{name}_mean"] == 0.0 and row[f"{name}_flips"] == 0.0


def test_bad_input_is_refused(influence, states, capsys) -> None:
    policy, obs, _ = states
    with pytest.raises(ValueError, match="self-interested agent"):
        influence.measure(policy, obs, 0)
    with pytest.raises(ValueError, match="loudness factors must be positive"):
        influence.measure(policy, obs, 1, loudness=(0.0,))
    for argv, message in (
        (["x=run", "--out", "o", "--loudness", "1,a"], "--loudness must be comma-separated"),
        (["x=run", "--out", "o", "--episodes", "0"], "--episodes must be >= 1"),
        (["run", "--out", "o"], "LABEL=RUN_FOLDER"),
    ):
        with pytest.raises(SystemExit):
            influence.parse(argv)
        assert message in capsys.readouterr().err
