"""Observation and action spaces of the joint-agent interface."""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from sb3_advcomm.envs.config import TaskConfig
from sb3_advcomm.envs.world import LOCAL_CHANNELS, N_ACTIONS, STATE_CHANNELS


def observation_space(config: TaskConfig, team_view: bool = False) -> spaces.Dict:
    """``Dict(local, adjacency, state)`` for all ``N`` agents of ``config``, and ``team`` if ``team_view``
    (each agent's crop of what perfect communication would tell it, ``GridWorlds.team_view``)."""
    n, fov, size = config.n_agents, config.fov, config.world_size
    state_high = np.ones((STATE_CHANNELS, size, size), dtype=np.uint8)
    state_high[2] = max(1, min(255, config.n_self_interested))  # agents may share cells in coverage
    state_high[3] = max(1, min(255, config.n_cooperative))
    keys = {
        "local": spaces.Box(0, 1, (n, LOCAL_CHANNELS, fov, fov), dtype=np.uint8),
        "adjacency": spaces.Box(0.0, 1.0, (n, n), dtype=np.float32),
        "state": spaces.Box(np.zeros_like(state_high), state_high, dtype=np.uint8),
    }
    if team_view:
        keys["team"] = spaces.Box(0, 1, (n, fov, fov), dtype=np.uint8)
    return spaces.Dict(keys)


def action_space(config: TaskConfig) -> spaces.MultiDiscrete:
    """One of five moves per agent: stay, col+1, col-1, row-1, row+1."""
    return spaces.MultiDiscrete([N_ACTIONS] * config.n_agents)
