"""The communication graph: who can send messages to whom, for many worlds at once.

Row ``i`` of an adjacency is what agent ``i`` receives: ``A[i, j] = 1`` iff ``j``'s messages reach
``i``. Links are symmetric unless a one-way cut (:func:`one_way_cut`) removes one direction.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

#: Factor by which ``ensure_connectivity`` grows the range until the graph is connected.
RANGE_GROWTH = 1.1


def _connected(links: np.ndarray, participating: np.ndarray) -> np.ndarray:
    """Per world: do the participating agents form one connected component? ``(B,)`` bool."""
    n = links.shape[-1]
    reach = (links | np.eye(n, dtype=bool)).astype(np.float32)
    for _ in range(max(1, int(np.ceil(np.log2(max(n, 2)))))):
        reach = np.minimum(reach @ reach, 1.0)  # paths of up to twice the length
    pair = participating[:, :, None] & participating[:, None, :]
    return np.all((reach > 0) | ~pair, axis=(1, 2))


def adjacency(
    positions: np.ndarray, participating: np.ndarray, comm_range: float, ensure_connectivity: bool
) -> np.ndarray:
    """0/1 adjacency ``(B, N, N)`` float32: i~j iff both participate and squared distance < range^2.

    With ``ensure_connectivity`` the range of each world starts at ``comm_range`` and is
    multiplied by 1.1 until its participating agents are connected.
    """
    n_worlds, n_agents, _ = positions.shape
    delta = positions[:, :, None, :] - positions[:, None, :, :]
    sq_dist = np.sum(delta * delta, axis=-1)
    pair = participating[:, :, None] & participating[:, None, :] & ~np.eye(n_agents, dtype=bool)
    radius = np.full(n_worlds, float(comm_range))
    links = pair & (sq_dist < np.square(radius)[:, None, None])
    if ensure_connectivity:
        pending = ~_connected(links, participating)
        while pending.any():
            radius[pending] *= RANGE_GROWTH
            grown = pair[pending] & (sq_dist[pending] < np.square(radius[pending])[:, None, None])
            links[pending] = grown
            pending[pending] = ~_connected(grown, participating[pending])
    return links.astype(np.float32)


def one_way_cut(links: np.ndarray, not_sending: Sequence[int], not_receiving: Sequence[int]) -> np.ndarray:
    """A copy of ``links`` ``(B, N, N)`` with column ``j`` cleared for ``j`` in ``not_sending`` (nobody
    hears ``j``) and row ``i`` for ``i`` in ``not_receiving`` (``i`` hears nobody). Both for an agent is
    ``disabled_comms`` without range growth."""
    cut = links.copy()
    cut[:, :, list(not_sending)] = 0
    cut[:, list(not_receiving), :] = 0
    return cut
