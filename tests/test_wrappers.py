"""JointAgentEnv and the registry against a scripted PettingZoo env whose every answer is known.

``LineWorld``: agents ``a0..a{N-1}`` on a plane (default: on a line at x = 0, 1, 2, 3) move by their
action (1: x-1, 2: x+1, 3: y-1, 4: y+1, else stay); agent ``k`` (its ``possible_agents`` index) is
paid ``10 * (k + 1) + action`` and observes ``[x, y, k, t, noise]`` (``noise`` from the env's seeded
generator). Agents can leave (terminate) at a given step, and the env can truncate at a step.
"""

from __future__ import annotations

import multiprocessing
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from pettingzoo import ParallelEnv
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

import sb3_advcomm
from sb3_advcomm.evaluation import condition_kwargs, evaluate_conditions, protocol_conditions
from sb3_advcomm.wrappers import JOINT_ENVS, JointAgentEnv, register_pettingzoo_env

MOVES = {1: (-1.0, 0.0), 2: (1.0, 0.0), 3: (0.0, -1.0), 4: (0.0, 1.0)}
OBS_DIM = 5


class LineWorld(ParallelEnv):
    """A scripted ParallelEnv (see the module docstring).

    :param n_agents: agents ``a0..a{n-1}``
    :param start: ``(n, 2)`` start positions (default: x = 0, 1, 2, ..., y = 0)
    :param leave_at: ``{agent: step}``: the agent terminates at that step (1 = the first step)
    :param truncate_at: every agent is truncated at that step
    :param max_cycles: sets the attribute ``max_cycles`` and truncates there, as MPE does
    :param n_actions: ``Discrete(n_actions)`` per agent
    :param box_actions: a continuous ``Box`` action space instead (refused by the wrapper)
    :param obs_dims: ``{agent: dim}`` overrides of the observation length (refused by the wrapper)
    :param drop_reward: an agent whose reward ``step`` leaves out (refused by the wrapper)
    """

    metadata = {"name": "line_world_v0", "render_modes": []}

    def __init__(
        self,
        n_agents: int = 4,
        start: Any = None,
        leave_at: dict[str, int] | None = None,
        truncate_at: int | None = None,
        max_cycles: int | None = None,
        n_actions: int = 5,
        box_actions: bool = False,
        obs_dims: dict[str, int] | None = None,
        drop_reward: str | None = None,
    ) -> None:
        self.possible_agents = [f"a{k}" for k in range(n_agents)]
        self.agents: list[str] = []
        if start is None:
            start = [(float(k), 0.0) for k in range(n_agents)]
        self.start = np.asarray(start, dtype=np.float64)
        self.leave_at = dict(leave_at or {})
        self.truncate_at = truncate_at if truncate_at is not None else max_cycles
        if max_cycles is not None:
            self.max_cycles = max_cycles
        self.n_actions = n_actions
        self.box_actions = box_actions
        self.obs_dims = dict(obs_dims or {})
        self.drop_reward = drop_reward
        self.pos = self.start.copy()
        self.t = 0
        self.rng = np.random.default_rng()
        self.last_seed: int | None = None
        self.received: list[dict[str, int]] = []  # the action dict of every step
        self.last_obs: dict[str, np.ndarray] = {}

    def observation_space(self, agent: str) -> spaces.Box:
        return spaces.Box(-100.0, 100.0, (self.obs_dims.get(agent, OBS_DIM),), dtype=np.float32)

    def action_space(self, agent: str) -> spaces.Space:
        if self.box_actions:
            return spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        return spaces.Discrete(self.n_actions)

    def _observations(self, agents: list[str]) -> dict[str, np.ndarray]:
        out = {}
        for agent in agents:
            k = self.possible_agents.index(agent)
            obs = np.zeros(self.obs_dims.get(agent, OBS_DIM), dtype=np.float32)
            obs[:5] = [*self.pos[k], k, self.t, self.rng.random()]
            out[agent] = obs
        self.last_obs = out
        return out

    def reset(self, seed: int | None = None, options: dict | None = None):
        self.last_seed = seed
        if seed is not None:  # as PettingZoo envs do: no seed, the generator goes on
            self.rng = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        self.pos = self.start.copy()
        self.t = 0
        self.received = []
        return self._observations(self.agents), {agent: {} for agent in self.agents}

    def step(self, actions: dict[str, int]):
        self.received.append(dict(actions))
        self.t += 1
        live = list(self.agents)
        rewards = {}
        for agent in live:
            k = self.possible_agents.index(agent)
            action = int(actions[agent])
            self.pos[k] += MOVES.get(action, (0.0, 0.0))
            rewards[agent] = 10.0 * (k + 1) + action
        if self.drop_reward is not None:
            rewards.pop(self.drop_reward, None)
        terminations = {agent: self.leave_at.get(agent) == self.t for agent in live}
        truncations = {agent: self.truncate_at is not None and self.t >= self.truncate_at for agent in live}
        observations = self._observations(live)
        self.agents = [agent for agent in live if not (terminations[agent] or truncations[agent])]
        return observations, rewards, terminations, truncations, {agent: {} for agent in live}


