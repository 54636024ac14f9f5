"""A per-agent rollout buffer that keeps everything as torch tensors on the learner's device.

:class:`DeviceRolloutBuffer` is :class:`~sb3_advcomm.buffers.MultiAgentRolloutBuffer` (same ``add``,
GAE, credit, ``get`` and sample layout) with its arrays on ``device``: a rollout whose env steps
there (``sb3_advcomm.device_rollouts``) stores observations, actions, rewards, values,
log-probabilities and logits without a host copy, runs GAE there and serves minibatches by
indexing there (the storage is allocated once and reused by every rollout; ``get`` picks rows of it
in the host buffer's sample order without the host buffer's flattening copy).

The maths are the host buffer's: GAE is :func:`~sb3_advcomm.buffers.per_agent_gae`, the one
function both buffers call (element-wise, so the same bits on every device). The credit sum and its
pooled statistics are reductions, whose order numpy (BLAS, pairwise sums) and torch choose
differently: on a CPU device this buffer runs the host buffer's own numpy code
(:func:`~sb3_advcomm.buffers.credited_advantages`) on zero-copy views of its tensors, so a rollout
on the CPU device trains bit for bit as the host path; on another device it runs the torch twin
:func:`credited_advantages_torch` (the same maths, another summation order: the credited
advantages agree to float32 rounding, ~1e-7 relative).

The host buffer's public arrays (``values``, ``returns``, ``active``, ``advantages``,
``credited_advantages``, ``rewards``, ``observations``, ...) read here as numpy arrays in the host
buffer's layout (``(n_steps, n_envs, ...)`` before the first ``get``, flattened world-major after
it), for the update's logs and for tests: a view of a CPU tensor where the layouts agree, else a
copy kept until the field changes. The tensors are ``buffer.tensors[name]`` and ``buffer.obs_tensors``.
"""

from __future__ import annotations

from collections.abc import Generator

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_advcomm.buffers import (
    MultiAgentRolloutBuffer,
    MultiAgentRolloutBufferSamples,
    check_credit_available,
    credited_advantages,
    per_agent_gae,
)

#: The per-agent fields ``(n_steps, n_envs, N)`` float32, then the others.
AGENT_FIELDS = ("rewards", "returns", "values", "log_probs", "advantages", "credited_advantages", "active")
#: The fields the host buffer's ``get`` flattens (and the observations).
FLATTENED = frozenset(
    {"actions", "values", "log_probs", "logits", "advantages", "credited_advantages", "returns", "active"}
)


def torch_dtype(dtype: np.dtype) -> th.dtype:
    """The torch dtype of a numpy dtype (an observation space's)."""
    return th.from_numpy(np.zeros(0, dtype=dtype)).dtype


def on_host(tensor: th.Tensor) -> bool:
    """Does ``tensor`` live in host memory (a CPU tensor: numpy can read it without a copy)?"""
    return tensor.device.type == "cpu"


def credited_advantages_torch(
    advantages: th.Tensor,
    active: th.Tensor,
    value_agents: np.ndarray,
    weights: np.ndarray,
    normalization: str = "none",
    every_agent: bool = False,
) -> th.Tensor:
    """:func:`sb3_advcomm.buffers.credited_advantages` on tensors, where they are (one read of the
    pooled mask and statistics back to the host per call, once per rollout)."""
    weights_t = th.as_tensor(check_credit_available(weights, value_agents), device=advantages.device)
    active = th.ones_like(active) if every_agent else active
    credited = (advantages * active) @ weights_t.T
    mask = active > 0
    if normalization in ("batch", "scale") and bool(mask.any()):
        values = credited[mask]
        if normalization == "batch":
            credited = (credited - values.mean()) / max(float(values.std(correction=0)), 1e-4)
        else:
            credited = credited / max(float(values.square().mean().sqrt()), 1e-4)
        credited = credited * active
    return credited.to(th.float32)


