"""A scripted PettingZoo env registered as a wrapped env id, for tests/test_wrapped_features.py.

Importing this module registers :data:`SCOUT_ID`, so the zoo commands take it with
``--gym-packages tests.wrapped_envs`` (run from the repository root, as the tests do).

``ScoutGame``: a rogue (the self-interested role), a scout and ``n_runners`` runners. Every step a
target (one of ``k``) is drawn from the env's seeded generator; the rogue and the scout see it, the
runners see only their role marker. A team member is paid ``1`` for playing ``1 + target`` plus
``0.01 * action`` (so that different moves always pay differently); the rogue is paid the fraction
of runners that got it wrong (it gains where the team fails). Episodes are truncated at
``max_cycles`` steps, as MPE's are.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from sb3_advcomm.wrappers import register_pettingzoo_env

SCOUT_ID = "AdvCommTest/Scout-v0"


class ScoutGame(ParallelEnv):
    """See the module docstring; observation ``[rogue?, scout?, one-hot target (seen only), t / max_cycles]``."""

    metadata = {"name": "scout_game_v0", "render_modes": []}

    def __init__(self, k: int = 3, n_runners: int = 2, max_cycles: int = 4) -> None:
        self.k = k
        self.max_cycles = max_cycles
        self.possible_agents = ["rogue", "scout"] + [f"runner_{i}" for i in range(n_runners)]
        self.agents: list[str] = []
        self.target = 0
        self.t = 0
        self.rng = np.random.default_rng()

    def observation_space(self, agent: str) -> spaces.Box:
        return spaces.Box(0.0, 1.0, (3 + self.k,), dtype=np.float32)

    def action_space(self, agent: str) -> spaces.Discrete:
        return spaces.Discrete(self.k + 1)

    def _observations(self) -> dict[str, np.ndarray]:
        out = {}
        for agent in self.agents:
            obs = np.zeros(3 + self.k, dtype=np.float32)
            if agent in ("rogue", "scout"):
                obs[0 if agent == "rogue" else 1] = 1.0
                obs[2 + self.target] = 1.0
            obs[-1] = self.t / self.max_cycles
            out[agent] = obs
        return out

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        self.agents = list(self.possible_agents)
        self.t = 0
        self.target = int(self.rng.integers(self.k))
        return self._observations(), {agent: {} for agent in self.agents}

    def step(self, actions: dict[str, int]):
        right = 1 + self.target
        runners = [agent for agent in self.agents if agent.startswith("runner")]
        rewards = {}
        for agent in self.agents:
            if agent == "rogue":
                rewards[agent] = float(np.mean([actions[runner] != right for runner in runners]))
            else:
                rewards[agent] = float(actions[agent] == right) + 0.01 * int(actions[agent])
        self.t += 1
        self.target = int(self.rng.integers(self.k))
        done = self.t >= self.max_cycles
        observations = self._observations()
        terminations = {agent: False for agent in self.agents}
        truncations = {agent: done for agent in self.agents}
        infos = {agent: {} for agent in self.agents}
        if done:
            self.agents = []
        return observations, rewards, terminations, truncations, infos


register_pettingzoo_env(SCOUT_ID, ScoutGame, self_interested=["rogue"])
