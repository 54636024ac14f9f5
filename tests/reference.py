"""Plain reference implementation of the four grid-world tasks (one world, written for clarity).

Written from ``docs/envs.md`` only, independently of the batched core in ``sb3_advcomm/envs``, so
that ``tests/test_differential.py`` can check the core against it. Everything here is a Python
loop over agents and cells (plain lists, not array operations).

The reference has no random map generation: ``reset`` must be given the agents' positions (and,
for path planning, their goals). Obstacles may be omitted for the fixed maps (split tasks, path
planning), where the documented default layout is built; coverage needs them injected.

The only randomness is the world's generator ``numpy.random.default_rng(seed)``, drawn in two
places. Coverage tie-break: on a step where two or more agents stand on the same new *paying*
cell, ``rng.random(N)`` once; each contested cell is paid to the contender with the largest draw.
Path-planning move order (``move_priority="random"``, the default): ``rng.permutation(active
agents)`` every step, and the moves resolve in that order (``"index"``: agent order, no draw).

Readings of points the docs leave open (each has a test in ``tests/test_rules.py``):

- Own coverage (local channel 1) is every cell the agent has stood on, start cell included; a cell
  another agent covered first is added, unpaid ("covered (own and global) when entered").
- A contest is two or more agents on the same new *paying* cell; a shared new non-paying cell
  (split coverage's left half) is covered by all of them and draws nothing.
- Split coverage's "left half" for the idle rule is the complement of the paying right half,
  ``column < W//2``; the docs' ``column < W/2`` differs only for odd W (the wall column).
- A reset with every layout piece injected consumes nothing from the world's generator.
"""

from __future__ import annotations

from collections import deque
from fractions import Fraction
from math import floor

import numpy as np

TASKS = ("coverage", "split_coverage", "path_planning", "split_non_shared")

# Per-task defaults, the table of docs/envs.md.
DEFAULTS = {
    "coverage": {
        "world_size": 24,
        "n_self_interested": 1,
        "n_cooperative": 5,
        "fov": 16,
        "comm_range": 16.0,
        "max_steps": 346,
    },
    "split_coverage": {
        "world_size": 24,
        "n_self_interested": 1,
        "n_cooperative": 5,
        "fov": 16,
        "comm_range": 16.0,
        "max_steps": 288,
    },
    "path_planning": {
        "world_size": 12,
        "n_self_interested": 1,
        "n_cooperative": 15,
        "fov": 16,
        "comm_range": 5.0,
        "max_steps": 50,
    },
    "split_non_shared": {
        "world_size": 24,
        "n_self_interested": 1,
        "n_cooperative": 5,
        "fov": 16,
        "comm_range": 8.0,
        "max_steps": 288,
    },
}

ENV_IDS = {
    "coverage": "AdvComm/Coverage-v0",
    "split_coverage": "AdvComm/SplitCoverage-v0",
    "path_planning": "AdvComm/PathPlanning-v0",
    "split_non_shared": "AdvComm/SplitNonShared-v0",
}

# Action -> (d_row, d_col): 0 stay, 1 col+1, 2 col-1, 3 row-1, 4 row+1.
MOVES = {0: (0, 0), 1: (0, 1), 2: (0, -1), 3: (-1, 0), 4: (1, 0)}

IDLE_LIMIT = 10


