"""Communication links of wrapped envs: from positions, from a callable, and the cuts of the protocol.

The convention is the grid worlds' (``sb3_advcomm.envs.comms``): row ``i`` of an adjacency is what
agent ``i`` receives, ``A[i, j] = 1`` iff ``j``'s messages reach ``i``; no self-loops.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np


def radius_links(positions: np.ndarray, radius: float) -> np.ndarray:
    """0/1 links ``(..., N, N)`` float32 between agents at most ``radius`` apart; positions ``(..., N, 2)``."""
    delta = positions[..., :, None, :] - positions[..., None, :, :]
    within = np.sum(delta * delta, axis=-1) <= radius * radius
    n_agents = positions.shape[-2]
    return (within & ~np.eye(n_agents, dtype=bool)).astype(np.float32)


def check_adjacency(adjacency: object, n_agents: int, name: str = "links") -> np.ndarray:
    """An ``(N, N)`` float32 copy of ``adjacency``; a wrong shape, a value outside [0, 1] or a
    self-loop is a ``ValueError`` naming ``name``."""
    array = np.asarray(adjacency, dtype=np.float32)
    if array.shape != (n_agents, n_agents):
        raise ValueError(f"{name} must give an adjacency of shape (N, N) = ({n_agents}, {n_agents}), got {array.shape}")
    if not np.all(np.isfinite(array)) or array.min(initial=0) < 0 or array.max(initial=0) > 1:
        raise ValueError(f"{name} must give an adjacency with entries in [0, 1]")
    if np.any(np.diagonal(array, axis1=-2, axis2=-1) != 0):
        raise ValueError(
            f"{name} gave an adjacency with a self-loop (non-zero diagonal): an agent's own input is not a link"
        )
    return array.copy()


def cut_links(
    adjacency: np.ndarray,
    active: np.ndarray,
    disabled_comms: Sequence[int] = (),
    disabled_sending: Sequence[int] = (),
    disabled_receiving: Sequence[int] = (),
) -> np.ndarray:
    """``adjacency`` ``(..., N, N)`` with inactive agents' rows and columns cleared, ``disabled_comms``
    cut both ways, ``disabled_sending`` unheard (column cleared) and ``disabled_receiving`` deaf (row
    cleared): the grid worlds' keywords of the same names, applied to any env's links."""
    out = adjacency * active[..., :, None] * active[..., None, :]
    silent = sorted(set(disabled_comms) | set(disabled_sending))
    deaf = sorted(set(disabled_comms) | set(disabled_receiving))
    if silent:
        out[..., :, silent] = 0
    if deaf:
        out[..., deaf, :] = 0
    return out


def check_agent_indices(name: str, value: Iterable[int], n_agents: int) -> tuple[int, ...]:
    """Sorted distinct agent indices in ``0..N-1``; anything else is a ``ValueError`` naming ``name``."""
    if isinstance(value, (str, bytes)):
        raise ValueError(f"{name} must be a list of agent indices in 0..{n_agents - 1}, got {value!r}")
    try:
        indices = [int(v) for v in value]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a list of agent indices in 0..{n_agents - 1}, got {value!r}") from None
    bad = [i for i in indices if not 0 <= i < n_agents]
    if bad:
        raise ValueError(f"{name} names agents {bad} outside 0..{n_agents - 1}")
    return tuple(sorted(set(indices)))
