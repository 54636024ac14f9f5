"""Hand-written baselines of the shipped wrapped tasks: the protocol's ``heuristic`` condition there.

Each one is decentralised (an agent acts on its own ``local`` observation only, no messages),
batched (numpy over every world at once) and exposes SB3's ``predict`` on the joint observation, as
the grid tasks' heuristics do (``sb3_advcomm.baselines``). Both are deterministic (ties go to the
lowest slot): the seed the registration passes is kept but changes nothing.

- :class:`NearestFoodHeuristic` (VMAS ``dispersion``): every agent heads for the nearest food item
  not yet eaten, with the discrete move whose force points closest to it.
- :class:`NearestLandmarkHeuristic` (MPE2 ``simple_spread``): every agent heads for the nearest
  landmark it observes, along the axis the landmark is further along, braking for its momentum.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np


def _local(observation: Any) -> tuple[np.ndarray, bool]:
    """``observation["local"]`` as a float array ``(batch, N, D)``, and whether a batch dimension was added."""
    if not isinstance(observation, dict) or "local" not in observation:
        raise ValueError("observation must be a dict with the key 'local' (the joint observation)")
    local = observation["local"]
    if hasattr(local, "detach"):  # a torch tensor (VmasVecEnv(as_tensor=True))
        local = local.detach().cpu().numpy()
    local = np.asarray(local, dtype=np.float64)
    if local.ndim not in (2, 3):
        raise ValueError(f"observation['local'] must have shape ([batch,] N, D), got {local.shape}")
    single = local.ndim == 2
    return (local[None] if single else local), single


def _nearest(relative: np.ndarray, skip: np.ndarray) -> np.ndarray:
    """Per agent, the nearest of the relative positions ``(..., K, 2)`` not marked ``skip`` ``(..., K)``:
    ``(..., 2)``, NaN where every one is skipped (the lowest slot wins a tie)."""
    distance = np.where(skip, np.inf, np.linalg.norm(relative, axis=-1))
    nearest = np.argmin(distance, axis=-1)[..., None]
    target = np.take_along_axis(relative, nearest[..., None], axis=-2)[..., 0, :]
    found = np.isfinite(np.take_along_axis(distance, nearest, axis=-1))
    return np.where(found, target, np.nan)


class _VectorHeuristic:
    """SB3-style ``predict`` around a per-step rule on ``local`` ``(batch, N, D)``."""

    def __init__(self, seed: int | None = None) -> None:
        self.seed = seed

    def _act(self, local: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def predict(
        self,
        observation: dict[str, Any],
        state: Any = None,
        episode_start: np.ndarray | None = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, None]:
        """Actions ``([batch,] N)`` for a joint observation, as ``BaseAlgorithm.predict`` returns."""
        local, single = _local(observation)
        actions = self._act(local)
        return (actions[0] if single else actions), None


def vmas_discrete_moves(nvec: Sequence[int] = (3, 3)) -> np.ndarray:
    """The force of each of VMAS's flat discrete actions, ``(prod(nvec), len(nvec))``, in units of
    ``u_range`` (vmas 1.5.2, ``Environment._set_action``).

    The flat action is the index of a multi-discrete action in row-major order (the last component
    changes fastest); component value ``k`` of ``n`` is the force ``2 k / (n - 1) - 1``, except that
    for odd ``n`` value 0 is the middle one (no force) and values ``1..n // 2`` shift down by one. With
    the default ``(3, 3)``: 0 stay, 1 -y, 2 +y, 3 -x, 4 -x-y, 5 -x+y, 6 +x, 7 +x-y, 8 +x+y.
    """
    components = []
    for n in nvec:
        values = np.arange(n)
        if n % 2:
            values = np.where(values == 0, n // 2, np.where(values <= n // 2, values - 1, values))
        components.append(values / (n - 1) * 2.0 - 1.0)
    grids = np.meshgrid(*components, indexing="ij")
    return np.stack([grid.reshape(-1) for grid in grids], axis=-1)


class NearestFoodHeuristic(_VectorHeuristic):
    """VMAS ``dispersion``: every agent heads for the nearest food item not yet eaten.

    An agent observes its position (2), its velocity (2), then per food item its position relative
    to the agent (2) and whether it is eaten (1). It plays the discrete move whose force points
    closest to the direction of ``target - lookahead * velocity`` (largest cosine; default
    ``lookahead`` 0: the target itself, VMAS's agents reach at most 0.04 a step, under the eating
    distance), and stays (the move without force) once every item is eaten or where it observes
    nothing (an inactive agent's zero row). Any food radius: the rule reads relative positions only.
    """

    def __init__(self, seed: int | None = None, nvec: Sequence[int] = (3, 3), lookahead: float = 0.0) -> None:
        super().__init__(seed)
        if not lookahead >= 0:
            raise ValueError(f"lookahead must be >= 0, got {lookahead!r}")
        moves = vmas_discrete_moves(nvec)
        norms = np.linalg.norm(moves, axis=1)
        self.stay = int(np.flatnonzero(norms == 0)[0])
        #: Unit force directions (the stay action's row is zero, so it never wins a cosine).
        self.directions = np.divide(moves, norms[:, None], out=np.zeros_like(moves), where=norms[:, None] > 0)
        self.lookahead = float(lookahead)

    def targets(self, local: np.ndarray) -> np.ndarray:
        """Per agent, the relative position of its target ``(batch, N, 2)``; NaN where none is left."""
        n_food, rest = divmod(local.shape[-1] - 4, 3)
        if rest or n_food < 1:
            raise ValueError(
                f"dispersion observations are pos (2), vel (2) and 3 per food item; got size {local.shape[-1]}"
            )
        food = local[..., 4:].reshape(*local.shape[:-1], n_food, 3)
        return _nearest(food[..., :2], skip=food[..., 2] > 0.5)

    def _act(self, local: np.ndarray) -> np.ndarray:
        heading = self.targets(local) - self.lookahead * local[..., 2:4]
        cosine = np.nan_to_num(heading @ self.directions.T)  # (batch, N, moves); NaN rows (no target) 0
        still = ~(cosine.max(axis=-1) > 0)  # no target left, or it is where the agent is
        return np.where(still, self.stay, np.argmax(cosine, axis=-1)).astype(np.int64)


#: MPE's discrete moves: ``[no_action, move_left, move_right, move_down, move_up]``.
MPE_STAY, MPE_LEFT, MPE_RIGHT, MPE_DOWN, MPE_UP = range(5)
#: How far an MPE agent coasts per unit of velocity once it stops pushing: ``dt (1 - damping) /
#: damping`` with MPE's ``dt`` 0.1 and ``damping`` 0.25.
MPE_COAST = 0.3


class NearestLandmarkHeuristic(_VectorHeuristic):
    """MPE2 ``simple_spread``: every agent heads for the nearest landmark it observes.

    An agent observes ``[self_vel (2), self_pos (2), landmark slots (2 each), other agents' slots
    (2 each), their comm (2 each)]``; a landmark slot is the landmark's position relative to the
    agent, and zero where no landmark is in it (partial observability pads with zeros), so zero slots
    are skipped. ``landmark_slots``: the number of landmark slots (None: one per agent, as
    simple_spread has N landmarks; ``num_landmark_neighbors`` with ``knn_mode="compact"``).

    The agent steers for where the landmark is once its momentum is spent: ``target - lookahead *
    self_vel`` (default :data:`MPE_COAST`, how far it would coast: MPE's agents reach 0.2 a step and
    overshoot a landmark without it; 0 steers for the landmark itself), with the axis move along
    which that point is further, and stays within ``stop`` of it (at rest: within ``stop`` of the
    landmark) or when it observes no landmark.
    """

    def __init__(
        self,
        seed: int | None = None,
        landmark_slots: int | None = None,
        stop: float = 0.05,
        lookahead: float = MPE_COAST,
    ) -> None:
        super().__init__(seed)
        if landmark_slots is not None and (
            isinstance(landmark_slots, bool) or not isinstance(landmark_slots, (int, np.integer)) or landmark_slots < 1
        ):
            raise ValueError(f"landmark_slots must be an integer >= 1 or None, got {landmark_slots!r}")
        for name, value in (("stop", stop), ("lookahead", lookahead)):
            if not value >= 0:
                raise ValueError(f"{name} must be >= 0, got {value!r}")
        self.landmark_slots = None if landmark_slots is None else int(landmark_slots)
        self.stop = float(stop)
        self.lookahead = float(lookahead)

    def targets(self, local: np.ndarray) -> np.ndarray:
        """Per agent, the relative position of the nearest observed landmark ``(batch, N, 2)``; NaN where none."""
        n_agents, size = local.shape[-2:]
        slots = n_agents if self.landmark_slots is None else self.landmark_slots
        others = size - 4 - 2 * slots
        if others < 0 or others % 4:
            raise ValueError(
                f"simple_spread observations are vel (2), pos (2), {slots} landmark slots (2 each) and 4 per "
                f"observed other agent (position and comm); got size {size}: landmark_slots must be the env's "
                "num_landmark_neighbors (knn_mode 'compact') or None (one slot per landmark)"
            )
        relative = local[..., 4 : 4 + 2 * slots].reshape(*local.shape[:-1], slots, 2)
        return _nearest(relative, skip=np.all(relative == 0, axis=-1))

    def _act(self, local: np.ndarray) -> np.ndarray:
        heading = self.targets(local) - self.lookahead * local[..., 0:2]
        dx, dy = heading[..., 0], heading[..., 1]
        moves = np.where(
            np.abs(dx) >= np.abs(dy), np.where(dx > 0, MPE_RIGHT, MPE_LEFT), np.where(dy > 0, MPE_UP, MPE_DOWN)
        )
        far = np.hypot(dx, dy) > self.stop  # False where NaN: no landmark observed
        return np.where(far, moves, MPE_STAY).astype(np.int64)


def dispersion_heuristic(seed: int | None = None) -> NearestFoodHeuristic:
    """The registered heuristic of ``AdvComm/VMAS-Dispersion-v0``."""
    return NearestFoodHeuristic(seed)


def spread_heuristic(
    seed: int | None = None, num_landmark_neighbors: int | None = None, knn_mode: str = "compact"
) -> NearestLandmarkHeuristic:
    """The registered heuristic of the MPE2 spread ids, its landmark slots read from the env's
    keywords: ``num_landmark_neighbors`` of them with ``knn_mode="compact"``, else one per landmark."""
    slots = num_landmark_neighbors if knn_mode == "compact" else None
    return NearestLandmarkHeuristic(seed, landmark_slots=slots)
