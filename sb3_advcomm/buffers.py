"""Per-agent rollout buffer: Dict observations, and rewards, values, log-probabilities and advantages
of shape ``(n_steps, n_envs, N)``, with per-agent GAE and an active mask.

SB3's ``DictRolloutBuffer`` keeps one scalar reward and value per step; a multi-agent PPO needs one
per agent (TRAPS.md). Modelled on sb3-contrib's maskable buffer: the same ``add``/``get`` flow with
extra per-agent arrays. Observations keep their space's dtype (uint8 here) until the network.
"""

from __future__ import annotations

from collections.abc import Generator
from typing import NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.buffers import DictRolloutBuffer


class MultiAgentRolloutBufferSamples(NamedTuple):
    """One minibatch; per-agent fields have shape ``(batch, N)``, ``old_logits`` ``(batch, N, A)``."""

    observations: dict[str, th.Tensor]
    actions: th.Tensor
    old_values: th.Tensor
    old_log_prob: th.Tensor
    old_logits: th.Tensor
    advantages: th.Tensor
    credited_advantages: th.Tensor
    returns: th.Tensor
    active: th.Tensor


class MultiAgentRolloutBuffer(DictRolloutBuffer):
    """Rollout buffer with one reward, value, log-probability and advantage per agent.

    ``N`` and the number of actions per agent come from the ``MultiDiscrete([A] * N)`` action space.

    :param buffer_size: steps per env (``n_steps``)
    :param observation_space: the joint Dict observation space
    :param action_space: ``MultiDiscrete([A] * N)``
    :param device: torch device of the sampled minibatches
    :param gae_lambda: GAE lambda
    :param gamma: discount factor
    :param n_envs: number of parallel worlds
    """

    def __init__(
        self,
        buffer_size: int,
        observation_space: spaces.Dict,
        action_space: spaces.MultiDiscrete,
        device: th.device | str = "auto",
        gae_lambda: float = 1,
        gamma: float = 0.99,
        n_envs: int = 1,
    ) -> None:
        if not isinstance(action_space, spaces.MultiDiscrete):
            raise ValueError(f"MultiAgentRolloutBuffer needs a MultiDiscrete action space, got {action_space}")
        self.n_agents = int(action_space.nvec.shape[0])
        self.n_actions = int(action_space.nvec.max())
        super().__init__(buffer_size, observation_space, action_space, device, gae_lambda, gamma, n_envs)

    def reset(self) -> None:
        super().reset()
        shape = (self.buffer_size, self.n_envs, self.n_agents)
        for name in ("rewards", "returns", "values", "log_probs", "advantages", "credited_advantages"):
            setattr(self, name, np.zeros(shape, dtype=np.float32))
        self.active = np.ones(shape, dtype=np.float32)
        #: ``(N,)`` bool: the agents whose values (hence returns and advantages) were computed.
        self.value_agents = np.ones(self.n_agents, dtype=bool)
        self.logits = np.zeros((*shape, self.n_actions), dtype=np.float32)

    def add(  # type: ignore[override]
        self,
        obs: dict[str, np.ndarray],
        action: np.ndarray,
        reward: np.ndarray,
        episode_start: np.ndarray,
        value: th.Tensor,
        log_prob: th.Tensor,
        logits: th.Tensor,
        active: np.ndarray,
    ) -> None:
        """Store one step of every world; ``reward``, ``value``, ``log_prob``, ``active``: ``(n_envs, N)``."""
        for key in self.observations:
            array = obs[key]
            if isinstance(array, th.Tensor) and not isinstance(self.observations[key], th.Tensor):
                # an env that keeps observations as tensors (VmasVecEnv(as_tensor=True)): store them where
                # they are, so that a rollout on the learner's device never copies them to numpy
                self.observations[key] = th.zeros(self.observations[key].shape, dtype=array.dtype, device=array.device)
            self.observations[key][self.pos] = array.detach() if isinstance(array, th.Tensor) else array
        self.actions[self.pos] = np.asarray(action).reshape(self.n_envs, self.action_dim)
        self.rewards[self.pos] = reward
        self.episode_starts[self.pos] = episode_start
        self.values[self.pos] = value.detach().cpu().numpy()
        self.log_probs[self.pos] = log_prob.detach().cpu().numpy()
        self.logits[self.pos] = logits.detach().cpu().numpy()
        self.active[self.pos] = active
        self.pos += 1
        if self.pos == self.buffer_size:
            self.full = True

    def compute_returns_and_advantage(  # type: ignore[override]
        self, last_values: th.Tensor, dones: np.ndarray, value_agents: np.ndarray | None = None
    ) -> None:
        """Per-agent GAE(gamma, lambda); ``last_values``: ``(n_envs, N)``; ``dones``: ``(n_envs,)``.

        Episodes end for all agents of a world together; truncated episodes were already
        bootstrapped per agent by adding ``gamma * V^i(terminal observation)`` to the last reward.
        ``value_agents`` ``(N,)`` bool (None: all): the agents whose critics ran; the others' values,
        returns and advantages are set to zero (not available: :meth:`credit_advantages` refuses to
        read them).
        """
        per_agent_gae(
            th.from_numpy(self.rewards),
            th.from_numpy(self.values),
            th.from_numpy(self.episode_starts),
            last_values.detach().cpu(),
            th.as_tensor(np.asarray(dones)),
            self.gamma,
            self.gae_lambda,
            out=th.from_numpy(self.advantages),
        )
        self.returns = self.advantages + self.values
        every = np.ones(self.n_agents, dtype=bool)
        self.value_agents = every if value_agents is None else np.asarray(value_agents, dtype=bool)
        if not self.value_agents.all():
            for name in ("values", "advantages", "returns"):
                getattr(self, name)[..., ~self.value_agents] = 0.0

    def credit_advantages(self, weights: np.ndarray, normalization: str = "none", every_agent: bool = False) -> None:
        """Set ``credited_advantages``: agent ``j`` gets ``sum_i W[j, i] A_i`` of the raw advantages.

        Inactive agents' advantages count as zero. ``normalization`` acts once on the whole batch, with
        statistics pooled over every sample of every active agent: ``"batch"`` standardises (one mean,
        one population std floored at 1e-4: RLlib's ``StandardizeFields``), ``"scale"`` only divides by
        the pooled root mean square (a positive factor per batch: the direction of the summed gradient
        is the raw one's); anything else leaves the raw sums. With ``every_agent`` inactive agents
        count as active here (the release recipe trains the absent self-interested slot). Call after
        :meth:`compute_returns_and_advantage` and before :meth:`get`.
        """
        assert not self.generator_ready, "credit the advantages before the first get()"
        self.credited_advantages = credited_advantages(
            self.advantages, self.active, self.value_agents, weights, normalization, every_agent
        )

    def get(  # type: ignore[override]
        self, batch_size: int | None = None
    ) -> Generator[MultiAgentRolloutBufferSamples, None, None]:
        """Shuffled minibatches over all ``n_steps * n_envs`` joint samples."""
        assert self.full, "the rollout buffer is not full"
        indices = np.random.permutation(self.buffer_size * self.n_envs)
        if not self.generator_ready:
            for key, obs in self.observations.items():
                self.observations[key] = self.swap_and_flatten(obs)
            for name in (
                "actions",
                "values",
                "log_probs",
                "logits",
                "advantages",
                "credited_advantages",
                "returns",
                "active",
            ):
                setattr(self, name, self.swap_and_flatten(getattr(self, name)))
            self.generator_ready = True
        if batch_size is None:
            batch_size = self.buffer_size * self.n_envs
        start = 0
        while start < self.buffer_size * self.n_envs:
            yield self._get_samples(indices[start : start + batch_size])
            start += batch_size

    def _observation_batch(self, obs: np.ndarray | th.Tensor, batch_inds: np.ndarray) -> th.Tensor:
        """One minibatch of an observation key on the buffer's device (tensors stored on a device stay there)."""
        if isinstance(obs, th.Tensor):
            return obs[th.as_tensor(batch_inds, device=obs.device)].to(self.device)
        return self.to_torch(obs[batch_inds])

    def _get_samples(self, batch_inds: np.ndarray, env=None) -> MultiAgentRolloutBufferSamples:  # type: ignore[override]
        return MultiAgentRolloutBufferSamples(
            observations={key: self._observation_batch(obs, batch_inds) for key, obs in self.observations.items()},
            actions=self.to_torch(self.actions[batch_inds]).long(),
            old_values=self.to_torch(self.values[batch_inds]),
            old_log_prob=self.to_torch(self.log_probs[batch_inds]),
            old_logits=self.to_torch(self.logits[batch_inds]),
            advantages=self.to_torch(self.advantages[batch_inds]),
            credited_advantages=self.to_torch(self.credited_advantages[batch_inds]),
            returns=self.to_torch(self.returns[batch_inds]),
            active=self.to_torch(self.active[batch_inds]),
        )


