"""The hand-written heuristics of the shipped wrapped ids and the registration's ``heuristic`` keyword."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch as th

from sb3_advcomm import make_vec_env
from sb3_advcomm.evaluation import evaluate_conditions, protocol_conditions, run_condition
from sb3_advcomm.wrappers import (
    JOINT_ENVS,
    MPE_SPREAD_CLAIMS_ID,
    VMAS_DISPERSION_ID,
    register_joint_env,
    register_pettingzoo_env,
)
from sb3_advcomm.wrappers.heuristics import (
    MPE_DOWN,
    MPE_LEFT,
    MPE_RIGHT,
    MPE_STAY,
    MPE_UP,
    NearestFoodHeuristic,
    NearestLandmarkHeuristic,
    vmas_discrete_moves,
)
from sb3_advcomm.wrappers.registry import has_joint_heuristic, make_joint_heuristic
from sb3_advcomm.wrappers.tasks import landmark_shares

N_ENVS = 8


@pytest.fixture(autouse=True)
def _one_thread(one_thread):
    """Tiny batches: one torch thread is fastest, and immune to a busy machine."""


@pytest.fixture
def vmas():
    return pytest.importorskip("vmas")


@pytest.fixture
def mpe2():
    return pytest.importorskip("mpe2")


def play(env, act, steps: int) -> tuple[float, list[dict]]:
    """The summed reward of ``steps`` steps from a reset with ``act(obs)``, and every observation seen."""
    obs = env.reset()
    seen, total = [obs], 0.0
    for _ in range(steps):
        obs, rewards, _, _ = env.step(act(obs))
        total += float(rewards.sum())
        seen.append(obs)
    return total, seen


def random_actions(env, seed: int = 0):
    rng = np.random.default_rng(seed)
    return lambda obs: rng.integers(0, env.action_space.nvec, (env.num_envs, len(env.action_space.nvec)))


# ------------------------------------------------------------------------------------- VMAS dispersion


def test_vmas_discrete_moves_are_the_forces_vmas_applies(vmas) -> None:
    """World ``a`` plays action ``a`` from rest: after one step its velocity is ``dt * force``."""
    moves = vmas_discrete_moves()
    assert moves.shape == (9, 2) and (moves[0] == 0).all()
    env = make_vec_env(VMAS_DISPERSION_ID, 9, seed=0, monitor=False)
    env.reset()
    obs, _, _, _ = env.step(np.repeat(np.arange(9)[:, None], 4, axis=1))
    velocity = obs["local"][:, :, 2:4]  # dt 0.1, mass 1, u_range 1, drag after the start from rest
    np.testing.assert_allclose(velocity, np.broadcast_to(0.1 * moves[:, None], velocity.shape), atol=1e-6)


def dispersion_obs(pos, vel, food) -> np.ndarray:
    """One agent's row: pos (2), vel (2), per food item (dx, dy, eaten)."""
    return np.concatenate([pos, vel, np.ravel(food)]).astype(np.float32)


def test_nearest_food_skips_eaten_items_and_stays_when_none_is_left() -> None:
    heuristic = NearestFoodHeuristic(0)
    rows = [
        dispersion_obs([0, 0], [0, 0], [[0.1, 0.1, 1], [0.5, 0.5, 0], [-0.9, 0, 0]]),  # nearest is eaten
        dispersion_obs([0, 0], [0, 0], [[0.1, 0.1, 1], [0.0, -0.3, 0], [-0.9, 0, 0]]),
        dispersion_obs([0, 0], [0, 0], [[0.1, 0.1, 1], [0.6, -0.3, 0], [-0.9, 0, 0]]),  # 27 degrees below +x
        dispersion_obs([0, 0], [0, 0], [[0.1, 0.1, 1], [0.5, 0.5, 1], [-0.9, 0, 1]]),  # all eaten
        np.zeros(13, dtype=np.float32),  # an inactive agent's zero row
    ]
    actions, state = heuristic.predict({"local": np.stack(rows)})  # one world, unbatched
    assert state is None
    np.testing.assert_array_equal(actions, [8, 1, 7, 0, 0])  # +x+y, -y, +x-y, stay, stay
    batched, _ = heuristic.predict({"local": th.as_tensor(np.stack([np.stack(rows)] * 3))})  # torch, 3 worlds
    np.testing.assert_array_equal(batched, np.broadcast_to([8, 1, 7, 0, 0], (3, 5)))
    with pytest.raises(ValueError, match="3 per food item"):
        heuristic.predict({"local": np.zeros((2, 4, 12))})


