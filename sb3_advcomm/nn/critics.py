"""Centralised critic: one value per agent from the global state and the agent's own observation.

SPEC.md section 3: a CNN on the global state concatenated with a CNN on the agent's own field of
view, then an MLP ``64 -> 32 -> 1``. The critic is used in training only, so it may see the whole
state; the actor never does.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch as th
from torch import nn

from sb3_advcomm.nn.encoders import VECTOR_HIDDEN, ConvSpec, make_encoder


def mlp(in_features: int, hidden: Sequence[int], out_features: int) -> nn.Sequential:
    """``Linear -> ReLU`` for every hidden size, then a final ``Linear`` (no activation)."""
    layers: list[nn.Module] = []
    for size in hidden:
        layers += [nn.Linear(in_features, size), nn.ReLU()]
        in_features = size
    layers.append(nn.Linear(in_features, out_features))
    return nn.Sequential(*layers)


class CentralisedCritic(nn.Module):
    """Values ``V^i(s)`` of the agents of one role (the parameters are shared inside the role).

    :param state_shape: ``(C_s, H, W)`` of a grid state, or ``(D_s,)`` of a vector state
    :param local_shape: ``(C, fov, fov)`` of one agent's grid observation, or ``(D,)`` of a vector one
    :param state_filters: convolutions on a grid state
    :param local_filters: convolutions on a grid observation
    :param hidden: hidden sizes of the value MLP
    :param state_hidden: MLP encoder of a vector state
    :param local_hidden: MLP encoder of a vector observation
    """

    def __init__(
        self,
        state_shape: tuple[int, ...],
        local_shape: tuple[int, ...],
        state_filters: Sequence[ConvSpec],
        local_filters: Sequence[ConvSpec],
        hidden: Sequence[int],
        state_hidden: Sequence[int] = VECTOR_HIDDEN,
        local_hidden: Sequence[int] = VECTOR_HIDDEN,
    ) -> None:
        super().__init__()
        self.state_encoder = make_encoder(state_shape, state_filters, state_hidden)
        self.local_encoder = make_encoder(local_shape, local_filters, local_hidden)
        self.head = mlp(self.state_encoder.features_dim + self.local_encoder.features_dim, hidden, 1)
        last = self.head[-1]
        # Normalised-column init of the value layer (the release's ``normc``), zero bias.
        with th.no_grad():
            last.weight.normal_()
            last.weight /= last.weight.norm(dim=1, keepdim=True)
            last.bias.zero_()

    def forward(self, state: th.Tensor, local: th.Tensor) -> th.Tensor:
        """``state``: ``(B, *state_shape)``; ``local``: ``(B, n, *local_shape)``; returns ``(B, n)``."""
        batch, n_agents = local.shape[:2]
        state_features = self.state_encoder(state)  # computed once, shared by the role's agents
        local_features = self.local_encoder(local.flatten(0, 1)).view(batch, n_agents, -1)
        joint = th.cat([state_features.unsqueeze(1).expand(-1, n_agents, -1), local_features], dim=-1)
        return self.head(joint).squeeze(-1)
