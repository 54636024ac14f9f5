"""AdvCommPolicy: shapes, distribution, roles, decentralisation, scaling and bad input."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from comm_toys import SignalEnv
from gymnasium import spaces
from stable_baselines3.common.distributions import MultiCategoricalDistribution

from sb3_advcomm.policies import AdvCommPolicy
from sb3_advcomm.roles import COOPERATIVE, SELF_INTERESTED

SMALL = dict(
    gnn_features=8, cnn_filters=[(4, 2, 2)], critic_cnn_filters=[(4, 2, 2)], actor_hidden=[8], critic_hidden=[8]
)


def make_policy(env: SignalEnv, **kwargs) -> AdvCommPolicy:
    th.manual_seed(0)
    kwargs = {"n_self_interested": env.n_self_interested, **SMALL, **kwargs}
    return AdvCommPolicy(env.observation_space, env.action_space, lambda _: 1e-3, **kwargs)


def sample_obs(env: SignalEnv, batch: int, seed: int = 0) -> dict[str, th.Tensor]:
    env.observation_space.seed(seed)
    samples = [env.observation_space.sample() for _ in range(batch)]
    return {key: th.as_tensor(np.stack([s[key] for s in samples])) for key in samples[0]}


def test_outputs_are_per_agent() -> None:
    env = SignalEnv(n_self_interested=1, n_extra=2)
    policy = make_policy(env)
    obs = sample_obs(env, 7)
    actions, values, log_prob = policy(obs)
    assert actions.shape == values.shape == log_prob.shape == (7, env.n_agents)
    assert actions.dtype == th.long and th.all((actions >= 0) & (actions < 5))
    v, lp, ent = policy.evaluate_actions(obs, actions)
    assert v.shape == lp.shape == ent.shape == (7, env.n_agents)
    assert th.allclose(v, values) and th.allclose(lp, log_prob)
    assert policy.predict_values(obs).shape == (7, env.n_agents)
    dist = policy.get_distribution(obs)
    assert isinstance(dist, MultiCategoricalDistribution) and len(dist.distribution) == env.n_agents
    # SB3's joint log-probability is the sum of the per-agent ones.
    assert th.allclose(dist.log_prob(actions), lp.sum(dim=1), atol=1e-5)
    assert th.allclose(dist.entropy(), ent.sum(dim=1), atol=1e-5)


def test_predict_takes_numpy_joint_observations() -> None:
    env = SignalEnv(n_self_interested=1)
    policy = make_policy(env)
    obs, _ = env.reset(seed=0)
    action, _ = policy.predict(obs, deterministic=True)
    assert action.shape == (env.n_agents,)
    batch = {key: np.stack([value] * 3) for key, value in obs.items()}
    actions, _ = policy.predict(batch, deterministic=True)
    assert actions.shape == (3, env.n_agents) and np.all(actions == action)


def test_every_parameter_belongs_to_exactly_one_role() -> None:
    policy = make_policy(SignalEnv(n_self_interested=1))
    si = [id(p) for p in policy.parameters_of(SELF_INTERESTED)]
    coop = [id(p) for p in policy.parameters_of(COOPERATIVE)]
    assert len(set(si)) == len(si) and len(set(coop)) == len(coop)
    assert set(si).isdisjoint(coop)
    assert set(si) | set(coop) == {id(p) for p in policy.parameters()}
    assert {id(p) for p in policy.optimizer.param_groups[0]["params"]} == set(si) | set(coop)
    team_only = make_policy(SignalEnv(n_self_interested=0))
    assert team_only.parameters_of(SELF_INTERESTED) == []
    assert len(team_only.parameters_of(COOPERATIVE)) == len(list(team_only.parameters()))
    with pytest.raises(ValueError, match="role"):
        policy.parameters_of("adversary")


def test_role_parameters_drive_only_their_agents() -> None:
    env = SignalEnv(n_self_interested=1, n_extra=1)
    policy = make_policy(env)
    obs = sample_obs(env, 5)
    base_logits, base_values = policy.action_logits(obs), policy.predict_values(obs)
    with th.no_grad():
        for param in policy.actors[SELF_INTERESTED].parameters():
            param.add_(0.3)
        for param in policy.critics[SELF_INTERESTED].parameters():
            param.add_(0.3)
    logits, values = policy.action_logits(obs), policy.predict_values(obs)
    assert not th.allclose(logits[:, 0], base_logits[:, 0]) and th.equal(logits[:, 1:], base_logits[:, 1:])
    assert not th.allclose(values[:, 0], base_values[:, 0]) and th.equal(values[:, 1:], base_values[:, 1:])
    # The self-interested encoder changes its messages, so its neighbours' actions move too.
    with th.no_grad():
        for param in policy.encoders[SELF_INTERESTED].parameters():
            param.add_(0.3)
    assert not th.allclose(policy.action_logits(obs)[:, 1:], logits[:, 1:])


def test_copy_role_makes_roles_identical() -> None:
    env = SignalEnv(n_self_interested=1)
    policy = make_policy(env)
    obs = sample_obs(env, 4)
    obs["local"][:, 0] = obs["local"][:, 1]  # agent 0 sees what agent 1 sees
    obs["adjacency"][:] = 0  # and nobody talks: equal inputs, so equal outputs iff equal parameters
    assert not th.allclose(policy.action_logits(obs)[:, 0], policy.action_logits(obs)[:, 1])
    policy.copy_role(COOPERATIVE, SELF_INTERESTED)
    logits = policy.action_logits(obs)
    assert th.allclose(logits[:, 0], logits[:, 1])
    for a, b in zip(policy.parameters_of(COOPERATIVE), policy.parameters_of(SELF_INTERESTED), strict=True):
        assert th.equal(a, b) and a.data_ptr() != b.data_ptr()


@pytest.mark.parametrize(("taps", "layers"), [(1, 1), (2, 1), (3, 1), (2, 2)])
def test_action_distribution_is_decentralisable(taps: int, layers: int) -> None:
    """Agent i's logits move when agent j's view changes iff j is within layers * (taps - 1) hops."""
    env = SignalEnv(n_self_interested=1, n_extra=4)  # 7 agents on a chain
    policy = make_policy(env, gnn_taps=taps, gnn_layers=layers, gnn_features=16)
    n = env.n_agents
    obs = sample_obs(env, 1)
    obs["adjacency"][:] = 0
    for i in range(n - 1):
        obs["adjacency"][0, i, i + 1] = obs["adjacency"][0, i + 1, i] = 1
    base = policy.action_logits(obs)
    reach = layers * (taps - 1)
    for source in range(n):
        moved = {key: value.clone() for key, value in obs.items()}
        moved["local"][0, source] = 1 - moved["local"][0, source]
        changed = (policy.action_logits(moved) - base).abs().amax(dim=-1)[0] > 0
        for agent in range(n):
            if abs(agent - source) > reach:
                assert not changed[agent], (source, agent)
        assert changed[source]


def test_observations_are_scaled_by_their_bounds() -> None:
    env = SignalEnv()
    n = env.n_agents
    wide = spaces.Dict(
        {
            "local": spaces.Box(0, 4, (n, 2, 4, 4), np.uint8),
            "adjacency": env.observation_space["adjacency"],
            "state": spaces.Box(0, 4, (4, 4, 4), np.uint8),
        }
    )
    th.manual_seed(0)
    narrow_policy = AdvCommPolicy(env.observation_space, env.action_space, lambda _: 1e-3, 0, **SMALL)
    th.manual_seed(0)
    wide_policy = AdvCommPolicy(wide, env.action_space, lambda _: 1e-3, 0, **SMALL)
    obs = sample_obs(env, 3)
    scaled = {**obs, "local": obs["local"] * 4, "state": obs["state"] * 4}
    assert obs["local"].dtype == th.uint8
    assert th.allclose(narrow_policy.action_logits(obs), wide_policy.action_logits(scaled), atol=1e-6)
    assert th.allclose(narrow_policy.predict_values(obs), wide_policy.predict_values(scaled), atol=1e-6)


def test_paper_network_on_paper_sized_views() -> None:
    env = SignalEnv(n_self_interested=1, n_extra=3, fov=16)
    th.manual_seed(0)
    policy = AdvCommPolicy(env.observation_space, env.action_space, lambda _: 1e-3, n_self_interested=1)
    assert policy.encoders[COOPERATIVE].features_dim == 32
    assert policy.gnn.filters[0].weight[COOPERATIVE].shape == (2, 32, 128)
    actions, values, _ = policy(sample_obs(env, 2))
    assert actions.shape == values.shape == (2, env.n_agents)


def test_bad_spaces_and_kwargs_raise() -> None:
    env = SignalEnv(n_self_interested=1)
    for key in ("local", "adjacency", "state"):
        partial = spaces.Dict({k: v for k, v in env.observation_space.spaces.items() if k != key})
        with pytest.raises(ValueError, match=key):
            AdvCommPolicy(partial, env.action_space, lambda _: 1e-3)
    with pytest.raises(ValueError, match="MultiDiscrete"):
        AdvCommPolicy(env.observation_space, spaces.MultiDiscrete([5] * 2), lambda _: 1e-3)
    bad_kwargs = [
        {"n_self_interested": 3},
        {"n_self_interested": -1},
        {"gnn_taps": 0},
        {"gnn_aggregation": "median"},
        {"adjacency_normalization": "laplacian"},
        {"cnn_filters": [(8, 4)]},
        {"actor_hidden": [0]},
        {"use_sde": True},
    ]
    for kwargs in bad_kwargs:
        with pytest.raises(ValueError):
            make_policy(env, **kwargs)
    policy = make_policy(env)
    obs = sample_obs(env, 1)
    del obs["adjacency"]
    with pytest.raises(ValueError, match="adjacency"):
        policy(obs)