def test_dispersion_heuristic_eats_far_more_than_random(vmas) -> None:
    def env():  # a fresh env each: the same layouts for both
        return make_vec_env(VMAS_DISPERSION_ID, N_ENVS, seed=0, monitor=False, food_radius=0.15)

    heuristic = make_joint_heuristic(VMAS_DISPERSION_ID, 0, food_radius=0.15)
    ours, _ = play(env(), lambda obs: heuristic.predict(obs)[0], 50)
    random_env = env()
    theirs, _ = play(random_env, random_actions(random_env), 50)
    # 8 worlds of 4 food items, each paying 1 in all; measured 26.0 against 4.0
    assert ours >= 20 and ours >= 3 * theirs + 5, (ours, theirs)


def test_dispersion_heuristic_moves_each_agent_toward_its_target(vmas) -> None:
    env = make_vec_env(VMAS_DISPERSION_ID, N_ENVS, seed=1, monitor=False)  # VMAS's food radius 0.05
    heuristic = NearestFoodHeuristic(0)
    _, seen = play(env, lambda obs: heuristic.predict(obs)[0], 5)
    start = seen[0]["local"]
    target = start[..., :2] + heuristic.targets(start.astype(np.float64))  # absolute position of each target
    distances = np.stack([np.linalg.norm(obs["local"][..., :2] - target, axis=-1) for obs in seen])
    eaten = distances[:-1] < 0.035 + 0.05  # the agent reached it (agent and food radii): it has a new target
    assert (~eaten[0]).all() and eaten.any()  # this seed has an item eaten within the 5 steps
    assert ((np.diff(distances, axis=0) < 0) | eaten).all()  # closer at every step until it eats its target


# ------------------------------------------------------------------------------------- MPE2 spread claims


def spread_obs(vel, landmarks, others) -> np.ndarray:
    """One agent's row: vel (2), pos (2, zero), landmark slots, other agents' slots and their comm."""
    return np.concatenate([vel, [0, 0], np.ravel(landmarks), np.ravel(others), np.zeros(2 * len(others))])


def test_nearest_landmark_skips_zero_padded_slots_and_stays_within_stop() -> None:
    heuristic = NearestLandmarkHeuristic(0, landmark_slots=3)
    other = [[0.01, 0.01]]  # an agent very near: not a landmark, never a target
    rows = [
        spread_obs([0, 0], [[0, 0], [-0.5, 0.1], [0.8, 0]], other),  # slot 0 is padding
        spread_obs([0, 0], [[0.1, -0.4], [0, 0], [0, 0]], other),
        spread_obs([0, 0], [[0.03, 0.02], [0.5, 0], [0, 0]], other),  # within 0.05: stay
        spread_obs([0, 0], [[0, 0], [0, 0], [0, 0]], other),  # no landmark observed
        spread_obs([2.0, 0], [[0.5, 0.05], [0, 0], [0, 0]], other),  # fast to the right: it coasts 0.6, brakes
    ]
    actions, _ = heuristic.predict({"local": np.stack(rows)})
    np.testing.assert_array_equal(actions, [MPE_LEFT, MPE_DOWN, MPE_STAY, MPE_STAY, MPE_LEFT])
    plain, _ = NearestLandmarkHeuristic(0, landmark_slots=3, lookahead=0).predict({"local": np.stack(rows)})
    assert plain[-1] == MPE_RIGHT and plain[1] == MPE_DOWN and MPE_UP not in plain
    with pytest.raises(ValueError, match="landmark_slots must be the env's num_landmark_neighbors"):
        NearestLandmarkHeuristic(0, landmark_slots=2).predict({"local": np.stack(rows)})


