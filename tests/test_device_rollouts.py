"""The device-resident rollout (``sb3_advcomm.device_rollouts``, issue 44 item 2) trains bit for bit as the host
loop on a CPU: the grid worlds on torch (``make_vec_env(..., device="cpu")``) through the device loop against
the numpy grid worlds through the host loop, and VMAS through either face of ``VmasVecEnv``, from the same
seeds: parameters, optimizer state, the rollout buffer, episode records, the ``VecMonitor``'s counters and
the logs, in every phase (freezing included), both recipes, both threat models, with the truncation
bootstrap; through save/load between phases, a callback that stops training inside a rollout, and an
exact resume. Also: the maths both buffers share (GAE) against SB3's numpy loop, the torch twins of the
reductions against their numpy originals, which envs take which loop, and the benchmark's smoke run."""

from __future__ import annotations

import csv
import importlib.util
import io
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import VecMonitor, VecNormalize

import sb3_advcomm
import sb3_advcomm.resume
from sb3_advcomm.buffers import MultiAgentRolloutBuffer, credited_advantages, per_agent_gae
from sb3_advcomm.defences import MessageDropout
from sb3_advcomm.device_buffers import DeviceRolloutBuffer, credited_advantages_torch
from sb3_advcomm.device_rollouts import (
    collect_rollouts_on_device,
    device_env,
    learning_rewards_torch,
    release_rewards_torch,
    uses_device_rollouts,
)
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.resume import ResumableCheckpoint
from sb3_advcomm.roles import COOPERATIVE, PHASES, SELF_INTERESTED
from sb3_advcomm.threats import learning_rewards, release_rewards

GRID = "AdvComm/CoverageMini-v0"
VMAS = "AdvComm/VMAS-Dispersion-v0"
#: Six-step episodes: every one is cut by the time limit (coverage's idle limit is 10), so truncation
#: bootstraps run, and the numpy and torch cores must agree on the terminal observations.
GRID_KWARGS = {"max_steps": 6}
VMAS_KWARGS = {"max_steps": 5}
TINY = dict(
    gnn_features=8, cnn_filters=[(4, 2, 2)], critic_cnn_filters=[(4, 2, 2)], actor_hidden=[8], critic_hidden=[8]
)
TINY_VECTOR = dict(gnn_features=8, actor_hidden=[8], critic_hidden=[8])
SETTINGS = dict(n_steps=8, batch_size=16, n_epochs=2, learning_rate=1e-2, gamma=0.9, ent_coef=0.01, seed=0)


@pytest.fixture(autouse=True)
def one_thread():
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


def make_env(env_id: str, device: str | None, phase: str = COOPERATIVE, n_envs: int = 4, **kwargs):
    """The cooperative phase leaves the self-interested slot (agent 0) inactive."""
    env_kwargs = dict(GRID_KWARGS if env_id != VMAS else VMAS_KWARGS, **kwargs)
    env_kwargs["inactive_agents"] = [0] if phase == COOPERATIVE else []
    if device is not None:
        env_kwargs["device"] = device
    return sb3_advcomm.make_vec_env(env_id, n_envs, seed=0, **env_kwargs)


def make_model(env, device_rollouts: bool = True, **kwargs) -> MultiAgentPPO:
    policy_kwargs = dict(TINY_VECTOR if _is_vmas(env) else TINY)
    if "defence" in kwargs:
        policy_kwargs["defence"] = kwargs.pop("defence")
    settings = {**SETTINGS, **kwargs}
    model = MultiAgentPPO("AdvCommPolicy", env, policy_kwargs=policy_kwargs, **settings, _init_setup_model=False)
    model.device_rollouts = device_rollouts
    model._setup_model()
    return model


def _is_vmas(env) -> bool:
    base = env.venv if isinstance(env, VecMonitor) else env
    return type(base).__name__ == "VmasVecEnv"


def pair(env_id: str, phase: str = COOPERATIVE, **kwargs) -> tuple[Callable[[], MultiAgentPPO], ...]:
    """Builders of the (host, device) models of the same settings: the grid's numpy env and its torch env on
    the cpu; VMAS's numpy face and its tensor face. Build each just before it learns: building seeds torch's
    global generator, which the rollout draws from."""

    def host() -> MultiAgentPPO:
        model = make_model(make_env(env_id, None, phase), device_rollouts=env_id != VMAS, phase=phase, **kwargs)
        assert not uses_device_rollouts(model) and type(model.rollout_buffer) is MultiAgentRolloutBuffer
        return model

    def device() -> MultiAgentPPO:
        model = make_model(make_env(env_id, "cpu", phase), phase=phase, **kwargs)
        assert uses_device_rollouts(model) and type(model.rollout_buffer) is DeviceRolloutBuffer
        return model

    return host, device


