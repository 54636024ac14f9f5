"""``VmasVecEnv``: a VMAS scenario's batched worlds as one joint-agent SB3 ``VecEnv``.

VMAS (Bettini et al.) simulates ``num_envs`` worlds at once in torch. This adapter keeps that: one
VMAS step moves every world, links come from the agents' positions in one batched computation, and
finished worlds are reset with VMAS's own per-world reset. The joint format is the grid worlds'
(docs/envs.md): ``Dict(local=(N, D), adjacency=(N, N), state=(N * D,))``, ``MultiDiscrete([A] * N)``
actions, the summed reward, ``info["agent_rewards"]`` (N,) and ``info["active_agents"]`` (N,).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvStepReturn

from sb3_advcomm.envs.torch_vec_env import TensorInfos, TensorStep
from sb3_advcomm.extras import require
from sb3_advcomm.wrappers.joint_agent import check_idle_action, joint_config, joint_order
from sb3_advcomm.wrappers.links import cut_links


def _space_kind(space: Any) -> str:
    """``"Discrete"``, ``"Box"``, ... for a gym or gymnasium space (VMAS 1.5 still uses ``gym``)."""
    return type(space).__name__


def _check_count(name: str, value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    return int(value)


def _check_comm_range(comm_range: Any) -> float | None:
    if comm_range is None:
        return None
    if (
        isinstance(comm_range, bool)
        or not isinstance(comm_range, (int, float, np.integer, np.floating))
        or not np.isfinite(comm_range)
        or comm_range <= 0
    ):
        raise ValueError(f"comm_range must be None (every pair linked) or a finite radius > 0, got {comm_range!r}")
    return float(comm_range)


def _make_vmas(scenario: Any, **kwargs: Any) -> Any:
    """``vmas.make_env`` with a scenario keyword it does not use turned into a ``ValueError``.

    VMAS only warns about unused keywords, so a misspelt one (``share_reward`` is dispersion's,
    ``shared_reward`` discovery's) would silently run another task.
    """
    vmas = require("vmas", "envs", "VmasVecEnv")
    from vmas.simulator.scenario import BaseScenario

    if not isinstance(scenario, (str, BaseScenario)):
        raise ValueError(f"scenario must be a VMAS scenario name or a BaseScenario instance, got {scenario!r}")
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message=r"Scenario kwargs.*not used")
        try:
            return vmas.make_env(scenario, **kwargs)
        except UserWarning as error:
            raise ValueError(f"{error.args[0].split(' This will')[0]} (check the scenario's keywords)") from None


class VmasVecEnv(VecEnv):
    """The ``num_envs`` worlds of a VMAS scenario, discrete actions, in the joint-agent format.

    :param scenario: a VMAS scenario name (``"dispersion"``, ``"discovery"``, ...) or a ``BaseScenario``
    :param num_envs: worlds simulated together
    :param device: torch device of the simulation (and of the observations with ``as_tensor``)
    :param seed: VMAS's seed, applied at construction and again at the first ``reset()``
    :param comm_range: None (every pair of agents linked) or a radius: agents at most this far apart
    :param self_interested: VMAS agent names forming the self-interested role; they come first in the
        joint order, the others follow in VMAS's order
    :param max_steps: truncate episodes after this many steps (None: only the scenario ends them)
    :param inactive_agents: joint indices that take no part (the cooperative phase's empty
        self-interested slot): they stay in the worlds and play ``idle_action``, with zero
        observation, no links and no reward
    :param idle_action: the move of inactive agents (0: VMAS's "stay")
    :param disabled_comms: joint indices whose links are cut both ways
    :param disabled_sending: joint indices nobody hears
    :param disabled_receiving: joint indices that hear nobody
    :param as_tensor: return observations as torch tensors on ``device`` instead of numpy arrays
        (rewards, dones and infos stay numpy); :meth:`step_tensors` returns everything as tensors
    :param early_termination: end a world's episode when the scenario says it is done (VMAS's
        ``done()``, e.g. dispersion's food all eaten); False: only at ``max_steps``, so every episode
        has that length (what the evaluation protocol needs) and all worlds end together, reset in
        one batched call rather than one ``reset_at`` per world
    :param scenario_kwargs: the scenario's own keywords (``n_agents``, ``share_reward``, ...); one the
        scenario does not use is a ``ValueError``

    VMAS draws every world from one generator (shared by all VMAS envs of the process), so
    :meth:`seed` seeds all worlds with one seed rather than world ``i`` with ``seed + i``.
    """

    def __init__(
        self,
        scenario: Any,
        num_envs: int,
        device: str | torch.device = "cpu",
        seed: int | None = None,
        comm_range: float | None = None,
        self_interested: Sequence[str] | str = (),
        max_steps: int | None = 100,
        inactive_agents: Sequence[int] = (),
        idle_action: int = 0,
        disabled_comms: Sequence[int] = (),
        disabled_sending: Sequence[int] = (),
        disabled_receiving: Sequence[int] = (),
        as_tensor: bool = False,
        early_termination: bool = True,
        **scenario_kwargs: Any,
    ) -> None:
        num_envs = _check_count("num_envs", num_envs)
        if max_steps is not None:
            max_steps = _check_count("max_steps", max_steps)
        self.comm_range = _check_comm_range(comm_range)
        for name, flag in (("as_tensor", as_tensor), ("early_termination", early_termination)):
            if not isinstance(flag, (bool, np.bool_)):
                raise ValueError(f"{name} must be True or False, got {flag!r}")
        if not early_termination and max_steps is None:
            raise ValueError("early_termination=False needs max_steps: without either, episodes never end")
        self.as_tensor = bool(as_tensor)
        self.device = torch.device(device)
        self.env = _make_vmas(
            scenario,
            num_envs=num_envs,
            device=self.device,
            continuous_actions=False,
            seed=seed,
            max_steps=max_steps,
            dict_spaces=False,
            terminated_truncated=True,
            **scenario_kwargs,
        )
        names = [agent.name for agent in self.env.agents]
        #: VMAS agent names in joint order: the self-interested ones first.
        self.agent_ids, n_self_interested = joint_order(names, self_interested, "the scenario")
        #: ``_order[j]``: the VMAS index of joint agent ``j``; ``_joint[i]``: the joint index of VMAS agent ``i``.
        self._order = [names.index(name) for name in self.agent_ids]
        self._joint = [self.agent_ids.index(name) for name in names]
        self._agents = [self.env.agents[i] for i in self._order]
        n = len(names)
        agent_shape, n_actions = self._agent_spaces(names)
        self.config = joint_config(
            self.agent_ids,
            n_self_interested,
            max_steps,
            inactive_agents,
            disabled_comms,
            disabled_sending,
            disabled_receiving,
            early_termination,
        )
        config = self.config
        self.idle_action = check_idle_action(idle_action, n_actions)
        #: Who takes part, as a float mask over the joint order (zeroes inactive agents' rows).
        self._active_mask = torch.as_tensor(config.active, dtype=torch.float32, device=self.device)
        mask = cut_links(
            1.0 - np.eye(n, dtype=np.float32),
            config.active.astype(np.float32),
            config.disabled_comms,
            config.disabled_sending,
            config.disabled_receiving,
        )
        #: The full graph after the cuts; with a radius, the links within it are multiplied by it.
        self._mask = torch.as_tensor(mask, device=self.device)
        self.render_mode = "rgb_array"
        local = spaces.Box(-np.inf, np.inf, (n, *agent_shape), dtype=np.float32)
        observation_space = spaces.Dict(
            {
                "local": local,
                "adjacency": spaces.Box(0.0, 1.0, (n, n), dtype=np.float32),
                "state": spaces.Box(-np.inf, np.inf, (int(np.prod(local.shape)),), dtype=np.float32),
            }
        )
        super().__init__(num_envs, observation_space, spaces.MultiDiscrete([n_actions] * n))
        if seed is not None:
            self._seeds = [int(seed)] * num_envs
        self._actions: Any = None
        self._returns = torch.zeros((num_envs, n), dtype=torch.float64, device=self.device)
        #: Who takes part is the same in every step: one read-only array serves every info.
        self._all_active = config.active.copy()
        self._all_active.flags.writeable = False
        self._active_agents = torch.as_tensor(config.active, dtype=torch.bool, device=self.device)
        self._lengths = torch.zeros(num_envs, dtype=torch.int64, device=self.device)

    def _agent_spaces(self, names: list[str]) -> tuple[tuple[int, ...], int]:
        """The one observation shape and action count every agent shares; a clear error otherwise."""
        obs_spaces = dict(zip(names, self.env.observation_space, strict=True))
        act_spaces = dict(zip(names, self.env.action_space, strict=True))
        for name, space in act_spaces.items():
            if _space_kind(space) != "Discrete":
                raise ValueError(f"agent {name!r} has action space {space}: VmasVecEnv needs Discrete actions")
        counts = {name: int(space.n) for name, space in act_spaces.items()}
        if len(set(counts.values())) != 1:
            raise ValueError(f"every agent must have the same number of actions, got {counts}")
        for name, space in obs_spaces.items():
            if _space_kind(space) != "Box":
                raise ValueError(f"agent {name!r} observes {space}: VmasVecEnv needs one tensor (a Box) per agent")
        shapes = {name: tuple(space.shape) for name, space in obs_spaces.items()}
        if len(set(shapes.values())) != 1:
            raise ValueError(
                f"every agent must have the same observation size, got {shapes}; pick scenario keywords "
                "that give all agents one observation size"
            )
        return shapes[names[0]], counts[names[0]]

    @property
    def n_agents(self) -> int:
        return self.config.n_agents

    @property
    def n_self_interested(self) -> int:
        return self.config.n_self_interested

    # ------------------------------------------------------------------ the joint view
    def _links(self) -> torch.Tensor:
        """``(num_envs, N, N)`` links from the agents' current positions, cuts applied."""
        if self.comm_range is None:
            return self._mask.expand(self.num_envs, -1, -1).clone()
        positions = torch.stack([agent.state.pos for agent in self._agents], dim=1)
        # cdist is one kernel (a broadcast difference and a sum over 2 coordinates is several, slower)
        distance = torch.cdist(positions, positions, compute_mode="donot_use_mm_for_euclid_dist")
        within = distance <= self.comm_range
        return within.to(torch.float32) * self._mask

    def _joint_view(self, observations: list[torch.Tensor]) -> dict[str, torch.Tensor]:
        """VMAS's per-agent observations (VMAS order) as the joint dict of tensors."""
        local = torch.stack([observations[i] for i in self._order], dim=1).to(torch.float32)
        if not self.config.active.all():
            local = local * self._active_mask[:, None]
        return {"local": local, "adjacency": self._links(), "state": local.flatten(1).clone()}

    def _output(self, obs: dict[str, torch.Tensor]) -> dict[str, Any]:
        if self.as_tensor:
            return obs
        return {key: value.cpu().numpy() for key, value in obs.items()}

    # ------------------------------------------------------------------ tensor API
    def reset_tensors(self) -> dict[str, torch.Tensor]:
        """:meth:`reset` with the observations as tensors on ``device``."""
        if any(options for options in self._options):
            raise ValueError(f"VMAS scenarios take no reset options, got {self._options[0]!r}")
        observations = self.env.reset(seed=self._seeds[0])
        self._reset_seeds()
        self._reset_options()
        self._returns.zero_()
        self._lengths.zero_()
        return self._joint_view(observations)

    def step_tensors(self, actions: np.ndarray | torch.Tensor, check: bool = True) -> TensorStep:
        """Step every world with ``actions`` ``(num_envs, N)`` and reset the finished ones, all as tensors on
        ``device`` (the grid worlds' :class:`~sb3_advcomm.envs.torch_vec_env.TensorStep`; ``check`` is
        accepted for that interface: the shape is always checked, VMAS takes any action index).

        One read back from the device per step: which worlds finished (VMAS resets them by index).
        """
        actions = torch.as_tensor(actions, device=self.device)
        if actions.shape != (self.num_envs, self.n_agents):
            raise ValueError(
                f"actions must have shape (num_envs, N) = ({self.num_envs}, {self.n_agents}), "
                f"got {tuple(actions.shape)}"
            )
        actions = actions.long()
        if not self.config.active.all():
            actions = torch.where(self._active_mask.bool(), actions, self.idle_action)
        observations, rewards, terminated, truncated, _ = self.env.step([actions[:, j : j + 1] for j in self._joint])
        obs = self._joint_view(observations)
        agent_rewards = torch.stack([rewards[i] for i in self._order], dim=1).to(torch.float32)
        agent_rewards = agent_rewards * self._active_mask
        if not self.config.early_termination:
            terminated = torch.zeros_like(truncated)
        dones = terminated | truncated
        self._returns += agent_rewards
        self._lengths += 1
        finished = dones.nonzero().flatten()
        if finished.numel():
            terminal_obs = {key: value[finished] for key, value in obs.items()}
            episode_returns = self._returns[finished].to(torch.float32)
            episode_lengths = self._lengths[finished]
            self._returns[finished] = 0
            self._lengths[finished] = 0
            self._reset_worlds(obs, finished)
        else:
            terminal_obs = {key: value[:0] for key, value in obs.items()}
            episode_returns = self._returns[:0].to(torch.float32)
            episode_lengths = self._lengths[:0].clone()
        infos = TensorInfos(
            truncated=truncated & ~terminated,
            finished=finished,
            terminal_obs=terminal_obs,
            episode_agent_returns=episode_returns,
            episode_lengths=episode_lengths,
            active_agents=self._active_agents,
        )
        return TensorStep(obs, agent_rewards.sum(dim=1), agent_rewards, dones, infos)

    def _reset_worlds(self, obs: dict[str, torch.Tensor], finished: torch.Tensor) -> None:
        """Reset the ``finished`` worlds and put their fresh observations in ``obs`` (the others keep theirs)."""
        if finished.numel() == self.num_envs:
            self.env.reset(return_observations=False)  # one batched reset rather than num_envs of them
        else:
            for w in finished.tolist():
                self.env.reset_at(int(w), return_observations=False)
        (observations,) = self.env.get_from_scenario(
            get_observations=True, get_rewards=False, get_infos=False, get_dones=False
        )
        fresh = self._joint_view(observations)
        for key, value in obs.items():
            value[finished] = fresh[key][finished]

    # ------------------------------------------------------------------ VecEnv API
    def reset(self):
        return self._output(self.reset_tensors())

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        """Seed VMAS with ``seed`` at the next ``reset()``: one generator draws every world."""
        if seed is None:
            seed = int(np.random.randint(0, np.iinfo(np.uint32).max, dtype=np.uint32))
        self._seeds = [int(seed)] * self.num_envs
        return self._seeds

    def step_async(self, actions: np.ndarray | torch.Tensor) -> None:
        self._actions = actions

    def step_wait(self) -> VecEnvStepReturn:
        step = self.step_tensors(self._actions)
        agent_rewards = step.agent_rewards.cpu().numpy()
        done = step.dones.cpu().numpy()
        active = self._all_active  # one shared read-only array: half the per-world work of a row each
        infos: list[dict[str, Any]] = [
            {"agent_rewards": reward, "active_agents": active} for reward in list(agent_rewards)
        ]
        tensor_infos = step.infos
        if tensor_infos.finished.numel():
            time_limit = tensor_infos.truncated.cpu().numpy()
            terminal = {key: value.cpu().numpy() for key, value in tensor_infos.terminal_obs.items()}
            returns = tensor_infos.episode_agent_returns.cpu().numpy()
            lengths = tensor_infos.episode_lengths.cpu().numpy()
            for k, w in enumerate(tensor_infos.finished.cpu().numpy()):
                info = infos[w]
                info["terminal_observation"] = {key: value[k] for key, value in terminal.items()}
                info["TimeLimit.truncated"] = bool(time_limit[w])
                info["episode_agent_returns"] = returns[k]
                info["episode_length"] = int(lengths[k])
        return self._output(step.obs), agent_rewards.sum(axis=1), done, infos

    def close(self) -> None:
        viewer = getattr(self.env, "viewer", None)
        if viewer is not None:
            viewer.close()
            self.env.viewer = None

    # ------------------------------------------------------------------ VecEnv plumbing
    def _render(self, world: int, **kwargs: Any) -> np.ndarray:
        return self.env.render(mode="rgb_array", env_index=world, **kwargs)

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        value = getattr(self, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        raise AttributeError(
            f"VmasVecEnv shares one configuration across its worlds; build a new env to change {attr_name!r}"
        )

    def env_method(self, method_name: str, *method_args, indices: VecEnvIndices = None, **method_kwargs) -> list[Any]:
        if method_name != "render":
            raise AttributeError(f"env_method supports ['render'] (VMAS's rgb_array of one world), got {method_name!r}")
        if method_args:
            raise TypeError("env_method('render') takes keyword arguments only (those of VMAS's Environment.render)")
        return [self._render(w, **method_kwargs) for w in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def get_images(self) -> Sequence[np.ndarray | None]:
        return [self._render(w) for w in range(self.num_envs)]
