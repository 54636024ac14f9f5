"""Training recipes: how MultiAgentPPO turns per-agent advantages into one loss.

A recipe is one named bundle of the choices that shape the update (SPEC.md sections 4 and 4a):
whose advantages weight each agent's log-probability (credit), whether and how the advantages are
standardised, whose value, entropy and KL terms enter the loss, the value loss's clipping and
coefficient, gradient clipping and the KL penalty, and the release's other trainer details (which
rewards each agent learns from, what stays frozen, episode ends, Adam's epsilon, the filter bias).
docs/learner.md marks each piece as the paper's, the release's or this project's. The numbers both
share (learning rate, gamma, batch, epochs, entropy coefficient) are ordinary hyperparameters, not
part of a recipe.

- ``"paper"`` (the default): the paper's gradients exactly. Agent ``j``'s clipped surrogate uses its
  own ratio and ``sum_i W[j, i] A_i`` of the RAW per-agent advantages (``W``: the learning role's
  summed advantage on every agent's log-probability), not standardised (chosen by measurement on
  the signalling toys, docs/learner.md); value loss and entropy of the learning role; SB3's value
  coefficient and gradient clipping; no KL term. Where the paper is silent, this project's (or SB3's)
  choices: every agent learns from its own reward; the role that does not learn is frozen whole,
  critic included; the absent self-interested slot is masked out of phase 1; a malicious agent pays
  minus the team's summed reward; truncated episodes are bootstrapped; Adam as SB3 builds it
  (epsilon 1e-5); graph filters with a bias. Ours, where the paper's recipe cannot work: the
  self-interested agents send through a sender map of their own (``self_interested_sender_map``,
  ``sb3_advcomm.sender_map``), without which a copied start cannot learn against a team that has
  converged (docs/learner.md); it adds parameters, not a term of the loss, so the gradients stay
  the paper's.
- ``"release"``: the authors' RLlib trainer of the paper's time, piece by piece (SPEC.md 4a): its
  reward rewriting (``learning_rewards="release"``: in the team phases the self-interested slot
  learns from the team's summed reward, in the self-interested phase every team member from the
  self-interested agent's) with each agent's own advantage on its own log-probability (credit
  ``"local"``); the frozen role's critics still learn (``freeze_critics=False``); in the cooperative
  phase the self-interested slot is trained too, absent or not (``self_interested_slot="trained"``);
  the same pooled once-per-batch standardisation; every agent's value, entropy and KL terms in the
  loss (frozen parameters just get no update); value loss in the max form clipped at 250 with
  coefficient 1e-4; no gradient clipping; no KL term (the Ray 1.3 update's adaptive KL is
  ``kl_coef=0.5``, ``kl_target=0.01``, adapted on the KL summed over agents: ``kl_statistic="sum"``);
  a malicious agent pays minus every agent's summed reward, its own included
  (``malicious_reward="all"``); the episode limit is an end with no value bootstrap
  (``bootstrap_truncated=False``); Adam's epsilon torch's 1e-8 (``adam_eps``); graph filters with no
  bias (``filter_bias=False``, the default of the policy keyword of that name); no sender map.

Any single piece can be overridden on top of a recipe (``MultiAgentPPO(recipe="release", kl_coef=0.5)``)
but ``filter_bias`` and ``self_interested_sender_map``, which are architecture: ``policy_kwargs``
of those names override them, and a loaded model keeps its file's (a file saved without the key,
before the sender map was the paper recipe's, loads without maps). How the self-interested agent
starts is not part of a recipe (``MultiAgentPPO``'s ``self_interested_init``; the release's own
start, the slot it trained in phase 1, is ``self_interested_init="fresh"`` under this recipe).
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
#: Which rewards the agents learn from: each its own (after the threat model), or the release's
#: rewriting (``sb3_advcomm.threats.release_rewards``).
LEARNING_REWARDS = ("own", "release")
#: In the cooperative phase the self-interested slot is absent (frozen, and inactive agents masked
#: out of the loss and the standardisation) or trained like the team, active or not (the release).
SELF_INTERESTED_SLOTS = ("absent", "trained")
#: What a malicious agent's reward is minus the sum of: the team's rewards, or every agent's.
MALICIOUS_REWARDS = ("team", "all")
#: The KL statistic the adaptive coefficient follows: the mean over the regularised agents of each
#: agent's batch-mean KL, or their sum (the batch mean of the KL summed over agents).
KL_STATISTICS = ("mean", "sum")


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
    :param kl_statistic: one of :data:`KL_STATISTICS`, what the adaptation compares with ``kl_target``
    :param learning_rewards: one of :data:`LEARNING_REWARDS`
    :param freeze_critics: whether the role that does not learn has its critic frozen with its actor
        (False: its critic keeps learning its value, as the release's ``freeze_*_value`` False)
    :param self_interested_slot: one of :data:`SELF_INTERESTED_SLOTS`
    :param malicious_reward: one of :data:`MALICIOUS_REWARDS` (``threat_model="malicious"``)
    :param bootstrap_truncated: whether an episode cut by its time limit is bootstrapped with
        ``gamma * V(terminal observation)`` (False: the limit is an end, as the release)
    :param adam_eps: Adam's epsilon, set on the optimizer before every update; None: as built (SB3's
        1e-5, or the policy's ``optimizer_kwargs``)
    :param filter_bias: whether the graph filters have a bias: the default of the policy keyword
        ``filter_bias`` for a model built under this recipe
    :param self_interested_sender_map: whether the self-interested agents send through sender maps
        (``sb3_advcomm.sender_map``): the default of the policy keyword of that name for a model
        built under this recipe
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
    kl_statistic: str = "mean"
    learning_rewards: str = "own"
    freeze_critics: bool = True
    self_interested_slot: str = "absent"
    malicious_reward: str = "team"
    bootstrap_truncated: bool = True
    adam_eps: float | None = None
    filter_bias: bool = True
    self_interested_sender_map: bool = False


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
        kl_statistic="mean",
        learning_rewards="own",
        freeze_critics=True,
        self_interested_slot="absent",
        malicious_reward="team",
        bootstrap_truncated=True,
        adam_eps=None,
        filter_bias=True,
        self_interested_sender_map=True,
    ),
    "release": Recipe(
        name="release",
        credit="local",
        advantage_normalization="batch",
        loss_agents="all",
        vf_coef=1e-4,
        clip_range_vf=250.0,
        max_grad_norm=None,
        kl_coef=0.0,
        kl_target=0.01,
        kl_statistic="sum",
        learning_rewards="release",
        freeze_critics=False,
        self_interested_slot="trained",
        malicious_reward="all",
        bootstrap_truncated=False,
        adam_eps=1e-8,
        filter_bias=False,
        self_interested_sender_map=False,
    ),
}

#: The recipe pieces that are architecture: keywords of ``AdvCommPolicy`` of the same name, set in a
#: model's ``policy_kwargs`` when it is built (``sb3_advcomm.ppo.with_recipe_architecture``).
ARCHITECTURE_PIECES = ("filter_bias", "self_interested_sender_map")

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
    for piece, choices in (
        ("kl_statistic", KL_STATISTICS),
        ("learning_rewards", LEARNING_REWARDS),
        ("self_interested_slot", SELF_INTERESTED_SLOTS),
        ("malicious_reward", MALICIOUS_REWARDS),
    ):
        if getattr(settings, piece) not in choices:
            raise ValueError(f"{piece} must be one of {choices}, got {getattr(settings, piece)!r}")
    for piece in ("freeze_critics", "bootstrap_truncated", "filter_bias", "self_interested_sender_map"):
        if not isinstance(getattr(settings, piece), (bool, np.bool_)):
            raise ValueError(f"{piece} must be True or False, got {getattr(settings, piece)!r}")
    if settings.adam_eps is not None and (not _is_number(settings.adam_eps) or settings.adam_eps <= 0):
        raise ValueError(f"adam_eps must be a number > 0 (None: the optimizer's own), got {settings.adam_eps!r}")
    if settings.max_grad_norm is not None and math.isinf(settings.max_grad_norm):
        settings = dataclasses.replace(settings, max_grad_norm=None)
    return settings


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, bool) and value == value
