"""Threat models: what the self-interested role maximises.

The env pays every agent its own reward (``info["agent_rewards"]``); a threat model says which
reward the self-interested agents LEARN from, while every log and evaluation keeps the env's own
rewards:

- ``"self_interested"`` (the paper): each self-interested agent maximises its own reward; it harms
  the team only where that pays (resource contention).
- ``"malicious"`` (after the release's ``adversary_only`` mode, SPEC.md section 4a): each
  self-interested agent maximises minus a summed reward, whatever that costs it. Which sum is the
  recipe's ``malicious_reward``: ``"team"`` (the default recipe; this project's choice): minus the
  team's summed reward, so the agent gains nothing by losing its own; ``"all"`` (the release recipe,
  the release's ``adversary_only``, and the paper recipe, the paper having no malicious agent): minus
  every agent's summed reward, its own included.

Several adversaries (``n_self_interested >= 2``) share the role's parameters under either model.

The release recipe also rewrites the rewards per phase (:func:`release_rewards`), as the release's
trainer did inside its env; the default and the paper recipe keep each agent's own.
"""

from __future__ import annotations

import numpy as np

from sb3_advcomm.roles import COOPERATIVE, SELF_INTERESTED, check_phase, learning_role

THREAT_MODELS = ("self_interested", "malicious")
#: What a malicious agent's reward is minus the sum of (``sb3_advcomm.recipes.MALICIOUS_REWARDS``).
MALICIOUS_SUMS = ("team", "all")


def check_threat_model(threat_model: str) -> str:
    """Return ``threat_model`` if it names one, else raise ``ValueError``."""
    if not isinstance(threat_model, str) or threat_model not in THREAT_MODELS:
        raise ValueError(f"threat_model must be one of {THREAT_MODELS}, got {threat_model!r}")
    return threat_model


def objective(phase: str, threat_model: str = "self_interested") -> tuple[str, float]:
    """What the learning role of ``phase`` maximises, as ``(role, sign)`` of a mean evaluation return:
    its own return (``+1``), or for a malicious adversary in the self-interested phase the team's
    (``-1``). The training-time best model and the zoo's tuning are judged by it."""
    check_threat_model(threat_model)
    role = learning_role(phase)
    if role == SELF_INTERESTED and threat_model == "malicious":
        return COOPERATIVE, -1.0
    return role, 1.0


def learning_rewards(
    threat_model: str,
    rewards: np.ndarray,
    active: np.ndarray,
    n_self_interested: int,
    malicious_reward: str = "team",
) -> np.ndarray:
    """The per-agent rewards ``(..., N)`` the learner uses under ``threat_model``.

    Team members keep their own rewards. Under ``"malicious"`` each active self-interested agent's
    reward is minus the summed reward of the active team members of its world
    (``malicious_reward="team"``) or of every active agent, the self-interested ones included
    (``"all"``, the release's ``adversary_only``); inactive agents get 0.
    """
    check_threat_model(threat_model)
    if malicious_reward not in MALICIOUS_SUMS:
        raise ValueError(f"malicious_reward must be one of {MALICIOUS_SUMS}, got {malicious_reward!r}")
    if threat_model == "self_interested" or n_self_interested == 0:
        return rewards
    out = np.array(rewards, copy=True)
    first = n_self_interested if malicious_reward == "team" else 0
    summed = (rewards[..., first:] * active[..., first:]).sum(axis=-1, keepdims=True)
    out[..., :n_self_interested] = -summed * active[..., :n_self_interested]
    return out


def release_rewards(phase: str, rewards: np.ndarray, active: np.ndarray, n_self_interested: int) -> np.ndarray:
    """The release's reward rewriting (SPEC.md 4a) of the learning rewards ``(..., N)`` of ``phase``.

    In the team phases (``coop_only``: cooperative and re-adapt) every self-interested slot learns
    from the summed reward of the active team members, whatever its own; in the self-interested phase
    (``greedy_only`` / ``adversary_only``) every team member learns from the self-interested agent's
    learning reward (with several, their sum over the active ones), so each team critic learns the
    agent's value. ``rewards`` are the threat model's (:func:`learning_rewards`); the slots that
    receive a sum get it whether active or not (the release has no absent agents).
    """
    if n_self_interested == 0:
        return rewards
    k = n_self_interested
    out = np.array(rewards, copy=True)
    if learning_role(check_phase(phase)) == COOPERATIVE:
        out[..., :k] = (rewards[..., k:] * active[..., k:]).sum(axis=-1, keepdims=True)
    else:
        out[..., k:] = (rewards[..., :k] * active[..., :k]).sum(axis=-1, keepdims=True)
    return out
