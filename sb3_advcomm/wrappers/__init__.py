"""Bring your own multi-agent env: PettingZoo and VMAS tasks in the joint-agent format (docs/wrappers.md).

``JointAgentEnv`` wraps a PettingZoo ``ParallelEnv``; ``VmasVecEnv`` (``sb3_advcomm.wrappers.vmas``,
needs ``vmas``) is a batched VecEnv over a VMAS scenario; ``register_joint_env`` names either so that
``make_vec_env``, the evaluation protocol and the zoo commands take it by id.
"""

from sb3_advcomm.wrappers.joint_agent import JointAgentEnv, JointConfig
from sb3_advcomm.wrappers.registry import (
    JOINT_ENVS,
    WRAPPER_KEYWORDS,
    make_joint_vec_env,
    pettingzoo_factory,
    register_joint_env,
    register_pettingzoo_env,
)
from sb3_advcomm.wrappers.tasks import MPE_SPREAD_CLAIMS_ID, MPE_SPREAD_ID, VMAS_DISPERSION_ID, register_tasks


def __getattr__(name: str):
    if name == "VmasVecEnv":  # imports vmas (an optional dependency) only when asked for
        from sb3_advcomm.wrappers.vmas import VmasVecEnv

        return VmasVecEnv
    raise AttributeError(f"module 'sb3_advcomm.wrappers' has no attribute {name!r}")


register_tasks()

__all__ = [
    "JOINT_ENVS",
    "MPE_SPREAD_CLAIMS_ID",
    "MPE_SPREAD_ID",
    "VMAS_DISPERSION_ID",
    "WRAPPER_KEYWORDS",
    "JointAgentEnv",
    "JointConfig",
    "VmasVecEnv",
    "make_joint_vec_env",
    "pettingzoo_factory",
    "register_joint_env",
    "register_pettingzoo_env",
    "register_tasks",
]
