"""The batched core on torch tensors: :class:`~sb3_advcomm.envs.world.GridWorlds`' rules on any device.

:class:`TorchGridWorlds` holds every world's state as tensors on one ``device`` and steps and
observes them with tensor operations; its trajectories are bit-identical to the numpy core's from
the same seeds and actions (``tests/test_torch_world.py`` plays both side by side). Like the numpy
core it knows nothing about Gymnasium or SB3; :mod:`sb3_advcomm.envs.torch_vec_env` wraps it.

How the random streams are shared
---------------------------------
Every random draw stays on the host, from the same per-world ``numpy.random.Generator`` pair in the
same order as the numpy core, and only its result moves to the device:

- Layouts (obstacle maps, starts, goals; per reset of a world) are drawn by the numpy core's own
  code: :meth:`reset` runs ``GridWorlds.reset`` on this object, which checks options, draws the
  layouts (random coverage maps from the same per-world stock) and hands them to :meth:`_install`,
  which uploads them.
- Per-step draws are drawn ahead in blocks, and the device counts how many of its block each world
  has used. Path planning (``move_priority="random"``) draws one permutation of the active agents per
  world and step, whatever the state: the block is the next ``max_steps`` permutations, one episode
  (``rng.permuted`` of a tiled array: the same stream as that many ``rng.permutation`` calls).
  Coverage tasks draw ``rng.random(N)`` in a world only on a step with a contested cell, at most once
  per step: the block is the next ``COVERAGE_BLOCK`` (64) such vectors, kept as float64 on the device,
  where the step picks the world's next vector only if it has a contest. A block is drawn before the
  first step after a reset (for every world lacking one, in one upload), and again for a world that
  has stepped as often as its block is long. Before anything else draws from a world's generator
  (its next reset) the generator is put back where the numpy core's is: to the state saved before
  the block, then the used draws again (nothing to redo when the block was used up, as path
  planning's always is at its time limit). :meth:`state_dict` reports these settled states without
  touching the generators.

Cost on a GPU. No step draws on the host or waits for the device: a path-planning step without
resets needs no host-device synchronisation at all (the host knows when worlds reach the time limit
from a mirror of the step counters), and a coverage step's only read-back is which worlds finished,
which the host needs anyway to draw their next layouts (plus, at those resets and when a world has
stepped through its 64 contest draws, the used-draw counts of those worlds). A reset uploads the
layouts and blocks with plain (blocking) copies: path planning's worlds, which all end at the time
limit, wait for the device once per episode. Per reset of a world the host spends some 20-50 us
(the layout draw, the settling, one block) and uploads about 3 kB (coverage's block: 64 x 6
float64) or 1.6 kB (path planning's: 50 x 16 int16) besides the layout.

Interface
---------
The numpy core's: ``reset(worlds, options)``, ``step(actions)``, ``observe``/``local``/
``adjacency``/``state``/``team_view``/``global_coverage_view``/``others_view``, ``layout``, ``seed``,
``state_dict``/``load_state_dict``, ``check_actions``, with tensors in and out (``observe`` returns
device tensors of the numpy core's dtypes; ``step`` accepts a tensor or an array). The state
tensors carry the numpy core's names (``positions``, ``covered``, ...) and :meth:`state_dict` has the
numpy core's format (numpy arrays), so a state saved by either core loads into the other.
:meth:`to_numpy` gives a :class:`GridWorlds` in the same state (for rendering and other host tools).
"""

from __future__ import annotations

import difflib
import math
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from sb3_advcomm.envs.comms import RANGE_GROWTH
from sb3_advcomm.envs.config import IDLE_LIMIT, TaskConfig
from sb3_advcomm.envs.world import (
    LOCAL_CHANNELS,
    MOVES,
    N_ACTIONS,
    STATE_CHANNELS,
    GridWorlds,
    _generator,
    check_saved_worlds,
)

#: Device names ``check_device`` accepts (besides ``cuda:<index>`` and a ``torch.device``).
DEVICE_NAMES = ("cpu", "cuda", "auto")
#: Contest draws held per world ahead of the coverage steps (at most one is used per step).
COVERAGE_BLOCK = 64
#: Larger than any squared distance: marks pairs outside the communication graph.
_FAR = 2**30

WorldIndex = Sequence[int] | np.ndarray | torch.Tensor | None


