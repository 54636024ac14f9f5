"""Registered tasks nobody here wrote: MPE2 and VMAS scenarios behind env ids (``JOINT_ENVS``).

The libraries are optional (``pip install -e ".[envs]"``): each factory imports its library when an
env is built, so registering costs nothing and a missing library is a clear ``ImportError`` then.
The spread-claims and dispersion ids carry a hand-written heuristic (``sb3_advcomm.wrappers.heuristics``),
the driver of the protocol's ``heuristic`` condition there.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import VecEnv

from sb3_advcomm.extras import require
from sb3_advcomm.wrappers.heuristics import dispersion_heuristic, spread_heuristic
from sb3_advcomm.wrappers.registry import register_joint_env, register_pettingzoo_env

#: MPE2's simple_spread: N agents cover N landmarks; partial observability (``radius``) makes what
#: the others see worth hearing. The env's own rewards (``local_ratio``: collisions are local, the
#: landmark distances are shared by everyone).
MPE_SPREAD_ID = "AdvComm/MPE-SimpleSpread-v0"
#: The same world with each landmark paying the agent nearest to it (:class:`LandmarkClaims`):
#: individual rewards with contention for the landmarks, as the grid tasks' cells pay whoever covers them.
MPE_SPREAD_CLAIMS_ID = "AdvComm/MPE-SpreadClaims-v0"
#: VMAS's dispersion: N agents race for N food items, each paid for the items it eats itself.
VMAS_DISPERSION_ID = "AdvComm/VMAS-Dispersion-v0"


def mpe_positions(parallel_env: Any) -> np.ndarray:
    """Agent positions ``(N, 2)`` of an MPE2 env, in ``possible_agents`` order."""
    world = parallel_env.unwrapped.world
    by_name = {agent.name: agent.state.p_pos for agent in world.agents}
    return np.stack([by_name[name] for name in parallel_env.possible_agents])


def _mpe_spread(**kwargs: Any) -> Any:
    simple_spread_v4 = require("mpe2.simple_spread_v4", "envs", "AdvComm/MPE-SpreadClaims-v0 and MPE-SimpleSpread-v0")
    return simple_spread_v4.parallel_env(**kwargs)


def landmark_shares(agent_pos: np.ndarray, landmark_pos: np.ndarray, claim_radius: float) -> np.ndarray:
    """Per agent, what the landmarks it is nearest to pay it: each landmark pays its nearest agent
    ``max(0, 1 - d / claim_radius)`` per step (``d`` their distance; ties split it), and nobody else.
    Positions ``(N, 2)`` and ``(L, 2)``; returns ``(N,)``."""
    delta = agent_pos[:, None, :] - landmark_pos[None, :, :]
    dist = np.sqrt(np.sum(delta * delta, axis=-1))  # (N, L)
    nearest = dist == dist.min(axis=0, keepdims=True)
    pay = np.maximum(0.0, 1.0 - dist / claim_radius) * nearest / nearest.sum(axis=0, keepdims=True)
    return pay.sum(axis=1)


class LandmarkClaims:
    """A PettingZoo ``ParallelEnv`` wrapper of MPE2's simple_spread whose landmarks pay the agent
    nearest to them: agent ``i``'s reward is the env's own (``local_ratio`` 1: its collision penalty
    only) plus :func:`landmark_shares`. Dynamics, observations and spaces are MPE2's."""

    def __init__(self, env: Any, claim_radius: float = 0.5) -> None:
        if not claim_radius > 0:
            raise ValueError(f"claim_radius must be > 0, got {claim_radius!r}")
        self.env = env
        self.claim_radius = float(claim_radius)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self.env, name)

    def reset(self, seed: int | None = None, options: dict | None = None):
        return self.env.reset(seed=seed, options=options)

    def step(self, actions: dict[str, Any]):
        observations, rewards, terminations, truncations, infos = self.env.step(actions)
        world = self.env.unwrapped.world
        shares = landmark_shares(
            np.stack([agent.state.p_pos for agent in world.agents]),
            np.stack([landmark.state.p_pos for landmark in world.landmarks]),
            self.claim_radius,
        )
        paid = {agent.name: float(share) for agent, share in zip(world.agents, shares, strict=True)}
        rewards = {name: float(reward) + paid[name] for name, reward in rewards.items()}
        return observations, rewards, terminations, truncations, infos


def _mpe_spread_claims(claim_radius: float = 0.5, **kwargs: Any) -> Any:
    return LandmarkClaims(_mpe_spread(local_ratio=1.0, **kwargs), claim_radius)


def _vmas(n_envs: int, **kwargs: Any) -> VecEnv:
    from sb3_advcomm.wrappers.vmas import VmasVecEnv

    return VmasVecEnv(num_envs=n_envs, **kwargs)


#: What both MPE2 tasks share: 25 steps, a view range of 0.5, links within 1.0, agent_0 self-interested.
MPE_WORLD: dict[str, Any] = dict(
    max_cycles=25, radius=0.5, self_interested=["agent_0"], links=1.0, positions=mpe_positions
)


def register_tasks() -> None:
    """Register the external tasks (idempotent)."""
    register_pettingzoo_env(
        MPE_SPREAD_ID,
        _mpe_spread,
        N=3,
        local_ratio=0.5,
        **MPE_WORLD,
    )
    register_pettingzoo_env(
        MPE_SPREAD_CLAIMS_ID,
        _mpe_spread_claims,
        heuristic=spread_heuristic,
        N=4,
        **MPE_WORLD,
    )
    register_joint_env(
        VMAS_DISPERSION_ID,
        _vmas,
        heuristic=dispersion_heuristic,
        scenario="dispersion",
        n_agents=4,
        share_reward=False,
        max_steps=50,
        early_termination=False,  # every episode lasts max_steps (the protocol's fixed horizon)
        self_interested=["agent_0"],
        comm_range=0.6,
    )
