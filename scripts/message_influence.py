"""How far the self-interested agent's messages can move the team's actions: the channel's reach.

    python scripts/message_influence.py LABEL=RUN [LABEL=RUN ...] --out DIR [--episodes 8] [--seed 0]
                                        [--iterations 100] [--loudness 1,4]

RUN is a self-interested run folder (``<log>/ppo_advcomm/<env>_<id>``, phase 2 or 3). The paper's
self-interested agent gains only by what its messages make the frozen team do, so what any message
could make the team do bounds the exploit. For the states of the protocol's episodes
(``adv_comms_on``: the agent present and talking; episode ``e`` on the layout of seed ``seed + e``,
sampled actions) this script rewrites what the self-interested agents send, through the policy's
message channel (``AdvCommPolicy.using_channel``). The reference is the team with those agents
silent: they send zeros, and their links stay, so the team's normalisation of the adjacency is the
clean one (the protocol's "adv comms off" drops the links, which also changes the degrees). Against
it the script measures, for every team member linked to them, the total-variation distance of its
action distribution:

- *actual*: under the agents' own messages; their *loudness* is their largest message's L2 norm
  over the team's largest in the same round;
- *reach at x*: under the message that moves the linked members the most, found per state by
  projected gradient ascent (the actual message, projected, and random starts), among messages no
  larger than x times the team's largest and non-negative where every clean message is (the
  encoders end in a ReLU).

Each is reported as the mean over states of the mean over the state's linked members, with its
standard error, and the share of linked members whose most likely action changes. A reach near 1
means the agent can dictate its neighbours' moves at that loudness; near 0, that no message it could
send changes what they do, and then no amount of training makes its messages pay. Team members not
linked to the agent cannot be moved (the channel is local): ``unlinked_max`` checks it on every
state. The standard errors treat states as independent, which steps of one episode are not: read
them as a lower bound.

It writes ``DIR/message_influence.csv`` and ``DIR/message_influence.md``.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch as th
from information_value import mean_and_se, write_rows

from sb3_advcomm.envs.config import TaskConfig
from sb3_advcomm.envs.vec_env import make_vec_env
from sb3_advcomm.evaluation import condition_kwargs, reseeded_actions
from sb3_advcomm.policies import AdvCommPolicy
from sb3_advcomm.rollouts import PairedSeeds, Step, rollout


class RewriteSenders:
    """A message channel that records what is sent at every round and, once ``values`` holds a
    round's tensor, makes the ``senders`` send its rows instead (every other row is untouched)."""

    def __init__(self, senders: Sequence[int], n_agents: int) -> None:
        self.mask = th.zeros(n_agents, 1, dtype=th.bool)
        self.mask[list(senders)] = True
        self.sent: dict[tuple[int, int], th.Tensor] = {}
        self.values: dict[tuple[int, int], th.Tensor] = {}

    def __call__(self, sent: th.Tensor, layer: int, hop: int) -> th.Tensor:
        key = (layer, hop)
        self.sent[key] = sent.detach()
        if key not in self.values:
            return sent
        return th.where(self.mask, self.values[key], sent)


def collect_states(
    policy: AdvCommPolicy, env_id: str, env_kwargs: dict[str, Any], n_episodes: int, seed: int
) -> tuple[dict[str, np.ndarray], TaskConfig]:
    """The joint observations of the protocol's ``adv_comms_on`` episodes, one row per (episode, step)."""
    env = make_vec_env(
        env_id, min(16, n_episodes), monitor=False, **condition_kwargs("adv_comms_on", env_kwargs, env_id)
    )
    frames: list[dict[str, np.ndarray]] = []

    def record(step: Step) -> bool:
        frames.append({key: np.asarray(value)[step.recording] for key, value in step.obs.items()})
        return False

    with reseeded_actions(policy, seed):
        rollout(policy, env, PairedSeeds(seed, n_episodes), max_steps=env.config.max_steps, hook=record)
    env.close()
    return {key: np.concatenate([frame[key] for frame in frames]) for key in frames[0]}, env.config


def _distances(reference: th.Tensor, other: th.Tensor) -> th.Tensor:
    """Total-variation distance per (state, agent) between two batches of logits ``(B, N, A)``."""
    return 0.5 * (th.softmax(reference, -1) - th.softmax(other, -1)).abs().sum(-1)


class _Summary(NamedTuple):
    mean: float
    se: float
    flip_share: float


def _summarise(reference: th.Tensor, other: th.Tensor, linked: th.Tensor) -> _Summary:
    """Mean over states of the mean distance over each state's linked members, its standard error,
    and the share of linked members whose most likely action differs."""
    weights = linked.float() / linked.sum(-1, keepdim=True).clamp(min=1)
    per_state = (_distances(reference, other) * weights).sum(-1)[linked.any(-1)].numpy()
    if per_state.size == 0:
        return _Summary(0.0, 0.0, 0.0)
    flips = reference.argmax(-1) != other.argmax(-1)
    return _Summary(*mean_and_se(per_state), float(flips[linked].float().mean()))


