"""The heuristics: their rules on hand-made crops, that they beat uniform random actions, and that
their informed versions use what they are told about the others and gain from it."""

import numpy as np
import pytest

import sb3_advcomm
from sb3_advcomm.baselines import (
    InformedCoverageHeuristic,
    InformedShortestPathHeuristic,
    RandomCoverageHeuristic,
    ShortestPathHeuristic,
    heuristic_for,
)
from sb3_advcomm.envs.world import MOVES
from sb3_advcomm.evaluation import run_condition


def _crop(fov=5, n=1):
    return np.zeros((n, 2, fov, fov), dtype=np.uint8)


def test_random_heuristic_prefers_uncovered_free_neighbours():
    local = _crop()
    local[0, 0, 2, 1] = 1  # obstacle to the left (action 2)
    local[0, 1, 1, 2] = 1  # covered above (action 3)
    local[0, 1, 3, 2] = 1  # covered below (action 4)
    policy = RandomCoverageHeuristic(0)
    actions = {int(policy.predict({"local": local})[0][0]) for _ in range(50)}
    assert actions == {1}  # the only free uncovered neighbour: right
    local[0, 1, 2, 3] = 1  # now right is covered too: any free neighbour
    actions = {int(policy.predict({"local": local})[0][0]) for _ in range(200)}
    assert actions == {1, 3, 4}
    boxed = _crop()
    boxed[0, 0, 1, 2] = boxed[0, 0, 3, 2] = boxed[0, 0, 2, 1] = boxed[0, 0, 2, 3] = 1
    assert policy.predict({"local": boxed})[0][0] == 0


def test_shortest_path_goes_around_walls_and_stays_on_goal():
    local = _crop(fov=7)
    local[0, 1, 3, 6] = 1  # goal three cells to the right
    local[0, 0, 2:5, 4] = 1  # a wall in between, open above and below its ends
    action = ShortestPathHeuristic().predict({"local": local})[0][0]
    assert action in (3, 4)  # the straight move (1) would hit nothing but leads into the wall
    on_goal = _crop(fov=7)
    on_goal[0, 1, 3, 3] = 1
    assert ShortestPathHeuristic().predict({"local": on_goal})[0][0] == 0
    straight = _crop(fov=7)
    straight[0, 1, 0, 3] = 1  # goal straight up
    assert ShortestPathHeuristic().predict({"local": straight})[0][0] == 3


def test_predict_keeps_the_batch_shape_and_checks_input():
    vec = sb3_advcomm.make_vec_env("AdvComm/PathPlanning-v0", 3, seed=0)
    actions, state = heuristic_for("path_planning").predict(vec.reset())
    assert actions.shape == (3, 16) and state is None
    with pytest.raises(ValueError, match="local"):
        RandomCoverageHeuristic().predict({"state": np.zeros(3)})


@pytest.mark.parametrize(
    ("env_id", "task"), [("AdvComm/Coverage-v0", "coverage"), ("AdvComm/PathPlanning-v0", "path_planning")]
)
def test_heuristics_beat_uniform_random_actions(env_id, task):
    def mean_return(policy):
        vec = sb3_advcomm.make_vec_env(env_id, 4, seed=1, early_termination=False, max_steps=50)
        obs, total = vec.reset(), 0.0
        for _ in range(50):
            obs, rewards, _, _ = vec.step(policy(obs))
            total += rewards.sum()
        return total

    rng = np.random.default_rng(0)
    heuristic = heuristic_for(task, 0)
    assert mean_return(lambda obs: heuristic.predict(obs)[0]) > 1.2 * mean_return(
        lambda obs: rng.integers(0, 5, obs["local"].shape[:2])
    )


def _target_values(grid, actions):
    """``grid[..., centre + move]`` of each agent's chosen move, ``(B, N)`` (crops of side >= 3)."""
    centre = grid.shape[-1] // 2
    rows, cols = centre + MOVES[actions, 0], centre + MOVES[actions, 1]
    b, n = np.indices(actions.shape)
    return grid[b, n, rows, cols]


def test_informed_coverage_prefers_cells_nobody_covered_then_its_own_fresh_cells():
    local, team = _crop(), np.zeros((1, 5, 5), dtype=np.uint8)
    team[0, 2, 1] = team[0, 1, 2] = 1  # teammates covered left (action 2) and up (action 3)
    local[0, 0, 3, 2] = 1  # obstacle below (action 4)
    policy = InformedCoverageHeuristic(0)
    assert {int(policy.predict({"local": local, "team": team})[0][0]) for _ in range(50)} == {1}
    team[0, 2, 3] = 1  # right covered by the team too: every free neighbour is covered by somebody
    local[0, 1, 2, 1] = 1  # ... and the agent itself covered left: the cells new to it win
    assert {int(policy.predict({"local": local, "team": team})[0][0]) for _ in range(200)} == {1, 3}
    with pytest.raises(ValueError, match="team_view=True"):
        policy.predict({"local": local})


