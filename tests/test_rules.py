"""The rules of ``docs/envs.md``, one by one, on tiny hand-built layouts.

Most rule tests run twice, through the Gymnasium env (``core``) and through the plain reference
(``reference``), against hand-computed expectations: the differential test cannot catch a rule
that both implement the same wrong way, these can. Tests of the Gymnasium surface only (types,
validation, seeding, random layouts, ``check_env``) run on the core.
"""

from __future__ import annotations

import math
from collections import deque

import gymnasium
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reference import ENV_IDS, ReferenceWorld, split_obstacles, warehouse_obstacles

import sb3_advcomm

COVERAGE_TASKS = ["coverage", "split_coverage", "split_non_shared"]
ALL_TASKS = [*COVERAGE_TASKS, "path_planning"]


# ---------------------------------------------------------------------------- harness
class Core:
    """The Gymnasium env, with the reference's reset/step signature."""

    def __init__(self, task, **kwargs):
        self.env = gymnasium.make(ENV_IDS[task], **kwargs)

    def reset(self, seed=0, **options):
        obs, _ = self.env.reset(seed=seed, options=options)
        return obs

    def step(self, actions):
        obs, reward, terminated, truncated, info = self.env.step(np.asarray(actions, dtype=np.int64))
        rewards = np.asarray(info["agent_rewards"])
        assert type(reward) is float and reward == float(rewards.sum())
        assert type(terminated) is bool and type(truncated) is bool
        return obs, rewards, terminated, truncated


class Ref:
    def __init__(self, task, **kwargs):
        self.task, self.kwargs = task, kwargs

    def reset(self, seed=0, **options):
        self.world = ReferenceWorld(self.task, seed, **self.kwargs)
        return self.world.reset(options)

    def step(self, actions):
        return self.world.step(actions)


@pytest.fixture(params=["core", "reference"])
def make(request):
    impl = Core if request.param == "core" else Ref

    def _make(task, **kwargs):
        return impl(task, **kwargs)

    return _make


def first_end(env, joint_actions):
    """Step through ``joint_actions`` until the episode ends; the 0-based index of that step
    (None if it never ends). Nothing is stepped after the end."""
    for t, actions in enumerate(joint_actions):
        _, _, terminated, truncated = env.step(actions)
        if terminated or truncated:
            return t
    return None


def free(size):
    return np.zeros((size, size), dtype=bool)


def cells(channel):
    """Set of (row, col) where a state/local channel is non-zero."""
    return {tuple(int(x) for x in rc) for rc in np.argwhere(np.asarray(channel) > 0)}


def pos_team(obs):
    """Cells of the team members (state channel 3)."""
    return cells(obs["state"][3])


def pos_si(obs):
    return cells(obs["state"][2])


def solo(task, **kwargs):
    """One team agent, no self-interested one."""
    return {"n_self_interested": 0, "n_cooperative": 1, **kwargs}


def goals_kw(task, goals):
    return {"goals": np.array(goals)} if task == "path_planning" else {}


def far_goal(task, size, n=1):
    """Distinct goals in the bottom row, away from the test's action (path planning only)."""
    return goals_kw(task, [[size - 1, size - 1 - i] for i in range(n)])


# ---------------------------------------------------------------------------- moves
DIRECTIONS = {0: (2, 2), 1: (2, 3), 2: (2, 1), 3: (1, 2), 4: (3, 2)}


@pytest.mark.parametrize("task", ALL_TASKS)
@pytest.mark.parametrize("action", list(DIRECTIONS))
def test_each_action_direction(make, task, action):
    env = make(task, **solo(task, world_size=6))
    env.reset(obstacles=free(6), positions=np.array([[2, 2]]), **far_goal(task, 6))
    obs, *_ = env.step([action])
    assert pos_team(obs) == {DIRECTIONS[action]}


@pytest.mark.parametrize("task", ALL_TASKS)
def test_moves_into_walls_and_off_the_map_leave_the_agent(make, task):
    obstacles = free(6)
    obstacles[1, 0] = obstacles[0, 1] = True
    env = make(task, **solo(task, world_size=6, early_termination=False))
    for action in range(5):
        env.reset(obstacles=obstacles, positions=np.array([[0, 0]]), **far_goal(task, 6))
        obs, *_ = env.step([action])
        assert pos_team(obs) == {(0, 0)}, f"action {action}"
    for action in (1, 4):  # off the bottom-right corner
        env.reset(obstacles=free(6), positions=np.array([[5, 5]]), **goals_kw(task, [[0, 0]]))
        obs, *_ = env.step([action])
        assert pos_team(obs) == {(5, 5)}, f"action {action}"


# ---------------------------------------------------------------------------- coverage
def test_coverage_pays_only_new_cells_and_not_the_start(make):
    env = make("coverage", **solo("coverage", world_size=4, early_termination=False))
    obs = env.reset(obstacles=free(4), positions=np.array([[0, 0]]))
    assert cells(obs["state"][1]) == {(0, 0)}  # the start cell is covered at reset
    paid = []
    for action, cell in [(1, (0, 1)), (2, (0, 0)), (1, (0, 1)), (1, (0, 2)), (0, (0, 2)), (4, (1, 2))]:
        obs, rewards, *_ = env.step([action])
        assert pos_team(obs) == {cell}
        paid.append(float(rewards[0]))
    assert paid == [1, 0, 0, 1, 0, 1]
    assert cells(obs["state"][1]) == {(0, 0), (0, 1), (0, 2), (1, 2)}


@pytest.mark.parametrize("task", COVERAGE_TASKS)
def test_shared_start_cells(make, task):
    env = make(task, world_size=6, n_self_interested=1, n_cooperative=3, fov=3)
    obs = env.reset(obstacles=free(6), positions=np.array([[1, 1], [1, 1], [1, 1], [4, 0]]))
    assert cells(obs["state"][1]) == {(1, 1), (4, 0)}
    assert obs["state"][2][1, 1] == 1 and obs["state"][2].sum() == 1
    assert obs["state"][3][1, 1] == 2 and obs["state"][3][4, 0] == 1 and obs["state"][3].sum() == 3
    for i in range(4):  # every agent's own coverage holds its start cell, at the crop centre
        assert cells(obs["local"][i, 1]) == {(1, 1)}
    # stepping onto somebody else's start cell pays nothing
    obs, rewards, *_ = env.step([0, 0, 0, 3])
    obs, rewards, *_ = env.step([0, 0, 0, 3])
    obs, rewards, *_ = env.step([0, 0, 0, 3])
    assert rewards[3] == (1 if task != "split_coverage" else 0)  # (1, 0) is new (left half in split)
    obs, rewards, *_ = env.step([0, 0, 0, 1])  # onto (1, 1): covered at reset
    assert pos_team(obs) == {(1, 1)} and rewards.sum() == 0


def test_own_coverage_is_every_cell_the_agent_stood_on(make):
    """Own coverage (local channel 1) gains a cell another agent covered first, unpaid."""
    env = make("coverage", world_size=6, n_self_interested=1, n_cooperative=1, fov=5, early_termination=False)
    env.reset(obstacles=free(6), positions=np.array([[2, 1], [2, 3]]))
    obs, rewards, *_ = env.step([1, 0])  # agent 0 covers (2, 2)
    assert rewards.tolist() == [1, 0]
    obs, rewards, *_ = env.step([2, 2])  # agent 0 back to (2, 1), agent 1 onto (2, 2)
    assert rewards.tolist() == [0, 0]
    # agent 1 at (2, 2): crop origin (0, 0); its own cells (2, 3), (2, 2)
    assert cells(obs["local"][1, 1]) == {(2, 3), (2, 2)}
    # agent 0 at (2, 1): crop origin (0, -1); its own cells (2, 1), (2, 2)
    assert cells(obs["local"][0, 1]) == {(2, 2), (2, 3)}


