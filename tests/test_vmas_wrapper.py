"""VmasVecEnv: VMAS's batched worlds replayed exactly in the joint order, links from positions,
episode ends and auto-reset, seeding, bad input, and MultiAgentPPO on top."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("vmas")

import torch as th
import vmas
from vmas.scenarios.dispersion import Scenario as Dispersion

from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.wrappers.vmas import VmasVecEnv

#: Dispersion with one big food item at a random place: worlds whose agents reach it end early, one
#: at a time, so the per-world reset_at path runs next to the max_steps truncations.
EARLY_END = dict(n_agents=3, n_food=1, food_radius=0.3)


def _vmas_reference(scenario, num_envs, seed, max_steps, joint_actions, order, **kwargs):
    """VMAS stepped directly, reset as a user of VMAS would: per finished world, or all at once.

    Yields per step the joint-ordered observations (B, N, D), rewards (B, N), dones (B,) and the
    observations before the reset (B, N, D)."""
    env = vmas.make_env(scenario, num_envs=num_envs, continuous_actions=False, seed=seed, max_steps=max_steps, **kwargs)
    obs = env.reset(seed=seed)
    yield np.stack([obs[i].numpy() for i in order], axis=1), None, None, None
    inverse = np.argsort(order)  # VMAS agent i acts with joint column inverse[i]
    for actions in joint_actions:
        obs, rewards, dones, _ = env.step([th.as_tensor(actions[:, inverse[i]]) for i in range(len(order))])
        before = np.stack([obs[i].numpy() for i in order], axis=1)
        after = before.copy()
        done = dones.numpy()
        if done.all():
            fresh = env.reset()
            after[:] = np.stack([fresh[i].numpy() for i in order], axis=1)
        else:
            for w in np.flatnonzero(done):
                fresh = env.reset_at(int(w))
                after[w] = np.stack([fresh[i][w].numpy() for i in order], axis=0)
        yield after, np.stack([rewards[i].numpy() for i in order], axis=1), done, before


@pytest.mark.parametrize(
    ("kwargs", "self_interested"),
    [(dict(n_agents=3), ()), (EARLY_END, ("agent_2",)), (EARLY_END, ("agent_1", "agent_0"))],
    ids=["synchronised-ends", "early-ends", "two-self-interested"],
)
def test_replays_vmas_stepped_directly(kwargs, self_interested):
    """Same seed, same actions: the adapter's observations, rewards, dones and terminal observations
    are VMAS's, in joint order, across episode ends and auto-resets."""
    n, max_steps, num_envs = kwargs["n_agents"], 4, 6
    names = [f"agent_{i}" for i in range(n)]
    order = [names.index(a) for a in self_interested] + [i for i in range(n) if names[i] not in self_interested]
    actions = np.random.default_rng(0).integers(0, 9, (20, num_envs, n))
    env = VmasVecEnv("dispersion", num_envs, seed=3, max_steps=max_steps, self_interested=self_interested, **kwargs)
    assert env.agent_ids == tuple(names[i] for i in order)
    got = [(env.reset(), None, None, None)]
    for step_actions in actions:
        got.append(env.step(step_actions))
    expected = list(_vmas_reference("dispersion", num_envs, 3, max_steps, actions, order, **kwargs))
    partial = full = 0
    rewarded = 0.0
    for (obs, reward, done, infos), (e_obs, e_rewards, e_done, e_before) in zip(got, expected, strict=True):
        np.testing.assert_array_equal(obs["local"], e_obs)
        np.testing.assert_array_equal(obs["state"], e_obs.reshape(num_envs, -1))
        if infos is None:
            continue
        np.testing.assert_array_equal(done, e_done)
        np.testing.assert_array_equal(np.stack([info["agent_rewards"] for info in infos]), e_rewards)
        np.testing.assert_allclose(reward, e_rewards.sum(axis=1), rtol=1e-6)
        for w in np.flatnonzero(done):
            np.testing.assert_array_equal(infos[w]["terminal_observation"]["local"], e_before[w])
        partial += bool(0 < done.sum() < num_envs)
        full += bool(done.all())
        rewarded += float(np.abs(e_rewards).sum())
    if "n_food" in kwargs:
        assert partial > 0 and rewarded > 0  # both reset paths and non-zero rewards were compared
    else:
        assert full == 20 // max_steps