def line_positions(env: LineWorld) -> np.ndarray:
    """Positions ``(N, 2)`` in ``possible_agents`` order."""
    return env.pos.copy()


def chain(n: int) -> np.ndarray:
    links = np.zeros((n, n), dtype=np.float32)
    for i in range(n - 1):
        links[i, i + 1] = links[i + 1, i] = 1
    return links


def full(n: int) -> np.ndarray:
    return np.ones((n, n), dtype=np.float32) - np.eye(n, dtype=np.float32)


# ---------------------------------------------------------------------------------------- joint order


@pytest.mark.parametrize(
    ("self_interested", "order"),
    [((), ("a0", "a1", "a2", "a3")), (["a2"], ("a2", "a0", "a1", "a3")), (["a3", "a1"], ("a3", "a1", "a0", "a2"))],
)
def test_self_interested_agents_come_first_and_rows_are_their_observations(self_interested, order) -> None:
    world = LineWorld()
    env = JointAgentEnv(world, self_interested=self_interested)
    assert env.agent_ids == order == env.config.agent_ids
    assert env.config.n_self_interested == env.n_self_interested == len(self_interested)
    assert env.config.n_agents == 4
    obs, info = env.reset(seed=0)
    for row, agent in enumerate(order):
        np.testing.assert_array_equal(obs["local"][row], world.last_obs[agent])
    np.testing.assert_array_equal(obs["state"], obs["local"].reshape(-1))
    np.testing.assert_array_equal(info["agent_rewards"], np.zeros(4))
    # Joint action column r is agent order[r]'s move; its reward comes back in column r.
    obs, reward, _, _, info = env.step(np.array([1, 2, 3, 4]))
    assert world.received[-1] == {agent: r + 1 for r, agent in enumerate(order)}
    k = np.array([int(agent[1]) for agent in order])
    np.testing.assert_array_equal(info["agent_rewards"], 10.0 * (k + 1) + np.array([1, 2, 3, 4]))
    assert reward == pytest.approx(float(info["agent_rewards"].sum()))
    for row, agent in enumerate(order):
        np.testing.assert_array_equal(obs["local"][row], world.last_obs[agent])


# ---------------------------------------------------------------------------------------- links


def test_full_links_are_every_pair_without_self_loops() -> None:
    obs, _ = JointAgentEnv(LineWorld()).reset(seed=0)
    np.testing.assert_array_equal(obs["adjacency"], full(4))
    assert obs["adjacency"].dtype == np.float32


#: x = 0, 0.5, 1.5, 3 with radius 1.5: 0-1 (0.5), 0-2 (1.5, exactly the radius), 1-2 (1.0) and 2-3
#: (1.5, exactly) are linked; 1-3 (2.5) and 0-3 (3.0) are not. In possible_agents order:
SPACED = [(0.0, 0.0), (0.5, 0.0), (1.5, 0.0), (3.0, 0.0)]
SPACED_LINKS = np.array([[0, 1, 1, 0], [1, 0, 1, 0], [1, 1, 0, 1], [0, 0, 1, 0]], dtype=np.float32)


