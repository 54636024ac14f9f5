"""MultiAgentPPO: PPO with per-agent advantages, credit assignment and three training phases.

The paper's method (SPEC.md section 4) on SB3's PPO, shaped like sb3-contrib's MaskablePPO: only
``collect_rollouts`` and ``train`` change. Rollouts keep one reward, value and log-probability per
agent (``info["agent_rewards"]``), GAE runs per agent, and truncated episodes are bootstrapped per
agent (unless the recipe's ``bootstrap_truncated`` is off). The loss per agent ``j`` is PPO's
clipped surrogate with ``j``'s own ratio and the credited advantage ``sum_i W[j, i] * A_i`` of the
raw per-agent advantages (``sb3_advcomm.roles.credit_matrix``), plus value loss, entropy and
optionally a KL penalty; the per-agent terms are summed. Which credit, standardisation, value loss,
regularised agents and the rest is one config object, the recipe (``sb3_advcomm.recipes.Recipe``:
``"default"``, ``"paper"``, ``"release"`` or any of them changed piece by piece), resolved once (at
construction, load and phase change) and read as plain attributes in ``train``. The role that does
not learn in the current phase is frozen with ``requires_grad=False`` (its critic too unless the
recipe's ``freeze_critics`` is off) while the optimizer keeps every parameter. A critic the phase's
loss does not use (frozen, out of the value loss, and no credited advantage reads its agents'
advantages: ``MultiAgentPPO.critic_roles``) is not evaluated, neither in the rollout nor in the
minibatches; the learned parameters are bit for bit those of evaluating it.
"""

from __future__ import annotations

import io
import os
import pathlib
import warnings
from collections import deque
from collections.abc import Mapping
from typing import Any, ClassVar, NamedTuple, TypeVar

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3 import PPO
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.policies import BasePolicy
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.type_aliases import GymEnv, MaybeCallback, Schedule
from stable_baselines3.common.utils import explained_variance, obs_as_tensor, safe_mean
from stable_baselines3.common.vec_env import VecEnv

from sb3_advcomm.buffers import MultiAgentRolloutBuffer, MultiAgentRolloutBufferSamples
from sb3_advcomm.defences import LEGACY_DEFENCE_KEYS, as_defences, defence_value, legacy_defences
from sb3_advcomm.device_buffers import DeviceRolloutBuffer
from sb3_advcomm.device_rollouts import collect_rollouts_on_device, matching_rollout_buffer, rollout_buffer_class
from sb3_advcomm.policies import AdvCommPolicy, check_joint_spaces
from sb3_advcomm.recipes import (
    ARCHITECTURE_PIECES,
    LEGACY_PIECES,
    SELF_INTERESTED_INITS,
    Recipe,
    RecipeLike,
    as_recipe,
    legacy_recipe,
)
from sb3_advcomm.roles import (
    COOPERATIVE,
    PHASES,
    ROLES,
    SELF_INTERESTED,
    check_phase,
    credit_matrix,
    learning_role,
    role_mask,
)
from sb3_advcomm.threats import check_threat_model, learning_rewards, release_rewards

SelfMultiAgentPPO = TypeVar("SelfMultiAgentPPO", bound="MultiAgentPPO")

__all__ = ["SELF_INTERESTED_INITS", "MultiAgentPPO", "check_env_fits", "saved_recipe", "warn_if_team_of_one"]


class _PhaseTerms(NamedTuple):
    """What the current phase makes of the recipe, computed once per phase (:meth:`MultiAgentPPO.apply_freezing`):
    the ``(N, N)`` credit matrix, the ``(N,)`` mask of the agents whose value, entropy and KL terms enter
    the loss, and the roles whose critics run."""

    credit: np.ndarray
    loss_agents: np.ndarray
    critic_roles: tuple[str, ...]


