"""The SB3 faces: make_vec_env's auto-reset and infos, seeding, SB3's own wrappers and tools."""

import gymnasium as gym
import numpy as np
import pytest
from stable_baselines3.common.env_checker import check_env
from stable_baselines3.common.env_util import make_vec_env as sb3_make_vec_env
from stable_baselines3.common.evaluation import evaluate_policy
from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

import sb3_advcomm
from sb3_advcomm.baselines import RandomCoverageHeuristic
from sb3_advcomm.envs import ENV_IDS, MEDIUM_ENV_IDS, MEDIUM_PRESETS, MINI_ENV_IDS, MINI_PRESETS, TaskConfig

SMALL = {"world_size": 8, "fov": 5, "n_cooperative": 2, "max_steps": 12}


def _rollout(env, actions):
    out = []
    for action in actions:
        obs, rewards, dones, infos = env.step(action)
        out.append((obs, rewards, dones, [{k: v for k, v in i.items() if k != "episode"} for i in infos]))
    return out


def _same(a, b):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return np.array_equal(a, b)


@pytest.mark.parametrize("env_id", ENV_IDS.values())
def test_world_i_equals_single_env_seeded_s_plus_i(env_id):
    """World i of make_vec_env(seed=s) replays gymnasium.make(env_id) reset with seed s+i, across resets."""
    kwargs = dict(SMALL, n_cooperative=3) if "Path" in env_id else SMALL
    vec = sb3_advcomm.make_vec_env(env_id, 3, seed=7, monitor=False, **kwargs)
    obs = vec.reset()
    single = gym.make(env_id, **kwargs).unwrapped
    single_obs, _ = single.reset(seed=9)
    assert _same({k: v[2] for k, v in obs.items()}, single_obs)
    rng = np.random.default_rng(0)
    for _ in range(40):  # several episodes of max_steps=12: auto-reset draws the same next layout
        actions = rng.integers(0, 5, (3, vec.action_space.shape[0]))
        obs, rewards, dones, infos = vec.step(actions)
        s_obs, s_reward, terminated, truncated, s_info = single.step(actions[2])
        assert rewards[2] == pytest.approx(s_reward)
        assert np.array_equal(infos[2]["agent_rewards"], s_info["agent_rewards"])
        assert dones[2] == (terminated or truncated)
        if dones[2]:
            assert _same(infos[2]["terminal_observation"], s_obs)
            assert infos[2]["TimeLimit.truncated"] == (truncated and not terminated)
            s_obs, _ = single.reset()
        assert _same({k: v[2] for k, v in obs.items()}, s_obs)


def test_same_seed_same_rollout_other_seed_other_maps():
    actions = np.random.default_rng(1).integers(0, 5, (60, 4, 6))
    first = sb3_advcomm.make_vec_env("AdvComm/Coverage-v0", 4, seed=3)
    second = sb3_advcomm.make_vec_env("AdvComm/Coverage-v0", 4, seed=3)
    assert _same(first.reset(), second.reset())
    assert _same(_rollout(first, actions), _rollout(second, actions))
    other = sb3_advcomm.make_vec_env("AdvComm/Coverage-v0", 4, seed=4).reset()
    assert not np.array_equal(other["state"][:, 0], first.reset()["state"][:, 0])


def test_auto_reset_infos_and_episode_returns():
    vec = sb3_advcomm.make_vec_env("AdvComm/Coverage-v0", 2, seed=0, max_steps=5, early_termination=False)
    assert isinstance(vec, VecMonitor)
    vec.reset()
    totals = np.zeros((2, 6))
    for step in range(5):
        obs, rewards, dones, infos = vec.step(np.random.default_rng(step).integers(0, 5, (2, 6)))
        for w in range(2):
            assert infos[w]["agent_rewards"].shape == (6,) and infos[w]["agent_rewards"].dtype == np.float32
            assert rewards[w] == pytest.approx(infos[w]["agent_rewards"].sum())
            assert infos[w]["active_agents"].all()
        totals += np.stack([i["agent_rewards"] for i in infos])
    assert dones.all()
    for w in range(2):
        assert infos[w]["TimeLimit.truncated"] is True
        assert np.allclose(infos[w]["episode_agent_returns"], totals[w])
        assert infos[w]["episode"]["r"] == pytest.approx(totals[w].sum(), abs=1e-4)
        assert infos[w]["episode"]["l"] == 5
        assert set(infos[w]["terminal_observation"]) == {"local", "adjacency", "state"}
    # after the auto-reset the new observation shows a fresh episode: only start cells covered
    assert obs["local"][:, :, 1].sum() <= 2 * 6


def test_set_options_injects_layouts_and_layout_reads_them_back():
    vec = sb3_advcomm.make_vec_env("AdvComm/PathPlanning-v0", 2, seed=0, monitor=False)
    vec.reset()
    layouts = vec.env_method("layout")
    swapped = [layouts[1], layouts[0]]
    vec.set_options(swapped)
    vec.reset()
    for got, want in zip(vec.env_method("layout"), swapped, strict=True):
        assert all(np.array_equal(got[k], want[k]) for k in want)