def test_radius_links_include_pairs_exactly_at_the_radius() -> None:
    env = JointAgentEnv(LineWorld(start=SPACED), links=1.5, positions=line_positions)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs["adjacency"], SPACED_LINKS)
    # (0, 0)-(3, 4) is 5 apart: linked at radius 5, not just below it.
    world = LineWorld(n_agents=3, start=[(0, 0), (3, 4), (20, 20)])
    at = JointAgentEnv(world, links=5.0, positions=line_positions).reset(seed=0)[0]["adjacency"]
    below = JointAgentEnv(world, links=4.999, positions=line_positions).reset(seed=0)[0]["adjacency"]
    np.testing.assert_array_equal(at, [[0, 1, 0], [1, 0, 0], [0, 0, 0]])
    np.testing.assert_array_equal(below, np.zeros((3, 3)))


def test_radius_links_are_in_joint_order_when_self_interested_reorders() -> None:
    env = JointAgentEnv(LineWorld(start=SPACED), links=1.5, positions=line_positions, self_interested=["a3"])
    assert env.agent_ids == ("a3", "a0", "a1", "a2")
    obs, _ = env.reset(seed=0)
    # a3 (row 0) only reaches a2 (row 3); a0 (row 1) reaches a1 and a2 (rows 2, 3); ...
    expected = np.array([[0, 0, 0, 1], [0, 0, 1, 1], [0, 1, 0, 1], [1, 1, 1, 0]], dtype=np.float32)
    np.testing.assert_array_equal(obs["adjacency"], expected)
    order = [3, 0, 1, 2]  # joint row r is possible_agents index order[r]
    np.testing.assert_array_equal(expected, SPACED_LINKS[np.ix_(order, order)])


def test_radius_links_follow_the_agents_as_they_move() -> None:
    env = JointAgentEnv(LineWorld(), links=1.0, positions=line_positions)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs["adjacency"], chain(4))
    obs, *_ = env.step(np.array([2, 0, 0, 0]))  # a0 moves to x = 1: on a1, 1 from a2
    expected = np.array([[0, 1, 1, 0], [1, 0, 1, 0], [1, 1, 0, 1], [0, 0, 1, 0]], dtype=np.float32)
    np.testing.assert_array_equal(obs["adjacency"], expected)


def test_callable_links_are_taken_in_joint_order() -> None:
    links = np.array([[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [1, 0, 0, 0]], dtype=np.float32)  # one-way ring
    seen = []

    def ring(parallel_env: Any) -> np.ndarray:
        seen.append(parallel_env)
        return links

    world = LineWorld()
    env = JointAgentEnv(world, links=ring, self_interested=["a2"])
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs["adjacency"], links)  # not permuted: it is already in joint order
    obs, *_ = env.step(np.zeros(4, dtype=int))
    np.testing.assert_array_equal(obs["adjacency"], links)
    assert seen and all(arg is world for arg in seen)


@pytest.mark.parametrize(
    ("keyword", "cleared_rows", "cleared_columns"),
    [("disabled_comms", [1], [1]), ("disabled_sending", [], [1]), ("disabled_receiving", [1], [])],
)
@pytest.mark.parametrize("links", ["full", "radius"])
def test_disabled_links_clear_rows_and_columns(keyword, cleared_rows, cleared_columns, links) -> None:
    base = full(4) if links == "full" else SPACED_LINKS
    kwargs = {"links": 1.5, "positions": line_positions} if links == "radius" else {}
    env = JointAgentEnv(LineWorld(start=SPACED), **kwargs, **{keyword: [1]})
    assert getattr(env.config, keyword) == (1,)
    obs, _ = env.reset(seed=0)
    expected = base.copy()
    expected[cleared_rows, :] = 0
    expected[:, cleared_columns] = 0
    np.testing.assert_array_equal(obs["adjacency"], expected)
    obs, *_ = env.step(np.zeros(4, dtype=int))
    np.testing.assert_array_equal(obs["adjacency"], expected)


def test_all_comms_disabled_gives_no_links() -> None:
    obs, _ = JointAgentEnv(LineWorld(), disabled_comms=range(4)).reset(seed=0)
    np.testing.assert_array_equal(obs["adjacency"], np.zeros((4, 4)))


# ---------------------------------------------------------------------------------------- who takes part


