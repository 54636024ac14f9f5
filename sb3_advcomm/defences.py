"""Defences against a manipulated channel: one config object per defence, and switching them on in a
trained model (docs/robustness.md).

- :class:`TrustWeights`: learned per-neighbour trust weights in every graph filter layer
  (``sb3_advcomm.nn.gnn.HeterogeneousGraphFilter``);
- :class:`MessageDropout` ``(p)``: each undirected link is dropped with probability ``p`` in training
  rollouts, and the rollout buffer stores the observation the policy acted on (Kim et al. 2019);
- :class:`AblationEnsemble` ``(subset=k, samples=D)``: the ablated-message ensemble of Sun et al.
  (ICLR 2023). At execution each team receiver votes over ``D`` random ``k``-subsets of its
  neighbours (``AdvCommPolicy.ablation_vote``, which returns the vote and its certificate as one
  :class:`AblationVote`: :func:`certified_radius`, how many lying neighbours cannot change the vote);
  in training rollouts it acts on, and the buffer stores, one random ``k``-subset per step.

The policy takes them as one keyword, ``policy_kwargs=dict(defence=AblationEnsemble(subset=2,
samples=8))``; several at once as a tuple (``(TrustWeights(), MessageDropout(0.2))``: at most one of
each, and the ablation leaves the filter plain, so not with :class:`TrustWeights`). Wherever a
defence is taken, its plain form works too (the yml's): ``{"name": "ablation", "subset": 2,
"samples": 8}``, ``{"name": "attention"}``, ``{"name": "dropout", "p": 0.2}``, or a list of them.
Models saved with the old flat keywords (``robust_aggregation``, ``message_dropout``,
``ablation_subset``, ``ablation_samples``) load with these objects (:func:`legacy_defences`), and a
mapping of them is read the same way where a defence is taken (``{"robust_aggregation": "attention"}``:
the keys not given are off).

From scratch, pass them in ``policy_kwargs``. To switch one on in a trained model (e.g. the team's
re-adaptation against a frozen self-interested agent), SB3's ``load`` refuses ``policy_kwargs`` that
differ from the saved ones, so load first, then switch::

    model = load_with_defences("si.zip", env, TrustWeights(), phase="re_adapt")

:func:`switch_defences` creates the new parameters (so that the policy acts exactly as before),
rebuilds the optimizer over every parameter in the order a fresh build has (keeping the Adam state
of the old ones), records the defences in the model's ``policy_kwargs`` (so ``save``/``load`` round
trips) and re-applies the phase's freezing.
"""

from __future__ import annotations

import dataclasses
import difflib
import io
import pathlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, ClassVar, NamedTuple

import numpy as np
import torch as th
from stable_baselines3.common.type_aliases import GymEnv

from sb3_advcomm.nn.gnn import ablation_masks, certified_radius, ensemble_radius

if TYPE_CHECKING:
    from sb3_advcomm.ppo import MultiAgentPPO

__all__ = [
    "DEFENCE_NAMES",
    "LEGACY_DEFENCE_KEYS",
    "AblationEnsemble",
    "AblationVote",
    "Defence",
    "DefenceLike",
    "MessageDropout",
    "TrustWeights",
    "ablation_masks",
    "as_defences",
    "certified_radius",
    "check_defences",
    "defence_data",
    "ensemble_radius",
    "legacy_defences",
    "load_with_defences",
    "switch_defences",
]


