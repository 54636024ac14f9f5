"""The interpreter's data: per-agent (message, target, mask) samples from seeded rollouts, and their split.

A *step* is one world at one time step; a kept step gives one sample per active agent: the message
the agent sends (``source``: its encoder output, the first message, or the graph filter's output),
the map it should say something about (``target``: its own task channel, ``local``, or its view of
the global coverage, ``global``) and the mask of the cells that matter (free cells in its view).
Steps are kept with probability ``keep_prob`` (the paper's 10%, to thin out correlated samples) and
split whole into train/validation/test, so that the agents of one step never straddle two splits.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch as th
from tqdm.auto import tqdm

from sb3_advcomm.envs.config import TaskConfig
from sb3_advcomm.envs.vec_env import AdvCommVecEnv, make_config, task_of
from sb3_advcomm.evaluation import condition_kwargs
from sb3_advcomm.policies import AdvCommPolicy
from sb3_advcomm.roles import COOPERATIVE, ROLES, SELF_INTERESTED, check_role, role_mask
from sb3_advcomm.rollouts import PairedSeeds, Step, rollout

#: Which message is decoded: the encoder output (the first message an agent sends) or the GNN output.
SOURCES = ("encoder", "gnn")
#: What it is decoded into: the agent's task channel, or its crop of the global coverage.
TARGETS = ("local", "global")
#: Tasks with a global coverage (every task but path planning).
COVERAGE_TASKS = ("coverage", "split_coverage", "split_non_shared")
#: The paper's probability of keeping a step.
KEEP_PROB = 0.1
#: The paper's split: 50k train, 10k validation, 5k test samples.
SPLITS = ("train", "validation", "test")
SPLIT_PARTS = (50, 10, 5)


def check_source(source: str) -> str:
    """Return ``source`` if it names a message source, else raise ``ValueError``."""
    if source not in SOURCES:
        raise ValueError(f"source must be one of {SOURCES}, got {source!r}")
    return source


def check_target(target: str, env_id: str) -> str:
    """Return ``target`` if ``env_id``'s task has it (``global`` needs a coverage task), else raise."""
    if target not in TARGETS:
        raise ValueError(f"target must be one of {TARGETS}, got {target!r}")
    task = task_of(env_id)
    if target == "global" and task not in COVERAGE_TASKS:
        raise ValueError(
            f"target 'global' (the view of the global coverage) needs a coverage task {COVERAGE_TASKS}; "
            f"{env_id} is {task!r}, use target 'local'"
        )
    return target


@dataclass
class MessageSamples:
    """Per-agent samples, one row each.

    ``messages`` ``(n, F)`` float32; ``targets`` ``(n, fov, fov)`` uint8 (0/1); ``masks``
    ``(n, fov, fov)`` bool, the cells that count (free cells in view); ``self_interested`` ``(n,)``
    bool, the sender's role; ``episode`` (the episode's seed), ``step`` (time step), ``agent`` and
    ``positions`` ``(n, 2)`` (row, col on the map) say where each sample comes from.
    """

    messages: np.ndarray
    targets: np.ndarray
    masks: np.ndarray
    self_interested: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    agent: np.ndarray
    positions: np.ndarray

    def __len__(self) -> int:
        return int(self.messages.shape[0])

    def subset(self, index: np.ndarray | slice) -> MessageSamples:
        """The samples at ``index`` (a boolean mask, integer indices or a slice)."""
        return MessageSamples(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    def group(self, role: str) -> MessageSamples:
        """The samples sent by agents of ``role`` (``"cooperative"`` or ``"self_interested"``)."""
        si = check_role(role) == SELF_INTERESTED
        return self.subset(self.self_interested == si)

    def groups(self) -> list[str]:
        """The roles that have samples, self-interested first."""
        present = {SELF_INTERESTED: bool(self.self_interested.any()), COOPERATIVE: bool((~self.self_interested).any())}
        return [role for role in ROLES if present[role]]

    @classmethod
    def concatenate(cls, parts: Sequence[MessageSamples]) -> MessageSamples:
        """All ``parts`` in order (at least one)."""
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)})


