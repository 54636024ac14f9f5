"""One rollout loop for every caller: the evaluation protocol, training-time evaluation, the
interpreter's sampling and the robustness sweeps.

:func:`rollout` drives a VecEnv with anything that has SB3's ``predict`` and records each episode's
per-agent rewards. What differs between callers is an option, not another loop:

- episode seeding: :class:`PairedSeeds` (the paper's protocol: episode ``e`` on a world seeded
  ``seed + e``, ``n_envs`` episodes at a time, each cut at the horizon; the same ``e`` is the same
  layout in every condition) or :class:`SpreadEpisodes` (SB3's ``evaluate_policy``: the env is
  reseeded once and world ``i`` runs ``(n_episodes + i) // n_envs`` episodes back to back);
- fixed length or early end: ``max_steps`` cuts episodes at the horizon, ``fixed_length`` refuses an
  env whose episodes end early by early termination;
- sampled or greedy actions: ``deterministic``;
- a per-step ``hook`` that sees each step's observation and actions before the env steps (the
  interpreter records messages there) and may stop the rollout;
- a ``perturbation`` of what the agents receive (``sb3_advcomm.perturbations``): it may rewrite the
  observation the driver sees and install a message channel in the driver's policy.

Every episode has a *key*: world ``w``'s ``k``-th episode of a batch seeded ``s`` has key
``s + k * n_envs + w`` (the protocol's episode seed ``seed + e``). Perturbations seed their draws
from it, so they never touch the generators that sample actions.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from stable_baselines3.common.vec_env import VecEnv
from tqdm.auto import tqdm


class Predictor(Protocol):
    """Anything with SB3's ``predict``: a trained model, a policy or a heuristic."""

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False):
        """Actions for a batch of joint observations."""