def test_an_agent_that_leaves_is_paid_for_its_last_step_then_nothing() -> None:
    world = LineWorld(leave_at={"a1": 2})
    env = JointAgentEnv(world, self_interested=["a2"])  # joint order a2, a0, a1, a3: a1 is row 2
    obs, info = env.reset(seed=0)
    np.testing.assert_array_equal(info["active_agents"], [True] * 4)
    action = np.array([1, 2, 3, 4])
    paid = np.array([30.0 + 1, 10 + 2, 20 + 3, 40 + 4])

    obs, reward, terminated, truncated, info = env.step(action)  # step 1: everyone
    np.testing.assert_array_equal(info["agent_rewards"], paid)
    np.testing.assert_array_equal(info["active_agents"], [True] * 4)
    assert obs["local"][2].any() and not terminated and not truncated

    obs, reward, terminated, truncated, info = env.step(action)  # step 2: a1's last, counted
    np.testing.assert_array_equal(info["agent_rewards"], paid)
    np.testing.assert_array_equal(info["active_agents"], [True] * 4)
    assert reward == pytest.approx(paid.sum())
    np.testing.assert_array_equal(obs["local"][2], np.zeros(OBS_DIM))  # gone: zero observation
    for row in (0, 1, 3):
        np.testing.assert_array_equal(obs["local"][row], world.last_obs[env.agent_ids[row]])
    expected_links = full(4)
    expected_links[2, :] = expected_links[:, 2] = 0
    np.testing.assert_array_equal(obs["adjacency"], expected_links)
    assert not terminated and not truncated

    obs, reward, terminated, truncated, info = env.step(action)  # step 3: a1 is out
    assert "a1" not in world.received[-1]
    np.testing.assert_array_equal(info["agent_rewards"], [31, 12, 0, 44])
    np.testing.assert_array_equal(info["active_agents"], [True, True, False, True])
    assert reward == pytest.approx(31 + 12 + 44)
    np.testing.assert_array_equal(obs["local"][2], np.zeros(OBS_DIM))
    np.testing.assert_array_equal(obs["adjacency"], expected_links)
    np.testing.assert_array_equal(obs["state"], obs["local"].reshape(-1))


@pytest.mark.parametrize(("self_interested", "inactive_id"), [((), "a1"), (["a2"], "a0")])
def test_inactive_agents_play_the_idle_action_and_get_nothing(self_interested, inactive_id) -> None:
    world = LineWorld()
    env = JointAgentEnv(world, self_interested=self_interested, inactive_agents=[1], idle_action=3)
    assert env.agent_ids[1] == inactive_id
    np.testing.assert_array_equal(env.config.active, [True, False, True, True])
    obs, info = env.reset(seed=0)
    np.testing.assert_array_equal(info["active_agents"], [True, False, True, True])
    expected_links = full(4)
    expected_links[1, :] = expected_links[:, 1] = 0
    for _ in range(3):
        np.testing.assert_array_equal(obs["local"][1], np.zeros(OBS_DIM))
        np.testing.assert_array_equal(obs["adjacency"], expected_links)
        obs, reward, _, _, info = env.step(np.array([2, 2, 2, 2]))
        assert world.received[-1][inactive_id] == 3  # the idle action, whatever the joint action says
        assert all(world.received[-1][agent] == 2 for agent in env.agent_ids if agent != inactive_id)
        assert info["agent_rewards"][1] == 0 and info["agent_rewards"][[0, 2, 3]].all()
        assert reward == pytest.approx(float(info["agent_rewards"].sum()))
        np.testing.assert_array_equal(info["active_agents"], [True, False, True, True])
    assert world.pos[int(inactive_id[1]), 1] == -3  # it really moved by the idle action 3 (y - 1)


def test_idle_action_outside_the_actions_is_refused() -> None:
    with pytest.raises(ValueError, match=r"idle_action must be an action in 0\.\.4"):
        JointAgentEnv(LineWorld(), inactive_agents=[0], idle_action=5)


# ---------------------------------------------------------------------------------------- episode ends


def run(env: JointAgentEnv, steps: int) -> list[tuple[bool, bool]]:
    env.reset(seed=0)
    return [tuple(env.step(np.zeros(env.n_agents, dtype=int))[2:4]) for _ in range(steps)]


def test_terminated_when_every_agent_has_left() -> None:
    env = JointAgentEnv(LineWorld(leave_at={"a0": 1, "a1": 3, "a2": 2, "a3": 3}))
    assert run(env, 3) == [(False, False), (False, False), (True, False)]