def check_device(device: str | torch.device) -> torch.device:
    """``device`` as a ``torch.device`` (``"auto"``: cuda if available, else cpu), or a ``ValueError``."""
    allowed = "'cpu', 'cuda', 'cuda:<index>' or 'auto' (None: the numpy core)"
    if isinstance(device, torch.device):
        parsed = device
    elif isinstance(device, str):
        if device == "auto":
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        try:
            parsed = torch.device(device)
        except RuntimeError:
            parsed = None
        if parsed is None or parsed.type not in ("cpu", "cuda"):
            close = difflib.get_close_matches(device, DEVICE_NAMES, n=1)
            hint = f"; did you mean {close[0]!r}?" if close else ""
            raise ValueError(f"device must be {allowed}, got {device!r}{hint}")
    else:
        raise ValueError(f"device must be {allowed}, got {device!r}")
    if parsed.type not in ("cpu", "cuda"):
        raise ValueError(f"device must be {allowed}, got {device!r}")
    if parsed.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError(f"device {device!r} is not available: torch.cuda.is_available() is False; use 'cpu'")
        if parsed.index is not None and parsed.index >= torch.cuda.device_count():
            raise ValueError(f"device {device!r} does not exist: this machine has {torch.cuda.device_count()} GPU(s)")
    return parsed


def radius_table(comm_range: float, max_sq_distance: int) -> np.ndarray:
    """Squared ranges ``r_k^2`` of ``ensure_connectivity``'s growth, ``r_0 = comm_range``, ``r_k = r_{k-1} x 1.1``
    in float64, one multiplication at a time (as :func:`comms.adjacency`), until one exceeds ``max_sq_distance``."""
    radius = np.float64(comm_range)
    table = [np.square(radius)]
    while table[-1] <= max_sq_distance:
        radius = radius * RANGE_GROWTH
        table.append(np.square(radius))
    return np.asarray(table, dtype=np.float64)