def test_self_interested_agent_comes_first_and_acts_with_column_zero():
    env = VmasVecEnv("discovery", 4, seed=1, self_interested="agent_2", n_agents=3, n_targets=2)
    assert env.agent_ids == ("agent_2", "agent_0", "agent_1")
    assert env.n_self_interested == 1 and env.config.n_self_interested == 1
    assert env.get_attr("n_self_interested") == [1] * 4 and env.get_attr("config")[0] is env.config
    obs = env.reset()
    vmas_agents = env.env.agents
    np.testing.assert_array_equal(obs["local"][:, 0], env.env.scenario.observation(vmas_agents[2]).numpy())
    before = [agent.state.pos.clone() for agent in vmas_agents]
    actions = np.zeros((4, 3), dtype=np.int64)
    actions[:, 0] = 1  # only joint agent 0 moves (discrete action 0 is "stay")
    obs, *_ = env.step(actions)
    moved = [not th.allclose(agent.state.pos, start) for agent, start in zip(vmas_agents, before, strict=True)]
    assert moved == [False, False, True]
    np.testing.assert_array_equal(obs["local"][:, 0], env.env.scenario.observation(vmas_agents[2]).numpy())


def _distance_links(env: VmasVecEnv, radius: float) -> np.ndarray:
    positions = np.stack([agent.state.pos.numpy() for agent in env._agents], axis=1).astype(np.float64)
    distance = np.sqrt(((positions[:, :, None] - positions[:, None]) ** 2).sum(-1))
    links = (distance <= radius).astype(np.float32)
    links[:, np.arange(env.n_agents), np.arange(env.n_agents)] = 0
    return links


def test_links_follow_positions_and_radius():
    env = VmasVecEnv("discovery", 8, seed=0, comm_range=0.8, n_agents=4, n_targets=2, self_interested="agent_3")
    obs = env.reset()
    rng = np.random.default_rng(0)
    seen = set()
    for _ in range(6):
        expected = _distance_links(env, 0.8)
        np.testing.assert_array_equal(obs["adjacency"], expected)
        seen |= set(expected[:, ~np.eye(4, dtype=bool)].ravel().tolist())
        obs, *_ = env.step(rng.integers(0, 9, (8, 4)))
    assert seen == {0.0, 1.0}  # some pairs in range, some not


def test_full_graph_without_comm_range():
    obs = VmasVecEnv("dispersion", 3, seed=0, n_agents=4).reset()
    np.testing.assert_array_equal(obs["adjacency"], np.broadcast_to(1 - np.eye(4, dtype=np.float32), (3, 4, 4)))


def test_disabled_keywords_cut_rows_and_columns():
    kwargs = dict(seed=2, comm_range=0.9, n_agents=5, n_targets=2)
    plain = VmasVecEnv("discovery", 6, **kwargs)
    links = plain.reset()["adjacency"]
    cut = VmasVecEnv("discovery", 6, disabled_comms=[1], disabled_sending=[0], disabled_receiving=[3], **kwargs)
    assert (cut.config.disabled_comms, cut.config.disabled_sending, cut.config.disabled_receiving) == ((1,), (0,), (3,))
    got = cut.reset()["adjacency"]
    expected = links.copy()
    expected[:, :, [0, 1]] = 0  # nobody hears 0 (sending off) nor 1 (comms off)
    expected[:, [1, 3], :] = 0  # 1 and 3 hear nobody
    np.testing.assert_array_equal(got, expected)
    assert links[:, 2, [0, 1]].any() and links[:, [1, 3]].any()  # the cuts removed real links