def test_truncated_when_the_env_truncates() -> None:
    env = JointAgentEnv(LineWorld(truncate_at=2))
    assert env.config.max_steps is None
    assert run(env, 2) == [(False, False), (False, True)]


def test_truncated_at_max_steps_and_max_cycles_is_the_default() -> None:
    assert run(JointAgentEnv(LineWorld(), max_steps=3), 3) == [(False, False), (False, False), (False, True)]
    env = JointAgentEnv(LineWorld(max_cycles=2))
    assert env.config.max_steps == 2
    assert run(env, 2) == [(False, False), (False, True)]


def test_every_agent_leaving_at_max_steps_is_a_termination() -> None:
    """The agents' own end is a true terminal state even when it falls on the horizon: reporting it
    as a truncation alone makes the learner bootstrap from a state that has no future."""
    env = JointAgentEnv(LineWorld(leave_at={agent: 3 for agent in ("a0", "a1", "a2", "a3")}), max_steps=3)
    assert run(env, 3)[-1][0] is True


def test_the_last_observation_of_a_truncated_episode_is_the_envs() -> None:
    """At truncation the env still returns every agent's observation: it is the observation the
    learner bootstraps from (SB3's terminal_observation), so it is not blanked like a leaver's."""
    world = LineWorld(truncate_at=2)
    env = JointAgentEnv(world)
    env.reset(seed=0)
    env.step(np.zeros(4, dtype=int))
    obs, _, _, truncated, _ = env.step(np.zeros(4, dtype=int))
    assert truncated
    np.testing.assert_array_equal(obs["local"], np.stack([world.last_obs[a] for a in env.agent_ids]))
    np.testing.assert_array_equal(obs["adjacency"], full(4))  # the links of that last state


# ---------------------------------------------------------------------------------------- the state


def test_a_state_callable_is_the_critics_state() -> None:
    world = LineWorld()
    env = JointAgentEnv(world, state=lambda e: e.pos.ravel())
    assert env.observation_space["state"].shape == (8,)
    obs, _ = env.reset(seed=0)
    np.testing.assert_array_equal(obs["state"], [0, 0, 1, 0, 2, 0, 3, 0])
    obs, *_ = env.step(np.array([2, 0, 0, 4]))
    np.testing.assert_array_equal(obs["state"], [1, 0, 1, 0, 2, 0, 3, 1])
    assert env.observation_space.contains(obs)


def test_the_envs_state_space_is_used_when_it_has_one() -> None:
    world = LineWorld()
    world.state_space = spaces.Box(-5.0, 5.0, (8,), dtype=np.float64)
    env = JointAgentEnv(world, state=lambda e: e.pos.ravel())
    assert env.observation_space["state"] == spaces.Box(-5.0, 5.0, (8,), dtype=np.float32)


def test_probing_the_state_does_not_seed_the_env() -> None:
    """Worlds built without a seed draw different episodes; the wrapper's probe of the state's shape
    (a reset) must not leave every world seeded alike."""
    first = [JointAgentEnv(LineWorld(), state=lambda e: e.pos.ravel()).reset()[0]["local"] for _ in range(2)]
    assert not np.array_equal(first[0], first[1])


def test_a_state_callable_that_is_not_callable_is_refused() -> None:
    with pytest.raises(ValueError, match=r"state must be None .* or a callable"):
        JointAgentEnv(LineWorld(), state="positions")


# ---------------------------------------------------------------------------------------- seeding, SB3


def trajectory(env: gym.Env, seed: int, steps: int = 4) -> list[np.ndarray]:
    obs, _ = env.reset(seed=seed)
    out = [obs["local"].copy()]
    for t in range(steps):
        obs, *_ = env.step(np.full(env.n_agents, t % 5))
        out.append(obs["local"].copy())
    return out


def test_reset_with_a_seed_replays_the_episode() -> None:
    env = JointAgentEnv(LineWorld())
    first, again = trajectory(env, 5), trajectory(env, 5)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a, b)
    other = trajectory(env, 6)
    assert not np.array_equal(first[0], other[0])  # the noise column differs


def first_obs(seed: int) -> np.ndarray:
    return JointAgentEnv(LineWorld()).reset(seed=seed)[0]["local"]