class Perturbation(Protocol):
    """What a perturbation of the channel does during a rollout (``sb3_advcomm.perturbations``)."""

    #: A message channel to install in the driver's policy while the rollout runs (None: none).
    channel: Any

    def bind(self, env: VecEnv) -> None:
        """Called once before the first step with the env the rollout drives."""

    def start(self, worlds: np.ndarray, keys: np.ndarray) -> None:
        """Worlds ``worlds`` begin episodes with episode keys ``keys``."""

    def observe(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The observation the driver sees (e.g. with links dropped); must not modify ``obs``."""


@dataclass(frozen=True)
class PairedSeeds:
    """Episode ``e`` runs on a world seeded ``seed + e``, ``n_envs`` episodes at a time.

    ``n_episodes`` None: batches go on until the hook stops the rollout. In the last batch the
    worlds beyond ``n_episodes`` still step (so the random draws are those of a full batch) but
    record nothing. Recorded episodes come back in key order (episode ``e`` at index ``e``).
    """

    seed: int = 0
    n_episodes: int | None = None


@dataclass(frozen=True)
class SpreadEpisodes:
    """SB3's ``evaluate_policy`` layout: reseed the env with ``seed`` once (None: leave it), then
    world ``i`` runs ``(n_episodes + i) // n_envs`` episodes back to back; episodes are recorded in
    the order they finish (by step, then by world)."""

    n_episodes: int
    seed: int | None = 0


Episodes = PairedSeeds | SpreadEpisodes


@dataclass
class Step:
    """What the hook sees at step ``t`` of a batch, before the env steps.

    ``obs`` is the observation the driver acted on (after any perturbation), ``actions`` what it
    chose, ``recording`` which worlds' current episodes are recorded, ``keys`` their episode keys.
    """

    t: int
    obs: dict[str, np.ndarray]
    actions: np.ndarray
    recording: np.ndarray
    keys: np.ndarray


#: A per-step hook; returning True stops the rollout (the episodes recorded so far are returned).
Hook = Callable[[Step], bool | None]


@dataclass
class Rollout:
    """Recorded episodes in order: per-step rewards ``(length, N)`` each, and ``active`` ``(E, N)``
    (the info's ``active_agents`` at the episode's last step), ``lengths`` and ``keys`` ``(E,)``."""

    rewards: list[np.ndarray]
    active: np.ndarray
    lengths: np.ndarray
    keys: np.ndarray

    def __len__(self) -> int:
        return len(self.rewards)

    def returns(self) -> np.ndarray:
        """Each agent's summed reward per episode, ``(E, N)`` float64."""
        return np.stack([episode.astype(np.float64).sum(axis=0) for episode in self.rewards])

    def padded(self, horizon: int) -> np.ndarray:
        """Per-step rewards ``(E, horizon, N)`` float32, zero after an episode's end."""
        n_agents = self.active.shape[1]
        out = np.zeros((len(self.rewards), horizon, n_agents), dtype=np.float32)
        for index, episode in enumerate(self.rewards):
            out[index, : len(episode)] = episode
        return out


@dataclass
class _Batch:
    seed: int | None
    targets: np.ndarray  # episodes to record per world
    max_steps: int | None


def _batches(episodes: Episodes, n_envs: int, max_steps: int | None) -> Iterator[_Batch]:
    if isinstance(episodes, SpreadEpisodes):
        if episodes.n_episodes < 1:
            raise ValueError(f"n_episodes must be >= 1, got {episodes.n_episodes}")
        yield _Batch(episodes.seed, np.array([(episodes.n_episodes + i) // n_envs for i in range(n_envs)]), max_steps)
        return
    if not isinstance(episodes, PairedSeeds):
        raise ValueError(f"episodes must be PairedSeeds or SpreadEpisodes, got {episodes!r}")
    if episodes.n_episodes is not None and episodes.n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {episodes.n_episodes}")
    first = 0
    while episodes.n_episodes is None or first < episodes.n_episodes:
        count = n_envs if episodes.n_episodes is None else min(n_envs, episodes.n_episodes - first)
        yield _Batch(episodes.seed + first, (np.arange(n_envs) < count).astype(int), max_steps)
        first += n_envs


def rollout(
    driver: Predictor,
    env: VecEnv,
    episodes: Episodes,
    deterministic: bool = False,
    max_steps: int | None = None,
    fixed_length: bool = False,
    perturbation: Perturbation | None = None,
    hook: Hook | None = None,
    progress_bar: bool = False,
    desc: str | None = None,
) -> Rollout:
    """Run ``driver.predict`` on ``env`` and record the episodes ``episodes`` asks for.

    :param driver: a model, policy or heuristic with SB3's ``predict``
    :param env: a VecEnv of joint-agent envs whose infos hold ``agent_rewards`` (N,)
    :param episodes: :class:`PairedSeeds` or :class:`SpreadEpisodes`
    :param deterministic: greedy actions (default: sampled)
    :param max_steps: cut every episode after this many steps (None: run each to its end)
    :param fixed_length: raise ``ValueError`` unless the episodes have a fixed length (see
        :func:`check_fixed_length`)
    :param perturbation: rewrites what the agents receive (see :class:`Perturbation`)
    :param hook: called at every step before the env steps; True stops the rollout
    :param progress_bar: a tqdm bar over recorded episodes (``desc`` its label)
    """
    n_envs = env.num_envs
    total = episodes.n_episodes
    bar = tqdm(total=total, desc=desc, disable=not progress_bar, leave=False)
    rewards: list[np.ndarray] = []
    actives: list[np.ndarray] = []
    lengths: list[int] = []
    keys: list[int] = []
    if perturbation is not None:
        perturbation.bind(env)
    with _installed(driver, perturbation):
        for batch in _batches(episodes, n_envs, max_steps):
            if _run_batch(driver, env, batch, deterministic, perturbation, hook, bar, rewards, actives, lengths, keys):
                break
    bar.close()
    if isinstance(episodes, PairedSeeds):  # in key order, whichever world finished first
        order = np.argsort(keys, kind="stable")
        rewards, actives = [rewards[i] for i in order], [actives[i] for i in order]
        lengths, keys = [lengths[i] for i in order], [keys[i] for i in order]
    n_agents = rewards[0].shape[1] if rewards else 0
    result = Rollout(
        rewards,
        np.stack(actives) if actives else np.zeros((0, n_agents), dtype=bool),
        np.asarray(lengths, dtype=np.int64),
        np.asarray(keys, dtype=np.int64),
    )
    if fixed_length:
        check_fixed_length(env, result.lengths)
    return result


def _run_batch(
    driver: Predictor,
    env: VecEnv,
    batch: _Batch,
    deterministic: bool,
    perturbation: Perturbation | None,
    hook: Hook | None,
    bar: tqdm,
    rewards: list[np.ndarray],
    actives: list[np.ndarray],
    lengths: list[int],
    keys: list[int],
) -> bool:
    """One batch of episodes; True if the hook stopped the rollout."""
    n_envs = env.num_envs
    if batch.seed is not None:
        env.seed(batch.seed)
    obs = env.reset()
    base = 0 if batch.seed is None else batch.seed
    episode_index = np.zeros(n_envs, dtype=np.int64)  # k: the world's k-th episode of this batch
    world_keys = base + np.arange(n_envs)
    if perturbation is not None:
        perturbation.start(np.arange(n_envs), world_keys.copy())
    done_counts = np.zeros(n_envs, dtype=np.int64)
    current: list[list[np.ndarray]] = [[] for _ in range(n_envs)]
    starts = np.ones(n_envs, dtype=bool)
    t = 0
    while (done_counts < batch.targets).any() and (batch.max_steps is None or t < batch.max_steps):
        seen = perturbation.observe(obs) if perturbation is not None else obs
        actions, _ = driver.predict(seen, episode_start=starts, deterministic=deterministic)
        if hook is not None and hook(Step(t, seen, actions, done_counts < batch.targets, world_keys.copy())):
            return True
        obs, _, dones, infos = env.step(actions)
        t += 1
        ended = dones | (batch.max_steps is not None and t >= batch.max_steps)
        for world in range(n_envs):
            if done_counts[world] < batch.targets[world]:
                current[world].append(np.asarray(infos[world]["agent_rewards"]).copy())
        for world in np.flatnonzero(ended):
            if done_counts[world] < batch.targets[world]:
                info = infos[world]
                n_agents = current[world][-1].shape[0]
                rewards.append(np.stack(current[world]))
                actives.append(np.asarray(info.get("active_agents", np.ones(n_agents, dtype=bool)), dtype=bool))
                lengths.append(len(current[world]))
                keys.append(int(world_keys[world]))
                done_counts[world] += 1
                bar.update(1)
            current[world] = []
        restarted = np.flatnonzero(dones)
        if restarted.size:
            episode_index[restarted] += 1
            world_keys[restarted] = base + episode_index[restarted] * n_envs + restarted
            if perturbation is not None:
                perturbation.start(restarted, world_keys[restarted].copy())
        starts = dones
    return False


@contextlib.contextmanager
def _installed(driver: Predictor, perturbation: Perturbation | None) -> Iterator[None]:
    """Install the perturbation's message channel in the driver's policy for the rollout."""
    channel = getattr(perturbation, "channel", None)
    if channel is None:
        yield
        return
    policy = getattr(driver, "policy", driver)
    if not hasattr(policy, "using_channel"):
        raise ValueError(
            f"this perturbation changes messages, and the driver {type(driver).__name__} has no AdvCommPolicy "
            "to carry them (a heuristic does not communicate)"
        )
    with policy.using_channel(channel):
        yield


def check_fixed_length(env: VecEnv, lengths: np.ndarray) -> None:
    """Refuse an env whose episodes can end early by early termination.

    Our envs say so in their config (``early_termination``); a task finished before its horizon
    (every paying cell covered) is a genuine end, so lengths may differ then. For other envs,
    every episode must have the same length.
    """
    try:
        config = env.get_attr("config", indices=[0])[0]
    except (AttributeError, NotImplementedError):
        config = None
    early = getattr(config, "early_termination", None)
    if early or (early is None and len(np.unique(lengths)) > 1):
        raise ValueError(
            f"evaluation episodes must have a fixed length (episode lengths {sorted(set(lengths.tolist()))}): "
            "make the eval env with early_termination=False"
        )