@pytest.mark.parametrize("as_tensor", [False, True])
def test_episode_end_at_max_steps(as_tensor):
    """Observations are tensors with as_tensor; the infos, terminal observations included, stay numpy."""
    env = VmasVecEnv("dispersion", 4, seed=0, max_steps=3, as_tensor=as_tensor, n_agents=3, n_food=2, food_radius=0.3)
    env.reset()
    rng = np.random.default_rng(1)
    total = np.zeros((4, 3), dtype=np.float64)
    total_before = np.zeros(4)
    for step in range(1, 4):
        obs, rewards, dones, infos = env.step(rng.integers(0, 9, (4, 3)))
        total += np.stack([info["agent_rewards"] for info in infos])
        np.testing.assert_allclose(rewards, total.sum(axis=1) - total_before, rtol=1e-6)
        total_before = total.sum(axis=1)
        assert all(info["active_agents"].all() and info["active_agents"].shape == (3,) for info in infos)
        if step < 3:
            assert not dones.any()
    assert dones.all() and total.any()
    for w, info in enumerate(infos):
        assert info["TimeLimit.truncated"] is True and info["episode_length"] == 3
        np.testing.assert_allclose(info["episode_agent_returns"], total[w], rtol=1e-6)
        terminal = info["terminal_observation"]
        assert terminal.keys() == {"local", "adjacency", "state"}
        assert all(isinstance(value, np.ndarray) for value in terminal.values())
        np.testing.assert_array_equal(terminal["state"], terminal["local"].reshape(-1))
        assert np.abs(terminal["local"][:, :4]).sum() > 0  # the agents had moved ...
    assert isinstance(obs["local"], th.Tensor if as_tensor else np.ndarray)
    np.testing.assert_array_equal(np.asarray(obs["local"])[:, :, :4], 0)  # ... and the reset put them at rest at 0
    _, _, dones, infos = env.step(np.zeros((4, 3), dtype=np.int64))
    assert not dones.any() and "terminal_observation" not in infos[0]


def test_episode_ended_by_the_scenario_is_not_a_time_limit():
    env = VmasVecEnv("dispersion", 12, seed=3, max_steps=500, **EARLY_END)
    env.reset()
    rng = np.random.default_rng(0)
    for _ in range(200):  # until some world's agents find the food
        _, _, dones, infos = env.step(rng.integers(0, 9, (12, 3)))
        if dones.any():
            break
    assert 0 < dones.sum() < 12
    for w in np.flatnonzero(dones):
        assert infos[w]["TimeLimit.truncated"] is False
        assert infos[w]["episode_agent_returns"].sum() == pytest.approx(1)  # one food, shared by who ate it


def test_without_early_termination_every_episode_lasts_max_steps():
    """The scenario's done is ignored: the food is eaten, yet every world runs to max_steps."""
    kwargs = dict(EARLY_END, food_radius=0.6)  # the food often spawns under the agents
    env = VmasVecEnv("dispersion", 12, seed=3, max_steps=30, early_termination=False, **kwargs)
    assert env.config.early_termination is False
    assert VmasVecEnv("dispersion", 2, **EARLY_END).config.early_termination is True
    env.reset()
    rng = np.random.default_rng(0)
    scenario_done = np.zeros(12, dtype=bool)
    for step in range(1, 31):
        _, _, dones, infos = env.step(rng.integers(0, 9, (12, 3)))
        if step < 30:
            scenario_done |= env.env.scenario.done().numpy()
        assert dones.all() == (step == 30) and dones.any() == (step == 30)
    assert 0 < scenario_done.sum() < 12  # some worlds' food was eaten, which would have ended them early
    assert all(info["TimeLimit.truncated"] and info["episode_length"] == 30 for info in infos)
    with pytest.raises(ValueError, match="max_steps"):
        VmasVecEnv("dispersion", 2, max_steps=None, early_termination=False, n_agents=2)


def test_same_seed_same_worlds():
    first = VmasVecEnv("discovery", 4, seed=5, n_agents=3, n_targets=2)
    second = VmasVecEnv("discovery", 4, seed=5, n_agents=3, n_targets=2)
    other = VmasVecEnv("discovery", 4, seed=6, n_agents=3, n_targets=2)
    a, b, c = first.reset(), second.reset(), other.reset()
    np.testing.assert_array_equal(a["local"], b["local"])
    assert not np.array_equal(a["local"], c["local"])
    assert len(set(first.seed(6))) == 1
    np.testing.assert_array_equal(first.reset()["local"], c["local"])  # VecEnv.seed applies at the next reset
    assert not np.array_equal(first.reset()["local"], c["local"])  # and only to that one


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match=r"\['agent_9'\].*agent_0"):
        VmasVecEnv("dispersion", 2, self_interested=["agent_9"], n_agents=2)
    for bad in (-1.0, 0, float("nan"), True, "far"):
        with pytest.raises(ValueError, match="comm_range"):
            VmasVecEnv("dispersion", 2, comm_range=bad, n_agents=2)
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match="num_envs"):
            VmasVecEnv("dispersion", bad, n_agents=2)
    with pytest.raises(ValueError, match="max_steps"):
        VmasVecEnv("dispersion", 2, max_steps=0, n_agents=2)
    with pytest.raises(ValueError, match="shared_reward"):  # discovery spells it shared_reward, dispersion share_reward
        VmasVecEnv("dispersion", 2, shared_reward=True, n_agents=2)
    with pytest.raises(ValueError, match="disabled_comms"):
        VmasVecEnv("dispersion", 2, disabled_comms=[2], n_agents=2)
    env = VmasVecEnv("dispersion", 2, n_agents=2)
    env.reset()
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros((2, 3), dtype=np.int64))
    with pytest.raises(AttributeError):
        env.set_attr("max_steps", 3)
    with pytest.raises(AttributeError, match="render"):
        env.env_method("layout")
    assert env.env_is_wrapped(object) == [False, False]


