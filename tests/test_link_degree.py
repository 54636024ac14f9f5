"""scripts/link_degree.py: links per team member and what knowing only the linked agents is worth."""

from __future__ import annotations

import csv

import numpy as np
import pytest

from sb3_advcomm.baselines import InformedShortestPathHeuristic, ShortestPathHeuristic
from sb3_advcomm.envs.vec_env import make_vec_env

ENV_ID = "AdvComm/PathPlanningMini-v0"


@pytest.fixture
def link_degree(monkeypatch):
    monkeypatch.syspath_prepend("scripts")
    import link_degree

    return link_degree


def test_degrees_count_team_links_and_the_agents_links(link_degree) -> None:
    adjacency = np.zeros((1, 4, 4), dtype=np.float32)
    for i, j in ((0, 1), (0, 2), (1, 2)):  # agent 0 linked to members 1 and 2; 1 and 2 linked; 3 alone
        adjacency[0, i, j] = adjacency[0, j, i] = 1
    per_member, to_agent0 = link_degree.degrees(adjacency)
    assert per_member == pytest.approx((1 + 1 + 0) / 3)  # links among the team only
    assert to_agent0 == 2


def test_the_linked_planner_sits_between_blind_and_all_knowing(link_degree) -> None:
    env = make_vec_env(ENV_ID, 8, seed=0, monitor=False, team_view=True, inactive_agents=[])
    obs = env.reset()
    assert obs["team"].any()  # somebody stands in somebody's view
    blind = ShortestPathHeuristic(0)._blocked(obs)
    everyone = InformedShortestPathHeuristic(0)._blocked(obs)
    near = link_degree.LinkedShortestPathHeuristic(2.5, 0)._blocked(obs)
    assert not blind.any()
    assert not (near & ~everyone).any()  # told only about cells the all-knowing planner blocks
    assert near.sum() < everyone.sum()  # and not about all of them
    assert np.array_equal(link_degree.LinkedShortestPathHeuristic(100.0, 0)._blocked(obs), everyone)
    assert not link_degree.LinkedShortestPathHeuristic(0.5, 0)._blocked(obs).any()
    fov = obs["team"].shape[-1]
    rows, cols = np.nonzero(near.reshape(-1, fov, fov).any(axis=0))
    assert np.all((rows - fov // 2) ** 2 + (cols - fov // 2) ** 2 < 2.5**2)  # only cells within the range


def test_a_longer_range_links_more_and_the_tables_are_written(link_degree, tmp_path) -> None:
    link_degree.main([ENV_ID, "--ranges", "2,4", "--out", str(tmp_path), "--episodes", "4"])
    with (tmp_path / "link_degree.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert [float(r["comm_range"]) for r in rows] == [2.0, 4.0]
    short, long = rows
    assert float(short["links_per_member"]) < float(long["links_per_member"])
    for row in rows:  # the training env only ever adds links (its range grows until connected)
        assert float(row["links_per_member_training"]) >= float(row["links_per_member"])
    assert short["heuristic_mean"] == long["heuristic_mean"]  # the blind planner ignores the range
    assert "| 2 |" in (tmp_path / "link_degree.md").read_text()


@pytest.mark.parametrize(
    "argv, message",
    [
        (["AdvComm/CoverageMini-v0", "--ranges", "2"], "env_id must be a registered path-planning id"),
        ([ENV_ID, "--ranges", "two"], "--ranges must be comma-separated numbers"),
        ([ENV_ID, "--ranges", "2,0"], "--ranges must be numbers > 0"),
        ([ENV_ID, "--ranges", "2", "--episodes", "0"], "--episodes must be >= 1"),
    ],
)
def test_bad_arguments_are_refused_by_name(link_degree, tmp_path, capsys, argv, message) -> None:
    with pytest.raises(SystemExit):
        link_degree.main([*argv, "--out", str(tmp_path)])
    assert message in capsys.readouterr().err
