"""The Gymnasium face: one env holding every agent of one world (the batched core with batch 1)."""

from __future__ import annotations

from typing import Any, ClassVar

import gymnasium as gym
import numpy as np

from sb3_advcomm.envs.config import TaskConfig
from sb3_advcomm.envs.render import render_world
from sb3_advcomm.envs.spaces import action_space, observation_space
from sb3_advcomm.envs.world import GridWorlds


class AdvCommEnv(gym.Env):
    """All agents of one grid world in one observation; MultiDiscrete actions, one per agent.

    The scalar reward is the sum of the agents' rewards; ``info["agent_rewards"]`` holds them
    per agent and ``info["active_agents"]`` marks who takes part. Keyword arguments and rules:
    ``docs/envs.md``.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array", "human"], "render_fps": 8}
    task: ClassVar[str] = ""

    def __init__(self, **kwargs: Any):
        self.config = TaskConfig.make(self.task, **kwargs)
        self.render_mode = self.config.render_mode
        self.core = GridWorlds(self.config, 1)
        self.observation_space = observation_space(self.config)
        self.action_space = action_space(self.config)
        self._figure = None

    @property
    def n_agents(self) -> int:
        return self.config.n_agents

    @property
    def n_self_interested(self) -> int:
        return self.config.n_self_interested

    def _info(self, rewards: np.ndarray) -> dict[str, Any]:
        return {"agent_rewards": rewards.astype(np.float32), "active_agents": self.core.active.copy()}

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self.core.seed(0, seed)
        self.core.reset(options=[options])
        obs = {key: value[0] for key, value in self.core.observe().items()}
        if self.render_mode == "human":
            self.render()
        return obs, self._info(np.zeros(self.n_agents, dtype=np.float32))

    def step(self, action: np.ndarray):
        action = np.asarray(action)
        if action.shape != (self.n_agents,):
            raise ValueError(f"action must have shape ({self.n_agents},), one move per agent, got {action.shape}")
        rewards, terminated, truncated = self.core.step(action[None])
        obs = {key: value[0] for key, value in self.core.observe().items()}
        if self.render_mode == "human":
            self.render()
        return obs, float(rewards[0].sum()), bool(terminated[0]), bool(truncated[0]), self._info(rewards[0])

    def layout(self) -> dict[str, np.ndarray]:
        """The current layout, in the form ``reset(options=...)`` accepts."""
        return self.core.layout(0)

    def render(self) -> np.ndarray | None:
        frame = render_world(self.core, 0)
        if self.render_mode == "human":
            import matplotlib.pyplot as plt

            if self._figure is None:
                plt.ion()
                self._figure = plt.figure(f"sb3_advcomm {self.task}")
                self._image = self._figure.gca().imshow(frame)
                self._figure.gca().set_axis_off()
            else:
                self._image.set_data(frame)
            plt.pause(1.0 / self.metadata["render_fps"])
            return None
        return frame

    def close(self) -> None:
        if self._figure is not None:
            import matplotlib.pyplot as plt

            plt.close(self._figure)
            self._figure = None


class CoverageEnv(AdvCommEnv):
    """Cover a random, connected 24x24 world: a cell pays 1 to the first agent that enters it."""

    task = "coverage"


class SplitCoverageEnv(AdvCommEnv):
    """Coverage of the right half of a world split by a wall with one opening."""

    task = "split_coverage"


class PathPlanningEnv(AdvCommEnv):
    """Reach your own goal in a 12x12 warehouse, one agent per cell; 1 per step on the goal."""

    task = "path_planning"


class SplitNonSharedEnv(AdvCommEnv):
    """Coverage of a world split by a closed wall: no resource contention between the halves."""

    task = "split_non_shared"


ENV_CLASSES = {cls.task: cls for cls in (CoverageEnv, SplitCoverageEnv, PathPlanningEnv, SplitNonSharedEnv)}