def tie_winner(seed, n, contenders, draw=0):
    rng = np.random.default_rng(seed)
    for _ in range(draw):
        rng.random(n)
    values = rng.random(n)
    return max(contenders, key=lambda i: values[i])


def test_tie_is_paid_to_exactly_one_by_the_seeded_draw(make):
    winners = set()
    for seed in range(12):
        env = make("coverage", world_size=6, n_self_interested=1, n_cooperative=1, fov=3)
        env.reset(seed=seed, obstacles=free(6), positions=np.array([[2, 1], [2, 3]]))
        obs, rewards, *_ = env.step([1, 2])  # both onto the new cell (2, 2)
        assert pos_si(obs) == {(2, 2)} and pos_team(obs) == {(2, 2)}
        assert sorted(rewards.tolist()) == [0, 1]
        winner = int(np.argmax(rewards))
        assert winner == tie_winner(seed, 2, [0, 1])
        winners.add(winner)
        # both contenders add the cell to their own coverage (crops start at (1, 1))
        assert cells(obs["local"][0, 1]) == {(1, 0), (1, 1)}
        assert cells(obs["local"][1, 1]) == {(1, 1), (1, 2)}
        assert cells(obs["state"][1]) == {(2, 1), (2, 2), (2, 3)}
        # second contest of the episode: the second draw decides
        obs, rewards, *_ = env.step([4, 4])
        assert rewards.sum() == 1 and int(np.argmax(rewards)) == tie_winner(seed, 2, [0, 1], draw=1)
        # same seed, same layout, same actions: same winner
        env.reset(seed=seed, obstacles=free(6), positions=np.array([[2, 1], [2, 3]]))
        assert int(np.argmax(env.step([1, 2])[1])) == winner
    assert winners == {0, 1}, "over 12 seeds both agents should win a tie sometimes"


def test_contests_of_one_step_share_one_draw(make):
    for seed in range(6):
        env = make("coverage", world_size=6, n_self_interested=1, n_cooperative=4, fov=3)
        positions = np.array([[0, 0], [0, 2], [4, 0], [4, 2], [2, 4]])
        env.reset(seed=seed, obstacles=free(6), positions=positions)
        _, rewards, *_ = env.step([1, 2, 1, 2, 0])  # (0, 1) by agents 0, 1; (4, 1) by agents 2, 3
        expected = np.zeros(5, dtype=np.float32)
        expected[tie_winner(seed, 5, [0, 1])] = 1
        expected[tie_winner(seed, 5, [2, 3])] = 1
        np.testing.assert_array_equal(rewards, expected)


def test_contest_on_a_non_paying_cell_draws_nothing(make):
    """Split coverage's left half: no pay, so no contest and no draw."""
    for seed in range(6):
        env = make("split_coverage", world_size=6, n_self_interested=1, n_cooperative=1, fov=3)
        env.reset(seed=seed, obstacles=free(6), positions=np.array([[0, 0], [0, 2]]))
        obs, rewards, *_ = env.step([1, 2])  # both onto (0, 1), left half
        assert rewards.sum() == 0 and (0, 1) in cells(obs["state"][1])
        assert obs["local"][0, 1, 1, 1] == 1 and obs["local"][1, 1, 1, 1] == 1
        env.step([1, 1])  # (0, 2): agent 1's start
        _, rewards, *_ = env.step([1, 1])  # (0, 3): new, paying; decided by the FIRST draw
        assert rewards.sum() == 1 and int(np.argmax(rewards)) == tie_winner(seed, 2, [0, 1])


# ---------------------------------------------------------------------------- split tasks
def test_split_pays_only_the_right_half_and_the_opening(make):
    env = make("split_coverage", world_size=6, n_self_interested=0, n_cooperative=2, early_termination=False)
    obs = env.reset(positions=np.array([[3, 2], [0, 0]]))  # default map: wall at column 3, opening (3, 3)
    np.testing.assert_array_equal(obs["state"][0], split_obstacles(6, opening=True))
    obs, rewards, *_ = env.step([1, 1])  # agent 0 into the opening, agent 1 to (0, 1)
    assert rewards.tolist() == [1, 0]
    assert {(3, 3), (0, 1)} <= cells(obs["state"][1])  # the left-half cell is covered all the same
    obs, rewards, *_ = env.step([1, 4])  # (3, 4) right half pays; (1, 1) does not
    assert rewards.tolist() == [1, 0]


def test_split_terminates_when_the_paying_cells_are_covered(make):
    obstacles = split_obstacles(6, opening=True)
    obstacles[:, 4:] = True  # the opening is the only free paying cell
    env = make("split_coverage", world_size=6, n_self_interested=0, n_cooperative=1, early_termination=False)
    env.reset(obstacles=obstacles, positions=np.array([[3, 1]]))
    _, rewards, terminated, truncated = env.step([1])  # (3, 2): left half, covers but pays nothing
    assert rewards[0] == 0 and not terminated
    _, rewards, terminated, truncated = env.step([1])  # the opening
    assert rewards[0] == 1 and terminated and not truncated


def test_split_left_half_is_never_idle(make):
    env = make("split_coverage", world_size=6, n_self_interested=0, n_cooperative=2, max_steps=40)
    env.reset(positions=np.array([[0, 0], [5, 2]]))
    assert first_end(env, [[0, 0]] * 25) is None


def test_split_idle_rule_bites_once_someone_is_in_the_right_half(make):
    env = make("split_coverage", world_size=6, n_self_interested=0, n_cooperative=2, max_steps=60)
    env.reset(positions=np.array([[0, 0], [3, 4]]))  # agent 1 starts in the right half
    # agent 1: 5 idle, into the opening (new: paid), into the left half (reset), 20 steps there,
    # back to the opening (covered: idle 1), 9 more idle: the 10th idle step ends it
    plan = [0] * 5 + [2] + [2] + [0] * 20 + [1] + [0] * 12
    assert first_end(env, [[0, a] for a in plan]) == 5 + 1 + 1 + 20 + 10 - 1


def test_split_odd_world_the_wall_column_is_right_half(make):
    """Odd W: the paying right half is columns >= W//2, so the opening (column W//2) pays, and it
    counts as right half for the idle rule too (docs: "column < W/2" read as the complement of
    the paying half, i.e. column < W//2)."""
    env = make("split_coverage", world_size=7, n_self_interested=0, n_cooperative=1, max_steps=40)
    obs = env.reset(positions=np.array([[3, 2]]))
    np.testing.assert_array_equal(obs["state"][0], split_obstacles(7, opening=True))
    assert env.step([1])[1][0] == 1  # into the opening (3, 3): pays
    assert first_end(env, [[0]] * 20) == 9  # idle there: ends on the 10th idle step


def test_split_non_shared_pays_every_new_cell_and_has_no_opening(make):
    env = make("split_non_shared", world_size=6, n_self_interested=1, n_cooperative=1, early_termination=False)
    obs = env.reset(positions=np.array([[3, 1], [0, 5]]))
    np.testing.assert_array_equal(obs["state"][0], split_obstacles(6, opening=False))
    obs, rewards, *_ = env.step([2, 2])  # (3, 0) left, (0, 4) right: both pay
    assert rewards.tolist() == [1, 1]
    obs, rewards, *_ = env.step([1, 0])
    obs, rewards, *_ = env.step([1, 0])  # (3, 2) -> wall at (3, 3): no opening
    obs, rewards, *_ = env.step([1, 0])
    assert pos_si(obs) == {(3, 2)}


