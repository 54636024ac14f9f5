"""AdvCommPolicy: shapes, distribution, roles, decentralisation, scaling, the paper's network and bad input."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest
import torch as th
from comm_toys import SignalEnv
from gymnasium import spaces
from stable_baselines3.common.distributions import MultiCategoricalDistribution
from torch import nn

import sb3_advcomm
from sb3_advcomm.policies import AdvCommPolicy
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.roles import COOPERATIVE, ROLES, SELF_INTERESTED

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
    policy = make_policy(env, recipe={"self_interested_sender_map": False})  # parameters both roles have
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


# ------------------------------------------------------------------ the paper's network (SPEC.md section 3)
@pytest.fixture(scope="module")
def coverage_policy() -> Iterator[AdvCommPolicy]:
    """The policy ``MultiAgentPPO`` builds for the paper's Coverage task (1 + 5 agents, fov 16, 24x24)."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    try:
        env = sb3_advcomm.make_vec_env("AdvComm/Coverage-v0", 1)
        yield MultiAgentPPO("AdvCommPolicy", env, n_steps=4, batch_size=4, seed=0, device="cpu").policy
    finally:
        th.set_num_threads(threads)


def coverage_obs(batch: int = 4) -> dict[str, th.Tensor]:
    """Joint observations of ``batch`` Coverage worlds after a few random steps."""
    env = sb3_advcomm.make_vec_env("AdvComm/Coverage-v0", batch, seed=0, monitor=False)
    env.reset()
    rng = np.random.default_rng(0)
    for _ in range(3):
        obs, *_ = env.step(rng.integers(0, 5, (batch, env.n_agents)))
    return {key: th.as_tensor(value) for key, value in obs.items()}


def conv_trace(encoder: nn.Module, input_shape: tuple[int, ...]) -> tuple[list[tuple], int]:
    """``(in, out, kernel, stride, output (H, W))`` of each convolution on a zero input, and the features."""
    x = th.zeros(1, *input_shape)
    trace = []
    for layer in encoder.net:
        x = layer(x)
        if isinstance(layer, nn.Conv2d):
            trace.append((layer.in_channels, layer.out_channels, layer.kernel_size, layer.stride, tuple(x.shape[-2:])))
    return trace, x.shape[-1]


