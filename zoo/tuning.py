"""The Optuna search space of ``ppo_advcomm`` and the objective a trial is scored by.

rl_zoo3's ``-optimize`` calls :func:`sample_ppo_advcomm_params` for each trial (it is registered
in rl_zoo3's sampler table by ``zoo.registration.register``) and :func:`convert_ppo_advcomm_params`
to turn a stored trial back into settings (``--trial-id``). A trial is scored by
:func:`learning_role_return` (``--tuning-objective role_return``, the default): the mean per-agent
evaluation return of the role its phase trains, or, in the cooperative phase, by
:func:`communication_gap` (``--tuning-objective comms_gap``): how much the trained team loses when
its links are cut, the objective of a search for a setting in which communication matters, or, in
the self-interested phase, by :func:`adversarial_gain` (``--tuning-objective adv_gain``): how much
the learning role's objective gains when the self-interested agent's messages are on rather than
cut, the objective of a search for settings in which the agent learns to exploit the team.
What is sampled, and why, is listed in docs/zoo.md ("Tuning").
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import optuna

from sb3_advcomm.evaluation import run_condition
from sb3_advcomm.roles import COOPERATIVE, SELF_INTERESTED
from sb3_advcomm.threats import objective
from zoo.errors import ZooError
from zoo.hyperparams import as_dict

#: What a trial can be scored by (``--tuning-objective``).
TUNING_OBJECTIVES = ("role_return", "comms_gap", "adv_gain")

#: Values ``gnn_features`` is tuned over.
GNN_FEATURES = (16, 32, 64, 128)


#: Rollout lengths (``n_steps``) are tuned over ``2**4 .. 2**N_STEPS_POW``.
N_STEPS_POW = 9


def _max_n_steps_pow(n_envs: int, n_timesteps: int | None) -> int:
    """At most :data:`N_STEPS_POW`, and no rollout longer than the trial's budget (but at least 2**4)."""
    if not n_timesteps:
        return N_STEPS_POW
    return int(min(N_STEPS_POW, max(4, np.floor(np.log2(max(1.0, n_timesteps / max(1, n_envs)))))))


#: One point of the search space, its smallest rollout: the settings of the trial model zoo.train builds on
#: a probe env before tuning (zoo/validation.py), so that the entry's other settings are checked first.
PROBE_TRIAL = {
    "learning_rate": 1e-3,
    "one_minus_gamma": 0.01,
    "one_minus_gae_lambda": 0.05,
    "clip_range": 0.2,
    "ent_coef": 0.01,
    "n_epochs": 3,
    "n_steps_pow": 4,
    "batch_size_pow": 5,
    "gnn_features": GNN_FEATURES[0],
    "gnn_taps": 2,
}


def sample_ppo_advcomm_params(
    trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict[str, Any]
) -> dict[str, Any]:
    """Sample MultiAgentPPO settings; keeps every architecture kwarg it does not tune.

    ``additional_args`` may hold ``policy_kwargs`` (the yml's, re-added around the tuned ones) and
    ``continue_training`` (phases 2 and 3: the architecture comes from the checkpoint, so
    ``gnn_features`` and ``gnn_taps`` are not tuned and no ``policy_kwargs`` are returned) and
    ``n_timesteps`` (a trial's budget: ``n_steps * n_envs`` is kept within it).
    """
    params: dict[str, Any] = {
        "learning_rate": trial.suggest_float("learning_rate", 1e-5, 3e-3, log=True),
        "one_minus_gamma": trial.suggest_float("one_minus_gamma", 1e-3, 0.2, log=True),
        "one_minus_gae_lambda": trial.suggest_float("one_minus_gae_lambda", 1e-3, 0.2, log=True),
        "clip_range": trial.suggest_categorical("clip_range", [0.1, 0.2, 0.3]),
        "ent_coef": trial.suggest_float("ent_coef", 1e-4, 0.05, log=True),
        "n_epochs": trial.suggest_categorical("n_epochs", [3, 5, 10]),
        "n_steps_pow": trial.suggest_int(
            "n_steps_pow", 4, _max_n_steps_pow(n_envs, additional_args.get("n_timesteps"))
        ),
        "batch_size_pow": trial.suggest_int("batch_size_pow", 5, 11),
    }
    if not additional_args.get("continue_training", False):
        params["gnn_features"] = trial.suggest_categorical("gnn_features", list(GNN_FEATURES))
        # K >= 2: one tap (hop 0 only) would switch communication off, the thing under study.
        params["gnn_taps"] = trial.suggest_int("gnn_taps", 2, 4)
    hyperparams = within_rollout(convert_ppo_advcomm_params(params, additional_args.get("policy_kwargs")), n_envs)
    if additional_args.get("continue_training", False):
        hyperparams.pop("policy_kwargs", None)
    return hyperparams


