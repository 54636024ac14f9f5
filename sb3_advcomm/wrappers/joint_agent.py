"""``JointAgentEnv``: any PettingZoo ``ParallelEnv`` with ``Discrete`` actions as one joint-agent Gymnasium env.

The joint format is the grid worlds' (docs/envs.md): ``Dict(local=(N, *obs_shape), adjacency=(N, N),
state=...)``, ``MultiDiscrete([A] * N)`` actions, the scalar reward the sum of the agents' rewards,
``info["agent_rewards"]`` (N,) and ``info["active_agents"]`` (N,). With it, ``MultiAgentPPO`` and the
evaluation protocol run on an env nobody here wrote.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from sb3_advcomm.wrappers.links import check_adjacency, check_agent_indices, cut_links, radius_links

#: How the wrapper links agents: ``"full"``, a radius, or a callable ``links(parallel_env) -> (N, N)``.
Links = str | float | Callable[[Any], np.ndarray]


@dataclass(frozen=True)
class JointConfig:
    """What the protocol and the learner read of a wrapped env (the grid worlds' ``TaskConfig`` fields).

    ``active`` marks the agents configured to take part (all of them: agents that leave mid-episode
    are reported per step in ``info["active_agents"]``); ``max_steps`` is the evaluation horizon.
    """

    n_agents: int
    n_self_interested: int
    max_steps: int | None
    agent_ids: tuple[str, ...]
    disabled_comms: tuple[int, ...] = ()
    disabled_sending: tuple[int, ...] = ()
    disabled_receiving: tuple[int, ...] = ()
    early_termination: bool = False
    #: Joint indices that take no part (the cooperative phase's empty self-interested slot), as the grid tasks' config.
    inactive_agents: tuple[int, ...] = ()
    active: np.ndarray = field(default=None)  # type: ignore[assignment]
    #: Active agents whose links are not cut both ways (``disabled_comms``), as the grid tasks' config.
    communicating: np.ndarray = field(default=None, repr=False, compare=False)  # type: ignore[assignment]

    def __post_init__(self) -> None:
        if self.active is None:
            active = np.ones(self.n_agents, dtype=bool)
            active[list(self.inactive_agents)] = False
            object.__setattr__(self, "active", active)
        communicating = np.asarray(self.active, dtype=bool).copy()
        communicating[list(self.disabled_comms)] = False
        object.__setattr__(self, "communicating", communicating)


def joint_order(agents: Sequence[str], self_interested: Sequence[str] | str, where: str) -> tuple[tuple[str, ...], int]:
    """The agents in joint order (the ``self_interested`` ones first, then the others in ``agents``
    order) and how many are self-interested; a name that is not an agent of ``where`` (``"the env"``,
    ``"the scenario"``) is a ``ValueError``."""
    agents = list(agents)
    chosen = [self_interested] if isinstance(self_interested, str) else list(self_interested)
    unknown = [agent for agent in chosen if agent not in agents]
    if unknown:
        raise ValueError(f"self_interested names {unknown}, which are not agents of {where}; agents are {agents}")
    first = list(dict.fromkeys(chosen))
    return tuple(first + [agent for agent in agents if agent not in first]), len(first)


def check_idle_action(idle_action: Any, n_actions: int) -> int:
    """``idle_action`` as an int if it is one of the ``n_actions`` moves, else a ``ValueError``."""
    if (
        isinstance(idle_action, bool)
        or not isinstance(idle_action, (int, np.integer))
        or not 0 <= idle_action < n_actions
    ):
        raise ValueError(f"idle_action must be an action in 0..{n_actions - 1}, got {idle_action!r}")
    return int(idle_action)


def joint_config(
    agent_ids: Sequence[str],
    n_self_interested: int,
    max_steps: int | None,
    inactive_agents: Sequence[int] = (),
    disabled_comms: Sequence[int] = (),
    disabled_sending: Sequence[int] = (),
    disabled_receiving: Sequence[int] = (),
    early_termination: bool = False,
) -> JointConfig:
    """A :class:`JointConfig` with every agent-index keyword validated (``ValueError`` naming it)."""
    n = len(agent_ids)
    inactive = check_agent_indices("inactive_agents", inactive_agents, n)
    return JointConfig(
        n_agents=n,
        n_self_interested=n_self_interested,
        max_steps=max_steps,
        agent_ids=tuple(agent_ids),
        inactive_agents=tuple(inactive),
        active=~np.isin(np.arange(n), inactive),
        disabled_comms=check_agent_indices("disabled_comms", disabled_comms, n),
        disabled_sending=check_agent_indices("disabled_sending", disabled_sending, n),
        disabled_receiving=check_agent_indices("disabled_receiving", disabled_receiving, n),
        early_termination=bool(early_termination),
    )


def _agent_spaces(env: Any, agents: Sequence[str]) -> tuple[spaces.Box, int]:
    """The one observation Box and action count every agent shares; a clear error otherwise."""
    obs_spaces = {agent: env.observation_space(agent) for agent in agents}
    act_spaces = {agent: env.action_space(agent) for agent in agents}
    for agent, space in act_spaces.items():
        if not isinstance(space, spaces.Discrete):
            raise ValueError(
                f"agent {agent!r} has action space {space}: JointAgentEnv needs Discrete actions for every agent "
                "(continuous actions are not supported; make the env with discrete actions)"
            )
    n_actions = {int(space.n) for space in act_spaces.values()}
    if len(n_actions) != 1:
        raise ValueError(
            f"every agent must have the same number of actions, got { ({a: int(s.n) for a, s in act_spaces.items()}) }"
        )
    for agent, space in obs_spaces.items():
        if not isinstance(space, spaces.Box):
            raise ValueError(f"agent {agent!r} has observation space {space}: JointAgentEnv needs a Box per agent")
    shapes = {agent: space.shape for agent, space in obs_spaces.items()}
    if len(set(shapes.values())) != 1:
        raise ValueError(
            f"every agent must have the same observation shape, got {shapes}; pad the observations "
            "(e.g. SuperSuit's pad_observations_v0) or wrap each agent to one shape"
        )
    first = obs_spaces[agents[0]]
    low = np.min([np.broadcast_to(s.low, first.shape) for s in obs_spaces.values()], axis=0)
    high = np.max([np.broadcast_to(s.high, first.shape) for s in obs_spaces.values()], axis=0)
    return spaces.Box(low.astype(np.float32), high.astype(np.float32), first.shape, dtype=np.float32), n_actions.pop()


class JointAgentEnv(gym.Env):
    """Every agent of a PettingZoo ``ParallelEnv`` in one observation, one ``Discrete`` move each.

    :param env: a PettingZoo ``ParallelEnv`` whose agents have ``Discrete`` actions and ``Box``
        observations of one shape
    :param links: ``"full"`` (every pair linked), a float radius (agents whose positions, read by
        ``positions``, are at most this far apart), or a callable ``links(env) -> (N, N)`` in joint order
    :param positions: ``positions(env) -> (N, 2)`` in ``env.possible_agents`` order (with a radius)
    :param self_interested: PettingZoo agent ids forming the self-interested role; they come first in
        the joint order, the other agents follow in ``possible_agents`` order
    :param state: the critic's global state: None (every agent's observation, flattened and
        concatenated) or a callable ``state(env) -> array``
    :param max_steps: truncate episodes after this many steps (None: the env's own ``max_cycles`` if it
        has one, else no limit); also the evaluation horizon
    :param inactive_agents: joint indices that take no part (the cooperative phase's empty
        self-interested slot): they stay in the env, always play ``idle_action``, and get zero
        observation, no links and no reward
    :param idle_action: the move of inactive agents (0: MPE's and VMAS's no-op)
    :param disabled_comms: joint indices whose links are cut both ways (the protocol's ``comms_off``)
    :param disabled_sending: joint indices nobody hears
    :param disabled_receiving: joint indices that hear nobody
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"]}

    def __init__(
        self,
        env: Any,
        *,
        links: Links = "full",
        positions: Callable[[Any], np.ndarray] | None = None,
        self_interested: Sequence[str] = (),
        state: Callable[[Any], np.ndarray] | None = None,
        max_steps: int | None = None,
        inactive_agents: Sequence[int] = (),
        idle_action: int = 0,
        disabled_comms: Sequence[int] = (),
        disabled_sending: Sequence[int] = (),
        disabled_receiving: Sequence[int] = (),
    ) -> None:
        if not hasattr(env, "possible_agents") or not hasattr(env, "step") or not hasattr(env, "reset"):
            raise ValueError(f"env must be a PettingZoo ParallelEnv (possible_agents, reset, step), got {env!r}")
        self.env = env
        possible = list(env.possible_agents)
        #: PettingZoo agent ids in joint order: the self-interested ones first.
        self.agent_ids, n_self_interested = joint_order(possible, self_interested, "the env")
        self._index = {agent: i for i, agent in enumerate(self.agent_ids)}
        self._possible_order = np.array([self._index[agent] for agent in possible])
        n = len(self.agent_ids)
        agent_space, n_actions = _agent_spaces(env, self.agent_ids)
        self._links = self._check_links(links, positions)
        self._positions = positions
        self._state = state
        if max_steps is None:
            max_steps = getattr(env, "max_cycles", getattr(getattr(env, "unwrapped", None), "max_cycles", None))
        if max_steps is not None and (isinstance(max_steps, bool) or int(max_steps) < 1):
            raise ValueError(f"max_steps must be an integer >= 1 or None, got {max_steps!r}")
        self.config = joint_config(
            self.agent_ids,
            n_self_interested,
            None if max_steps is None else int(max_steps),
            inactive_agents,
            disabled_comms,
            disabled_sending,
            disabled_receiving,
        )
        self._agent_shape = agent_space.shape
        local = spaces.Box(
            np.broadcast_to(agent_space.low, (n, *agent_space.shape)),
            np.broadcast_to(agent_space.high, (n, *agent_space.shape)),
            dtype=np.float32,
        )
        self._local = np.zeros(local.shape, dtype=np.float32)
        self._returns = np.zeros(n, dtype=np.float64)  # this episode's per-agent returns
        self._active = np.zeros(n, dtype=bool)
        self._steps = 0
        self.observation_space = spaces.Dict(
            {
                "local": local,
                "adjacency": spaces.Box(0.0, 1.0, (n, n), dtype=np.float32),
                "state": self._state_space(local),
            }
        )
        self.action_space = spaces.MultiDiscrete([n_actions] * n)
        self.idle_action = check_idle_action(idle_action, n_actions)
        self.render_mode = getattr(env, "render_mode", None)

    # ------------------------------------------------------------------ construction
    @property
    def n_agents(self) -> int:
        return self.config.n_agents

    @property
    def n_self_interested(self) -> int:
        return self.config.n_self_interested

    @staticmethod
    def _check_links(links: Links, positions: Callable[[Any], np.ndarray] | None) -> Links:
        if isinstance(links, str):
            if links != "full":
                raise ValueError(f"links must be 'full', a radius (float > 0) or a callable, got {links!r}")
            return links
        if callable(links):
            return links
        if isinstance(links, bool) or not isinstance(links, (int, float, np.integer, np.floating)) or links <= 0:
            raise ValueError(f"links must be 'full', a radius (float > 0) or a callable, got {links!r}")
        if positions is None or not callable(positions):
            raise ValueError("links given as a radius needs positions: a callable positions(env) -> (N, 2)")
        return float(links)

    def _state_space(self, local: spaces.Box) -> spaces.Box:
        if self._state is None:
            return spaces.Box(local.low.reshape(-1), local.high.reshape(-1), dtype=np.float32)
        if not callable(self._state):
            raise ValueError(
                f"state must be None (the agents' observations concatenated) or a callable, got {self._state!r}"
            )
        space = getattr(self.env, "state_space", None)
        if isinstance(space, spaces.Box):
            return spaces.Box(space.low.astype(np.float32), space.high.astype(np.float32), dtype=np.float32)
        self.env.reset()  # probe the state's shape once (no seed: the env's generator stays its own)
        probe = np.asarray(self._state(self.env), dtype=np.float32)
        return spaces.Box(-np.inf, np.inf, probe.shape, dtype=np.float32)

    # ------------------------------------------------------------------ the joint view
    def _adjacency(self) -> np.ndarray:
        n = self.n_agents
        if self._links == "full":
            links = 1.0 - np.eye(n, dtype=np.float32)
        elif callable(self._links):
            links = check_adjacency(self._links(self.env), n, "links")
        else:
            raw = np.asarray(self._positions(self.env), dtype=np.float64)  # type: ignore[misc]
            if raw.ndim != 2 or raw.shape[0] != n:
                raise ValueError(f"positions must return an array of shape (N, 2) = ({n}, 2), got {raw.shape}")
            ordered = np.empty_like(raw)
            ordered[self._possible_order] = raw
            links = radius_links(ordered, self._links)  # type: ignore[arg-type]
        config = self.config
        return cut_links(
            links,
            self._active.astype(np.float32),
            config.disabled_comms,
            config.disabled_sending,
            config.disabled_receiving,
        )

    def _observe(self, observations: dict[str, Any]) -> dict[str, np.ndarray]:
        self._local[:] = 0
        for agent, value in observations.items():
            index = self._index.get(agent)
            if index is not None and self._active[index]:
                array = np.asarray(value, dtype=np.float32)
                if array.shape != self._agent_shape:
                    raise ValueError(
                        f"agent {agent!r} observed shape {array.shape}, its space says {self._agent_shape}"
                    )
                self._local[index] = array
        if self._state is None:
            state = self._local.reshape(-1).copy()
        else:
            state = np.asarray(self._state(self.env), dtype=np.float32).reshape(self.observation_space["state"].shape)
        return {"local": self._local.copy(), "adjacency": self._adjacency(), "state": state}

    def _set_active(self) -> None:
        self._active[:] = False
        for agent in self.env.agents:
            self._active[self._index[agent]] = True
        self._active &= self.config.active

    def _info(self, rewards: np.ndarray) -> dict[str, Any]:
        return {"agent_rewards": rewards, "active_agents": self._active.copy()}

    # ------------------------------------------------------------------ gymnasium API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        observations, _ = self.env.reset(seed=seed, options=options)
        self._steps = 0
        self._returns[:] = 0
        self._set_active()
        return self._observe(observations), self._info(np.zeros(self.n_agents, dtype=np.float32))

    def step(self, action: np.ndarray):
        action = np.asarray(action)
        if action.shape != (self.n_agents,):
            raise ValueError(f"action must have shape ({self.n_agents},), one move per agent, got {action.shape}")
        if not self.action_space.contains(action.astype(np.int64)):
            raise ValueError(f"actions must lie in 0..{self.action_space.nvec[0] - 1}, got {action.tolist()}")
        live = list(self.env.agents)
        if not live:
            raise RuntimeError("the wrapped env has no live agents: call reset() before step()")
        configured = self.config.active
        observations, rewards, _terminations, truncations, _ = self.env.step(
            {
                agent: int(action[self._index[agent]]) if configured[self._index[agent]] else self.idle_action
                for agent in live
            }
        )
        if not isinstance(rewards, dict):
            raise ValueError(f"the env must return a reward per agent (a dict), got {type(rewards).__name__}")
        missing = [agent for agent in live if agent not in rewards]
        if missing:
            raise ValueError(
                f"the env returned no reward for agents {missing}: JointAgentEnv needs individual rewards, "
                "one per live agent"
            )
        agent_rewards = np.zeros(self.n_agents, dtype=np.float32)
        acted = np.zeros(self.n_agents, dtype=bool)  # who took part in this step (and is paid for it)
        for agent in live:
            agent_rewards[self._index[agent]] = float(rewards[agent])
            acted[self._index[agent]] = True
        acted &= configured
        agent_rewards *= acted
        self._steps += 1
        env_truncated = any(bool(truncations.get(agent, False)) for agent in live)
        terminated = not self.env.agents and not env_truncated  # the env ended it for everyone
        at_limit = self.config.max_steps is not None and self._steps >= self.config.max_steps
        truncated = (env_truncated or at_limit) and not terminated
        if truncated:  # the last observation is bootstrapped from: keep who was there
            self._active[:] = acted
        else:
            self._set_active()
        obs = self._observe(observations)
        info = {"agent_rewards": agent_rewards, "active_agents": acted}
        self._returns += agent_rewards
        if terminated or truncated:  # as the batched envs report it (zoo.enjoy's per-role returns)
            info["episode_agent_returns"] = self._returns.astype(np.float32)
            info["episode_length"] = self._steps
        return obs, float(agent_rewards.sum()), bool(terminated), bool(truncated), info

    def render(self) -> Any:
        return self.env.render()

    def close(self) -> None:
        self.env.close()