def linear_sizes(net: nn.Sequential) -> list[tuple[int, int]]:
    """``(in, out)`` of each ``Linear`` of an MLP that alternates ``Linear`` and ``ReLU``."""
    assert [type(m) for m in net] == [nn.Linear, nn.ReLU] * (len(net) // 2) + [nn.Linear]
    return [(m.in_features, m.out_features) for m in net if isinstance(m, nn.Linear)]


#: Actor encoder on a 2 x 16 x 16 view: 8 (4x4, s2, same) -> 16 (4x4, s2, same) -> 32 (3x3, s2, valid).
PAPER_ENCODER = [(2, 8, (4, 4), (2, 2), (8, 8)), (8, 16, (4, 4), (2, 2), (4, 4)), (16, 32, (3, 3), (2, 2), (1, 1))]


def test_paper_layer_sizes(coverage_policy: AdvCommPolicy) -> None:
    policy = coverage_policy
    assert policy.roles == list(ROLES)
    for role in ROLES:
        assert conv_trace(policy.encoders[role], (2, 16, 16)) == (PAPER_ENCODER, 32)
        (layer,) = policy.gnn.filters  # one layer, K = 2 taps, F = 128
        assert layer.weight[role].shape == (2, 32, 128) and layer.bias[role].shape == (128,)
        assert linear_sizes(policy.actors[role]) == [(128, 64), (64, 32), (32, 5)]
        critic = policy.critics[role]
        state_convs, state_features = conv_trace(critic.state_encoder, (4, 24, 24))
        assert [conv[:4] for conv in state_convs] == [
            (4, 8, (4, 4), (2, 2)),
            (8, 16, (4, 4), (2, 2)),
            (16, 32, (4, 4), (2, 2)),
        ]
        assert state_features == 32 * 2 * 2  # 24 -> 12 -> 6 -> 2
        assert conv_trace(critic.local_encoder, (2, 16, 16)) == (PAPER_ENCODER, 32)  # the own-view CNN
        assert linear_sizes(critic.head) == [(state_features + 32, 64), (64, 32), (32, 1)]
    actions, values, _ = policy(coverage_obs(2))
    assert actions.shape == values.shape == (2, 6)


def xavier_uniform_failures(layer: nn.Linear) -> list[str]:
    """What keeps ``layer`` from looking Xavier-uniform with zero bias (empty: it does)."""
    fan_out, fan_in = layer.weight.shape
    bound, variance = math.sqrt(6 / (fan_in + fan_out)), 2 / (fan_in + fan_out)
    weight, failures = layer.weight.detach(), []
    if layer.bias is None or th.count_nonzero(layer.bias):
        failures.append("bias is not zero")
    if weight.abs().max() > bound:
        failures.append(f"|w| {weight.abs().max():.3f} > bound {bound:.3f}")
    # 160 weights: the sample variance of a uniform init is within ~7% (1 sd) of its expectation
    if not 0.7 * variance < weight.var() < 1.3 * variance:
        failures.append(f"variance {weight.var():.4f} is not ~{variance:.4f}")
    return failures


def normc_failures(layer: nn.Linear) -> list[str]:
    """What keeps ``layer`` from looking "normc" (unit L2 norm per output row, zero bias)."""
    failures = []
    if layer.bias is None or th.count_nonzero(layer.bias):
        failures.append("bias is not zero")
    norms = layer.weight.detach().norm(dim=1)
    if not th.allclose(norms, th.ones_like(norms), atol=1e-5):
        failures.append(f"row norms {norms.tolist()}")
    return failures


def test_paper_initialisations(coverage_policy: AdvCommPolicy) -> None:
    policy = coverage_policy
    th.manual_seed(0)
    default_logits, default_value = nn.Linear(32, 5), nn.Linear(32, 1)  # PyTorch's default init
    assert len(xavier_uniform_failures(default_logits)) == 2  # nonzero bias and too small a variance
    assert len(normc_failures(default_value)) == 2  # nonzero bias and row norm ~0.58
    (layer,) = policy.gnn.filters
    bound = 1 / math.sqrt(32 * 2)  # 1 / sqrt(F_in * K)
    for role in ROLES:
        assert xavier_uniform_failures(policy.actors[role][-1]) == [], role
        assert normc_failures(policy.critics[role].head[-1]) == [], role
        for param in (layer.weight[role], layer.bias[role]):
            values = param.detach().flatten()
            assert values.abs().max() <= bound
            # uniform on [-bound, bound]: variance bound^2 / 3 (within ~8% for the 128 biases)
            assert 0.7 * bound**2 / 3 < values.var() < 1.3 * bound**2 / 3, (role, values.var())
        assert layer.weight[role].detach().abs().max() > 0.99 * bound  # 8192 taps reach the bound


def test_actor_ignores_the_global_state_and_the_critic_uses_it(coverage_policy: AdvCommPolicy) -> None:
    """Decentralised execution: actions depend on the agents' own views and messages only."""
    policy = coverage_policy
    obs = coverage_obs()
    state_space = policy.observation_space["state"]
    state_space.seed(0)

    def outputs(o: dict[str, th.Tensor]) -> tuple[th.Tensor, ...]:
        with th.no_grad():
            th.manual_seed(1)
            sampled = policy(o)[0]
            deterministic, values, log_prob = policy(o, deterministic=True)
            _, log_prob_sampled, entropy = policy.evaluate_actions(o, sampled)
            return policy.action_logits(o), sampled, deterministic, log_prob, log_prob_sampled, entropy, values

    *actor, values = outputs(obs)
    for _ in range(3):
        other = {**obs, "state": th.as_tensor(np.stack([state_space.sample() for _ in obs["state"]]))}
        *other_actor, other_values = outputs(other)
        for got, want in zip(other_actor, actor, strict=True):
            assert th.equal(got, want)
        assert (other_values - values).abs().min() > 0  # every agent's value moves
    predicted, _ = policy.predict({k: v.numpy() for k, v in obs.items()}, deterministic=True)
    np.testing.assert_array_equal(predicted, actor[2].numpy())
