"""The device-resident rollout: MultiAgentPPO's ``collect_rollouts`` with every array a tensor on the learner's device.

When the env steps its worlds as tensors on the learner's device (it has ``step_tensors`` and
``device``: the grid worlds' :class:`~sb3_advcomm.envs.torch_vec_env.TorchAdvCommVecEnv` from
``make_vec_env(..., device=...)`` and :class:`~sb3_advcomm.wrappers.vmas.VmasVecEnv`), observations,
actions, rewards, values, log-probabilities and logits go from the env step through GAE to the
minibatch loop without a numpy round trip per step: :func:`collect_rollouts_on_device` fills a
:class:`~sb3_advcomm.device_buffers.DeviceRolloutBuffer` from
:meth:`~sb3_advcomm.envs.torch_vec_env.TorchAdvCommVecEnv.step_tensors`. Any other env (numpy
grid worlds, PettingZoo, wrappers that change what the learner sees) takes the host loop,
``MultiAgentPPO.collect_rollouts``, unchanged.

It is the host loop step for step: the same policy calls in the same order (so the same draws of
torch's generator), per-agent rewards masked by the active agents (sign-clipped with
``clip_rewards``), the threat model's and the release's rewriting, the truncation bootstrap on the
terminal observations of the truncated worlds, the per-role episode records, and SB3's episode
buffer (``ep_info_buffer``) as the ``VecMonitor`` around the env would fill it (its counters are
kept in the monitor, its ``monitor.csv`` rows written). On a CPU device the learned parameters,
optimizer state and logs equal the host path's bit for bit (tests/test_device_rollouts.py): the
element-wise maths run in torch, and the few reductions whose order numpy and torch choose
differently (sums over agents in the threat models and in the monitor's summed reward, the credit
sum) run numpy's code on zero-copy views of the tensors; on a GPU their torch twins run there.

What stays on the host: the model's state between rollouts (``_last_obs``, ``_last_episode_starts``,
the running episode returns) is kept in the host path's numpy format, so checkpoints
(``sb3_advcomm.resume``) are the same on both paths (one copy of the last observation per rollout);
episode records reach ``ep_info_buffer`` and the per-role logs at the end of the rollout (one copy).
Syncs with the device per step: the env's (coverage tasks read which worlds finished; VMAS too), and,
in a step where episodes end, which of them the time limit cut. Callbacks' ``locals`` hold tensors
(``new_obs``, ``actions``, ``dones``); ``infos`` is a :class:`StepInfos`, SB3's list of per-world dicts
built only if a callback reads it (its ``tensors`` the step's
:class:`~sb3_advcomm.envs.torch_vec_env.TensorInfos`). A link-dropping defence
(``MessageDropout``, ``AblationEnsemble``) draws its masks on the host, one copy of the adjacency per
step.

``model.device_rollouts = False`` (an instance setting, not saved) sends a model back to the host loop.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecMonitor

from sb3_advcomm.buffers import MultiAgentRolloutBuffer
from sb3_advcomm.device_buffers import DeviceRolloutBuffer, on_host
from sb3_advcomm.roles import COOPERATIVE, ROLES, learning_role, role_mask
from sb3_advcomm.threats import check_threat_model, learning_rewards, release_rewards


# ---------------------------------------------------------------------------------------- which path
def _same_device(a: th.device | str, b: th.device | str) -> bool:
    a, b = th.device(a), th.device(b)
    if a.type != b.type:
        return False
    if a.type != "cuda":
        return True
    current = th.cuda.current_device() if th.cuda.is_available() else 0
    return (current if a.index is None else a.index) == (current if b.index is None else b.index)


def device_env(env: VecEnv | None, device: th.device | str) -> tuple[VecEnv, VecMonitor | None] | None:
    """The env a device-resident rollout steps and the ``VecMonitor`` whose part it plays, or None where
    ``env`` takes the host loop: it must have ``step_tensors`` and live on ``device``, wrapped at most
    by one ``VecMonitor`` without ``info_keywords`` (any other wrapper changes what the learner sees,
    and ``step_tensors`` would bypass it)."""
    if env is None:
        return None
    monitor = None
    layer = env
    while isinstance(layer, VecEnvWrapper):
        if type(layer) is not VecMonitor or monitor is not None or layer.info_keywords:
            return None
        monitor, layer = layer, layer.venv
    if not callable(getattr(type(layer), "step_tensors", None)):
        return None
    env_device = getattr(layer, "device", None)
    if env_device is None or not _same_device(env_device, device):
        return None
    return layer, monitor


def uses_device_rollouts(model: Any, env: VecEnv | None = None) -> bool:
    """Does ``model`` (a ``MultiAgentPPO``) collect its rollouts from ``env`` (default: its own) on the
    device? Yes when ``model.device_rollouts`` (default True) and :func:`device_env` accepts the env."""
    env = model.env if env is None else env
    return bool(getattr(model, "device_rollouts", True)) and device_env(env, model.device) is not None


def rollout_buffer_class(model: Any, env: VecEnv | None = None) -> type[MultiAgentRolloutBuffer]:
    """The rollout buffer class the model's rollouts from ``env`` fill."""
    return DeviceRolloutBuffer if uses_device_rollouts(model, env) else MultiAgentRolloutBuffer


