"""Perturbations of what agents receive, for the robustness sweeps (docs/robustness.md).

A perturbation acts on the channel during a rollout (``sb3_advcomm.rollouts.rollout``): it may
rewrite the observation's adjacency (links) the driver sees, and may install a message channel in
the policy's graph filter (``sb3_advcomm.nn.gnn.Channel``) that rewrites what every agent *sends*
at each communication round. An agent's own features (hop 0) are never perturbed.

- ``link_drop`` (level ``p`` in [0, 1]): at every step each link is dropped with probability ``p``,
  independently; a link is undirected (i-j is dropped both ways). ``p = 1`` cuts every link: the
  observation is then exactly that of the ``comms_off`` condition.
- ``message_noise`` (level ``s >= 0``): every message sent is received with Gaussian noise of
  standard deviation ``s * sigma_f`` added to feature ``f``, where ``sigma_f`` is the standard
  deviation of feature ``f`` over the clean messages of the same condition (every communicating
  agent, every step of every episode of the unperturbed protocol), per layer and round
  (:class:`MessageStats`). Each sender's noise is drawn once per round and heard by all its
  neighbours.
- ``faulty_fraction`` (level ``q`` in [0, 1]): ``round(q * team)`` of the active team members
  (half up) send faulty messages for a whole episode; which ones is drawn per episode (a seeded
  permutation of the team: the faulty set at a larger ``q`` contains the one at a smaller ``q``).
  Kinds: ``random`` (Gaussian with each feature's clean mean and standard deviation), ``zero``
  and ``stale`` (the message it sent at the episode's first step, at the same layer and round).

Randomness: each episode's draws come from ``numpy.random.default_rng([SALT, seed, key])`` with
``key`` the episode's key (the protocol's episode seed ``seed + e``), so they are the same
whatever the batching, common to every level of a sweep, and never touch the generators that sample
actions. Draws happen at level 0 too, where nothing changes: level 0 is the unperturbed protocol.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import torch as th
from stable_baselines3.common.vec_env import VecEnv

from sb3_advcomm.roles import COOPERATIVE, role_mask

#: The named perturbations (``python -m zoo.evaluate --sweep NAME=...``).
PERTURBATIONS = ("link_drop", "message_noise", "faulty_fraction")
#: What a faulty team member sends.
FAULTY_KINDS = ("random", "zero", "stale")
#: Mixed into every perturbation seed, so its streams differ from any other use of the same seed.
SALT = 0x5EED_C0DE


def drop_links(adjacency: np.ndarray, probability: float, uniform: np.ndarray) -> np.ndarray:
    """``adjacency`` ``(..., N, N)`` with each undirected link dropped where ``uniform < probability``.

    ``uniform`` ``(..., N, N)`` holds draws in [0, 1); only its upper triangle is read, so link i-j
    goes both ways or neither. Returns a new array of ``adjacency``'s dtype.
    """
    upper = np.triu(uniform >= probability, k=1)
    keep = upper | np.swapaxes(upper, -1, -2)
    return np.where(keep, adjacency, np.zeros((), dtype=adjacency.dtype))


def n_faulty(fraction: float, team: int) -> int:
    """``round(fraction * team)`` with halves rounded up."""
    return math.floor(fraction * team + 0.5)


def _check_level(name: str, level: float, upper: float | None) -> float:
    if isinstance(level, bool) or not isinstance(level, (int, float, np.integer, np.floating)):
        raise ValueError(f"the level of {name} must be a number, got {level!r}")
    level = float(level)
    if not math.isfinite(level) or level < 0 or (upper is not None and level > upper):
        bound = f"in [0, {upper:g}]" if upper is not None else ">= 0"
        raise ValueError(f"the level of {name} must be {bound}, got {level!r}")
    return level


@dataclass
class MessageStats:
    """Per (layer, round) and feature: mean and standard deviation of the messages sent.

    As a channel it lets every message through unchanged and accumulates the rows of the agents in
    ``senders`` (every communicating agent); :meth:`mean` and :meth:`std` then read them back.
    """

    senders: np.ndarray | None = None
    sums: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)
    squares: dict[tuple[int, int], np.ndarray] = field(default_factory=dict)
    counts: dict[tuple[int, int], int] = field(default_factory=dict)

    def __call__(self, sent: th.Tensor, layer: int, hop: int) -> th.Tensor:
        rows = sent.detach().double().cpu().numpy()
        if self.senders is not None:
            rows = rows[:, self.senders]
        rows = rows.reshape(-1, rows.shape[-1])
        key = (layer, hop)
        self.sums[key] = self.sums.get(key, 0.0) + rows.sum(axis=0)
        self.squares[key] = self.squares.get(key, 0.0) + (rows * rows).sum(axis=0)
        self.counts[key] = self.counts.get(key, 0) + rows.shape[0]
        return sent

    def _check(self, key: tuple[int, int]) -> None:
        if self.counts.get(key, 0) == 0:
            raise ValueError(f"no clean messages were recorded for layer {key[0]}, round {key[1]}")

    def mean(self, layer: int, hop: int) -> np.ndarray:
        key = (layer, hop)
        self._check(key)
        return self.sums[key] / self.counts[key]

    def std(self, layer: int, hop: int) -> np.ndarray:
        """Population standard deviation per feature."""
        key = (layer, hop)
        mean = self.mean(layer, hop)
        return np.sqrt(np.maximum(self.squares[key] / self.counts[key] - mean * mean, 0.0))


class ChannelPerturbation:
    """Base class: per-episode generators, identity observation, no message channel.

    :param level: the perturbation's strength
    :param seed: mixed with each episode's key into that episode's generator
    """

    name = "none"
    upper: float | None = 1.0

    def __init__(self, level: float, seed: int = 0) -> None:
        self.level = _check_level(self.name, level, self.upper)
        self.seed = int(seed)
        self.rngs: list[np.random.Generator] = []
        self.n_draws = 0
        self.channel = None
        self.n_agents = 0

    def bind(self, env: VecEnv) -> None:
        """Read the agents from ``env``: our envs' ``config``, else ``n_self_interested`` and ``active``."""
        self.n_envs = env.num_envs
        self.n_agents = int(env.observation_space["adjacency"].shape[0])  # type: ignore[index]
        try:
            config = env.get_attr("config", indices=[0])[0]
            n_si, active, communicating = config.n_self_interested, config.active, config.communicating
        except AttributeError:
            n_si = int(env.get_attr("n_self_interested", indices=[0])[0])
            active = communicating = env.get_attr("active", indices=[0])[0]
        self.active = np.asarray(active, dtype=bool)
        self.communicating = np.asarray(communicating, dtype=bool)
        self.team = np.flatnonzero(self.active & role_mask(COOPERATIVE, self.n_agents, n_si))
        self.rngs = [np.random.default_rng([SALT, self.seed % 2**32, world]) for world in range(self.n_envs)]

    def start(self, worlds: np.ndarray, keys: np.ndarray) -> None:
        for world, key in zip(worlds, keys, strict=True):
            self.rngs[world] = np.random.default_rng([SALT, self.seed % 2**32, int(key) % 2**63])

    def observe(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return obs

    def _normal(self, shape: tuple[int, ...]) -> np.ndarray:
        """One standard-normal array ``(n_envs, *shape)``, each world's from its own generator."""
        self.n_draws += 1
        return np.stack([rng.standard_normal(shape) for rng in self.rngs])


class LinkDrop(ChannelPerturbation):
    """Each undirected link dropped independently at every step with probability ``level``."""

    name = "link_drop"

    def observe(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        n = self.n_agents
        uniform = np.stack([rng.random((n, n)) for rng in self.rngs])
        self.n_draws += 1
        return {**obs, "adjacency": drop_links(obs["adjacency"], self.level, uniform)}


class MessageNoise(ChannelPerturbation):
    """Gaussian noise of ``level`` times each feature's clean standard deviation on every message sent."""

    name = "message_noise"
    upper = None

    def __init__(self, level: float, stats: MessageStats, seed: int = 0) -> None:
        super().__init__(level, seed)
        self.stats = stats
        self.channel = self._transmit

    def _transmit(self, sent: th.Tensor, layer: int, hop: int) -> th.Tensor:
        noise = self._normal(tuple(sent.shape[1:]))
        if self.level == 0:
            return sent
        scale = self.level * self.stats.std(layer, hop)
        return sent + th.as_tensor(noise * scale, dtype=sent.dtype, device=sent.device)


class FaultyMessages(ChannelPerturbation):
    """A fraction ``level`` of the team sends faulty messages of ``kind`` for the whole episode."""

    name = "faulty_fraction"

    def __init__(self, level: float, kind: str = "random", stats: MessageStats | None = None, seed: int = 0) -> None:
        super().__init__(level, seed)
        if kind not in FAULTY_KINDS:
            raise ValueError(f"faulty must be one of {FAULTY_KINDS}, got {kind!r}")
        if kind == "random" and stats is None:
            raise ValueError("faulty 'random' needs the clean message statistics (stats)")
        self.kind = kind
        self.stats = stats
        self.channel = self._transmit
        self.faulty = np.zeros((0, 0), dtype=bool)
        self._first: dict[tuple[int, int], th.Tensor] = {}
        self._captured: dict[tuple[int, int], np.ndarray] = {}

    def bind(self, env: VecEnv) -> None:
        super().bind(env)
        self.faulty = np.zeros((self.n_envs, self.n_agents), dtype=bool)
        self._first, self._captured = {}, {}

    def start(self, worlds: np.ndarray, keys: np.ndarray) -> None:
        super().start(worlds, keys)
        count = n_faulty(self.level, self.team.size)
        for world in worlds:
            order = self.rngs[world].permutation(self.team)
            self.n_draws += 1
            self.faulty[world] = False
            self.faulty[world, order[:count]] = True
        for captured in self._captured.values():
            captured[worlds] = False

    def _transmit(self, sent: th.Tensor, layer: int, hop: int) -> th.Tensor:
        mask = th.as_tensor(self.faulty, device=sent.device)[..., None]
        if self.kind == "random":
            assert self.stats is not None
            noise = self._normal(tuple(sent.shape[1:]))
            faulty = self.stats.mean(layer, hop) + self.stats.std(layer, hop) * noise
            replacement = th.as_tensor(faulty, dtype=sent.dtype, device=sent.device)
        elif self.kind == "zero":
            replacement = th.zeros_like(sent)
        else:  # stale: what the sender sent at its episode's first step
            key = (layer, hop)
            captured = self._captured.setdefault(key, np.zeros(self.n_envs, dtype=bool))
            first = self._first.get(key, sent)
            fresh = th.as_tensor(~captured, device=sent.device)[:, None, None]
            self._first[key] = replacement = th.where(fresh, sent.detach(), first)
            captured[:] = True
        if not self.faulty.any():
            return sent
        return th.where(mask, replacement, sent)


def make_perturbation(
    name: str, level: float, faulty: str = "random", stats: MessageStats | None = None, seed: int = 0
) -> ChannelPerturbation:
    """The perturbation ``name`` (one of ``PERTURBATIONS``) at ``level``.

    ``message_noise`` and ``faulty_fraction`` with ``faulty="random"`` need ``stats``, the clean
    messages' statistics of the same condition (:class:`MessageStats`).
    """
    if name == "link_drop":
        return LinkDrop(level, seed)
    if name == "message_noise":
        if stats is None:
            raise ValueError("message_noise needs the clean message statistics (stats)")
        return MessageNoise(level, stats, seed)
    if name == "faulty_fraction":
        return FaultyMessages(level, faulty, stats, seed)
    raise ValueError(f"perturbation must be one of {PERTURBATIONS}, got {name!r}")


class Calibration(ChannelPerturbation):
    """Not a perturbation: records the clean messages' statistics (:class:`MessageStats`) of the
    communicating agents while letting everything through."""

    name = "calibration"

    def __init__(self) -> None:
        super().__init__(0.0)
        self.stats = MessageStats()
        self.channel = self.stats

    def bind(self, env: VecEnv) -> None:
        super().bind(env)
        self.stats.senders = self.communicating


def needs_stats(name: str, faulty: str = "random") -> bool:
    """Whether perturbation ``name`` needs the clean messages' statistics."""
    return name == "message_noise" or (name == "faulty_fraction" and faulty == "random")


def parse_levels(text: str) -> tuple[str, tuple[float, ...]]:
    """``"NAME=L1,L2,..."`` into ``(NAME, (L1, L2, ...))``; a bad one raises ``ValueError``."""
    name, sep, levels = text.partition("=")
    name = name.strip()
    if not sep or name not in PERTURBATIONS:
        raise ValueError(f"a sweep is NAME=L1,L2,... with NAME one of {PERTURBATIONS}, got {text!r}")
    try:
        values = tuple(float(value) for value in levels.split(",") if value.strip())
    except ValueError as error:
        raise ValueError(f"the levels of {text!r} must be numbers separated by commas") from error
    if not values:
        raise ValueError(f"the sweep {text!r} has no levels")
    upper = None if name == "message_noise" else 1.0
    for value in values:
        _check_level(name, value, upper)
    return name, values