def per_agent_gae(
    rewards: th.Tensor,
    values: th.Tensor,
    episode_starts: th.Tensor,
    last_values: th.Tensor,
    dones: th.Tensor,
    gamma: float,
    gae_lambda: float,
    out: th.Tensor,
) -> th.Tensor:
    """Per-agent GAE(gamma, lambda) into ``out`` ``(n_steps, n_envs, N)``, on whatever device the tensors are.

    ``rewards``, ``values`` ``(n_steps, n_envs, N)`` float32, ``episode_starts`` ``(n_steps, n_envs)``
    float32, ``last_values`` ``(n_envs, N)``, ``dones`` ``(n_envs,)`` (the last step's). Both rollout
    buffers call it (the host one on zero-copy views of its arrays): element-wise float32 operations
    in one fixed order, each scalar rounded to float32 as numpy rounds a Python scalar, so the result
    is the same bit for bit as SB3's numpy loop and the same on a CPU and a GPU.
    """
    n_steps = rewards.shape[0]
    last_gae = th.zeros(last_values.shape, dtype=th.float32, device=last_values.device)
    for step in reversed(range(n_steps)):
        if step == n_steps - 1:
            next_non_terminal = 1.0 - dones.to(th.float32)
            next_values = last_values
        else:
            next_non_terminal = 1.0 - episode_starts[step + 1]
            next_values = values[step + 1]
        next_non_terminal = next_non_terminal[:, None]
        delta = rewards[step] + gamma * next_values * next_non_terminal - values[step]
        last_gae = delta + gamma * gae_lambda * next_non_terminal * last_gae
        out[step] = last_gae
    return out


