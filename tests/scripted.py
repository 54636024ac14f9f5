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
