"""Network building blocks: grid encoders, the heterogeneous graph filter, centralised critics."""

from sb3_advcomm.nn.critics import CentralisedCritic
from sb3_advcomm.nn.encoders import BoundsScaler, ConvEncoder
from sb3_advcomm.nn.gnn import HeterogeneousAGNN, HeterogeneousGraphFilter, normalize_adjacency

__all__ = [
    "BoundsScaler",
    "CentralisedCritic",
    "ConvEncoder",
    "HeterogeneousAGNN",
    "HeterogeneousGraphFilter",
    "normalize_adjacency",
]
