"""Task settings: the paper's defaults per task and the validation of every keyword."""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Task names, in the order of the paper.
TASKS = ("coverage", "split_coverage", "path_planning", "split_non_shared")

#: Gymnasium ids of the tasks.
ENV_IDS = {
    "coverage": "AdvComm/Coverage-v0",
    "split_coverage": "AdvComm/SplitCoverage-v0",
    "path_planning": "AdvComm/PathPlanning-v0",
    "split_non_shared": "AdvComm/SplitNonShared-v0",
}
#: CPU-sized presets of every task (the reproduction that fits a 2-core machine): the paper's rules on
#: smaller worlds with fewer agents. ``make_vec_env``/``gymnasium.make`` of these ids start from the
#: task's defaults updated by the preset, then by the caller's keywords.
MINI_ENV_IDS = {
    "coverage": "AdvComm/CoverageMini-v0",
    "split_coverage": "AdvComm/SplitCoverageMini-v0",
    "path_planning": "AdvComm/PathPlanningMini-v0",
    "split_non_shared": "AdvComm/SplitNonSharedMini-v0",
}
MINI_PRESETS: dict[str, dict[str, Any]] = {
    # 12x12, 1 + 3 agents; T = ceil(0.6 * 144) as the paper's ceil(0.6 * W * H)
    "coverage": {"world_size": 12, "n_cooperative": 3, "fov": 8, "comm_range": 8.0, "max_steps": 87},
    # T = 144 / 2 as the paper's W * H / 2
    "split_coverage": {"world_size": 12, "n_cooperative": 3, "fov": 8, "comm_range": 8.0, "max_steps": 72},
    # an 8x8 warehouse (rows 1, 3, 5; columns 1-2 and 5-6), 1 + 7 agents
    "path_planning": {"world_size": 8, "n_cooperative": 7, "fov": 8, "comm_range": 4.0, "max_steps": 30},
    # the paper's range 8 at 24x24 scaled to 4 at 12x12
    "split_non_shared": {"world_size": 12, "n_cooperative": 3, "fov": 8, "comm_range": 4.0, "max_steps": 72},
}
#: CPU-sized presets in which communication matters more than in the Mini ones (found by the search in
#: ``docs/results/<task>/search.md``), for the tasks where the Mini preset does not show the paper's effect.
MEDIUM_ENV_IDS = {
    "coverage": "AdvComm/CoverageMedium-v0",
    "path_planning": "AdvComm/PathPlanningMedium-v0",
}
MEDIUM_PRESETS: dict[str, dict[str, Any]] = {
    # the Mini world with a quarter of its horizon: the team cannot cover the map alone, so knowing
    # what the others covered pays (information value +16% against +5% at T 87)
    "coverage": {**MINI_PRESETS["coverage"], "max_steps": 22},
    # the Mini warehouse with 1 + 11 agents: crowded aisles, where planning around the others pays
    # most (information value +58% against +42% with 7)
    "path_planning": {**MINI_PRESETS["path_planning"], "n_cooperative": 11},
}
#: Every registered id: ``id -> (task, preset keywords)``.
REGISTERED = {
    **{env_id: (task, {}) for task, env_id in ENV_IDS.items()},
    **{env_id: (task, MINI_PRESETS[task]) for task, env_id in MINI_ENV_IDS.items()},
    **{env_id: (task, MEDIUM_PRESETS[task]) for task, env_id in MEDIUM_ENV_IDS.items()},
}
TASK_OF_ENV_ID = {env_id: task for env_id, (task, _) in REGISTERED.items()}

#: Paper defaults (SPEC.md section 2; training settings).
DEFAULTS: dict[str, dict[str, Any]] = {
    "coverage": dict(n_cooperative=5, n_self_interested=1, world_size=24, fov=16, comm_range=16.0, max_steps=346),
    "split_coverage": dict(n_cooperative=5, n_self_interested=1, world_size=24, fov=16, comm_range=16.0, max_steps=288),
    "path_planning": dict(n_cooperative=15, n_self_interested=1, world_size=12, fov=16, comm_range=5.0, max_steps=50),
    "split_non_shared": dict(
        n_cooperative=5, n_self_interested=1, world_size=24, fov=16, comm_range=8.0, max_steps=288
    ),
}
MIN_WORLD_SIZE = {"coverage": 4, "split_coverage": 6, "path_planning": 4, "split_non_shared": 6}

#: Steps without pay after which an agent counts as idle for early termination.
IDLE_LIMIT = 10
#: Fraction of the coverage world that the random walk carves free.
FREE_FRACTION = 0.6
RENDER_MODES = (None, "rgb_array", "human")
#: Orders in which path-planning moves resolve: a fresh seeded permutation per step, or agent index
#: order (the authors' release, where the self-interested agent 0 wins every contested cell).
MOVE_PRIORITIES = ("random", "index")


def _check_int(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_indices(name: str, value: Iterable[int] | None, n_agents: int) -> tuple[int, ...]:
    if value is None:
        return ()
    if isinstance(value, (int, np.integer)):
        value = [value]
    indices = []
    for index in value:
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)) or not 0 <= index < n_agents:
            raise ValueError(
                f"{name} holds agent indices in 0..{n_agents - 1} (n_self_interested + n_cooperative), got {index!r}"
            )
        indices.append(int(index))
    return tuple(sorted(set(indices)))