def project_into_view(offsets: torch.Tensor, fov: int) -> torch.Tensor:
    """:func:`sb3_advcomm.envs.world.project_into_view` on int64 tensors (exact integer arithmetic)."""
    reach = torch.where(offsets < 0, fov // 2, fov - 1 - fov // 2)
    magnitude = offsets.abs()
    ratio_num = torch.where(magnitude > 0, reach, 1)
    ratio_den = torch.where(magnitude > 0, magnitude, 1)
    use_first = ratio_num[..., 0] * ratio_den[..., 1] <= ratio_num[..., 1] * ratio_den[..., 0]
    num = torch.where(use_first, ratio_num[..., 0], ratio_num[..., 1])
    den = torch.where(use_first, ratio_den[..., 0], ratio_den[..., 1])
    inside = (magnitude <= reach).all(dim=-1)
    num = torch.where(inside, 1, num)[..., None]
    den = torch.where(inside, 1, den)[..., None]
    scaled = torch.div(2 * magnitude * num + den, 2 * den, rounding_mode="floor")
    return offsets.sign() * scaled


def _host_copy(tensor: torch.Tensor) -> np.ndarray:
    """A numpy copy of ``tensor`` (``.numpy()`` of a cpu tensor would share its memory)."""
    return tensor.cpu().numpy().copy()


class TorchGridWorlds:
    """``n_worlds`` worlds of the task ``config`` as tensors on ``device``; world ``i`` draws from its own generators.

    See the module docstring for how the draws are shared with :class:`GridWorlds`.
    """

    # The numpy core's host-side code, run on this object: option and layout checks, the map stock.
    _check_options = GridWorlds._check_options
    _check_layout = GridWorlds._check_layout
    _draw_maps = GridWorlds._draw_maps

    def __init__(
        self,
        config: TaskConfig,
        n_worlds: int,
        seeds: Sequence[int | None] | None = None,
        device: str | torch.device = "cpu",
    ):
        if isinstance(n_worlds, bool) or not isinstance(n_worlds, (int, np.integer)) or n_worlds < 1:
            raise ValueError(f"n_worlds must be >= 1, got {n_worlds}")
        self.device = check_device(device)
        self.config = config
        self.n_worlds = n_worlds = int(n_worlds)
        self.n_agents = n = config.n_agents
        self.size = size = config.world_size
        fov = config.fov
        self.pad = fov
        self._offset = self.pad - fov // 2
        padded = size + 2 * self.pad
        dev = self.device
        # Host: generators, map stock, the config's masks (numpy, as the numpy core's).
        seeds = [None] * n_worlds if seeds is None else list(seeds)
        self.rngs: list[np.random.Generator] = [None] * n_worlds  # type: ignore[list-item]
        self.map_rngs: list[np.random.Generator] = [None] * n_worlds  # type: ignore[list-item]
        self._next_map: list[np.ndarray | None] = [None] * n_worlds
        self.active = config.active.copy()
        self.communicating = config.communicating.copy()
        self.is_self_interested = np.arange(n) < config.n_self_interested
        paying = np.ones((size, size), dtype=bool)
        idle_free_zone = np.zeros((size, size), dtype=bool)
        if config.task == "split_coverage":
            paying[:, : size // 2] = False
            idle_free_zone[:, : size // 2] = True
        # Device: the config's masks and the state, by the numpy core's names and dtypes.
        self.paying = torch.as_tensor(paying, device=dev)
        self.idle_free_zone = torch.as_tensor(idle_free_zone, device=dev)
        self._sync_masks()
        self._moves = torch.as_tensor(MOVES, device=dev)
        self._worlds = torch.arange(n_worlds, device=dev)
        self._eye = torch.eye(n, dtype=torch.bool, device=dev)
        self.obstacles = torch.ones((n_worlds, size, size), dtype=torch.bool, device=dev)
        self._padded_obstacles = torch.ones((n_worlds, padded, padded), dtype=torch.uint8, device=dev)
        self.positions = torch.zeros((n_worlds, n, 2), dtype=torch.int64, device=dev)
        self.goals = torch.zeros((n_worlds, n, 2), dtype=torch.int64, device=dev)
        self.steps = torch.zeros(n_worlds, dtype=torch.int64, device=dev)
        self._host_steps = np.zeros(n_worlds, dtype=np.int64)  # mirror: resets and time limits without a sync
        if config.is_coverage:
            self._padded_coverage = torch.zeros((n_worlds, n, padded, padded), dtype=torch.uint8, device=dev)
            self.covered = torch.zeros((n_worlds, size, size), dtype=torch.bool, device=dev)
            self.idle = torch.zeros((n_worlds, n), dtype=torch.int64, device=dev)
            self.uncovered_paying = torch.zeros(n_worlds, dtype=torch.int64, device=dev)
        # Squared ranges of the connectivity growth, searched per world instead of looped.
        max_sq = 2 * (size - 1) ** 2
        table = radius_table(config.comm_range, max_sq) if config.ensure_connectivity else [config.comm_range**2]
        self._radius_sq = torch.as_tensor(np.asarray(table, dtype=np.float64), device=dev)
        # Per-step draws, one block per world (module docstring).
        # Path planning: a block per episode (one permutation per step). Coverage: contests are rare,
        # so a shorter block, refilled in the worlds that have stepped through it.
        self._block_len = config.max_steps if not config.is_coverage else min(config.max_steps, COVERAGE_BLOCK)
        self._uses_draws = config.is_coverage or config.move_priority == "random"
        if self._uses_draws:
            width = n if config.is_coverage else int(self.active.sum())
            self._draws_dtype = np.float64 if config.is_coverage else np.int16
            dtype = torch.float64 if config.is_coverage else torch.int16
            self._draws = torch.zeros((n_worlds, self._block_len, width), dtype=dtype, device=dev)
            self._draw_used = torch.zeros(n_worlds, dtype=torch.int64, device=dev)
            self._draw_age = np.zeros(n_worlds, dtype=np.int64)  # steps since the block was drawn
            self._draw_snapshot: list[dict[str, Any] | None] = [None] * n_worlds
        for world, seed in enumerate(seeds):
            self.seed(world, seed)

    def _sync_masks(self) -> None:
        """Device copies of the host masks ``active``, ``communicating``, ``is_self_interested``."""
        dev = self.device
        self._active = torch.as_tensor(self.active, device=dev)
        self._agents = torch.as_tensor(np.flatnonzero(self.active), device=dev)
        participating = self.communicating
        pair = participating[:, None] & participating[None, :] & ~np.eye(self.n_agents, dtype=bool)
        self._pair = torch.as_tensor(pair, device=dev)
        self._has_pairs = bool(pair.any())
        self._participants = torch.as_tensor(np.flatnonzero(participating), device=dev)
        self._inactive = torch.as_tensor(np.flatnonzero(~self.active), device=dev)
        self._groups = [
            torch.as_tensor(np.flatnonzero(group & self.active), device=dev)
            for group in (self.is_self_interested, ~self.is_self_interested)
        ]
        # Index tensors made once: a Python list or a boolean mask as an index would cost a sync per use.
        self._not_sending = torch.as_tensor(self.config.disabled_sending, dtype=torch.int64, device=dev)
        self._not_receiving = torch.as_tensor(self.config.disabled_receiving, dtype=torch.int64, device=dev)

    # ----------------------------------------------------------------------------- helpers
    def _index(self, worlds: WorldIndex) -> torch.Tensor | None:
        """``worlds`` as a device index tensor (``None``: every world, no gather)."""
        if worlds is None:
            return None
        if isinstance(worlds, torch.Tensor):
            return worlds.to(self.device, torch.int64)
        return torch.as_tensor(np.asarray(worlds, dtype=np.int64), device=self.device)

    def _count(self, index: torch.Tensor | None) -> int:
        return self.n_worlds if index is None else int(index.numel())

    @staticmethod
    def _take(tensor: torch.Tensor, index: torch.Tensor | None) -> torch.Tensor:
        return tensor if index is None else tensor[index]

    # ----------------------------------------------------------------------------- layouts
    def seed(self, world: int, seed: int | None) -> None:
        """Restart world ``world``'s generators from ``seed`` (as :meth:`GridWorlds.seed`)."""
        GridWorlds.seed(self, world, seed)  # type: ignore[arg-type]
        if self._uses_draws:
            self._draw_snapshot[world] = None  # the block came from the old generator: drop it

    def reset(self, worlds: WorldIndex = None, options: Sequence[dict | None] | None = None) -> None:
        """Draw (or take from ``options``) fresh layouts for ``worlds`` (default: all), as :meth:`GridWorlds.reset`."""
        if isinstance(worlds, torch.Tensor):
            worlds = worlds.cpu().numpy()
        host = np.arange(self.n_worlds) if worlds is None else np.asarray(worlds, dtype=np.int64)
        if host.size == 0:
            return
        self._settle(host)
        GridWorlds.reset(self, host, options)  # type: ignore[arg-type]  # draws on the host, then _install

    def _install(self, worlds: np.ndarray, obstacles: np.ndarray, positions: np.ndarray, goals: np.ndarray):
        """Upload checked layouts (from ``GridWorlds.reset``) into the device state."""
        p, size, dev = self.pad, self.size, self.device
        index = torch.as_tensor(worlds, device=dev)
        obstacles_t = torch.as_tensor(obstacles, device=dev)
        positions_t = torch.as_tensor(positions, device=dev)
        self.obstacles[index] = obstacles_t
        self._padded_obstacles[index, p : p + size, p : p + size] = obstacles_t.to(torch.uint8)
        self.positions[index] = positions_t
        self.goals[index] = torch.as_tensor(goals, device=dev)
        self.steps[index] = 0
        self._host_steps[worlds] = 0
        if self.config.is_coverage:
            self._padded_coverage[index] = 0
            self.covered[index] = False
            self.idle[index] = 0
            self._cover(index, positions_t)
            paying_free = (~obstacles_t & self.paying).flatten(1).sum(dim=1)
            covered_paying = (self.covered[index] & self.paying).flatten(1).sum(dim=1)
            self.uncovered_paying[index] = paying_free - covered_paying

    def _cover(self, index: torch.Tensor | None, positions: torch.Tensor) -> None:
        """Mark the cells under the active agents as covered, own and global (``positions`` of ``index``)."""
        agents = self._agents
        worlds = self._worlds if index is None else index
        w = worlds[:, None].expand(-1, agents.numel())
        a = agents[None, :].expand(worlds.numel(), -1)
        rows, cols = positions[:, agents, 0], positions[:, agents, 1]
        self._padded_coverage[w, a, rows + self.pad, cols + self.pad] = 1
        self.covered[w, rows, cols] = True

    def layout(self, world: int) -> dict[str, np.ndarray]:
        """The current layout of ``world`` as numpy arrays, in the form ``reset`` options accept."""
        layout = {"obstacles": _host_copy(self.obstacles[world]), "positions": _host_copy(self.positions[world])}
        if not self.config.is_coverage:
            layout["goals"] = _host_copy(self.goals[world])
        return layout

    # ----------------------------------------------------------------------- per-step draws
    def _draw_block(self, rng: np.random.Generator, count: int) -> np.ndarray:
        """The next ``count`` per-step draws of one world: uniform vectors (coverage) or move orders."""
        if self.config.is_coverage:
            return rng.random((count, self.n_agents))
        agents = np.flatnonzero(self.active)
        return rng.permuted(np.broadcast_to(agents, (count, agents.size)), axis=1)

    def _used_draws(self, worlds: np.ndarray) -> np.ndarray:
        """How many draws of their blocks ``worlds`` have used (coverage: read from the device)."""
        if self.config.is_coverage:
            return self._draw_used[torch.as_tensor(worlds, device=self.device)].cpu().numpy()
        return self._draw_age[worlds].copy()

    def _settled_state(self, world: int, used: int) -> dict[str, Any]:
        """The state ``rngs[world]`` has in the numpy core: the snapshot advanced by ``used`` draws."""
        snapshot = self._draw_snapshot[world]
        if snapshot is None or used >= self._block_len:
            return self.rngs[world].bit_generator.state
        rng = _generator(snapshot)
        self._draw_block(rng, used)
        return rng.bit_generator.state

    def _settle(self, worlds: np.ndarray) -> None:
        """Put the generators of ``worlds`` where the numpy core's are and drop their blocks."""
        if not self._uses_draws:
            return
        pending = np.asarray([w for w in worlds if self._draw_snapshot[w] is not None], dtype=np.int64)
        if pending.size == 0:
            return
        for world, used in zip(pending, self._used_draws(pending), strict=True):
            if used < self._block_len:  # back to the snapshot, then the used draws again
                rng = self.rngs[world]
                rng.bit_generator.state = self._draw_snapshot[world]
                self._draw_block(rng, int(used))
            self._draw_snapshot[world] = None

    def _ensure_draws(self) -> None:
        """Give every world without a usable block its next one (one upload for all of them)."""
        if not self._uses_draws:
            return
        exhausted = np.flatnonzero(self._draw_age >= self._block_len)
        self._settle(exhausted)
        need = [w for w in range(self.n_worlds) if self._draw_snapshot[w] is None]
        if not need:
            return
        blocks = []
        for w in need:
            self._draw_snapshot[w] = self.rngs[w].bit_generator.state
            blocks.append(self._draw_block(self.rngs[w], self._block_len))
        block = np.stack(blocks).astype(self._draws_dtype)
        index = torch.as_tensor(np.asarray(need, dtype=np.int64), device=self.device)
        self._draws[index] = torch.as_tensor(block, device=self.device)
        self._draw_used[index] = 0
        self._draw_age[need] = 0

    # ------------------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """The numpy core's :meth:`GridWorlds.state_dict` (numpy arrays, settled generator states) of these worlds."""
        states = [rng.bit_generator.state for rng in self.rngs]
        if self._uses_draws:
            held = np.asarray([w for w in range(self.n_worlds) if self._draw_snapshot[w] is not None], dtype=np.int64)
            if held.size:
                for world, used in zip(held, self._used_draws(held), strict=True):
                    states[world] = self._settled_state(int(world), int(used))
        return {
            "n_worlds": self.n_worlds,
            "config": self.config,
            "rngs": states,
            "map_rngs": [rng.bit_generator.state for rng in self.map_rngs],
            "next_map": [None if stock is None else stock.copy() for stock in self._next_map],
            "arrays": {name: value.copy() for name, value in self._state_arrays().items()},
        }

    def _state_arrays(self) -> dict[str, np.ndarray]:
        """The state by the numpy core's attribute names, as numpy arrays."""
        names = ["obstacles", "_padded_obstacles", "positions", "goals", "steps"]
        if self.config.is_coverage:
            names += ["_padded_coverage", "covered", "idle", "uncovered_paying"]
        arrays = {
            "active": self.active,
            "communicating": self.communicating,
            "is_self_interested": self.is_self_interested,
            "paying": self.paying.cpu().numpy(),
            "idle_free_zone": self.idle_free_zone.cpu().numpy(),
        }
        arrays.update({name: getattr(self, name).cpu().numpy() for name in names})
        return arrays

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Put the worlds in a state from :meth:`state_dict` of either core (same task and count)."""
        arrays = state["arrays"]
        check_saved_worlds(state, self.n_worlds, self.config, self._state_arrays())
        for name in ("active", "communicating", "is_self_interested"):
            getattr(self, name)[...] = arrays[name]
        self._sync_masks()
        for name, value in arrays.items():
            if name not in ("active", "communicating", "is_self_interested"):
                getattr(self, name).copy_(torch.as_tensor(value))
        self._host_steps[...] = arrays["steps"]
        self.rngs = [_generator(saved) for saved in state["rngs"]]
        self.map_rngs = [_generator(saved) for saved in state["map_rngs"]]
        self._next_map = [None if stock is None else stock.copy() for stock in state["next_map"]]
        if self._uses_draws:
            self._draw_snapshot = [None] * self.n_worlds

    def to_numpy(self) -> GridWorlds:
        """A numpy :class:`GridWorlds` in the same state (generators included), e.g. for ``render_world``."""
        worlds = GridWorlds(self.config, self.n_worlds, seeds=[0] * self.n_worlds)
        worlds.load_state_dict(self.state_dict())
        return worlds

    # ------------------------------------------------------------------------------- step
    def check_actions(self, actions: np.ndarray | torch.Tensor, check_values: bool = True) -> torch.Tensor:
        """Actions as an int64 device tensor ``(B, N)`` with values in 0..4, or a ``ValueError``.

        Arrays get :meth:`GridWorlds.check_actions`. Tensors: the shape and dtype always; the values
        (in range, integral if floating) only with ``check_values``, which on a GPU reads a flag back
        (a sync): a device-resident rollout whose actions come from a 5-way categorical may skip it.
        """
        if not isinstance(actions, torch.Tensor):
            return torch.as_tensor(GridWorlds.check_actions(self, actions), device=self.device)  # type: ignore[arg-type]
        expected = (self.n_worlds, self.n_agents)
        floating = actions.dtype.is_floating_point
        integral = not floating and actions.dtype not in (torch.bool, torch.complex64, torch.complex128)
        if floating and check_values:
            integral = bool(torch.all(torch.remainder(actions, 1) == 0))
        if tuple(actions.shape) != expected or not integral:
            raise ValueError(
                f"actions must be integers of shape {expected}, got shape {tuple(actions.shape)} "
                f"and dtype {actions.dtype}"
            )
        actions = actions.to(self.device, torch.int64)
        if check_values and bool(((actions < 0) | (actions >= N_ACTIONS)).any()):
            raise ValueError(f"actions must lie in 0..{N_ACTIONS - 1} (stay, col+1, col-1, row-1, row+1)")
        return actions

    def step(
        self, actions: np.ndarray | torch.Tensor, check_values: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Advance every world one step: ``(agent rewards (B, N) float32, terminated, truncated)`` on the device."""
        actions = self.check_actions(actions, check_values)
        self._ensure_draws()
        if self.config.is_coverage:
            rewards, terminated = self._step_coverage(actions)
        else:
            rewards, terminated = self._step_path_planning(actions)
        self.steps += 1
        self._host_steps += 1
        if self._uses_draws:
            self._draw_age += 1
        truncated = (self.steps >= self.config.max_steps) & ~terminated
        return rewards, terminated, truncated

    def done_worlds(self, dones: torch.Tensor) -> np.ndarray:
        """The worlds with ``dones`` (from the last :meth:`step`) on the host, sorted.

        Path planning never terminates early, so its finished worlds are read off the host's step
        counters (no sync); coverage tasks read ``dones`` back from the device.
        """
        if self.config.is_coverage:
            return np.flatnonzero(dones.cpu().numpy())
        return np.flatnonzero(self._host_steps >= self.config.max_steps)

    def _targets(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Target cells of the moves, and whether each lies on the map and off obstacles."""
        targets = self.positions + self._moves[actions]
        inside = ((targets >= 0) & (targets < self.size)).all(dim=-1)
        clipped = targets.clamp(0, self.size - 1)
        free = inside & ~self.obstacles[self._worlds[:, None], clipped[..., 0], clipped[..., 1]]
        return clipped, free

    def _step_coverage(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        targets, free = self._targets(actions)
        move = free & self._active
        self.positions = torch.where(move[..., None], targets, self.positions)
        rows, cols = self.positions[..., 0], self.positions[..., 1]
        worlds = self._worlds[:, None]
        contender = ~self.covered[worlds, rows, cols] & self.paying[rows, cols] & self._active
        # Several agents on one new paying cell: the one with the highest draw is paid.
        cell = rows * self.size + cols
        shared = (cell[:, :, None] == cell[:, None, :]) & contender[:, :, None] & contender[:, None, :] & ~self._eye
        contested = shared.flatten(1).any(dim=1)
        draw = self._draws[self._worlds, self._draw_used.clamp(max=self._block_len - 1)]  # (B, N) float64
        beaten = (shared & (draw[:, None, :] > draw[:, :, None])).any(dim=2)
        winner = contender & ~beaten
        self._draw_used += contested
        rewards = winner.to(torch.float32)
        self._cover(None, self.positions)
        self.uncovered_paying -= winner.sum(dim=1)
        reset_idle = winner | ~self._active | self.idle_free_zone[rows, cols]
        self.idle = torch.where(reset_idle, 0, self.idle + 1)
        terminated = self.uncovered_paying <= 0
        if self.config.early_termination:
            terminated = terminated | (self.idle >= IDLE_LIMIT).any(dim=1)
        return rewards, terminated

    def _move_order(self) -> torch.Tensor:
        """The active agents of each world in the order their moves resolve, ``(B, n_active)``."""
        if self.config.move_priority == "index":
            return self._agents[None, :].expand(self.n_worlds, -1)
        order = self._draws[self._worlds, self._draw_used].to(torch.int64)
        self._draw_used += 1  # one permutation per world and step, contested or not
        return order

    def _step_path_planning(self, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        targets, free = self._targets(actions)
        worlds = self._worlds
        agents = self._agents
        occupied = torch.zeros((self.n_worlds, self.size, self.size), dtype=torch.bool, device=self.device)
        cells = self.positions[:, agents]
        occupied[worlds[:, None], cells[..., 0], cells[..., 1]] = True
        positions = self.positions.clone()
        moving = free & (actions != 0)
        # Rank by rank, batched over worlds, without host decisions: masked writes where an agent goes.
        for agent in self._move_order().unbind(dim=1):
            target = targets[worlds, agent]
            row, col = target[:, 0], target[:, 1]
            go = moving[worlds, agent] & ~occupied[worlds, row, col]
            old = positions[worlds, agent]
            occupied[worlds, old[:, 0], old[:, 1]] &= ~go
            occupied[worlds, row, col] |= go
            positions[worlds, agent] = torch.where(go[:, None], target, old)
        self.positions = positions
        on_goal = (positions == self.goals).all(dim=-1) & self._active
        return on_goal.to(torch.float32), torch.zeros(self.n_worlds, dtype=torch.bool, device=self.device)

    # ---------------------------------------------------------------------------- observe
    def observe(self, worlds: WorldIndex = None) -> dict[str, torch.Tensor]:
        """Joint observations ``local``, ``adjacency``, ``state`` of ``worlds`` (default: all), on the device."""
        return {"local": self.local(worlds), "adjacency": self.adjacency(worlds), "state": self.state(worlds)}

    def _corners(self, index: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        corner = self._take(self.positions, index) + self._offset
        return corner[..., 0], corner[..., 1]

    def _crops(
        self, padded: torch.Tensor, planes: torch.Tensor, rows: torch.Tensor, cols: torch.Tensor
    ) -> torch.Tensor:
        """``fov x fov`` crops (b, N, fov, fov) of the ``(P, P)`` planes of ``padded`` (..., P, P), plane
        ``planes[k, i]`` (a flat index over the leading dims) at top-left corner ``(rows, cols)[k, i]``.

        The crop's rows are copied whole (``index_select``), then the columns cut out of them: about
        four times faster on a CPU than one element-wise gather of the crops, and as good on a GPU.
        """
        fov, size = self.config.fov, padded.shape[-1]
        span = torch.arange(fov, device=self.device)
        row_index = ((planes * size + rows)[..., None] + span).flatten()
        picked = padded.reshape(-1, size).index_select(0, row_index)  # (b * N * fov, P)
        col_index = cols[..., None].expand(*cols.shape, fov).flatten()
        crops = picked.unfold(1, fov, 1)[torch.arange(picked.shape[0], device=self.device), col_index]
        return crops.view(*rows.shape, fov, fov)

    def local(self, worlds: WorldIndex = None) -> torch.Tensor:
        """Egocentric crops ``(B, N, 2, fov, fov)`` uint8: obstacles and the task channel."""
        index = self._index(worlds)
        fov, n = self.config.fov, self.n_agents
        b = self._count(index)
        rows, cols = self._corners(index)
        batch = (self._worlds if index is None else index)[:, None]
        local = torch.empty((b, n, LOCAL_CHANNELS, fov, fov), dtype=torch.uint8, device=self.device)
        local[:, :, 0] = self._crops(self._padded_obstacles, batch.expand(-1, n), rows, cols)
        if self.config.is_coverage:
            planes = batch * n + torch.arange(n, device=self.device)
            local[:, :, 1] = self._crops(self._padded_coverage, planes, rows, cols)
        else:
            local[:, :, 1] = 0
            positions = self._take(self.positions, index)
            offset = project_into_view(self._take(self.goals, index) - positions, fov) + fov // 2
            agents = self._agents
            w = torch.arange(b, device=self.device)[:, None]
            local[w, agents, 1, offset[:, agents, 0], offset[:, agents, 1]] = 1
        if self._inactive.numel():
            local[:, self._inactive] = 0
        return local

    def global_coverage_view(self, worlds: WorldIndex = None) -> torch.Tensor:
        """Each agent's crop of the global coverage ``(B, N, fov, fov)`` uint8 (coverage tasks only)."""
        if not self.config.is_coverage:
            raise ValueError(f"global coverage exists in coverage tasks only, not in {self.config.task!r}")
        index = self._index(worlds)
        p, size, b = self.pad, self.size, self._count(index)
        padded = torch.zeros((b, size + 2 * p, size + 2 * p), dtype=torch.uint8, device=self.device)
        padded[:, p : p + size, p : p + size] = self._take(self.covered, index)
        rows, cols = self._corners(index)
        view = self._crops(padded, torch.arange(b, device=self.device)[:, None].expand(-1, self.n_agents), rows, cols)
        if self._inactive.numel():
            view[:, self._inactive] = 0
        return view

    def others_view(self, worlds: WorldIndex = None) -> torch.Tensor:
        """Each agent's crop of the cells held by the *other* active agents ``(B, N, fov, fov)`` uint8."""
        index = self._index(worlds)
        p, size, fov, b = self.pad, self.size, self.config.fov, self._count(index)
        agents = self._agents
        positions = self._take(self.positions, index)
        counts = torch.zeros((b, size + 2 * p, size + 2 * p), dtype=torch.int64, device=self.device)
        batch = torch.arange(b, device=self.device)[:, None].expand(-1, agents.numel())
        ones = torch.ones(batch.shape, dtype=torch.int64, device=self.device)
        counts.index_put_((batch, positions[:, agents, 0] + p, positions[:, agents, 1] + p), ones, accumulate=True)
        rows, cols = self._corners(index)
        view = self._crops(counts, torch.arange(b, device=self.device)[:, None].expand(-1, self.n_agents), rows, cols)
        view[:, agents, fov // 2, fov // 2] -= 1  # the agent itself, always at the centre of its crop
        if self._inactive.numel():
            view[:, self._inactive] = 0
        return view.clamp(max=1).to(torch.uint8)

    def team_view(self, worlds: WorldIndex = None) -> torch.Tensor:
        """What perfect communication would tell each agent ``(B, N, fov, fov)`` (see :meth:`GridWorlds.team_view`)."""
        return self.global_coverage_view(worlds) if self.config.is_coverage else self.others_view(worlds)

    def adjacency(self, worlds: WorldIndex = None) -> torch.Tensor:
        """0/1 communication links ``(B, N, N)`` float32, exactly :func:`comms.adjacency` (then the one-way cuts).

        The connectivity growth needs no loop: the participating agents are connected at squared range
        ``r^2`` iff ``r^2`` exceeds the largest bottleneck distance ``M`` (over pairs, the least
        possible longest squared hop of a path between them), so each world takes the first
        ``r_k^2 > M`` of the growth's table.
        """
        index = self._index(worlds)
        positions = self._take(self.positions, index)
        delta = positions[:, :, None, :] - positions[:, None, :, :]
        sq_dist = (delta * delta).sum(dim=-1)
        pair = self._pair
        if self.config.ensure_connectivity and self._participants.numel() > 1:
            worst = self._bottleneck(sq_dist[:, self._participants][:, :, self._participants])
            step = torch.searchsorted(self._radius_sq, worst.to(torch.float64), right=True)
            radius_sq = self._radius_sq[step]
        else:
            radius_sq = self._radius_sq[:1].expand(positions.shape[0])
        links = pair & (sq_dist.to(torch.float64) < radius_sq[:, None, None])
        links = links.to(torch.float32)
        if self.config.disabled_sending:
            links[:, :, self._not_sending] = 0
        if self.config.disabled_receiving:
            links[:, self._not_receiving, :] = 0
        return links

    def _bottleneck(self, sq_dist: torch.Tensor) -> torch.Tensor:
        """The largest bottleneck distance ``(b,)`` of the complete graphs with weights ``sq_dist`` (b, P, P), P >= 2.

        It is the longest edge of a minimum spanning tree. On a CPU: Prim's algorithm (P - 1 rounds
        of (b, P) operations); on a GPU, where a round costs a kernel launch more than its work:
        min-max matrix products, ``log2 P`` rounds of (b, P, P, P) work.
        """
        if self.device.type == "cuda":
            return self._bottleneck_by_products(sq_dist)
        return self._bottleneck_by_prim(sq_dist)

    @staticmethod
    def _bottleneck_by_prim(sq_dist: torch.Tensor) -> torch.Tensor:
        b, p = sq_dist.shape[:2]
        rows = torch.arange(b, device=sq_dist.device)
        best = sq_dist[:, 0].clone()  # distance of every node to the tree {0}
        in_tree = torch.zeros((b, p), dtype=torch.bool, device=sq_dist.device)
        in_tree[:, 0] = True
        worst = torch.zeros(b, dtype=sq_dist.dtype, device=sq_dist.device)
        for _ in range(p - 1):
            value, pick = torch.where(in_tree, _FAR, best).min(dim=1)
            worst = torch.maximum(worst, value)
            in_tree[rows, pick] = True
            best = torch.minimum(best, sq_dist[rows, pick])
        return worst

    @staticmethod
    def _bottleneck_by_products(sq_dist: torch.Tensor) -> torch.Tensor:
        hops = sq_dist.to(torch.int32)  # longest hop of the best path between two nodes, paths of <= 2^k hops
        for _ in range(max(1, math.ceil(math.log2(sq_dist.shape[1] - 1)))):
            hops = torch.maximum(hops[:, :, :, None], hops[:, None, :, :]).amin(dim=2)
        return hops.flatten(1).amax(dim=1)

    def state(self, worlds: WorldIndex = None) -> torch.Tensor:
        """Global state ``(B, 4, H, W)`` uint8: obstacles, coverage or goals, SI and team positions."""
        index = self._index(worlds)
        b, size = self._count(index), self.size
        positions = self._take(self.positions, index)
        state = torch.zeros((b, STATE_CHANNELS, size, size), dtype=torch.uint8, device=self.device)
        state[:, 0] = self._take(self.obstacles, index)
        batch = torch.arange(b, device=self.device)[:, None]
        if self.config.is_coverage:
            state[:, 1] = self._take(self.covered, index)
        else:
            goals = self._take(self.goals, index)[:, self._agents]
            state[batch, 1, goals[..., 0], goals[..., 1]] = 1
        for channel, agents in zip((2, 3), self._groups, strict=True):
            counts = torch.zeros(b * size * size, dtype=torch.int32, device=self.device)
            if agents.numel():
                cells = (batch * size + positions[:, agents, 0]) * size + positions[:, agents, 1]
                counts.index_add_(0, cells.flatten(), torch.ones(cells.numel(), dtype=torch.int32, device=self.device))
            state[:, channel] = counts.clamp(max=255).view(b, size, size).to(torch.uint8)
        return state


__all__ = ["DEVICE_NAMES", "TorchGridWorlds", "check_device", "project_into_view", "radius_table"]