def team_size(config: TaskConfig) -> int:
    """The active team members of ``config``: each kept step gives one cooperative sample per member."""
    return int((config.active & role_mask(COOPERATIVE, config.n_agents, config.n_self_interested)).sum())


def split_step_counts(n_steps: int) -> tuple[int, int, int]:
    """Train/validation/test step counts for ``n_steps`` steps in the proportions 50:10:5."""
    total = sum(SPLIT_PARTS)
    test = round(n_steps * SPLIT_PARTS[2] / total)
    validation = round(n_steps * SPLIT_PARTS[1] / total)
    return n_steps - validation - test, validation, test


def steps_needed(n_samples: int, members: int) -> int:
    """The kept steps that give at least ``n_samples`` cooperative samples."""
    return math.ceil(n_samples / members)


def check_n_samples(n_samples: int, members: int) -> int:
    """Return ``n_samples`` if its steps fill all three splits, else raise ``ValueError``."""
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
        raise ValueError(f"n_samples must be an integer >= 1, got {n_samples!r}")
    if min(split_step_counts(steps_needed(n_samples, members))) < 1:
        smallest = next(n for n in range(1, 100) if min(split_step_counts(n)) >= 1)
        raise ValueError(
            f"n_samples={n_samples} is too small to split: with {members} active team member(s) it gives "
            f"{steps_needed(n_samples, members)} step(s), and the 50:10:5 train/validation/test split needs at "
            f"least {smallest} steps (n_samples >= {smallest * members})"
        )
    return int(n_samples)


def collect_samples(
    policy: AdvCommPolicy,
    env_id: str,
    condition: str,
    env_kwargs: Mapping[str, Any] | None = None,
    n_samples: int = 65_000,
    source: str = "encoder",
    target: str = "local",
    keep_prob: float = KEEP_PROB,
    seed: int = 0,
    n_envs: int = 16,
    progress_bar: bool = False,
) -> MessageSamples:
    """Run ``policy`` (sampled actions) under an evaluation ``condition`` and keep steps at random.

    Episodes are those of :func:`sb3_advcomm.evaluation.run_condition`: episode ``e`` runs on a
    world seeded ``seed + e`` for the task's fixed length (or until the task is finished), ``n_envs``
    at a time. Each step of each world is kept with probability ``keep_prob`` (draws seeded by
    ``seed``, as are the actions) until ``ceil(n_samples / team size)`` steps are kept, i.e. at least
    ``n_samples`` cooperative samples; the self-interested agents' samples come on top, one per
    kept step where they are active.
    """
    check_source(source)
    check_target(target, env_id)
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
        raise ValueError(f"n_samples must be an integer >= 1, got {n_samples!r}")
    if not 0.0 < keep_prob <= 1.0:
        raise ValueError(f"keep_prob must lie in (0, 1], got {keep_prob!r}")
    if isinstance(n_envs, bool) or not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
        raise ValueError(f"n_envs must be an integer >= 1, got {n_envs!r}")
    env = AdvCommVecEnv(make_config(env_id, **condition_kwargs(condition, env_kwargs or {}, env_id)), n_envs)
    config = env.config
    si = role_mask(SELF_INTERESTED, config.n_agents, config.n_self_interested)
    agents = np.flatnonzero(config.active)
    members = team_size(config)
    if members == 0:
        raise ValueError(f"the env of {env_id} under {condition!r} has no active team member to sample")
    n_samples = int(n_samples)
    wanted = steps_needed(n_samples, members)
    keep_rng = np.random.default_rng(seed)
    messenger = Messenger(policy, th.Generator(device=policy.device).manual_seed(seed))
    parts: list[MessageSamples] = []
    kept = 0
    bar = tqdm(total=wanted * members, desc="collecting samples", disable=not progress_bar, leave=False)

    def keep(step: Step) -> bool:
        """Keep each world still in its first episode with probability ``keep_prob``; stop when enough."""
        nonlocal kept
        worlds = np.flatnonzero(step.recording & (keep_rng.random(n_envs) < keep_prob))[: wanted - kept]
        if worlds.size:
            messages = (messenger.encoded if source == "encoder" else messenger.filtered).cpu().numpy()
            maps = step.obs["local"][worlds][:, agents]
            targets = maps[:, :, 1] if target == "local" else env.core.global_coverage_view(worlds)[:, agents]
            k, a = worlds.size, agents.size
            parts.append(
                MessageSamples(
                    messages=messages[worlds][:, agents].reshape(k * a, -1).astype(np.float32),
                    targets=targets.reshape(k * a, config.fov, config.fov).astype(np.uint8),
                    masks=(maps[:, :, 0] == 0).reshape(k * a, config.fov, config.fov),
                    self_interested=np.tile(si[agents], k),
                    episode=np.repeat(step.keys[worlds], a),
                    step=np.full(k * a, step.t, dtype=np.int64),
                    agent=np.tile(agents, k),
                    positions=env.core.positions[worlds][:, agents].reshape(k * a, 2).copy(),
                )
            )
            kept += worlds.size
            bar.update(worlds.size * members)
        return kept >= wanted

    policy.set_training_mode(False)
    rollout(messenger, env, PairedSeeds(seed), max_steps=config.max_steps, hook=keep)
    bar.close()
    return MessageSamples.concatenate(parts)