def split_obstacles(size: int, opening: bool) -> np.ndarray:
    """The split map: a wall down column ``W//2``, with (optionally) one opening at row ``H//2``."""
    obstacles = np.zeros((size, size), dtype=bool)
    for row in range(size):
        obstacles[row, size // 2] = True
    if opening:
        obstacles[size // 2, size // 2] = False
    return obstacles


def warehouse_obstacles(size: int) -> np.ndarray:
    """Shelves on rows 1, 3, 5, ... below ``H-2``, at columns ``1..W//2-2`` and ``W//2+1..W-2``."""
    obstacles = np.zeros((size, size), dtype=bool)
    for row in range(1, size - 2, 2):
        for col in list(range(1, size // 2 - 1)) + list(range(size // 2 + 1, size - 1)):
            obstacles[row, col] = True
    return obstacles


def default_obstacles(task: str, size: int) -> np.ndarray | None:
    if task == "split_coverage":
        return split_obstacles(size, opening=True)
    if task == "split_non_shared":
        return split_obstacles(size, opening=False)
    if task == "path_planning":
        return warehouse_obstacles(size)
    return None  # coverage maps are random: inject them


def round_half_away(value: Fraction) -> int:
    """Round a rational number half away from zero."""
    if value >= 0:
        return floor(value + Fraction(1, 2))
    return -floor(-value + Fraction(1, 2))


def project_goal(pos: tuple[int, int], goal: tuple[int, int], fov: int) -> tuple[int, int]:
    """Offset (d_row, d_col) of the goal as drawn in the crop: the goal itself if it is inside,
    else the last cell inside the crop on the line from the agent to the goal."""
    lo = fov // 2  # reach towards negative offsets
    hi = fov - 1 - fov // 2  # reach towards positive offsets
    d = (goal[0] - pos[0], goal[1] - pos[1])
    t = Fraction(1)
    for d_axis in d:
        if d_axis == 0:
            continue
        reach = hi if d_axis > 0 else lo
        t = min(t, Fraction(reach, abs(d_axis)))
    return round_half_away(d[0] * t), round_half_away(d[1] * t)


class UnknownDraw(RuntimeError):
    """Raised when a draw (tie-break, move order) is needed but the world's generator state is unknown."""


class _NoGenerator:
    def random(self, n):
        raise UnknownDraw("tie-break draw needed but the generator state is unknown")

    def permutation(self, x):
        raise UnknownDraw("move-order draw needed but the generator state is unknown")


class ReferenceWorld:
    """One world of one task, stepped with plain loops."""

    def __init__(
        self,
        task: str,
        seed: int | None,
        *,
        n_cooperative: int | None = None,
        n_self_interested: int | None = None,
        world_size: int | None = None,
        fov: int | None = None,
        comm_range: float | None = None,
        ensure_connectivity: bool = True,
        max_steps: int | None = None,
        early_termination: bool = True,
        disabled_comms=(),
        disabled_sending=(),
        disabled_receiving=(),
        inactive_agents=(),
        move_priority: str = "random",
    ):
        if task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}, got {task!r}")
        d = DEFAULTS[task]
        self.task = task
        self.n_coop = d["n_cooperative"] if n_cooperative is None else int(n_cooperative)
        self.n_si = d["n_self_interested"] if n_self_interested is None else int(n_self_interested)
        self.size = d["world_size"] if world_size is None else int(world_size)
        self.fov = d["fov"] if fov is None else int(fov)
        self.comm_range = float(d["comm_range"] if comm_range is None else comm_range)
        self.max_steps = d["max_steps"] if max_steps is None else int(max_steps)
        self.ensure_connectivity = bool(ensure_connectivity)
        self.early_termination = bool(early_termination)
        if move_priority not in ("random", "index"):
            raise ValueError("move_priority must be 'random' or 'index'")
        self.move_priority = move_priority
        self.n = self.n_si + self.n_coop
        if self.n_coop < 1:
            raise ValueError("n_cooperative must be >= 1")
        if self.fov < 1:
            raise ValueError("fov must be >= 1")
        if not self.comm_range > 0:
            raise ValueError("comm_range must be > 0")
        self.disabled = {int(i) for i in disabled_comms}
        self.deaf = {int(i) for i in disabled_receiving}  # hear nobody
        self.unheard = {int(i) for i in disabled_sending}  # nobody hears them
        inactive = {int(i) for i in inactive_agents}
        named = {"disabled_comms": self.disabled, "inactive_agents": inactive}
        named.update(disabled_sending=self.unheard, disabled_receiving=self.deaf)
        for name, idx in named.items():
            if any(i < 0 or i >= self.n for i in idx):
                raise ValueError(f"{name} must hold indices in 0..{self.n - 1}")
        self.active = [i not in inactive for i in range(self.n)]
        if not any(self.active):
            raise ValueError("inactive_agents must leave at least one agent active")
        # seed=None: the generator's state is unknown (e.g. after a core's random auto-reset); a
        # step that needs a tie-break draw then raises UnknownDraw instead of guessing.
        self.rng = np.random.default_rng(seed) if seed is not None else _NoGenerator()
        self.is_coverage = task != "path_planning"

    # ------------------------------------------------------------------ helpers
    def in_map(self, r: int, c: int) -> bool:
        return 0 <= r < self.size and 0 <= c < self.size

    def is_free(self, r: int, c: int) -> bool:
        return self.in_map(r, c) and not self.grid[r][c]

    def pays(self, r: int, c: int) -> bool:
        """Whether a free cell is a paying cell of this coverage task."""
        if self.task == "split_coverage":
            return c >= self.size // 2
        return True

    def active_agents(self) -> list[int]:
        return [i for i in range(self.n) if self.active[i]]

    # ------------------------------------------------------------------ reset
    def reset(self, options: dict) -> dict:
        size = self.size
        if "obstacles" in options:
            obstacles = np.asarray(options["obstacles"]).astype(bool)
            if obstacles.shape != (size, size):
                raise ValueError("obstacles must have shape (H, W)")
        else:
            obstacles = default_obstacles(self.task, size)
            if obstacles is None:
                raise ValueError("the reference needs injected obstacles for coverage")
        self.obstacles = obstacles.copy()
        self.grid = obstacles.tolist()  # grid[r][c]: True on an obstacle (plain lists: fast loops)

        positions = np.asarray(options["positions"]).astype(np.int64)
        if positions.shape != (self.n, 2):
            raise ValueError("positions must have shape (N, 2)")
        self.pos = [None] * self.n
        for i in self.active_agents():
            r, c = int(positions[i, 0]), int(positions[i, 1])
            if not self.is_free(r, c):
                raise ValueError(f"positions: agent {i} is not on a free cell")
            self.pos[i] = (r, c)

        if self.task == "path_planning":
            goals = np.asarray(options["goals"]).astype(np.int64)
            if goals.shape != (self.n, 2):
                raise ValueError("goals must have shape (N, 2)")
            self.goal = [None] * self.n
            for i in self.active_agents():
                r, c = int(goals[i, 0]), int(goals[i, 1])
                if not self.is_free(r, c):
                    raise ValueError(f"goals: goal {i} is not on a free cell")
                self.goal[i] = (r, c)
            starts = [self.pos[i] for i in self.active_agents()]
            ends = [self.goal[i] for i in self.active_agents()]
            if len(set(starts)) != len(starts):
                raise ValueError("positions: two agents in one cell")
            if len(set(ends)) != len(ends):
                raise ValueError("goals: goals must be distinct")
        else:
            # Start cells are covered (own and global) and pay nothing.
            self.own = [set() for _ in range(self.n)]
            self.covered = set()
            for i in self.active_agents():
                self.own[i].add(self.pos[i])
                self.covered.add(self.pos[i])
        self.idle = [0] * self.n
        self.t = 0
        return self.observe()

    # ------------------------------------------------------------------ step
    def step(self, actions) -> tuple[dict, np.ndarray, bool, bool]:
        actions = [int(a) for a in np.asarray(actions).reshape(-1)]
        if len(actions) != self.n or any(a < 0 or a > 4 for a in actions):
            raise ValueError("actions must be N integers in 0..4")
        rewards = np.zeros(self.n, dtype=np.float32)
        self.t += 1

        if self.task == "path_planning":
            terminated = self._step_path_planning(actions, rewards)
        else:
            terminated = self._step_coverage(actions, rewards)

        truncated = self.t == self.max_steps and not terminated
        return self.observe(), rewards, bool(terminated), bool(truncated)

    def _step_path_planning(self, actions, rewards) -> bool:
        order = self.active_agents()  # agent order 0..N-1
        if self.move_priority == "random":
            order = [int(i) for i in self.rng.permutation(order)]
        for i in order:
            dr, dc = MOVES[actions[i]]
            r, c = self.pos[i]
            target = (r + dr, c + dc)
            if target == (r, c):
                continue
            occupied = any(self.pos[j] == target for j in self.active_agents() if j != i)
            if self.is_free(*target) and not occupied:
                self.pos[i] = target
        for i in self.active_agents():
            if self.pos[i] == self.goal[i]:
                rewards[i] = 1.0
        return False  # path planning runs the fixed horizon

    def _step_coverage(self, actions, rewards) -> bool:
        # 1. All agents move (cells may be shared, order does not matter).
        for i in self.active_agents():
            dr, dc = MOVES[actions[i]]
            r, c = self.pos[i]
            if self.is_free(r + dr, c + dc):
                self.pos[i] = (r + dr, c + dc)

        # 2. Agents standing on a new cell (nobody covered it before this step) cover it; one
        #    contender per new paying cell is paid. Own coverage is every cell the agent has stood
        #    on (docs: "covered (own and global) when entered"; the release does the same).
        standing = {}  # new cell -> agents on it, in agent order
        for i in self.active_agents():
            if self.pos[i] not in self.covered:
                standing.setdefault(self.pos[i], []).append(i)
        for i in self.active_agents():
            self.own[i].add(self.pos[i])
        contest = any(len(agents) > 1 and self.pays(*cell) for cell, agents in standing.items())
        draws = self.rng.random(self.n) if contest else None
        for cell, agents in standing.items():
            self.covered.add(cell)
            if self.pays(*cell):
                if len(agents) == 1:
                    winner = agents[0]
                else:
                    winner = agents[0]
                    for i in agents:
                        if draws[i] > draws[winner]:
                            winner = i
                rewards[winner] = 1.0

        # 3. Idle counters: idle = not paid; split coverage's left half resets the counter. The
        #    left half is the complement of the paying right half (columns >= W//2), so for odd W
        #    the wall column (and its opening) is right half (docs write "column < W/2").
        for i in self.active_agents():
            if (self.task == "split_coverage" and self.pos[i][1] < self.size // 2) or rewards[i] > 0:
                self.idle[i] = 0
            else:
                self.idle[i] += 1

        # 4. Termination: every paying free cell covered, or (early termination) someone idle 10 steps.
        all_covered = True
        for r in range(self.size):
            for c in range(self.size):
                if not self.grid[r][c] and self.pays(r, c) and (r, c) not in self.covered:
                    all_covered = False
        idle_end = self.early_termination and any(self.idle[i] >= IDLE_LIMIT for i in self.active_agents())
        return all_covered or idle_end

    # ------------------------------------------------------------------ observation
    def observe(self) -> dict:
        return {"local": self.local(), "adjacency": self.adjacency(), "state": self.state()}

    def local(self) -> np.ndarray:
        fov, half = self.fov, self.fov // 2
        out = np.zeros((self.n, 2, fov, fov), dtype=np.uint8)  # inactive agents: all zero
        for i in self.active_agents():
            r0, c0 = self.pos[i]
            obstacle = [[0] * fov for _ in range(fov)]
            task = [[0] * fov for _ in range(fov)]
            for a in range(fov):
                for b in range(fov):
                    r, c = r0 - half + a, c0 - half + b
                    if not self.in_map(r, c):
                        obstacle[a][b] = 1  # outside the map reads as obstacle, task channel 0
                        continue
                    obstacle[a][b] = 1 if self.grid[r][c] else 0
                    if self.is_coverage and (r, c) in self.own[i]:
                        task[a][b] = 1
            if not self.is_coverage:
                dr, dc = project_goal(self.pos[i], self.goal[i], fov)
                task[half + dr][half + dc] = 1
            out[i, 0] = obstacle
            out[i, 1] = task
        return out

    def participants(self) -> list[int]:
        return [i for i in self.active_agents() if i not in self.disabled]

    def links(self, radius: float) -> list[list[int]]:
        adj = [[0] * self.n for _ in range(self.n)]
        part = self.participants()
        for i in part:
            for j in part:
                if i == j:
                    continue
                dr = self.pos[i][0] - self.pos[j][0]
                dc = self.pos[i][1] - self.pos[j][1]
                if dr * dr + dc * dc < radius * radius:
                    adj[i][j] = 1
        return adj

    def connected(self, adj: list[list[int]]) -> bool:
        part = self.participants()
        if len(part) <= 1:
            return True
        seen = {part[0]}
        queue = deque([part[0]])
        while queue:
            i = queue.popleft()
            for j in part:
                if adj[i][j] and j not in seen:
                    seen.add(j)
                    queue.append(j)
        return len(seen) == len(part)

    def effective_range(self) -> float:
        r = float(self.comm_range)
        if self.ensure_connectivity:
            while not self.connected(self.links(r)):
                r *= 1.1
        return r

    def adjacency(self) -> np.ndarray:
        adj = self.links(self.effective_range())
        for i in range(self.n):  # row i: what i hears; one-way cuts come after the range growth
            for j in range(self.n):
                if i in self.deaf or j in self.unheard:
                    adj[i][j] = 0
        return np.array(adj, dtype=np.float32).reshape(self.n, self.n)

    def state(self) -> np.ndarray:
        out = np.zeros((4, self.size, self.size), dtype=np.uint8)
        counts = np.zeros((2, self.size, self.size), dtype=np.int64)
        out[0] = self.grid
        if self.is_coverage:
            for r, c in self.covered:
                out[1, r, c] = 1
        for i in self.active_agents():
            if not self.is_coverage:
                out[1, self.goal[i][0], self.goal[i][1]] = 1
            group = 0 if i < self.n_si else 1
            counts[group, self.pos[i][0], self.pos[i][1]] += 1
        out[2] = np.minimum(counts[0], 255).astype(np.uint8)
        out[3] = np.minimum(counts[1], 255).astype(np.uint8)
        return out

    # ------------------------------------------------------------------ introspection for tests
    def own_coverage(self, i: int) -> np.ndarray:
        grid = np.zeros((self.size, self.size), dtype=bool)
        for r, c in self.own[i]:
            grid[r, c] = True
        return grid

    def global_coverage(self) -> np.ndarray:
        grid = np.zeros((self.size, self.size), dtype=bool)
        for r, c in self.covered:
            grid[r, c] = True
        return grid


# ---------------------------------------------------------------------- random layouts for tests
def world_params(task: str, kwargs: dict) -> tuple[int, int, int]:
    """(world_size, n_self_interested, N) of a task with these keyword arguments."""
    d = {**DEFAULTS[task], **kwargs}
    return d["world_size"], d["n_self_interested"], d["n_self_interested"] + d["n_cooperative"]


def random_layout(task: str, kwargs: dict, rng: np.random.Generator) -> dict:
    """A valid layout to inject (any shape of free space, not only the generator's).

    Varies the obstacle density, clusters agents (to provoke coverage ties and path-planning
    blocking) and writes arbitrary free cells into the rows of inactive agents.
    """
    size, _, n = world_params(task, kwargs)
    inactive = set(kwargs.get("inactive_agents", ()))
    n_active = n - len(inactive)
    fixed = default_obstacles(task, size)
    style = rng.integers(3)
    if fixed is not None and style < 2:
        obstacles = fixed.copy()
        if style == 1:  # a few extra obstacles on the fixed map
            obstacles |= rng.random((size, size)) < 0.1
    else:
        obstacles = rng.random((size, size)) < rng.uniform(0.0, 0.45)
    need = 2 * n_active if task == "path_planning" else 1
    free = np.argwhere(~obstacles)
    if len(free) < need:  # too crowded for the agents: drop the obstacles
        obstacles[:] = False
        free = np.argwhere(~obstacles)

    if task == "path_planning":
        starts = free[rng.choice(len(free), n_active, replace=False)]
        goals = free[rng.choice(len(free), n_active, replace=False)]  # may meet other starts
        if rng.random() < 0.3:  # some agents start on their goal
            k = rng.integers(1, n_active + 1)
            goals[:k] = starts[:k]
            rest = [g for g in free.tolist() if g not in starts[:k].tolist()]
            goals[k:] = np.array(rest)[rng.choice(len(rest), n_active - k, replace=False)]
        positions = np.zeros((n, 2), dtype=np.int64)
        goal_rows = np.zeros((n, 2), dtype=np.int64)
        active = [i for i in range(n) if i not in inactive]
        positions[active] = starts
        goal_rows[active] = goals
        for i in inactive:  # ignored rows: put them on cells that are taken
            positions[i] = starts[rng.integers(n_active)]
            goal_rows[i] = goals[rng.integers(n_active)]
        return {"obstacles": obstacles, "positions": positions, "goals": goal_rows}

    # Coverage tasks: agents scattered around one free cell (often sharing cells) or uniform.
    if rng.random() < 0.6:
        center = free[rng.integers(len(free))]
        near = free[np.abs(free - center).sum(axis=1) <= rng.integers(0, 4)]
        positions = near[rng.integers(len(near), size=n)]
    else:
        positions = free[rng.integers(len(free), size=n)]
    positions = positions.astype(np.int64)
    out = {"positions": positions}
    if fixed is None or style > 0 or rng.random() < 0.5:
        out["obstacles"] = obstacles
    return out