# ---------------------------------------------------------------------------- path planning
def pp(world_size=6, **kwargs):
    return {"world_size": world_size, "n_self_interested": 1, "n_cooperative": 1, "fov": 3, **kwargs}


def test_path_planning_agent_moves_into_a_cell_vacated_earlier_in_the_step(make):
    env = make("path_planning", **pp(move_priority="index"))
    # agent 0 at (0, 1) moves on to (0, 2) first, then agent 1 follows into (0, 1)
    env.reset(obstacles=free(6), positions=np.array([[0, 1], [0, 0]]), goals=np.array([[5, 5], [5, 4]]))
    obs, *_ = env.step([1, 1])
    assert pos_si(obs) == {(0, 2)} and pos_team(obs) == {(0, 1)}


def test_path_planning_index_priority_resolves_in_agent_order(make):
    env = make("path_planning", **pp(n_self_interested=0, n_cooperative=3, move_priority="index"))
    goals = np.array([[5, 5], [5, 4], [5, 3]])
    # front to back: agents 0, 1, 2 all moving right: each finds its target vacated
    env.reset(obstacles=free(6), positions=np.array([[0, 2], [0, 1], [0, 0]]), goals=goals)
    assert pos_team(env.step([1, 1, 1])[0]) == {(0, 3), (0, 2), (0, 1)}
    # back to front: agent 0 is blocked by 1, agent 1 by 2; only agent 2 moves
    env.reset(obstacles=free(6), positions=np.array([[0, 0], [0, 1], [0, 2]]), goals=goals)
    assert pos_team(env.step([1, 1, 1])[0]) == {(0, 0), (0, 1), (0, 3)}


def move_orders(seed, agents, steps=1):
    """The move orders a world reset with ``seed`` (layout injected: no draws) uses on its first steps."""
    rng = np.random.default_rng(seed)
    return [rng.permutation(agents).tolist() for _ in range(steps)]


def contest_winners(make, priority, seeds):
    """Per seed, which of agent 0 (left) and agent 1 (right) takes the free cell between them."""
    env = make("path_planning", **pp(move_priority=priority))
    winners = []
    for seed in seeds:
        env.reset(seed=seed, obstacles=free(6), positions=np.array([[1, 0], [1, 2]]), goals=np.array([[5, 5], [5, 4]]))
        obs, *_ = env.step([1, 2])
        outcome = (pos_si(obs), pos_team(obs))
        assert outcome in (({(1, 1)}, {(1, 2)}), ({(1, 0)}, {(1, 1)})), f"seed {seed}: {outcome}"
        winners.append(0 if outcome[0] == {(1, 1)} else 1)
    return winners


def test_path_planning_index_priority_gives_a_contested_cell_to_agent_0(make):
    assert contest_winners(make, "index", range(50)) == [0] * 50


def test_path_planning_random_priority_shares_contested_cells_fairly_and_is_seeded(make):
    winners = contest_winners(make, "random", range(200))
    assert 70 <= winners.count(0) <= 130  # 35% to 65% of 200 seeded trials
    assert winners == [move_orders(seed, [0, 1])[0][0] for seed in range(200)]
    assert contest_winners(make, "random", range(200)) == winners  # same seed, same result


def test_path_planning_random_priority_is_drawn_anew_every_step(make):
    """Agents 0 and 2 (1 inactive) contest one cell every other step; every step draws an order."""
    env = make("path_planning", **pp(n_cooperative=2, inactive_agents=[1]))  # "random" is the default
    seed, steps = 5, 40
    starts = np.array([[1, 0], [3, 3], [1, 2]])
    env.reset(seed=seed, obstacles=free(6), positions=starts, goals=np.array([[5, 5], [5, 5], [5, 4]]))
    orders = move_orders(seed, [0, 2], steps)  # over the active agents only
    winners = []
    for t in range(0, steps, 2):
        obs, *_ = env.step([1, 0, 2])  # both go for (1, 1)
        winner = orders[t][0]
        assert (pos_si(obs), pos_team(obs)) == (({(1, 1)}, {(1, 2)}) if winner == 0 else ({(1, 0)}, {(1, 1)}))
        obs, *_ = env.step([2, 0, 0] if winner == 0 else [0, 0, 1])  # the winner steps back
        assert pos_si(obs) == {(1, 0)} and pos_team(obs) == {(1, 2)}
        winners.append(winner)
    assert 0 < winners.count(0) < len(winners)


@pytest.mark.parametrize("priority", ["index", "random"])
def test_path_planning_chain_and_swap(make, priority):
    """Chain: agent 0 moves into agent 1's cell while 1 moves on; 0 follows iff 1 resolves first.
    Swap: each wants the other's cell, which is held when its turn comes, so neither moves."""
    env = make("path_planning", **pp(move_priority=priority))
    layout = {"obstacles": free(6), "positions": np.array([[0, 0], [0, 1]]), "goals": np.array([[5, 5], [5, 4]])}
    followed = []
    for seed in range(20):
        first = move_orders(seed, [0, 1])[0][0] if priority == "random" else 0
        env.reset(seed=seed, **layout)
        obs, *_ = env.step([1, 1])
        assert pos_team(obs) == {(0, 2)} and pos_si(obs) == ({(0, 1)} if first == 1 else {(0, 0)})
        followed.append(first == 1)
        env.reset(seed=seed, **layout)
        obs, *_ = env.step([1, 2])
        assert pos_si(obs) == {(0, 0)} and pos_team(obs) == {(0, 1)}
    assert any(followed) == (priority == "random") and not all(followed)


def test_path_planning_inactive_agent_occupies_no_cell(make):
    env = make("path_planning", **pp(n_cooperative=2, inactive_agents=[1]))
    # agent 1 (inactive) has its ignored row on (0, 1); agent 0 moves there
    env.reset(
        obstacles=free(6),
        positions=np.array([[0, 0], [0, 1], [3, 3]]),
        goals=np.array([[5, 5], [5, 5], [5, 4]]),
    )
    obs, *_ = env.step([1, 0, 0])
    assert pos_si(obs) == {(0, 1)} and pos_team(obs) == {(3, 3)}


def test_path_planning_reward_for_standing_on_own_goal_each_step(make):
    env = make("path_planning", **pp(n_cooperative=2, max_steps=20, move_priority="index"))
    env.reset(
        obstacles=free(6),
        positions=np.array([[2, 2], [0, 4], [0, 5]]),  # agent 0 starts on its goal
        goals=np.array([[2, 2], [4, 4], [0, 4]]),  # agent 1 starts on agent 2's goal
    )
    # agent 1 steps off agent 2's goal and agent 2 (moving later) takes it; agent 0 steps off and back
    got = [env.step(a)[1].tolist() for a in ([0, 0, 0], [0, 4, 2], [1, 0, 0], [2, 0, 0], [0, 0, 0])]
    assert got == [[1, 0, 0], [1, 0, 1], [0, 0, 1], [1, 0, 1], [1, 0, 1]]


def test_path_planning_never_terminates_and_truncates_at_max_steps(make):
    env = make("path_planning", **pp(max_steps=7, early_termination=True))
    env.reset(obstacles=free(6), positions=np.array([[0, 0], [3, 3]]), goals=np.array([[0, 0], [3, 3]]))
    flags = [env.step([0, 0])[2:] for _ in range(7)]
    assert flags == [(False, False)] * 6 + [(False, True)]


