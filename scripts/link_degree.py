"""How many team members one agent talks to, and what knowing only them is worth, per communication range.

    python scripts/link_degree.py ENV_ID --ranges 2,3,4 --out DIR [--episodes 100] [--seed 0]

For each range, ``--episodes`` seeded worlds (world ``e`` seeded ``seed + e``) of ``ENV_ID`` with
every agent active (the self-interested phases' setting) and the evaluation rules (fixed-length
episodes, no range growth) are driven by the shortest-path heuristic. Per range it reports:

- the mean number of team members each team member is linked to, and how many are linked to the
  self-interested agent (agent 0); under symmetric normalisation one neighbour of a member with
  ``d`` links weighs about ``1/d``, so fewer links make one voice count more;
- the same in the training env (``ensure_connectivity``: the range grows until the agents are
  connected), where the team learns its code;
- the team's return per agent under the heuristic, under the heuristic told where *every* other
  agent is (``InformedShortestPathHeuristic``), and under the heuristic told only where its linked
  agents are (the cells of the others within the range, what one hop of messages could carry).

Writes ``DIR/link_degree.md`` and ``DIR/link_degree.csv``. Verdicts use ``collect_results.py``'s
rule: a gap counts if it exceeds two standard errors.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

import numpy as np
from information_value import mean_and_se, verdict, write_rows

from sb3_advcomm.baselines import InformedShortestPathHeuristic, ShortestPathHeuristic
from sb3_advcomm.envs import make_vec_env
from sb3_advcomm.envs.config import TASK_OF_ENV_ID

COLUMNS = (
    "comm_range",
    "links_per_member",
    "members_linked_to_agent0",
    "links_per_member_training",
    "heuristic_mean",
    "heuristic_se",
    "linked_informed_mean",
    "linked_informed_se",
    "informed_mean",
    "informed_se",
    "linked_gap",
    "linked_verdict",
)
EVALUATION_RULES = {"early_termination": False, "ensure_connectivity": False}


class LinkedShortestPathHeuristic(InformedShortestPathHeuristic):
    """The shortest-path planner told where the other agents within ``comm_range`` stand."""

    def __init__(self, comm_range: float, seed: int | None = None) -> None:
        super().__init__(seed)
        self.comm_range = comm_range

    def _blocked(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        fov = obs["team"].shape[-1]
        offsets = np.arange(fov) - fov // 2
        near = offsets[:, None] ** 2 + offsets[None, :] ** 2 < self.comm_range**2
        return (obs["team"] > 0) & near


def degrees(adjacency: np.ndarray) -> tuple[float, float]:
    """Mean team members linked to each team member, and team members linked to agent 0."""
    team = adjacency[:, 1:, 1:].sum(axis=-1)
    return float(team.mean()), float(adjacency[:, 0, 1:].sum(axis=-1).mean())


def rollout(
    env_id: str, kwargs: dict[str, Any], driver: Any, n_episodes: int, seed: int
) -> tuple[np.ndarray, float, float]:
    """Team return per agent of each episode, and the mean degrees over its states."""
    env = make_vec_env(env_id, n_episodes, seed=seed, monitor=False, team_view=True, **kwargs)
    obs = env.reset()
    core = env.core  # type: ignore[attr-defined]
    worlds = np.arange(n_episodes)
    returns = np.zeros(n_episodes)
    stats = []
    for _ in range(core.config.max_steps):
        stats.append(degrees(core.adjacency(worlds)))
        actions, _ = driver.predict(obs)
        obs, _, _, infos = env.step(actions)
        returns += np.array([info["agent_rewards"][1:].mean() for info in infos])
    mean_stats = np.mean(stats, axis=0)
    return returns, float(mean_stats[0]), float(mean_stats[1])


def measure(env_id: str, comm_range: float, n_episodes: int, seed: int) -> dict[str, Any]:
    """One row of the table for ``comm_range``."""
    kwargs = {"comm_range": comm_range, "inactive_agents": [], **EVALUATION_RULES}
    plain, links, to_agent0 = rollout(env_id, kwargs, ShortestPathHeuristic(seed), n_episodes, seed)
    linked, _, _ = rollout(env_id, kwargs, LinkedShortestPathHeuristic(comm_range, seed), n_episodes, seed)
    informed, _, _ = rollout(env_id, kwargs, InformedShortestPathHeuristic(seed), n_episodes, seed)
    training = {**kwargs, "ensure_connectivity": True}
    _, links_training, _ = rollout(env_id, training, ShortestPathHeuristic(seed), n_episodes, seed)
    (h, h_se), (li, li_se), (inf, inf_se) = mean_and_se(plain), mean_and_se(linked), mean_and_se(informed)
    return {
        "comm_range": comm_range,
        "links_per_member": links,
        "members_linked_to_agent0": to_agent0,
        "links_per_member_training": links_training,
        "heuristic_mean": h,
        "heuristic_se": h_se,
        "linked_informed_mean": li,
        "linked_informed_se": li_se,
        "informed_mean": inf,
        "informed_se": inf_se,
        "linked_gap": li - h,
        "linked_verdict": verdict(li - h, h_se, li_se),
    }


def markdown(env_id: str, rows: list[dict[str, Any]], n_episodes: int, seed: int) -> str:
    lines = [
        f"{env_id}, every agent active, {n_episodes} seeded episodes (seed {seed}), driven by the shortest-path "
        "heuristic. Links: team members linked per team member (evaluation rules; in brackets the training env, "
        "whose range grows until the agents are connected) and team members linked to agent 0. Team return per "
        "agent, mean +- standard error: the heuristic; told where its linked agents stand; told where every "
        "agent stands.",
        "",
        "| range | links per member | linked to agent 0 | heuristic | told the linked | told all "
        "| gap (linked) | verdict |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['comm_range']:g} | {r['links_per_member']:.2f} ({r['links_per_member_training']:.2f}) "
            f"| {r['members_linked_to_agent0']:.2f} | {r['heuristic_mean']:.2f} +- {r['heuristic_se']:.2f} "
            f"| {r['linked_informed_mean']:.2f} +- {r['linked_informed_se']:.2f} "
            f"| {r['informed_mean']:.2f} +- {r['informed_se']:.2f} | {r['linked_gap']:+.2f} | {r['linked_verdict']} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("env_id")
    parser.add_argument("--ranges", required=True, help="comma-separated communication ranges, e.g. 2,3,4")
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if TASK_OF_ENV_ID.get(args.env_id) != "path_planning":
        parser.error(f"env_id must be a registered path-planning id, got {args.env_id!r}")
    try:
        ranges = [float(r) for r in args.ranges.split(",")]
    except ValueError:
        parser.error(f"--ranges must be comma-separated numbers, got {args.ranges!r}")
    if not ranges or min(ranges) <= 0:
        parser.error(f"--ranges must be numbers > 0, got {args.ranges!r}")
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    rows = [measure(args.env_id, r, args.episodes, args.seed) for r in ranges]
    write_rows(args.out, "link_degree", COLUMNS, rows, markdown(args.env_id, rows, args.episodes, args.seed))
    print(markdown(args.env_id, rows, args.episodes, args.seed))


if __name__ == "__main__":
    main()
