"""Training recipes: the one config object that says how MultiAgentPPO builds its update.

A :class:`Recipe` is every choice that shapes the update, in one frozen object (SPEC.md sections 4
and 4a): whose advantages weight each agent's log-probability (credit), whether and how the
advantages are standardised, whose value, entropy and KL terms enter the loss, the value loss's
clipping and coefficient, gradient clipping and the KL penalty, which rewards each agent learns
from, what stays frozen, episode ends, Adam's epsilon, the graph filter's bias, the self-interested
agents' sender maps and how the self-interested agent starts phase 2. docs/learner.md lists every
piece of every recipe with whose choice it is: the paper's, the release's or ours. The numbers every
recipe shares (learning rate, gamma, batch, epochs, entropy coefficient) are ordinary
hyperparameters, not part of a recipe.

Three named recipes (:data:`RECIPES`):

- ``"paper"``: the paper and nothing of ours. Where the paper speaks (its gradients, SPEC.md 4):
  agent ``j``'s clipped surrogate uses its own ratio and ``sum_i W[j, i] A_i`` of the RAW per-agent
  advantages of the agents' own rewards (``W``: the learning role's summed advantage on every
  agent's log-probability); only the learning role trains and fits its values (the paper's
  Algorithms 1 and 2), the self-interested slot is absent from phase 1, no KL term, and graph
  filters without a bias (eq. 3). Where it is silent, the paper trains "as implemented in RLlib",
  so the release's trainer decides: value loss in the max form clipped at 250 with coefficient
  1e-4, no gradient clipping, no bootstrap at the episode limit, Adam's epsilon 1e-8, a fresh
  phase-2 start (the slot's own parameters).
- ``"default"`` (the library's default): the paper's gradients with this project's choices where
  the paper is silent and one addition of ours, each piece listed in docs/learner.md: SB3's value
  loss (squared error, coefficient 0.5) and gradient clipping (0.5), truncated episodes
  bootstrapped, Adam as SB3 builds it (epsilon 1e-5), graph filters with a bias, a malicious agent
  paying minus the team's reward, the self-interested agent starting as a copy of the team's actor
  (``self_interested_init="copy_actor"``) and sending through a sender map of its own
  (``self_interested_sender_map``, ``sb3_advcomm.sender_map``), without which a copied start
  cannot learn against a converged team (docs/learner.md). This is what ``"paper"`` meant until
  issue 42.
- ``"release"``: the authors' RLlib trainer of the paper's time, piece by piece (SPEC.md 4a): its
  reward rewriting (``learning_rewards="release"``) with each agent's own advantage on its own
  log-probability (credit ``"local"``); the frozen role's critics still learn; the
  self-interested slot trained in phase 1; pooled once-per-batch standardisation; every agent's
  value, entropy and KL terms in the loss; the max-form value loss clipped at 250 with coefficient
  1e-4; no gradient clipping; no KL term (the Ray 1.3 update's is ``kl_coef=0.5``, adapted on the
  KL summed over agents, ``kl_statistic="sum"``); a malicious agent paying minus every agent's
  reward; no bootstrap at the episode limit; Adam's epsilon 1e-8; no filter bias; no sender map;
  phase 2 starts from the slot phase 1 trained (``self_interested_init="fresh"``).

A recipe is changed piece by piece, validated: ``RECIPES["release"].replace(kl_coef=0.5)``, or a
mapping wherever a recipe is taken (``MultiAgentPPO(recipe={"base": "release", "kl_coef": 0.5})``,
the zoo's yml and ``-params``). A model saved before the recipe was an object (a name plus
keyword pieces) loads as the recipe it trained with, read field by field (:func:`legacy_recipe`).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
from collections.abc import Mapping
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
#: How the self-interested role starts when a model first enters the self-interested phase: a copy
#: of the trained team's actor (encoder, filter taps, head) with a critic of its own, a copy of the
#: whole team (critic included), or its own parameters (untrained after a phase 1 that left the slot
#: absent; after the release's phase 1, the slot it trained on the team's reward).
SELF_INTERESTED_INITS = ("copy_actor", "copy", "fresh")

_CHOICES: dict[str, tuple[str, ...]] = {
    "advantage_normalization": ADVANTAGE_NORMALIZATIONS,
    "loss_agents": LOSS_AGENTS,
    "kl_statistic": KL_STATISTICS,
    "learning_rewards": LEARNING_REWARDS,
    "self_interested_slot": SELF_INTERESTED_SLOTS,
    "malicious_reward": MALICIOUS_REWARDS,
    "self_interested_init": SELF_INTERESTED_INITS,
}
_FLAGS = ("freeze_critics", "bootstrap_truncated", "filter_bias", "self_interested_sender_map")


@dataclass(frozen=True)
class Recipe:
    """Every piece of one recipe (see the module docstring); frozen, validated when made.

    Build one from :data:`RECIPES` with :meth:`replace`, or with :func:`as_recipe` from a name or a
    mapping. Bad values raise ``ValueError`` naming the piece and what it may be.

    :param base: the named recipe these pieces start from (``"default"``, ``"paper"`` or
        ``"release"``); :attr:`name` says whether any piece differs from it
    :param credit: credit scheme (``sb3_advcomm.roles.credit_matrix``: ``"paper"``, ``"local"``,
        ``"release"``) or an explicit ``(N, N)`` matrix ``W``, kept as a tuple of rows
    :param advantage_normalization: one of :data:`ADVANTAGE_NORMALIZATIONS`, after the credit sum
    :param loss_agents: one of :data:`LOSS_AGENTS`
    :param vf_coef: value loss coefficient (>= 0)
    :param clip_range_vf: value clipping in the max form ``max((V - R)^2, (V_old + clip(V - V_old) - R)^2)``
        (as RLlib and OpenAI baselines; SB3 keeps only the clipped term); None: the plain squared error
    :param max_grad_norm: gradient norm clipping (> 0); None (or ``math.inf``): none
    :param kl_coef: initial coefficient of the adaptive KL penalty (>= 0); 0: no KL term
    :param kl_target: the penalty's target: the coefficient is multiplied by 1.5 after an update whose
        KL statistic exceeded ``2 * kl_target``, halved below ``kl_target / 2``
    :param kl_statistic: one of :data:`KL_STATISTICS`, what that rule compares with ``kl_target``
    :param learning_rewards: one of :data:`LEARNING_REWARDS`
    :param freeze_critics: whether the role that does not learn has its critic frozen with its actor
        (False: its critic keeps learning its value, as the release's ``freeze_*_value`` False)
    :param self_interested_slot: one of :data:`SELF_INTERESTED_SLOTS`
    :param malicious_reward: one of :data:`MALICIOUS_REWARDS` (``threat_model="malicious"``)
    :param bootstrap_truncated: whether an episode cut by its time limit is bootstrapped with
        ``gamma * V^i(terminal observation)`` (False: the limit is an end, as the release)
    :param adam_eps: Adam's epsilon, set on the optimizer before every update; None: as built (SB3's
        1e-5, or the policy's ``optimizer_kwargs``)
    :param filter_bias: architecture: whether the graph filters add a bias
    :param self_interested_sender_map: architecture: whether the self-interested agents send through
        learned sender maps of their own (``sb3_advcomm.sender_map``); nothing is built without a
        self-interested agent
    :param self_interested_init: one of :data:`SELF_INTERESTED_INITS`
    :param self_interested_init_noise: with a copied start, Gaussian noise of this scale (>= 0),
        relative to each tensor's root-mean-square, added to the copied encoder (seeded with the
        model's ``seed``); 0: an exact copy. Not with ``self_interested_init="fresh"``
    """

    base: str
    credit: Credit
    advantage_normalization: str
    loss_agents: str
    vf_coef: float
    clip_range_vf: float | None
    max_grad_norm: float | None
    kl_coef: float
    kl_target: float
    kl_statistic: str
    learning_rewards: str
    freeze_critics: bool
    self_interested_slot: str
    malicious_reward: str
    bootstrap_truncated: bool
    adam_eps: float | None
    filter_bias: bool
    self_interested_sender_map: bool
    self_interested_init: str
    self_interested_init_noise: float

    def __post_init__(self) -> None:
        for piece, value in _checked_pieces(self).items():
            object.__setattr__(self, piece, value)

    def replace(self, **changes: Any) -> Recipe:
        """A copy with ``changes`` (pieces of :data:`RECIPE_PIECES`, or ``base``) in place, validated."""
        unknown = sorted(set(changes) - {"base", *RECIPE_PIECES})
        if unknown:
            hint = _did_you_mean(unknown[0], RECIPE_PIECES)
            raise ValueError(f"unknown recipe piece(s) {unknown}{hint}; a recipe sets {RECIPE_PIECES}")
        return dataclasses.replace(self, **changes)

    def changes(self) -> dict[str, Any]:
        """The pieces that differ from the named recipe :attr:`base`, in the order of :data:`RECIPE_PIECES`."""
        named = RECIPES.get(self.base)
        if named is None:  # building RECIPES itself
            return {}
        return {piece: getattr(self, piece) for piece in RECIPE_PIECES if getattr(self, piece) != getattr(named, piece)}

    @property
    def name(self) -> str:
        """``base``, followed by each changed piece (``"release+kl_coef=0.5"``): what the logs record."""
        return "+".join([self.base, *(f"{piece}={value!r}" for piece, value in self.changes().items())])

    def to_dict(self) -> dict[str, Any]:
        """The recipe as plain data (``base`` and every piece; an explicit credit matrix as nested lists):
        what :func:`as_recipe` reads back, the yml's form and what resumed runs compare."""
        data = {"base": self.base, **{piece: getattr(self, piece) for piece in RECIPE_PIECES}}
        if not isinstance(self.credit, str):
            data["credit"] = [list(row) for row in self.credit]
        return data

    def __reduce__(self) -> tuple[Any, tuple[dict[str, Any]]]:
        # Pickled (SB3's save) as its plain pieces, so that a file stays readable when a later version
        # adds a piece (it then takes the base recipe's value).
        return (_recipe_from_dict, (self.to_dict(),))


def _recipe_from_dict(data: dict[str, Any]) -> Recipe:
    return as_recipe(data)


#: The pieces a recipe sets, in the order of :class:`Recipe`; each can be changed with :meth:`Recipe.replace`.
RECIPE_PIECES = tuple(field.name for field in dataclasses.fields(Recipe) if field.name != "base")

#: The recipe pieces that are architecture: what the policy is built with (``AdvCommPolicy`` reads
#: them from the recipe it is given); a loaded model keeps its file's.
ARCHITECTURE_PIECES = ("filter_bias", "self_interested_sender_map")


# ---------------------------------------------------------------------------------------- validation
def _checked_pieces(recipe: Recipe) -> dict[str, Any]:
    """Every piece of ``recipe`` checked and in its canonical form; the first bad one is a ``ValueError``."""
    if recipe.base not in ("default", "paper", "release"):
        raise ValueError(f"base must be one of ('default', 'paper', 'release'), got {recipe.base!r}")
    out: dict[str, Any] = {}
    credit = check_credit(recipe.credit)
    out["credit"] = (
        credit if isinstance(credit, str) else tuple(tuple(float(v) for v in row) for row in np.asarray(credit))
    )
    for piece, choices in _CHOICES.items():
        value = getattr(recipe, piece)
        if not isinstance(value, str) or value not in choices:
            raise ValueError(f"{piece} must be one of {choices}, got {value!r}{_did_you_mean(value, choices)}")
    for piece in _FLAGS:
        value = getattr(recipe, piece)
        if not isinstance(value, (bool, np.bool_)):
            raise ValueError(f"{piece} must be True or False, got {value!r}")
        out[piece] = bool(value)
    out["vf_coef"] = _number(recipe, "vf_coef", minimum=0.0, strict=False, words="a number >= 0")
    out["kl_coef"] = _number(recipe, "kl_coef", minimum=0.0, strict=False, words="a number >= 0")
    out["kl_target"] = _number(recipe, "kl_target", minimum=0.0, strict=True, words="a number > 0")
    noise = _number(recipe, "self_interested_init_noise", minimum=0.0, strict=False, words="a finite number >= 0")
    if math.isinf(noise):
        raise ValueError(f"self_interested_init_noise must be a finite number >= 0, got {noise!r}")
    if noise > 0 and recipe.self_interested_init == "fresh":
        raise ValueError(
            "self_interested_init_noise perturbs a copied start: use it with self_interested_init 'copy_actor' or "
            "'copy', not 'fresh'"
        )
    out["self_interested_init_noise"] = noise
    if recipe.clip_range_vf is not None:
        if callable(recipe.clip_range_vf):
            raise ValueError("clip_range_vf is a recipe piece: a number > 0 or None (no schedule)")
        out["clip_range_vf"] = _number(
            recipe, "clip_range_vf", minimum=0.0, strict=True, words="a number > 0 (None: no clipping)"
        )
    if recipe.max_grad_norm is not None:
        value = _number(
            recipe, "max_grad_norm", minimum=0.0, strict=True, words="a number > 0 (None or math.inf: no clipping)"
        )
        out["max_grad_norm"] = None if math.isinf(value) else value
    if recipe.adam_eps is not None:
        out["adam_eps"] = _number(
            recipe, "adam_eps", minimum=0.0, strict=True, words="a number > 0 (None: the optimizer's own)"
        )
    return out


def _number(recipe: Recipe, piece: str, minimum: float, strict: bool, words: str) -> float:
    value = getattr(recipe, piece)
    valid = isinstance(value, (int, float, np.integer, np.floating)) and not isinstance(value, (bool, np.bool_))
    if not valid or value != value or (value <= minimum if strict else value < minimum):
        raise ValueError(f"{piece} must be {words}, got {value!r}")
    return float(value)


def _did_you_mean(value: Any, choices: Any) -> str:
    if not isinstance(value, str):
        return ""
    close = difflib.get_close_matches(value, list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


#: The named recipes (docs/learner.md, "Recipes", says whose choice each piece is: the paper's, the
#: release's where the paper is silent, or ours).
RECIPES: dict[str, Recipe] = {
    "default": Recipe(
        base="default",
        credit="paper",  # paper
        advantage_normalization="none",  # paper
        loss_agents="learning",  # paper
        vf_coef=0.5,  # ours (SB3)
        clip_range_vf=None,  # ours (SB3)
        max_grad_norm=0.5,  # ours (SB3)
        kl_coef=0.0,  # paper
        kl_target=0.01,  # release (unused without a KL term)
        kl_statistic="mean",  # ours
        learning_rewards="own",  # paper
        freeze_critics=True,  # paper
        self_interested_slot="absent",  # paper
        malicious_reward="team",  # ours
        bootstrap_truncated=True,  # ours (SB3)
        adam_eps=None,  # ours (SB3: 1e-5)
        filter_bias=True,  # ours
        self_interested_sender_map=True,  # ours
        self_interested_init="copy_actor",  # ours
        self_interested_init_noise=0.0,  # ours
    ),
    "paper": Recipe(
        base="paper",
        credit="paper",  # paper
        advantage_normalization="none",  # paper
        loss_agents="learning",  # paper
        vf_coef=1e-4,  # release
        clip_range_vf=250.0,  # release
        max_grad_norm=None,  # release
        kl_coef=0.0,  # paper
        kl_target=0.01,  # release (unused without a KL term)
        kl_statistic="sum",  # release (unused without a KL term)
        learning_rewards="own",  # paper
        freeze_critics=True,  # paper
        self_interested_slot="absent",  # paper
        malicious_reward="all",  # release (the paper has no malicious agent)
        bootstrap_truncated=False,  # release
        adam_eps=1e-8,  # release
        filter_bias=False,  # paper (eq. 3)
        self_interested_sender_map=False,  # paper
        self_interested_init="fresh",  # release
        self_interested_init_noise=0.0,  # paper
    ),
    "release": Recipe(
        base="release",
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
        self_interested_init="fresh",
        self_interested_init_noise=0.0,
    ),
}

#: What :func:`as_recipe` takes: a :class:`Recipe`, a name of :data:`RECIPES`, or a mapping of pieces
#: with an optional ``base`` (default ``"default"``).
RecipeLike = Recipe | str | Mapping[str, Any]


def check_recipe_name(recipe: str) -> str:
    """Return ``recipe`` if it names a recipe, else raise ``ValueError``."""
    if not isinstance(recipe, str) or recipe not in RECIPES:
        hint = _did_you_mean(recipe, RECIPES) if isinstance(recipe, str) else ""
        raise ValueError(
            f"recipe must be one of {tuple(RECIPES)}, a Recipe or a mapping of its pieces, got {recipe!r}{hint}"
        )
    return recipe


def as_recipe(recipe: RecipeLike) -> Recipe:
    """``recipe`` as a validated :class:`Recipe`: a Recipe itself, a name of :data:`RECIPES`, or a
    mapping ``{"base": NAME, PIECE: VALUE, ...}`` (``base`` defaults to ``"default"``), the yml's form."""
    if isinstance(recipe, Recipe):
        return recipe
    if isinstance(recipe, str):
        return RECIPES[check_recipe_name(recipe)]
    if isinstance(recipe, Mapping):
        pieces = dict(recipe)
        base = RECIPES[check_recipe_name(pieces.pop("base", "default"))]
        return base.replace(**pieces)
    raise ValueError(f"recipe must be one of {tuple(RECIPES)}, a Recipe or a mapping of its pieces, got {recipe!r}")


# ---------------------------------------------------------------------------------------- saved before issue 42
#: The pieces ``MultiAgentPPO`` took as keyword arguments before the recipe was one object (None: the
#: named recipe's); a model saved then holds them as attributes, beside ``recipe`` (a name).
LEGACY_PIECES = (
    "credit",
    "advantage_normalization",
    "loss_agents",
    "vf_coef",
    "clip_range_vf",
    "max_grad_norm",
    "kl_coef",
    "kl_target",
    "kl_statistic",
    "learning_rewards",
    "freeze_critics",
    "self_interested_slot",
    "malicious_reward",
    "bootstrap_truncated",
    "adam_eps",
    "self_interested_init",
    "self_interested_init_noise",
)
#: The old recipe names and the recipe each now is (the pieces a file holds put in place): the old
#: ``"paper"`` was today's ``"default"`` (its architecture, sender maps included, is the file's).
LEGACY_NAMES = {"paper": "default", "release": "release"}
#: What a model saved then was built with where its ``policy_kwargs`` do not say (the policy's old
#: defaults) and where it has no attribute (``MultiAgentPPO``'s old defaults).
_LEGACY_DEFAULTS = {
    "filter_bias": True,
    "self_interested_sender_map": False,
    "self_interested_init": "copy_actor",
    "self_interested_init_noise": 0.0,
}


def legacy_recipe(name: Any, settings: Mapping[str, Any], policy_kwargs: Mapping[str, Any]) -> Recipe:
    """The recipe a model saved before issue 42 trained with, field by field.

    :param name: the saved ``recipe`` (``"paper"`` or ``"release"``, the old names)
    :param settings: the saved attributes: the :data:`LEGACY_PIECES` it has (None: the named recipe's)
    :param policy_kwargs: the saved ``policy_kwargs``: the architecture (``filter_bias``,
        ``self_interested_sender_map``; a key not there: the policy's old default, no maps)

    The old ``"paper"`` with sender maps in its ``policy_kwargs`` is ``RECIPES["default"]`` exactly; a
    file saved before the maps were the default loads as the default without them (as it was built).
    A name that is neither old name is a ``ValueError`` naming the old names and the new.
    """
    if not isinstance(name, str) or name not in LEGACY_NAMES:
        meaning = ", ".join(f"{old!r} (now {new!r})" for old, new in LEGACY_NAMES.items())
        raise ValueError(
            f"the model was saved with recipe {name!r}, which is none of the old recipe names {meaning}, and "
            f"cannot be mapped onto today's recipes {tuple(RECIPES)}"
        )
    changes: dict[str, Any] = {}
    for piece in LEGACY_PIECES:
        value = settings.get(piece, _LEGACY_DEFAULTS.get(piece))
        if piece == "clip_range_vf" and callable(value):  # SB3 kept an explicit value as a constant schedule
            value = float(value(1.0))
        if value is not None:
            changes[piece] = value
    for piece in ARCHITECTURE_PIECES:
        changes[piece] = policy_kwargs.get(piece, _LEGACY_DEFAULTS[piece])
    try:
        return RECIPES[LEGACY_NAMES[name]].replace(**changes)
    except ValueError as error:
        raise ValueError(
            f"the model's saved recipe {name!r} (now {LEGACY_NAMES[name]!r}) cannot be read: {error}"
        ) from error