class MultiAgentPPO(PPO):
    """PPO for joint-agent envs with per-agent rewards, credit assignment and phases.

    The arguments after ``env`` are keywords. Those not listed are SB3 PPO's (``learning_rate``,
    ``n_steps``, ``batch_size``, ``n_epochs``, ``gamma``, ``gae_lambda``, ``clip_range``, ``ent_coef``,
    ``stats_window_size``, ``tensorboard_log``, ``policy_kwargs``, ``verbose``, ``seed``, ``device``);
    ``batch_size`` counts joint samples (one step of one world, all agents). The paper's settings are
    in SPEC.md section 4. SB3's ``vf_coef``, ``max_grad_norm`` and ``clip_range_vf`` are pieces of the
    recipe (``recipe={"base": "default", "vf_coef": 1.0}``), and SB3's ``normalize_advantage`` is its
    ``advantage_normalization``, which acts after the credit sum.

    :param policy: ``"AdvCommPolicy"`` (or a subclass of :class:`AdvCommPolicy`)
    :param env: a joint-agent env whose ``info`` holds ``agent_rewards`` (N,) and optionally
        ``active_agents`` (N,)
    :param target_kl: SB3's early stop: an update stops (for its remaining minibatches and epochs)
        before the step of a minibatch whose ``approx_kl`` exceeds ``1.5 * target_kl``. For a joint
        policy of ``N`` agents, ``approx_kl`` is SB3's estimator ``mean((r - 1) - log r)`` taken over
        the minibatch's active agent-samples, each with its own agent's ratio ``r``: the KL of ONE
        agent's policy, on average over the agents, not the KL of the joint policy (the sum over the
        agents, about ``N`` times larger). So ``target_kl`` means per agent what it means in SB3 for
        a single policy; logged as ``train/approx_kl``. None (default): no early stop
    :param phase: the role that learns: ``"cooperative"`` (the team; typically with the
        self-interested slot inactive), ``"self_interested"`` (the team frozen) or ``"re_adapt"``
        (the team again, the self-interested agent frozen). Saved with the model;
        ``MultiAgentPPO.load(path, env=..., phase=...)`` switches it and freezing is re-applied.
    :param recipe: how the update is built (``sb3_advcomm.recipes``; docs/learner.md lists every
        piece of every recipe and whose it is): ``"default"`` (the paper's gradients with our choices
        where it is silent, plus the sender map and a copied phase-2 start), ``"paper"`` (the paper and
        nothing of ours), ``"release"`` (the authors' trainer), a :class:`~sb3_advcomm.recipes.Recipe`,
        or a mapping of pieces on top of a named one (``{"base": "paper", "advantage_normalization":
        "minibatch"}``; without ``base``: on top of ``"default"``). Validated here, saved with the model
        (``model.recipe`` is the resolved :class:`~sb3_advcomm.recipes.Recipe`); the policy takes its
        architecture pieces (``filter_bias``, ``self_interested_sender_map``) from it
    :param threat_model: what the self-interested agents learn to maximise (``sb3_advcomm.threats``):
        ``"self_interested"`` (default, the paper: their own rewards) or ``"malicious"`` (minus a
        summed reward, the recipe's ``malicious_reward``). Logs and evaluations keep the env's rewards.
    :param clip_rewards: replace every agent's reward by its sign (the release's configs asked for it,
        but its trainer read the unclipped per-agent rewards, so no recipe clips)

    ``model.skip_unused_critics`` (an instance setting, True by default, not saved): evaluate only the
    critics the phase's loss uses (:meth:`critic_roles`). Set it False on a model before ``learn`` and
    every critic runs, as before the skip existed; the learned parameters are the same bit for bit
    (tests/test_unused_critics.py).

    ``model.device_rollouts`` (an instance setting, True by default, not saved): when the env steps its
    worlds as tensors on the model's device (``make_vec_env(..., device=...)``'s grid worlds, ``VmasVecEnv``),
    rollouts stay there from the env step through GAE to the minibatches (``sb3_advcomm.device_rollouts``,
    a :class:`~sb3_advcomm.device_buffers.DeviceRolloutBuffer`); on a CPU the learned parameters are the
    host loop's bit for bit (tests/test_device_rollouts.py). Set it False before ``learn`` for the host loop.
    """

    policy_aliases: ClassVar[dict[str, type[BasePolicy]]] = {"AdvCommPolicy": AdvCommPolicy}
    policy: AdvCommPolicy
    rollout_buffer: MultiAgentRolloutBuffer
    recipe: Recipe

    def __init__(
        self,
        policy: str | type[AdvCommPolicy] = "AdvCommPolicy",
        env: GymEnv | str | None = None,
        *,
        learning_rate: float | Schedule = 3e-4,
        n_steps: int = 2048,
        batch_size: int = 64,
        n_epochs: int = 10,
        gamma: float = 0.99,
        gae_lambda: float = 0.95,
        clip_range: float | Schedule = 0.2,
        ent_coef: float = 0.0,
        target_kl: float | None = None,
        phase: str = COOPERATIVE,
        recipe: RecipeLike = "default",
        threat_model: str = "self_interested",
        clip_rewards: bool = False,
        stats_window_size: int = 100,
        tensorboard_log: str | None = None,
        policy_kwargs: dict[str, Any] | None = None,
        verbose: int = 0,
        seed: int | None = None,
        device: th.device | str = "auto",
        _init_setup_model: bool = True,
    ) -> None:
        self.phase = phase
        self.recipe = as_recipe(recipe)
        self.threat_model = threat_model
        self.clip_rewards = clip_rewards
        check_policy_kwargs(policy_kwargs)
        #: The current adaptive KL coefficient (starts at the recipe's ``kl_coef``).
        self.kl_coef_current: float | None = None
        #: Whether the self-interested role has been initialised for the self-interested phase.
        self.self_interested_initialized = False
        #: Evaluate only the critics the phase's loss uses (see the class docstring). Not saved.
        self.skip_unused_critics = True
        #: Collect rollouts on the device when the env steps there (see the class docstring). Not saved.
        self.device_rollouts = True
        self._phase_terms: _PhaseTerms | None = None
        self._role_ep_info: dict[str, deque] = {}
        self._ep_returns: np.ndarray | None = None
        self._ep_lengths: np.ndarray | None = None
        #: Set by ``sb3_advcomm.resume`` to the restored run's iteration count; the next ``learn`` that
        #: goes on counting (``reset_num_timesteps=False``) logs as the uninterrupted run would.
        self._iteration_offset: int | None = None
        #: ``(iteration offset, log_interval)`` while a resumed ``learn`` runs, else None.
        self._log_schedule: tuple[int, int | None] | None = None
        #: Set by ``sb3_advcomm.resume``: the values the restored run had recorded but not yet dumped
        #: (the last update's ``train/`` values); the next ``learn`` puts them in its logger.
        self._pending_log: dict[str, dict[str, Any]] | None = None
        super().__init__(
            policy,
            env,  # type: ignore[arg-type]
            learning_rate=learning_rate,
            n_steps=n_steps,
            batch_size=batch_size,
            n_epochs=n_epochs,
            gamma=gamma,
            gae_lambda=gae_lambda,
            clip_range=clip_range,
            clip_range_vf=None,  # the recipe's clip_range_vf, in the max form
            normalize_advantage=False,  # the recipe's advantage_normalization, after the credit sum
            ent_coef=ent_coef,
            rollout_buffer_class=MultiAgentRolloutBuffer,
            target_kl=target_kl,
            stats_window_size=stats_window_size,
            tensorboard_log=tensorboard_log,
            policy_kwargs=policy_kwargs,
            verbose=verbose,
            seed=seed,
            device=device,
            _init_setup_model=False,
        )
        # SB3's copies of two recipe pieces: the recipe is the one place that holds them.
        del self.vf_coef, self.max_grad_norm
        if _init_setup_model:
            self._setup_model()

    @property
    def _skip_unused_critics(self) -> bool:
        raise AttributeError("the class-level _skip_unused_critics is the instance setting skip_unused_critics")

    @_skip_unused_critics.setter
    def _skip_unused_critics(self, value: bool) -> None:
        raise AttributeError("the class-level _skip_unused_critics is the instance setting skip_unused_critics")

    # ------------------------------------------------------------------ setup and phases
    def _setup_model(self) -> None:
        check_phase(self.phase)
        if not isinstance(self.policy_class, type) or not issubclass(self.policy_class, AdvCommPolicy):
            raise ValueError(f"MultiAgentPPO needs an AdvCommPolicy, got {self.policy_class}")
        self._drop_saved_legacy_settings()
        self.recipe = as_recipe(self.recipe)
        check_threat_model(self.threat_model)
        if self.kl_coef_current is None:
            self.kl_coef_current = float(self.recipe.kl_coef)
        check_joint_spaces(self.observation_space, self.action_space)
        self._match_env_roles()
        self.rollout_buffer_class = rollout_buffer_class(self, self.env)  # the device's buffer for a device env
        self.clip_range_vf = None
        # The policy takes its architecture pieces from the recipe, which is not one of the model's
        # policy_kwargs (it is saved as the model's recipe): give it for the build only.
        built_with = self.policy_kwargs
        self.policy_kwargs = {**built_with, "recipe": self.recipe}
        try:
            super()._setup_model()
        finally:
            self.policy_kwargs = built_with
        self.credit_weights()  # check the credit matrix's shape now rather than at the first update
        if self.phase == SELF_INTERESTED and self.policy.n_self_interested == 0:
            raise ValueError("phase 'self_interested' needs n_self_interested >= 1 in policy_kwargs")
        warn_if_team_of_one(self.policy.n_agents, self.policy.n_self_interested)
        self.apply_freezing()

    def _drop_saved_legacy_settings(self) -> None:
        """A model saved before issue 42 (``load`` already read its recipe field by field, see
        :func:`saved_recipe`): drop its per-piece attributes, and turn the defences and architecture
        in its ``policy_kwargs`` into today's keywords (``defence``; the recipe holds the architecture).
        The old flat defence keys given from scratch are read the same way."""
        for name in (*LEGACY_PIECES, "vf_coef", "max_grad_norm"):
            if name != "clip_range_vf":
                self.__dict__.pop(name, None)
        kwargs = dict(self.policy_kwargs or {})
        for piece in ARCHITECTURE_PIECES:
            kwargs.pop(piece, None)
        flat = {key: kwargs.pop(key) for key in LEGACY_DEFENCE_KEYS if key in kwargs}
        if flat:
            kwargs["defence"] = defence_value(legacy_defences(flat))
        self.policy_kwargs = kwargs

    def _match_env_roles(self) -> None:
        """Take ``n_self_interested`` from the env when it exposes it; a mismatch is a ``ValueError``."""
        self.policy_kwargs = dict(self.policy_kwargs)
        if self.env is None:
            return
        try:
            env_value = int(self.env.get_attr("n_self_interested", indices=[0])[0])
        except (AttributeError, NotImplementedError):
            return
        given = self.policy_kwargs.get("n_self_interested")
        if given is None:
            self.policy_kwargs["n_self_interested"] = env_value
        elif given != env_value:
            raise ValueError(
                f"policy_kwargs n_self_interested={given} does not match the env's n_self_interested={env_value}: "
                "set them equal, or leave n_self_interested out of policy_kwargs to take the env's"
            )

    def credit_weights(self) -> np.ndarray:
        """The ``(N, N)`` credit matrix of the current phase (see ``sb3_advcomm.roles``)."""
        return credit_matrix(self.recipe.credit, self.phase, self.policy.n_agents, self.policy.n_self_interested)

    def value_clip_range(self) -> float | None:
        """The value clipping of the update (the recipe's ``clip_range_vf``, max form; None: none)."""
        return self.recipe.clip_range_vf

    def apply_freezing(self) -> None:
        """Freeze the role that does not learn in ``phase`` (its actor, and its critic unless the recipe's
        ``freeze_critics`` is off); unfreeze the other. With ``self_interested_slot="trained"`` nothing
        is frozen in the cooperative phase. Then what the phase makes of the recipe (credit matrix, the
        loss's agents, the critics that run) is computed once, for the updates that follow."""
        learning = learning_role(check_phase(self.phase))
        recipe = self.recipe
        for role in ROLES:
            trains = role == learning or (self.phase == COOPERATIVE and recipe.self_interested_slot == "trained")
            params = self.policy.parameters_of(role)
            n_actor = len(self.policy.parameters_of(role, critic=False))  # the critic's come last
            for index, param in enumerate(params):
                param.requires_grad_(trains or (index >= n_actor and not recipe.freeze_critics))
        self._phase_terms = _PhaseTerms(self.credit_weights(), self.loss_agent_mask(), self.critic_roles())

    def enter_phase(self) -> None:
        """Apply ``phase``: on the first entry to the self-interested phase start the self-interested
        role as the recipe's ``self_interested_init`` says (a copy of the team's actor, or of all of it,
        its encoder perturbed by ``self_interested_init_noise``), then freeze."""
        check_phase(self.phase)
        recipe = as_recipe(self.recipe)
        # The network is the one built: a recipe set in memory keeps its architecture pieces.
        built = {piece: getattr(self.policy.recipe, piece) for piece in ARCHITECTURE_PIECES}
        if any(getattr(recipe, piece) != value for piece, value in built.items()):
            recipe = recipe.replace(**built)
        self.recipe = self.policy.recipe = recipe
        if self.phase == SELF_INTERESTED and not self.self_interested_initialized:
            if recipe.self_interested_init in ("copy", "copy_actor"):
                self.policy.copy_role(COOPERATIVE, SELF_INTERESTED, critic=recipe.self_interested_init == "copy")
                if recipe.self_interested_init_noise > 0:
                    generator = th.Generator(device="cpu")
                    seed = int(th.randint(2**62, (1,)).item()) if self.seed is None else int(self.seed)
                    generator.manual_seed(seed)
                    self.policy.perturb_encoder(SELF_INTERESTED, recipe.self_interested_init_noise, generator)
            self.self_interested_initialized = True
        self.apply_freezing()

    def _setup_learn(
        self,
        total_timesteps: int,
        callback: MaybeCallback = None,
        reset_num_timesteps: bool = True,
        tb_log_name: str = "run",
        progress_bar: bool = False,
    ) -> tuple[int, BaseCallback]:
        new_episodes = reset_num_timesteps or self._last_obs is None
        self.enter_phase()
        total, callback = super()._setup_learn(
            total_timesteps, callback, reset_num_timesteps, tb_log_name, progress_bar
        )
        assert self.env is not None
        if new_episodes or self._ep_returns is None or len(self._ep_returns) != self.env.num_envs:
            self._ep_returns = np.zeros((self.env.num_envs, self.policy.n_agents))
            self._ep_lengths = np.zeros(self.env.num_envs, dtype=np.int64)
        if reset_num_timesteps or not self._role_ep_info:
            self._role_ep_info = {role: deque(maxlen=self._stats_window_size) for role in ROLES}
        pending, self._pending_log = self._pending_log, None
        if pending is not None and not reset_num_timesteps:  # a resumed run: what it had not dumped yet
            for name, values in pending.items():
                getattr(self.logger, name).update(values)
        return total, callback

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "_role_ep_info",
            "_ep_returns",
            "_ep_lengths",
            "_iteration_offset",
            "_log_schedule",
            "_pending_log",
            "_phase_terms",
            "skip_unused_critics",
            "device_rollouts",
        ]

    # ------------------------------------------------------------------ rollouts
    def _agent_rewards(self, infos: list[dict[str, Any]]) -> tuple[np.ndarray, np.ndarray]:
        """Per-agent rewards and active masks ``(n_envs, N)`` from the step infos."""
        n_agents = self.policy.n_agents
        rewards = np.zeros((len(infos), n_agents), dtype=np.float32)
        active = np.ones((len(infos), n_agents), dtype=np.float32)
        for index, info in enumerate(infos):
            if "agent_rewards" not in info:
                raise ValueError(
                    "the env's info has no 'agent_rewards': MultiAgentPPO needs every step's info to hold "
                    f"the per-agent rewards, an array of shape (N,) = ({n_agents},)"
                )
            agent_rewards = np.asarray(info["agent_rewards"], dtype=np.float32)
            if agent_rewards.shape != (n_agents,):
                raise ValueError(f"info['agent_rewards'] must have shape ({n_agents},), got {agent_rewards.shape}")
            rewards[index] = agent_rewards
            if "active_agents" in info:
                active[index] = np.asarray(info["active_agents"], dtype=np.float32)
        if self.clip_rewards:
            rewards = np.sign(rewards)
        return rewards * active, active

    def _record_episodes(self, rewards: np.ndarray, active: np.ndarray, dones: np.ndarray) -> None:
        """Accumulate per-agent returns; at an episode's end store each role's mean over its agents."""
        assert self._ep_returns is not None and self._ep_lengths is not None
        self._ep_returns += rewards
        self._ep_lengths += 1
        n_agents, n_si = self.policy.n_agents, self.policy.n_self_interested
        for index in np.flatnonzero(dones):
            for role in ROLES:
                members = role_mask(role, n_agents, n_si) & (active[index] > 0)
                if members.any():
                    self._role_ep_info[role].append(
                        (float(self._ep_returns[index, members].mean()), int(self._ep_lengths[index]))
                    )
            self._ep_returns[index] = 0.0
            self._ep_lengths[index] = 0

    def _learning_rewards(self, rewards: np.ndarray, active: np.ndarray) -> np.ndarray:
        """The rewards the learner uses, ``(n_envs, N)``: the threat model's (``sb3_advcomm.threats``),
        then, with ``learning_rewards="release"``, the release's rewriting for the phase."""
        n_si = self.policy.n_self_interested
        rewards = learning_rewards(self.threat_model, rewards, active, n_si, self.recipe.malicious_reward)
        if self.recipe.learning_rewards == "release":
            rewards = release_rewards(self.phase, rewards, active, n_si)
        return rewards

    def _bootstrap_truncated(
        self,
        rewards: np.ndarray,
        active: np.ndarray,
        dones: np.ndarray,
        infos: list[dict[str, Any]],
        value_roles: tuple[str, ...] | None = None,
    ) -> None:
        """Add ``gamma * V^i(terminal observation)`` to each agent's reward of a truncated episode
        (the agents of ``value_roles``, None: all; the others' advantages are not computed)."""
        truncated = [
            index
            for index in np.flatnonzero(dones)
            if infos[index].get("terminal_observation") is not None and infos[index].get("TimeLimit.truncated", False)
        ]
        if not truncated:
            return
        terminal = {
            key: np.stack([infos[index]["terminal_observation"][key] for index in truncated])
            for key in self.observation_space.spaces  # type: ignore[union-attr]
        }
        with th.no_grad():
            values = self.policy.predict_values(obs_as_tensor(terminal, self.device), value_roles).cpu().numpy()
        if value_roles is not None:
            active = active * self.value_agent_mask(value_roles)
        rewards[truncated] += self.gamma * values * active[truncated]

    def collect_rollouts(
        self,
        env: VecEnv,
        callback: BaseCallback,
        rollout_buffer: MultiAgentRolloutBuffer,  # type: ignore[override]
        n_rollout_steps: int,
    ) -> bool:
        """Fill the per-agent buffer with ``n_rollout_steps`` steps of every world (SB3's loop, per agent); with an
        env on the model's device, the device-resident loop (``sb3_advcomm.device_rollouts``)."""
        rollout_buffer = matching_rollout_buffer(self, env, rollout_buffer)  # the env may have changed (set_env)
        if isinstance(rollout_buffer, DeviceRolloutBuffer):
            return collect_rollouts_on_device(self, env, callback, rollout_buffer, n_rollout_steps)
        assert self._last_obs is not None, "No previous observation was provided"
        self.policy.set_training_mode(False)
        assert self._phase_terms is not None
        value_roles = self._phase_terms.critic_roles  # the critics this phase's loss uses; the others do not run
        n_steps = 0
        rollout_buffer.reset()
        callback.on_rollout_start()
        while n_steps < n_rollout_steps:
            self._last_obs = self.policy.training_observation(self._last_obs)  # type: ignore[arg-type]
            with th.no_grad():
                actions, out = self.policy.act(obs_as_tensor(self._last_obs, self.device), value_roles=value_roles)  # type: ignore[arg-type]
            actions = actions.cpu().numpy()
            new_obs, _, dones, infos = env.step(actions)
            self.num_timesteps += env.num_envs
            callback.update_locals(locals())
            if not callback.on_step():
                return False
            self._update_info_buffer(infos, dones)
            n_steps += 1
            rewards, active = self._agent_rewards(infos)
            self._record_episodes(rewards, active, dones)
            rewards = self._learning_rewards(rewards, active)
            if self.recipe.bootstrap_truncated:
                self._bootstrap_truncated(rewards, active, dones, infos, value_roles)
            rollout_buffer.add(
                self._last_obs,  # type: ignore[arg-type]
                actions,
                rewards,
                self._last_episode_starts,  # type: ignore[arg-type]
                out.values,
                out.log_prob,
                out.logits,
                active,
            )
            self._last_obs = new_obs  # type: ignore[assignment]
            self._last_episode_starts = dones
        with th.no_grad():
            values = self.policy.predict_values(obs_as_tensor(new_obs, self.device), value_roles)  # type: ignore[arg-type]
        rollout_buffer.compute_returns_and_advantage(
            last_values=values, dones=dones, value_agents=self.value_agent_mask(value_roles)
        )
        callback.update_locals(locals())
        callback.on_rollout_end()
        return True

    # ------------------------------------------------------------------ loss and update
    def critic_roles(self) -> tuple[str, ...]:
        """The roles whose critics the current phase's loss uses, in agent order.

        A role's critic is used when its parameters can change (not frozen: they learn, or Adam's
        moments move them on a zero gradient), when its agents' value terms enter the loss
        (``loss_agents``), or when some agent's credited advantage reads its agents' advantages (a
        non-zero column of the credit matrix). Only these critics run in the rollout (values for GAE
        and the truncation bootstrap) and in the minibatches; the other agents' values, returns and
        advantages are zero and read by nothing. E.g. the paper recipe evaluates only the learning
        role's critic in every phase; the release recipe (every agent in the loss, critics not
        frozen) evaluates every critic. Every critic with ``skip_unused_critics`` off.
        """
        roles = tuple(self.policy.roles)
        if not self.skip_unused_critics:
            return roles
        n_agents, n_si = self.policy.n_agents, self.policy.n_self_interested
        weights, terms = self.credit_weights(), self.loss_agent_mask()
        used = []
        for role in roles:
            members = role_mask(role, n_agents, n_si)
            if (
                bool((weights[:, members] != 0).any())
                or bool(terms[members].any())
                or any(param.requires_grad for param in self.policy.critics[role].parameters())
            ):
                used.append(role)
        return tuple(used)

    def value_agent_mask(self, roles: tuple[str, ...] | None = None) -> np.ndarray:
        """``(N,)`` bool: the agents of ``roles`` (None: :meth:`critic_roles`), whose values are computed."""
        if roles is None:
            roles = self.critic_roles()
        n_agents, n_si = self.policy.n_agents, self.policy.n_self_interested
        mask = np.zeros(n_agents, dtype=bool)
        for role in roles:
            mask |= role_mask(role, n_agents, n_si)
        return mask

    def loss_agent_mask(self) -> np.ndarray:
        """``(N,)`` bool: the agents whose value, entropy and KL terms enter the loss (recipe ``loss_agents``)."""
        n_agents = self.policy.n_agents
        if self.recipe.loss_agents == "all":
            return np.ones(n_agents, dtype=bool)
        return role_mask(learning_role(self.phase), n_agents, self.policy.n_self_interested)

    def compute_loss(
        self,
        data: MultiAgentRolloutBufferSamples,
        clip_range: float,
        clip_range_vf: float | None = None,
    ) -> tuple[th.Tensor, dict[str, Any]]:
        """The multi-agent PPO loss of one minibatch and its statistics.

        Per agent ``j``: the clipped surrogate with ``j``'s own ratio and its credited advantage
        (``data.credited_advantages``, set by the buffer's ``credit_advantages``), averaged over the
        minibatch's samples where ``j`` is active, summed over agents; plus, for the recipe's
        ``loss_agents``, the value loss, the entropy bonus and the adaptive KL penalty.

        :param data: a minibatch; per-agent fields ``(batch, N)``
        :param clip_range: the policy's clip range
        :param clip_range_vf: the value clip range (max form), or None for the plain squared error
        """
        recipe, phase_terms = self.recipe, self._phase_terms
        assert phase_terms is not None
        # Only the critics the loss uses run; the others' values are zero, as their returns in the buffer,
        # and their value terms have weight 0 (so the loss and its gradients are those of running them).
        out = self.policy.evaluate(data.observations, data.actions, value_roles=phase_terms.critic_roles)
        active = data.active if recipe.self_interested_slot == "absent" else th.ones_like(data.active)
        count = active.sum(dim=0).clamp(min=1.0)
        terms = th.as_tensor(phase_terms.loss_agents, dtype=th.float32, device=active.device)

        def agent_mean(x: th.Tensor) -> th.Tensor:
            """Mean over the minibatch of each agent's active samples: ``(batch, N) -> (N,)``."""
            return (x * active).sum(dim=0) / count

        advantages = data.credited_advantages
        if recipe.advantage_normalization == "minibatch" and len(advantages) > 1:
            mean = agent_mean(advantages)
            std = (((advantages - mean) ** 2 * active).sum(dim=0) / (count - 1).clamp(min=1.0)).sqrt()
            advantages = (advantages - mean) / (std + 1e-8)

        # Clipped surrogate with each agent's own ratio and credited advantage.
        log_ratio = out.log_prob - data.old_log_prob
        ratio = th.exp(log_ratio)
        surrogate = th.min(advantages * ratio, advantages * th.clamp(ratio, 1 - clip_range, 1 + clip_range))
        policy_loss = -agent_mean(surrogate).sum()

        # Value loss (max form when clipped), entropy bonus and KL(old || new), per agent.
        value_error = (out.values - data.returns) ** 2
        if clip_range_vf is not None:
            clipped = data.old_values + th.clamp(out.values - data.old_values, -clip_range_vf, clip_range_vf)
            value_error = th.max(value_error, (clipped - data.returns) ** 2)
        value_loss = (agent_mean(value_error) * terms).sum()
        entropy_loss = -(agent_mean(out.entropy) * terms).sum()
        old_log_p = th.log_softmax(data.old_logits, dim=-1)
        kl = (old_log_p.exp() * (old_log_p - th.log_softmax(out.logits, dim=-1))).sum(dim=-1)
        kl_per_agent = agent_mean(kl)
        loss = policy_loss + self.ent_coef * entropy_loss + recipe.vf_coef * value_loss
        if self.kl_coef_current:
            loss = loss + self.kl_coef_current * (kl_per_agent * terms).sum()

        with th.no_grad():
            n_active = active.sum().clamp(min=1.0)
            regularised = (active.sum(dim=0) > 0) & (terms > 0)
            stats = {
                "policy_loss": policy_loss.item(),
                "value_loss": value_loss.item(),
                "entropy_loss": entropy_loss.item(),
                "kl": self._kl_statistic(kl_per_agent[regularised], recipe.kl_statistic),
                "approx_kl": (((ratio - 1) - log_ratio) * active).sum().item() / n_active.item(),
                "clip_fraction": (((ratio - 1).abs() > clip_range).float() * active).sum().item() / n_active.item(),
                "entropy": agent_mean(out.entropy).cpu().numpy(),
            }
        return loss, stats

    @staticmethod
    def _kl_statistic(kl_per_agent: th.Tensor, statistic: str) -> float:
        """The adaptive coefficient's KL statistic of one minibatch from the regularised agents' batch-mean KLs."""
        if kl_per_agent.numel() == 0:
            return 0.0
        return (kl_per_agent.sum() if statistic == "sum" else kl_per_agent.mean()).item()

    def train(self) -> None:
        """Update the learning role from the per-agent rollout buffer (credit once, then the epochs)."""
        self.policy.set_training_mode(True)
        self._update_learning_rate(self.policy.optimizer)
        recipe, phase_terms = self.recipe, self._phase_terms
        assert phase_terms is not None
        if recipe.adam_eps is not None:
            for group in self.policy.optimizer.param_groups:
                if "eps" in group:
                    group["eps"] = recipe.adam_eps
        clip_range = self.clip_range(self._current_progress_remaining)  # type: ignore[operator]
        clip_range_vf = self.value_clip_range()
        self.rollout_buffer.credit_advantages(
            phase_terms.credit,
            normalization=recipe.advantage_normalization,
            every_agent=recipe.self_interested_slot == "trained",
        )
        trainable = [p for p in self.policy.parameters() if p.requires_grad]

        history: dict[str, list] = {}
        continue_training = True
        for epoch in range(self.n_epochs):
            epoch_kl = []
            for data in self.rollout_buffer.get(self.batch_size):
                loss, stats = self.compute_loss(data, clip_range, clip_range_vf)
                for key, value in stats.items():
                    history.setdefault(key, []).append(value)
                epoch_kl.append(stats["kl"])
                if self.target_kl is not None and stats["approx_kl"] > 1.5 * self.target_kl:
                    continue_training = False
                    if self.verbose >= 1:
                        print(f"Early stopping at step {epoch} due to reaching max kl: {stats['approx_kl']:.2f}")
                    break
                self.policy.optimizer.zero_grad()
                loss.backward()
                if recipe.max_grad_norm is not None:
                    th.nn.utils.clip_grad_norm_(trainable, recipe.max_grad_norm)
                self.policy.optimizer.step()
            self._n_updates += 1
            if not continue_training:
                break
        mean_kl = float(np.mean(epoch_kl)) if epoch_kl else 0.0
        if self.kl_coef_current:
            if mean_kl > 2.0 * recipe.kl_target:
                self.kl_coef_current *= 1.5
            elif mean_kl < 0.5 * recipe.kl_target:
                self.kl_coef_current *= 0.5
        self._log_train(history, mean_kl, clip_range, clip_range_vf, loss)

    def _log_train(
        self,
        history: dict[str, list],
        mean_kl: float,
        clip_range: float,
        clip_range_vf: float | None,
        loss: th.Tensor,
    ) -> None:
        buffer = self.rollout_buffer
        n_agents, n_si = self.policy.n_agents, self.policy.n_self_interested
        entropy = np.mean(history["entropy"], axis=0)
        for role in self.policy.roles:
            members = role_mask(role, n_agents, n_si)
            mask = (buffer.active[:, members] > 0).ravel()
            # a role whose critic the phase's loss does not use did not run it: nothing to log
            if mask.any() and buffer.value_agents[members].all():
                values, returns = (
                    buffer.values[:, members].ravel()[mask],
                    buffer.returns[:, members].ravel()[mask],
                )
                self.logger.record(f"train/explained_variance_{role}", float(explained_variance(values, returns)))
            self.logger.record(f"train/entropy_{role}", float(entropy[members].mean()))
        self.logger.record("train/entropy_loss", float(np.mean(history["entropy_loss"])))
        self.logger.record("train/policy_gradient_loss", float(np.mean(history["policy_loss"])))
        self.logger.record("train/value_loss", float(np.mean(history["value_loss"])))
        self.logger.record("train/approx_kl", float(np.mean(history["approx_kl"])))
        self.logger.record("train/kl", mean_kl)
        self.logger.record("train/kl_coef", self.kl_coef_current)
        self.logger.record("train/clip_fraction", float(np.mean(history["clip_fraction"])))
        self.logger.record("train/loss", loss.item())
        self.logger.record("train/phase", self.phase)
        self.logger.record("train/recipe", self.recipe.name, exclude="tensorboard")
        self.logger.record("train/phase_index", PHASES.index(self.phase))
        self.logger.record("train/n_updates", self._n_updates, exclude="tensorboard")
        self.logger.record("train/clip_range", clip_range)
        if clip_range_vf is not None:
            self.logger.record("train/clip_range_vf", clip_range_vf)

    def dump_logs(self, iteration: int = 0) -> None:
        """SB3's logs plus each role's mean episode return (mean over its agents) and length."""
        if self._log_schedule is not None:  # a resumed learn: count iterations on from the checkpoint's
            offset, log_interval = self._log_schedule
            iteration += offset
            if log_interval is None or iteration % log_interval != 0:
                return
        for role, episodes in self._role_ep_info.items():
            if episodes:
                self.logger.record(f"rollout/ep_rew_mean_{role}", safe_mean([ret for ret, _ in episodes]))
                self.logger.record(f"rollout/ep_len_mean_{role}", safe_mean([length for _, length in episodes]))
        super().dump_logs(iteration)

    def learn(
        self: SelfMultiAgentPPO,
        total_timesteps: int,
        callback: MaybeCallback = None,
        log_interval: int = 1,
        tb_log_name: str = "MultiAgentPPO",
        reset_num_timesteps: bool = True,
        progress_bar: bool = False,
        resume_from: str | os.PathLike | None = None,
    ) -> SelfMultiAgentPPO:
        """SB3's ``learn``; with ``resume_from`` it first continues an interrupted run exactly.

        :param resume_from: a checkpoint folder written by ``sb3_advcomm.resume.ResumableCheckpoint``,
            or the folder it writes into (its latest complete checkpoint is taken). This model must
            have been built with the checkpoint's settings and env (else ``ValueError`` naming what
            differs); parameters, optimizer, counters, random generators, the env's worlds and the
            state of the checkpoint callback's ``callbacks`` are restored
            (``sb3_advcomm.resume.restore``), then training goes on until ``total_timesteps`` in all,
            the total of the interrupted run (``reset_num_timesteps`` is ignored). With the same
            ``total_timesteps``, callbacks and ``log_interval`` the result is bit for bit that of the
            uninterrupted run.
        """
        if resume_from is not None:
            from sb3_advcomm.resume import restore

            restore(self, resume_from, callback)
            total_timesteps = max(int(total_timesteps) - self.num_timesteps, 0)
            reset_num_timesteps = False
        offset, self._iteration_offset = self._iteration_offset, None
        if offset is None or reset_num_timesteps:
            return super().learn(
                total_timesteps=total_timesteps,
                callback=callback,
                log_interval=log_interval,
                tb_log_name=tb_log_name,
                reset_num_timesteps=reset_num_timesteps,
                progress_bar=progress_bar,
            )
        # Resumed: SB3 counts this call's iterations from 0; dump_logs adds the offset and dumps when
        # the run's iteration count is a multiple of log_interval, as the uninterrupted run did.
        self._log_schedule = (offset, log_interval)
        try:
            return super().learn(
                total_timesteps=total_timesteps,
                callback=callback,
                log_interval=1,
                tb_log_name=tb_log_name,
                reset_num_timesteps=False,
                progress_bar=progress_bar,
            )
        finally:
            self._log_schedule = None

    # ------------------------------------------------------------------ save / load
    @classmethod
    def load(  # type: ignore[override]
        cls: type[SelfMultiAgentPPO],
        path: str | pathlib.Path | io.BufferedIOBase,
        env: GymEnv | None = None,
        device: th.device | str = "auto",
        custom_objects: dict[str, Any] | None = None,
        print_system_info: bool = False,
        force_reset: bool = True,
        **kwargs: Any,
    ) -> SelfMultiAgentPPO:
        """SB3's ``load``, checking the file and the env first, then re-applying the phase.

        ``kwargs`` (e.g. ``phase="self_interested"``) are set on the model before it is built. The
        model's recipe is the file's (:func:`saved_recipe`: a model saved before the recipe was one
        object is read field by field), unless ``recipe`` is given: a name, a ``Recipe`` or a mapping
        (without ``base``: changes to the file's recipe, e.g. ``recipe={"kl_coef": 0.5}``), which
        restarts the KL adaptation. Either way the architecture pieces (``filter_bias``,
        ``self_interested_sender_map``) stay the file's: the network is the one saved. A file that is
        not a MultiAgentPPO checkpoint, an env with another agent count or other spaces, a recipe piece
        given as its own keyword, or a saved recipe that cannot be read, raises ``ValueError``.
        """
        legacy = [key for key in kwargs if key in LEGACY_PIECES]
        if legacy:
            raise ValueError(
                f"{legacy[0]} is a piece of the recipe: load(..., recipe={{{legacy[0]!r}: ...}}) changes it on top of "
                "the file's recipe"
            )
        data = _read_checkpoint(path, custom_objects)
        if env is not None:
            _check_env_fits(data, env)
        saved = saved_recipe(data)
        switched = "recipe" in kwargs
        if switched:
            wanted = kwargs["recipe"]
            if isinstance(wanted, Mapping) and "base" not in wanted:
                recipe = saved.replace(**wanted)
            else:
                recipe = as_recipe(wanted)
            kwargs["recipe"] = recipe.replace(**{piece: getattr(saved, piece) for piece in ARCHITECTURE_PIECES})
        else:
            kwargs["recipe"] = saved
        if hasattr(path, "seek"):
            path.seek(0)  # type: ignore[union-attr]
        model = super().load(
            path,
            env=env,
            device=device,
            custom_objects=custom_objects,
            print_system_info=print_system_info,
            force_reset=force_reset,
            **kwargs,
        )
        if switched:  # a new initial coefficient restarts the adaptation
            model.kl_coef_current = float(model.recipe.kl_coef)
        model.enter_phase()
        return model


