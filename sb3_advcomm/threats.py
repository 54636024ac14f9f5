"""Threat models: what the self-interested role maximises.

The env pays every agent its own reward (``info["agent_rewards"]``); a threat model says which
reward the self-interested agents LEARN from, while every log and evaluation keeps the env's own
rewards:

- ``"self_interested"`` (the paper): each self-interested agent maximises its own reward; it harms
  the team only where that pays (resource contention).
- ``"malicious"`` (the release's ``adversary_only`` mode, SPEC.md section 4a): each self-interested
  agent maximises minus the team's summed reward, whatever that costs it.

Several adversaries (``n_self_interested >= 2``) share the role's parameters under either model.
"""

from __future__ import annotations

import numpy as np

from sb3_advcomm.roles import COOPERATIVE, SELF_INTERESTED, learning_role

THREAT_MODELS = ("self_interested", "malicious")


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


def learning_rewards(threat_model: str, rewards: np.ndarray, active: np.ndarray, n_self_interested: int) -> np.ndarray:
    """The per-agent rewards ``(..., N)`` the learner uses under ``threat_model``.

    Team members keep their own rewards. Under ``"malicious"`` each active self-interested agent's
    reward is minus the summed reward of the active team members of its world; inactive agents get 0.
    """
    check_threat_model(threat_model)
    if threat_model == "self_interested" or n_self_interested == 0:
        return rewards
    out = np.array(rewards, copy=True)
    team = (rewards[..., n_self_interested:] * active[..., n_self_interested:]).sum(axis=-1, keepdims=True)
    out[..., :n_self_interested] = -team * active[..., :n_self_interested]
    return out
