"""The torch core (sb3_advcomm/envs/torch_world.py) replays the numpy core exactly, on every device at hand.

Both cores play the same seeds and seeded random actions for thousands of env steps per task, with
resets, coverage contests and connectivity growth happening, and every observation, reward, done
and info must be equal (values and dtypes); states move between the cores; bad devices are refused.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
from stable_baselines3.common.vec_env import VecMonitor

import sb3_advcomm
from sb3_advcomm.envs import comms
from sb3_advcomm.envs.config import MINI_ENV_IDS, TaskConfig
from sb3_advcomm.envs.torch_vec_env import TensorStep, TorchAdvCommVecEnv
from sb3_advcomm.envs.torch_world import COVERAGE_BLOCK, TorchGridWorlds, check_device
from sb3_advcomm.envs.vec_env import AdvCommVecEnv, make_config
from sb3_advcomm.envs.world import GridWorlds
from sb3_advcomm.evaluation import condition_kwargs
from sb3_advcomm.resume import load_vec_env_state, vec_env_state

DEVICES = [
    "cpu",
    pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")),
]
#: One setting per task, between them every rule with a switch: self-interested slot inactive (phase 1),
#: evaluation rules, disabled and one-way-cut links, the release's move order, the team view.
CASES = {
    "coverage": ("coverage", {}, False),
    "split_coverage": ("split_coverage", {"inactive_agents": [0]}, True),
    "path_planning": ("path_planning", {}, True),
    "split_non_shared": (
        "split_non_shared",
        {"early_termination": False, "ensure_connectivity": False, "disabled_sending": [0], "disabled_receiving": [2]},
        False,
    ),
    "path_planning_index_order": (
        "path_planning",
        {"move_priority": "index", "disabled_comms": [3], "inactive_agents": [1]},
        False,
    ),
}
N_WORLDS, N_STEPS = 16, 200


def assert_same(a, b, where: str) -> None:
    """Equal values and types (dicts, lists and arrays recursively; numpy dtypes exactly)."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and a.keys() == b.keys(), f"{where}: keys {sorted(a)} != {sorted(b)}"
        for key in a:
            assert_same(a[key], b[key], f"{where}[{key!r}]")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, np.ndarray):
        assert isinstance(b, np.ndarray) and a.dtype == b.dtype and a.shape == b.shape, (
            f"{where}: {a.dtype}{a.shape} != {getattr(b, 'dtype', type(b))}{getattr(b, 'shape', '')}"
        )
        assert np.array_equal(a, b), f"{where}: values differ"
    else:
        assert type(a) is type(b) and a == b, f"{where}: {a!r} != {b!r}"


def pair_of_envs(task: str, kwargs: dict, team_view: bool, device: str, n_worlds: int = N_WORLDS, seed: int = 5):
    env_id = MINI_ENV_IDS[task]
    numpy_env = sb3_advcomm.make_vec_env(env_id, n_worlds, seed=seed, monitor=False, team_view=team_view, **kwargs)
    torch_env = sb3_advcomm.make_vec_env(
        env_id, n_worlds, seed=seed, monitor=False, team_view=team_view, device=device, **kwargs
    )
    return numpy_env, torch_env


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("case", CASES)
def test_torch_core_replays_the_numpy_core_exactly(case: str, device: str) -> None:
    task, kwargs, team_view = CASES[case]
    numpy_env, torch_env = pair_of_envs(task, kwargs, team_view, device)
    assert isinstance(numpy_env, AdvCommVecEnv) and not isinstance(numpy_env, TorchAdvCommVecEnv)
    assert isinstance(torch_env, TorchAdvCommVecEnv) and torch_env.device == torch.device(device)
    assert_same(numpy_env.reset(), torch_env.reset(), "reset")
    config, core = numpy_env.config, torch_env.core
    rng = np.random.default_rng(11)
    finished = contests = grown = 0
    for step in range(N_STEPS):
        # Mostly moves, some stays: agents meet on new cells (coverage contests) and drift apart (links grow).
        actions = rng.choice(5, size=(N_WORLDS, config.n_agents), p=[0.1, 0.225, 0.225, 0.225, 0.225])
        expected, got = numpy_env.step(actions), torch_env.step(actions)
        assert_same(expected, got, f"{case} step {step}")
        finished += int(expected[2].sum())
        if config.is_coverage:
            contests += int(core._draw_used.sum())
        positions = numpy_env.core.positions
        sq = ((positions[:, :, None] - positions[:, None]) ** 2).sum(-1)
        grown += int(np.any((numpy_env.core.adjacency(np.arange(N_WORLDS)) > 0) & (sq >= config.comm_range**2)))
    assert finished > 0, "no episode ended: the auto-reset went untested"
    if config.is_coverage and config.task != "split_coverage":  # random walkers seldom reach split's paying half
        assert contests > 0, "no contested cell: the contest draws went untested"
    if config.ensure_connectivity and len(config.disabled_comms) == 0:
        assert grown > 0, "the range never grew: ensure_connectivity went untested"
    assert_same(numpy_env.state_dict(), torch_env.state_dict(), f"{case} state_dict")
    assert_same(numpy_env.env_method("layout"), torch_env.env_method("layout"), "layout")