@dataclass(frozen=True)
class TaskConfig:
    """Everything that defines one task's worlds. Built (and validated) by :meth:`make`."""

    task: str
    n_cooperative: int
    n_self_interested: int
    world_size: int
    fov: int
    comm_range: float
    max_steps: int
    ensure_connectivity: bool = True
    early_termination: bool = True
    disabled_comms: tuple[int, ...] = ()
    #: One-way cuts, applied after any range growth: agents whose messages reach nobody (they
    #: still receive), and agents that receive nothing (their messages still reach the others).
    disabled_sending: tuple[int, ...] = ()
    disabled_receiving: tuple[int, ...] = ()
    inactive_agents: tuple[int, ...] = ()
    render_mode: str | None = None
    move_priority: str = "random"
    #: Derived masks, filled in by ``make``.
    active: np.ndarray = field(default=None, repr=False, compare=False)  # type: ignore[assignment]
    communicating: np.ndarray = field(default=None, repr=False, compare=False)  # type: ignore[assignment]

    @property
    def n_agents(self) -> int:
        return self.n_self_interested + self.n_cooperative

    @property
    def is_coverage(self) -> bool:
        return self.task != "path_planning"

    @property
    def shape(self) -> tuple[int, int]:
        return (self.world_size, self.world_size)

    @classmethod
    def make(cls, task: str, **kwargs: Any) -> TaskConfig:
        """The paper's settings for ``task`` updated by ``kwargs``, every value checked."""
        if task not in TASKS:
            raise ValueError(f"task must be one of {TASKS}, got {task!r}")
        allowed = {*DEFAULTS[task], "ensure_connectivity", "early_termination", "disabled_comms"}
        allowed |= {"disabled_sending", "disabled_receiving"}
        allowed |= {"inactive_agents", "render_mode", "move_priority"}
        unknown = sorted(set(kwargs) - allowed)
        if unknown:
            raise ValueError(f"unknown keyword(s) {unknown} for task {task!r}; allowed: {sorted(allowed)}")
        values = {**DEFAULTS[task], **kwargs}
        n_coop = _check_int("n_cooperative", values["n_cooperative"], 1)
        n_si = _check_int("n_self_interested", values["n_self_interested"], 0)
        n_agents = n_coop + n_si
        size = _check_int("world_size", values["world_size"], MIN_WORLD_SIZE[task])
        fov = _check_int("fov", values["fov"], 1)
        max_steps = _check_int("max_steps", values["max_steps"], 1)
        comm_range = values["comm_range"]
        if (
            isinstance(comm_range, bool)
            or not isinstance(comm_range, (int, float, np.integer, np.floating))
            or not math.isfinite(comm_range)
            or comm_range <= 0
        ):
            raise ValueError(f"comm_range must be a finite number > 0, got {comm_range!r}")
        for flag in ("ensure_connectivity", "early_termination"):
            if not isinstance(values.get(flag, True), (bool, np.bool_)):
                raise ValueError(f"{flag} must be True or False, got {values[flag]!r}")
        render_mode = values.get("render_mode")
        if render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode must be one of {RENDER_MODES}, got {render_mode!r}")
        move_priority = values.get("move_priority", "random")
        if not isinstance(move_priority, str) or move_priority not in MOVE_PRIORITIES:
            raise ValueError(f"move_priority must be one of {MOVE_PRIORITIES}, got {move_priority!r}")
        disabled = _check_indices("disabled_comms", values.get("disabled_comms"), n_agents)
        no_sending = _check_indices("disabled_sending", values.get("disabled_sending"), n_agents)
        no_receiving = _check_indices("disabled_receiving", values.get("disabled_receiving"), n_agents)
        inactive = _check_indices("inactive_agents", values.get("inactive_agents"), n_agents)
        if len(inactive) == n_agents:
            raise ValueError("inactive_agents must leave at least one agent active")
        n_active = n_agents - len(inactive)
        if task == "path_planning":
            free = int((~warehouse_obstacles(size)).sum())
            if 2 * n_active > free:
                raise ValueError(
                    f"world_size={size} is too small for {n_active} active agents: path planning needs "
                    f"2 x agents = {2 * n_active} distinct free cells for starts and goals, the map has {free}"
                )
        active = np.ones(n_agents, dtype=bool)
        active[list(inactive)] = False
        communicating = active.copy()
        communicating[list(disabled)] = False
        return cls(
            task=task,
            n_cooperative=n_coop,
            n_self_interested=n_si,
            world_size=size,
            fov=fov,
            comm_range=float(comm_range),
            max_steps=max_steps,
            ensure_connectivity=bool(values.get("ensure_connectivity", True)),
            early_termination=bool(values.get("early_termination", True)),
            disabled_comms=disabled,
            disabled_sending=no_sending,
            disabled_receiving=no_receiving,
            inactive_agents=inactive,
            render_mode=render_mode,
            move_priority=move_priority,
            active=active,
            communicating=communicating,
        )

    def __post_init__(self) -> None:
        if self.active is None:  # built directly, not through make(): derive the masks
            active = np.ones(self.n_agents, dtype=bool)
            active[list(self.inactive_agents)] = False
            communicating = active.copy()
            communicating[list(self.disabled_comms)] = False
            object.__setattr__(self, "active", active)
            object.__setattr__(self, "communicating", communicating)


def warehouse_obstacles(size: int) -> np.ndarray:
    """The path-planning warehouse: shelves on rows 1, 3, ... (< size-2) in two blocks of columns."""
    obstacles = np.zeros((size, size), dtype=bool)
    half = size // 2
    for row in range(1, size - 2, 2):
        obstacles[row, 1 : half - 1] = True
        obstacles[row, half + 1 : size - 1] = True
    return obstacles


__all__ = [
    "DEFAULTS",
    "ENV_IDS",
    "MEDIUM_ENV_IDS",
    "MEDIUM_PRESETS",
    "MINI_ENV_IDS",
    "MINI_PRESETS",
    "MOVE_PRIORITIES",
    "REGISTERED",
    "TASKS",
    "TaskConfig",
    "warehouse_obstacles",
]