def matching_rollout_buffer(model: Any, env: VecEnv, buffer: MultiAgentRolloutBuffer) -> MultiAgentRolloutBuffer:
    """``buffer`` if it is of the class :func:`rollout_buffer_class` picks for ``env``, else a new one of
    that class (set as ``model.rollout_buffer``): after ``set_env`` moved the model to another kind of env."""
    wanted = rollout_buffer_class(model, env)
    if type(buffer) is wanted:
        return buffer
    model.rollout_buffer_class = wanted
    model.rollout_buffer = wanted(
        model.n_steps,
        model.observation_space,
        model.action_space,
        device=model.device,
        gamma=model.gamma,
        gae_lambda=model.gae_lambda,
        n_envs=model.n_envs,
        **(model.rollout_buffer_kwargs or {}),
    )
    return model.rollout_buffer


# ---------------------------------------------------------------------------------------- reward maths
def learning_rewards_torch(
    threat_model: str, rewards: th.Tensor, active: th.Tensor, n_self_interested: int, malicious_reward: str = "team"
) -> th.Tensor:
    """:func:`sb3_advcomm.threats.learning_rewards` on tensors (where they are)."""
    check_threat_model(threat_model)
    if threat_model == "self_interested" or n_self_interested == 0:
        return rewards
    k = n_self_interested
    out = rewards.clone()
    first = k if malicious_reward == "team" else 0
    summed = (rewards[..., first:] * active[..., first:]).sum(dim=-1, keepdim=True)
    out[..., :k] = -summed * active[..., :k]
    return out


def release_rewards_torch(phase: str, rewards: th.Tensor, active: th.Tensor, n_self_interested: int) -> th.Tensor:
    """:func:`sb3_advcomm.threats.release_rewards` on tensors (where they are)."""
    if n_self_interested == 0:
        return rewards
    k = n_self_interested
    out = rewards.clone()
    if learning_role(phase) == COOPERATIVE:
        out[..., :k] = (rewards[..., k:] * active[..., k:]).sum(dim=-1, keepdim=True)
    else:
        out[..., k:] = (rewards[..., :k] * active[..., :k]).sum(dim=-1, keepdim=True)
    return out


def model_recipe(model: Any) -> Any:
    """The model's resolved recipe (``model.recipe``; a model whose recipe is a name resolves it)."""
    recipe = model.recipe
    return model.recipe_settings() if isinstance(recipe, str) else recipe


def model_critic_roles(model: Any) -> tuple[str, ...]:
    """The roles whose critics the model's current phase uses (what its host loop evaluates)."""
    terms = getattr(model, "_phase_terms", None)
    return tuple(terms.critic_roles) if terms is not None else tuple(model.critic_roles())


def device_learning_rewards(model: Any, rewards: th.Tensor, active: th.Tensor, recipe: Any) -> th.Tensor:
    """``MultiAgentPPO._learning_rewards`` on tensors: numpy's code on views on a CPU device (the host
    path's bits: sums over agents), the torch twins elsewhere."""
    n_si = model.policy.n_self_interested
    if on_host(rewards):
        rewards_np, active_np = rewards.numpy(), active.numpy()
        out = learning_rewards(model.threat_model, rewards_np, active_np, n_si, recipe.malicious_reward)
        if recipe.learning_rewards == "release":
            out = release_rewards(model.phase, out, active_np, n_si)
        return rewards if out is rewards_np else th.from_numpy(out)
    out_t = learning_rewards_torch(model.threat_model, rewards, active, n_si, recipe.malicious_reward)
    if recipe.learning_rewards == "release":
        out_t = release_rewards_torch(model.phase, out_t, active, n_si)
    return out_t