def learn_logged(model: MultiAgentPPO, folder: Path, steps: int = 64, **kwargs) -> list[dict[str, str]]:
    """``learn`` with a csv logger; the rows without the clock's columns."""
    model.set_logger(configure(str(folder), ["csv"]))
    model.learn(steps, **kwargs)
    with open(folder / "progress.csv") as handle:
        return [{k: v for k, v in row.items() if not k.startswith("time/")} for row in csv.DictReader(handle)]


BUFFER_FIELDS = ("rewards", "values", "returns", "advantages", "credited_advantages", "active", "actions")
BUFFER_FIELDS += ("log_probs", "logits", "episode_starts")


def digest(model: MultiAgentPPO) -> dict[str, object]:
    """Everything training produced that either path keeps."""
    state = model.policy.optimizer.state_dict()
    buffer = model.rollout_buffer
    monitor = model.env if isinstance(model.env, VecMonitor) else None
    # a rollout a callback stopped: the steps it stored (the device buffer does not zero what is left)
    filled = slice(None) if buffer.generator_ready else slice(buffer.pos)
    return {
        "params": {k: v.detach().clone() for k, v in model.policy.state_dict().items()},
        "moments": {k: {n: v.clone() for n, v in s.items()} for k, s in state["state"].items()},
        "buffer": {name: np.array(getattr(buffer, name)[filled]) for name in BUFFER_FIELDS},
        "buffer_obs": {key: np.array(value[filled]) for key, value in buffer.observations.items()},
        "buffer_pos": (buffer.pos, buffer.full, buffer.generator_ready),
        "value_agents": buffer.value_agents.copy(),
        "last_obs": {key: np.array(value) for key, value in model._last_obs.items()},
        "last_episode_starts": np.array(model._last_episode_starts),
        "ep_returns": model._ep_returns.copy(),
        "ep_lengths": model._ep_lengths.copy(),
        "role_episodes": {role: list(episodes) for role, episodes in model._role_ep_info.items()},
        "ep_info": [(e["r"], e["l"]) for e in model.ep_info_buffer],
        "monitor": None
        if monitor is None
        else (monitor.episode_returns.copy(), monitor.episode_lengths.copy(), monitor.episode_count),
        "counters": (model.num_timesteps, model._n_updates, model.kl_coef_current),
    }


def same(a, b) -> bool:
    """Equal bit for bit (tensors and arrays: dtype, shape and bytes)."""
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, th.Tensor):
        return isinstance(b, th.Tensor) and same(a.numpy(), b.numpy())
    if isinstance(a, np.ndarray):
        b = np.asarray(b)
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    return type(a) is type(b) and a == b


def differences(a: dict, b: dict) -> list[str]:
    return [key for key in a if not same(a[key], b[key])]


# ---------------------------------------------------------------------------------------- shared maths
def numpy_gae(rewards, values, episode_starts, last_values, dones, gamma, gae_lambda) -> np.ndarray:
    """SB3's GAE loop per agent, as MultiAgentRolloutBuffer ran it before the shared function."""
    advantages = np.zeros_like(rewards)
    last_gae = np.zeros(last_values.shape, dtype=np.float32)
    for step in reversed(range(rewards.shape[0])):
        if step == rewards.shape[0] - 1:
            next_non_terminal = 1.0 - np.asarray(dones, dtype=np.float32)
            next_values = last_values
        else:
            next_non_terminal = 1.0 - episode_starts[step + 1]
            next_values = values[step + 1]
        next_non_terminal = next_non_terminal[:, None]
        delta = rewards[step] + gamma * next_values * next_non_terminal - values[step]
        last_gae = delta + gamma * gae_lambda * next_non_terminal * last_gae
        advantages[step] = last_gae
    return advantages