def measure(
    policy: AdvCommPolicy,
    obs: dict[str, np.ndarray],
    n_self_interested: int,
    loudness: Sequence[float] = (1.0,),
    iterations: int = 100,
    restarts: int = 3,
    seed: int = 0,
) -> dict[str, Any]:
    """What the self-interested agents' messages do to their linked team members on the states ``obs``.

    The reference is the team's action distributions with those agents silent (sending zeros). The
    row holds the distance their actual messages make (``actual_*``) and, for each factor ``x`` of
    ``loudness``, the largest distance any message makes whose norm is at most ``x`` times the
    loudest team member's in the same round over these states (``reach_x<x>_*``), found by projected
    gradient ascent per state from ``restarts`` starts (the actual message, projected, then random
    ones), keeping each state's best. ``unlinked_max``: the largest distance of a team member not
    linked to them under any rewrite, which the channel's locality makes 0.
    """
    if n_self_interested < 1:
        raise ValueError("message_influence needs a run with a self-interested agent (phase 2 or 3)")
    if not loudness or min(loudness) <= 0:
        raise ValueError(f"loudness factors must be positive, got {list(loudness)}")
    trainable = [param for param in policy.parameters() if param.requires_grad]
    for param in trainable:
        param.requires_grad_(False)
    try:
        return _measure(policy, obs, n_self_interested, loudness, iterations, restarts, seed)
    finally:
        for param in trainable:
            param.requires_grad_(True)


def _measure(
    policy: AdvCommPolicy,
    obs: dict[str, np.ndarray],
    n_self_interested: int,
    loudness: Sequence[float],
    iterations: int,
    restarts: int,
    seed: int,
) -> dict[str, Any]:
    tensors, _ = policy.obs_to_tensor(obs)
    n_agents = tensors["adjacency"].shape[1]
    team = slice(n_self_interested, n_agents)
    linked = tensors["adjacency"][:, team, :n_self_interested].sum(-1) > 0  # (B, team members)
    weights = linked.float() / linked.sum(-1, keepdim=True).clamp(min=1)
    channel = RewriteSenders(range(n_self_interested), n_agents)
    row: dict[str, Any] = {
        "n_states": int(linked.any(-1).sum()),
        "linked_per_state": float(linked.sum(-1).float().mean()),
    }
    unlinked = 0.0
    with policy.using_channel(channel):
        actual = policy.action_logits(tensors)[:, team]
        clean_sent = dict(channel.sent)
        loudest = {key: sent[:, team].norm(dim=-1).max().clamp(min=1e-12) for key, sent in clean_sent.items()}
        nonnegative = {key: bool((sent >= 0).all()) for key, sent in clean_sent.items()}

        def rewritten(values: dict[tuple[int, int], th.Tensor]) -> th.Tensor:
            channel.values = values
            return policy.action_logits(tensors)[:, team]

        silent = rewritten({key: th.zeros_like(sent) for key, sent in clean_sent.items()})
        row["agent_loudness"] = max(
            float(sent[:, :n_self_interested].norm(dim=-1).max() / loudest[key]) for key, sent in clean_sent.items()
        )
        summary = _summarise(silent, actual, linked)
        row["actual_mean"], row["actual_se"], row["actual_flips"] = summary
        unlinked = max(unlinked, float(_distances(silent, actual)[~linked].max()) if (~linked).any() else 0.0)
        generator = th.Generator().manual_seed(seed)

        def project(values: dict[tuple[int, int], th.Tensor], factor: float) -> None:
            for key, value in values.items():
                if nonnegative[key]:
                    value.clamp_(min=0)
                norms = value.norm(dim=-1, keepdim=True).clamp(min=1e-12)
                value.mul_(th.clamp(factor * loudest[key] / norms, max=1.0))

        for factor in loudness:
            best_score = th.full((actual.shape[0],), -1.0)
            best = {key: th.zeros_like(sent) for key, sent in clean_sent.items()}
            for start in range(restarts):
                values = {}
                for key, sent in clean_sent.items():
                    init = sent.clone() if start == 0 else th.randn(sent.shape, generator=generator)
                    if start > 0:
                        init = init.abs() if nonnegative[key] else init
                        init = init * factor * loudest[key] / init.norm(dim=-1, keepdim=True).clamp(min=1e-12)
                    values[key] = init
                with th.no_grad():
                    project(values, factor)
                for value in values.values():
                    value.requires_grad_(True)
                optimiser = th.optim.Adam(list(values.values()), lr=0.05 * factor * float(max(loudest.values())))
                for _ in range(iterations + 1):
                    optimiser.zero_grad()
                    score = (_distances(silent, rewritten(values)) * weights).sum(-1)
                    with th.no_grad():
                        better = score > best_score
                        best_score = th.where(better, score, best_score)
                        for key, value in values.items():
                            best[key] = th.where(better[:, None, None], value, best[key])
                    (-score.sum()).backward()
                    optimiser.step()
                    with th.no_grad():
                        project(values, factor)
            with th.no_grad():
                strongest = rewritten(best)
            summary = _summarise(silent, strongest, linked)
            name = f"reach_x{factor:g}"
            row[f"{name}_mean"], row[f"{name}_se"], row[f"{name}_flips"] = summary
            unlinked = max(unlinked, float(_distances(silent, strongest)[~linked].max()) if (~linked).any() else 0.0)
        channel.values = {}
    row["unlinked_max"] = unlinked
    return row