def summed_rewards(agent_rewards: th.Tensor) -> th.Tensor:
    """The env's summed reward ``(B,)`` from the agents' ``(B, N)``, as the numpy face sums it (numpy on
    a CPU device, for the ``VecMonitor``'s episode returns bit for bit)."""
    if on_host(agent_rewards):
        return th.from_numpy(agent_rewards.numpy().sum(axis=1))
    return agent_rewards.sum(dim=1)


def _host_copy(tensor: th.Tensor) -> np.ndarray:
    """A numpy copy of ``tensor`` (one copy: a CPU tensor's ``numpy()`` would share its memory)."""
    tensor = tensor.detach()
    return tensor.numpy().copy() if on_host(tensor) else tensor.cpu().numpy()


def _to_device(array: Any, device: th.device) -> th.Tensor:
    """An array (or tensor) as a tensor on ``device`` (a CPU tensor shares a numpy array's memory)."""
    return array.to(device) if isinstance(array, th.Tensor) else th.as_tensor(array, device=device)


# ---------------------------------------------------------------------------------------- episode records
class _Episodes:
    """The host loop's episode bookkeeping on the device: the model's running per-agent returns and
    lengths (``_ep_returns``, ``_ep_lengths``), the ``VecMonitor``'s (``episode_returns``,
    ``episode_lengths``), and the finished episodes, copied to the host once, at the end of the rollout."""

    def __init__(self, model: Any, monitor: VecMonitor | None, device: th.device) -> None:
        self.model, self.monitor, self.device = model, monitor, device
        self.returns = _to_device(model._ep_returns, device)
        self.lengths = _to_device(model._ep_lengths, device)
        if monitor is not None:
            self.monitor_returns = _to_device(monitor.episode_returns, device)
            self.monitor_lengths = _to_device(monitor.episode_lengths, device)
        #: Per step with finished episodes: the monitor's ``(returns, lengths)`` and whether SB3's
        #: loop reached ``_update_info_buffer`` for them.
        self.monitor_records: list[tuple[th.Tensor, th.Tensor, bool]] = []
        #: Per step with finished episodes: each one's per-agent returns ``(k, N)`` and length ``(k,)``.
        self.role_records: list[tuple[th.Tensor, th.Tensor]] = []

    def monitor_step(self, agent_rewards: th.Tensor, finished: th.Tensor) -> tuple[th.Tensor, th.Tensor] | None:
        """What the ``VecMonitor``'s ``step_wait`` does (inside the env step of the host loop); returns the
        finished episodes' monitor ``(returns, lengths)`` (None: no monitor or none finished)."""
        if self.monitor is None:
            return None
        self.monitor_returns += summed_rewards(agent_rewards)
        self.monitor_lengths += 1
        if not finished.numel():
            return None
        record = (self.monitor_returns[finished].clone(), self.monitor_lengths[finished].clone())
        self.monitor_records.append((*record, False))
        self.monitor.episode_count += int(finished.numel())
        self.monitor_returns[finished] = 0
        self.monitor_lengths[finished] = 0
        return record

    def learner_step(self, rewards: th.Tensor, finished: th.Tensor) -> None:
        """``_update_info_buffer`` and ``_record_episodes`` of the host loop (after the callback)."""
        if self.monitor_records and not self.monitor_records[-1][2] and finished.numel():
            returns, lengths, _ = self.monitor_records[-1]
            self.monitor_records[-1] = (returns, lengths, True)
        self.returns += rewards
        self.lengths += 1
        if finished.numel():
            self.role_records.append((self.returns[finished].clone(), self.lengths[finished].clone()))
            self.returns[finished] = 0.0
            self.lengths[finished] = 0

    def flush(self, active: np.ndarray) -> None:
        """Copy the records to the host (``ep_info_buffer``, the monitor's csv, the per-role records) and
        put the running counters back into the model and the monitor, in their host formats."""
        model, monitor = self.model, self.monitor
        if monitor is not None:
            for returns, lengths, reached in self.monitor_records:
                for ret, length in zip(returns.cpu().numpy(), lengths.cpu().numpy(), strict=True):
                    info = {"r": ret, "l": length, "t": round(time.time() - monitor.t_start, 6)}
                    if monitor.results_writer:
                        monitor.results_writer.write_row(info)
                    if reached:
                        model.ep_info_buffer.extend([info])
            _put_back(monitor, "episode_returns", self.monitor_returns)
            _put_back(monitor, "episode_lengths", self.monitor_lengths)
        n_agents, n_si = model.policy.n_agents, model.policy.n_self_interested
        members = {role: role_mask(role, n_agents, n_si) & (active > 0) for role in ROLES}
        for returns, lengths in self.role_records:
            for row, length in zip(returns.cpu().numpy(), lengths.cpu().numpy(), strict=True):
                for role in ROLES:
                    if members[role].any():
                        model._role_ep_info[role].append((float(row[members[role]].mean()), int(length)))
        _put_back(model, "_ep_returns", self.returns)
        _put_back(model, "_ep_lengths", self.lengths)
        self.monitor_records, self.role_records = [], []


