"""MultiAgentPPO on a PettingZoo env through JointAgentEnv: learning to communicate, locality of the
graph filter over the wrapper's links, and save/load.

``SignalGame`` is a plain ParallelEnv: a speaker sees a random target (one of ``k``) and its own
moves do nothing; each listener sees only its role marker and is paid, with the whole team, for
playing ``1 + target``. Episodes last one step. A listener's own view never changes, so without
links no policy beats chance; with links the learned messages carry the target.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch as th
from gymnasium import spaces
from pettingzoo import ParallelEnv
from stable_baselines3.common.utils import obs_as_tensor
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_advcomm.policies import AdvCommPolicy
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.wrappers import JointAgentEnv


class SignalGame(ParallelEnv):
    """Speaker and listeners (see the module docstring); observation ``[speaker?, listener?, one-hot target]``.

    :param k: the number of targets; actions are ``0..k`` and ``1 + target`` is right
    :param n_listeners: listeners ``listener_0..``; each team member is paid the listeners' mean accuracy
    """

    metadata = {"name": "signal_game_v0", "render_modes": []}

    def __init__(self, k: int = 2, n_listeners: int = 1) -> None:
        self.k = k
        self.possible_agents = ["speaker"] + [f"listener_{i}" for i in range(n_listeners)]
        self.agents: list[str] = []
        self.target = 0
        self.rng = np.random.default_rng()

    def observation_space(self, agent: str) -> spaces.Box:
        return spaces.Box(0.0, 1.0, (2 + self.k,), dtype=np.float32)

    def action_space(self, agent: str) -> spaces.Discrete:
        return spaces.Discrete(self.k + 1)

    def _observations(self) -> dict[str, np.ndarray]:
        out = {}
        for agent in self.possible_agents:
            obs = np.zeros(2 + self.k, dtype=np.float32)
            if agent == "speaker":
                obs[0] = 1.0
                obs[2 + self.target] = 1.0
            else:
                obs[1] = 1.0
            out[agent] = obs
        return out

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        self.target = int(self.rng.integers(self.k))
        return self._observations(), {agent: {} for agent in self.agents}

    def step(self, actions: dict[str, int]):
        listeners = self.possible_agents[1:]
        accuracy = float(np.mean([actions[agent] == 1 + self.target for agent in listeners]))
        observations = self._observations()
        rewards = {agent: accuracy for agent in self.agents}
        terminations = {agent: True for agent in self.agents}
        truncations = {agent: False for agent in self.agents}
        infos = {agent: {} for agent in self.agents}
        self.agents = []
        return observations, rewards, terminations, truncations, infos


def signal_env(n_envs: int, seed: int, **kwargs) -> DummyVecEnv:
    """``n_envs`` wrapped SignalGames seeded ``seed, seed + 1, ...``; ``kwargs`` go to ``JointAgentEnv``
    but ``k`` and ``n_listeners``, which go to the game."""
    game = {key: kwargs.pop(key) for key in ("k", "n_listeners") if key in kwargs}
    env = DummyVecEnv([lambda: JointAgentEnv(SignalGame(**game), **kwargs)] * n_envs)
    env.seed(seed)
    return env


SMALL = dict(gnn_features=16, vector_hidden=[16], state_hidden=[16], actor_hidden=[16], critic_hidden=[16], gnn_taps=2)
#: One-step episodes: gamma 0. With seed 1 the game is solved within 1000 steps (seeds 0..3 within
#: 2000); the budget leaves a margin.
PPO = dict(n_steps=16, batch_size=64, n_epochs=4, learning_rate=3e-3, gamma=0.0, ent_coef=0.01)
SEED, BUDGET = 1, 2000


def listener_accuracy(model: MultiAgentPPO, n_batches: int = 25, seed: int = 123, **kwargs) -> float:
    """The listener's accuracy (its reward) over ``16 * n_batches`` fresh games, greedy actions."""
    env = signal_env(16, seed, **kwargs)
    obs = env.reset()
    correct = []
    for _ in range(n_batches):
        actions, _ = model.predict(obs, deterministic=True)
        obs, _, _, infos = env.step(actions)
        correct += [info["agent_rewards"][1] for info in infos]
    return float(np.mean(correct))