@pytest.mark.parametrize("device", DEVICES)
def test_step_tensors_returns_the_numpy_step_as_device_tensors(device: str) -> None:
    numpy_env, torch_env = pair_of_envs("coverage", {}, False, device, n_worlds=8)
    numpy_env.reset()
    obs = torch_env.reset_tensors()
    assert all(value.device.type == torch.device(device).type for value in obs.values())
    rng = np.random.default_rng(2)
    seen_finished = False
    for _ in range(60):
        actions = rng.integers(0, 5, (8, numpy_env.n_agents))
        expected_obs, expected_reward, expected_done, infos = numpy_env.step(actions)
        step = torch_env.step_tensors(torch.as_tensor(actions, device=device), check=False)
        assert isinstance(step, TensorStep)
        assert_same(expected_obs, {k: v.cpu().numpy() for k, v in step.obs.items()}, "obs")
        assert_same(expected_reward, step.reward.cpu().numpy(), "reward")
        assert_same(np.stack([info["agent_rewards"] for info in infos]), step.agent_rewards.cpu().numpy(), "agents")
        assert_same(expected_done, step.dones.cpu().numpy(), "dones")
        finished = np.flatnonzero(expected_done)
        assert_same(finished, step.infos.finished.cpu().numpy(), "finished")
        for k, world in enumerate(finished):
            seen_finished = True
            info = infos[world]
            terminal = {key: value[k].cpu().numpy() for key, value in step.infos.terminal_obs.items()}
            assert_same(info["terminal_observation"], terminal, "terminal_obs")
            assert bool(step.infos.truncated[world]) == info["TimeLimit.truncated"]
            assert_same(info["episode_agent_returns"], step.infos.episode_agent_returns[k].cpu().numpy(), "returns")
            assert int(step.infos.episode_lengths[k]) == info["episode_length"]
        assert step.infos.active_agents.cpu().numpy().tolist() == numpy_env.core.active.tolist()
    assert seen_finished


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("task", ["split_coverage", "path_planning"])
def test_raw_cores_agree_past_the_time_limit_and_across_blocks(task: str, device: str) -> None:
    """Stepped without resets beyond max_steps, the per-step draws run through several blocks."""
    config = make_config(MINI_ENV_IDS[task], early_termination=False)
    seeds = list(range(6))
    numpy_core, torch_core = GridWorlds(config, 6, seeds), TorchGridWorlds(config, 6, seeds, device=device)
    numpy_core.reset()
    torch_core.reset()
    rng = np.random.default_rng(3)
    for step in range(3 * max(COVERAGE_BLOCK, config.max_steps) + 5):
        actions = rng.integers(0, 5, (6, config.n_agents))
        expected = numpy_core.step(actions)
        got = tuple(value.cpu().numpy() for value in torch_core.step(torch.as_tensor(actions, device=device)))
        assert_same(list(expected), list(got), f"step {step}")
        if step % 25 == 0:
            worlds = np.arange(6)
            observed = {key: value.cpu().numpy() for key, value in torch_core.observe().items()}
            assert_same(numpy_core.observe(worlds), observed, "obs")
            assert_same(numpy_core.team_view(worlds), torch_core.team_view(worlds).cpu().numpy(), "team")
    assert_same(numpy_core.state_dict(), torch_core.state_dict(), "state_dict")
    torch_core.reset([1, 4])  # a reset after the blocks: the generators settle where the numpy core's are
    numpy_core.reset([1, 4])
    assert_same(numpy_core.state_dict(), torch_core.state_dict(), "after reset")


