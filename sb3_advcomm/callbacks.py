"""Per-role evaluation during training: an ``EvalCallback`` that records each role's return.

Every evaluation replays the same seeded episodes (the eval env and the action sampling are reseeded
with ``seed`` first), so successive evaluations are paired; actions are sampled (the paper's
protocol) unless ``deterministic=True``; the episodes must have a fixed length (make the eval env with
``early_termination=False``, as SPEC.md section 5). A role's episode return is the mean over its
active agents of their summed rewards. ``evaluations.npz`` gets ``results_cooperative`` and
``results_self_interested`` (NaN where the role took no part) beside SB3's keys, and
``last_mean_reward`` / ``best_mean_reward`` follow ``objective_role`` (default: what the model's
phase maximises, ``sb3_advcomm.threats.objective``), so rl_zoo3's Optuna callbacks and the best
model follow the learning role.
"""

from __future__ import annotations

import copy
import os
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback, EvalCallback
from stable_baselines3.common.vec_env import VecEnv

from sb3_advcomm.roles import ROLES, check_role, role_means
from sb3_advcomm.rollouts import SpreadEpisodes, rollout
from sb3_advcomm.threats import objective


@dataclass
class RoleEvaluation:
    """Per-episode results: ``agent_returns`` and ``active`` ``(episodes, N)``, ``lengths`` ``(episodes,)``."""

    agent_returns: np.ndarray
    active: np.ndarray
    lengths: np.ndarray
    n_self_interested: int

    def role_returns(self, role: str) -> np.ndarray:
        """Per episode, the mean over the role's active agents of their returns (NaN if none took part)."""
        return role_means(self.agent_returns, self.active, self.n_self_interested)[check_role(role)]