class UnevenDispersion(Dispersion):
    """Dispersion where agent_0 observes one more number than the others."""

    def observation(self, agent):
        obs = super().observation(agent)
        return th.cat([obs, obs[:, :1]], dim=-1) if agent.name == "agent_0" else obs


def test_differing_observation_sizes_are_refused():
    with pytest.raises(ValueError, match="same observation size"):
        VmasVecEnv(UnevenDispersion(), 2, n_agents=2)


@pytest.mark.filterwarnings("ignore:__array__ implementation doesn't accept a copy keyword")  # SB3's np.array(tensor)
def test_multi_agent_ppo_learns_and_predicts_on_vmas(one_thread):
    env = VmasVecEnv("dispersion", 4, seed=0, max_steps=10, self_interested="agent_1", n_agents=3)
    model = MultiAgentPPO(
        "AdvCommPolicy",
        env,
        n_steps=8,
        batch_size=16,
        n_epochs=1,
        seed=0,
        device="cpu",
        policy_kwargs=dict(gnn_features=16),
    )
    assert model.policy.n_self_interested == 1
    model.learn(64)
    assert model.num_timesteps == 64
    tensor_env = VmasVecEnv(
        "dispersion", 4, seed=0, max_steps=10, as_tensor=True, n_agents=3, self_interested="agent_1"
    )
    obs = tensor_env.reset()
    assert all(isinstance(value, th.Tensor) for value in obs.values())
    actions, _ = model.predict(obs, deterministic=True)
    assert actions.shape == (4, 3)
    obs, rewards, dones, _ = tensor_env.step(actions)
    assert isinstance(obs["local"], th.Tensor) and isinstance(rewards, np.ndarray) and isinstance(dones, np.ndarray)
    tensor_model = MultiAgentPPO(
        "AdvCommPolicy",
        tensor_env,
        n_steps=8,
        batch_size=16,
        n_epochs=1,
        seed=0,
        device="cpu",
        policy_kwargs=dict(gnn_features=16),
    )
    tensor_model.learn(64)  # the rollout buffer copies the (CPU) tensors into its arrays
    assert tensor_model.num_timesteps == 64


def test_render_one_world():
    pytest.importorskip("pyglet")
    env = VmasVecEnv("dispersion", 2, n_agents=2)
    env.reset()
    (image,) = env.env_method("render", indices=[1])
    assert image.ndim == 3 and image.shape[-1] == 3 and image.dtype == np.uint8


@pytest.mark.filterwarnings("ignore:__array__ implementation doesn't accept a copy keyword")
def test_tensor_observations_stay_tensors_and_learn_exactly_as_numpy_ones(one_thread):
    """With ``as_tensor`` the rollout buffer keeps the observations as tensors (on a GPU they would stay
    on the device), and the update is bit-identical to the numpy path's."""

    def train(as_tensor: bool) -> MultiAgentPPO:
        env = VmasVecEnv("dispersion", 4, seed=0, max_steps=10, as_tensor=as_tensor, n_agents=3, comm_range=0.5)
        model = MultiAgentPPO(
            "AdvCommPolicy", env, n_steps=8, batch_size=16, n_epochs=2, seed=0, device="cpu",
            policy_kwargs=dict(gnn_features=16),
        )  # fmt: skip
        model.device_rollouts = False  # the host loop's tensor observations (the device loop: test_device_rollouts.py)
        model.learn(64)
        return model

    on_device, on_host = train(True), train(False)
    stored = on_device.rollout_buffer.observations
    assert all(isinstance(value, th.Tensor) for value in stored.values())
    assert all(isinstance(value, np.ndarray) for value in on_host.rollout_buffer.observations.values())
    for (name, a), (_, b) in zip(
        on_device.policy.state_dict().items(), on_host.policy.state_dict().items(), strict=True
    ):
        assert th.equal(a, b), name