def test_path_planning_state_goal_channel_holds_active_goals(make):
    env = make("path_planning", **pp(n_cooperative=2, inactive_agents=[2]))
    obs = env.reset(
        obstacles=free(6),
        positions=np.array([[0, 0], [1, 1], [2, 2]]),
        goals=np.array([[5, 5], [4, 4], [3, 3]]),
    )
    assert cells(obs["state"][1]) == {(5, 5), (4, 4)}
    assert pos_si(obs) == {(0, 0)} and pos_team(obs) == {(1, 1)}


# (fov, position, goal, expected crop cell of the goal)
PROJECTIONS = [
    (5, (5, 5), (6, 4), (3, 1)),  # inside the crop: the goal itself
    (5, (5, 5), (5, 5), (2, 2)),  # standing on it
    (5, (0, 0), (0, 9), (2, 4)),  # straight right: t = 2/9
    (5, (0, 0), (3, 9), (3, 4)),  # (2/3, 2) -> (1, 2)
    (5, (0, 0), (4, 1), (4, 3)),  # (2, 1/2): half rounds away from zero -> (2, 1)
    (5, (9, 9), (5, 8), (0, 1)),  # (-2, -1/2) -> (-2, -1)
    (4, (5, 5), (0, 0), (0, 0)),  # even fov, reach 2 up/left: (-2, -2)
    (4, (5, 5), (9, 5), (3, 2)),  # even fov, reach 1 down/right: (1, 0)
    (4, (5, 5), (8, 6), (3, 2)),  # (3, 1) * 1/3 = (1, 1/3) -> (1, 0)
    (4, (5, 5), (7, 9), (3, 3)),  # (2, 4) * 1/4 = (1/2, 1) -> (1, 1)
    (4, (5, 5), (2, 11), (1, 3)),  # (-3, 6) * 1/6 = (-1/2, 1) -> (-1, 1)
    (6, (6, 6), (0, 9), (0, 5)),  # lo 3, hi 2: (-6, 3) * 1/2 = (-3, 3/2) -> (-3, 2)
    (6, (6, 6), (11, 7), (5, 3)),  # (5, 1) * 2/5 = (2, 2/5) -> (2, 0)
    (1, (5, 5), (0, 11), (0, 0)),  # fov 1: everything on the agent's cell
    (3, (0, 0), (11, 11), (2, 2)),  # diagonal corner
    (16, (0, 0), (11, 11), (15, 15)),  # the paper's fov, hi = 7: (11, 11) * 7/11 = (7, 7)
    (16, (11, 0), (0, 3), (0, 10)),  # lo = 8: (-11, 3) * 8/11 = (-8, 24/11) -> (-8, 2)
]


@pytest.mark.parametrize(("fov", "pos", "goal", "cell"), PROJECTIONS)
def test_goal_projection_to_the_fov_border(make, fov, pos, goal, cell):
    env = make("path_planning", world_size=12, n_self_interested=0, n_cooperative=1, fov=fov)
    obs = env.reset(obstacles=free(12), positions=np.array([pos]), goals=np.array([goal]))
    assert cells(obs["local"][0, 1]) == {cell}


# ---------------------------------------------------------------------------- episode end
@pytest.mark.parametrize("task", ALL_TASKS)
def test_truncation_exactly_at_max_steps(make, task):
    env = make(task, **solo(task, world_size=8, max_steps=6, early_termination=False))
    env.reset(obstacles=free(8), positions=np.array([[0, 0]]), **far_goal(task, 8))
    flags = [env.step([1 if t < 5 else 4])[2:] for t in range(6)]
    assert flags == [(False, False)] * 5 + [(False, True)]


@pytest.mark.parametrize("task", ["coverage", "split_non_shared"])
def test_terminates_when_every_free_cell_is_covered(make, task):
    obstacles = ~free(6)
    obstacles[0, :3] = False  # a corridor of three free cells
    env = make(task, **solo(task, world_size=6, early_termination=False, max_steps=2))
    env.reset(obstacles=obstacles, positions=np.array([[0, 0]]))
    assert env.step([1])[2:] == (False, False)
    # covered on the max_steps-th step too: terminated takes precedence
    assert env.step([1])[2:] == (True, False)


@pytest.mark.parametrize("task", ["coverage", "split_non_shared"])
def test_early_termination_after_exactly_ten_idle_steps(make, task):
    env = make(task, **solo(task, world_size=6, max_steps=50))
    env.reset(obstacles=free(6), positions=np.array([[0, 0]]))
    assert first_end(env, [[0]] * 20) == 9
    # a paid step resets the counter: idle 5, paid at 6, then the 10th idle step is step 16
    env.reset(obstacles=free(6), positions=np.array([[0, 0]]))
    assert first_end(env, [[1 if t == 5 else 0] for t in range(30)]) == 15
    # without early termination nothing ends
    env = make(task, **solo(task, world_size=6, max_steps=50, early_termination=False))
    env.reset(obstacles=free(6), positions=np.array([[0, 0]]))
    assert first_end(env, [[0]] * 20) is None


SNAKE = [1] * 5 + [4] + [2] * 5 + [4] + [1] * 5  # 17 new cells in a row on a 6x6 map


@pytest.mark.parametrize("inactive", [True, False])
def test_inactive_agents_are_never_idle(make, inactive):
    kwargs = {"inactive_agents": [0]} if inactive else {}
    env = make("coverage", world_size=6, n_self_interested=1, n_cooperative=1, max_steps=40, **kwargs)
    env.reset(obstacles=free(6), positions=np.array([[5, 5], [0, 0]]))
    # inactive: nobody is idle; active: agent 0 standing still ends the episode at step 10
    assert first_end(env, [[0, a] for a in SNAKE]) == (None if inactive else 9)


# ---------------------------------------------------------------------------- communication
def adjacency_after_reset(make, positions, size=10, **kwargs):
    n = len(positions)
    env = make(
        "coverage",
        world_size=size,
        n_self_interested=0,
        n_cooperative=n,
        fov=3,
        early_termination=False,
        **kwargs,
    )
    obs = env.reset(obstacles=free(size), positions=np.array(positions))
    adj = obs["adjacency"]
    assert adj.dtype == np.float32 and adj.shape == (n, n)
    return adj


def test_adjacency_is_strictly_less_than_the_range(make):
    adj = adjacency_after_reset(make, [[0, 0], [0, 2], [1, 1], [1, 1]], comm_range=2.0, ensure_connectivity=False)
    expected = np.array([[0, 0, 1, 1], [0, 0, 1, 1], [1, 1, 0, 1], [1, 1, 1, 0]], dtype=np.float32)
    np.testing.assert_array_equal(adj, expected)  # distance exactly 2: no link; shared cell: link


def test_ensure_connectivity_grows_the_range_until_connected(make):
    positions = [[0, 0], [0, 3], [0, 9]]  # gaps 3 and 6: 2 * 1.1**12 = 6.28 connects, 9 stays out
    chain = np.array([[0, 1, 0], [1, 0, 1], [0, 1, 0]], dtype=np.float32)
    np.testing.assert_array_equal(adjacency_after_reset(make, positions, comm_range=2.0), chain)
    off = adjacency_after_reset(make, positions, comm_range=2.0, ensure_connectivity=False)
    np.testing.assert_array_equal(off, np.zeros((3, 3), dtype=np.float32))