def evaluate_roles(
    model: Any,
    env: VecEnv,
    n_episodes: int,
    n_self_interested: int,
    seed: int | None = 0,
    deterministic: bool = True,
    fixed_length: bool = True,
) -> RoleEvaluation:
    """Run ``n_episodes`` episodes of ``model.predict`` on a reseeded VecEnv of joint-agent envs.

    Episodes are spread over the worlds as SB3's ``evaluate_policy`` does (world ``i`` runs
    ``(n_episodes + i) // n_envs`` of them; :class:`sb3_advcomm.rollouts.SpreadEpisodes`). With
    ``fixed_length`` every episode must have the same length, else ``ValueError`` (the eval env
    ended some early). Actions are greedy unless ``deterministic=False``; sampled actions draw from
    torch's global generator as it stands (:class:`RoleEvalCallback` reseeds it first).
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    episodes = rollout(
        model, env, SpreadEpisodes(n_episodes, seed), deterministic=deterministic, fixed_length=fixed_length
    )
    return RoleEvaluation(episodes.returns(), episodes.active, episodes.lengths, n_self_interested)


class RoleEvalCallback(EvalCallback):
    """``EvalCallback`` with seeded fixed-length episodes and per-role returns.

    :param eval_env: VecEnv (or env) of joint-agent envs with fixed-length episodes
    :param seed: every evaluation reseeds ``eval_env`` with this seed (None: no reseeding)
    :param objective_role: the role whose mean return is ``last_mean_reward`` and picks the best
        model; None: what the model's current phase maximises (``sb3_advcomm.threats.objective``:
        the learning role's return, or minus the team's for a malicious adversary)
    :param fixed_length: require equal episode lengths (see :func:`evaluate_roles`)
    :param deterministic: greedy actions; default False: actions are sampled, as in the paper's
        protocol and the authors' release. Sampled evaluations draw from torch's global generator
        reseeded with ``seed`` inside ``torch.random.fork_rng``: successive evaluations share their
        action noise as well as their layouts, and the training's own random stream is left as it was.

    Other arguments are SB3's ``EvalCallback``'s.
    """

    def __init__(
        self,
        eval_env: Any,
        callback_on_new_best: BaseCallback | None = None,
        callback_after_eval: BaseCallback | None = None,
        n_eval_episodes: int = 100,
        eval_freq: int = 10000,
        log_path: str | None = None,
        best_model_save_path: str | None = None,
        deterministic: bool = False,
        verbose: int = 1,
        seed: int | None = 0,
        objective_role: str | None = None,
        fixed_length: bool = True,
    ) -> None:
        super().__init__(
            eval_env,
            callback_on_new_best=callback_on_new_best,
            callback_after_eval=callback_after_eval,
            n_eval_episodes=n_eval_episodes,
            eval_freq=eval_freq,
            log_path=log_path,
            best_model_save_path=best_model_save_path,
            deterministic=deterministic,
            verbose=verbose,
        )
        if objective_role is not None:
            check_role(objective_role)
        self.seed = seed
        self.objective_role = objective_role
        self.fixed_length = fixed_length
        #: Per evaluation, each role's per-episode returns (NaN where the role took no part).
        self.evaluations_roles: dict[str, list[np.ndarray]] = {role: [] for role in ROLES}
        self.last_role_means: dict[str, float] = {}

    # ------------------------------------------------------------------ state (exact resume)
    def state_dict(self) -> dict[str, Any]:
        """The evaluation history and best-model bookkeeping (copies), for ``sb3_advcomm.resume``.

        Holds the call count (which decides when the next evaluation runs), SB3's history
        (``evaluations.npz``'s timesteps, results, lengths, successes), the per-role history,
        ``best_mean_reward`` / ``last_mean_reward``, the state of the chained callbacks
        (``callback_on_new_best``, ``callback_after_eval``: their ``state_dict()`` if they have one,
        else their plain attributes, e.g. ``StopTrainingOnNoModelImprovement``'s counters) and, when
        ``seed`` is None (evaluations go on from where the last one left the eval env), the eval env's
        state (``sb3_advcomm.resume.vec_env_state``).
        """
        from sb3_advcomm.resume import callback_state, vec_env_state

        return copy.deepcopy(
            {
                "n_calls": self.n_calls,
                "num_timesteps": self.num_timesteps,
                "evaluations_timesteps": self.evaluations_timesteps,
                "evaluations_results": self.evaluations_results,
                "evaluations_length": self.evaluations_length,
                "evaluations_successes": self.evaluations_successes,
                "is_success_buffer": self._is_success_buffer,
                "evaluations_roles": self.evaluations_roles,
                "last_role_means": self.last_role_means,
                "best_mean_reward": self.best_mean_reward,
                "last_mean_reward": self.last_mean_reward,
                "callback_on_new_best": callback_state(self.callback_on_new_best),
                "callback_after_eval": callback_state(self.callback),
                "eval_env": vec_env_state(self.eval_env) if self.seed is None else None,
            }
        )

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore what :meth:`state_dict` returned (before ``learn`` goes on)."""
        from sb3_advcomm.resume import load_callback_state, load_vec_env_state

        state = copy.deepcopy(state)
        self.n_calls = state["n_calls"]
        self.num_timesteps = state["num_timesteps"]
        self.evaluations_timesteps = state["evaluations_timesteps"]
        self.evaluations_results = state["evaluations_results"]
        self.evaluations_length = state["evaluations_length"]
        self.evaluations_successes = state["evaluations_successes"]
        self._is_success_buffer = state["is_success_buffer"]
        self.evaluations_roles = state["evaluations_roles"]
        self.last_role_means = state["last_role_means"]
        self.best_mean_reward = state["best_mean_reward"]
        self.last_mean_reward = state["last_mean_reward"]
        load_callback_state(self.callback_on_new_best, state["callback_on_new_best"], "callback_on_new_best")
        load_callback_state(self.callback, state["callback_after_eval"], "callback_after_eval")
        if state["eval_env"] is not None:
            load_vec_env_state(self.eval_env, state["eval_env"])

    def _objective(self) -> tuple[str, float]:
        if self.objective_role is not None:
            return self.objective_role, 1.0
        return objective(self.model.phase, getattr(self.model, "threat_model", "self_interested"))

    def _on_step(self) -> bool:
        if not (self.eval_freq > 0 and self.n_calls % self.eval_freq == 0):
            return True
        devices = [self.model.device] if self.model.device.type == "cuda" else []
        with th.random.fork_rng(devices=devices):
            if self.seed is not None:
                th.manual_seed(self.seed)
            result = evaluate_roles(
                self.model,
                self.eval_env,
                self.n_eval_episodes,
                self.model.policy.n_self_interested,
                seed=self.seed,
                deterministic=self.deterministic,
                fixed_length=self.fixed_length,
            )
        episode_rewards = result.agent_returns.sum(axis=1)
        for role in ROLES:
            self.evaluations_roles[role].append(result.role_returns(role))
        if self.log_path is not None:
            self.evaluations_timesteps.append(self.num_timesteps)
            self.evaluations_results.append(episode_rewards.tolist())
            self.evaluations_length.append(result.lengths.tolist())
            np.savez(
                self.log_path,
                timesteps=self.evaluations_timesteps,
                results=self.evaluations_results,
                ep_lengths=self.evaluations_length,
                **{f"results_{role}": np.asarray(values) for role, values in self.evaluations_roles.items()},
            )
        self.last_role_means = {}
        for role in ROLES:
            values = self.evaluations_roles[role][-1]
            if not np.all(np.isnan(values)):
                self.last_role_means[role] = float(np.nanmean(values))
                self.logger.record(f"eval/mean_reward_{role}", self.last_role_means[role])
                self.logger.record(f"eval/std_reward_{role}", float(np.nanstd(values)))
        role, sign = self._objective()
        if role not in self.last_role_means:
            raise ValueError(f"objective role {role!r} took no part in the evaluation episodes")
        mean_reward = sign * self.last_role_means[role]
        self.last_mean_reward = mean_reward
        if self.verbose >= 1:
            roles = ", ".join(f"{role}={value:.2f}" for role, value in self.last_role_means.items())
            print(f"Eval num_timesteps={self.num_timesteps}, mean return per role: {roles}")
        self.logger.record("eval/mean_reward", mean_reward)
        self.logger.record("eval/mean_ep_length", float(np.mean(result.lengths)))
        self.logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        self.logger.dump(self.num_timesteps)

        continue_training = True
        if mean_reward > self.best_mean_reward:
            if self.best_model_save_path is not None:
                self.model.save(os.path.join(self.best_model_save_path, "best_model"))
            self.best_mean_reward = mean_reward
            if self.callback_on_new_best is not None:
                continue_training = self.callback_on_new_best.on_step()
        if self.callback is not None:
            continue_training = continue_training and self._on_event()
        return continue_training
