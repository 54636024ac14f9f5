"""The SB3 face: a ``VecEnv`` whose worlds are stepped together by the batched core."""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv, VecMonitor
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvStepReturn

from sb3_advcomm.envs.config import REGISTERED, TASK_OF_ENV_ID, TASKS, TaskConfig
from sb3_advcomm.envs.render import render_world
from sb3_advcomm.envs.spaces import action_space, observation_space
from sb3_advcomm.envs.torch_world import check_device
from sb3_advcomm.envs.world import GridWorlds, same_dynamics
from sb3_advcomm.wrappers.registry import JOINT_ENVS, make_joint_vec_env


class AdvCommVecEnv(VecEnv):
    """``n_envs`` worlds of one task in arrays; auto-resets finished worlds like ``DummyVecEnv``.

    Each info carries ``agent_rewards`` and ``active_agents``; a finished world's info also has
    ``terminal_observation``, ``TimeLimit.truncated`` and ``episode_agent_returns`` (N,).
    ``team_view`` adds the observation key ``team`` (N, fov, fov): what perfect communication would
    tell each agent (``GridWorlds.team_view``), for the informed heuristics of
    :mod:`sb3_advcomm.baselines`; no agent of the task observes it.
    """

    def __init__(self, config: TaskConfig, n_envs: int, team_view: bool = False):
        if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
            raise ValueError(f"n_envs must be an integer >= 1, got {n_envs!r}")
        if not isinstance(team_view, (bool, np.bool_)):
            raise ValueError(f"team_view must be True or False, got {team_view!r}")
        self.config = config
        self.core = GridWorlds(config, int(n_envs))
        self.team_view = bool(team_view)
        self.render_mode = config.render_mode
        super().__init__(int(n_envs), observation_space(config, self.team_view), action_space(config))
        self._actions: np.ndarray | None = None
        self._returns = np.zeros((self.num_envs, config.n_agents), dtype=np.float64)
        self._lengths = np.zeros(self.num_envs, dtype=np.int64)

    @property
    def n_agents(self) -> int:
        return self.config.n_agents

    @property
    def n_self_interested(self) -> int:
        return self.config.n_self_interested

    def reset(self):
        for world, seed in enumerate(self._seeds):
            if seed is not None:
                self.core.seed(world, seed)
        self.core.reset(options=self._options)
        self._reset_seeds()
        self._reset_options()
        self._returns[:] = 0
        self._lengths[:] = 0
        return self._observe()

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        rewards, terminated, truncated = self.core.step(self._actions)
        self._returns += rewards
        self._lengths += 1
        obs = self._observe()
        done = terminated | truncated
        active = self.core.active
        infos: list[dict[str, Any]] = [
            {"agent_rewards": rewards[w], "active_agents": active.copy()} for w in range(self.num_envs)
        ]
        finished = np.flatnonzero(done)
        if finished.size:
            for w in finished:
                info = infos[w]
                info["terminal_observation"] = {key: value[w].copy() for key, value in obs.items()}
                info["TimeLimit.truncated"] = bool(truncated[w])
                info["episode_agent_returns"] = self._returns[w].astype(np.float32)
                info["episode_length"] = int(self._lengths[w])
            self._returns[finished] = 0
            self._lengths[finished] = 0
            self.core.reset(finished)
            fresh = self._observe(finished)
            for key in obs:
                obs[key][finished] = fresh[key]
        return obs, rewards.sum(axis=1).astype(np.float32), done, infos

    def close(self) -> None:
        return None

    # ------------------------------------------------------------------ state (exact resume)
    def state_dict(self) -> dict[str, Any]:
        """The full state of the worlds (copies): the core's generators, maps in stock and arrays
        (:meth:`GridWorlds.state_dict`), the running episode returns and lengths, and the seeds and
        options waiting for the next ``reset``. ``sb3_advcomm.resume`` stores it in checkpoints."""
        return {
            "config": self.config,
            "n_envs": self.num_envs,
            "team_view": self.team_view,
            "core": self.core.state_dict(),
            "returns": self._returns.copy(),
            "lengths": self._lengths.copy(),
            "actions": None if self._actions is None else self._actions.copy(),
            "seeds": list(self._seeds),
            "options": copy.deepcopy(self._options),
        }

    def _check_saved_env(self, state: dict[str, Any]) -> None:
        """A saved env state (either core's) must be of worlds of these dynamics, count and ``team_view``."""
        if not same_dynamics(state["config"], self.config):
            raise ValueError(f"the saved worlds are {state['config']}, this env's are {self.config}")
        if state["n_envs"] != self.num_envs or state["team_view"] != self.team_view:
            raise ValueError(
                f"the saved env has {state['n_envs']} worlds and team_view={state['team_view']}, "
                f"this env {self.num_envs} and team_view={self.team_view}"
            )

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Put the worlds back in a state from :meth:`state_dict`; a state of other worlds is a ``ValueError``."""
        self._check_saved_env(state)
        self.core.load_state_dict(state["core"])
        self._returns[...] = state["returns"]
        self._lengths[...] = state["lengths"]
        self._actions = None if state["actions"] is None else state["actions"].copy()
        self._seeds = list(state["seeds"])
        self._options = copy.deepcopy(state["options"])

    def _observe(self, worlds: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The core's joint observations of ``worlds`` (default: all), with ``team`` if ``team_view``."""
        worlds = np.arange(self.num_envs) if worlds is None else worlds
        obs = self.core.observe(worlds)
        if self.team_view:
            obs["team"] = self.core.team_view(worlds)
        return obs

    # ------------------------------------------------------------------ VecEnv plumbing
    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        value = getattr(self, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError(
            f"AdvCommVecEnv shares one configuration across its worlds; build a new env to change {attr_name!r}"
        )

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        per_world = {"layout": self.core.layout, "render": lambda w: render_world(self.core, w)}
        if method_name not in per_world:
            raise AttributeError(f"env_method supports {sorted(per_world)}, got {method_name!r}")
        return [per_world[method_name](w, *method_args, **method_kwargs) for w in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [render_world(self.core, w) for w in range(self.num_envs)]


def task_of(env_id: str) -> str:
    """The task name behind a registered id (or a task name itself)."""
    if env_id in TASK_OF_ENV_ID:
        return TASK_OF_ENV_ID[env_id]
    if env_id in TASKS:
        return env_id
    if env_id in JOINT_ENVS:
        raise ValueError(f"{env_id!r} is a wrapped env (sb3_advcomm.wrappers), not one of the grid tasks {TASKS}")
    raise ValueError(
        f"env_id must be one of {sorted(REGISTERED)} (or a task name {TASKS}) or a registered wrapped env "
        f"{sorted(JOINT_ENVS)}, got {env_id!r}"
    )


def is_grid_task(env_id: str) -> bool:
    """Is ``env_id`` one of the grid tasks (a registered id or a task name), not a wrapped env?"""
    return env_id in TASK_OF_ENV_ID or env_id in TASKS


def is_joint_env_id(env_id: str) -> bool:
    """Does ``make_vec_env`` build ``env_id``: a grid task or a registered wrapped env?"""
    return env_id in REGISTERED or env_id in JOINT_ENVS


def make_config(env_id: str, **env_kwargs: Any) -> Any:
    """The validated settings of ``env_id`` (a registered id or a task name) updated by ``env_kwargs``.

    A preset id (``...Mini-v0``) starts from its preset; the caller's keywords win. For a wrapped env
    (``sb3_advcomm.wrappers.registry``) it is the ``JointConfig`` of one world built with ``env_kwargs``.
    A grid task's ``device`` (where :func:`make_vec_env` runs the worlds, not what they are) is checked
    and left out.
    """
    if env_id in JOINT_ENVS and not is_grid_task(env_id):
        env = make_joint_vec_env(env_id, 1, **env_kwargs)
        try:
            return env.get_attr("config", indices=[0])[0]
        finally:
            env.close()
    task = task_of(env_id)
    preset = REGISTERED.get(env_id, (task, {}))[1]
    env_kwargs = dict(env_kwargs)
    if env_kwargs.get("device") is not None:
        check_device(env_kwargs["device"])
    env_kwargs.pop("device", None)
    return TaskConfig.make(task, **{**preset, **env_kwargs})


def make_vec_env(
    env_id: str,
    n_envs: int = 1,
    seed: int | None = None,
    monitor: bool = True,
    team_view: bool = False,
    **env_kwargs: Any,
) -> VecEnv:
    """A batched SB3 ``VecEnv`` of ``n_envs`` worlds; world ``i`` is seeded with ``seed + i``.

    ``monitor`` wraps it in SB3's ``VecMonitor`` (episode return and length in ``info["episode"]``),
    as SB3's own ``make_vec_env`` wraps each env in ``Monitor``. ``team_view`` adds the observation
    key ``team`` (see :class:`AdvCommVecEnv`). A registered wrapped env (``sb3_advcomm.wrappers``)
    is built by its factory, seeded the same way (and gets any ``device`` keyword as its own).

    ``device`` (a keyword of the grid tasks): ``None`` (default) steps the worlds in numpy
    (:class:`AdvCommVecEnv`); ``"cpu"``, ``"cuda"``, ``"cuda:<index>"`` or ``"auto"`` on torch tensors
    there (:class:`~sb3_advcomm.envs.torch_vec_env.TorchAdvCommVecEnv`: the same contract and the
    same trajectories, plus ``step_tensors`` and the attribute ``device``).
    """
    if env_id in JOINT_ENVS and not is_grid_task(env_id):
        if team_view:
            raise ValueError(f"team_view exists for the grid tasks only; {env_id!r} is a wrapped env")
        wrapped = make_joint_vec_env(env_id, n_envs, seed, **env_kwargs)
        return VecMonitor(wrapped) if monitor else wrapped
    device = env_kwargs.pop("device", None)
    config = make_config(env_id, device=device, **env_kwargs)
    env: VecEnv
    if device is None:
        env = AdvCommVecEnv(config, n_envs, team_view)
    else:
        from sb3_advcomm.envs.torch_vec_env import TorchAdvCommVecEnv  # it imports this module

        env = TorchAdvCommVecEnv(config, n_envs, team_view, device=device)
    if seed is not None:
        env.seed(seed)
    return VecMonitor(env) if monitor else env