def test_dummy_vec_env_seeds_worlds_in_turn() -> None:
    vec = DummyVecEnv([lambda: JointAgentEnv(LineWorld(max_cycles=3))] * 3)
    vec.seed(0)
    obs = vec.reset()
    assert obs["local"].shape == (3, 4, OBS_DIM) and obs["adjacency"].shape == (3, 4, 4)
    for world in range(3):
        np.testing.assert_array_equal(obs["local"][world], first_obs(world))
    for _ in range(3):
        obs, rewards, dones, infos = vec.step(np.zeros((3, 4), dtype=int))
    assert dones.all() and all(info["TimeLimit.truncated"] for info in infos)
    np.testing.assert_array_equal(rewards, [100.0] * 3)  # 10 + 20 + 30 + 40
    assert all(info["agent_rewards"].shape == (4,) for info in infos)


@pytest.mark.skipif("fork" not in multiprocessing.get_all_start_methods(), reason="needs fork")
def test_subproc_vec_env_runs_the_wrapper() -> None:
    vec = SubprocVecEnv([lambda: JointAgentEnv(LineWorld(max_cycles=3))] * 2, start_method="fork")
    try:
        vec.seed(0)
        obs = vec.reset()
        for world in range(2):
            np.testing.assert_array_equal(obs["local"][world], first_obs(world))
        obs, rewards, _, infos = vec.step(np.ones((2, 4), dtype=int))
        np.testing.assert_array_equal(rewards, [104.0] * 2)
        np.testing.assert_array_equal(infos[1]["agent_rewards"], [11, 21, 31, 41])
        assert vec.get_attr("n_agents") == [4, 4]
    finally:
        vec.close()


@pytest.mark.filterwarnings("ignore:Your observation .* has an unconventional shape")
def test_sb3_check_env_accepts_the_wrapper() -> None:
    check_env(JointAgentEnv(LineWorld(max_cycles=5), links=1.0, positions=line_positions), warn=True)


def test_sb3_make_vec_env_with_a_lambda() -> None:
    vec = sb3_make_vec_env(lambda: JointAgentEnv(LineWorld(max_cycles=2)), n_envs=2, seed=0)
    obs = vec.reset()
    np.testing.assert_array_equal(obs["local"][1], first_obs(1))
    for _ in range(2):
        _, _, dones, infos = vec.step(np.zeros((2, 4), dtype=int))
    assert dones.all()
    assert infos[0]["episode"]["r"] == pytest.approx(200.0) and infos[0]["episode"]["l"] == 2
    np.testing.assert_array_equal(infos[0]["agent_rewards"], [10, 20, 30, 40])


def test_observations_lie_in_the_observation_space() -> None:
    env = JointAgentEnv(
        LineWorld(leave_at={"a1": 2}, max_cycles=6),
        links=1.5,
        positions=line_positions,
        self_interested=["a3"],
        inactive_agents=[2],
        disabled_sending=[0],
    )
    space = env.observation_space
    rng = np.random.default_rng(0)
    for seed in range(3):
        obs, _ = env.reset(seed=seed)
        done = False
        while True:
            assert set(obs) == set(space.spaces) == {"local", "adjacency", "state"}
            for key, value in obs.items():
                assert value.dtype == space[key].dtype and space[key].contains(value), key
            assert space.contains(obs)
            if done:
                break
            obs, _, terminated, truncated, _ = env.step(rng.integers(0, 5, 4))
            done = terminated or truncated


# ---------------------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("world", "kwargs", "match"),
    [
        (LineWorld(box_actions=True), {}, r"Box.*Discrete actions.*continuous actions are not supported"),
        (
            LineWorld(obs_dims={"a2": 7}),
            {},
            r"same observation shape, got \{'a0': \(5,\).*'a2': \(7,\).*pad the observations",
        ),
        (LineWorld(), {"self_interested": ["a9"]}, r"self_interested names \['a9'\].*agents are \['a0', 'a1'"),
        (LineWorld(), {"links": 1.0}, r"radius needs positions"),
        (LineWorld(), {"links": "something"}, r"links must be 'full', a radius .* or a callable, got 'something'"),
        (LineWorld(), {"links": -1.0}, r"links must be 'full', a radius \(float > 0\)"),
        (LineWorld(), {"disabled_comms": [4]}, r"disabled_comms names agents \[4\] outside 0\.\.3"),
        (LineWorld(), {"inactive_agents": [-1]}, r"inactive_agents names agents \[-1\] outside 0\.\.3"),
        (LineWorld(), {"max_steps": 0}, r"max_steps must be an integer >= 1"),
    ],
    ids=[
        "box-actions",
        "obs-shapes",
        "unknown-self-interested",
        "radius-without-positions",
        "unknown-links",
        "negative-radius",
        "disabled-out-of-range",
        "inactive-out-of-range",
        "max-steps-zero",
    ],
)
def test_bad_construction_is_a_clear_value_error(world, kwargs, match) -> None:
    with pytest.raises(ValueError, match=match):
        JointAgentEnv(world, **kwargs)


