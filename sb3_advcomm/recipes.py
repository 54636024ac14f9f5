"""Training recipes: how MultiAgentPPO turns per-agent advantages into one loss.

A recipe is one named bundle of the choices that shape the update (SPEC.md sections 4 and 4a):
whose advantages weight each agent's log-probability (credit), whether and how the advantages are
standardised, whose value, entropy and KL terms enter the loss, the value loss's clipping and
coefficient, gradient clipping and the KL penalty. The numbers both share (learning rate, gamma,
batch, epochs, entropy coefficient) are ordinary hyperparameters, not part of a recipe.

- ``"paper"`` (the default): the paper's gradients exactly. Agent ``j``'s clipped surrogate uses its
  own ratio and ``sum_i W[j, i] A_i`` of the RAW per-agent advantages (``W``: the learning role's
  summed advantage on every agent's log-probability), not standardised (chosen by measurement on
  the signalling toys, docs/learner.md); value loss and entropy of the learning role; SB3's value
  coefficient and gradient clipping; no KL term.
- ``"release"``: the authors' RLlib trainer of the paper's time, piece by piece: each agent's own
  advantage in the team phases and the self-interested advantage on every log-probability in the
  self-interested phase (credit ``"release"``); the same pooled once-per-batch standardisation; every
  agent's value, entropy and KL terms in the loss (frozen parameters just get no update); value loss
  in the max form clipped at 250 with coefficient 1e-4; no gradient clipping; no KL term (the 2021
  update's adaptive KL is ``kl_coef=0.5``, ``kl_target=0.01``).

Any single piece can be overridden on top of a recipe (``MultiAgentPPO(recipe="release", kl_coef=0.5)``). How the
self-interested agent starts is not part of a recipe (``MultiAgentPPO``'s ``self_interested_init``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from sb3_advcomm.roles import Credit, check_credit

#: How credited advantages are normalised: not at all, per agent within each minibatch (SB3's
#: ``normalize_advantage``, applied after the credit sum), standardised once per rollout batch pooled
#: over every sample and active agent (RLlib's ``StandardizeFields``, the release), or only scaled
#: by the batch's pooled root mean square (the raw direction, a controlled step size).
ADVANTAGE_NORMALIZATIONS = ("none", "minibatch", "batch", "scale")
#: Whose value, entropy and KL terms enter the loss: the learning role's agents, or every agent.
LOSS_AGENTS = ("learning", "all")


@dataclass(frozen=True)
class Recipe:
    """The loss-shaping choices of one recipe (see the module docstring).

    :param name: the recipe's name
    :param credit: credit scheme (``sb3_advcomm.roles.credit_matrix``)
    :param advantage_normalization: one of :data:`ADVANTAGE_NORMALIZATIONS`
    :param loss_agents: one of :data:`LOSS_AGENTS`
    :param vf_coef: value loss coefficient
    :param clip_range_vf: value clipping (max form ``max((V - R)^2, (V_clip - R)^2)``); None: no clipping
    :param max_grad_norm: gradient norm clipping; None: none
    :param kl_coef: initial coefficient of the adaptive KL penalty; 0: no KL term
    :param kl_target: the KL target of the adaptation
    """

    name: str
    credit: Credit
    advantage_normalization: str
    loss_agents: str
    vf_coef: float
    clip_range_vf: float | None
    max_grad_norm: float | None
    kl_coef: float
    kl_target: float


#: The named recipes.
RECIPES: dict[str, Recipe] = {
    "paper": Recipe(
        name="paper",
        credit="paper",
        advantage_normalization="none",
        loss_agents="learning",
        vf_coef=0.5,
        clip_range_vf=None,
        max_grad_norm=0.5,
        kl_coef=0.0,
        kl_target=0.01,
    ),
    "release": Recipe(
        name="release",
        credit="release",
        advantage_normalization="batch",
        loss_agents="all",
        vf_coef=1e-4,
        clip_range_vf=250.0,
        max_grad_norm=None,
        kl_coef=0.0,
        kl_target=0.01,
    ),
}

#: The pieces a recipe sets, in the order of :class:`Recipe`; each can be overridden.
RECIPE_PIECES = tuple(field.name for field in dataclasses.fields(Recipe) if field.name != "name")


def check_recipe_name(recipe: str) -> str:
    """Return ``recipe`` if it names a recipe, else raise ``ValueError``."""
    if not isinstance(recipe, str) or recipe not in RECIPES:
        raise ValueError(f"recipe must be one of {tuple(RECIPES)}, got {recipe!r}")
    return recipe


def resolve_recipe(recipe: str, **overrides: Any) -> Recipe:
    """The recipe ``recipe`` with every override that is not None put in its place, validated.

    ``overrides`` are pieces of :data:`RECIPE_PIECES`; ``max_grad_norm=math.inf`` switches gradient
    clipping off on top of a recipe that clips. Bad values raise ``ValueError`` naming the piece.
    """
    base = RECIPES[check_recipe_name(recipe)]
    unknown = sorted(set(overrides) - set(RECIPE_PIECES))
    if unknown:
        raise ValueError(f"unknown recipe piece(s) {unknown}; a recipe sets {RECIPE_PIECES}")
    settings = dataclasses.replace(base, **{key: value for key, value in overrides.items() if value is not None})
    check_credit(settings.credit)
    normalization = settings.advantage_normalization
    if normalization not in ADVANTAGE_NORMALIZATIONS:
        raise ValueError(f"advantage_normalization must be one of {ADVANTAGE_NORMALIZATIONS}, got {normalization!r}")
    if settings.loss_agents not in LOSS_AGENTS:
        raise ValueError(f"loss_agents must be one of {LOSS_AGENTS}, got {settings.loss_agents!r}")
    if not _is_number(settings.vf_coef) or settings.vf_coef < 0:
        raise ValueError(f"vf_coef must be a number >= 0, got {settings.vf_coef!r}")
    if settings.max_grad_norm is not None and (not _is_number(settings.max_grad_norm) or settings.max_grad_norm <= 0):
        raise ValueError(f"max_grad_norm must be a number > 0 (math.inf: no clipping), got {settings.max_grad_norm!r}")
    if not _is_number(settings.kl_coef) or settings.kl_coef < 0:
        raise ValueError(f"kl_coef must be a number >= 0, got {settings.kl_coef!r}")
    if not _is_number(settings.kl_target) or settings.kl_target <= 0:
        raise ValueError(f"kl_target must be a number > 0, got {settings.kl_target!r}")
    if settings.max_grad_norm is not None and math.isinf(settings.max_grad_norm):
        settings = dataclasses.replace(settings, max_grad_norm=None)
    return settings


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) and value == value