def check_credit_available(weights: np.ndarray, value_agents: np.ndarray) -> np.ndarray:
    """``weights`` as float32, or a ``ValueError`` if they weight an agent whose critic did not run."""
    weights = np.asarray(weights, dtype=np.float32)
    unavailable = ~np.asarray(value_agents, dtype=bool)
    if unavailable.any() and (weights[:, unavailable] != 0).any():
        raise ValueError(
            f"the credit matrix weights the advantages of agents {np.flatnonzero(unavailable).tolist()}, "
            "whose critics did not run in this rollout"
        )
    return weights


def credited_advantages(
    advantages: np.ndarray,
    active: np.ndarray,
    value_agents: np.ndarray,
    weights: np.ndarray,
    normalization: str = "none",
    every_agent: bool = False,
) -> np.ndarray:
    """``sum_i W[j, i] A_i`` per agent ``j`` of ``advantages`` ``(..., N)``, normalised as
    :meth:`MultiAgentRolloutBuffer.credit_advantages` says; float32."""
    weights = check_credit_available(weights, value_agents)
    active = np.ones_like(active) if every_agent else active
    credited = (advantages * active) @ weights.T
    mask = active > 0
    if normalization in ("batch", "scale") and mask.any():
        values = credited[mask]
        if normalization == "batch":
            credited = (credited - values.mean()) / max(float(values.std()), 1e-4)
        else:
            credited = credited / max(float(np.sqrt(np.mean(values**2))), 1e-4)
        credited = credited * active
    return credited.astype(np.float32)
