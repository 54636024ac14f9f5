"""The batched core: many worlds of one task, stepped, observed and reset with array operations.

Nothing here knows about Gymnasium or SB3; :mod:`sb3_advcomm.envs.joint` (one world) and
:mod:`sb3_advcomm.envs.vec_env` (a batch) wrap it. The rules are written down in ``docs/envs.md``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from sb3_advcomm.envs import maps
from sb3_advcomm.envs.comms import adjacency, one_way_cut
from sb3_advcomm.envs.config import IDLE_LIMIT, TaskConfig

#: Row/column change of each action: stay, col+1, col-1, row-1, row+1.
MOVES = np.array([[0, 0], [0, 1], [0, -1], [-1, 0], [1, 0]], dtype=np.int64)
N_ACTIONS = len(MOVES)
#: Channels of the ``local`` and ``state`` observations.
LOCAL_CHANNELS = 2
STATE_CHANNELS = 4


class GridWorlds:
    """``n_worlds`` worlds of the task ``config``; world ``i`` draws from its own generator."""

    def __init__(self, config: TaskConfig, n_worlds: int, seeds: Sequence[int | None] | None = None):
        if n_worlds < 1:
            raise ValueError(f"n_worlds must be >= 1, got {n_worlds}")
        self.config = config
        self.n_worlds = n_worlds
        self.n_agents = config.n_agents
        size = config.world_size
        self.size = size
        seeds = [None] * n_worlds if seeds is None else list(seeds)
        self.rngs: list[np.random.Generator] = [None] * n_worlds  # type: ignore[list-item]
        self.map_rngs: list[np.random.Generator] = [None] * n_worlds  # type: ignore[list-item]
        self._next_map: list[np.ndarray | None] = [None] * n_worlds
        for world, seed in enumerate(seeds):
            self.seed(world, seed)
        self.active = config.active.copy()
        self.communicating = config.communicating.copy()
        self.is_self_interested = np.arange(self.n_agents) < config.n_self_interested
        # Paying region and the region where an agent never counts as idle (split coverage).
        self.paying = np.ones((size, size), dtype=bool)
        self.idle_free_zone = np.zeros((size, size), dtype=bool)
        if config.task == "split_coverage":
            self.paying[:, : size // 2] = False
            self.idle_free_zone[:, : size // 2] = True
        # State, with obstacles padded by `pad` cells so that every crop is a plain slice.
        fov = config.fov
        self.pad = fov
        self._offset = self.pad - fov // 2
        padded = size + 2 * self.pad
        b, n = n_worlds, self.n_agents
        self.obstacles = np.ones((b, size, size), dtype=bool)
        self._padded_obstacles = np.ones((b, padded, padded), dtype=np.uint8)
        self.positions = np.zeros((b, n, 2), dtype=np.int64)
        self.goals = np.zeros((b, n, 2), dtype=np.int64)
        self.steps = np.zeros(b, dtype=np.int64)
        if config.is_coverage:
            self._padded_coverage = np.zeros((b, n, padded, padded), dtype=np.uint8)  # own coverage
            self.covered = np.zeros((b, size, size), dtype=bool)  # global coverage
            self.idle = np.zeros((b, n), dtype=np.int64)
            self.uncovered_paying = np.zeros(b, dtype=np.int64)
            self._coverage_windows = sliding_window_view(self._padded_coverage, (fov, fov), axis=(2, 3))
        # Every fov x fov crop of the padded maps, as a view: a crop is one index into it.
        self._obstacle_windows = sliding_window_view(self._padded_obstacles, (fov, fov), axis=(1, 2))

    # ----------------------------------------------------------------------------- layouts
    def seed(self, world: int, seed: int | None) -> None:
        """Restart world ``world``'s generators from ``seed``.

        ``rngs[world]`` (starts, goals, coverage contests, path-planning move order) is
        ``default_rng(seed)``; random obstacle maps come from a second stream spawned from the same
        seed, so a world's sequence of maps does not depend on when the maps are generated.
        """
        sequence = np.random.SeedSequence(seed)
        self.rngs[world] = np.random.default_rng(sequence)
        self.map_rngs[world] = np.random.default_rng(sequence.spawn(1)[0])
        self._next_map[world] = None

    # ------------------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """Everything that changes as the worlds reset, step and draw (copies): both generators of every
        world, the maps in stock and every state array. The crop windows are views of the padded maps
        and are not stored (:meth:`load_state_dict` writes the maps in place, so the views stay valid)."""
        return {
            "n_worlds": self.n_worlds,
            "config": self.config,
            "rngs": [rng.bit_generator.state for rng in self.rngs],
            "map_rngs": [rng.bit_generator.state for rng in self.map_rngs],
            "next_map": [None if stock is None else stock.copy() for stock in self._next_map],
            "arrays": {name: value.copy() for name, value in self._state_arrays().items()},
        }

    def _state_arrays(self) -> dict[str, np.ndarray]:
        """The worlds' state arrays by attribute name, the crop windows (views of the padded maps) left out."""
        return {
            name: value
            for name, value in vars(self).items()
            if isinstance(value, np.ndarray) and not name.endswith("_windows")
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Put the worlds back in a state from :meth:`state_dict` of worlds of the same task and count."""
        arrays, current = state["arrays"], self._state_arrays()
        check_saved_worlds(state, self.n_worlds, self.config, current)
        for name, value in arrays.items():
            current[name][...] = value  # in place: the crop windows are views of the padded maps
        self.rngs = [_generator(saved) for saved in state["rngs"]]
        self.map_rngs = [_generator(saved) for saved in state["map_rngs"]]
        self._next_map = [None if stock is None else stock.copy() for stock in state["next_map"]]

    def _draw_maps(self, worlds: np.ndarray) -> np.ndarray:
        """The next obstacle map of each of ``worlds``.

        Random maps are generated ahead, one per world, for every world that has none in stock,
        in one batched call: a world that resets later takes its map from the stock.
        """
        if self.config.task != "coverage":
            return maps.obstacle_maps(self.config, [self.map_rngs[w] for w in worlds])
        empty = [w for w in range(self.n_worlds) if self._next_map[w] is None]
        if any(self._next_map[w] is None for w in worlds):
            fresh = maps.obstacle_maps(self.config, [self.map_rngs[w] for w in empty])
            for w, obstacles in zip(empty, fresh, strict=True):
                self._next_map[w] = obstacles
        drawn = np.stack([self._next_map[w] for w in worlds])
        for w in worlds:
            self._next_map[w] = None
        return drawn

    def reset(self, worlds: np.ndarray | None = None, options: Sequence[dict | None] | None = None) -> None:
        """Draw (or take from ``options``) fresh layouts for ``worlds`` (default: all)."""
        worlds = np.arange(self.n_worlds) if worlds is None else np.asarray(worlds, dtype=np.int64)
        if worlds.size == 0:
            return
        options = [None] * worlds.size if options is None else list(options)
        injected = [self._check_options(opts or {}) for opts in options]
        cfg, size = self.config, self.size
        rngs = [self.rngs[w] for w in worlds]
        # Obstacles: generated for the worlds that got none injected, in one batched call.
        obstacles = np.empty((worlds.size, size, size), dtype=bool)
        need = [k for k, inj in enumerate(injected) if "obstacles" not in inj]
        if need:
            obstacles[need] = self._draw_maps(worlds[need])
        for k, inj in enumerate(injected):
            if "obstacles" in inj:
                obstacles[k] = inj["obstacles"]
        # Starts (and goals): generated where not injected, then checked against the map.
        positions = np.zeros((worlds.size, self.n_agents, 2), dtype=np.int64)
        goals = np.zeros_like(positions)
        n_active = int(self.active.sum())
        need = [k for k, inj in enumerate(injected) if "positions" not in inj]
        if cfg.is_coverage:
            if need:
                positions[need] = maps.scatter_starts(cfg, obstacles[need], [rngs[k] for k in need])
        else:
            need_goals = [k for k, inj in enumerate(injected) if "goals" not in inj]
            for k in sorted(set(need) | set(need_goals)):  # one draw without replacement per world
                inj = injected[k]
                taken = np.zeros((size, size), dtype=bool)
                for key in ("positions", "goals"):
                    if key in inj:
                        taken[inj[key][self.active, 0], inj[key][self.active, 1]] = True
                missing = [key for key in ("positions", "goals") if key not in inj]
                cells = maps.distinct_cells((obstacles[k] | taken)[None], n_active * len(missing), [rngs[k]])[0]
                for i, key in enumerate(missing):
                    target = positions if key == "positions" else goals
                    target[k, self.active] = cells[i * n_active : (i + 1) * n_active]
        for k, inj in enumerate(injected):
            if "positions" in inj:
                positions[k] = inj["positions"]
            if "goals" in inj:
                goals[k] = inj["goals"]
            self._check_layout(obstacles[k], positions[k], goals[k])
        positions[:, ~self.active] = 0
        goals[:, ~self.active] = 0
        self._install(worlds, obstacles, positions, goals)

    def _install(self, worlds: np.ndarray, obstacles: np.ndarray, positions: np.ndarray, goals: np.ndarray):
        """Write checked layouts into the batch state."""
        p, size = self.pad, self.size
        self.obstacles[worlds] = obstacles
        self._padded_obstacles[worlds, p : p + size, p : p + size] = obstacles
        self.positions[worlds] = positions
        self.goals[worlds] = goals
        self.steps[worlds] = 0
        if self.config.is_coverage:
            self._padded_coverage[worlds] = 0
            self.covered[worlds] = False
            self.idle[worlds] = 0
            self._cover(worlds, positions)
            paying_free = (~obstacles & self.paying).reshape(worlds.size, -1).sum(axis=1)
            covered_paying = (self.covered[worlds] & self.paying).reshape(worlds.size, -1).sum(axis=1)
            self.uncovered_paying[worlds] = paying_free - covered_paying

    def _cover(self, worlds: np.ndarray, positions: np.ndarray) -> None:
        """Mark the cells under the active agents as covered, own and global."""
        agents = np.flatnonzero(self.active)
        w = np.repeat(worlds, agents.size)
        a = np.tile(agents, worlds.size)
        rows, cols = positions[:, agents, 0].ravel(), positions[:, agents, 1].ravel()
        self._padded_coverage[w, a, rows + self.pad, cols + self.pad] = 1
        self.covered[w, rows, cols] = True

    def _check_options(self, options: dict[str, Any]) -> dict[str, np.ndarray]:
        """Shape- and type-check injected ``obstacles``/``positions``/``goals``; ignore other keys."""
        if not isinstance(options, dict):
            raise ValueError(f"reset options must be a dict, got {type(options).__name__}")
        size, n = self.size, self.n_agents
        checked: dict[str, np.ndarray] = {}
        if options.get("obstacles") is not None:
            obstacles = np.asarray(options["obstacles"])
            if obstacles.shape != (size, size):
                raise ValueError(f"options['obstacles'] must have shape {(size, size)}, got {obstacles.shape}")
            checked["obstacles"] = obstacles.astype(bool)
        keys = ["positions"] + (["goals"] if not self.config.is_coverage else [])
        if not self.config.is_coverage and options.get("goals") is None and "goals" in options:
            options = {k: v for k, v in options.items() if k != "goals"}
        for key in keys:
            if options.get(key) is None:
                continue
            cells = np.asarray(options[key])
            if cells.shape != (n, 2) or not np.issubdtype(cells.dtype, np.integer):
                raise ValueError(
                    f"options[{key!r}] must be an integer array of shape {(n, 2)} (row, col) per agent, "
                    f"got shape {cells.shape} and dtype {cells.dtype}"
                )
            rows = cells[self.active]
            if np.any((rows < 0) | (rows >= size)):
                raise ValueError(f"options[{key!r}] must lie in 0..{size - 1} (row, col), got {rows.tolist()}")
            checked[key] = cells.astype(np.int64)
        return checked

    def _check_layout(self, obstacles: np.ndarray, positions: np.ndarray, goals: np.ndarray) -> None:
        """Starts (and goals) of active agents on free cells; one per cell in path planning."""
        live = self.active
        for key, cells in (("positions", positions), ("goals", goals)):
            if key == "goals" and self.config.is_coverage:
                continue
            on_obstacle = obstacles[cells[live, 0], cells[live, 1]]
            if np.any(on_obstacle):
                bad = np.flatnonzero(live)[on_obstacle].tolist()
                raise ValueError(f"options[{key!r}]: agents {bad} are placed on obstacles")
            if not self.config.is_coverage:
                flat = cells[live, 0] * self.size + cells[live, 1]
                if np.unique(flat).size != flat.size:
                    raise ValueError(f"options[{key!r}]: path planning allows one agent per cell (and distinct goals)")

    def layout(self, world: int) -> dict[str, np.ndarray]:
        """The current layout of ``world``, in the form ``reset`` options accept."""
        layout = {"obstacles": self.obstacles[world].copy(), "positions": self.positions[world].copy()}
        if not self.config.is_coverage:
            layout["goals"] = self.goals[world].copy()
        return layout

    # ------------------------------------------------------------------------------- step
    def check_actions(self, actions: np.ndarray) -> np.ndarray:
        """Actions as an int array ``(B, N)`` with values in 0..4, or a ``ValueError``."""
        actions = np.asarray(actions)
        expected = (self.n_worlds, self.n_agents)
        integral = np.issubdtype(actions.dtype, np.integer) or (
            np.issubdtype(actions.dtype, np.floating) and np.all(np.mod(actions, 1) == 0)
        )
        if actions.shape != expected or not integral:
            raise ValueError(
                f"actions must be integers of shape {expected}, got shape {actions.shape} and dtype {actions.dtype}"
            )
        actions = actions.astype(np.int64)
        if np.any((actions < 0) | (actions >= N_ACTIONS)):
            raise ValueError(f"actions must lie in 0..{N_ACTIONS - 1} (stay, col+1, col-1, row-1, row+1)")
        return actions

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Advance every world one step: ``(agent rewards (B, N) float32, terminated, truncated)``."""
        actions = self.check_actions(actions)
        if self.config.is_coverage:
            rewards, terminated = self._step_coverage(actions)
        else:
            rewards, terminated = self._step_path_planning(actions)
        self.steps += 1
        truncated = (self.steps >= self.config.max_steps) & ~terminated
        return rewards, terminated, truncated

    def _targets(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Target cells of the moves, and whether each lies on the map and off obstacles."""
        targets = self.positions + MOVES[actions]
        inside = np.all((targets >= 0) & (targets < self.size), axis=-1)
        clipped = np.clip(targets, 0, self.size - 1)
        worlds = np.arange(self.n_worlds)[:, None]
        free = inside & ~self.obstacles[worlds, clipped[..., 0], clipped[..., 1]]
        return clipped, free

    def _step_coverage(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        targets, free = self._targets(actions)
        move = free & self.active
        self.positions = np.where(move[..., None], targets, self.positions)
        rows, cols = self.positions[..., 0], self.positions[..., 1]
        worlds = np.arange(self.n_worlds)[:, None]
        contender = ~self.covered[worlds, rows, cols] & self.paying[rows, cols] & self.active
        # Several agents on one new paying cell: one of them, drawn at random, is paid.
        cell = rows * self.size + cols
        shared = (cell[:, :, None] == cell[:, None, :]) & contender[:, :, None] & contender[:, None, :]
        np.einsum("bii->bi", shared)[...] = False
        winner = contender.copy()
        for w in np.flatnonzero(shared.any(axis=(1, 2))):
            draw = self.rngs[w].random(self.n_agents)
            winner[w] &= ~np.any(shared[w] & (draw[None, :] > draw[:, None]), axis=1)
        rewards = winner.astype(np.float32)
        self._cover(np.arange(self.n_worlds), self.positions)
        self.uncovered_paying -= winner.sum(axis=1)
        self.idle = np.where(winner | ~self.active | self.idle_free_zone[rows, cols], 0, self.idle + 1)
        terminated = self.uncovered_paying <= 0
        if self.config.early_termination:
            terminated |= np.any(self.idle >= IDLE_LIMIT, axis=1)
        return rewards, terminated

    def _move_order(self, agents: np.ndarray) -> np.ndarray:
        """``agents`` (the active ones) of each world in the order their moves resolve, ``(B, len(agents))``.

        ``"random"``: world ``w`` draws ``rngs[w].permutation(agents)`` every step, so no index wins
        contested cells by construction; ``"index"``: ``agents`` as given, the release's order.
        """
        if self.config.move_priority == "index":
            return np.broadcast_to(agents, (self.n_worlds, agents.size))
        return np.stack([rng.permutation(agents) for rng in self.rngs])

    def _step_path_planning(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        targets, free = self._targets(actions)
        worlds = np.arange(self.n_worlds)
        occupied = np.zeros((self.n_worlds, self.size, self.size), dtype=bool)
        agents = np.flatnonzero(self.active)
        cells = self.positions[:, agents].reshape(-1, 2)
        occupied[np.repeat(worlds, agents.size), cells[:, 0], cells[:, 1]] = True
        # Rank by rank, batched over worlds: the agent holding rank k differs from world to world.
        for agent in self._move_order(agents).T:
            row, col = targets[worlds, agent, 0], targets[worlds, agent, 1]
            go = free[worlds, agent] & (actions[worlds, agent] != 0) & ~occupied[worlds, row, col]
            w, a = worlds[go], agent[go]
            old = self.positions[w, a]
            occupied[w, old[:, 0], old[:, 1]] = False
            occupied[w, row[go], col[go]] = True
            self.positions[w, a] = targets[w, a]
        on_goal = np.all(self.positions == self.goals, axis=-1) & self.active
        return on_goal.astype(np.float32), np.zeros(self.n_worlds, dtype=bool)

    # ---------------------------------------------------------------------------- observe
    def observe(self, worlds: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Joint observations ``local``, ``adjacency``, ``state`` of ``worlds`` (default: all)."""
        worlds = np.arange(self.n_worlds) if worlds is None else np.asarray(worlds, dtype=np.int64)
        return {"local": self.local(worlds), "adjacency": self.adjacency(worlds), "state": self.state(worlds)}

    def _corners(self, worlds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Top-left corner (rows, cols), each ``(B, N)``, of every agent's crop in padded coordinates."""
        corner = self.positions[worlds] + self._offset
        return corner[..., 0], corner[..., 1]

    def local(self, worlds: np.ndarray) -> np.ndarray:
        """Egocentric crops ``(B, N, 2, fov, fov)`` uint8: obstacles and the task channel."""
        fov, b, n = self.config.fov, worlds.size, self.n_agents
        positions = self.positions[worlds]
        rows, cols = self._corners(worlds)
        index = worlds[:, None]
        local = np.empty((b, n, LOCAL_CHANNELS, fov, fov), dtype=np.uint8)
        local[:, :, 0] = self._obstacle_windows[index, rows, cols]
        if self.config.is_coverage:
            local[:, :, 1] = self._coverage_windows[index, np.arange(n), rows, cols]
        else:
            local[:, :, 1] = 0
            offset = project_into_view(self.goals[worlds] - positions, fov) + fov // 2
            w, a = np.nonzero(np.broadcast_to(self.active, (b, n)))
            local[w, a, 1, offset[w, a, 0], offset[w, a, 1]] = 1
        local[:, ~self.active] = 0
        return local

    def global_coverage_view(self, worlds: np.ndarray) -> np.ndarray:
        """Each agent's crop of the global coverage ``(B, N, fov, fov)`` uint8 (coverage tasks only).

        ``state`` channel 1 (every cell anybody has covered) seen through the agent's field of view,
        with the crop of ``local`` (zero outside the map, all zero for inactive agents): the team's
        coverage around the agent, which the white-box interpreter's ``global`` target decodes.
        """
        if not self.config.is_coverage:
            raise ValueError(f"global coverage exists in coverage tasks only, not in {self.config.task!r}")
        p, size, fov = self.pad, self.size, self.config.fov
        padded = np.zeros((worlds.size, size + 2 * p, size + 2 * p), dtype=np.uint8)
        padded[:, p : p + size, p : p + size] = self.covered[worlds]
        windows = sliding_window_view(padded, (fov, fov), axis=(1, 2))
        rows, cols = self._corners(worlds)
        view = windows[np.arange(worlds.size)[:, None], rows, cols]  # advanced indexing: a copy
        view[:, ~self.active] = 0
        return view

    def others_view(self, worlds: np.ndarray) -> np.ndarray:
        """Each agent's crop of the cells held by the *other* active agents ``(B, N, fov, fov)`` uint8.

        1 where at least one other active agent stands, with the crop of ``local`` (zero outside the
        map, all zero for inactive agents): where the others are around the agent, which no agent
        observes (other agents are invisible in ``local``) and only communication can tell.
        """
        p, size, fov, b = self.pad, self.size, self.config.fov, worlds.size
        agents = np.flatnonzero(self.active)
        positions = self.positions[worlds]
        counts = np.zeros((b, size + 2 * p, size + 2 * p), dtype=np.int64)
        np.add.at(counts, (np.arange(b)[:, None], positions[:, agents, 0] + p, positions[:, agents, 1] + p), 1)
        windows = sliding_window_view(counts, (fov, fov), axis=(1, 2))
        rows, cols = self._corners(worlds)
        view = windows[np.arange(b)[:, None], rows, cols]  # advanced indexing: a copy
        view[:, agents, fov // 2, fov // 2] -= 1  # the agent itself, always at the centre of its crop
        view[:, ~self.active] = 0
        return np.minimum(view, 1).astype(np.uint8)

    def team_view(self, worlds: np.ndarray) -> np.ndarray:
        """What perfect communication would tell each agent, through its field of view ``(B, N, fov, fov)``.

        Coverage tasks: the global coverage (:meth:`global_coverage_view`), every cell anybody has
        covered; path planning: the cells of the other agents (:meth:`others_view`).
        """
        return self.global_coverage_view(worlds) if self.config.is_coverage else self.others_view(worlds)

    def adjacency(self, worlds: np.ndarray) -> np.ndarray:
        """0/1 communication links ``(B, N, N)`` float32 (see :func:`comms.adjacency`)."""
        participating = np.broadcast_to(self.communicating, (worlds.size, self.n_agents))
        cfg = self.config
        links = adjacency(self.positions[worlds], participating, cfg.comm_range, cfg.ensure_connectivity)
        if cfg.disabled_sending or cfg.disabled_receiving:
            links = one_way_cut(links, cfg.disabled_sending, cfg.disabled_receiving)
        return links

    def state(self, worlds: np.ndarray) -> np.ndarray:
        """Global state ``(B, 4, H, W)`` uint8: obstacles, coverage or goals, SI and team positions."""
        b, size = worlds.size, self.size
        positions = self.positions[worlds]
        state = np.zeros((b, STATE_CHANNELS, size, size), dtype=np.uint8)
        state[:, 0] = self.obstacles[worlds]
        batch = np.arange(b)[:, None]
        if self.config.is_coverage:
            state[:, 1] = self.covered[worlds]
        else:
            agents = np.flatnonzero(self.active)
            goals = self.goals[worlds][:, agents]
            state[batch, 1, goals[..., 0], goals[..., 1]] = 1
        for channel, group in ((2, self.is_self_interested), (3, ~self.is_self_interested)):
            agents = np.flatnonzero(group & self.active)
            cells = (batch * size + positions[:, agents, 0]) * size + positions[:, agents, 1]
            counts = np.bincount(cells.ravel(), minlength=b * size * size)
            state[:, channel] = np.minimum(counts, 255).reshape(b, size, size)
        return state


def project_into_view(offsets: np.ndarray, fov: int) -> np.ndarray:
    """Clamp goal offsets ``(..., 2)`` onto the field of view along the line from the agent.

    The crop reaches ``fov//2`` cells towards negative offsets and ``fov-1-fov//2`` towards
    positive ones. An offset beyond the reach is scaled by ``t = min(reach / |offset|)`` and each
    axis rounded half away from zero, in exact integer arithmetic.
    """
    reach = np.where(offsets < 0, fov // 2, fov - 1 - fov // 2)
    magnitude = np.abs(offsets)
    # t = num / den: the smallest reach/|offset| over the axes, or 1 when the goal is in view.
    ratio_num = np.where(magnitude > 0, reach, 1)
    ratio_den = np.where(magnitude > 0, magnitude, 1)
    use_first = ratio_num[..., 0] * ratio_den[..., 1] <= ratio_num[..., 1] * ratio_den[..., 0]
    num = np.where(use_first, ratio_num[..., 0], ratio_num[..., 1])
    den = np.where(use_first, ratio_den[..., 0], ratio_den[..., 1])
    inside = np.all(magnitude <= reach, axis=-1)
    num, den = np.where(inside, 1, num)[..., None], np.where(inside, 1, den)[..., None]
    scaled = (2 * magnitude * num + den) // (2 * den)  # round(|offset| * t) half away from zero
    return np.sign(offsets) * scaled


def check_saved_worlds(state: dict[str, Any], n_worlds: int, config: TaskConfig, current: dict[str, Any]) -> None:
    """A saved state (``GridWorlds.state_dict``, either core's) must be of ``n_worlds`` worlds of the same
    dynamics and hold arrays of the same names, shapes and dtypes as ``current`` (by name); else a
    ``ValueError`` naming what differs."""
    if state["n_worlds"] != n_worlds or not same_dynamics(state["config"], config):
        raise ValueError(
            f"the saved worlds ({state['n_worlds']} of {state['config']}) are not these worlds ({n_worlds} of {config})"
        )
    arrays = state["arrays"]
    if set(arrays) != set(current):
        raise ValueError(f"the saved worlds hold the arrays {sorted(arrays)}, these worlds {sorted(current)}")
    for name, value in arrays.items():
        target = current[name]
        if target.shape != value.shape or target.dtype != value.dtype:
            raise ValueError(
                f"saved world array {name!r} has shape {value.shape} and dtype {value.dtype}, "
                f"these worlds' {target.shape} and {target.dtype}"
            )


def same_dynamics(a: TaskConfig, b: TaskConfig) -> bool:
    """Do two task settings define the same worlds (everything but ``render_mode``)?"""
    return dataclasses.replace(a, render_mode=None) == dataclasses.replace(b, render_mode=None)


def _generator(state: dict[str, Any]) -> np.random.Generator:
    """A numpy ``Generator`` whose bit generator (named in ``state``) is in ``state``."""
    bit_generator = getattr(np.random, state["bit_generator"])()
    bit_generator.state = state
    return np.random.Generator(bit_generator)
