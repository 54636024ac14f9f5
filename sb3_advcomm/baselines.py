"""Hand-written policies: the paper's random coverage heuristic and a shortest-path planner.

Both read only what each agent observes (its ``local`` crop), so they are decentralised, and
expose SB3's ``predict`` so that evaluation code can treat them like trained models. Their
*informed* versions act on the same rules with what perfect communication would add (the
observation key ``team`` of ``make_vec_env(..., team_view=True)``): they are not decentralised, and
measure what information about the others is worth to a team.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sb3_advcomm.envs.world import MOVES

#: The four moves (actions 1..4) as (row, col) steps in the crop.
_STEPS = MOVES[1:]


def _batched(observation: dict[str, np.ndarray], reads: tuple[str, ...]) -> tuple[dict[str, np.ndarray], bool]:
    """The keys ``reads`` of the joint observation with a batch dimension, and whether one was added."""
    if not isinstance(observation, dict) or "local" not in observation:
        raise ValueError("observation must be a dict with the key 'local' (the joint observation)")
    if "team" in reads and "team" not in observation:
        raise ValueError(
            "an informed heuristic reads observation['team'] (what perfect communication would tell each agent): "
            "make the env with make_vec_env(..., team_view=True)"
        )
    local = np.asarray(observation["local"])
    if local.ndim not in (4, 5):
        raise ValueError(f"observation['local'] must have shape ([batch,] N, C, fov, fov), got {local.shape}")
    single = local.ndim == 4
    batched = {key: np.asarray(observation[key])[None] if single else np.asarray(observation[key]) for key in reads}
    if "team" in batched and batched["team"].shape != batched["local"].shape[:2] + batched["local"].shape[3:]:
        raise ValueError(
            f"observation['team'] must have shape ([batch,] N, fov, fov), got {np.shape(observation['team'])}"
        )
    return batched, single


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
    """SB3-style ``predict`` around a per-step rule on the observation keys ``reads``."""

    reads: tuple[str, ...] = ("local",)

    def __init__(self, seed: int | None = None):
        self.rng = np.random.default_rng(seed)

    def _act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        raise NotImplementedError

    def predict(
        self,
        observation: dict[str, np.ndarray],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, None]:
        """Actions ``([batch,] N)`` for a joint observation, as ``BaseAlgorithm.predict`` returns."""
        obs, single = _batched(observation, self.reads)
        actions = self._act(obs)
        return (actions[0] if single else actions), None


class RandomCoverageHeuristic(_Heuristic):
    """Step to a random free neighbour the agent has not covered yet, else to a random free one.

    "Covered" is the agent's own coverage (``local`` channel 1): the agent acts on what it
    knows. With no free neighbour it stays.
    """

    def _coverages(self, obs: dict[str, np.ndarray]) -> list[np.ndarray]:
        """Coverage maps ``(B, N, fov, fov)`` in order of preference: the agent steps to a neighbour
        uncovered in the first map that leaves it one."""
        return [obs["local"][:, :, 1]]

    def _act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        free = _neighbours(obs["local"][:, :, 0]) == 0  # (B, N, 4)
        choice = free
        for covered in reversed(self._coverages(obs)):  # the last resort first: earlier maps override
            fresh = free & (_neighbours(covered) == 0)
            choice = np.where(fresh.any(axis=-1, keepdims=True), fresh, choice)
        # A random allowed move: the allowed one with the largest uniform draw.
        draws = np.where(choice, self.rng.random(choice.shape), -1.0)
        return np.where(choice.any(axis=-1), draws.argmax(axis=-1) + 1, 0).astype(np.int64)


class InformedCoverageHeuristic(RandomCoverageHeuristic):
    """The random coverage heuristic that knows the team's coverage: step to a random free neighbour
    that *nobody* has covered yet, else to one the agent itself has not covered, else to a random
    free one.

    Reads ``local`` (obstacles, own coverage) and ``team`` (the global coverage through the agent's
    field of view, ``make_vec_env(..., team_view=True)``). Not decentralised: what the others covered
    is what perfect communication would tell the agent, so its gain over
    :class:`RandomCoverageHeuristic` is what that information is worth to this rule. It keeps its own
    coverage as the second choice because, among cells the team has covered, a walk that avoids its
    own trail leaves covered ground faster than a random one.
    """

    reads = ("local", "team")

    def _coverages(self, obs: dict[str, np.ndarray]) -> list[np.ndarray]:
        return [obs["team"], obs["local"][:, :, 1]]


class ShortestPathHeuristic(_Heuristic):
    """Follow a shortest path (breadth-first, inside the field of view) to the agent's own goal.

    No coordination: other agents are invisible in path planning. A goal outside the view is
    the projected cell on the border; if it cannot be reached, step to the free neighbour
    closest to it (Manhattan), or stay. Distances for all agents come from one batched
    relaxation of the crop, not a Python loop per agent.
    """

    def _blocked(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        """Cells the agent must not enter besides obstacles, ``(B, N, fov, fov)`` bool: none."""
        return np.zeros(obs["local"][:, :, 0].shape, dtype=bool)

    def _act(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        local = obs["local"]
        b, n, _, fov, _ = local.shape
        free = (local[:, :, 0] == 0) & ~self._blocked(obs)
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


class InformedShortestPathHeuristic(ShortestPathHeuristic):
    """The shortest-path planner that knows where the other agents are: the cells they hold now
    count as blocked, so it plans around them and never moves into one (it waits if no other way
    leads closer).

    Reads ``local`` and ``team`` (the other agents' cells through the agent's field of view,
    ``make_vec_env(..., team_view=True)``). Not decentralised: other agents are invisible in path
    planning and only perfect communication would tell where they are, so its gain over
    :class:`ShortestPathHeuristic` is what that information is worth. The agent's own goal stays the
    target even while somebody stands on it (the agent waits next to it).
    """

    reads = ("local", "team")

    def _blocked(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return obs["team"] > 0


def heuristic_for(task: str, seed: int | None = None, informed: bool = False) -> _Heuristic:
    """The baseline of a task: shortest paths for path planning, the random heuristic otherwise;
    ``informed``: its version with perfect information about the others (reads ``team``)."""
    if task == "path_planning":
        return InformedShortestPathHeuristic(seed) if informed else ShortestPathHeuristic(seed)
    return InformedCoverageHeuristic(seed) if informed else RandomCoverageHeuristic(seed)