@pytest.mark.parametrize("task", ["coverage", "path_planning"])
def test_team_view_is_the_crop_of_what_the_others_know(task):
    """``team``: the global coverage (coverage tasks), the other active agents' cells (path planning),
    each agent's crop placed like ``local``; also in terminal observations; off by default."""
    kwargs = dict(SMALL, n_cooperative=4, max_steps=6, inactive_agents=[1], early_termination=False)
    vec = sb3_advcomm.make_vec_env(MINI_ENV_IDS[task], 3, seed=1, monitor=False, team_view=True, **kwargs)
    assert vec.observation_space["team"].shape == (5, 5, 5)
    obs, core, fov, size = vec.reset(), vec.core, 5, 8
    rng = np.random.default_rng(0)
    for _ in range(6):
        for w in range(3):
            known = core.covered[w] if task == "coverage" else np.zeros((size, size), dtype=bool)
            for i in np.flatnonzero(core.active):
                if task == "path_planning":
                    known = np.zeros((size, size), dtype=bool)
                    others = [j for j in np.flatnonzero(core.active) if j != i]
                    known[core.positions[w, others, 0], core.positions[w, others, 1]] = True
                want = np.zeros((fov, fov), dtype=np.uint8)
                r0, c0 = core.positions[w, i] - fov // 2
                for r, c in np.ndindex(fov, fov):
                    if 0 <= r0 + r < size and 0 <= c0 + c < size:
                        want[r, c] = known[r0 + r, c0 + c]
                assert np.array_equal(obs["team"][w, i], want)
            assert not obs["team"][w, 1].any()  # the inactive agent
        obs, _, dones, infos = vec.step(rng.integers(0, 5, (3, 5)))
    assert dones.all() and "team" in infos[0]["terminal_observation"]
    assert "team" not in sb3_advcomm.make_vec_env(MINI_ENV_IDS[task], 1, seed=1).reset()
    with pytest.raises(ValueError, match="team_view"):
        sb3_advcomm.make_vec_env(MINI_ENV_IDS[task], 1, team_view="yes")


def test_sb3_make_vec_env_dummy_vec_env_and_evaluate_policy():
    """SB3's own make_vec_env over gymnasium.make works, and evaluate_policy runs the heuristic."""
    vec = sb3_make_vec_env("AdvComm/SplitCoverage-v0", n_envs=2, seed=0, env_kwargs={"max_steps": 20})
    assert isinstance(vec, DummyVecEnv)
    mean, _std = evaluate_policy(RandomCoverageHeuristic(0), vec, n_eval_episodes=4)
    assert np.isfinite(mean) and mean >= 0
    ours = sb3_advcomm.make_vec_env("AdvComm/SplitCoverage-v0", 2, seed=0, max_steps=20)
    mean_ours, _ = evaluate_policy(RandomCoverageHeuristic(0), ours, n_eval_episodes=4)
    assert np.isfinite(mean_ours)


def test_bad_inputs_name_the_parameter():
    with pytest.raises(ValueError, match="env_id"):
        sb3_advcomm.make_vec_env("AdvComm/Nope-v0", 2)
    with pytest.raises(ValueError, match="n_envs"):
        sb3_advcomm.make_vec_env("AdvComm/Coverage-v0", 0)
    with pytest.raises(ValueError, match="unknown keyword"):
        sb3_advcomm.make_vec_env("AdvComm/Coverage-v0", 1, colour="red")
    vec = sb3_advcomm.make_vec_env("AdvComm/Coverage-v0", 2)
    vec.reset()
    with pytest.raises(ValueError, match="actions"):
        vec.step(np.zeros((2, 5), dtype=np.int64))
    with pytest.raises(ValueError, match="actions"):
        vec.step(np.full((2, 6), 5))
    with pytest.raises(AttributeError, match="env_method"):
        vec.env_method("teleport")


def test_agent_attributes_are_exposed():
    vec = sb3_advcomm.make_vec_env("AdvComm/PathPlanning-v0", 2)
    assert vec.get_attr("n_agents") == [16, 16]
    assert vec.get_attr("n_self_interested") == [1, 1]
    env = gym.make("AdvComm/Coverage-v0", n_self_interested=2)
    assert env.unwrapped.n_agents == 7 and env.unwrapped.n_self_interested == 2


PRESETS = [(MINI_ENV_IDS[task], task, MINI_PRESETS[task]) for task in sorted(MINI_ENV_IDS)]
PRESETS += [(MEDIUM_ENV_IDS[task], task, MEDIUM_PRESETS[task]) for task in sorted(MEDIUM_ENV_IDS)]


@pytest.mark.parametrize(("env_id", "task", "preset"), PRESETS, ids=[env_id for env_id, _, _ in PRESETS])
def test_cpu_presets_are_registered_and_shared_by_every_face(env_id, task, preset):
    single = gym.make(env_id).unwrapped
    assert single.config == TaskConfig.make(task, **preset)
    check_env(single, skip_render_check=True)
    vec = sb3_advcomm.make_vec_env(env_id, 2, seed=0, monitor=False)
    assert vec.config == single.config
    # the caller's keywords still win over the preset
    assert sb3_advcomm.make_vec_env(env_id, 1, monitor=False, max_steps=5).config.max_steps == 5
    assert gym.make(env_id, max_steps=5).unwrapped.config.max_steps == 5