@pytest.mark.parametrize("seed", range(4))
def test_the_shared_gae_is_the_numpy_loop_bit_for_bit(seed: int) -> None:
    rng = np.random.default_rng(seed)
    steps, envs, agents = 7, 5, 4  # CoverageMini has 4 agents (the buffers below)
    rewards = (rng.standard_normal((steps, envs, agents)) * 10 ** rng.uniform(-3, 3)).astype(np.float32)
    values = rng.standard_normal((steps, envs, agents)).astype(np.float32)
    starts = (rng.random((steps, envs)) < 0.3).astype(np.float32)
    last_values = rng.standard_normal((envs, agents)).astype(np.float32)
    dones = rng.random(envs) < 0.5
    gamma, gae_lambda = float(rng.uniform(0.8, 1.0)), float(rng.uniform(0.8, 1.0))
    expected = numpy_gae(rewards, values, starts, last_values, dones, gamma, gae_lambda)
    out = th.zeros(rewards.shape)
    per_agent_gae(
        *(th.from_numpy(x) for x in (rewards, values, starts, last_values)),
        th.from_numpy(dones),
        gamma,
        gae_lambda,
        out=out,
    )
    assert same(out.numpy(), expected)
    # and through both buffers
    space = sb3_advcomm.make_vec_env(GRID, 1, seed=0, monitor=False)
    for cls in (MultiAgentRolloutBuffer, DeviceRolloutBuffer):
        buffer = cls(steps, space.observation_space, space.action_space, "cpu", gae_lambda, gamma, envs)
        target = buffer.tensors if cls is DeviceRolloutBuffer else buffer.__dict__
        for name, value in (("rewards", rewards), ("values", values), ("episode_starts", starts)):
            target[name][...] = th.from_numpy(value) if cls is DeviceRolloutBuffer else value
        buffer.compute_returns_and_advantage(th.from_numpy(last_values), dones)
        assert same(np.asarray(buffer.advantages), expected), cls.__name__
        assert same(np.asarray(buffer.returns), expected + values), cls.__name__


@pytest.mark.parametrize("normalization", ["none", "batch", "scale"])
def test_the_torch_credit_agrees_with_numpys_to_float32_rounding(normalization: str) -> None:
    """The credit on a non-CPU device (torch's summation order): the host's numbers to float32 rounding."""
    rng = np.random.default_rng(1)
    advantages = rng.standard_normal((16, 8, 4)).astype(np.float32)
    active = (rng.random((16, 8, 4)) > 0.25).astype(np.float32)
    weights = (rng.random((4, 4)) > 0.5).astype(np.float32)
    every = np.ones(4, dtype=bool)
    for every_agent in (False, True):
        expected = credited_advantages(advantages, active, every, weights, normalization, every_agent)
        got = credited_advantages_torch(
            th.from_numpy(advantages), th.from_numpy(active), every, weights, normalization, every_agent
        )
        np.testing.assert_allclose(got.numpy(), expected, rtol=1e-5, atol=1e-6)
        assert got.dtype == th.float32
    with pytest.raises(ValueError, match="whose critics did not run"):
        credited_advantages_torch(th.from_numpy(advantages), th.from_numpy(active), ~every, weights)


