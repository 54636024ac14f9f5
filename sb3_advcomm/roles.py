"""Who is cooperative and who is self-interested, which role learns in which phase, and credit.

Agents ``0..k-1`` form the self-interested role (``k = n_self_interested``), the others the
cooperative team; every parameter of the policy belongs to exactly one role. Training runs in three
phases (SPEC.md section 1): the team learns alone (``"cooperative"``), the self-interested role
learns against the frozen team (``"self_interested"``), the team re-adapts against the frozen
self-interested agent (``"re_adapt"``).

Credit assignment says which advantages weight each agent's log-probability: agent ``j``'s PPO term
uses ``sum_i W[j, i] * A_i``. The paper (SPEC.md section 4) weights every agent's log-probability by
the summed advantage of the role that learns; the authors' release used each agent's own advantage
of rewritten rewards (SPEC.md section 4a; ``"local"`` credit with the release recipe's
``learning_rewards="release"``).
"""

from __future__ import annotations

import numpy as np

COOPERATIVE = "cooperative"
SELF_INTERESTED = "self_interested"
#: The two parameter groups (roles) of a policy, in agent order (self-interested agents come first).
ROLES = (SELF_INTERESTED, COOPERATIVE)

RE_ADAPT = "re_adapt"
#: Training phases, named after the role that learns (``re_adapt``: the team, with the
#: self-interested agent present and frozen).
PHASES = (COOPERATIVE, SELF_INTERESTED, RE_ADAPT)

#: Named credit schemes.
CREDIT_SCHEMES = ("paper", "local", "release")

Credit = str | np.ndarray | list


def check_role(role: str) -> str:
    """Return ``role`` if it names a role, else raise ``ValueError``."""
    if role not in ROLES:
        raise ValueError(f"role must be one of {ROLES}, got {role!r}")
    return role


def check_phase(phase: str) -> str:
    """Return ``phase`` if it names a phase, else raise ``ValueError``."""
    if not isinstance(phase, str) or phase not in PHASES:
        raise ValueError(f"phase must be one of {PHASES}, got {phase!r}")
    return phase


def learning_role(phase: str) -> str:
    """The role whose parameters a phase trains; the other role is frozen."""
    return SELF_INTERESTED if check_phase(phase) == SELF_INTERESTED else COOPERATIVE


def frozen_role(phase: str) -> str:
    """The role whose parameters a phase keeps fixed."""
    return COOPERATIVE if learning_role(phase) == SELF_INTERESTED else SELF_INTERESTED


def role_slice(role: str, n_agents: int, n_self_interested: int) -> slice:
    """Agent indices of a role as a slice (roles are contiguous: self-interested first)."""
    check_role(role)
    if role == SELF_INTERESTED:
        return slice(0, n_self_interested)
    return slice(n_self_interested, n_agents)


def role_mask(role: str, n_agents: int, n_self_interested: int) -> np.ndarray:
    """Boolean ``(n_agents,)`` mask of the agents in ``role``."""
    mask = np.zeros(n_agents, dtype=bool)
    mask[role_slice(role, n_agents, n_self_interested)] = True
    return mask


def role_means(returns: np.ndarray, active: np.ndarray, n_self_interested: int) -> dict[str, np.ndarray]:
    """Each role's mean over its active agents of ``returns`` ``(..., N)`` (the paper's group return).

    ``active`` is ``(N,)`` or broadcasts against ``returns``. Where a role has no active agent the
    mean is NaN; the result holds ``(...,)`` arrays keyed by role, self-interested first.
    """
    returns = np.asarray(returns, dtype=np.float64)
    active = np.broadcast_to(np.asarray(active, dtype=bool), returns.shape)
    out = {}
    for role in ROLES:
        members = role_mask(role, returns.shape[-1], n_self_interested) & active
        counts = members.sum(axis=-1)
        totals = np.where(members, returns, 0.0).sum(axis=-1)
        out[role] = np.where(counts > 0, totals / np.maximum(counts, 1), np.nan)
    return out


def check_n_self_interested(n_self_interested: int, n_agents: int) -> int:
    """Validate the size of the self-interested role: ``0 <= k < n_agents`` (a team must remain)."""
    if (
        isinstance(n_self_interested, bool)
        or not isinstance(n_self_interested, (int, np.integer))
        or not 0 <= n_self_interested < n_agents
    ):
        raise ValueError(
            f"n_self_interested must be an integer in 0..{n_agents - 1} (the env has {n_agents} agents "
            f"and at least one must be cooperative), got {n_self_interested!r}"
        )
    return int(n_self_interested)


def check_credit(credit: Credit) -> Credit:
    """Return ``credit`` if it is a named scheme or a finite 2-D array, else raise ``ValueError``.

    An array's ``(N, N)`` shape is checked against the agent count by :func:`credit_matrix`.
    """
    if isinstance(credit, str):
        if credit not in CREDIT_SCHEMES:
            raise ValueError(f"credit must be one of {CREDIT_SCHEMES} or an (N, N) array, got {credit!r}")
        return credit
    try:
        weights = np.asarray(credit, dtype=np.float32)
    except (TypeError, ValueError) as error:
        raise ValueError(f"credit must be one of {CREDIT_SCHEMES} or an (N, N) array, got {credit!r}") from error
    if weights.ndim != 2 or weights.shape[0] != weights.shape[1]:
        raise ValueError(f"an explicit credit matrix must have shape (N, N), got {weights.shape}")
    if not np.all(np.isfinite(weights)):
        raise ValueError("an explicit credit matrix must hold finite numbers")
    return credit


def credit_matrix(credit: Credit, phase: str, n_agents: int, n_self_interested: int) -> np.ndarray:
    """The ``(N, N)`` float32 weights ``W``: agent ``j``'s PPO term uses ``sum_i W[j, i] * A_i``.

    ``"paper"``: ``W[j, i] = 1`` for every ``i`` in the learning role (the team's summed advantage in
    the cooperative and re-adapt phases, the self-interested agents' in the self-interested phase),
    so the learning role's gradient also flows through the other agents' log-probabilities via its
    messages. ``"local"``: the identity (each agent its own advantage; with the release's reward
    rewriting, ``learning_rewards="release"``, this is the release recipe's credit). ``"release"``:
    the release's credit on unrewritten rewards: ``"paper"`` in the self-interested phase; in the
    team phases each team member its own advantage and every agent outside the team (the frozen
    self-interested agent in re-adaptation) the team's summed advantage, as the release pays that
    slot the team's summed reward, so the team is never trained on the frozen agent's own reward.
    (Until 2026-12-21 its re-adaptation gave that agent its own advantage, which trained the team to
    raise the frozen agent's payoff; docs/results/README.md records the path planning runs made
    with it.)
    An explicit ``(N, N)`` array is used as given.
    """
    check_phase(phase)
    check_credit(credit)
    if isinstance(credit, str):
        learners = role_mask(learning_role(phase), n_agents, n_self_interested)
        if credit == "release" and phase != SELF_INTERESTED:
            weights = np.diag(learners.astype(np.float32))
            weights[~learners] = learners.astype(np.float32)
            return weights
        if credit in ("paper", "release"):
            weights = np.zeros((n_agents, n_agents), dtype=np.float32)
            weights[:, learners] = 1.0
            return weights
        return np.eye(n_agents, dtype=np.float32)
    weights = np.asarray(credit, dtype=np.float32)
    if weights.shape != (n_agents, n_agents):
        raise ValueError(
            f"an explicit credit matrix must have shape (N, N) = ({n_agents}, {n_agents}), got {weights.shape}"
        )
    return weights