def warn_if_team_of_one(n_agents: int, n_self_interested: int) -> None:
    """Warn when the cooperative team is one agent: its channel has nobody to talk to."""
    if n_agents - n_self_interested == 1:
        warnings.warn(
            f"the cooperative team is one agent ({n_agents} agents, {n_self_interested} self-interested): in the "
            "cooperative phase its channel has nobody to talk to, so comms_on equals comms_off exactly; only the "
            "self-interested agents' messages reach it in the later phases",
            UserWarning,
            stacklevel=3,
        )


def check_policy_kwargs(policy_kwargs: Mapping[str, Any] | None) -> None:
    """Refuse the ``policy_kwargs`` keys that moved to the recipe (its architecture pieces, and the recipe
    itself: ``MultiAgentPPO``'s ``recipe``) and check the defences where they enter: ``defence``, or the
    old flat keys (``robust_aggregation``, ...: read as the ``defence`` they stand for), not both."""
    kwargs = dict(policy_kwargs or {})
    for key in kwargs:
        if key == "recipe" or key in ARCHITECTURE_PIECES:
            where = "" if key == "recipe" else f": recipe={{'base': ..., {key!r}: ...}}"
            raise ValueError(f"policy_kwargs {key!r}: the policy takes it from MultiAgentPPO's recipe{where}")
    flat = {key: kwargs[key] for key in LEGACY_DEFENCE_KEYS if key in kwargs}
    if flat and "defence" in kwargs:
        raise ValueError(f"policy_kwargs: give the defences as 'defence' alone, not with the old keys {sorted(flat)}")
    as_defences(kwargs.get("defence", flat))


