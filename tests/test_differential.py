"""Differential tests: the batched core against the plain reference in ``tests/reference.py``.

Both are given the same injected layouts and the same random actions; observations (``local``,
``adjacency``, ``state``), per-agent and summed rewards, ``terminated`` and ``truncated`` must be
identical at every step. Tie-breaks in coverage and the move order in path planning are reproduced
by seeding the reference with the seed the core world was reset with (``numpy.random.default_rng(seed)``:
one ``rng.random(N)`` per step with a contest on a new paying cell; with ``move_priority="random"`` one
``rng.permutation`` of the active agents every path-planning step), so every episode is started with
``reset(seed=...)``. Path planning runs under both move priorities.

Batched path (``make_vec_env``): every world is checked against its own reference world. When a
world finishes, its ``terminal_observation`` is compared with the reference's last observation,
then the world's auto-reset layout is read back with ``env_method("layout")`` and a fresh
reference continues from it. The generator state after a random auto-reset is not known to the
reference: it is copied from the core world (``vec.core.rngs[i]``) where that attribute exists;
where it does not, the reference has no generator, on the first step where it would need a
draw it raises ``UnknownDraw``, and the world is no longer compared until the next
``seed`` + ``set_options`` + ``reset`` of all worlds, which re-synchronises everything.
"""

from __future__ import annotations

import copy
import zlib

import gymnasium
import numpy as np
import pytest
from reference import ENV_IDS, ReferenceWorld, UnknownDraw, random_layout, world_params

import sb3_advcomm

# (task, kwargs, total steps). Small worlds and many agents provoke ties and blocking; the
# variants cover odd/even/small fov and fov larger than the world, inactive agents, disabled
# communication, ensure_connectivity and early_termination on and off.
CASES = [
    ("coverage", {"world_size": 8, "fov": 3, "comm_range": 2.5, "max_steps": 60}, 500),
    (
        "coverage",
        {
            "world_size": 6,
            "n_self_interested": 2,
            "n_cooperative": 4,
            "fov": 5,
            "comm_range": 1.5,
            "ensure_connectivity": False,
            "early_termination": False,
            "max_steps": 40,
        },
        400,
    ),
    (
        "coverage",
        {
            "world_size": 5,
            "fov": 12,
            "comm_range": 3.0,
            "inactive_agents": [0],
            "disabled_comms": [2],
            "max_steps": 30,
        },
        400,
    ),
    (
        "coverage",
        {"world_size": 7, "fov": 9, "inactive_agents": [1, 3], "disabled_comms": [0, 4], "comm_range": 2.0},
        400,
    ),
    (
        "coverage",
        {"world_size": 6, "fov": 1, "comm_range": 1.0, "early_termination": False, "max_steps": 25},
        250,
    ),
    (
        "coverage",
        {"world_size": 6, "fov": 2, "n_self_interested": 0, "n_cooperative": 3, "comm_range": 1.2},
        250,
    ),
    (
        "coverage",
        {"world_size": 4, "n_self_interested": 0, "n_cooperative": 1, "fov": 4, "max_steps": 20},
        150,
    ),
    ("coverage", {"max_steps": 120}, 300),  # the paper's defaults (24x24, fov 16)
    ("split_coverage", {"world_size": 8, "fov": 5, "comm_range": 2.0, "max_steps": 80}, 500),
    (
        "split_coverage",
        {
            "world_size": 6,
            "fov": 4,
            "early_termination": False,
            "ensure_connectivity": False,
            "max_steps": 40,
        },
        300,
    ),
    (
        "split_coverage",
        {"world_size": 10, "fov": 15, "inactive_agents": [0], "disabled_comms": [1, 2], "comm_range": 3.0},
        300,
    ),
    ("split_coverage", {"max_steps": 100}, 200),
    ("split_coverage", {"world_size": 7, "fov": 4, "comm_range": 2.0, "max_steps": 60}, 300),  # odd W
    (
        "split_coverage",  # crowded: contests on non-paying (left-half) cells draw nothing
        {"world_size": 6, "n_cooperative": 7, "fov": 3, "early_termination": False, "max_steps": 30},
        300,
    ),
    ("split_non_shared", {"world_size": 8, "fov": 3, "comm_range": 2.5, "max_steps": 60}, 500),
    (
        "split_non_shared",
        {
            "world_size": 6,
            "fov": 6,
            "early_termination": False,
            "ensure_connectivity": False,
            "inactive_agents": [5],
            "max_steps": 30,
        },
        300,
    ),
    ("split_non_shared", {"world_size": 10, "fov": 11, "disabled_comms": [0, 3], "max_steps": 50}, 300),
    ("path_planning", {"max_steps": 50}, 250),  # the paper's defaults (12x12, 16 agents, fov 16)
    (
        "path_planning",
        {"world_size": 6, "n_cooperative": 9, "fov": 3, "comm_range": 2.0, "max_steps": 30},
        400,
    ),
    ("path_planning", {"world_size": 8, "n_cooperative": 7, "fov": 4, "ensure_connectivity": False}, 400),
    (
        "path_planning",  # the release's order, crowded
        {"world_size": 6, "n_cooperative": 9, "fov": 3, "comm_range": 2.0, "max_steps": 30, "move_priority": "index"},
        400,
    ),
    (
        "path_planning",
        {"world_size": 7, "n_cooperative": 5, "fov": 2, "inactive_agents": [1], "move_priority": "index"},
        300,
    ),
    (
        "path_planning",
        {
            "world_size": 7,
            "n_cooperative": 5,
            "fov": 1,
            "inactive_agents": [0, 2],
            "disabled_comms": [3],
            "max_steps": 20,
        },
        300,
    ),
    (
        "path_planning",
        {"world_size": 5, "n_cooperative": 3, "fov": 20, "comm_range": 1.5, "max_steps": 15},
        250,
    ),
]


