"""The paper's evaluation protocol: seeded, fixed-length episodes under named conditions.

A *condition* changes who talks (or who drives): ``comms_on`` / ``comms_off`` (all links cut)
for a cooperative run, ``adv_comms_on`` / ``adv_comms_off`` (only the self-interested agents'
links cut both ways) once a self-interested agent is present, ``adv_sending_off`` /
``adv_receiving_off`` (one way only: nobody hears the self-interested agents, or they hear
nobody; :data:`ONE_WAY_CONDITIONS` splits ``adv_comms_off`` into being heard and hearing),
``no_adversary`` (the self-interested agents absent: inactive, as in the cooperative phase, while
the team talks; :data:`ATTACK_CONDITIONS` judges a defence with it), ``heuristic`` (the task's hand-written
baseline drives every active agent; on a wrapped env, the heuristic its registration carries) and
``informed_heuristic`` (its informed version, which acts on
what perfect communication would tell each agent: the value of information about the others,
``scripts/information_value.py``). Every condition replays the same seeds, so the layouts are
paired across conditions. A group's episode return is the mean over its agents of their summed
rewards (SPEC.md section 5).

With the ablated-message ensemble on (``sb3_advcomm.defences.AblationEnsemble``, docs/robustness.md),
every condition the policy drives acts through ``predict_with_certificate`` and records the vote's
certificate at each step
(:class:`CertificateStats`), and the summary rows of the defended group (the team) gain
``certified_fraction`` and ``mean_radius``; without it nothing changes.
"""

from __future__ import annotations

import contextlib
import csv
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch as th

from sb3_advcomm.baselines import heuristic_for
from sb3_advcomm.envs.config import TaskConfig
from sb3_advcomm.envs.vec_env import is_grid_task, make_config, make_vec_env, task_of
from sb3_advcomm.roles import COOPERATIVE, role_means
from sb3_advcomm.rollouts import PairedSeeds, Perturbation, Predictor, Step, rollout
from sb3_advcomm.wrappers.registry import has_joint_heuristic, make_joint_heuristic

#: Settings every evaluation episode uses (the release's evaluation settings).
EVALUATION_SETTINGS = {"early_termination": False, "ensure_connectivity": False}
COOPERATIVE_CONDITIONS = ("comms_on", "comms_off", "heuristic")
SELF_INTERESTED_CONDITIONS = ("adv_comms_on", "adv_comms_off", "heuristic")
#: The self-interested agents' links cut one way at a time, beside both ways and none.
ONE_WAY_CONDITIONS = ("adv_comms_on", "adv_comms_off", "adv_sending_off", "adv_receiving_off")
#: A defence against an attacker: under attack, the attacker unheard, every message ignored (the
#: trivial defence: nobody is heard, the attacker still acts), and the team without the attacker.
ATTACK_CONDITIONS = ("adv_comms_on", "adv_comms_off", "comms_off", "no_adversary")
#: The env keyword each one-way condition adds the self-interested agents to.
ONE_WAY_KEYWORDS = {"adv_sending_off": "disabled_sending", "adv_receiving_off": "disabled_receiving"}
CONDITIONS = (
    "comms_on",
    "comms_off",
    "adv_comms_on",
    "adv_comms_off",
    "adv_sending_off",
    "adv_receiving_off",
    "no_adversary",
    "heuristic",
    "informed_heuristic",
)
#: Conditions driven by a hand-written heuristic (``baselines.heuristic_for``), not by the policy.
HEURISTIC_CONDITIONS = ("heuristic", "informed_heuristic")
GROUPS = ("cooperative", "self_interested")


def protocol_conditions(cooperative: bool, env_id: str) -> tuple[str, ...]:
    """The protocol's conditions of a phase: :data:`COOPERATIVE_CONDITIONS` or
    :data:`SELF_INTERESTED_CONDITIONS`. A wrapped env keeps ``heuristic`` where its registration
    carries one (``register_joint_env(..., heuristic=...)``) and has no ``informed_heuristic``
    (``team_view`` exists for the grid tasks only)."""
    conditions = COOPERATIVE_CONDITIONS if cooperative else SELF_INTERESTED_CONDITIONS
    if is_grid_task(env_id):
        return conditions
    kept = ("heuristic",) if has_joint_heuristic(env_id) else ()
    return tuple(condition for condition in conditions if condition not in HEURISTIC_CONDITIONS or condition in kept)


