"""A self-interested agent that perceives as the team does but says other things.

An agent's message is its own encoding of its view, the same encoding that drives its own action.
A copied start (the recipe piece ``self_interested_init="copy_actor"``) therefore repeats the team's
truthful messages, and against a team that has converged (that never errs) the policy gradient of
the self-interested phase is exactly zero (docs/learner.md). The recipe piece
``self_interested_sender_map=True`` (ours; on in the ``"default"`` recipe) separates the two: the
self-interested agents' rows of every sent tensor pass through a learned matrix of their own per
graph filter layer, started as a random permutation of the features; their own input and the team's
messages are untouched.

:func:`add_sender_map` gives a trained model the maps, so that a team trained without them (a
shipped phase-1 model) can start a phase 2 with them; ``scripts/add_sender_map.py`` does it to a
checkpoint file. Building the maps draws nothing from torch's global generator and an inactive
agent's messages reach nobody, so phase 1 with the maps is bit for bit phase 1 without them, and
``add_sender_map(phase_1_model, seed=S)`` is the phase 1 of a seed-``S`` run built with the maps.
"""

from __future__ import annotations

import torch as th

from sb3_advcomm.ppo import MultiAgentPPO

__all__ = ["add_sender_map"]


def add_sender_map(model: MultiAgentPPO, seed: int | None = None) -> MultiAgentPPO:
    """Give ``model``'s self-interested agents a sender map per layer, in place.

    The permutations are drawn from a generator seeded with ``seed`` (None: an unseeded one). Every
    other parameter and its optimizer state is kept, the model's recipe (and its policy's) record the
    maps (``self_interested_sender_map=True``, so ``save``/``load`` round trips) and the phase's
    freezing is re-applied (in the cooperative phase and in re-adaptation the maps are frozen with the
    agent).
    """
    policy = model.policy
    if policy.self_interested_sender_map:
        raise ValueError("the model already has sender maps (its recipe's self_interested_sender_map is True)")
    generator = th.Generator()
    if seed is None:
        generator.seed()
    else:
        generator.manual_seed(int(seed))
    policy.gnn.add_sender_maps(generator)
    model.recipe = model.recipe.replace(self_interested_sender_map=True)
    policy.recipe = model.recipe
    policy.to(policy.device)
    policy.rebuild_optimizer()
    model.apply_freezing()
    return model