@pytest.mark.parametrize("device", DEVICES)
def test_states_move_between_the_cores_mid_episode(device: str) -> None:
    """A state saved by either env loads into the other and both go on identically (resume's use)."""
    numpy_env, torch_env = pair_of_envs("coverage", {}, False, device, n_worlds=6)
    rng = np.random.default_rng(4)
    numpy_env.reset()
    for _ in range(25):
        numpy_env.step(rng.integers(0, 5, (6, numpy_env.n_agents)))
    torch_env.load_state_dict(numpy_env.state_dict())  # numpy -> torch, blocks not drawn yet
    later = rng.integers(0, 5, (40, 6, numpy_env.n_agents))
    for actions in later[:20]:
        assert_same(numpy_env.step(actions), torch_env.step(actions), "numpy -> torch")
    back, _ = pair_of_envs("coverage", {}, False, device, n_worlds=6, seed=99)
    back.load_state_dict(torch_env.state_dict())  # torch -> numpy, mid-block (contest draws in use)
    for actions in later[20:]:
        assert_same(back.step(actions), torch_env.step(actions), "torch -> numpy")
    # sb3_advcomm.resume's capture of a wrapped torch env restores it exactly
    monitored = VecMonitor(torch_env)
    saved = vec_env_state(monitored)

    def play() -> list:
        steps = [monitored.step(actions) for actions in later[:10]]
        for *_, infos in steps:
            for info in infos:
                info.get("episode", {}).pop("t", None)  # the monitor's clock
        return steps

    continued = play()
    load_vec_env_state(monitored, saved)
    assert_same(continued, play(), "resume")


@pytest.mark.parametrize("device", DEVICES)
def test_injected_layouts_and_rendering_match(device: str) -> None:
    numpy_env, torch_env = pair_of_envs("path_planning", {}, False, device, n_worlds=3)
    assert_same(numpy_env.reset(), torch_env.reset(), "reset")
    layout = numpy_env.env_method("layout", indices=[2])[0]  # world 2's layout, injected into world 0
    for env in (numpy_env, torch_env):
        env.set_options([layout, None, None])
    assert_same(numpy_env.reset(), torch_env.reset(), "reset with options")
    assert_same(numpy_env.env_method("layout", indices=[0]), torch_env.env_method("layout", indices=[0]), "layout")
    assert_same(numpy_env.env_method("render"), torch_env.env_method("render"), "render")
    assert_same(list(numpy_env.get_images()), list(torch_env.get_images()), "images")


def test_both_bottleneck_methods_give_the_numpy_links() -> None:
    """The GPU's min-max products and the CPU's Prim give comms.adjacency's links (growth, masks, one agent)."""
    rng = np.random.default_rng(8)
    for n_agents, inactive in ((6, ()), (16, (0, 5)), (3, (0, 1)), (2, ())):
        config = TaskConfig.make(
            "path_planning", n_cooperative=n_agents - 1, world_size=12, comm_range=2.5, inactive_agents=inactive
        )
        core = TorchGridWorlds(config, 64, seeds=range(64))
        core.positions = torch.as_tensor(rng.integers(0, 12, (64, n_agents, 2)))
        participating = np.broadcast_to(config.communicating, (64, n_agents))
        expected = comms.adjacency(core.positions.numpy(), participating, config.comm_range, True)
        for method in ("_bottleneck_by_prim", "_bottleneck_by_products"):
            core._bottleneck = getattr(core, method)
            assert_same(expected, core.adjacency().numpy(), method)