class DeviceRolloutBuffer(MultiAgentRolloutBuffer):
    """:class:`~sb3_advcomm.buffers.MultiAgentRolloutBuffer` with its arrays as tensors on ``device``.

    ``add`` takes tensors on ``device`` (observations in their space's dtype, actions ``(n_envs, N)``
    int64, ``episode_start`` ``(n_envs,)`` bool, the rest ``(n_envs, N)``); ``get`` yields the same
    minibatches as the host buffer from the same ``np.random.permutation`` draw.

    :param buffer_size: steps per env (``n_steps``)
    :param observation_space: the joint Dict observation space
    :param action_space: ``MultiDiscrete([A] * N)``
    :param device: where the tensors live (the learner's device)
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
        self.tensors: dict[str, th.Tensor] = {}
        self.obs_tensors: dict[str, th.Tensor] = {}
        self._host_copies: dict[str, np.ndarray] = {}
        super().__init__(buffer_size, observation_space, action_space, device, gae_lambda, gamma, n_envs)

    # ------------------------------------------------------------------ storage
    def reset(self) -> None:
        if not self.obs_tensors:  # allocated once; every step of a rollout overwrites what add writes
            shape = (self.buffer_size, self.n_envs)
            agents = (*shape, self.n_agents)
            device = self.device
            self.obs_tensors = {
                key: th.zeros((*shape, *obs_shape), dtype=torch_dtype(self.observation_space[key].dtype), device=device)
                for key, obs_shape in self.obs_shape.items()
            }
            self.tensors = {name: th.zeros(agents, dtype=th.float32, device=device) for name in AGENT_FIELDS}
            self.tensors["actions"] = th.zeros(agents, dtype=th.int64, device=device)
            self.tensors["logits"] = th.zeros((*agents, self.n_actions), dtype=th.float32, device=device)
            self.tensors["episode_starts"] = th.zeros(shape, dtype=th.float32, device=device)
        else:  # the fields ``add`` does not write start from zero, as the host buffer's
            for name in ("returns", "advantages"):
                self.tensors[name].zero_()
            self.tensors["credited_advantages"] = th.zeros_like(self.tensors["advantages"])
        self.value_agents = np.ones(self.n_agents, dtype=bool)
        self._host_copies = {}
        self.pos = 0
        self.full = False
        self.generator_ready = False

    def add(  # type: ignore[override]
        self,
        obs: dict[str, th.Tensor],
        action: th.Tensor,
        reward: th.Tensor,
        episode_start: th.Tensor,
        value: th.Tensor,
        log_prob: th.Tensor,
        logits: th.Tensor,
        active: th.Tensor,
    ) -> None:
        """Store one step of every world (tensors on the buffer's device; see the class docstring)."""
        pos, tensors = self.pos, self.tensors
        for key, storage in self.obs_tensors.items():
            storage[pos].copy_(obs[key])
        tensors["actions"][pos].copy_(action.view(self.n_envs, self.action_dim))
        tensors["rewards"][pos].copy_(reward)
        tensors["episode_starts"][pos].copy_(episode_start)
        tensors["values"][pos].copy_(value)
        tensors["log_probs"][pos].copy_(log_prob)
        tensors["logits"][pos].copy_(logits)
        tensors["active"][pos].copy_(active)
        self.pos += 1
        if self.pos == self.buffer_size:
            self.full = True

    # ------------------------------------------------------------------ GAE and credit
    def compute_returns_and_advantage(  # type: ignore[override]
        self, last_values: th.Tensor, dones: th.Tensor | np.ndarray, value_agents: np.ndarray | None = None
    ) -> None:
        """:meth:`MultiAgentRolloutBuffer.compute_returns_and_advantage` on the device (``dones`` ``(n_envs,)``)."""
        tensors = self.tensors
        per_agent_gae(
            tensors["rewards"],
            tensors["values"],
            tensors["episode_starts"],
            last_values.detach().to(self.device),
            th.as_tensor(dones, device=self.device),
            self.gamma,
            self.gae_lambda,
            out=tensors["advantages"],
        )
        th.add(tensors["advantages"], tensors["values"], out=tensors["returns"])
        every = np.ones(self.n_agents, dtype=bool)
        self.value_agents = every if value_agents is None else np.asarray(value_agents, dtype=bool)
        if not self.value_agents.all():
            skipped = th.as_tensor(~self.value_agents, device=self.device)
            for name in ("values", "advantages", "returns"):
                tensors[name][..., skipped] = 0.0
        self._host_copies = {}

    def credit_advantages(self, weights: np.ndarray, normalization: str = "none", every_agent: bool = False) -> None:
        """:meth:`MultiAgentRolloutBuffer.credit_advantages`: numpy's code on a CPU device (exactly the host
        buffer's result), the torch twin elsewhere (see the module docstring)."""
        assert not self.generator_ready, "credit the advantages before the first get()"
        advantages, active = self.tensors["advantages"], self.tensors["active"]
        if on_host(advantages):
            credited = th.from_numpy(
                credited_advantages(
                    advantages.numpy(), active.numpy(), self.value_agents, weights, normalization, every_agent
                )
            )
        else:
            credited = credited_advantages_torch(
                advantages, active, self.value_agents, weights, normalization, every_agent
            )
        self.tensors["credited_advantages"] = credited
        self._host_copies = {}

    # ------------------------------------------------------------------ minibatches
    def get(  # type: ignore[override]
        self, batch_size: int | None = None
    ) -> Generator[MultiAgentRolloutBufferSamples, None, None]:
        """Shuffled minibatches over all ``n_steps * n_envs`` joint samples: the host buffer's, from the
        same ``np.random.permutation`` draw of its flat (world-major) sample index ``i``, which is row
        ``(i % n_steps) * n_envs + i // n_steps`` of the step-major tensors here (no copy of the rollout)."""
        assert self.full, "the rollout buffer is not full"
        total = self.buffer_size * self.n_envs
        flat = th.as_tensor(np.random.permutation(total), device=self.device)
        rows = (flat % self.buffer_size) * self.n_envs + flat // self.buffer_size
        if not self.generator_ready:
            self.generator_ready = True
            self._host_copies = {}
        if batch_size is None:
            batch_size = total
        start = 0
        while start < total:
            yield self._get_samples(rows[start : start + batch_size])  # type: ignore[arg-type]
            start += batch_size

    def _get_samples(self, batch_inds: th.Tensor, env=None) -> MultiAgentRolloutBufferSamples:  # type: ignore[override]
        tensors = self.tensors

        def rows(tensor: th.Tensor) -> th.Tensor:
            return tensor.flatten(0, 1).index_select(0, batch_inds)

        return MultiAgentRolloutBufferSamples(
            observations={key: rows(obs) for key, obs in self.obs_tensors.items()},
            actions=rows(tensors["actions"]),
            old_values=rows(tensors["values"]),
            old_log_prob=rows(tensors["log_probs"]),
            old_logits=rows(tensors["logits"]),
            advantages=rows(tensors["advantages"]),
            credited_advantages=rows(tensors["credited_advantages"]),
            returns=rows(tensors["returns"]),
            active=rows(tensors["active"]),
        )

    # ------------------------------------------------------------------ the host buffer's arrays, read-only
    def host_array(self, name: str) -> np.ndarray:
        """The field ``name`` as the host buffer holds it: ``(n_steps, n_envs, ...)`` before the first
        ``get`` (on a CPU device a view of the tensor), ``(n_envs * n_steps, ...)`` after it (as SB3's
        ``swap_and_flatten`` leaves the host buffer's arrays; a copy). Copies are kept until the field changes."""
        is_obs = name.startswith("obs:")
        tensor = self.obs_tensors[name[4:]] if is_obs else self.tensors[name]
        flatten = self.generator_ready and (is_obs or name in FLATTENED)
        if on_host(tensor) and not flatten:
            return tensor.numpy()
        if name not in self._host_copies:
            array = tensor.cpu().numpy()
            self._host_copies[name] = self.swap_and_flatten(array) if flatten else array
        return self._host_copies[name]

    @property
    def observations(self) -> dict[str, np.ndarray]:  # type: ignore[override]
        return {key: self.host_array(f"obs:{key}") for key in self.obs_tensors}


def _host_field(name: str) -> property:
    def read(self: DeviceRolloutBuffer) -> np.ndarray:
        return self.host_array(name)

    read.__doc__ = f"``{name}`` as a numpy array (read-only here; the tensor is ``tensors[{name!r}]``)."
    return property(read)


for _name in (*AGENT_FIELDS, "actions", "logits", "episode_starts"):
    setattr(DeviceRolloutBuffer, _name, _host_field(_name))
del _name


__all__ = ["DeviceRolloutBuffer", "credited_advantages_torch", "on_host", "torch_dtype"]
