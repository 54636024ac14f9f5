"""Env ids for wrapped envs, so that ``make_vec_env``, the evaluation protocol and the zoo commands
take them by name as they take the grid tasks.

An id maps to a factory ``factory(n_envs, **kwargs) -> VecEnv`` of joint-agent envs; the keyword
arguments are the registration's defaults updated by the caller's (``env_kwargs`` in the zoo's yml or
on the command line), including the wrapper's ``inactive_agents`` and ``disabled_*`` keywords that the
protocol's conditions set. A registration may carry a hand-written ``heuristic(seed) -> Predictor``,
the driver of the protocol's ``heuristic`` condition on that id (:func:`make_joint_heuristic`).
"""

from __future__ import annotations

import functools
import inspect
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv

#: Keywords of ``JointAgentEnv`` itself; the others go to the PettingZoo env's constructor.
WRAPPER_KEYWORDS = (
    "links",
    "positions",
    "self_interested",
    "state",
    "max_steps",
    "inactive_agents",
    "idle_action",
    "disabled_comms",
    "disabled_sending",
    "disabled_receiving",
)


@dataclass(frozen=True)
class JointEnvSpec:
    """A registered wrapped env: ``factory(n_envs, **{**defaults, **kwargs}) -> VecEnv``,
    ``make_env(**kwargs) -> gym.Env`` for one world where the env has a single-world form, and
    ``heuristic(seed) -> Predictor`` where the env has a hand-written baseline."""

    factory: Callable[..., VecEnv]
    defaults: dict[str, Any] = field(default_factory=dict)
    make_env: Callable[..., gym.Env] | None = None
    heuristic: Callable[..., Any] | None = None


#: Every registered wrapped env, ``env_id -> JointEnvSpec``.
JOINT_ENVS: dict[str, JointEnvSpec] = {}


def _make_one(env_id: str, **kwargs: Any) -> gym.Env:
    """``gymnasium.make(env_id)``'s entry point: one world of a registered wrapped env."""
    spec = JOINT_ENVS[env_id]
    if spec.make_env is None:
        raise ValueError(f"{env_id!r} is batched only: build it with sb3_advcomm.make_vec_env({env_id!r}, n_envs)")
    return spec.make_env(**{**spec.defaults, **kwargs})


def register_joint_env(
    env_id: str,
    factory: Callable[..., VecEnv],
    make_env: Callable[..., gym.Env] | None = None,
    heuristic: Callable[..., Any] | None = None,
    **defaults: Any,
) -> None:
    """Register ``env_id``: ``factory(n_envs, **kwargs)`` builds ``n_envs`` worlds as one ``VecEnv``.

    The id is registered with Gymnasium too (rl_zoo3 checks it there); ``gymnasium.make`` builds one
    world with ``make_env`` where given, and says to use ``make_vec_env`` otherwise. ``heuristic``:
    ``heuristic(seed) -> Predictor``, an object with SB3's ``predict`` acting on a VecEnv batch of joint
    observations, which drives every agent in the protocol's ``heuristic`` condition; it may also take
    env keywords by name (or ``**kwargs``), which it is then given (see :func:`make_joint_heuristic`).
    """
    if not isinstance(env_id, str) or not env_id:
        raise ValueError(f"env_id must be a non-empty string, got {env_id!r}")
    if not callable(factory):
        raise ValueError(f"factory must be a callable factory(n_envs, **kwargs) -> VecEnv, got {factory!r}")
    if heuristic is not None and not callable(heuristic):
        raise ValueError(f"heuristic must be None or a callable heuristic(seed) -> Predictor, got {heuristic!r}")
    JOINT_ENVS[env_id] = JointEnvSpec(factory, dict(defaults), make_env, heuristic)
    if env_id not in gym.registry:
        gym.register(env_id, entry_point=functools.partial(_make_one, env_id))