def saved_recipe(data: Mapping[str, Any]) -> Recipe:
    """The recipe a checkpoint's attributes (``data``, SB3's) hold: the saved ``Recipe``, or for a model
    saved before the recipe was one object, its name and pieces read field by field
    (``sb3_advcomm.recipes.legacy_recipe``: the old ``"paper"`` with its file's sender maps is
    ``"default"``). A saved recipe that cannot be mapped is a ``ValueError`` naming the old names and the new."""
    recipe = data.get("recipe", "paper")
    if isinstance(recipe, Recipe):
        return recipe
    if isinstance(recipe, Mapping):
        return as_recipe(recipe)
    return legacy_recipe(recipe, data, data.get("policy_kwargs") or {})


def _read_checkpoint(path: Any, custom_objects: dict[str, Any] | None) -> dict[str, Any]:
    """The pickled attributes of a checkpoint; anything unreadable is a ``ValueError``."""
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            data, params, _ = load_from_zip_file(path, custom_objects=custom_objects, device="cpu")
    except FileNotFoundError:
        raise
    except Exception as error:
        where = path if isinstance(path, (str, os.PathLike)) else repr(path)
        raise ValueError(
            f"{where} is not a readable MultiAgentPPO checkpoint ({type(error).__name__}: {error})"
        ) from error
    if data is None or params is None or "policy" not in params:
        raise ValueError(f"{path} is not a MultiAgentPPO checkpoint: it holds no model data or parameters")
    policy_class = data.get("policy_class")
    if not isinstance(policy_class, type) or not issubclass(policy_class, AdvCommPolicy):
        raise ValueError(f"{path} is not a MultiAgentPPO checkpoint: its policy is {policy_class!r}")
    for key in ("observation_space", "action_space"):
        if key not in data:
            raise ValueError(f"{path} is not a MultiAgentPPO checkpoint: it has no {key}")
    return data