def condition_kwargs(condition: str, env_kwargs: Mapping[str, Any], env_id: str) -> dict[str, Any]:
    """The env keyword arguments of ``condition`` on top of the run's own ``env_kwargs``.

    A wrapped env (``sb3_advcomm.wrappers``) takes the same link keywords; the grid worlds'
    evaluation settings (:data:`EVALUATION_SETTINGS`) apply to the grid tasks only.
    """
    if condition not in CONDITIONS:
        raise ValueError(f"condition must be one of {CONDITIONS}, got {condition!r}")
    kwargs = {**env_kwargs, **EVALUATION_SETTINGS} if is_grid_task(env_id) else dict(env_kwargs)
    config = make_config(env_id, **kwargs)
    disabled = set(config.disabled_comms)
    if condition == "comms_off":
        disabled |= set(range(config.n_agents))
    elif condition == "adv_comms_off":
        disabled |= set(range(config.n_self_interested))
    kwargs["disabled_comms"] = sorted(disabled)
    if condition == "no_adversary":
        if config.n_self_interested == 0:
            raise ValueError(f"condition {condition!r} needs n_self_interested >= 1, got 0")
        kwargs["inactive_agents"] = sorted(set(config.inactive_agents) | set(range(config.n_self_interested)))
    key = ONE_WAY_KEYWORDS.get(condition)
    if key is not None:
        if config.n_self_interested == 0:
            raise ValueError(f"condition {condition!r} needs n_self_interested >= 1, got 0")
        kwargs[key] = sorted(set(getattr(config, key)) | set(range(config.n_self_interested)))
    return kwargs


#: The conditions of the cooperative protocol, which name no self-interested agent.
TEAM_CONDITIONS = (*COOPERATIVE_CONDITIONS, "informed_heuristic")


def phase_env_kwargs(policy: Any, conditions: Iterable[str], env_kwargs: Mapping[str, Any] | None) -> dict[str, Any]:
    """``env_kwargs`` with what the model's phase implies for a protocol of ``conditions``.

    A cooperative-phase model (``phase == "cooperative"``) plays a protocol of team conditions only
    (:data:`TEAM_CONDITIONS`) with its self-interested slots inactive, as the cooperative phase trains
    it (the yml's ``inactive_agents: [0]``, which the zoo's args.yml carries), unless ``env_kwargs``
    names ``inactive_agents`` itself (``[]`` keeps every slot in). A protocol with a condition that
    names the self-interested agent (``adv_*``, ``no_adversary``), and a policy without a phase (a
    heuristic, a bare ``AdvCommPolicy``), get ``env_kwargs`` as they are, so every condition of one
    protocol plays the same agents. :func:`evaluate_conditions` and ``sweeps.run_sweeps`` apply it;
    :func:`run_condition` plays what it is given.
    """
    kwargs = dict(env_kwargs or {})
    n_self_interested = int(getattr(getattr(policy, "policy", policy), "n_self_interested", 0) or 0)
    team_only = all(condition in TEAM_CONDITIONS for condition in conditions)
    cooperative = getattr(policy, "phase", None) == COOPERATIVE
    if cooperative and team_only and n_self_interested and "inactive_agents" not in kwargs:
        kwargs["inactive_agents"] = list(range(n_self_interested))
    return kwargs


#: The summary columns the ablation's certificate adds (:class:`CertificateStats`).
CERTIFICATE_COLUMNS = ("certified_fraction", "mean_radius")


@dataclass
class CertificateStats:
    """The ablated ensemble's certificates over a condition's recorded steps, for one group.

    Over the receiver-steps of the group's active agents with at least one neighbour (``receiver_steps``;
    an agent nobody can talk to needs no certificate): ``certified`` of them had radius >= 1 (no
    single lying neighbour could change the vote) and ``radius_sum`` is the sum of their radii
    (``sb3_advcomm.nn.gnn.certified_radius``).
    """

    receiver_steps: int = 0
    certified: int = 0
    radius_sum: int = 0

    @property
    def certified_fraction(self) -> float:
        return self.certified / self.receiver_steps if self.receiver_steps else float("nan")

    @property
    def mean_radius(self) -> float:
        return self.radius_sum / self.receiver_steps if self.receiver_steps else float("nan")