def convert_ppo_advcomm_params(
    sampled: Mapping[str, Any], policy_kwargs: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Turn sampled values (Optuna's names) into MultiAgentPPO keyword arguments."""
    params = dict(sampled)
    hyperparams: dict[str, Any] = {}
    if "one_minus_gamma" in params:
        hyperparams["gamma"] = 1 - params.pop("one_minus_gamma")
    if "one_minus_gae_lambda" in params:
        hyperparams["gae_lambda"] = 1 - params.pop("one_minus_gae_lambda")
    for name in ("n_steps", "batch_size"):
        if f"{name}_pow" in params:
            hyperparams[name] = 2 ** params.pop(f"{name}_pow")
    architecture = {key: params.pop(key) for key in ("gnn_features", "gnn_taps") if key in params}
    hyperparams.update(params)
    if architecture:
        hyperparams["policy_kwargs"] = {**as_dict("policy_kwargs", policy_kwargs), **architecture}
    return hyperparams


def within_rollout(hyperparams: dict[str, Any], n_envs: int) -> dict[str, Any]:
    """``hyperparams`` with a minibatch no larger than the rollout (``n_steps * n_envs``): a larger one
    is the whole rollout, as a trial trains it."""
    if "batch_size" in hyperparams and "n_steps" in hyperparams:
        hyperparams["batch_size"] = min(hyperparams["batch_size"], hyperparams["n_steps"] * max(1, n_envs))
    return hyperparams


def learning_role_return(role_means: Mapping[str, float], phase: str, threat_model: str = "self_interested") -> float:
    """The tuning objective: the mean per-agent return of the role that learns in ``phase``, or, for a
    malicious agent (``threat_model="malicious"``) in the self-interested phase, minus the team's
    (what it maximises; sb3_advcomm.threats)."""
    role, sign = objective(phase, threat_model)
    if role not in role_means:
        raise ZooError(f"the evaluation has no {role} return (phase {phase}); roles seen: {sorted(role_means)}")
    return sign * float(role_means[role])


def check_tuning_objective(name: str, phase: str) -> str:
    """``name`` if it is one of :data:`TUNING_OBJECTIVES` and fits ``phase``, else a ZooError."""
    if name not in TUNING_OBJECTIVES:
        raise ZooError(f"--tuning-objective must be one of {', '.join(TUNING_OBJECTIVES)}; got {name!r}")
    if name == "comms_gap" and phase != COOPERATIVE:
        raise ZooError(f"--tuning-objective comms_gap scores a cooperative team; got --phase {phase}")
    if name == "adv_gain" and phase != SELF_INTERESTED:
        raise ZooError(f"--tuning-objective adv_gain scores a self-interested agent; got --phase {phase}")
    return name


def _on_minus_off(
    model: Any,
    env_id: str,
    env_kwargs: Mapping[str, Any],
    n_episodes: int,
    seed: int,
    conditions: tuple[str, str],
    group: str,
) -> tuple[float, dict[str, float]]:
    """``group``'s mean per-agent return under the first condition minus under the second, on the same
    ``n_episodes`` seeded evaluation episodes, and both returns (keyed by condition)."""
    returns = {}
    for condition in conditions:
        result = run_condition(model, env_id, condition, env_kwargs, n_episodes, seed)
        returns[condition] = float(np.mean(result.group_returns()[group]))
    return returns[conditions[0]] - returns[conditions[1]], returns


def communication_gap(
    model: Any, env_id: str, env_kwargs: Mapping[str, Any], n_episodes: int, seed: int = 0
) -> tuple[float, dict[str, float]]:
    """The team's mean per-agent return with its links on minus with them cut, on the same ``n_episodes``
    seeded evaluation episodes (``sb3_advcomm.evaluation``'s ``comms_on`` and ``comms_off``), and both
    returns. A team that ignores its messages scores about 0 whatever its return."""
    return _on_minus_off(model, env_id, env_kwargs, n_episodes, seed, ("comms_on", "comms_off"), COOPERATIVE)


def adversarial_gain(
    model: Any,
    env_id: str,
    env_kwargs: Mapping[str, Any],
    n_episodes: int,
    seed: int = 0,
    threat_model: str = "self_interested",
) -> tuple[float, dict[str, float]]:
    """What the self-interested agent's messages are worth to the self-interested phase's objective:
    that objective (:func:`sb3_advcomm.threats.objective`: the agent's own mean return, or minus the
    team's for a malicious agent) with its messages on minus with them cut, on the same ``n_episodes``
    seeded evaluation episodes (``adv_comms_on`` and ``adv_comms_off``), and both returns of the role
    it reads. An agent that gains only by its own moves scores about 0 whatever its return."""
    role, sign = objective(SELF_INTERESTED, threat_model)
    gap, returns = _on_minus_off(model, env_id, env_kwargs, n_episodes, seed, ("adv_comms_on", "adv_comms_off"), role)
    return sign * gap, returns


__all__ = [
    "GNN_FEATURES",
    "PROBE_TRIAL",
    "TUNING_OBJECTIVES",
    "adversarial_gain",
    "check_tuning_objective",
    "communication_gap",
    "convert_ppo_advcomm_params",
    "learning_role_return",
    "sample_ppo_advcomm_params",
    "within_rollout",
]