def _check_env_fits(data: dict[str, Any], env: GymEnv) -> None:
    """Compare a checkpoint's spaces with an env's; say which part differs and both values."""
    check_env_fits(data["observation_space"], data["action_space"], env)


def check_env_fits(saved_obs: spaces.Space, saved_act: spaces.Space, env: GymEnv) -> None:
    """A model's observation and action spaces against an env's: a ``ValueError`` naming the part that
    differs (the agent count first) and both values."""
    env_obs, env_act = env.observation_space, env.action_space
    saved_n = saved_act.nvec.shape[0] if isinstance(saved_act, spaces.MultiDiscrete) else None
    env_n = env_act.nvec.shape[0] if isinstance(env_act, spaces.MultiDiscrete) else None
    if saved_n != env_n:
        raise ValueError(f"agent count differs: the checkpoint has {saved_n} agents, the env has {env_n}")
    if isinstance(saved_obs, spaces.Dict) and isinstance(env_obs, spaces.Dict):
        for key in sorted(set(saved_obs.spaces) | set(env_obs.spaces)):
            saved_space, env_space = saved_obs.spaces.get(key), env_obs.spaces.get(key)
            if saved_space != env_space:
                raise ValueError(
                    f"observation space {key!r} differs: the checkpoint has {saved_space}, the env has {env_space}"
                )
    elif saved_obs != env_obs:
        raise ValueError(f"observation space differs: the checkpoint has {saved_obs}, the env has {env_obs}")
    if saved_act != env_act:
        raise ValueError(f"action space differs: the checkpoint has {saved_act}, the env has {env_act}")