def _split_keywords(kwargs: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(wrapper keywords, the PettingZoo env's keywords)``."""
    wrapper = {key: value for key, value in kwargs.items() if key in WRAPPER_KEYWORDS}
    return wrapper, {key: value for key, value in kwargs.items() if key not in WRAPPER_KEYWORDS}


def pettingzoo_env(make_parallel_env: Callable[..., Any]) -> Callable[..., gym.Env]:
    """``make_env(**kwargs)``: one ``JointAgentEnv`` over ``make_parallel_env(**env_kwargs)``; the
    wrapper's own keywords (:data:`WRAPPER_KEYWORDS`) are split off first."""

    def make_env(**kwargs: Any) -> gym.Env:
        from sb3_advcomm.wrappers.joint_agent import JointAgentEnv

        wrapper, env_kwargs = _split_keywords(kwargs)
        return JointAgentEnv(make_parallel_env(**env_kwargs), **wrapper)

    return make_env


def pettingzoo_factory(make_parallel_env: Callable[..., Any]) -> Callable[..., VecEnv]:
    """A factory of ``n_envs`` ``JointAgentEnv`` s over ``make_parallel_env`` in a ``DummyVecEnv``."""
    make_env = pettingzoo_env(make_parallel_env)

    def factory(n_envs: int, **kwargs: Any) -> VecEnv:
        return DummyVecEnv([functools.partial(make_env, **kwargs)] * n_envs)

    return factory


def register_pettingzoo_env(
    env_id: str,
    make_parallel_env: Callable[..., Any],
    heuristic: Callable[..., Any] | None = None,
    **defaults: Any,
) -> None:
    """Register a PettingZoo task: ``make_parallel_env(**env_kwargs)`` wrapped by ``JointAgentEnv``
    (``heuristic`` as in :func:`register_joint_env`)."""
    register_joint_env(
        env_id,
        pettingzoo_factory(make_parallel_env),
        make_env=pettingzoo_env(make_parallel_env),
        heuristic=heuristic,
        **defaults,
    )


def make_joint_vec_env(env_id: str, n_envs: int = 1, seed: int | None = None, **kwargs: Any) -> VecEnv:
    """``n_envs`` worlds of a registered wrapped env; world ``i`` is seeded ``seed + i``."""
    if env_id not in JOINT_ENVS:
        raise ValueError(f"env_id {env_id!r} is not a registered wrapped env; registered: {sorted(JOINT_ENVS)}")
    if isinstance(n_envs, bool) or not isinstance(n_envs, int) or n_envs < 1:
        raise ValueError(f"n_envs must be an integer >= 1, got {n_envs!r}")
    spec = JOINT_ENVS[env_id]
    env = spec.factory(n_envs, **{**spec.defaults, **kwargs})
    if seed is not None:
        env.seed(seed)
    return env


def has_joint_heuristic(env_id: str) -> bool:
    """Is ``env_id`` a registered wrapped env with a hand-written heuristic?"""
    spec = JOINT_ENVS.get(env_id)
    return spec is not None and spec.heuristic is not None


def _keywords_taken(function: Callable[..., Any], kwargs: dict[str, Any]) -> dict[str, Any]:
    """The entries of ``kwargs`` that ``function(seed, ...)`` takes by name (all of them where it has
    ``**kwargs``), less its first positional parameter, which the seed fills."""
    try:
        parameters = list(inspect.signature(function).parameters.values())
    except (TypeError, ValueError):  # no signature to read: the seed only
        return {}
    kind = inspect.Parameter
    positional = [p.name for p in parameters if p.kind in (kind.POSITIONAL_ONLY, kind.POSITIONAL_OR_KEYWORD)]
    seed_name = positional[0] if positional else None
    if any(p.kind is kind.VAR_KEYWORD for p in parameters):
        return {key: value for key, value in kwargs.items() if key != seed_name}
    named = {p.name for p in parameters if p.kind in (kind.POSITIONAL_OR_KEYWORD, kind.KEYWORD_ONLY)}
    return {key: value for key, value in kwargs.items() if key in named and key != seed_name}


def make_joint_heuristic(env_id: str, seed: int | None = None, **kwargs: Any) -> Any:
    """The registered heuristic of ``env_id`` seeded with ``seed``: ``heuristic(seed, **taken)``, where
    ``taken`` are the env keywords (the registration's defaults updated by ``kwargs``) its signature
    names, all of them where it has ``**kwargs`` (a heuristic that reads a layout the keywords set,
    e.g. MPE2's ``num_landmark_neighbors``). A ``ValueError`` where the id has none."""
    if env_id not in JOINT_ENVS:
        raise ValueError(f"env_id {env_id!r} is not a registered wrapped env; registered: {sorted(JOINT_ENVS)}")
    spec = JOINT_ENVS[env_id]
    if spec.heuristic is None:
        raise ValueError(
            f"{env_id!r} is a wrapped env registered without a heuristic: pass register_joint_env(..., heuristic=...)"
        )
    driver = spec.heuristic(seed, **_keywords_taken(spec.heuristic, {**spec.defaults, **kwargs}))
    if not callable(getattr(driver, "predict", None)):
        raise ValueError(f"the heuristic of {env_id!r} returned {driver!r}, which has no predict(observation, ...)")
    return driver
