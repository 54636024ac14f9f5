"""The PettingZoo face passes the official API test and agrees with the joint env."""

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from sb3_advcomm.envs import ENV_IDS, parallel_env


@pytest.mark.parametrize("env_id", ENV_IDS.values())
def test_parallel_api_test(env_id):
    parallel_api_test(parallel_env(env_id, max_steps=30), num_cycles=40)


def test_observations_lie_in_their_spaces_and_match_the_joint_env():
    env = parallel_env("AdvComm/Coverage-v0")
    observations, _ = env.reset(seed=3)
    joint, _ = env._env.reset(seed=3)
    assert env.agents == ["self_interested_0"] + [f"cooperative_{j}" for j in range(5)]
    for index, name in enumerate(env.agents):
        assert env.observation_space(name).contains(observations[name])
        assert np.array_equal(observations[name]["local"], joint["local"][index])
        assert np.array_equal(observations[name]["adjacency"], joint["adjacency"][index])
    assert env.state().shape == (4, 24, 24)


def test_rewards_are_per_agent_and_agents_empty_at_the_end():
    env = parallel_env("AdvComm/Coverage-v0", max_steps=3, early_termination=False)
    env.reset(seed=0)
    total = {name: 0.0 for name in env.agents}
    for _ in range(3):
        actions = {name: env.action_space(name).sample() for name in env.agents}
        _, rewards, _terminations, truncations, _ = env.step(actions)
        for name, reward in rewards.items():
            total[name] += reward
    assert all(truncations.values()) and env.agents == []
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})


def test_inactive_agents_are_not_agents_and_max_cycles_truncates():
    env = parallel_env("AdvComm/SplitCoverage-v0", inactive_agents=[0], max_cycles=2)
    env.reset(seed=0)
    assert "self_interested_0" not in env.agents and len(env.agents) == 5
    env.step({name: 0 for name in env.agents})
    _, _, _, truncations, _ = env.step({name: 0 for name in env.agents})
    assert all(truncations.values()) and env.agents == []


def test_unknown_agent_names_are_refused():
    env = parallel_env("AdvComm/PathPlanning-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="unknown agents"):
        env.step({"agent_99": 1})
