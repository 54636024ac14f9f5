"""Scripted policies for the tests: behaviour known in advance, no learning."""

from __future__ import annotations

import numpy as np


class Cycle:
    """Deterministic moves that depend only on the step of the episode: right, down, left, up, ..."""

    def __init__(self):
        self.t = 0

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        if episode_start is not None and np.all(episode_start):
            self.t = 0
        self.t += 1
        return np.full(observation["local"].shape[:2], [1, 4, 2, 3][self.t % 4]), None


class ObeysAgentZero(Cycle):
    """Cycles through the moves, except that a team member who hears agent 0 stays where it is.

    Agent 0 keeps cycling, so when it talks the team stands still and leaves the cells to it."""

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        actions, _ = super().predict(observation, state, episode_start, deterministic)
        hears_agent_zero = observation["adjacency"][:, :, 0] > 0  # (envs, N): member i hears agent 0
        hears_agent_zero[:, 0] = False
        return np.where(hears_agent_zero, 0, actions), None
