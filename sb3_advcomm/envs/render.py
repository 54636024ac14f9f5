"""Pictures of one world: obstacles, coverage per agent, agents, goals and communication links."""

from __future__ import annotations

import numpy as np

from sb3_advcomm.envs.world import GridWorlds

CELL = 16  #: pixels per grid cell
OBSTACLE = np.array([40, 40, 40], dtype=np.uint8)
FREE = np.array([245, 245, 245], dtype=np.uint8)
SELF_INTERESTED = np.array([214, 39, 40], dtype=np.uint8)  # red
TEAM = np.array([31, 119, 180], dtype=np.uint8)  # blue
LINK = np.array([120, 120, 120], dtype=np.uint8)


def agent_colours(n_agents: int, n_self_interested: int) -> np.ndarray:
    """One colour per agent: reds for the self-interested role, blues for the team."""
    colours = np.empty((n_agents, 3), dtype=np.float64)
    for agent in range(n_agents):
        base = SELF_INTERESTED if agent < n_self_interested else TEAM
        shade = 0.75 + 0.5 * ((agent * 0.618) % 1.0)  # tell team members apart
        colours[agent] = np.clip(base * shade, 0, 255)
    return colours.astype(np.uint8)


def _line(
    frame: np.ndarray, start: tuple[float, float], end: tuple[float, float], colour: np.ndarray, width: int = 1
) -> None:
    """A line ``width`` pixels thick between two pixel coordinates (row, col)."""
    length = int(max(abs(end[0] - start[0]), abs(end[1] - start[1]))) + 1
    rows = np.linspace(start[0], end[0], length).round().astype(int)
    cols = np.linspace(start[1], end[1], length).round().astype(int)
    low = -(width // 2)
    for dr in range(low, low + width):
        for dc in range(low, low + width):
            frame[np.clip(rows + dr, 0, frame.shape[0] - 1), np.clip(cols + dc, 0, frame.shape[1] - 1)] = colour


def cell_for_width(size: int, min_width: int) -> int:
    """The smallest cell (>= 8 pixels) that makes a ``size`` x ``size`` world at least ``min_width`` pixels wide."""
    return max(8, -(-min_width // size))


def render_world(
    worlds: GridWorlds, world: int = 0, adjacency: np.ndarray | None = None, cell: int = CELL
) -> np.ndarray:
    """An RGB frame ``(H * cell, W * cell, 3)`` uint8 of world ``world`` (``cell`` >= 8 pixels)."""
    cfg, size = worlds.config, worlds.size
    if cell < 8:
        raise ValueError(f"cell must be >= 8 pixels, got {cell}")
    colours = agent_colours(cfg.n_agents, cfg.n_self_interested)
    grid = np.where(worlds.obstacles[world][..., None], OBSTACLE, FREE).astype(np.float64)
    active = np.flatnonzero(worlds.active)
    if cfg.is_coverage:  # tint each agent's own coverage with its colour
        own = worlds._padded_coverage[world, :, worlds.pad : worlds.pad + size, worlds.pad : worlds.pad + size]
        for agent in active:
            mask = own[agent].astype(bool)
            grid[mask] = 0.55 * grid[mask] + 0.45 * colours[agent]
        if not worlds.paying.all():  # shade the cells that do not pay
            grid[~worlds.paying & ~worlds.obstacles[world]] *= 0.85
    frame = np.kron(grid.astype(np.uint8), np.ones((cell, cell, 1), dtype=np.uint8))
    frame[::cell] = frame[::cell] * 0.9  # faint grid lines
    frame[:, ::cell] = frame[:, ::cell] * 0.9
    centre = worlds.positions[world] * cell + cell // 2
    if adjacency is None:
        adjacency = worlds.adjacency(np.array([world]))[0]
    for i, j in zip(*np.nonzero(np.triu(adjacency)), strict=True):
        _line(frame, tuple(centre[i]), tuple(centre[j]), LINK, width=max(1, cell // 12))
    if not cfg.is_coverage:  # goals: hollow squares in the agent's colour
        for agent in active:
            r, c = worlds.goals[world, agent] * cell
            box = frame[r + 1 : r + cell - 1, c + 1 : c + cell - 1]
            box[[0, 1, -2, -1]] = colours[agent]
            box[:, [0, 1, -2, -1]] = colours[agent]
    for agent in active:
        r, c = worlds.positions[world, agent] * cell
        colour = SELF_INTERESTED if agent < cfg.n_self_interested else TEAM
        m = cell // 4
        frame[r + m : r + cell - m, c + m : c + cell - m] = colour
    return frame
