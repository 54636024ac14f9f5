"""Layout generators and the communication graph, unit by unit."""

from collections import deque

import numpy as np
import pytest

from sb3_advcomm.envs import maps
from sb3_advcomm.envs.comms import adjacency
from sb3_advcomm.envs.config import TaskConfig, warehouse_obstacles


def _connected(free: np.ndarray) -> bool:
    cells = [tuple(c) for c in np.argwhere(free)]
    seen, queue = {cells[0]}, deque([cells[0]])
    while queue:
        r, c = queue.popleft()
        for nxt in ((r + 1, c), (r - 1, c), (r, c + 1), (r, c - 1)):
            if 0 <= nxt[0] < free.shape[0] and 0 <= nxt[1] < free.shape[1] and free[nxt] and nxt not in seen:
                seen.add(nxt)
                queue.append(nxt)
    return len(seen) == len(cells)


@pytest.mark.parametrize("size", [4, 7, 24])
def test_random_walk_maps_are_connected_with_60_percent_free(size):
    rngs = [np.random.default_rng(seed) for seed in range(20)]
    obstacles = maps.random_walk_obstacles(rngs, size)
    for world in obstacles:
        assert (~world).sum() == int(np.ceil(0.6 * size * size))
        assert _connected(~world)


def test_batched_maps_equal_one_at_a_time():
    together = maps.random_walk_obstacles([np.random.default_rng(s) for s in range(6)], 24)
    alone = [maps.random_walk_obstacles([np.random.default_rng(s)], 24)[0] for s in range(6)]
    assert np.array_equal(together, np.stack(alone))


def test_fixed_maps():
    split = maps.split_obstacles(24, opening=True)
    assert split[:, 12].sum() == 23 and not split[12, 12] and split.sum() == 23
    assert maps.split_obstacles(24, opening=False)[:, 12].all()
    shelves = warehouse_obstacles(12)
    assert shelves.sum() == 40
    assert set(np.flatnonzero(shelves.any(axis=1))) == {1, 3, 5, 7, 9}
    assert set(np.flatnonzero(shelves[1])) == {1, 2, 3, 4, 7, 8, 9, 10}


@pytest.mark.parametrize("task", ["coverage", "split_coverage", "split_non_shared"])
def test_scattered_starts_are_free_and_in_their_region(task):
    config = TaskConfig.make(task)
    rngs = [np.random.default_rng(s) for s in range(30)]
    obstacles = maps.obstacle_maps(config, rngs)
    starts = maps.scatter_starts(config, obstacles, rngs)
    worlds = np.arange(30)[:, None]
    assert not obstacles[worlds, starts[..., 0], starts[..., 1]].any()
    for agents, region in maps.start_regions(config):
        assert region[starts[:, agents, 0], starts[:, agents, 1]].all()
    if task == "split_non_shared":
        assert (starts[:, 0, 1] < 8).all() and (starts[:, 1:, 1] >= 16).all()
    # each group is scattered around one centre: it starts close together (sigma starts at 1)
    for agents, _ in maps.start_regions(config):
        group = starts[:, agents]
        spread = np.abs(group[:, :, None] - group[:, None, :]).max(axis=(1, 2, 3))
        assert np.median(spread) <= 4


def test_distinct_cells_are_distinct_and_free():
    obstacles = np.stack([warehouse_obstacles(12)] * 10)
    cells = maps.distinct_cells(obstacles, 32, [np.random.default_rng(s) for s in range(10)])
    for world in cells:
        assert len({tuple(c) for c in world}) == 32
        assert not warehouse_obstacles(12)[world[:, 0], world[:, 1]].any()
    with pytest.raises(ValueError, match="free cells"):
        maps.distinct_cells(obstacles[:1], 105, [np.random.default_rng(0)])


def test_adjacency_strict_range_and_participation():
    positions = np.array([[[0, 0], [0, 3], [4, 0], [0, 8]]])
    everyone = np.ones((1, 4), dtype=bool)
    links = adjacency(positions, everyone, 3.0, ensure_connectivity=False)[0]
    assert links.dtype == np.float32
    assert links[0, 1] == 0  # distance exactly 3 is not < 3
    assert adjacency(positions, everyone, 3.01, False)[0][0, 1] == 1
    assert np.array_equal(links, links.T) and not links.diagonal().any()
    some = np.array([[True, True, False, True]])
    links = adjacency(positions, some, 100.0, False)[0]
    assert not links[2].any() and not links[:, 2].any() and links[0, 1] == links[0, 3] == 1


def test_ensure_connectivity_grows_range_by_10_percent_steps():
    positions = np.array([[[0, 0], [0, 5]]])
    everyone = np.ones((1, 2), dtype=bool)
    assert adjacency(positions, everyone, 2.0, False)[0, 0, 1] == 0
    assert adjacency(positions, everyone, 2.0, True)[0, 0, 1] == 1
    # 4.6 * 1.1 = 5.06 > 5 links after one growth; a third agent at distance 5.5 stays out
    # of reach until the range exceeds 5.5 (4.6 * 1.1^2 = 5.566)
    three = np.array([[[0, 0], [0, 5], [0, 11]]])
    grown = adjacency(three, np.ones((1, 3), dtype=bool), 4.6, True)[0]
    assert grown[0, 1] == grown[1, 2] == 1 and grown[0, 2] == 0
    # non-participants do not need to be connected
    apart = np.array([[[0, 0], [0, 1], [0, 20]]])
    part = np.array([[True, True, False]])
    assert adjacency(apart, part, 2.0, True)[0].sum() == 2