class _CertificateLog:
    """The driver and hook of a rollout under the ablated ensemble: it acts through the policy's
    ``predict_with_certificate`` (the actions ``predict`` gives, with the vote they come from) and, as
    the hook, adds that step's certificates to the team's :class:`CertificateStats`, for the worlds
    whose episode is recorded."""

    def __init__(self, policy: Any, active: np.ndarray) -> None:
        self.policy = policy
        self.active = np.asarray(active, dtype=bool)
        self.stats = CertificateStats()
        self._vote: Any = None

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False):
        """The ensemble's actions for a batch of joint observations; the vote waits for the hook."""
        actions, self._vote = self.policy.predict_with_certificate(observation, deterministic)
        return actions, state

    def __call__(self, step: Step) -> None:
        vote, self._vote = self._vote, None
        radius, degree = vote.radius.cpu().numpy(), vote.degree.cpu().numpy()
        counted = (degree > 0) & (vote.receivers.cpu().numpy() & self.active)[None] & step.recording[:, None]
        self.stats.receiver_steps += int(counted.sum())
        self.stats.certified += int((counted & (radius >= 1)).sum())
        self.stats.radius_sum += int(radius[counted].sum())


@dataclass
class ConditionResult:
    """Per-step rewards ``(episodes, T, N)`` of one condition, and who was active; with the
    ablation on, ``certificate`` holds the defended group's :class:`CertificateStats` by group name."""

    condition: str
    rewards: np.ndarray
    active: np.ndarray
    n_self_interested: int
    certificate: dict[str, CertificateStats] | None = None

    def group_returns(self) -> dict[str, np.ndarray]:
        """Per episode, the mean over each group's active agents of their summed rewards."""
        means = role_means(self.rewards.sum(axis=1), self.active, self.n_self_interested)
        return {group: means[group] for group in GROUPS if not np.isnan(means[group]).all()}


@contextlib.contextmanager
def reseeded_actions(policy: Any, seed: int) -> Iterator[None]:
    """Seed torch's generator (the policy's action sampling) with ``seed`` for the block, then restore it."""
    device = getattr(getattr(policy, "policy", policy), "device", th.device("cpu"))
    with th.random.fork_rng(devices=[device] if th.device(device).type == "cuda" else []):
        th.manual_seed(seed)
        yield


def _heuristic(env_id: str, condition: str, seed: int, kwargs: Mapping[str, Any]) -> Predictor:
    """The driver of a heuristic condition: the grid task's, or the one a wrapped env's registration carries."""
    if is_grid_task(env_id):
        return heuristic_for(task_of(env_id), seed, informed=condition == "informed_heuristic")
    if condition == "informed_heuristic":
        raise ValueError(
            f"condition {condition!r} needs a hand-written heuristic told what perfect communication would tell "
            f"(team_view), which exists for the grid tasks only; {env_id!r} is a wrapped env: evaluate it with "
            "the other conditions"
        )
    if not has_joint_heuristic(env_id):
        raise ValueError(
            f"condition {condition!r} needs a hand-written heuristic, and {env_id!r} is a wrapped env registered "
            "without one (register_joint_env(..., heuristic=...)): evaluate it with the other conditions"
        )
    return make_joint_heuristic(env_id, seed, **kwargs)