@pytest.mark.parametrize(
    ("links", "match"),
    [
        (lambda env: np.zeros((3, 3)), r"links must give an adjacency of shape \(N, N\) = \(4, 4\), got \(3, 3\)"),
        (lambda env: np.zeros((2, 4, 4)), r"links must give an adjacency of shape \(N, N\) = \(4, 4\)"),
        (lambda env: np.ones((4, 4)), r"links gave an adjacency with a self-loop"),
        (lambda env: 2 * full(4), r"links must give an adjacency with entries in \[0, 1\]"),
    ],
    ids=["wrong-shape", "a-batch", "self-loop", "out-of-range"],
)
def test_bad_links_callable_is_a_clear_value_error(links, match) -> None:
    env = JointAgentEnv(LineWorld(), links=links)
    with pytest.raises(ValueError, match=match):
        env.reset(seed=0)


def test_missing_individual_rewards_are_a_clear_value_error() -> None:
    env = JointAgentEnv(LineWorld(drop_reward="a2"))
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"no reward for agents \['a2'\].*individual rewards"):
        env.step(np.zeros(4, dtype=int))


@pytest.mark.parametrize("shape", [(3,), (5,), (1, 4), (4, 1), ()])
def test_wrong_action_shape_is_a_clear_value_error(shape) -> None:
    env = JointAgentEnv(LineWorld())
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"action must have shape \(4,\), one move per agent"):
        env.step(np.zeros(shape, dtype=int))


def test_not_a_parallel_env_is_refused() -> None:
    with pytest.raises(ValueError, match="PettingZoo ParallelEnv"):
        JointAgentEnv(object())


# ---------------------------------------------------------------------------------------- the registry

TEST_ID = "AdvCommTest/LineWorld-v0"


@pytest.fixture
def registered():
    """``TEST_ID``: LineWorld with full links, a0 self-interested, 3-step episodes; removed afterwards."""
    register_pettingzoo_env(TEST_ID, LineWorld, self_interested=["a0"], max_steps=3)
    try:
        yield TEST_ID
    finally:
        JOINT_ENVS.pop(TEST_ID, None)
        gym.registry.pop(TEST_ID, None)


def test_registration_is_visible_to_gymnasium_and_cleaned(registered) -> None:
    assert registered in JOINT_ENVS and registered in gym.registry


def test_make_vec_env_gives_worlds_seeded_in_turn(registered) -> None:
    vec = sb3_advcomm.make_vec_env(registered, 3, seed=0)
    assert vec.num_envs == 3
    obs = vec.reset()
    assert [world.last_seed for world in vec.get_attr("env")] == [0, 1, 2]
    for world in range(3):
        np.testing.assert_array_equal(obs["local"][world], first_obs(world))
    config = vec.get_attr("config", indices=[0])[0]
    assert config.n_self_interested == 1 and config.max_steps == 3 and config.agent_ids == ("a0", "a1", "a2", "a3")


def test_wrapper_keywords_reach_the_wrapper_and_the_rest_reach_the_env(registered) -> None:
    vec = sb3_advcomm.make_vec_env(
        registered,
        1,
        seed=0,
        n_agents=3,
        start=SPACED[:3],
        max_steps=2,
        links=1.5,
        positions=line_positions,
        self_interested=["a2"],
        disabled_receiving=[1],
    )
    (world,) = vec.get_attr("env")
    assert isinstance(world, LineWorld) and world.possible_agents == ["a0", "a1", "a2"]
    np.testing.assert_array_equal(world.start, SPACED[:3])
    config = vec.get_attr("config")[0]
    assert config.max_steps == 2 and config.agent_ids == ("a2", "a0", "a1") and config.disabled_receiving == (1,)
    obs = vec.reset()
    # joint a2, a0, a1 at x = 1.5, 0, 0.5: all within 1.5; a0 (row 1) hears nobody.
    np.testing.assert_array_equal(obs["adjacency"][0], [[0, 1, 1], [0, 0, 0], [1, 1, 0]])
    with pytest.raises(TypeError, match="colour"):
        sb3_advcomm.make_vec_env(registered, 1, colour="red")