@pytest.mark.parametrize("phase", PHASES)
def test_the_torch_threat_models_agree_with_numpys(phase: str) -> None:
    rng = np.random.default_rng(2)
    rewards = rng.standard_normal((32, 5)).astype(np.float32)
    active = (rng.random((32, 5)) > 0.2).astype(np.float32)
    for threat, summed in (("self_interested", "team"), ("malicious", "team"), ("malicious", "all")):
        for k in (0, 1, 2):
            expected = learning_rewards(threat, rewards, active, k, summed)
            got = learning_rewards_torch(threat, th.from_numpy(rewards), th.from_numpy(active), k, summed)
            np.testing.assert_allclose(got.numpy(), expected, rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(
                release_rewards_torch(phase, got, th.from_numpy(active), k).numpy(),
                release_rewards(phase, expected, active, k),
                rtol=1e-6,
                atol=1e-6,
            )


# ---------------------------------------------------------------------------------------- which loop
def test_which_envs_take_the_device_loop() -> None:
    torch_env, numpy_env = make_env(GRID, "cpu"), make_env(GRID, None)
    assert device_env(torch_env, "cpu") == (torch_env.venv, torch_env)
    assert device_env(torch_env.venv, th.device("cpu")) == (torch_env.venv, None)
    assert device_env(numpy_env, "cpu") is None  # numpy: the host loop
    assert device_env(VecNormalize(torch_env), "cpu") is None  # a wrapper that changes what the learner sees
    assert device_env(VecMonitor(torch_env), "cpu") is None  # two monitors
    assert device_env(VecMonitor(torch_env.venv, info_keywords=("agent_rewards",)), "cpu") is None
    if th.cuda.is_available():
        assert device_env(torch_env, "cuda") is None  # another device than the env's
    vmas = make_env(VMAS, None)
    assert device_env(vmas, "cpu") == (vmas.venv, vmas)
    model = make_model(torch_env, device_rollouts=False)
    assert not uses_device_rollouts(model) and type(model.rollout_buffer) is MultiAgentRolloutBuffer
    model.device_rollouts = True
    assert uses_device_rollouts(model)
    model.learn(32)  # the loop swaps in the buffer it fills
    assert type(model.rollout_buffer) is DeviceRolloutBuffer
    model.set_env(make_env(GRID, None))
    model.learn(32, reset_num_timesteps=False)  # and back to the host loop on a numpy env
    assert type(model.rollout_buffer) is MultiAgentRolloutBuffer
    with pytest.raises(ValueError, match="needs an env with step_tensors"):
        collect_rollouts_on_device(model, model.env, None, DeviceRolloutBuffer(8, *spaces(model)), 8)
    model.set_env(make_env(GRID, "cpu"))
    model.device_rollouts = False  # an instance setting, not saved: a loaded model takes the device loop
    assert "device_rollouts" in model._excluded_save_params()
    buffer = io.BytesIO()
    model.save(buffer)
    buffer.seek(0)
    loaded = MultiAgentPPO.load(buffer, env=make_env(GRID, "cpu"))
    assert loaded.device_rollouts and type(loaded.rollout_buffer) is DeviceRolloutBuffer


def spaces(model: MultiAgentPPO):
    return model.observation_space, model.action_space


# ---------------------------------------------------------------------------------------- equality
CASES = [
    (GRID, COOPERATIVE, {}),  # the self-interested slot inactive; the default recipe bootstraps truncations
    (GRID, SELF_INTERESTED, {}),
    (GRID, "re_adapt", {}),
    (GRID, COOPERATIVE, {"recipe": "paper"}),
    (GRID, SELF_INTERESTED, {"recipe": "paper"}),
    (GRID, COOPERATIVE, {"recipe": "release"}),  # the slot trained, rewards rewritten, batch standardisation
    (GRID, SELF_INTERESTED, {"recipe": "release"}),
    (GRID, "re_adapt", {"recipe": "release"}),
    (GRID, SELF_INTERESTED, {"threat_model": "malicious"}),  # minus the team's reward
    (GRID, SELF_INTERESTED, {"threat_model": "malicious", "recipe": "release"}),  # minus everyone's
    (GRID, COOPERATIVE, {"clip_rewards": True}),
    (GRID, COOPERATIVE, {"defence": MessageDropout(0.3)}),  # links dropped per step (on the host, from torch's draws)
    ("AdvComm/PathPlanningMini-v0", COOPERATIVE, {}),  # the other world kind (finished worlds from host counters)
    (VMAS, COOPERATIVE, {}),
    (VMAS, SELF_INTERESTED, {"threat_model": "malicious"}),
    (VMAS, "re_adapt", {"recipe": "release"}),
]


@pytest.mark.parametrize(("env_id", "phase", "kwargs"), CASES)
def test_the_device_loop_trains_bit_for_bit_as_the_host_loop(tmp_path, env_id, phase, kwargs) -> None:
    build_host, build_device = pair(env_id, phase, **kwargs)
    host = build_host()
    host_log = learn_logged(host, tmp_path / "host")
    device = build_device()
    device_log = learn_logged(device, tmp_path / "device")
    a, b = digest(host), digest(device)
    assert differences(a, b) == []
    assert host_log == device_log and len(host_log) == 2
    assert a["ep_info"], "episodes ended, so the episode records were compared"


@pytest.mark.parametrize("kwargs", [{"recipe": "release"}, {"threat_model": "malicious", "phase": SELF_INTERESTED}])
def test_the_torch_twins_the_loop_runs_on_a_gpu_train_as_the_host_loop_to_rounding(monkeypatch, kwargs) -> None:
    """With the CPU's numpy shortcut off (what runs on any other device: torch's reductions, host copies of the
    logged arrays), the first rollout is the host's exactly and the learned parameters agree to rounding."""
    phase = kwargs.pop("phase", COOPERATIVE)
    build_host, build_device = pair(GRID, phase, **kwargs)
    host = build_host()
    host.learn(32)
    first = digest(host)
    host.learn(32, reset_num_timesteps=False)
    monkeypatch.setattr("sb3_advcomm.device_buffers.on_host", lambda tensor: False)
    monkeypatch.setattr("sb3_advcomm.device_rollouts.on_host", lambda tensor: False)
    device = build_device()
    device.learn(32)
    assert same(first["buffer"]["rewards"], digest(device)["buffer"]["rewards"])
    assert same(first["buffer_obs"], digest(device)["buffer_obs"])
    np.testing.assert_allclose(
        digest(device)["buffer"]["credited_advantages"], first["buffer"]["credited_advantages"], rtol=1e-5, atol=1e-6
    )
    device.learn(32, reset_num_timesteps=False)
    for name, value in host.policy.state_dict().items():
        np.testing.assert_allclose(device.policy.state_dict()[name].numpy(), value.numpy(), rtol=1e-4, atol=1e-6)
    assert digest(device)["role_episodes"] == digest(host)["role_episodes"]


def test_an_env_without_a_monitor_trains_alike_and_records_no_sb3_episodes() -> None:
    digests = []
    for device in (None, "cpu"):
        model = make_model(make_env(GRID, device, monitor=False))
        assert uses_device_rollouts(model) == (device is not None)
        model.learn(64)
        digests.append(digest(model))
    assert differences(*digests) == []
    assert digests[0]["ep_info"] == [] and digests[0]["role_episodes"][COOPERATIVE]


def test_the_truncation_bootstrap_runs_on_the_device() -> None:
    """One rollout (no update yet, so the same actions) with and without the bootstrap: the learning rewards
    differ at the cut steps only, on both paths alike."""
    rewards = {}
    for bootstrap in (True, False):
        recipe = {"base": "default", "bootstrap_truncated": bootstrap}
        got = []
        for build in pair(GRID, recipe=recipe):
            model = build()
            model.learn(32)
            got.append(np.array(model.rollout_buffer.rewards))
        assert same(*got)
        rewards[bootstrap] = got[1]
    cut = (rewards[True] != rewards[False]).any(axis=1)  # per joint sample
    assert 0 < cut.sum() < cut.size  # gamma * V(terminal observation) added where the time limit cut


def test_three_phases_through_save_and_load_freeze_and_train_alike(tmp_path) -> None:
    """Phase 1, then each next phase loaded from the last one's file (as the zoo runs them), on both paths:
    the frozen role's parameters do not move on the device path, and every phase ends bit for bit alike."""
    results = {}
    for name in ("host", "device"):
        model = make_model(make_env(GRID, "cpu" if name == "device" else None))
        digests = []
        for index, phase in enumerate(PHASES):
            if index:
                buffer = io.BytesIO()
                model.save(buffer)
                buffer.seek(0)
                env = make_env(GRID, "cpu" if name == "device" else None, phase)
                model = MultiAgentPPO.load(buffer, env=env, phase=phase)
                model.set_random_seed(0)
            frozen = [p.detach().clone() for p in model.policy.parameters() if not p.requires_grad]
            model.learn(64)
            after = [p.detach() for p in model.policy.parameters() if not p.requires_grad]
            assert frozen and all(th.equal(x, y) for x, y in zip(frozen, after, strict=True)), (name, phase)
            assert uses_device_rollouts(model) == (name == "device")
            digests.append(digest(model))
        results[name] = digests
    for phase, a, b in zip(PHASES, results["host"], results["device"], strict=True):
        assert differences(a, b) == [], phase


class StopAt(BaseCallback):
    """Stops training at the ``at``-th step (inside the second rollout)."""

    def __init__(self, at: int) -> None:
        super().__init__()
        self.at = at

    def _on_step(self) -> bool:
        return self.n_calls < self.at


def test_a_callback_that_stops_inside_a_rollout_leaves_the_same_state() -> None:
    digests = []
    for build in pair(GRID):
        model = build()
        model.learn(64, callback=StopAt(11))
        assert model.num_timesteps == 44
        digests.append(digest(model))
    assert differences(*digests) == []


class RecordInfos(BaseCallback):
    """Every step's infos (as dicts) and dones, as callbacks read them."""

    def __init__(self) -> None:
        super().__init__()
        self.infos: list[list[dict]] = []
        self.dones: list[np.ndarray] = []

    def _on_step(self) -> bool:
        self.infos.append([dict(info) for info in self.locals["infos"]])
        self.dones.append(th.as_tensor(self.locals["dones"]).numpy().copy())
        assert self.locals["self"] is self.model
        return True


def test_callbacks_read_the_host_loops_infos() -> None:
    """``locals["infos"]`` is SB3's list of per-world dicts on both loops (built on the device loop when read)."""
    records = []
    for build in pair(GRID):
        recorder = RecordInfos()
        build().learn(32, callback=recorder)
        records.append(recorder)
    host, device = records
    assert same(host.dones, device.dones) and any(d.any() for d in host.dones)
    assert len(host.infos) == len(device.infos) == 8
    for step_host, step_device in zip(host.infos, device.infos, strict=True):
        for a, b in zip(step_host, step_device, strict=True):
            a_episode, b_episode = a.pop("episode", None), b.pop("episode", None)
            assert same(a, b)
            assert (a_episode is None) == (b_episode is None)
            if a_episode is not None:
                assert (a_episode["r"], a_episode["l"]) == (b_episode["r"], b_episode["l"])  # "t": the clock


# ---------------------------------------------------------------------------------------- resume
def test_a_device_run_resumes_bit_for_bit(tmp_path) -> None:
    reference = make_model(make_env(GRID, "cpu"))
    reference.learn(96)
    interrupted = make_model(make_env(GRID, "cpu"))
    interrupted.learn(64, callback=ResumableCheckpoint(32, tmp_path / "run", save_on_training_end=False))
    del interrupted
    model = make_model(make_env(GRID, "cpu"))
    model.learn(96, resume_from=tmp_path / "run")
    assert uses_device_rollouts(model)
    assert differences(digest(model), digest(reference)) == []


#: The grid worlds' two cores save one state format; resume counts them as one env class (the change to
#: ``sb3_advcomm.resume`` of issue 44 item 2), so a run may change loops at a checkpoint.
ONE_ENV_CLASS = hasattr(sb3_advcomm.resume, "_state_class")


@pytest.mark.skipif(not ONE_ENV_CLASS, reason="needs sb3_advcomm.resume._state_class (issue 44 item 2's resume change)")
@pytest.mark.parametrize(("first", "then"), [(None, "cpu"), ("cpu", None)])
def test_a_checkpoint_goes_on_on_the_other_loop_bit_for_bit(tmp_path, first, then) -> None:
    """Checkpointed on the host loop (numpy worlds), resumed on the device loop (torch worlds), and back."""
    reference = make_model(make_env(GRID, first))
    reference.learn(96)
    interrupted = make_model(make_env(GRID, first))
    interrupted.learn(64, callback=ResumableCheckpoint(32, tmp_path / "run", save_on_training_end=False))
    del interrupted
    model = make_model(make_env(GRID, then))
    model.learn(96, resume_from=tmp_path / "run")
    assert uses_device_rollouts(model) == (then is not None)
    assert differences(digest(model), digest(reference)) == []
    resumed = sb3_advcomm.resume.resume(tmp_path / "run", make_env(GRID, then))  # the other route
    assert uses_device_rollouts(resumed) == (then is not None)
    resumed.learn(96 - resumed.num_timesteps, reset_num_timesteps=False)
    assert same(digest(resumed)["params"], digest(reference)["params"])


# ---------------------------------------------------------------------------------------- benchmark
def test_the_benchmark_prints_both_paths_with_their_ratio_and_memory(capsys) -> None:
    path = Path(__file__).resolve().parents[1] / "benchmarks" / "device_train_throughput.py"
    spec = importlib.util.spec_from_file_location("device_train_throughput", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    argv = ["--env", GRID, "--worlds", "2", "--net", "tiny", "--n-steps", "4", "--n-epochs", "1", "--rounds", "2"]
    result = module.main([*argv, "--threads", "1"])
    assert [row["worlds"] for row in result["rows"]] == [2]
    for row in result["rows"]:
        for side in ("host", "device"):
            assert row[f"{side}_steps_per_s"] > 0 and len(row[f"{side}_seconds"]) == 2
            assert row[f"{side}_peak_mb"] >= 0 or np.isnan(row[f"{side}_peak_mb"])
        assert row["device_ratio"] > 0 and row["device_cpu_ratio"] > 0
    out = capsys.readouterr().out
    assert "| net | worlds | host env-steps/s | device env-steps/s |" in out and "device / host" in out