@pytest.fixture(scope="module")
def trained() -> MultiAgentPPO:
    """A model trained on the wrapped game with full links (one torch thread: tiny networks)."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    try:
        model = MultiAgentPPO("AdvCommPolicy", signal_env(16, SEED), seed=SEED, policy_kwargs=SMALL, **PPO)
        assert model.policy.n_self_interested == 0 and model.phase == "cooperative"
        model.learn(BUDGET)
    finally:
        th.set_num_threads(threads)
    return model


def test_the_listener_learns_through_the_links_and_is_at_chance_without(trained, one_thread) -> None:
    assert listener_accuracy(trained) > 0.9
    # Comms cut: the listener's input is constant, so it plays one move whatever the target.
    without = listener_accuracy(trained, disabled_comms=[0, 1])
    assert without < 0.65, without


@pytest.mark.slow
def test_without_links_training_cannot_beat_chance(one_thread) -> None:
    model = MultiAgentPPO(
        "AdvCommPolicy", signal_env(16, SEED, disabled_comms=[0, 1]), seed=SEED, policy_kwargs=SMALL, **PPO
    )
    model.learn(BUDGET)
    assert listener_accuracy(model, disabled_comms=[0, 1]) < 0.65


# ---------------------------------------------------------------------------------------- locality


def path_links(env) -> np.ndarray:
    """The path 0-1-2-3 in joint order (speaker, listener_0, listener_1, listener_2)."""
    links = np.zeros((4, 4), dtype=np.float32)
    for i in range(3):
        links[i, i + 1] = links[i + 1, i] = 1.0
    return links


@pytest.mark.parametrize(("taps", "layers"), [(2, 1), (3, 1), (2, 2)])
def test_logits_depend_only_on_agents_within_reach_of_the_links(taps: int, layers: int) -> None:
    """Agent j's observation changes agent i's logits iff j is within ``layers * (taps - 1)`` hops of
    i on the wrapper's path graph; outside that, the logits are bit-identical."""
    env = JointAgentEnv(SignalGame(n_listeners=3), links=path_links)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs["adjacency"], path_links(None))
    th.manual_seed(0)
    kwargs = {**SMALL, "gnn_taps": taps, "gnn_layers": layers}
    policy = AdvCommPolicy(env.observation_space, env.action_space, lambda _: 1e-3, n_self_interested=0, **kwargs)
    rng = np.random.default_rng(0)
    obs = {key: value[None] for key, value in obs.items()}
    obs["local"] = rng.random(obs["local"].shape).astype(np.float32)
    reach = layers * (taps - 1)
    with th.no_grad():
        base = policy.action_logits(obs_as_tensor(obs, policy.device))
        for source in range(4):
            moved = {key: value.copy() for key, value in obs.items()}
            moved["local"][0, source] = rng.random(moved["local"].shape[-1]).astype(np.float32)
            logits = policy.action_logits(obs_as_tensor(moved, policy.device))
            for agent in range(4):
                same = th.equal(logits[0, agent], base[0, agent])
                if abs(agent - source) <= reach:
                    assert not same, (source, agent, reach)
                else:
                    assert same, (source, agent, reach)


# ---------------------------------------------------------------------------------------- save / load


def test_save_load_round_trip_acts_the_same(trained, tmp_path, one_thread) -> None:
    path = tmp_path / "signal.zip"
    trained.save(path)
    env = signal_env(16, 7)
    loaded = MultiAgentPPO.load(path, env=env)
    assert loaded.policy.n_agents == 2 and loaded.policy.n_self_interested == 0
    obs = env.reset()
    for _ in range(3):
        before, _ = trained.predict(obs, deterministic=True)
        after, _ = loaded.predict(obs, deterministic=True)
        np.testing.assert_array_equal(before, after)
        obs, *_ = env.step(after)
    buffer = io.BytesIO()
    trained.save(buffer)
    buffer.seek(0)
    assert listener_accuracy(MultiAgentPPO.load(buffer), n_batches=4) == listener_accuracy(trained, n_batches=4)


def test_loading_onto_another_agent_count_is_a_clear_value_error(trained) -> None:
    buffer = io.BytesIO()
    trained.save(buffer)
    buffer.seek(0)
    with pytest.raises(ValueError, match="agent count differs: the checkpoint has 2 agents, the env has 3"):
        MultiAgentPPO.load(buffer, env=signal_env(2, 0, n_listeners=2))
