"""Batched layout generators: obstacle maps and start cells for many worlds at once.

Every random draw comes from the world's own generator, in a fixed order, so world ``i`` of a
batch reproduces a single env seeded the same way; the arithmetic after the draws is done for all
resetting worlds together.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from sb3_advcomm.envs.config import FREE_FRACTION, TaskConfig, warehouse_obstacles

#: Row and column change of the carving random walk's four moves: up, down, left, right.
_WALK_ROWS = np.array([-1, 1, 0, 0], dtype=np.int32)
_WALK_COLS = np.array([0, 0, -1, 1], dtype=np.int32)
#: Tries of the widening Gaussian scatter before a uniform free cell is taken.
SCATTER_TRIES = 32


def _fold(x: np.ndarray, size: int) -> np.ndarray:
    """Map an unbounded walk coordinate into ``0..size-1`` by reflection at the borders."""
    y = np.mod(x, 2 * size)
    return np.where(y >= size, 2 * size - 1 - y, y)


def random_walk_obstacles(rngs: Sequence[np.random.Generator], size: int) -> np.ndarray:
    """Obstacle maps ``(R, size, size)`` whose free space a random walk carved.

    The walk starts on a uniform cell, moves in the four directions with equal probability, is
    reflected at the border (by folding) and stops once ``ceil(0.6 * size^2)`` distinct cells are
    free, so the free space is connected. All walks are folded, deduplicated and cut together.
    """
    n_cells = size * size
    target = math.ceil(FREE_FRACTION * n_cells)
    length = 4 * n_cells  # enough for ~90% of walks on 24x24; the rest walk again, twice as long
    obstacles = np.ones((len(rngs), size, size), dtype=bool)
    pending = np.arange(len(rngs))
    while pending.size:
        starts = np.stack([rngs[i].integers(0, size, 2) for i in pending]).astype(np.int32)
        directions = np.stack([rngs[i].integers(0, 4, length) for i in pending])
        fold = _fold(np.arange(-length, size + length, dtype=np.int32), size)  # lookup table
        rows = np.zeros((pending.size, length + 1), dtype=np.int32)
        cols = np.zeros_like(rows)
        rows[:, 1:], cols[:, 1:] = _WALK_ROWS[directions], _WALK_COLS[directions]
        rows = fold[rows.cumsum(axis=1, dtype=np.int32) + (starts[:, :1] + length)]
        cols = fold[cols.cumsum(axis=1, dtype=np.int32) + (starts[:, 1:] + length)]
        # First visit of every cell, over all walks in one flat (fast) unbuffered minimum.
        cells = rows * size + cols + (np.arange(pending.size, dtype=np.int32) * n_cells)[:, None]
        first_visit = np.full(pending.size * n_cells, length + 1, dtype=np.int32)
        times = np.broadcast_to(np.arange(length + 1, dtype=np.int32), cells.shape)
        np.minimum.at(first_visit, cells.ravel(), times.ravel())
        first_visit = first_visit.reshape(pending.size, n_cells)
        cutoff = np.partition(first_visit, target - 1, axis=1)[:, target - 1]
        done = cutoff <= length
        free = first_visit <= cutoff[:, None]
        obstacles[pending[done]] = ~free[done].reshape(-1, size, size)
        pending = pending[~done]  # walks too short to reach the target draw again, longer
        length *= 2
    return obstacles


def split_obstacles(size: int, opening: bool) -> np.ndarray:
    """A wall down column ``size//2``, open at row ``size//2`` when ``opening``."""
    obstacles = np.zeros((size, size), dtype=bool)
    obstacles[:, size // 2] = True
    if opening:
        obstacles[size // 2, size // 2] = False
    return obstacles


def obstacle_maps(config: TaskConfig, rngs: Sequence[np.random.Generator]) -> np.ndarray:
    """Fresh obstacle maps ``(R, H, W)`` for the task, one per generator."""
    size = config.world_size
    if config.task == "coverage":
        return random_walk_obstacles(rngs, size)
    if config.task == "path_planning":
        fixed = warehouse_obstacles(size)
    else:
        fixed = split_obstacles(size, opening=config.task == "split_coverage")
    return np.broadcast_to(fixed, (len(rngs), size, size)).copy()


def start_regions(config: TaskConfig) -> list[tuple[np.ndarray, np.ndarray]]:
    """``(agent indices, region mask (H, W))`` per group of agents that scatter around one center."""
    size = config.world_size
    everyone = np.arange(config.n_agents)
    region = np.ones(config.shape, dtype=bool)
    if config.task == "split_coverage":
        region[:, size // 3 :] = False
    elif config.task == "split_non_shared":
        left = region.copy()
        left[:, size // 3 :] = False
        right = np.zeros(config.shape, dtype=bool)
        right[:, size - size // 3 :] = True
        groups = [(everyone[: config.n_self_interested], left), (everyone[config.n_self_interested :], right)]
        return [(agents, mask) for agents, mask in groups if agents.size]
    return [(everyone, region)]


def scatter_starts(config: TaskConfig, obstacles: np.ndarray, rngs: Sequence[np.random.Generator]) -> np.ndarray:
    """Coverage starts ``(R, N, 2)``: each group scattered around one random free cell of its region.

    Agent ``i`` tries ``center + round(sigma_k * z)`` with ``sigma_k = 1 + 0.5 k`` and keeps the
    first try on a free cell of its region (agents may share cells).
    """
    n_worlds, size = obstacles.shape[0], config.world_size
    positions = np.zeros((n_worlds, config.n_agents, 2), dtype=np.int64)
    sigma = (1.0 + 0.5 * np.arange(SCATTER_TRIES))[None, :, None, None]
    for agents, region in start_regions(config):
        allowed = ~obstacles & region  # (R, H, W)
        counts = allowed.reshape(n_worlds, -1).sum(axis=1)
        if np.any(counts == 0):
            raise ValueError("the obstacle map leaves no free start cell in an agents' start region")
        centers, noise = [], []
        for w, rng in enumerate(rngs):
            cell = np.flatnonzero(allowed[w])[rng.integers(counts[w])]
            centers.append(divmod(int(cell), size))
            noise.append(rng.standard_normal((SCATTER_TRIES, agents.size, 2)))
        tries = np.asarray(centers)[:, None, None, :] + np.round(sigma * np.stack(noise)).astype(np.int64)
        inside = np.all((tries >= 0) & (tries < size), axis=-1)  # (R, tries, agents)
        clipped = np.clip(tries, 0, size - 1)
        worlds = np.arange(n_worlds)[:, None, None]
        ok = inside & allowed[worlds, clipped[..., 0], clipped[..., 1]]
        first = ok.argmax(axis=1)  # (R, agents)
        chosen = np.take_along_axis(clipped, first[:, None, :, None], axis=1)[:, 0]
        for w, a in zip(*np.nonzero(~ok.any(axis=1)), strict=True):  # all tries missed: uniform cell
            cell = np.flatnonzero(allowed[w])[rngs[w].integers(counts[w])]
            chosen[w, a] = divmod(int(cell), size)
        positions[:, agents] = chosen
    return positions


def distinct_cells(obstacles: np.ndarray, n_cells: int, rngs: Sequence[np.random.Generator]) -> np.ndarray:
    """``(R, n_cells, 2)`` distinct free cells per world, drawn uniformly without replacement."""
    size = obstacles.shape[-1]
    picks = []
    for w, rng in enumerate(rngs):
        free = np.flatnonzero(~obstacles[w])
        if free.size < n_cells:
            raise ValueError(f"the obstacle map has {free.size} free cells, {n_cells} distinct ones are needed")
        picks.append(rng.choice(free, size=n_cells, replace=False))
    cells = np.stack(picks)
    return np.stack([cells // size, cells % size], axis=-1)