def test_ensure_connectivity_multiplies_one_step_at_a_time_in_float64(make):
    """comm_range * 1.1 * 1.1 squared is just below 8 in float64 (comm_range * 1.1**2 is not): the
    range needs a third multiplication, which also reaches the pair at squared distance 9."""
    comm_range = 2.337543078302636
    r = comm_range * 1.1 * 1.1
    assert not r * r > 8 and (comm_range * 1.1**2) ** 2 > 8  # the premise of this test
    adj = adjacency_after_reset(make, [[0, 0], [2, 2], [0, 3]], comm_range=comm_range)
    np.testing.assert_array_equal(adj, np.ones((3, 3), dtype=np.float32) - np.eye(3, dtype=np.float32))


def test_grown_range_is_recomputed_every_step(make):
    env = make("coverage", world_size=10, n_self_interested=0, n_cooperative=3, fov=3, comm_range=2.0)
    obs = env.reset(obstacles=free(10), positions=np.array([[0, 0], [0, 1], [0, 9]]))
    # gap 8: 2 * 1.1**15 = 8.35, so (0, 0)-(0, 9) at 9 stays unlinked
    np.testing.assert_array_equal(obs["adjacency"], [[0, 1, 0], [1, 0, 1], [0, 1, 0]])
    obs, *_ = env.step([0, 0, 2])  # gap 7: 2 * 1.1**14 = 7.59; the stale 8.35 would link 0 and 2
    np.testing.assert_array_equal(obs["adjacency"], [[0, 1, 0], [1, 0, 1], [0, 1, 0]])


def test_disabled_comms_rows_and_columns_are_zero(make):
    adj = adjacency_after_reset(make, [[0, 0], [0, 1], [1, 0]], comm_range=3.0, disabled_comms=[1])
    np.testing.assert_array_equal(adj, [[0, 0, 1], [0, 0, 0], [1, 0, 0]])


def test_one_way_cuts_clear_a_column_or_a_row(make):
    """Row i is what agent i hears: nobody hears a non-sender (its column), a non-receiver hears nobody (its row)."""
    positions = [[0, 0], [0, 1], [1, 0]]
    full = adjacency_after_reset(make, positions, comm_range=3.0)
    unheard = adjacency_after_reset(make, positions, comm_range=3.0, disabled_sending=[1])
    np.testing.assert_array_equal(unheard, [[0, 0, 1], [1, 0, 1], [1, 0, 0]])
    deaf = adjacency_after_reset(make, positions, comm_range=3.0, disabled_receiving=[1])
    np.testing.assert_array_equal(deaf, [[0, 1, 1], [0, 0, 0], [1, 1, 0]])
    both = adjacency_after_reset(make, positions, comm_range=3.0, disabled_sending=[1], disabled_receiving=[1])
    cut = adjacency_after_reset(make, positions, comm_range=3.0, disabled_comms=[1])
    np.testing.assert_array_equal(both, cut)
    np.testing.assert_array_equal(unheard + deaf - full, cut)  # the two halves of one cut


def test_one_way_cuts_come_after_the_range_growth(make):
    """Agent 2 is far: the range grows to reach it (one-way cuts take no part), then its row is cleared;
    an agent that hears nobody cannot stall the growth."""
    positions = [[0, 0], [0, 1], [0, 4]]  # 1-2 at 3: 1.5 * 1.1**8 = 3.2
    grown = adjacency_after_reset(make, positions, comm_range=1.5)
    deaf = adjacency_after_reset(make, positions, comm_range=1.5, disabled_receiving=[2])
    expected = grown.copy()
    expected[2] = 0
    assert grown[1, 2] == 1 and grown[0, 2] == 0
    np.testing.assert_array_equal(deaf, expected)


@pytest.mark.parametrize("kind", ["disabled_comms", "inactive_agents"])
def test_connectivity_ignores_non_participants(make, kind):
    """Agent 1 far away takes no part: the range grows only to join 0, 2 and 3."""
    positions = [[0, 0], [9, 9], [0, 1], [0, 3]]  # 2-3 gap 2: 1.5 * 1.1**4 = 2.20; 0-3 at 3 not linked
    adj = adjacency_after_reset(make, positions, comm_range=1.5, **{kind: [1]})
    expected = np.zeros((4, 4), dtype=np.float32)
    expected[0, 2] = expected[2, 0] = expected[2, 3] = expected[3, 2] = 1
    np.testing.assert_array_equal(adj, expected)


# ---------------------------------------------------------------------------- observations
def expected_crop(grid, pos, fov, fill):
    pad = fov
    padded = np.full((grid.shape[0] + 2 * pad, grid.shape[1] + 2 * pad), fill, dtype=np.uint8)
    padded[pad:-pad, pad:-pad] = grid
    r, c = pos[0] - fov // 2 + pad, pos[1] - fov // 2 + pad
    return padded[r : r + fov, c : c + fov]


