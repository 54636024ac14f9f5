"""Tiny joint-agent envs with the sb3_advcomm observation contract, for learner tests.

``SignalEnv``: a speaker sees a random bit, a listener must act on it (action ``1 + bit``) and sees
nothing but its own role marker, so only communication can solve it. Agents are ordered
self-interested first (an optional extra agent paid when the listener is wrong), then speaker and
listener, then any number of idle team members.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from stable_baselines3.common.vec_env import DummyVecEnv


class SignalEnv(gym.Env):
    """Speaker/listener signalling game with the joint observation of docs/envs.md.

    :param n_self_interested: extra agents ``0..k-1``, each paid 1 when the listener is wrong
    :param n_extra: idle team members after the listener (for larger graphs)
    :param fov: side of each agent's local view
    :param links: whether the communication graph is complete (True) or empty (False)
    :param episode_length: steps per episode (a new bit every step)
    :param truncate: end episodes by truncation (True) or termination (False)
    :param inactive: agent indices that take no part (all-zero slot, no links, no reward)
    :param agent_rewards: whether ``info`` holds ``agent_rewards`` (False: a broken env)
    :param garbage: the self-interested agents see fresh random bits every step, so whatever they
        send says nothing about the speaker's bit
    :param hint: with probability ``hint`` the listener's own channel 1 shows the bit, otherwise the
        flipped bit (0: it shows nothing): a noisy clue of its own for when no message arrives
    """

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(
        self,
        n_self_interested: int = 0,
        n_extra: int = 0,
        fov: int = 4,
        links: bool = True,
        episode_length: int = 1,
        truncate: bool = False,
        inactive: tuple[int, ...] = (),
        agent_rewards: bool = True,
        garbage: bool = False,
        hint: float = 0.0,
    ) -> None:
        self.n_self_interested = n_self_interested
        self.n_agents = n_self_interested + 2 + n_extra
        self.speaker = n_self_interested
        self.listener = n_self_interested + 1
        self.fov = fov
        self.links = links
        self.episode_length = episode_length
        self.truncate = truncate
        self.active = np.ones(self.n_agents, dtype=bool)
        self.active[list(inactive)] = False
        self.with_agent_rewards = agent_rewards
        self.garbage = garbage
        self.hint = hint
        self.clue = 0
        n = self.n_agents
        self.observation_space = spaces.Dict(
            {
                "local": spaces.Box(0, 1, (n, 2, fov, fov), np.uint8),
                "adjacency": spaces.Box(0, 1, (n, n), np.float32),
                "state": spaces.Box(0, 1, (4, 4, 4), np.uint8),
            }
        )
        self.action_space = spaces.MultiDiscrete([5] * n)
        self.bit = 0
        self.t = 0

    def _obs(self) -> dict[str, np.ndarray]:
        local = np.zeros(self.observation_space["local"].shape, dtype=np.uint8)
        local[self.speaker, 0] = 1  # role marker: the speaker's channel 0 is full
        local[self.speaker, 1] = self.bit
        if self.hint > 0:
            local[self.listener, 1] = self.clue
        if self.garbage:
            k = self.n_self_interested
            local[:k] = self.np_random.integers(0, 2, size=(k, 2, self.fov, self.fov), dtype=np.uint8)
        local[: self.n_self_interested, 0, 0] = 1  # self-interested marker: top row
        local[~self.active] = 0
        adjacency = np.zeros((self.n_agents, self.n_agents), dtype=np.float32)
        if self.links:
            adjacency[np.ix_(self.active, self.active)] = 1.0
            np.fill_diagonal(adjacency, 0.0)
        state = np.zeros((4, 4, 4), dtype=np.uint8)
        state[1] = self.bit
        return {"local": local, "adjacency": adjacency, "state": state}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.t = 0
        self._draw()
        return self._obs(), {}

    def _draw(self) -> None:
        self.bit = int(self.np_random.integers(2))
        if self.hint > 0:
            self.clue = self.bit if self.np_random.random() < self.hint else 1 - self.bit

    def step(self, action):
        action = np.asarray(action)
        correct = float(action[self.listener] == 1 + self.bit)
        rewards = np.zeros(self.n_agents, dtype=np.float32)
        rewards[self.n_self_interested :] = correct
        rewards[: self.n_self_interested] = 1.0 - correct
        rewards[~self.active] = 0.0
        self.t += 1
        self._draw()
        end = self.t >= self.episode_length
        info: dict[str, Any] = {"active_agents": self.active.copy()}
        if self.with_agent_rewards:
            info["agent_rewards"] = rewards
        terminated, truncated = (False, end) if self.truncate else (end, False)
        return self._obs(), float(rewards.sum()), terminated, truncated, info


def signal_vec_env(n_envs: int = 8, seed: int = 0, **kwargs: Any) -> DummyVecEnv:
    """``n_envs`` seeded ``SignalEnv`` copies in a DummyVecEnv."""
    env = DummyVecEnv([lambda: SignalEnv(**kwargs) for _ in range(n_envs)])
    env.seed(seed)
    return env