def world_targets(env) -> np.ndarray:
    """Per world and agent, the nearest landmark within the env's radius, relative: ``(worlds, N, 2)``, NaN if none."""
    out = []
    for joint in env.envs:
        world = joint.env.unwrapped.world
        radius = joint.env.unwrapped.scenario.radius
        agents = np.stack([agent.state.p_pos for agent in world.agents])  # joint order: agent_0 first
        relative = np.stack([mark.state.p_pos for mark in world.landmarks])[None] - agents[:, None]
        distance = np.linalg.norm(relative, axis=-1)
        nearest = relative[np.arange(len(agents)), distance.argmin(axis=1)]
        seen = radius is None or distance.min(axis=1) <= radius
        out.append(np.where(np.reshape(seen, (-1, 1)), nearest, np.nan))
    return np.stack(out)


@pytest.mark.parametrize(
    "kwargs",
    [
        {},  # the registration's radius 0.5
        {"radius": None, "num_agent_neighbors": 1},
        {"num_agent_neighbors": 1, "num_landmark_neighbors": 1},
        {"radius": None, "num_agent_neighbors": 2, "num_landmark_neighbors": 2},
        {"radius": None, "num_landmark_neighbors": 2, "knn_mode": "masked"},
        {"radius": 0.7, "num_agent_neighbors": 1, "num_landmark_neighbors": 3, "knn_mode": "masked"},
    ],
)
def test_spread_heuristic_reads_the_layout_the_env_keywords_set(mpe2, kwargs) -> None:
    env = make_vec_env(MPE_SPREAD_CLAIMS_ID, N_ENVS, seed=2, monitor=False, **kwargs)
    heuristic = make_joint_heuristic(MPE_SPREAD_CLAIMS_ID, 0, **kwargs)
    obs = env.reset()
    for _ in range(3):
        np.testing.assert_allclose(heuristic.targets(obs["local"].astype(np.float64)), world_targets(env), atol=1e-5)
        obs, _, _, _ = env.step(heuristic.predict(obs)[0])


def claims(env) -> float:
    """What the landmarks pay this step, summed over the worlds (``LandmarkClaims`` without collisions)."""
    total = 0.0
    for joint in env.envs:
        world = joint.env.unwrapped.world
        agents = np.stack([agent.state.p_pos for agent in world.agents])
        marks = np.stack([mark.state.p_pos for mark in world.landmarks])
        total += float(landmark_shares(agents, marks, joint.env.claim_radius).sum())
    return total


@pytest.mark.parametrize("kwargs", [{}, {"radius": None, "num_agent_neighbors": 1}])
def test_spread_heuristic_claims_more_than_random(mpe2, kwargs) -> None:
    heuristic = make_joint_heuristic(MPE_SPREAD_CLAIMS_ID, 0, **kwargs)
    results = {}
    for name in ("heuristic", "random"):
        env = make_vec_env(MPE_SPREAD_CLAIMS_ID, N_ENVS, seed=0, monitor=False, **kwargs)  # the same layouts
        act = (lambda obs: heuristic.predict(obs)[0]) if name == "heuristic" else random_actions(env)
        obs, total, paid = env.reset(), 0.0, 0.0
        for _ in range(25):
            obs, rewards, _, _ = env.step(act(obs))
            total, paid = total + float(rewards.sum()), paid + claims(env)
        results[name] = (total, paid)
    (ours, our_claims), (theirs, their_claims) = results["heuristic"], results["random"]
    # measured: rewards 275.2 / 151.4 against 86.8, landmark claims 298.8 / 348.9 against 136.6
    # (the registration's radius 0.5 / radius None and 1 agent neighbour; collisions cost the rest)
    assert ours > 1.5 * theirs and our_claims > 1.5 * their_claims, results