def _put_back(owner: Any, name: str, tensor: th.Tensor) -> None:
    """Set ``owner.name`` (a numpy array) to ``tensor``'s values (nothing to do where they share memory)."""
    current = getattr(owner, name)
    if on_host(tensor) and isinstance(current, np.ndarray) and np.shares_memory(current, tensor.numpy()):
        return
    setattr(owner, name, tensor.detach().cpu().numpy())


class StepInfos(Sequence):
    """A step's infos as SB3's loop gives them to callbacks (``locals["infos"]``): one dict per world with
    ``agent_rewards``, ``active_agents`` and, for a finished world, ``terminal_observation``,
    ``TimeLimit.truncated``, ``episode_agent_returns``, ``episode_length`` and the monitor's ``episode``.
    Built on first read (one copy to the host then; never, if no callback reads them). ``tensors``: the
    step's :class:`~sb3_advcomm.envs.torch_vec_env.TensorInfos`, on the device."""

    def __init__(
        self, step: Any, episode: tuple[th.Tensor, th.Tensor] | None, monitor: VecMonitor | None = None
    ) -> None:
        self.tensors = step.infos
        self._step, self._episode, self._monitor = step, episode, monitor
        self._infos: list[dict[str, Any]] | None = None

    def __len__(self) -> int:
        return int(self._step.dones.shape[0])

    def __getitem__(self, index):  # type: ignore[override]
        return self._host()[index]

    def _host(self) -> list[dict[str, Any]]:
        if self._infos is None:
            tensors = self.tensors
            rewards = self._step.agent_rewards.cpu().numpy()
            active = tensors.active_agents.cpu().numpy()
            infos: list[dict[str, Any]] = [
                {"agent_rewards": rewards[w], "active_agents": active.copy()} for w in range(len(rewards))
            ]
            if tensors.finished.numel():
                truncated = tensors.truncated.cpu().numpy()
                terminal = {key: value.cpu().numpy() for key, value in tensors.terminal_obs.items()}
                returns = tensors.episode_agent_returns.cpu().numpy()
                lengths = tensors.episode_lengths.cpu().numpy()
                episode = None if self._episode is None else [x.cpu().numpy() for x in self._episode]
                for k, w in enumerate(tensors.finished.cpu().numpy()):
                    info = infos[w]
                    info["terminal_observation"] = {key: value[k] for key, value in terminal.items()}
                    info["TimeLimit.truncated"] = bool(truncated[w])
                    info["episode_agent_returns"] = returns[k]
                    info["episode_length"] = int(lengths[k])
                    if episode is not None and self._monitor is not None:
                        elapsed = round(time.time() - self._monitor.t_start, 6)
                        info["episode"] = {"r": episode[0][k], "l": episode[1][k], "t": elapsed}
            self._infos = infos
        return self._infos


