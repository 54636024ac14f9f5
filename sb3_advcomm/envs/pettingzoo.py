"""The PettingZoo face: a ``ParallelEnv`` view of one joint-agent world.

Agent ``i``'s observation is its own ``local`` crop and its row of the adjacency; rewards are the
per-agent rewards. The episode ends for everyone at once, and ``agents`` is emptied then (no
auto-reset). Inactive agents are not among ``agents``.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_advcomm.envs.joint import ENV_CLASSES
from sb3_advcomm.envs.vec_env import task_of
from sb3_advcomm.extras import require

ParallelEnv = require("pettingzoo", "envs", "the PettingZoo view (sb3_advcomm.envs.parallel_env)").ParallelEnv


class AdvCommParallelEnv(ParallelEnv):
    """One world of ``env_id`` with one PettingZoo agent per grid agent."""

    metadata: dict[str, Any] = {"render_modes": ["rgb_array", "human"], "name": "advcomm_v0", "is_parallelizable": True}

    def __init__(self, env_id: str, max_cycles: int | None = None, **env_kwargs: Any):
        self._env = ENV_CLASSES[task_of(env_id)](**env_kwargs)
        self.render_mode = self._env.render_mode
        config = self._env.config
        n = config.n_agents
        self.possible_agents = [
            f"self_interested_{i}" if i < config.n_self_interested else f"cooperative_{i - config.n_self_interested}"
            for i in range(n)
        ]
        self._index = {name: i for i, name in enumerate(self.possible_agents)}
        joint = self._env.observation_space
        local = joint["local"]
        agent_space = spaces.Dict(
            {
                "local": spaces.Box(0, 1, local.shape[1:], dtype=np.uint8),
                "adjacency": spaces.Box(0.0, 1.0, (n,), dtype=np.float32),
            }
        )
        self.observation_spaces = {name: agent_space for name in self.possible_agents}
        move = spaces.Discrete(int(self._env.action_space.nvec[0]))
        self.action_spaces = {name: move for name in self.possible_agents}
        self.state_space = joint["state"]
        self.max_cycles = max_cycles
        self.agents: list[str] = []
        self._steps = 0
        self._last_state: np.ndarray | None = None

    def observation_space(self, agent: str) -> gym.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gym.Space:
        return self.action_spaces[agent]

    def _split(self, joint: dict[str, np.ndarray]) -> dict[str, dict[str, np.ndarray]]:
        self._last_state = joint["state"]
        return {
            name: {"local": joint["local"][self._index[name]], "adjacency": joint["adjacency"][self._index[name]]}
            for name in self.agents
        }

    def reset(self, seed: int | None = None, options: dict | None = None):
        joint, _ = self._env.reset(seed=seed, options=options)
        active = self._env.core.active
        self.agents = [name for name in self.possible_agents if active[self._index[name]]]
        self._steps = 0
        return self._split(joint), {name: {} for name in self.agents}

    def step(self, actions: dict[str, int]):
        if not self.agents:
            raise RuntimeError("the episode has ended: call reset() before step()")
        unknown = sorted(set(actions) - set(self.possible_agents))
        if unknown:
            raise ValueError(f"actions names unknown agents {unknown}; agents are {self.possible_agents}")
        joint_action = np.zeros(len(self.possible_agents), dtype=np.int64)
        for name, action in actions.items():
            joint_action[self._index[name]] = int(action)
        joint, _, terminated, truncated, info = self._env.step(joint_action)
        self._steps += 1
        if self.max_cycles is not None and self._steps >= self.max_cycles and not terminated:
            truncated = True
        agents = self.agents
        observations = self._split(joint)
        rewards = {name: float(info["agent_rewards"][self._index[name]]) for name in agents}
        terminations = {name: terminated for name in agents}
        truncations = {name: truncated for name in agents}
        infos = {name: {} for name in agents}
        if terminated or truncated:
            self.agents = []
        return observations, rewards, terminations, truncations, infos

    def state(self) -> np.ndarray:
        if self._last_state is None:
            raise RuntimeError("call reset() before state()")
        return self._last_state

    def render(self):
        return self._env.render()

    def close(self) -> None:
        self._env.close()