def test_spread_heuristic_brings_agents_to_landmarks(mpe2) -> None:
    env = make_vec_env(MPE_SPREAD_CLAIMS_ID, N_ENVS, seed=4, monitor=False, radius=None)
    heuristic = make_joint_heuristic(MPE_SPREAD_CLAIMS_ID, 0, radius=None)
    _, seen = play(env, lambda obs: heuristic.predict(obs)[0], 10)
    first, last = (np.linalg.norm(heuristic.targets(obs["local"].astype(np.float64)), axis=-1) for obs in seen[::10])
    # measured: mean 0.57 -> 0.24, and 10 of the 32 agents within 0.1 of a landmark (none at first; agents
    # that go for the same landmark push each other off it)
    assert last.mean() < 0.5 * first.mean() and (last < 0.1).mean() >= 0.25, (first.mean(), last.mean())


# ------------------------------------------------------------------------------------- the protocol


@pytest.mark.parametrize("env_id", [VMAS_DISPERSION_ID, MPE_SPREAD_CLAIMS_ID])
def test_protocol_keeps_the_heuristic_of_a_registration_that_has_one(env_id) -> None:
    pytest.importorskip("vmas" if env_id == VMAS_DISPERSION_ID else "mpe2")
    assert has_joint_heuristic(env_id)
    assert protocol_conditions(True, env_id) == ("comms_on", "comms_off", "heuristic")
    assert protocol_conditions(False, env_id) == ("adv_comms_on", "adv_comms_off", "heuristic")
    with pytest.raises(ValueError, match=r"condition 'informed_heuristic' needs .*team_view.*wrapped env"):
        run_condition(None, env_id, "informed_heuristic", n_episodes=1, n_envs=1)


def test_evaluate_conditions_runs_the_dispersion_heuristic(vmas) -> None:
    results = evaluate_conditions(
        None, VMAS_DISPERSION_ID, ["heuristic"], {"food_radius": 0.15}, n_episodes=8, n_envs=8, progress_bar=False
    )
    result = results["heuristic"]
    assert result.rewards.shape == (8, 50, 4)
    returns = result.group_returns()
    assert set(returns) == {"cooperative", "self_interested"}
    assert returns["cooperative"].mean() > 0.5  # a quarter of an item per agent would be random's lot
    again = run_condition(None, VMAS_DISPERSION_ID, "heuristic", {"food_radius": 0.15}, n_episodes=8, n_envs=8)
    np.testing.assert_array_equal(again.rewards, result.rewards)  # seeded: the same episodes
    # the cooperative phase's empty slot: it plays the no-op and is paid nothing
    coop = run_condition(
        None, VMAS_DISPERSION_ID, "heuristic", {"food_radius": 0.15, "inactive_agents": [0]}, n_episodes=8, n_envs=8
    )
    assert (coop.rewards[..., 0] == 0).all() and coop.rewards[..., 1:].sum() > 0


# ------------------------------------------------------------------------------------- the registry

NO_HEURISTIC_ID = "AdvCommTest/DispersionWithoutHeuristic-v0"
OWN_ID = "AdvCommTest/DispersionOwnHeuristic-v0"


@pytest.fixture
def cleanup():
    ids: list[str] = []
    yield ids
    for env_id in ids:
        JOINT_ENVS.pop(env_id, None)
        gym.registry.pop(env_id, None)


