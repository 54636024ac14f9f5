"""The SB3 face of the torch core: :class:`AdvCommVecEnv`'s contract, with the worlds on a torch device.

``sb3_advcomm.make_vec_env(env_id, n_envs, seed=..., device="cuda")`` builds :class:`TorchAdvCommVecEnv`:
the same ``VecEnv`` (numpy in and out, auto-reset, the same infos, the same ``state_dict`` format, so
checkpoints move between the two) backed by :class:`~sb3_advcomm.envs.torch_world.TorchGridWorlds`,
whose trajectories equal the numpy core's bit for bit. Beside the numpy API it has a tensor-level
step for a rollout that stays on the device: :meth:`TorchAdvCommVecEnv.step_tensors`, returning a
:class:`TensorStep`.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
import torch
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvStepReturn

from sb3_advcomm.envs.config import TaskConfig
from sb3_advcomm.envs.render import render_world
from sb3_advcomm.envs.spaces import action_space, observation_space
from sb3_advcomm.envs.torch_world import TorchGridWorlds
from sb3_advcomm.envs.vec_env import AdvCommVecEnv


class TensorInfos(NamedTuple):
    """What a learner needs from a step's infos, as device tensors (``k`` = number of finished worlds).

    - ``truncated`` (B,) bool: done by the time limit and not terminated (SB3's ``TimeLimit.truncated``).
    - ``finished`` (k,) int64: the done worlds, sorted (``dones.nonzero()``).
    - ``terminal_obs``: dict of (k, ...) tensors, the finished worlds' last observations before their
      reset (SB3's ``terminal_observation``), for bootstrapping truncated episodes.
    - ``episode_agent_returns`` (k, N) float32 and ``episode_lengths`` (k,) int64 of the finished episodes.
    - ``active_agents`` (N,) bool: the agents that take part (the same every step).
    """

    truncated: torch.Tensor
    finished: torch.Tensor
    terminal_obs: dict[str, torch.Tensor]
    episode_agent_returns: torch.Tensor
    episode_lengths: torch.Tensor
    active_agents: torch.Tensor


class TensorStep(NamedTuple):
    """One step of every world as device tensors (``B`` worlds, ``N`` agents).

    - ``obs``: dict ``local`` (B, N, 2, fov, fov) uint8, ``adjacency`` (B, N, N) float32, ``state``
      (B, 4, H, W) uint8 (and ``team`` with ``team_view``); finished worlds already reset (their next
      episode's first observation), as SB3's auto-reset.
    - ``reward`` (B,) float32: the sum of the agents' rewards (the ``VecEnv`` reward).
    - ``agent_rewards`` (B, N) float32.
    - ``dones`` (B,) bool: terminated or truncated.
    - ``infos``: :class:`TensorInfos`.
    """

    obs: dict[str, torch.Tensor]
    reward: torch.Tensor
    agent_rewards: torch.Tensor
    dones: torch.Tensor
    infos: TensorInfos


def to_numpy(obs: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    """A dict of tensors as numpy arrays (host copies)."""
    return {key: value.cpu().numpy() for key, value in obs.items()}


class TorchAdvCommVecEnv(AdvCommVecEnv):
    """``n_envs`` worlds of one task as tensors on ``device``; :class:`AdvCommVecEnv`'s contract, plus
    :meth:`step_tensors` / :meth:`reset_tensors` and the attribute ``device``.

    :meth:`step_tensors` bypasses wrappers: a ``VecMonitor`` around this env (``make_vec_env``'s
    default) forwards the call but does not see the episodes it ends; a device-resident rollout
    reads ``infos.episode_agent_returns`` / ``episode_lengths`` itself.
    """

    def __init__(self, config: TaskConfig, n_envs: int, team_view: bool = False, device: str | torch.device = "cpu"):
        if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
            raise ValueError(f"n_envs must be an integer >= 1, got {n_envs!r}")
        if not isinstance(team_view, (bool, np.bool_)):
            raise ValueError(f"team_view must be True or False, got {team_view!r}")
        self.config = config
        self.core = TorchGridWorlds(config, int(n_envs), device=device)
        self.device = self.core.device
        self.team_view = bool(team_view)
        self.render_mode = config.render_mode
        VecEnv.__init__(self, int(n_envs), observation_space(config, self.team_view), action_space(config))
        self._actions: np.ndarray | None = None
        self._returns = torch.zeros((self.num_envs, config.n_agents), dtype=torch.float64, device=self.device)
        self._lengths = torch.zeros(self.num_envs, dtype=torch.int64, device=self.device)
        self._active_agents = torch.as_tensor(self.core.active, device=self.device)

    # ------------------------------------------------------------------ tensor API
    def reset_tensors(self) -> dict[str, torch.Tensor]:
        """:meth:`reset` with the observations as device tensors."""
        for world, seed in enumerate(self._seeds):
            if seed is not None:
                self.core.seed(world, seed)
        self.core.reset(options=self._options)
        self._reset_seeds()
        self._reset_options()
        self._returns.zero_()
        self._lengths.zero_()
        return self.observe_tensors()

    def observe_tensors(self, worlds: np.ndarray | torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """The joint observations of ``worlds`` (default: all) as device tensors, with ``team`` if ``team_view``."""
        obs = self.core.observe(worlds)
        if self.team_view:
            obs["team"] = self.core.team_view(worlds)
        return obs

    def step_tensors(self, actions: torch.Tensor | np.ndarray, check: bool = True) -> TensorStep:
        """Step every world with ``actions`` (B, N) and auto-reset the finished ones; see :class:`TensorStep`.

        ``check=False`` skips the check that tensor actions lie in 0..4 (one flag read back from the
        device); the shape and dtype are checked always. Syncs with the device: none in path planning;
        in coverage tasks one read of which worlds finished (the host draws their next layouts).
        """
        rewards, terminated, truncated = self.core.step(actions, check_values=check)
        self._returns += rewards
        self._lengths += 1
        dones = terminated | truncated
        obs = self.observe_tensors()
        finished_host = self.core.done_worlds(dones)
        finished = torch.as_tensor(finished_host, device=self.device) if finished_host.size else None
        if finished is None:
            empty = torch.zeros(0, dtype=torch.int64, device=self.device)
            infos = TensorInfos(
                truncated=truncated,
                finished=empty,
                terminal_obs={key: value[:0] for key, value in obs.items()},
                episode_agent_returns=self._returns[:0].to(torch.float32),
                episode_lengths=self._lengths[:0].clone(),
                active_agents=self._active_agents,
            )
        else:
            infos = TensorInfos(
                truncated=truncated,
                finished=finished,
                terminal_obs={key: value[finished] for key, value in obs.items()},
                episode_agent_returns=self._returns[finished].to(torch.float32),
                episode_lengths=self._lengths[finished],
                active_agents=self._active_agents,
            )
            self._returns[finished] = 0
            self._lengths[finished] = 0
            self.core.reset(finished_host)
            fresh = self.observe_tensors(finished)
            for key in obs:
                obs[key][finished] = fresh[key]
        return TensorStep(obs, rewards.sum(dim=1), rewards, dones, infos)

    # ------------------------------------------------------------------ numpy API (SB3's VecEnv)
    def reset(self):
        return to_numpy(self.reset_tensors())

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self) -> VecEnvStepReturn:
        actions = self.core.check_actions(self._actions)  # the numpy core's checks and messages
        step = self.step_tensors(actions, check=False)
        obs = to_numpy(step.obs)
        rewards = step.agent_rewards.cpu().numpy()
        done = step.dones.cpu().numpy()
        active = self.core.active
        infos: list[dict[str, Any]] = [
            {"agent_rewards": rewards[w], "active_agents": active.copy()} for w in range(self.num_envs)
        ]
        tensor_infos = step.infos
        if tensor_infos.finished.numel():
            truncated = tensor_infos.truncated.cpu().numpy()
            terminal = to_numpy(tensor_infos.terminal_obs)
            returns = tensor_infos.episode_agent_returns.cpu().numpy()
            lengths = tensor_infos.episode_lengths.cpu().numpy()
            for k, w in enumerate(tensor_infos.finished.cpu().numpy()):
                info = infos[w]
                info["terminal_observation"] = {key: value[k] for key, value in terminal.items()}
                info["TimeLimit.truncated"] = bool(truncated[w])
                info["episode_agent_returns"] = returns[k]
                info["episode_length"] = int(lengths[k])
        return obs, rewards.sum(axis=1).astype(np.float32), done, infos

    def _observe(self, worlds: np.ndarray | None = None) -> dict[str, np.ndarray]:
        return to_numpy(self.observe_tensors(worlds))

    # ------------------------------------------------------------------ state (exact resume)
    def state_dict(self) -> dict[str, Any]:
        """:meth:`AdvCommVecEnv.state_dict`'s format (numpy arrays): loads into either env."""
        return {
            "config": self.config,
            "n_envs": self.num_envs,
            "team_view": self.team_view,
            "core": self.core.state_dict(),
            "returns": self._returns.cpu().numpy().copy(),  # a cpu tensor's .numpy() shares its memory
            "lengths": self._lengths.cpu().numpy().copy(),
            "actions": None if self._actions is None else self._actions.copy(),
            "seeds": list(self._seeds),
            "options": copy.deepcopy(self._options),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Put the worlds back in a state from either env's ``state_dict``; other worlds are a ``ValueError``."""
        self._check_saved_env(state)
        self.core.load_state_dict(state["core"])
        self._returns.copy_(torch.as_tensor(state["returns"]))
        self._lengths.copy_(torch.as_tensor(state["lengths"]))
        self._actions = None if state["actions"] is None else state["actions"].copy()
        self._seeds = list(state["seeds"])
        self._options = copy.deepcopy(state["options"])

    # ------------------------------------------------------------------ VecEnv plumbing
    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        if method_name == "render":
            host = self.core.to_numpy()
            return [render_world(host, w, *method_args, **method_kwargs) for w in self._get_indices(indices)]
        return super().env_method(method_name, *method_args, indices=indices, **method_kwargs)

    def get_images(self) -> Sequence[np.ndarray | None]:
        host = self.core.to_numpy()
        return [render_world(host, w) for w in range(self.num_envs)]


__all__ = ["TensorInfos", "TensorStep", "TorchAdvCommVecEnv", "to_numpy"]