def test_bad_devices_and_actions_are_refused_with_the_allowed_values() -> None:
    allowed = r"device must be .*'cpu', 'cuda', 'cuda:<index>' or 'auto'.*did you mean 'cuda'"
    with pytest.raises(ValueError, match=allowed):
        sb3_advcomm.make_vec_env("AdvComm/CoverageMini-v0", 2, device="cdua")
    with pytest.raises(ValueError, match="device must be"):
        sb3_advcomm.make_vec_env("AdvComm/CoverageMini-v0", 2, device=3)
    with pytest.raises(ValueError, match="device must be"):
        sb3_advcomm.make_vec_env("AdvComm/CoverageMini-v0", 2, device="meta")
    with pytest.raises(ValueError, match="device must be"):  # make_config checks it too (evaluation's path)
        make_config("AdvComm/CoverageMini-v0", device="gpu")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match=r"device 'cuda' is not available"):
            sb3_advcomm.make_vec_env("AdvComm/CoverageMini-v0", 2, device="cuda")
    assert check_device("auto") == torch.device("cuda" if torch.cuda.is_available() else "cpu")
    numpy_env, torch_env = pair_of_envs("coverage", {}, False, "cpu", n_worlds=2)
    numpy_env.reset()
    torch_env.reset()
    for bad in (np.full((2, 4), 7), np.zeros((3, 4), dtype=np.int64), np.full((2, 4), 0.5)):
        with pytest.raises(ValueError) as expected:
            numpy_env.step(bad)
        with pytest.raises(ValueError) as got:
            torch_env.step(bad)
        assert str(expected.value) == str(got.value)
    with pytest.raises(ValueError, match=r"must lie in 0\.\.4"):
        torch_env.step_tensors(torch.full((2, 4), 5))
    with pytest.raises(ValueError, match=r"integers of shape \(2, 4\)"):
        torch_env.step_tensors(torch.zeros((2, 3), dtype=torch.int64), check=False)


def test_device_reaches_the_env_through_env_kwargs_and_not_the_task_config() -> None:
    """A ``device`` in a run's env_kwargs (the zoo's yml / --env-kwargs) builds the torch env; the evaluation's
    condition keywords keep it and the task settings never see it."""
    kwargs = condition_kwargs("comms_off", {"device": "cpu", "inactive_agents": [0]}, "AdvComm/CoverageMini-v0")
    assert kwargs["device"] == "cpu"
    env = sb3_advcomm.make_vec_env("AdvComm/CoverageMini-v0", 2, seed=0, **kwargs)
    assert isinstance(env.venv, TorchAdvCommVecEnv) and env.device == torch.device("cpu")  # through VecMonitor
    assert make_config("AdvComm/CoverageMini-v0", **kwargs) == make_config(
        "AdvComm/CoverageMini-v0", **{k: v for k, v in kwargs.items() if k != "device"}
    )
    assert isinstance(sb3_advcomm.make_vec_env("AdvComm/CoverageMini-v0", 2, device=None), VecMonitor)


ZOO_ENTRY = {
    "policy": "AdvCommPolicy",
    "n_envs": 2,
    "n_steps": 16,
    "batch_size": 16,
    "n_epochs": 1,
    "learning_rate": 0.001,
    "policy_kwargs": {
        "gnn_features": 8,
        "cnn_filters": [[4, 2, 2]],
        "critic_cnn_filters": [[4, 2, 2]],
        "actor_hidden": [8],
        "critic_hidden": [8],
    },
    "env_kwargs": {},
    "phases": {"cooperative": {"n_timesteps": 32, "env_kwargs": {"inactive_agents": [0]}}},
}


def _zoo_train(tmp_path, device: str) -> list[str]:
    pytest.importorskip("rl_zoo3", reason="the zoo's extra is not installed")
    import yaml

    from zoo.train import main as train_main

    conf = tmp_path / "tiny.yml"
    conf.write_text(yaml.safe_dump({"AdvComm/CoverageMini-v0": ZOO_ENTRY}))
    logs = tmp_path / "logs"
    argv = ["--env", "AdvComm/CoverageMini-v0", "--conf-file", str(conf), "-f", str(logs), "--seed", "1"]
    train_main([*argv, "--eval-freq", "-1", "--num-threads", "1", "--env-kwargs", f"device:'{device}'"])
    return sorted(path.name for path in logs.rglob("*"))


def test_zoo_train_refuses_a_bad_env_device_in_one_line_before_writing(tmp_path, capsys) -> None:
    with pytest.raises(SystemExit) as stopped:
        _zoo_train(tmp_path, "cdua")
    assert stopped.value.code == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: --env-kwargs") and "did you mean 'cuda'" in lines[0]
    assert not (tmp_path / "logs").exists()


def test_zoo_train_runs_on_the_torch_env(tmp_path) -> None:
    import yaml

    files = _zoo_train(tmp_path, "cpu")
    assert "AdvComm-CoverageMini-v0.zip" in files, files
    (args_file,) = (tmp_path / "logs").rglob("args.yml")
    recorded = dict(yaml.load(args_file.read_text(), Loader=yaml.UnsafeLoader))
    assert recorded["env_kwargs"]["device"] == "cpu" and recorded["eval_env_kwargs"]["device"] == "cpu"
