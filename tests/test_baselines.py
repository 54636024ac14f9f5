"""The heuristics: their rules on hand-made crops, and that they beat uniform random actions."""

import numpy as np
import pytest

import sb3_advcomm
from sb3_advcomm.baselines import RandomCoverageHeuristic, ShortestPathHeuristic, heuristic_for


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