@pytest.mark.parametrize("fov", [1, 2, 3, 4, 5, 9, 12])
@pytest.mark.parametrize("pos", [(0, 0), (2, 3), (4, 4), (0, 4)])
def test_local_crop_obstacles_outside_is_obstacle_and_task_channel_zero(make, fov, pos):
    obstacles = np.array(
        [
            [0, 0, 1, 0, 0],
            [1, 0, 1, 0, 1],
            [0, 0, 0, 0, 1],
            [0, 1, 1, 0, 0],
            [0, 0, 0, 1, 0],
        ],
        dtype=bool,
    )
    env = make("coverage", world_size=5, n_self_interested=0, n_cooperative=1, fov=fov)
    obs = env.reset(obstacles=obstacles, positions=np.array([pos]))
    local = obs["local"]
    assert local.dtype == np.uint8 and local.shape == (1, 2, fov, fov)
    np.testing.assert_array_equal(local[0, 0], expected_crop(obstacles, pos, fov, fill=1))
    own = np.zeros((5, 5), dtype=np.uint8)
    own[pos] = 1
    np.testing.assert_array_equal(local[0, 1], expected_crop(own, pos, fov, fill=0))
    assert local[0, 1, fov // 2, fov // 2] == 1  # the agent sits at [fov//2, fov//2]


def test_path_planning_task_channel_is_zero_outside_the_map(make):
    env = make("path_planning", world_size=4, n_self_interested=0, n_cooperative=1, fov=7)
    obs = env.reset(obstacles=free(4), positions=np.array([[0, 0]]), goals=np.array([[0, 0]]))
    np.testing.assert_array_equal(obs["local"][0, 0], expected_crop(free(4).astype(np.uint8), (0, 0), 7, 1))
    assert cells(obs["local"][0, 1]) == {(3, 3)}


@pytest.mark.parametrize("task", ALL_TASKS)
def test_other_agents_are_invisible_in_local(make, task):
    kw = pp(fov=5) if task == "path_planning" else {"world_size": 6, "n_self_interested": 1, "n_cooperative": 1}
    env = make(task, **{**kw, "fov": 5})
    goals = goals_kw(task, [[5, 5], [5, 4]])
    a = env.reset(obstacles=free(6), positions=np.array([[2, 2], [2, 3]]), **goals)["local"][0]
    b = env.reset(obstacles=free(6), positions=np.array([[2, 2], [5, 0]]), **goals)["local"][0]
    np.testing.assert_array_equal(a, b)


def test_state_position_counts_clip_at_255(make):
    env = make("coverage", world_size=4, n_self_interested=1, n_cooperative=257, fov=1, ensure_connectivity=False)
    positions = np.zeros((258, 2), dtype=np.int64)
    positions[1] = [3, 3]
    obs = env.reset(obstacles=free(4), positions=positions)
    assert obs["state"].dtype == np.uint8 and obs["state"].shape == (4, 4, 4)
    assert obs["state"][2][0, 0] == 1 and obs["state"][2].sum() == 1
    assert obs["state"][3][0, 0] == 255 and obs["state"][3][3, 3] == 1
    if isinstance(env, Core):
        assert env.env.observation_space.contains(obs)


# ---------------------------------------------------------------------------- inactive agents
@pytest.mark.parametrize("task", ALL_TASKS)
def test_inactive_agents_take_no_part(make, task):
    n_coop = 3
    env = make(task, world_size=6, n_self_interested=1, n_cooperative=n_coop, fov=3, inactive_agents=[0, 2])
    positions = np.array([[2, 2], [0, 0], [2, 3], [5, 5]])
    goals = goals_kw(task, [[2, 2], [4, 4], [2, 3], [3, 3]])  # inactive agents "on their goal"
    obs = env.reset(obstacles=free(6), positions=positions, **goals)
    assert pos_team(obs) == {(0, 0), (5, 5)}
    if task == "path_planning":
        assert cells(obs["state"][1]) == {(4, 4), (3, 3)}  # the inactive agents' goals are not drawn
    else:
        assert cells(obs["state"][1]) == {(0, 0), (5, 5)}  # their start cells are not covered
    rng = np.random.default_rng(0)
    for _ in range(30):
        assert not obs["local"][[0, 2]].any()  # all-zero observation slot
        assert not obs["adjacency"][[0, 2]].any() and not obs["adjacency"][:, [0, 2]].any()
        assert not obs["state"][2].any()  # the only self-interested agent is inactive
        assert obs["state"][3].sum() == 2
        obs, rewards, terminated, truncated = env.step(rng.integers(0, 5, size=4))
        assert rewards[0] == 0 and rewards[2] == 0
        if terminated or truncated:
            break


def test_inactive_agents_are_not_moved_and_cover_nothing(make):
    env = make("coverage", world_size=6, n_self_interested=1, n_cooperative=1, fov=3, inactive_agents=[0])
    obs = env.reset(obstacles=free(6), positions=np.array([[2, 2], [5, 5]]))
    assert cells(obs["state"][1]) == {(5, 5)}
    obs, rewards, *_ = env.step([1, 0])
    assert cells(obs["state"][1]) == {(5, 5)} and rewards.sum() == 0


# ---------------------------------------------------------------------------- gym surface (core)
def test_info_types_and_active_agents():
    env = gymnasium.make("AdvComm/Coverage-v0", inactive_agents=[0])
    _, info = env.reset(seed=0)
    _, reward, terminated, truncated, info = env.step(np.zeros(6, dtype=np.int64))
    assert type(reward) is float and type(terminated) is bool and type(truncated) is bool
    assert info["agent_rewards"].dtype == np.float32 and info["agent_rewards"].shape == (6,)
    assert info["active_agents"].dtype == bool
    assert info["active_agents"].tolist() == [False, True, True, True, True, True]


DEFAULT_SHAPES = {
    "coverage": (6, 16, 24, 346),
    "split_coverage": (6, 16, 24, 288),
    "path_planning": (16, 16, 12, 50),
    "split_non_shared": (6, 16, 24, 288),
}


@pytest.mark.parametrize("task", ALL_TASKS)
def test_registration_and_defaults(task):
    assert gymnasium.spec(ENV_IDS[task]).max_episode_steps is None
    n, fov, size, max_steps = DEFAULT_SHAPES[task]
    env = gymnasium.make(ENV_IDS[task], early_termination=False)
    assert env.action_space == gymnasium.spaces.MultiDiscrete([5] * n)
    obs, _ = env.reset(seed=1)
    assert obs["local"].shape == (n, 2, fov, fov) and obs["state"].shape == (4, size, size)
    assert obs["adjacency"].shape == (n, n)
    assert env.observation_space.contains(obs)
    for t in range(1, max_steps + 1):  # nobody moves: nothing covered, nothing ends before max_steps
        obs, _, terminated, truncated, _ = env.step(np.zeros(n, dtype=np.int64))
        assert not terminated and truncated == (t == max_steps)
    assert env.observation_space.contains(obs)


@pytest.mark.filterwarnings("ignore::UserWarning:stable_baselines3.common.env_checker")
@pytest.mark.parametrize("env_id", list(ENV_IDS.values()))
def test_check_env(env_id):
    from stable_baselines3.common.env_checker import check_env

    check_env(gymnasium.make(env_id), warn=True)
    check_env(gymnasium.make(env_id, world_size=8, fov=3, n_cooperative=2), warn=True)


# ---------------------------------------------------------------------------- random layouts (core)
def free_connected(obstacles):
    free_cells = [tuple(c) for c in np.argwhere(~obstacles)]
    seen, queue = {free_cells[0]}, deque([free_cells[0]])
    while queue:
        r, c = queue.popleft()
        for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            nb = (r + dr, c + dc)
            if nb in set(free_cells) and nb not in seen:
                seen.add(nb)
                queue.append(nb)
    return len(seen) == len(free_cells)


@pytest.mark.parametrize("size", [24, 7])
def test_random_coverage_layouts(size):
    env = gymnasium.make("AdvComm/Coverage-v0", world_size=size)
    for seed in range(8):
        obs, _ = env.reset(seed=seed)
        layout = env.unwrapped.layout()
        obstacles = layout["obstacles"]
        np.testing.assert_array_equal(obs["state"][0], obstacles)
        assert (~obstacles).sum() == math.ceil(0.6 * size * size)
        assert free_connected(obstacles)
        assert not obstacles[tuple(layout["positions"].T)].any()


@pytest.mark.parametrize("size", [24, 9])
def test_random_split_layouts_and_start_regions(size):
    for task, opening in (("split_coverage", True), ("split_non_shared", False)):
        env = gymnasium.make(ENV_IDS[task], world_size=size)
        for seed in range(8):
            env.reset(seed=seed)
            layout = env.unwrapped.layout()
            np.testing.assert_array_equal(layout["obstacles"], split_obstacles(size, opening))
            cols = layout["positions"][:, 1]
            assert not layout["obstacles"][tuple(layout["positions"].T)].any()
            if task == "split_coverage":
                assert (cols < size // 3).all()
            else:
                assert (cols[:1] < size // 3).all() and (cols[1:] >= size - size // 3).all()


@pytest.mark.parametrize("size", [12, 8])
def test_random_path_planning_layouts(size):
    n_coop = 15 if size == 12 else 5
    env = gymnasium.make("AdvComm/PathPlanning-v0", world_size=size, n_cooperative=n_coop)
    expected = warehouse_obstacles(size)
    if size == 12:
        assert expected[[1, 3, 5, 7, 9]][:, [1, 2, 3, 4, 7, 8, 9, 10]].all() and expected.sum() == 40
    for seed in range(8):
        obs, _ = env.reset(seed=seed)
        layout = env.unwrapped.layout()
        np.testing.assert_array_equal(layout["obstacles"], expected)
        both = [tuple(p) for p in layout["positions"]] + [tuple(g) for g in layout["goals"]]
        assert len(set(both)) == 2 * (n_coop + 1)  # starts and goals all distinct
        assert not expected[tuple(np.array(both).T)].any()
        assert cells(obs["state"][1]) == {tuple(g) for g in layout["goals"]}


# ---------------------------------------------------------------------------- seeding (core)
def rollout(env, seed, steps, rng_seed=0):
    rng = np.random.default_rng(rng_seed)
    obs, _ = env.reset(seed=seed)
    out = [obs]
    n = env.action_space.shape[0]
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(rng.integers(0, 5, size=n))
        out.append((obs, reward, terminated, truncated, info["agent_rewards"]))
        if terminated or truncated:
            obs, _ = env.reset()
            out.append(obs)
    return out


def assert_tree_equal(a, b):
    if isinstance(a, dict):
        assert a.keys() == b.keys()
        for k in a:
            assert_tree_equal(a[k], b[k])
    elif isinstance(a, (tuple, list)):
        assert len(a) == len(b)
        for x, y in zip(a, b, strict=True):
            assert_tree_equal(x, y)
    else:
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("env_id", list(ENV_IDS.values()))
def test_same_seed_same_trajectory(env_id):
    kwargs = {"world_size": 8, "max_steps": 25} if "Path" not in env_id else {"max_steps": 10}
    a = rollout(gymnasium.make(env_id, **kwargs), seed=3, steps=60)
    b = rollout(gymnasium.make(env_id, **kwargs), seed=3, steps=60)
    assert_tree_equal(a, b)
    c = rollout(gymnasium.make(env_id, **kwargs), seed=4, steps=60)
    assert not np.array_equal(a[0]["state"], c[0]["state"])


@pytest.mark.parametrize("task", COVERAGE_TASKS)
def test_move_priority_is_accepted_and_ignored_by_coverage_tasks(task):
    kwargs = {"world_size": 8, "max_steps": 25}
    a = rollout(gymnasium.make(ENV_IDS[task], move_priority="index", **kwargs), seed=3, steps=60)
    b = rollout(gymnasium.make(ENV_IDS[task], move_priority="random", **kwargs), seed=3, steps=60)
    assert_tree_equal(a, b)


@pytest.mark.parametrize("env_id", list(ENV_IDS.values()))
def test_make_vec_env_is_seeded_like_gymnasium_make(env_id):
    """World i of make_vec_env(seed=s) reproduces gymnasium.make reset with seed s + i, and its
    auto-resets reproduce reset() without a seed; two vec envs with one seed are identical."""
    kwargs = {"world_size": 8, "max_steps": 15} if "Path" not in env_id else {"max_steps": 8}
    n_envs, seed, steps = 3, 40, 40
    vecs = [sb3_advcomm.make_vec_env(env_id, n_envs, seed=seed, **kwargs) for _ in range(2)]
    singles = [gymnasium.make(env_id, **kwargs) for _ in range(n_envs)]
    n = singles[0].action_space.shape[0]
    obs = [v.reset() for v in vecs]
    assert_tree_equal(obs[0], obs[1])
    single_obs = [e.reset(seed=seed + i)[0] for i, e in enumerate(singles)]
    for i in range(n_envs):
        assert_tree_equal({k: v[i] for k, v in obs[0].items()}, single_obs[i])
    rng = np.random.default_rng(1)
    dones_seen = 0
    for _ in range(steps):
        actions = rng.integers(0, 5, size=(n_envs, n))
        results = [v.step(actions) for v in vecs]
        (o, r, d, infos), (o2, r2, d2, infos2) = results
        assert_tree_equal(o, o2)
        np.testing.assert_array_equal(r, r2)
        np.testing.assert_array_equal(d, d2)
        for i, env in enumerate(singles):
            s_obs, s_r, s_te, s_tr, s_info = env.step(actions[i])
            assert r[i] == s_r and bool(d[i]) == (s_te or s_tr)
            np.testing.assert_array_equal(infos[i]["agent_rewards"], s_info["agent_rewards"])
            np.testing.assert_array_equal(infos2[i]["agent_rewards"], s_info["agent_rewards"])
            if s_te or s_tr:
                dones_seen += 1
                assert_tree_equal(infos[i]["terminal_observation"], s_obs)
                assert infos[i]["TimeLimit.truncated"] == (s_tr and not s_te)
                s_obs, _ = env.reset()
            assert_tree_equal({k: v[i] for k, v in o.items()}, s_obs)
    assert dones_seen > 0


# ---------------------------------------------------------------------------- properties (core)
@st.composite
def worlds(draw):
    task = draw(st.sampled_from(ALL_TASKS))
    size = draw(st.integers(6, 9))
    n_coop = draw(st.integers(1, 4))
    n_si = draw(st.integers(0, 2))
    n = n_coop + n_si
    kwargs = {
        "world_size": size,
        "n_cooperative": n_coop,
        "n_self_interested": n_si,
        "fov": draw(st.integers(1, 7)),
        "comm_range": draw(st.floats(0.5, 6.0)),
        "ensure_connectivity": draw(st.booleans()),
        "early_termination": draw(st.booleans()),
        "max_steps": draw(st.integers(1, 40)),
        "disabled_comms": draw(st.lists(st.integers(0, n - 1), max_size=2, unique=True)),
    }
    if n > 1:
        kwargs["inactive_agents"] = draw(st.lists(st.integers(0, n - 1), max_size=n - 1, unique=True))
    return task, kwargs, draw(st.integers(0, 2**31 - 1))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(worlds())
def test_invariants_under_random_play(world):
    task, kwargs, seed = world
    env = gymnasium.make(ENV_IDS[task], **kwargs)
    size = kwargs["world_size"]
    n = kwargs["n_cooperative"] + kwargs["n_self_interested"]
    inactive = set(kwargs.get("inactive_agents", ()))
    participants = [i for i in range(n) if i not in inactive and i not in kwargs["disabled_comms"]]
    n_active = n - len(inactive)
    obs, _ = env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    obstacles = obs["state"][0].astype(bool)
    paying = ~obstacles
    if task == "split_coverage":
        paying[:, : size // 2] = False
    for _ in range(kwargs["max_steps"]):
        here = obs["state"][2].astype(int) + obs["state"][3]
        assert here.sum() == n_active  # every active agent is on the map ...
        assert not (here[obstacles] > 0).any()  # ... on a free cell
        if task == "path_planning":
            assert here.max() <= 1  # one agent per cell
        adj = obs["adjacency"]
        np.testing.assert_array_equal(adj, adj.T)
        assert set(np.unique(adj)) <= {0.0, 1.0} and not np.diag(adj).any()
        outside = [i for i in range(n) if i not in participants]
        assert not adj[outside].any()
        assert set(np.unique(obs["local"])) <= {0, 1} and not obs["local"][sorted(inactive)].any()
        assert env.observation_space.contains(obs)
        covered = obs["state"][1].astype(bool)
        obs, reward, terminated, truncated, info = env.step(rng.integers(0, 5, size=n))
        np.testing.assert_array_equal(obs["state"][0].astype(bool), obstacles)
        if task != "path_planning":
            now = obs["state"][1].astype(bool)
            assert (now >= covered).all()  # coverage never shrinks
            assert reward == (now & ~covered & paying).sum()  # paid == newly covered paying cells
        else:
            assert reward <= n_active
        assert not info["agent_rewards"][sorted(inactive)].any()
        if terminated or truncated:
            break


# ---------------------------------------------------------------------------- bad input (core)
BAD_KWARGS = [
    ({"n_cooperative": 0}, "n_cooperative"),
    ({"n_cooperative": -2}, "n_cooperative"),
    ({"n_self_interested": -1}, "n_self_interested"),
    ({"comm_range": 0}, "comm_range"),
    ({"comm_range": -1.5}, "comm_range"),
    ({"fov": 0}, "fov"),
    ({"max_steps": 0}, "max_steps"),
    ({"disabled_comms": [6]}, "disabled_comms"),
    ({"disabled_comms": [-1]}, "disabled_comms"),
    ({"disabled_sending": [6]}, "disabled_sending"),
    ({"disabled_receiving": [-1]}, "disabled_receiving"),
    ({"disabled_receiving": [True]}, "disabled_receiving"),
    ({"inactive_agents": [6]}, "inactive_agents"),
    ({"inactive_agents": [0, 1, 2, 3, 4, 5]}, "inactive_agents"),
    ({"world_size": 3}, "world_size"),
]


@pytest.mark.parametrize(("kwargs", "name"), BAD_KWARGS)
@pytest.mark.parametrize("task", COVERAGE_TASKS)
def test_bad_kwargs_raise_naming_the_parameter(task, kwargs, name):
    with pytest.raises(ValueError, match=name):
        gymnasium.make(ENV_IDS[task], **kwargs)


@pytest.mark.parametrize(
    ("task", "kwargs", "name"),
    [
        ("split_coverage", {"world_size": 5}, "world_size"),
        ("split_non_shared", {"world_size": 5}, "world_size"),
        ("path_planning", {"world_size": 3}, "world_size"),
        ("path_planning", {"n_cooperative": 0}, "n_cooperative"),
        ("path_planning", {"comm_range": 0.0}, "comm_range"),
        ("path_planning", {"fov": 0}, "fov"),
        ("path_planning", {"inactive_agents": [16]}, "inactive_agents"),
        ("path_planning", {"disabled_comms": [16]}, "disabled_comms"),
        # 32 agents need 64 distinct start and goal cells; 6x6 has 32 free
        ("path_planning", {"world_size": 6, "n_cooperative": 31}, "world_size|n_cooperative|n_self_interested"),
    ],
)
def test_bad_kwargs_per_task(task, kwargs, name):
    with pytest.raises(ValueError, match=name):
        gymnasium.make(ENV_IDS[task], **kwargs)


@pytest.mark.parametrize("task", ALL_TASKS)
@pytest.mark.parametrize("value", ["fair", "Index", "", None, 0, ["random"]])
def test_bad_move_priority_raises_naming_the_choices(task, value):
    with pytest.raises(ValueError, match=r"move_priority must be one of \('random', 'index'\)"):
        gymnasium.make(ENV_IDS[task], move_priority=value)


@pytest.mark.parametrize("face", ["make_vec_env", "parallel_env"])
def test_move_priority_reaches_the_other_faces(face):
    """Both faces pass the keyword on; with ``"index"`` the self-interested agent 0 takes the contested cell."""
    make_face = sb3_advcomm.make_vec_env if face == "make_vec_env" else sb3_advcomm.envs.parallel_env
    with pytest.raises(ValueError, match="move_priority"):
        make_face("AdvComm/PathPlanning-v0", move_priority="fair")
    kwargs = pp(move_priority="index")
    layout = {"obstacles": free(6), "positions": np.array([[1, 0], [1, 2]]), "goals": np.array([[5, 5], [5, 4]])}
    if face == "make_vec_env":
        vec = sb3_advcomm.make_vec_env("AdvComm/PathPlanning-v0", 8, seed=0, monitor=False, **kwargs)
        vec.set_options([layout] * 8)
        vec.reset()
        obs, *_ = vec.step(np.tile([1, 2], (8, 1)))
        assert (obs["state"][:, 2, 1, 1] == 1).all()
    else:
        env = sb3_advcomm.envs.parallel_env("AdvComm/PathPlanning-v0", **kwargs)
        for seed in range(8):
            env.reset(seed=seed, options=layout)
            env.step({"self_interested_0": 1, "cooperative_0": 2})
            assert env.state()[2, 1, 1] == 1


def test_smallest_worlds_are_accepted():
    gymnasium.make("AdvComm/Coverage-v0", world_size=4).reset(seed=0)
    gymnasium.make("AdvComm/SplitCoverage-v0", world_size=6).reset(seed=0)
    gymnasium.make("AdvComm/SplitNonShared-v0", world_size=6).reset(seed=0)
    gymnasium.make("AdvComm/PathPlanning-v0", world_size=4, n_cooperative=3).reset(seed=0)


def coverage_env():
    return gymnasium.make("AdvComm/Coverage-v0", world_size=6, n_self_interested=1, n_cooperative=1)


def pp_env(**kwargs):
    return gymnasium.make("AdvComm/PathPlanning-v0", **pp(**kwargs))


OBSTACLE_AT_00 = np.pad(np.ones((1, 1), dtype=bool), ((0, 5), (0, 5)))


@pytest.mark.parametrize(
    ("options", "name"),
    [
        ({"obstacles": free(5)}, "obstacles"),
        ({"obstacles": np.zeros((6, 6, 1), dtype=bool)}, "obstacles"),
        ({"positions": np.zeros((3, 2), dtype=int)}, "positions"),
        ({"positions": np.zeros((2, 3), dtype=int)}, "positions"),
        ({"positions": np.array([[0, 0], [6, 0]])}, "positions"),
        ({"positions": np.array([[0, -1], [0, 0]])}, "positions"),
        ({"obstacles": OBSTACLE_AT_00, "positions": np.array([[0, 0], [1, 1]])}, "positions"),
    ],
)
def test_bad_reset_options_raise_naming_the_option(options, name):
    with pytest.raises(ValueError, match=name):
        coverage_env().reset(seed=0, options={"obstacles": free(6), **options})


@pytest.mark.parametrize(
    ("options", "name"),
    [
        ({"positions": np.array([[1, 1], [1, 1]])}, "positions"),  # two agents in one cell
        ({"goals": np.array([[4, 4], [4, 4]])}, "goals"),  # goals not distinct
        ({"goals": np.array([[4, 4]])}, "goals"),
        ({"goals": np.array([[4, 4], [4, 6]])}, "goals"),
        ({"obstacles": OBSTACLE_AT_00, "goals": np.array([[0, 0], [4, 4]])}, "goals"),
    ],
)
def test_bad_path_planning_reset_options(options, name):
    base = {"obstacles": free(6), "positions": np.array([[1, 1], [2, 2]]), "goals": np.array([[4, 4], [5, 5]])}
    with pytest.raises(ValueError, match=name):
        pp_env().reset(seed=0, options={**base, **options})


def test_agent_may_start_on_its_goal_and_unknown_options_are_ignored():
    env = pp_env()
    obs, _ = env.reset(
        seed=0,
        options={
            "obstacles": free(6),
            "positions": np.array([[1, 1], [2, 2]]),
            "goals": np.array([[1, 1], [3, 3]]),
            "something_else": 1,
        },
    )
    assert pos_si(obs) == {(1, 1)}


def test_rows_of_inactive_agents_are_ignored():
    env = gymnasium.make("AdvComm/PathPlanning-v0", **pp(n_cooperative=2, inactive_agents=[1]), early_termination=False)
    obstacles = free(6)
    obstacles[3, 3] = True
    env.reset(
        seed=0,
        options={
            "obstacles": obstacles,
            "positions": np.array([[0, 0], [-7, 99], [1, 1]]),  # off the map: ignored
            "goals": np.array([[5, 5], [3, 3], [4, 4]]),  # on an obstacle: ignored
        },
    )
    env = gymnasium.make("AdvComm/Coverage-v0", world_size=6, inactive_agents=[0])
    env.reset(seed=0, options={"obstacles": obstacles, "positions": np.array([[3, 3]] + [[0, 0]] * 5)})


@pytest.mark.parametrize("actions", [[0, 5], [-1, 0], [0, 0, 0], [0]])
def test_bad_actions_raise(actions):
    env = coverage_env()
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(np.array(actions))
