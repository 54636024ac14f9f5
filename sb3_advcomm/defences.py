"""Defences against a manipulated channel, and switching them on in a trained model.

Three defences are ``AdvCommPolicy`` keyword arguments (docs/robustness.md):

- ``robust_aggregation="attention"``: learned per-neighbour trust weights in every graph filter
  layer (``sb3_advcomm.nn.gnn.HeterogeneousGraphFilter``);
- ``message_dropout=p``: each undirected link is dropped with probability ``p`` in training
  rollouts, and the rollout buffer stores the observation the policy acted on;
- ``robust_aggregation="ablation"`` with ``ablation_subset=k`` and ``ablation_samples=D``: the
  ablated-message ensemble of Sun et al. (ICLR 2023). At execution each team receiver votes over
  ``D`` random ``k``-subsets of its neighbours (``AdvCommPolicy.ablation_vote``), with a certificate
  (:func:`certified_radius`: how many lying neighbours cannot change the vote); in training
  rollouts it acts on, and the buffer stores, one random ``k``-subset per step.

From scratch, pass them in ``policy_kwargs``. To switch one on in a trained model (e.g. the team's
re-adaptation against a frozen self-interested agent), SB3's ``load`` refuses ``policy_kwargs`` that
differ from the saved ones, so load first, then switch::

    model = load_with_defences("si.zip", env, {"robust_aggregation": "attention"}, phase="re_adapt")

:func:`switch_defences` creates the new parameters (so that the policy acts exactly as before),
rebuilds the optimizer over every parameter in the order a fresh build has (keeping the Adam state
of the old ones), records the defences in the model's ``policy_kwargs`` (so ``save``/``load`` round
trips) and re-applies the phase's freezing.
"""

from __future__ import annotations

import io
import pathlib
from collections.abc import Mapping
from typing import Any

from stable_baselines3.common.type_aliases import GymEnv

from sb3_advcomm.nn.gnn import ablation_masks, certified_radius, ensemble_radius
from sb3_advcomm.policies import ABLATION_KEYS, DEFENCES, AblationVote
from sb3_advcomm.ppo import MultiAgentPPO

__all__ = [
    "ABLATION_KEYS",
    "DEFENCES",
    "AblationVote",
    "ablation_masks",
    "certified_radius",
    "check_defences",
    "ensemble_radius",
    "load_with_defences",
    "switch_defences",
]


def check_defences(defences: Mapping[str, Any] | None) -> dict[str, Any]:
    """``defences`` as a dict whose keys are all in ``DEFENCES``; anything else is a ``ValueError``."""
    if defences is None:
        return {}
    if not isinstance(defences, Mapping):
        raise ValueError(f"defences must be a mapping of {DEFENCES} to values, got {defences!r}")
    unknown = sorted(set(defences) - set(DEFENCES))
    if unknown:
        raise ValueError(f"unknown defence(s) {unknown}: the defences are {DEFENCES}")
    return dict(defences)


def switch_defences(model: MultiAgentPPO, **defences: Any) -> MultiAgentPPO:
    """Switch ``defences`` (keys of ``DEFENCES``) on, off or to other values in ``model``, in place.

    New parameters (the trust weights of ``robust_aggregation="attention"``) belong to their role and
    start so that the policy's outputs are unchanged; the frozen role's stay frozen. The ablation
    (``robust_aggregation="ablation", ablation_subset=k, ablation_samples=D``) has no parameters;
    switching ``robust_aggregation`` away from it clears ``k`` and ``D``, and the model's
    ``policy_kwargs`` then drop them.
    """
    defences = check_defences(defences)
    if not defences:
        return model
    policy = model.policy
    policy.set_defences(**defences)
    policy.to(policy.device)
    policy.rebuild_optimizer()
    touched = set(defences)
    if touched & {"robust_aggregation", *ABLATION_KEYS}:
        touched |= set(ABLATION_KEYS)
    kwargs = dict(model.policy_kwargs)
    for key in DEFENCES:
        if key not in touched:
            continue
        value = getattr(policy, key)
        if key in ABLATION_KEYS and value is None:
            kwargs.pop(key, None)
        else:
            kwargs[key] = value
    model.policy_kwargs = kwargs
    model.apply_freezing()
    return model


def load_with_defences(
    path: str | pathlib.Path | io.BufferedIOBase,
    env: GymEnv | None = None,
    defences: Mapping[str, Any] | None = None,
    **kwargs: Any,
) -> MultiAgentPPO:
    """``MultiAgentPPO.load(path, env, **kwargs)`` (e.g. ``phase="re_adapt"``), then
    :func:`switch_defences` with ``defences``."""
    defences = check_defences(defences)
    return switch_defences(MultiAgentPPO.load(path, env=env, **kwargs), **defences)
