"""Hand-written policies: the paper's random coverage heuristic and a shortest-path planner.

Both read only what each agent observes (its ``local`` crop), so they are decentralised, and
expose SB3's ``predict`` so that evaluation code can treat them like trained models.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_advcomm.envs.world import MOVES

#: The four moves (actions 1..4) as (row, col) steps in the crop.
_STEPS = MOVES[1:]


def _batched(observation: dict[str, np.ndarray]) -> tuple[np.ndarray, bool]:
    """The ``local`` observation with a batch dimension, and whether one was added."""
    if not isinstance(observation, dict) or "local" not in observation:
        raise ValueError("observation must be a dict with the key 'local' (the joint observation)")
    local = np.asarray(observation["local"])
    if local.ndim == 4:
        return local[None], True
    if local.ndim != 5:
        raise ValueError(f"observation['local'] must have shape ([batch,] N, C, fov, fov), got {local.shape}")
    return local, False


def _neighbours(grid: np.ndarray, fill: int = 1) -> np.ndarray:
    """``grid[..., c + dr, c + dc]`` for the four moves around the crop centre ``c``: ``(..., 4)``.

    Neighbours beyond the crop (a crop of side 1 or 2) read as ``fill``.
    """
    fov = grid.shape[-1]
    centre = fov // 2
    values = []
    for dr, dc in _STEPS:
        r, c = centre + dr, centre + dc
        inside = 0 <= r < fov and 0 <= c < fov
        values.append(grid[..., r, c] if inside else np.full(grid.shape[:-2], fill, dtype=grid.dtype))
    return np.stack(values, axis=-1)


class _Heuristic:
    """SB3-style ``predict`` around a per-step rule."""

    def __init__(self, seed: int | None = None):
        self.rng = np.random.default_rng(seed)

    def _act(self, local: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def predict(
        self,
        observation: dict[str, np.ndarray],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, None]:
        """Actions ``([batch,] N)`` for a joint observation, as ``BaseAlgorithm.predict`` returns."""
        local, single = _batched(observation)
        actions = self._act(local)
        return (actions[0] if single else actions), None


class RandomCoverageHeuristic(_Heuristic):
    """Step to a random free neighbour the agent has not covered yet, else to a random free one.

    "Covered" is the agent's own coverage (``local`` channel 1): the agent acts on what it
    knows. With no free neighbour it stays.
    """

    def _act(self, local: np.ndarray) -> np.ndarray:
        free = _neighbours(local[:, :, 0]) == 0  # (B, N, 4)
        fresh = free & (_neighbours(local[:, :, 1]) == 0)
        choice = np.where(fresh.any(axis=-1, keepdims=True), fresh, free)
        # A random allowed move: the allowed one with the largest uniform draw.
        draws = np.where(choice, self.rng.random(choice.shape), -1.0)
        return np.where(choice.any(axis=-1), draws.argmax(axis=-1) + 1, 0).astype(np.int64)


class ShortestPathHeuristic(_Heuristic):
    """Follow a shortest path (breadth-first, inside the field of view) to the agent's own goal.

    No coordination: other agents are invisible in path planning. A goal outside the view is
    the projected cell on the border; if it cannot be reached, step to the free neighbour
    closest to it (Manhattan), or stay. Distances for all agents come from one batched
    relaxation of the crop, not a Python loop per agent.
    """

    def _act(self, local: np.ndarray) -> np.ndarray:
        b, n, _, fov, _ = local.shape
        free = local[:, :, 0] == 0
        goal = local[:, :, 1] > 0
        has_goal = goal.reshape(b, n, -1).any(axis=-1)
        far = fov * fov + 1
        dist = np.where(goal, 0, far).astype(np.int64)
        passable = free | goal
        for _ in range(fov * fov):
            padded = np.pad(dist, ((0, 0), (0, 0), (1, 1), (1, 1)), constant_values=far)
            best = np.minimum.reduce(
                [padded[..., :-2, 1:-1], padded[..., 2:, 1:-1], padded[..., 1:-1, :-2], padded[..., 1:-1, 2:]]
            )
            relaxed = np.where(passable, np.minimum(dist, best + 1), far)
            if np.array_equal(relaxed, dist):
                break
            dist = relaxed
        centre = fov // 2
        here = dist[:, :, centre, centre]
        free_next = _neighbours(free, fill=False)
        step_dist = np.where(free_next, _neighbours(dist, fill=far), far)
        along_path = (step_dist.min(axis=-1) < here) & (here < far)
        # Fallback: greedy Manhattan step towards the goal cell.
        flat = goal.reshape(b, n, -1).argmax(axis=-1)
        goal_rc = np.stack([flat // fov, flat % fov], axis=-1) - centre  # (B, N, 2) offsets
        manhattan = np.abs(goal_rc[:, :, None, :] - _STEPS[None, None]).sum(axis=-1)  # (B, N, 4)
        current = np.abs(goal_rc).sum(axis=-1, keepdims=True)
        greedy_ok = free_next & (manhattan < current)
        greedy = np.where(greedy_ok, manhattan, far)
        actions = np.where(
            along_path,
            step_dist.argmin(axis=-1) + 1,
            np.where(greedy_ok.any(axis=-1), greedy.argmin(axis=-1) + 1, 0),
        )
        return np.where(has_goal & (here > 0), actions, 0).astype(np.int64)


def heuristic_for(task: str, seed: int | None = None) -> _Heuristic:
    """The baseline of a task: shortest paths for path planning, the random heuristic otherwise."""
    if task == "path_planning":
        return ShortestPathHeuristic(seed)
    return RandomCoverageHeuristic(seed)