def test_informed_coverage_never_steps_onto_team_coverage_while_a_fresh_cell_is_next_to_it():
    vec = sb3_advcomm.make_vec_env("AdvComm/CoverageMini-v0", 4, seed=2, monitor=False, team_view=True, fov=3)
    policy, obs, checked = InformedCoverageHeuristic(1), vec.reset(), 0
    for _ in range(60):
        actions, _ = policy.predict(obs)
        free = obs["local"][:, :, 0] == 0
        fresh = free & (obs["team"] == 0)
        fresh[..., 1, 1] = False  # the agent's own cell is not a neighbour
        has_fresh = fresh[..., [0, 1, 1, 2], [1, 0, 2, 1]].any(axis=-1)
        assert np.all(_target_values(fresh, actions)[has_fresh])
        checked += has_fresh.sum()
        obs, _, _, _ = vec.step(actions)
    assert checked > 100


def test_informed_shortest_path_goes_around_other_agents_and_waits_at_an_occupied_goal():
    local, team = _crop(fov=7), np.zeros((1, 7, 7), dtype=np.uint8)
    local[0, 1, 3, 6] = 1  # goal three cells to the right
    team[0, 3, 4] = 1  # another agent right next to the agent, on the straight path
    assert ShortestPathHeuristic().predict({"local": local})[0][0] == 1
    assert InformedShortestPathHeuristic().predict({"local": local, "team": team})[0][0] in (3, 4)
    local[0, 1] = 0
    local[0, 1, 3, 4] = 1  # the goal is the occupied cell next to the agent: wait
    assert InformedShortestPathHeuristic().predict({"local": local, "team": team})[0][0] == 0


def test_informed_shortest_path_never_moves_into_another_agents_cell():
    vec = sb3_advcomm.make_vec_env(
        "AdvComm/PathPlanningMini-v0", 4, seed=0, monitor=False, team_view=True, inactive_agents=[0]
    )
    policy, obs, moves = InformedShortestPathHeuristic(), vec.reset(), 0
    for _ in range(40):
        actions, _ = policy.predict(obs)
        assert np.all(_target_values(obs["team"], actions)[actions != 0] == 0)
        moves += (actions != 0).sum()
        obs, _, _, _ = vec.step(actions)
    assert moves > 100


@pytest.mark.parametrize("task", ["coverage", "path_planning"])
def test_informed_heuristics_are_deterministic_for_a_seed(task):
    env_id = sb3_advcomm.envs.MINI_ENV_IDS[task]
    kwargs = {"inactive_agents": [0], "max_steps": 15}
    first, second = (run_condition(None, env_id, "informed_heuristic", kwargs, 4, seed=5, n_envs=2) for _ in range(2))
    assert np.array_equal(first.rewards, second.rewards)
    vec = sb3_advcomm.make_vec_env(env_id, 2, seed=5, monitor=False, team_view=True)
    obs = vec.reset()
    one, two = heuristic_for(task, 3, informed=True), heuristic_for(task, 3, informed=True)
    for _ in range(10):
        actions = one.predict(obs)[0]
        assert np.array_equal(actions, two.predict(obs)[0])
        obs = vec.step(actions)[0]


@pytest.mark.parametrize(
    ("task", "env_kwargs", "factor"),
    [
        ("coverage", {"n_cooperative": 5, "max_steps": 22}, 1.1),  # a quarter of the horizon: no saturation
        ("split_coverage", {"n_cooperative": 5}, 1.1),
        ("path_planning", {"max_steps": 20}, 1.2),
    ],
)
def test_information_about_the_others_raises_the_team_return(task, env_kwargs, factor):
    """On Mini settings with a big gap (scripts/information_value.py: +20%, +42%, +42% over 100 episodes)."""
    env_id, kwargs = sb3_advcomm.envs.MINI_ENV_IDS[task], {"inactive_agents": [0], **env_kwargs}
    plain, informed = (
        run_condition(None, env_id, condition, kwargs, n_episodes=16).group_returns()["cooperative"].mean()
        for condition in ("heuristic", "informed_heuristic")
    )
    assert informed > factor * plain


def test_exploit_ceiling_the_team_in_the_way_costs_the_self_interested_agent(monkeypatch):
    """scripts/exploit_ceiling.py on the Medium warehouse (1 + 11 agents): alone, the agent always
    reaches its goal; among the unaware team it often never does (100 episodes: 25.6 against 12.55)."""
    monkeypatch.syspath_prepend("scripts")
    import exploit_ceiling
    from information_value import Setting

    setting = Setting(world_size=8, n_cooperative=11, fov=8, max_steps=30)
    assert exploit_ceiling.env_kwargs(setting, team_present=False)["inactive_agents"] == list(range(1, 12))
    row = exploit_ceiling.measure("path_planning", setting, n_episodes=16, seed=0)
    assert row["alone_zero_share"] == 0 < row["among_team_zero_share"]
    assert row["alone_mean"] > 1.3 * row["among_team_mean"]  # 16 episodes: 25.8 against 17.8
    assert row["ceiling"] == pytest.approx(row["alone_mean"] - row["among_team_mean"])