def test_a_wrapped_env_registered_without_a_heuristic_still_refuses_it(vmas, cleanup) -> None:
    spec = JOINT_ENVS[VMAS_DISPERSION_ID]
    register_joint_env(NO_HEURISTIC_ID, spec.factory, **spec.defaults)
    cleanup.append(NO_HEURISTIC_ID)
    assert not has_joint_heuristic(NO_HEURISTIC_ID)
    assert protocol_conditions(True, NO_HEURISTIC_ID) == ("comms_on", "comms_off")
    assert protocol_conditions(False, NO_HEURISTIC_ID) == ("adv_comms_on", "adv_comms_off")
    with pytest.raises(ValueError, match=r"condition 'heuristic' needs a hand-written heuristic.*wrapped env.*without"):
        run_condition(None, NO_HEURISTIC_ID, "heuristic", n_episodes=1, n_envs=1)
    with pytest.raises(ValueError, match="registered without a heuristic"):
        make_joint_heuristic(NO_HEURISTIC_ID, 0)


class Constant:
    """Plays ``move`` everywhere; remembers how it was made."""

    def __init__(self, move: int, **made) -> None:
        self.move, self.made = move, made

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        return np.full(np.shape(observation["local"])[:-1], self.move), None


def test_a_registered_heuristic_gets_the_seed_and_the_keywords_it_names(cleanup) -> None:
    spec = JOINT_ENVS[VMAS_DISPERSION_ID]
    cleanup.append(OWN_ID)
    register_joint_env(OWN_ID, spec.factory, heuristic=lambda seed: Constant(0, seed=seed), **spec.defaults)
    assert make_joint_heuristic(OWN_ID, 7, food_radius=0.1).made == {"seed": 7}
    register_joint_env(
        OWN_ID, spec.factory, heuristic=lambda seed, n_agents, food_radius=0.05: Constant(0, r=food_radius, n=n_agents),
        **spec.defaults,
    )  # fmt: skip
    assert make_joint_heuristic(OWN_ID, 7, food_radius=0.1).made == {"r": 0.1, "n": 4}
    register_joint_env(OWN_ID, spec.factory, heuristic=lambda s, **kw: Constant(0, **kw), **spec.defaults)
    made = make_joint_heuristic(OWN_ID, 7, food_radius=0.1).made
    assert made == {**spec.defaults, "food_radius": 0.1}
    register_joint_env(OWN_ID, spec.factory, heuristic=lambda seed: object(), **spec.defaults)
    with pytest.raises(ValueError, match="has no predict"):
        make_joint_heuristic(OWN_ID, 0)
    with pytest.raises(ValueError, match="heuristic must be None or a callable"):
        register_joint_env(OWN_ID, spec.factory, heuristic="nearest")


def test_the_protocol_drives_a_wrapped_env_with_its_registered_heuristic(vmas, cleanup) -> None:
    spec = JOINT_ENVS[VMAS_DISPERSION_ID]
    cleanup.append(OWN_ID)
    register_joint_env(OWN_ID, spec.factory, heuristic=lambda seed: Constant(6), **{**spec.defaults, "max_steps": 5})
    result = run_condition(None, OWN_ID, "heuristic", n_episodes=2, n_envs=2)
    assert result.rewards.shape == (2, 5, 4)
    env = make_vec_env(OWN_ID, 2, seed=0, monitor=False)
    env.reset()
    obs, _, _, _ = env.step(np.full((2, 4), 6))
    assert (obs["local"][..., 2] > 0).all() and (obs["local"][..., 3] == 0).all()  # action 6 is +x


def test_register_pettingzoo_env_stores_the_heuristic(cleanup) -> None:
    cleanup.append(OWN_ID)
    register_pettingzoo_env(OWN_ID, lambda **kw: None, heuristic=Constant, N=2)
    assert JOINT_ENVS[OWN_ID].heuristic is Constant and JOINT_ENVS[OWN_ID].defaults == {"N": 2}
    assert make_joint_heuristic(OWN_ID, 3).made == {"N": 2}  # Constant(move=3, **made): it takes **kwargs