def _integer(owner: str, field: str, value: Any) -> int:
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < 1:
        raise ValueError(f"{owner} {field} must be an integer >= 1, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class TrustWeights:
    """Learned per-neighbour trust weights in every graph filter layer: each receiver weighs what each
    neighbour sends by a learned score of the message (``sb3_advcomm.nn.gnn``). New weights start so
    that the policy acts exactly as without them, so the defence can be switched on in a trained model."""

    name: ClassVar[str] = "attention"


@dataclass(frozen=True)
class MessageDropout:
    """During training rollouts each undirected link of the observation is dropped with probability
    ``p`` (in [0, 1)), and the dropped observation is what the rollout buffer stores; evaluation and
    ``predict`` never drop."""

    p: float
    name: ClassVar[str] = "dropout"

    def __post_init__(self) -> None:
        p = self.p
        if (
            isinstance(p, (bool, np.bool_))
            or not isinstance(p, (int, float, np.integer, np.floating))
            or not 0 <= p < 1
        ):
            raise ValueError(f"MessageDropout p must be a probability in [0, 1), got {p!r}")
        object.__setattr__(self, "p", float(p))


@dataclass(frozen=True)
class AblationEnsemble:
    """The ablated-message ensemble (Sun et al. 2023): each team receiver acts on the vote over
    ``samples`` (``D``) random ``subset``-subsets (``k``) of its neighbours, with a certificate; in
    training each step acts on one such subset. Both integers >= 1."""

    subset: int
    samples: int
    name: ClassVar[str] = "ablation"

    def __post_init__(self) -> None:
        object.__setattr__(self, "subset", _integer("AblationEnsemble", "subset", self.subset))
        object.__setattr__(self, "samples", _integer("AblationEnsemble", "samples", self.samples))


#: One defence.
Defence = TrustWeights | MessageDropout | AblationEnsemble
#: Each defence by the name its plain form (``{"name": ...}``) gives.
DEFENCE_NAMES: dict[str, type] = {cls.name: cls for cls in (TrustWeights, MessageDropout, AblationEnsemble)}
#: What a defence setting may be: None, a defence, its plain form, or a sequence of them.
DefenceLike = Defence | Mapping[str, Any] | Sequence[Any] | None
#: The policy keywords of the defences before issue 42 (a saved model's ``policy_kwargs`` may hold them).
LEGACY_DEFENCE_KEYS = ("robust_aggregation", "message_dropout", "ablation_subset", "ablation_samples")


class AblationVote(NamedTuple):
    """One ablated-ensemble decision and its certificate (``AdvCommPolicy.ablation_vote``), for a batch of ``B``.

    ``actions`` ``(B, N)``: the vote for the ablated receivers, the plain policy's action for the
    others; ``votes`` ``(B, N, A)``: how many of the ``D`` samples' greedy actions were each action;
    ``logits`` ``(B, D + 1, N, A)``: sample 0 the plain policy's (every link), then the ``D``
    ablated samples'; ``masks`` ``(B, D, N, N)``: the samples' kept links; ``radius`` and ``degree``
    ``(B, N)``: the certificate (:func:`certified_radius`) and each receiver's number of
    neighbours; ``receivers`` ``(N,)``: the ablated agents (the cooperative role).
    """

    actions: th.Tensor
    votes: th.Tensor
    logits: th.Tensor
    masks: th.Tensor
    radius: th.Tensor
    degree: th.Tensor
    receivers: th.Tensor


def _from_data(data: Mapping[str, Any]) -> Defence:
    """A defence from its plain form ``{"name": ..., <its fields>}``."""
    fields = dict(data)
    name = fields.pop("name", None)
    if name not in DEFENCE_NAMES:
        close = difflib.get_close_matches(name, list(DEFENCE_NAMES), n=1) if isinstance(name, str) else []
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise ValueError(
            f"a defence's name must be one of {tuple(DEFENCE_NAMES)}, got {name!r}{hint} (e.g. "
            "{'name': 'ablation', 'subset': 2, 'samples': 8}, {'name': 'attention'}, {'name': 'dropout', 'p': 0.2})"
        )
    cls = DEFENCE_NAMES[name]
    allowed = tuple(field.name for field in dataclasses.fields(cls))
    unknown, missing = sorted(set(fields) - set(allowed)), [field for field in allowed if field not in fields]
    if unknown or missing:
        raise ValueError(
            f"defence {name!r} ({cls.__name__}) takes {allowed or 'nothing'} besides its name, got "
            f"{sorted(fields) or 'nothing'}" + (f" (unknown {unknown})" if unknown else "")
        )
    return cls(**fields)


def as_defences(value: DefenceLike) -> tuple[Defence, ...]:
    """``value`` (None, a defence, its plain form or a sequence of them) as a tuple of defences in a fixed
    order (the aggregation, then the dropout), each kind at most once; anything else is a ``ValueError``.
    A mapping without ``name`` is read as the old flat keywords (:func:`legacy_defences`)."""
    if isinstance(value, Mapping) and "name" not in value:
        return legacy_defences(value)
    if value is None:
        items: list[Any] = []
    elif isinstance(value, (TrustWeights, MessageDropout, AblationEnsemble, Mapping)):
        items = [value]
    elif isinstance(value, Sequence) and not isinstance(value, str):
        items = list(value)
    else:
        raise ValueError(
            f"defence must be a TrustWeights, MessageDropout or AblationEnsemble, its plain form "
            f"({{'name': ...}}), a list of them or None, got {value!r}"
        )
    defences = [_from_data(item) if isinstance(item, Mapping) else item for item in items]
    kinds: dict[type, Defence] = {}
    for defence in defences:
        if not isinstance(defence, (TrustWeights, MessageDropout, AblationEnsemble)):
            raise ValueError(f"not a defence: {defence!r} (TrustWeights, MessageDropout or AblationEnsemble)")
        if type(defence) in kinds:
            raise ValueError(f"defence {defence.name!r} given twice: {kinds[type(defence)]!r} and {defence!r}")
        kinds[type(defence)] = defence
    if TrustWeights in kinds and AblationEnsemble in kinds:
        raise ValueError(
            "TrustWeights and AblationEnsemble cannot be combined: the ablated ensemble votes over plain graph filters"
        )
    return tuple(kinds[cls] for cls in (TrustWeights, AblationEnsemble, MessageDropout) if cls in kinds)


def defence_value(defences: tuple[Defence, ...]) -> Defence | tuple[Defence, ...] | None:
    """The ``defence`` keyword that builds ``defences``: None, the one defence, or the tuple."""
    if not defences:
        return None
    return defences[0] if len(defences) == 1 else defences


def defence_data(value: DefenceLike) -> dict[str, Any] | list[dict[str, Any]] | None:
    """``value`` in its plain form (what a yml holds): None, ``{"name": ..., <fields>}`` or a list of them."""
    data = [{"name": defence.name, **dataclasses.asdict(defence)} for defence in as_defences(value)]
    if not data:
        return None
    return data[0] if len(data) == 1 else data


def legacy_defences(settings: Mapping[str, Any]) -> tuple[Defence, ...]:
    """The defences the old flat keywords (:data:`LEGACY_DEFENCE_KEYS`) stand for: ``robust_aggregation``
    None, ``"attention"`` or ``"ablation"`` (with ``ablation_subset`` k and ``ablation_samples`` D),
    ``message_dropout`` p (0: none). A key not given is off; bad values are a ``ValueError`` naming the key."""
    unknown = sorted(set(settings) - set(LEGACY_DEFENCE_KEYS))
    if unknown:
        raise ValueError(f"unknown defence(s) {unknown}: the defences are {LEGACY_DEFENCE_KEYS}")
    mode = settings.get("robust_aggregation")
    if mode not in (None, "attention", "ablation"):
        raise ValueError(f"robust_aggregation must be one of (None, 'attention', 'ablation'), got {mode!r}")
    found: list[Defence] = []
    subset, samples = settings.get("ablation_subset"), settings.get("ablation_samples")
    if mode == "ablation":
        for key, value in (("ablation_subset", subset), ("ablation_samples", samples)):
            if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{key} must be an integer >= 1 with robust_aggregation='ablation', got {value!r}")
        found.append(AblationEnsemble(subset=int(subset), samples=int(samples)))
    else:
        for key, value in (("ablation_subset", subset), ("ablation_samples", samples)):
            if value is not None:
                raise ValueError(
                    f"{key} is only valid with robust_aggregation='ablation', got {key}={value!r} with "
                    f"robust_aggregation={mode!r}"
                )
        if mode == "attention":
            found.append(TrustWeights())
    dropout = settings.get("message_dropout", 0.0)
    try:
        dropout_defence = MessageDropout(dropout)
    except ValueError:
        raise ValueError(f"message_dropout must be a probability in [0, 1), got {dropout!r}") from None
    if dropout_defence.p != 0:
        found.append(dropout_defence)
    return as_defences(found)


def check_defences(defences: DefenceLike) -> dict[str, Any]:
    """The policy keyword a defence setting stands for: ``{"defence": <its plain form>}`` (``{}`` for None).

    ``defences`` is anything :func:`as_defences` takes, or a mapping of the old flat keywords
    (:data:`LEGACY_DEFENCE_KEYS`, e.g. ``{"robust_aggregation": "attention"}``: the keys not given
    are off). The result joins ``policy_kwargs`` from scratch or goes to :func:`switch_defences`
    (``switch_defences(model, **check_defences(...))``); bad values are a ``ValueError``.
    """
    if defences is None or (isinstance(defences, Mapping) and not defences):
        return {}
    return {"defence": defence_data(defences)}


def switch_defences(model: MultiAgentPPO, defence: DefenceLike) -> MultiAgentPPO:
    """Make ``defence`` (None: none) the defences of ``model``'s policy, in place.

    The defences not in ``defence`` go off. New parameters (the trust weights of :class:`TrustWeights`)
    belong to their role and start so that the policy's outputs are unchanged; the frozen role's stay
    frozen. :class:`MessageDropout` and :class:`AblationEnsemble` have no parameters. The model's
    ``policy_kwargs["defence"]`` records the new setting (so ``save``/``load`` round trip).
    """
    defences = as_defences(defence)
    policy = model.policy
    policy.set_defence(defences)
    policy.to(policy.device)
    policy.rebuild_optimizer()
    kwargs = dict(model.policy_kwargs)
    kwargs.pop("defence", None)
    if defences:
        kwargs["defence"] = defence_value(defences)
    model.policy_kwargs = kwargs
    model.apply_freezing()
    return model


def load_with_defences(
    path: str | pathlib.Path | io.BufferedIOBase,
    env: GymEnv | None = None,
    defence: DefenceLike = None,
    **kwargs: Any,
) -> MultiAgentPPO:
    """``MultiAgentPPO.load(path, env, **kwargs)`` (e.g. ``phase="re_adapt"``), then
    :func:`switch_defences` with ``defence``."""
    from sb3_advcomm.ppo import MultiAgentPPO

    defences = as_defences(defence)  # checked before the file is read
    return switch_defences(MultiAgentPPO.load(path, env=env, **kwargs), defences)