class Messenger:
    """Drives a rollout with ``policy``'s sampled actions (drawn from ``generator``) and keeps what
    every agent sent at the last step: ``encoded`` and ``filtered``, each ``(n_envs, N, F)``."""

    def __init__(self, policy: AdvCommPolicy, generator: th.Generator) -> None:
        self.policy = policy
        self.generator = generator
        self.encoded: th.Tensor | None = None
        self.filtered: th.Tensor | None = None

    def predict(
        self,
        observation: dict[str, np.ndarray],
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = False,
    ) -> tuple[np.ndarray, None]:
        """Sampled actions ``(n_envs, N)`` (``deterministic`` is ignored: the interpreter samples)."""
        policy = self.policy
        tensors = {key: th.as_tensor(value, device=policy.device) for key, value in observation.items()}
        with th.no_grad():
            self.encoded, self.filtered = policy.messages(tensors)
            probs = th.softmax(policy.actor_logits(self.filtered), dim=-1)
            actions = th.multinomial(probs.flatten(0, 1), 1, generator=self.generator).view(probs.shape[:2])
        return actions.cpu().numpy(), None


def collect_episode(
    policy: AdvCommPolicy,
    env_id: str,
    condition: str,
    env_kwargs: Mapping[str, Any] | None = None,
    source: str = "encoder",
    target: str = "local",
    seed: int = 0,
) -> MessageSamples:
    """Every step of the one episode seeded ``seed`` (the pictures' material), every active agent."""
    config = make_config(env_id, **condition_kwargs(condition, env_kwargs or {}, env_id))
    samples = collect_samples(
        policy, env_id, condition, env_kwargs, config.max_steps * team_size(config), source, target, 1.0, seed, 1
    )
    return samples.subset(samples.episode == seed)  # an episode that ends early is followed by the next


def split_samples(samples: MessageSamples, seed: int = 0) -> dict[str, MessageSamples]:
    """``{"train", "validation", "test"}``: the steps (episode, time step) shuffled with ``seed``
    and cut 50:10:5; every sample of a step, self-interested ones included, goes with its step.

    Raises ``ValueError`` when a split would be empty.
    """
    keys, inverse = np.unique(np.stack([samples.episode, samples.step], axis=1), axis=0, return_inverse=True)
    counts = split_step_counts(len(keys))
    if min(counts) < 1:
        raise ValueError(f"{len(keys)} step(s) cannot be split 50:10:5 into non-empty train/validation/test sets")
    order = np.random.default_rng(seed).permutation(len(keys))
    split_of_step = np.empty(len(keys), dtype=np.int64)
    split_of_step[order] = np.repeat(np.arange(len(SPLITS)), counts)
    which = split_of_step[inverse.reshape(-1)]
    return {name: samples.subset(which == index) for index, name in enumerate(SPLITS)}