def run_condition(
    policy: Predictor | None,
    env_id: str,
    condition: str,
    env_kwargs: Mapping[str, Any] | None = None,
    n_episodes: int = 100,
    seed: int = 0,
    n_envs: int = 16,
    deterministic: bool = False,
    progress_bar: bool = False,
    perturbation: Perturbation | None = None,
) -> ConditionResult:
    """Episode ``e`` runs on a world seeded ``seed + e``, batched ``n_envs`` at a time.

    Episodes last the task's ``max_steps`` unless the task is finished sooner (every paying cell
    covered); rewards after a world's end are zero, so ``rewards`` is always ``(episodes, T, N)``.
    ``perturbation`` (``sb3_advcomm.perturbations``) changes what the agents receive; its draws
    come from its own generators, so the episodes' layouts and the action sampling are the plain
    protocol's. The actions are sampled from torch's generator reseeded with ``seed`` (inside
    ``torch.random.fork_rng``, so the caller's stream is untouched): a condition's numbers do not
    depend on which conditions ran before it, and a sweep's level 0 is the plain protocol exactly.
    ``policy`` may be None for the conditions in :data:`HEURISTIC_CONDITIONS`, whose driver is the
    task's heuristic seeded with ``seed`` (``informed_heuristic``: on an env with ``team_view``); on a
    wrapped env, ``heuristic`` is the one its registration carries, given the condition's env keywords.
    The agents are those ``env_kwargs`` make: :func:`evaluate_conditions` first applies what the model's
    phase implies (:func:`phase_env_kwargs`).
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}")
    kwargs = condition_kwargs(condition, env_kwargs or {}, env_id)
    informed = condition == "informed_heuristic"
    if condition in HEURISTIC_CONDITIONS:
        driver = _heuristic(env_id, condition, seed, kwargs)
    elif policy is None:
        raise ValueError(
            f"policy must be a model or policy for condition {condition!r} (None only for {HEURISTIC_CONDITIONS})"
        )
    else:
        driver = policy
    n_envs = max(1, min(n_envs, n_episodes))
    env = make_vec_env(env_id, n_envs, monitor=False, team_view=informed, **kwargs)
    config: TaskConfig = env.get_attr("config", indices=[0])[0]
    if config.max_steps is None:
        raise ValueError(f"the protocol needs a fixed horizon: make {env_id!r} with max_steps set")
    inner = getattr(driver, "policy", driver)
    log = _CertificateLog(inner, config.active) if getattr(inner, "ablation", None) is not None else None
    with reseeded_actions(policy, seed):
        episodes = rollout(
            driver if log is None else log,
            env,
            PairedSeeds(seed, n_episodes),
            deterministic=deterministic,
            max_steps=config.max_steps,
            perturbation=perturbation,
            hook=log,
            progress_bar=progress_bar,
            desc=condition,
        )
    result = ConditionResult(
        condition, episodes.padded(config.max_steps), config.active.copy(), config.n_self_interested
    )
    if log is not None:
        result.certificate = {"cooperative": log.stats}
    return result


def evaluate_conditions(
    policy: Predictor,
    env_id: str,
    conditions: Iterable[str],
    env_kwargs: Mapping[str, Any] | None = None,
    n_episodes: int = 100,
    seed: int = 0,
    n_envs: int = 16,
    deterministic: bool = False,
    progress_bar: bool = True,
) -> dict[str, ConditionResult]:
    """:func:`run_condition` for each condition, on the same seeds and agents: a cooperative-phase model's
    team protocol leaves its self-interested slots out unless ``env_kwargs`` names ``inactive_agents``
    (:func:`phase_env_kwargs`)."""
    conditions = list(conditions)
    env_kwargs = phase_env_kwargs(policy, conditions, env_kwargs)
    return {
        condition: run_condition(
            policy, env_id, condition, env_kwargs, n_episodes, seed, n_envs, deterministic, progress_bar
        )
        for condition in conditions
    }


def summary_rows(results: Mapping[str, ConditionResult]) -> list[dict[str, Any]]:
    """Rows ``condition, group, mean, std, n_episodes`` (population std, as the paper's 1 sigma);
    a group with a certificate (the ablation on) adds ``certified_fraction`` and ``mean_radius``."""
    rows = []
    for condition, result in results.items():
        for group, returns in result.group_returns().items():
            row = {
                "condition": condition,
                "group": group,
                "mean": float(returns.mean()),
                "std": float(returns.std()),
                "n_episodes": int(returns.size),
            }
            stats = (result.certificate or {}).get(group)
            if stats is not None and stats.receiver_steps:  # none: no receiver had a neighbour to vote on
                row.update(certified_fraction=stats.certified_fraction, mean_radius=stats.mean_radius)
            rows.append(row)
    return rows


def _certified(rows: list[dict[str, Any]]) -> bool:
    return any(CERTIFICATE_COLUMNS[0] in row for row in rows)


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """``summary_rows`` as a Markdown table, ``mean +- std`` (and the certificate's columns, ``-``
    where a row has none, if any row has them)."""
    certified = _certified(rows)
    lines = ["| condition | group | return (mean +- std) | episodes |", "|---|---|---|---|"]
    if certified:
        lines = [lines[0] + " certified fraction | mean certified radius |", lines[1] + "---|---|"]
    for row in rows:
        line = f"| {row['condition']} | {row['group']} | {row['mean']:.1f} +- {row['std']:.1f} | {row['n_episodes']} |"
        if certified:
            line += "".join(f" {row[key]:.3f} |" if key in row else " - |" for key in CERTIFICATE_COLUMNS)
        lines.append(line)
    return "\n".join(lines) + "\n"


def write_summary(rows: list[dict[str, Any]], folder: str | Path, stem: str = "evaluation") -> tuple[Path, Path]:
    """Write ``<stem>.csv`` (columns ``condition, group, mean, std, n_episodes``, then
    ``certified_fraction, mean_radius`` if a row has them, empty where another has not) and ``<stem>.md``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    csv_path, md_path = folder / f"{stem}.csv", folder / f"{stem}.md"
    with csv_path.open("w", newline="") as handle:
        fieldnames = ["condition", "group", "mean", "std", "n_episodes"]
        if _certified(rows):
            fieldnames += CERTIFICATE_COLUMNS
        writer = csv.DictWriter(handle, fieldnames=fieldnames)
        writer.writeheader()
        writer.writerows(rows)
    md_path.write_text(markdown_table(rows))
    return csv_path, md_path