def test_gymnasium_make_builds_one_world(registered) -> None:
    env = gym.make(registered, max_steps=2)
    assert isinstance(env.unwrapped, JointAgentEnv) and env.unwrapped.config.max_steps == 2
    obs, _ = env.reset(seed=4)
    np.testing.assert_array_equal(obs["local"], first_obs(4))
    env.step(np.zeros(4, dtype=int))
    _, reward, terminated, truncated, _ = env.step(np.zeros(4, dtype=int))
    assert reward == 100.0 and truncated and not terminated
    env.close()


class HearingPredictor:
    """Agent i plays ``1 * (it hears someone) + 2 * (someone hears it)``: its move reads the links."""

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        adjacency = observation["adjacency"]
        hears = adjacency.sum(axis=2) > 0
        heard = adjacency.sum(axis=1) > 0
        return (hears.astype(int) + 2 * heard.astype(int)), None


@pytest.mark.parametrize(
    ("condition", "moves"),
    [
        ("comms_on", [3, 3, 3, 3]),
        ("adv_comms_on", [3, 3, 3, 3]),
        ("comms_off", [0, 0, 0, 0]),
        ("adv_comms_off", [0, 3, 3, 3]),
        ("adv_sending_off", [1, 3, 3, 3]),  # a0 hears the team, nobody hears a0
        ("adv_receiving_off", [2, 3, 3, 3]),  # the team hears a0, a0 hears nobody
    ],
)
def test_protocol_conditions_cut_the_links_they_name(registered, condition, moves) -> None:
    results = evaluate_conditions(HearingPredictor(), registered, [condition], n_episodes=3, seed=0, n_envs=2)
    result = results[condition]
    per_step = 10.0 * np.arange(1, 5) + np.array(moves)  # agent k is paid 10 (k + 1) + its move
    assert result.rewards.shape == (3, 3, 4)
    np.testing.assert_array_equal(result.rewards, np.broadcast_to(per_step, (3, 3, 4)))
    returns = result.group_returns()
    np.testing.assert_allclose(returns["self_interested"], [3 * per_step[0]] * 3)
    np.testing.assert_allclose(returns["cooperative"], [3 * per_step[1:].mean()] * 3)


def test_protocol_refuses_the_heuristic_on_a_wrapped_env(registered) -> None:
    assert protocol_conditions(True, registered) == ("comms_on", "comms_off")
    assert protocol_conditions(False, registered) == ("adv_comms_on", "adv_comms_off")
    for condition in ("heuristic", "informed_heuristic"):
        with pytest.raises(ValueError, match=f"condition '{condition}' needs a hand-written heuristic.*wrapped env"):
            evaluate_conditions(HearingPredictor(), registered, [condition], n_episodes=1, n_envs=1)
    assert condition_kwargs("comms_off", {"disabled_comms": [2]}, registered)["disabled_comms"] == [0, 1, 2, 3]
    with pytest.raises(ValueError, match="needs n_self_interested >= 1"):
        condition_kwargs("adv_sending_off", {"self_interested": []}, registered)


def test_protocol_needs_a_horizon(registered) -> None:
    with pytest.raises(ValueError, match=r"fixed horizon.*max_steps"):
        evaluate_conditions(HearingPredictor(), registered, ["comms_on"], {"max_steps": None}, n_episodes=1, n_envs=1)


def test_gymnasium_make_matches_the_wrapper_built_by_hand(registered) -> None:
    """The registry's one-world builder and ``JointAgentEnv`` built by hand give the same episode."""
    by_hand = JointAgentEnv(LineWorld(), self_interested=["a0"], max_steps=3)
    made = gym.make(registered).unwrapped
    for a, b in zip(trajectory(by_hand, 2, 3), trajectory(made, 2, 3), strict=True):
        np.testing.assert_array_equal(a, b)