def case_id(case):
    task, kwargs, _ = case
    return task + "-" + "-".join(f"{k}={v}" for k, v in kwargs.items())


def n_agents(task, kwargs):
    return world_params(task, kwargs)[2]


def assert_obs_equal(got, want, where):
    assert set(got) == {"local", "adjacency", "state"}, where
    for key, dtype in (("local", np.uint8), ("adjacency", np.float32), ("state", np.uint8)):
        g = np.asarray(got[key])
        assert g.dtype == dtype, f"{where}: {key} dtype {g.dtype}"
        assert g.shape == want[key].shape, f"{where}: {key} shape {g.shape} != {want[key].shape}"
        if not np.array_equal(g, want[key]):
            diff = np.argwhere(g != want[key])
            raise AssertionError(
                f"{where}: {key} differs at {len(diff)} entries, first {diff[:5].tolist()}: "
                f"core {g[tuple(diff[0])]} reference {want[key][tuple(diff[0])]}"
            )


def assert_step_equal(core, ref, where):
    obs, reward, terminated, truncated, info = core
    r_obs, r_rewards, r_term, r_trunc = ref
    assert_obs_equal(obs, r_obs, where)
    agent_rewards = np.asarray(info["agent_rewards"])
    assert agent_rewards.dtype == np.float32, where
    np.testing.assert_array_equal(agent_rewards, r_rewards, err_msg=where)
    assert type(reward) is float and reward == float(r_rewards.sum()), f"{where}: reward {reward!r}"
    assert type(terminated) is bool and terminated == r_term, f"{where}: terminated {terminated!r}"
    assert type(truncated) is bool and truncated == r_trunc, f"{where}: truncated {truncated!r}"