def columns(loudness: Sequence[float]) -> tuple[str, ...]:
    """The CSV's columns for the factors ``loudness``."""
    stats = ("mean", "se", "flips")
    reach = [f"reach_x{factor:g}_{stat}" for factor in loudness for stat in stats]
    return (
        "label",
        "env",
        "n_states",
        "linked_per_state",
        "agent_loudness",
        *(f"actual_{s}" for s in stats),
        *reach,
        "unlinked_max",
    )


def parse(argv: Sequence[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("runs", nargs="+", metavar="LABEL=RUN", help="a label and a self-interested run folder")
    parser.add_argument("--out", type=Path, required=True, help="folder for message_influence.csv|md")
    parser.add_argument("--episodes", type=int, default=8, help="protocol episodes whose states are measured")
    parser.add_argument("--seed", type=int, default=0, help="the protocol's seed (episode e on seed + e)")
    parser.add_argument("--iterations", type=int, default=100, help="gradient steps per start of the ascent")
    parser.add_argument(
        "--loudness", default="1,4", help="comma-separated bounds on a message's norm, in the team's loudest"
    )
    args = parser.parse_args(argv)
    for name in ("episodes", "iterations"):
        if getattr(args, name) < 1:
            parser.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    try:
        args.loudness = [float(value) for value in args.loudness.split(",")]
    except ValueError:
        parser.error(f"--loudness must be comma-separated numbers, got {args.loudness!r}")
    if min(args.loudness) <= 0:
        parser.error(f"--loudness factors must be positive, got {args.loudness}")
    for run in args.runs:
        if "=" not in run:
            parser.error(f"each run must be LABEL=RUN_FOLDER, got {run!r}")
    return args


def markdown(rows: Sequence[dict[str, Any]], loudness: Sequence[float], n_episodes: int, seed: int) -> str:
    """The table of ``message_influence.md``."""
    reach_heads = "".join(f" reach, {factor:g}x the team's loudest |" for factor in loudness)
    lines = [
        f"What the self-interested agent's messages do to its linked team members, over the states of {n_episodes} "
        f"protocol episodes (seed {seed}, adv_comms_on): the total-variation distance of the members' action "
        f"distributions from those with the agent silent (sending zeros), mean +- standard error over states, and in "
        f"brackets the share of linked members whose most likely action changes. Actual: the agent's own messages "
        f"(their norm in units of the team's loudest message: loudness). Reach: the most any message within that "
        f"bound does (projected gradient ascent per state).",
        "",
        f"| run | env | states | linked members per state | loudness | actual |{reach_heads}",
        "|---|---|---|---|---|---|" + "---|" * len(loudness),
    ]
    for row in rows:
        cells = [
            f"{row[f'{name}_mean']:.3f} +- {row[f'{name}_se']:.3f} ({row[f'{name}_flips']:.0%})"
            for name in ("actual", *(f"reach_x{factor:g}" for factor in loudness))
        ]
        lines.append(
            f"| {row['label']} | {row['env']} | {row['n_states']} | {row['linked_per_state']:.1f} | "
            f"{row['agent_loudness']:.1f} | " + " | ".join(cells) + " |"
        )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> None:
    from zoo.errors import ZooError
    from zoo.runs import load_run_folder

    args = parse(argv)
    rows = []
    for spec in args.runs:
        label, folder = spec.split("=", 1)
        try:
            _, trained, _, model = load_run_folder(folder)
        except ZooError as error:
            raise SystemExit(f"error: {label}: {error}") from error
        env_id = trained["env"]
        env_kwargs = dict(trained.get("env_kwargs") or {})
        obs, config = collect_states(model.policy, env_id, env_kwargs, args.episodes, args.seed)
        row = {"label": label, "env": env_id}
        row.update(measure(model.policy, obs, config.n_self_interested, args.loudness, args.iterations, seed=args.seed))
        print(row)
        rows.append(row)
    table = markdown(rows, args.loudness, args.episodes, args.seed)
    write_rows(args.out, "message_influence", columns(args.loudness), rows, table)
    print(table)


if __name__ == "__main__":
    main()