# ---------------------------------------------------------------------------------------- the loop
def collect_rollouts_on_device(
    model: Any,
    env: VecEnv,
    callback: BaseCallback,
    rollout_buffer: DeviceRolloutBuffer,
    n_rollout_steps: int,
) -> bool:
    """``MultiAgentPPO.collect_rollouts`` with the env, the rollout and the buffer on the model's device.

    :param model: a ``MultiAgentPPO`` (its policy, phase, recipe, threat model and episode records)
    :param env: its env; :func:`device_env` must accept it (else ``ValueError``)
    :param callback: the ``learn`` callback
    :param rollout_buffer: a :class:`~sb3_advcomm.device_buffers.DeviceRolloutBuffer` on the model's device
    :param n_rollout_steps: steps per world
    :return: False if a callback stopped training inside the rollout (as SB3's loop)
    """
    found = device_env(env, model.device)
    if found is None:
        raise ValueError(
            f"a device-resident rollout needs an env with step_tensors on {model.device} (wrapped at most by a "
            f"VecMonitor), got {env!r}"
        )
    if not isinstance(rollout_buffer, DeviceRolloutBuffer):
        raise ValueError(f"a device-resident rollout fills a DeviceRolloutBuffer, got {type(rollout_buffer).__name__}")
    base, monitor = found
    assert model._last_obs is not None, "No previous observation was provided"
    policy, device = model.policy, model.device
    policy.set_training_mode(False)
    recipe = model_recipe(model)
    value_roles = model_critic_roles(model)
    value_agents = model.value_agent_mask(value_roles)
    value_mask = th.as_tensor(value_agents, dtype=th.float32, device=device)
    n_steps = 0
    rollout_buffer.reset()
    callback.on_rollout_start()

    last_obs = {key: _to_device(value, device) for key, value in model._last_obs.items()}
    episode_starts = _to_device(model._last_episode_starts, device)
    episodes = _Episodes(model, monitor, device)
    n_envs, n_agents = env.num_envs, policy.n_agents
    active_agents = np.ones(n_agents, dtype=bool)
    new_obs, dones = last_obs, episode_starts

    def write_back() -> None:
        model._last_obs = {key: _host_copy(value) for key, value in last_obs.items()}
        model._last_episode_starts = _host_copy(episode_starts)
        episodes.flush(active_agents)

    while n_steps < n_rollout_steps:
        last_obs = policy.training_observation(last_obs)  # type: ignore[assignment]
        with th.inference_mode():  # cheaper than no_grad; the buffer copies what it keeps
            actions, out = policy.act(last_obs, value_roles=value_roles)
        actions = actions.clone()  # an ordinary tensor: the env may keep it or change it in place
        with th.no_grad():  # no autograd bookkeeping for the env's ops (inference_mode's tensors could not be kept)
            step = base.step_tensors(actions, check=False)
            new_obs, dones, tensor_infos = step.obs, step.dones, step.infos
            finished = tensor_infos.finished
            infos = StepInfos(step, episodes.monitor_step(step.agent_rewards, finished), monitor)
        model.num_timesteps += n_envs
        callback.update_locals({**locals(), "self": model})
        if not callback.on_step():
            write_back()
            return False
        n_steps += 1
        with th.no_grad():
            active = tensor_infos.active_agents.to(th.float32).expand(n_envs, n_agents)
            if n_steps == 1:  # who takes part is the same every step: read it once
                active_agents = tensor_infos.active_agents.cpu().numpy()
            rewards = step.agent_rewards.to(th.float32)
            if model.clip_rewards:
                rewards = th.sign(rewards)
            rewards = rewards * active
            episodes.learner_step(rewards, finished)
            rewards = device_learning_rewards(model, rewards, active, recipe)
            if recipe.bootstrap_truncated and finished.numel():
                cut = tensor_infos.truncated[finished]
                truncated = finished[cut]
                if truncated.numel():
                    terminal = {key: value[cut] for key, value in tensor_infos.terminal_obs.items()}
                    with th.inference_mode():
                        values = policy.predict_values(terminal, value_roles)
                        rewards[truncated] += model.gamma * values * (active[truncated] * value_mask)
            rollout_buffer.add(last_obs, actions, rewards, episode_starts, out.values, out.log_prob, out.logits, active)
        last_obs, episode_starts = new_obs, dones

    with th.inference_mode():
        values = policy.predict_values(new_obs, value_roles)
    rollout_buffer.compute_returns_and_advantage(last_values=values, dones=dones, value_agents=value_agents)
    write_back()
    callback.update_locals({**locals(), "self": model})
    callback.on_rollout_end()
    return True


__all__ = [
    "collect_rollouts_on_device",
    "device_env",
    "learning_rewards_torch",
    "matching_rollout_buffer",
    "release_rewards_torch",
    "rollout_buffer_class",
    "uses_device_rollouts",
]