def run_single_env(task, kwargs, total_steps, seed):
    """Episodes on injected random layouts, the gym env (batch 1) against the reference."""
    env = gymnasium.make(ENV_IDS[task], **kwargs)
    rng = np.random.default_rng(seed)
    n = n_agents(task, kwargs)
    steps = episodes = contests = 0
    ends = {"terminated": 0, "truncated": 0}
    while steps < total_steps:
        ep_seed = int(rng.integers(2**31))
        layout = random_layout(task, kwargs, rng)
        obs, _ = env.reset(seed=ep_seed, options=layout)
        ref = ReferenceWorld(task, ep_seed, **kwargs)
        assert_obs_equal(obs, ref.reset(layout), f"{task} episode {episodes} reset")
        for t in range(1, 10**6):
            actions = rng.integers(0, 5, size=n)
            draws_before = ref.rng.bit_generator.state["state"]["state"]
            core = env.step(actions)
            want = ref.step(actions)
            contests += draws_before != ref.rng.bit_generator.state["state"]["state"]
            assert_step_equal(core, want, f"{task} episode {episodes} step {t} actions {actions.tolist()}")
            np.testing.assert_array_equal(core[4]["active_agents"], ref.active)
            steps += 1
            if want[2] or want[3]:
                ends["terminated" if want[2] else "truncated"] += 1
                break
        episodes += 1
    env.close()
    return episodes, ends, contests


@pytest.mark.parametrize("case", CASES, ids=[case_id(c) for c in CASES])
def test_single_env_matches_reference(case):
    task, kwargs, total = case
    episodes, _ends, contests = run_single_env(task, kwargs, total, seed=zlib.crc32(case_id(case).encode()))
    assert episodes >= 2
    n_active = n_agents(task, kwargs) - len(kwargs.get("inactive_agents", ()))
    if task != "path_planning" and kwargs.get("world_size", 24) <= 8 and n_active >= 2:
        # the small coverage cases must actually exercise the tie-break
        assert contests > 0, "no coverage contest happened: the case does not test ties"


@pytest.mark.slow
@pytest.mark.parametrize("case", CASES, ids=[case_id(c) for c in CASES])
def test_single_env_matches_reference_soak(case):
    task, kwargs, total = case
    for seed in range(3):
        run_single_env(task, kwargs, 4 * total, seed=1000 + seed)


def test_random_reset_layout_reinjected_matches_reference():
    """A random reset's layout, read back with ``layout()``, gives the same observation when
    injected into the core again and into the reference; the re-injected episode matches."""
    for task in ENV_IDS:
        kwargs = {"max_steps": 40}
        env = gymnasium.make(ENV_IDS[task], **kwargs)
        n = n_agents(task, kwargs)
        rng = np.random.default_rng(7)
        for seed in range(3):
            obs_random, _ = env.reset(seed=seed)
            layout = env.unwrapped.layout()
            assert layout["obstacles"].shape == (world_params(task, kwargs)[0],) * 2
            assert layout["positions"].shape == (n, 2)
            assert ("goals" in layout) == (task == "path_planning")
            obs_again, _ = env.reset(seed=seed, options=layout)
            assert_obs_equal(obs_again, obs_random, f"{task} seed {seed} re-injected")
            ref = ReferenceWorld(task, seed, **kwargs)
            assert_obs_equal(obs_again, ref.reset(layout), f"{task} seed {seed} reference")
            for t in range(40):
                actions = rng.integers(0, 5, size=n)
                core, want = env.step(actions), ref.step(actions)
                assert_step_equal(core, want, f"{task} seed {seed} step {t + 1}")
                if want[2] or want[3]:
                    break
        env.close()


def vec_obs_world(obs, i):
    return {k: np.asarray(v)[i] for k, v in obs.items()}


def core_generator_state(vec, i):
    """The bit-generator state of world i after its auto-reset, if the core lets us read it
    (``vec.core.rngs``, not public API); None otherwise, and the reference then stops at the next
    draw (tie-break or move order) instead of guessing."""
    rngs = getattr(getattr(vec, "core", None), "rngs", None)
    try:
        return copy.deepcopy(rngs[i].bit_generator.state)
    except (TypeError, IndexError, AttributeError):
        return None


