"""Grid-world tasks of the paper: a batched core with Gymnasium, SB3 and PettingZoo faces."""

from __future__ import annotations

import gymnasium as gym

from sb3_advcomm.envs.config import (
    DEFAULTS,
    ENV_IDS,
    MEDIUM_ENV_IDS,
    MEDIUM_PRESETS,
    MINI_ENV_IDS,
    MINI_PRESETS,
    REGISTERED,
    TASKS,
    TaskConfig,
)
from sb3_advcomm.envs.joint import (
    AdvCommEnv,
    CoverageEnv,
    PathPlanningEnv,
    SplitCoverageEnv,
    SplitNonSharedEnv,
)
from sb3_advcomm.envs.vec_env import AdvCommVecEnv, make_vec_env, task_of
from sb3_advcomm.envs.world import GridWorlds

_ENTRY_POINTS = {
    "coverage": "sb3_advcomm.envs.joint:CoverageEnv",
    "split_coverage": "sb3_advcomm.envs.joint:SplitCoverageEnv",
    "path_planning": "sb3_advcomm.envs.joint:PathPlanningEnv",
    "split_non_shared": "sb3_advcomm.envs.joint:SplitNonSharedEnv",
}


def register_envs() -> None:
    """Register the four tasks and their CPU-sized presets (Mini, Medium) with Gymnasium.

    No ``max_episode_steps``: the env's own ``max_steps`` rules.
    """
    for env_id, (task, preset) in REGISTERED.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=_ENTRY_POINTS[task], kwargs=dict(preset))


def parallel_env(env_id: str, **kwargs):
    """A PettingZoo ``ParallelEnv`` view of one world (see :mod:`sb3_advcomm.envs.pettingzoo`)."""
    from sb3_advcomm.envs.pettingzoo import AdvCommParallelEnv

    return AdvCommParallelEnv(env_id, **kwargs)


__all__ = [
    "DEFAULTS",
    "ENV_IDS",
    "MEDIUM_ENV_IDS",
    "MEDIUM_PRESETS",
    "MINI_ENV_IDS",
    "MINI_PRESETS",
    "REGISTERED",
    "TASKS",
    "AdvCommEnv",
    "AdvCommVecEnv",
    "CoverageEnv",
    "GridWorlds",
    "PathPlanningEnv",
    "SplitCoverageEnv",
    "SplitNonSharedEnv",
    "TaskConfig",
    "make_vec_env",
    "parallel_env",
    "register_envs",
    "task_of",
]