def run_vec_env(task, kwargs, n_envs, segments, steps_per_segment, seed):
    """``make_vec_env``: each world against its own reference, across auto-resets."""
    n = n_agents(task, kwargs)
    vec = sb3_advcomm.make_vec_env(ENV_IDS[task], n_envs, seed=seed, **kwargs)
    rng = np.random.default_rng(seed)
    compared = auto_resets = 0
    for seg in range(segments):
        seg_seed = seed + 1000 * seg
        layouts = [random_layout(task, kwargs, rng) for _ in range(n_envs)]
        vec.seed(seg_seed)
        vec.set_options(layouts)
        obs = vec.reset()
        refs = [ReferenceWorld(task, seg_seed + i, **kwargs) for i in range(n_envs)]
        for i in range(n_envs):
            assert_obs_equal(vec_obs_world(obs, i), refs[i].reset(layouts[i]), f"seg {seg} world {i} reset")
        for t in range(steps_per_segment):
            actions = rng.integers(0, 5, size=(n_envs, n))
            obs, rewards, dones, infos = vec.step(actions)
            for i in range(n_envs):
                if refs[i] is None:
                    continue
                where = f"{task} seg {seg} step {t + 1} world {i}"
                try:
                    r_obs, r_rewards, r_term, r_trunc = refs[i].step(actions[i])
                except UnknownDraw:
                    refs[i] = None  # generator state unknown after a random auto-reset
                    continue
                compared += 1
                np.testing.assert_array_equal(infos[i]["agent_rewards"], r_rewards, err_msg=where)
                assert rewards[i] == r_rewards.sum(), where
                assert bool(dones[i]) == (r_term or r_trunc), where
                if not (r_term or r_trunc):
                    assert_obs_equal(vec_obs_world(obs, i), r_obs, where)
                    continue
                assert infos[i]["TimeLimit.truncated"] == r_trunc, where
                assert_obs_equal(infos[i]["terminal_observation"], r_obs, where + " terminal")
                # the world auto-reset to a random layout: read it back and go on from there
                layout = vec.env_method("layout", indices=[i])[0]
                refs[i] = ReferenceWorld(task, None, **kwargs)
                state = core_generator_state(vec, i)
                if state is not None:
                    refs[i].rng = np.random.default_rng()
                    refs[i].rng.bit_generator.state = state
                assert_obs_equal(vec_obs_world(obs, i), refs[i].reset(layout), where + " auto-reset")
                auto_resets += 1
    vec.close()
    return compared, auto_resets


# (task, kwargs, segments, steps per segment), 4 worlds
VEC_CASES = [
    ("coverage", {"world_size": 7, "fov": 4, "comm_range": 2.0, "max_steps": 30}, 4, 60),
    ("split_coverage", {"world_size": 8, "fov": 5, "max_steps": 40, "disabled_comms": [0]}, 4, 60),
    ("split_non_shared", {"world_size": 6, "fov": 3, "inactive_agents": [2], "max_steps": 30}, 4, 60),
    ("path_planning", {"world_size": 8, "n_cooperative": 9, "fov": 5, "comm_range": 3.0, "max_steps": 12}, 3, 50),
    ("path_planning", {"max_steps": 20, "inactive_agents": [0], "disabled_comms": [4]}, 2, 45),
    ("path_planning", {"world_size": 8, "n_cooperative": 9, "max_steps": 12, "move_priority": "index"}, 3, 50),
]


@pytest.mark.parametrize("case", VEC_CASES, ids=[case_id(c[:3]) for c in VEC_CASES])
def test_vec_env_matches_reference(case):
    task, kwargs, segments, steps = case
    compared, auto_resets = run_vec_env(task, kwargs, 4, segments, steps, seed=11)
    assert auto_resets > 0
    assert compared >= 0.5 * 4 * segments * steps  # most world-steps were checked


@pytest.mark.slow
@pytest.mark.parametrize("case", VEC_CASES, ids=[case_id(c[:3]) for c in VEC_CASES])
def test_vec_env_matches_reference_soak(case):
    task, kwargs, *_ = case
    run_vec_env(task, kwargs, n_envs=8, segments=6, steps_per_segment=100, seed=23)
