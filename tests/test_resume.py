"""Exact resume (sb3_advcomm.resume): a run interrupted after a checkpoint and resumed ends bit for bit
as the uninterrupted run; half-written, corrupt and foreign checkpoints are never loaded."""

from __future__ import annotations

import hashlib
import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch as th
from comm_toys import signal_vec_env
from resume_worker import SETTINGS, SMALL_POLICY, make_env, make_model, sigkill_when
from stable_baselines3.common.callbacks import BaseCallback, StopTrainingOnNoModelImprovement
from stable_baselines3.common.logger import KVWriter, Logger
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper, VecNormalize

import sb3_advcomm.resume as resume_module
from sb3_advcomm.callbacks import RoleEvalCallback
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.resume import (
    CorruptCheckpointError,
    ResumableCheckpoint,
    find_checkpoint,
    load_vec_env_state,
    read_checkpoint,
    resume,
    save_checkpoint,
    vec_env_state,
)
from sb3_advcomm.roles import COOPERATIVE, SELF_INTERESTED

#: Logged values that depend on the clock.
CLOCK_KEYS = ("time/fps", "time/time_elapsed")


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


class RecordingWriter(KVWriter):
    """Keeps every dump as ``{key: repr(value)}`` (clock values left out)."""

    def __init__(self) -> None:
        self.dumps: list[dict[str, str]] = []

    def write(self, key_values, key_excluded, step=0) -> None:
        self.dumps.append({k: repr(v) for k, v in key_values.items() if k not in CLOCK_KEYS})

    def close(self) -> None:
        pass


def recording_logger() -> tuple[Logger, RecordingWriter]:
    writer = RecordingWriter()
    return Logger(folder=None, output_formats=[writer]), writer


def dumps_until(writer: RecordingWriter, timesteps: int) -> list[dict[str, str]]:
    return [dump for dump in writer.dumps if int(dump["time/total_timesteps"]) <= timesteps]


class EpisodeRecorder(BaseCallback):
    """``(num_timesteps, return, length)`` of every finished episode (VecMonitor's info)."""

    def __init__(self) -> None:
        super().__init__()
        self.episodes: list[tuple[int, float, int]] = []

    def _on_step(self) -> bool:
        for info in self.locals["infos"]:
            if "episode" in info:
                self.episodes.append((self.num_timesteps, float(info["episode"]["r"]), int(info["episode"]["l"])))
        return True


def role_eval(log_folder: Path) -> RoleEvalCallback:
    """Every 20 calls (40 env steps) 2 seeded episodes; ``log_folder / "evaluations.npz"``."""
    eval_env = make_env(2, seed=5, early_termination=False)
    return RoleEvalCallback(eval_env, n_eval_episodes=2, eval_freq=20, log_path=str(log_folder), verbose=0)


def same_parameters(a: MultiAgentPPO, b: MultiAgentPPO) -> bool:
    return all(th.equal(x, y) for x, y in zip(a.policy.parameters(), b.policy.parameters(), strict=True))


def assert_same_optimizer(a: MultiAgentPPO, b: MultiAgentPPO) -> None:
    sa, sb = a.policy.optimizer.state_dict(), b.policy.optimizer.state_dict()
    assert sa["param_groups"] == sb["param_groups"]
    assert sa["state"].keys() == sb["state"].keys() and sa["state"]
    for key, state in sa["state"].items():
        for name, value in state.items():
            assert th.equal(th.as_tensor(value), th.as_tensor(sb["state"][key][name])), (key, name)


def episode_list(model: MultiAgentPPO) -> list[tuple[float, int]]:
    return [(float(e["r"]), int(e["l"])) for e in model.ep_info_buffer]


# ---------------------------------------------------------------------------------------- (a) exact resume
TOTAL = 160  # 10 iterations of 16 env steps
LOG_INTERVAL = 2


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory):
    """Run A: ``TOTAL`` steps in one go, no checkpoints, with a per-role evaluation every 40 env steps."""
    folder = tmp_path_factory.mktemp("uninterrupted")
    th.set_num_threads(1)
    model = make_model()
    logger, writer = recording_logger()
    model.set_logger(logger)
    recorder = EpisodeRecorder()
    evaluation = role_eval(folder)
    model.learn(TOTAL, callback=[evaluation, recorder], log_interval=LOG_INTERVAL)
    return model, writer, recorder, evaluation, folder / "evaluations.npz"


@pytest.mark.parametrize("route", ["resume", "learn"])
def test_a_resumed_run_ends_bit_for_bit_as_the_uninterrupted_one(tmp_path, uninterrupted, route) -> None:
    reference, reference_log, reference_episodes, reference_eval, reference_npz = uninterrupted
    # Run B: checkpoints every 40 env steps (at 48 and 80: iteration 5, so the resumed run's log
    # iterations are offset by an odd count), goes on to 112 and is then thrown away.
    folder = tmp_path / "checkpoints"
    interrupted = make_model()
    logger, writer = recording_logger()
    interrupted.set_logger(logger)
    recorder = EpisodeRecorder()
    evaluation = role_eval(tmp_path)
    checkpoints = ResumableCheckpoint(40, folder, callbacks=[evaluation], save_on_training_end=False)
    interrupted.learn(112, callback=[checkpoints, evaluation, recorder], log_interval=LOG_INTERVAL)
    # Checkpointing changed nothing: B's logs up to 112 are A's.
    assert writer.dumps == dumps_until(reference_log, 112)
    assert [path.name for path in folder.iterdir()] == ["checkpoint-000002-steps-80"]
    part_log, part_episodes = dumps_until(writer, 80), [e for e in recorder.episodes if e[0] <= 80]
    del interrupted, evaluation, checkpoints

    # A fresh model object (and env, callbacks) goes on from the checkpoint at 80.
    env = make_env()
    evaluation = role_eval(tmp_path)
    checkpoints = ResumableCheckpoint(40, folder, callbacks=[evaluation])
    recorder = EpisodeRecorder()
    logger, writer = recording_logger()
    callbacks = [checkpoints, evaluation, recorder]
    if route == "resume":
        model = resume(folder, env, callback=callbacks)
        assert model.num_timesteps == 80 and evaluation.n_calls == 40
        model.set_logger(logger)
        model.learn(
            TOTAL - model.num_timesteps, callback=callbacks, reset_num_timesteps=False, log_interval=LOG_INTERVAL
        )
    else:
        model = make_model(env)
        model.set_logger(logger)
        model.learn(TOTAL, callback=callbacks, log_interval=LOG_INTERVAL, resume_from=folder)

    assert model.num_timesteps == reference.num_timesteps == TOTAL
    assert model._n_updates == reference._n_updates
    assert same_parameters(model, reference)
    assert_same_optimizer(model, reference)
    assert model.kl_coef_current == reference.kl_coef_current
    assert episode_list(model) == episode_list(reference)
    assert part_episodes + recorder.episodes == reference_episodes.episodes
    assert {r: list(v) for r, v in model._role_ep_info.items()} == {
        r: list(v) for r, v in reference._role_ep_info.items()
    }
    assert part_log + writer.dumps == reference_log.dumps
    # The evaluation history (evaluations.npz) and best-model bookkeeping go on as in run A.
    assert evaluation.evaluations_timesteps == reference_eval.evaluations_timesteps == [40, 80, 120, 160]
    assert evaluation.best_mean_reward == reference_eval.best_mean_reward
    saved, expected = np.load(tmp_path / "evaluations.npz"), np.load(reference_npz)
    assert len(expected["timesteps"]) == 4
    assert sorted(saved.files) == sorted(expected.files)
    for key in expected.files:
        np.testing.assert_array_equal(saved[key], expected[key])
    # The resumed run's checkpoints (at 128, due at 120, and at the end) replaced the one at 80.
    assert [path.name for path in folder.iterdir()] == ["checkpoint-000004-steps-160"]


def test_a_self_interested_phase_resumes_exactly_with_the_team_frozen(tmp_path) -> None:
    cooperative = make_model()
    cooperative.learn(32)
    cooperative.save(tmp_path / "team")

    def phase_two() -> MultiAgentPPO:
        return MultiAgentPPO.load(tmp_path / "team", env=make_env(), phase=SELF_INTERESTED)

    reference = phase_two()
    team = [p.detach().clone() for p in reference.policy.parameters_of(COOPERATIVE)]
    reference.learn(96)
    interrupted = phase_two()
    interrupted.learn(64, callback=ResumableCheckpoint(32, tmp_path / "si"))
    del interrupted
    model = resume(tmp_path / "si", make_env(), phase=SELF_INTERESTED)
    assert model.num_timesteps == 64 and model.self_interested_initialized
    model.learn(96 - model.num_timesteps, reset_num_timesteps=False)
    assert same_parameters(model, reference)
    assert_same_optimizer(model, reference)
    assert episode_list(model) == episode_list(reference)
    frozen = model.policy.parameters_of(COOPERATIVE)
    assert all(th.equal(a, b) for a, b in zip(team, frozen, strict=True))
    assert not any(p.requires_grad for p in frozen)
    learned = model.policy.parameters_of(SELF_INTERESTED)
    assert all(p.requires_grad for p in learned)


def test_a_dummy_vec_env_resumes_exactly_by_pickling_its_envs(tmp_path) -> None:
    def build() -> MultiAgentPPO:
        env = signal_vec_env(2, seed=0, n_self_interested=1, episode_length=3)
        return MultiAgentPPO("AdvCommPolicy", env, **SETTINGS, policy_kwargs=dict(SMALL_POLICY))

    reference = build()
    reference.learn(96)
    interrupted = build()
    interrupted.learn(48, callback=ResumableCheckpoint(32, tmp_path))
    del interrupted
    model = resume(tmp_path, signal_vec_env(2, seed=7, n_self_interested=1, episode_length=3))
    model.learn(96 - model.num_timesteps, reset_num_timesteps=False)
    assert same_parameters(model, reference)
    assert episode_list(model) == episode_list(reference)


# ---------------------------------------------------------------------------------------- (b) SIGKILL
def test_b_a_run_killed_with_sigkill_resumes_exactly(tmp_path) -> None:
    folder = tmp_path / "checkpoints"
    worker = Path(__file__).with_name("resume_worker.py")
    log = open(tmp_path / "worker.log", "wb")  # noqa: SIM115 (closed below; a pipe could fill and block)
    process = subprocess.Popen(
        [sys.executable, str(worker), str(folder), "32"],
        cwd=Path(__file__).parent.parent,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        sigkill_when(
            process,
            lambda: folder.exists() and any(p.name.startswith("checkpoint-") for p in folder.iterdir()),
            tmp_path / "worker.log",
            poll=0.02,
        )
    finally:
        log.close()
    checkpoint = read_checkpoint(folder)  # the latest complete one; a half-written one is ignored
    start = checkpoint.manifest["num_timesteps"]
    assert start > 0 and start % 16 == 0
    total = start + 32
    model = resume(folder, make_env())
    assert model.num_timesteps == start
    model.learn(total - start, reset_num_timesteps=False)
    reference = make_model()
    reference.learn(total)
    assert same_parameters(model, reference)
    assert_same_optimizer(model, reference)
    assert episode_list(model) == episode_list(reference)


# ---------------------------------------------------------------------------------------- (c) half-written
def test_c_a_half_written_checkpoint_is_ignored_and_the_last_complete_one_is_used(tmp_path, monkeypatch) -> None:
    model = make_model()
    model.learn(32, callback=ResumableCheckpoint(16, tmp_path))
    complete = find_checkpoint(tmp_path)
    assert complete.name == "checkpoint-000002-steps-32"
    expected = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(16, reset_num_timesteps=False)

    # The process "dies" after writing every file of the next checkpoint, before the rename.
    def killed(*args, **kwargs):
        raise KeyboardInterrupt("killed")

    monkeypatch.setattr(resume_module.os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(model, tmp_path)
    monkeypatch.undo()
    leftovers = [p for p in tmp_path.iterdir() if p.name.startswith(".tmp-")]
    assert len(leftovers) == 1 and (leftovers[0] / "manifest.json").exists()
    # A leftover of a write killed earlier still (no manifest, a truncated zip).
    stale = tmp_path / ".tmp-checkpoint-000009-steps-999-1"
    stale.mkdir()
    (stale / "model.zip").write_bytes((complete / "model.zip").read_bytes()[:100])

    assert find_checkpoint(tmp_path) == complete
    resumed = resume(tmp_path, make_env())
    assert resumed.num_timesteps == 32
    assert all(th.equal(a, b) for a, b in zip(expected, resumed.policy.parameters(), strict=True))
    # The next checkpoint removes the leftovers and the previous checkpoint.
    save_checkpoint(resumed, tmp_path)
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint-000003-steps-32"]


# ---------------------------------------------------------------------------------------- (d) foreign
@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("checkpoint")
    th.set_num_threads(1)
    make_model().learn(16, callback=ResumableCheckpoint(16, folder))
    return find_checkpoint(folder)


@pytest.mark.filterwarnings("ignore:You have specified a mini-batch size")
@pytest.mark.parametrize(
    ("env_kwargs", "message"),
    [
        (
            {"env_id": "AdvComm/PathPlanningMini-v0"},
            "env id differs: .*'AdvComm/Coverage-v0'.*'AdvComm/PathPlanning-v0'",
        ),
        ({"n_cooperative": 4}, "agent count differs: the checkpoint has 4 agents, the env has 5"),
        ({"max_steps": 20}, "env setting 'max_steps' differs: the checkpoint has 12, the env has 20"),
        ({"n_envs": 3}, "number of envs differs: the checkpoint has 2, the env has 3"),
    ],
)
def test_d_a_checkpoint_of_another_env_is_refused(checkpoint, env_kwargs, message) -> None:
    env_kwargs = dict(env_kwargs)
    if "env_id" in env_kwargs:
        env = sb3_make(env_kwargs.pop("env_id"))
    else:
        env = make_env(**env_kwargs)
    with pytest.raises(ValueError, match=message):
        resume(checkpoint, env)
    with pytest.raises(ValueError, match=message):
        make_model(env).learn(32, resume_from=checkpoint)


def sb3_make(env_id: str) -> VecEnv:
    import sb3_advcomm

    return sb3_advcomm.make_vec_env(env_id, 2, seed=0, world_size=8, fov=4, comm_range=4.0, max_steps=12)


@pytest.mark.parametrize(
    ("model_kwargs", "message"),
    [
        ({"phase": "re_adapt"}, "phase differs: the checkpoint has 'cooperative', this model has 're_adapt'"),
        ({"n_steps": 16}, "setting 'n_steps' differs: the checkpoint has 8, this model has 16"),
        (
            {"recipe": "release"},
            r"setting 'recipe' differs: the checkpoint has 'default' \(credit='paper'\), this model has 'release' "
            r"\(credit='local'\)",
        ),
        (
            {"recipe": {"kl_coef": 0.5}},
            r"setting 'recipe' differs: the checkpoint has 'default' \(kl_coef=0.0\), this model has "
            r"'default\+kl_coef=0.5' \(kl_coef=0.5\)",
        ),
        ({"learning_rate": 3e-4}, "setting 'learning_rate' differs"),
        (
            {"policy_kwargs": {**SMALL_POLICY, "gnn_features": 16}},
            "policy setting 'gnn_features' differs: the checkpoint has 8, this model has 16",
        ),
    ],
)
def test_d_a_model_with_other_settings_refuses_the_checkpoint(checkpoint, model_kwargs, message) -> None:
    model = make_model(**model_kwargs)
    before = [p.detach().clone() for p in model.policy.parameters()]
    with pytest.raises(ValueError, match=message):
        model.learn(32, resume_from=checkpoint)
    assert model.num_timesteps == 0 and all(
        th.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True)
    )


def test_d_resume_checks_the_settings_it_is_asked_to(checkpoint) -> None:
    with pytest.raises(ValueError, match="phase differs: the checkpoint has 'cooperative', you asked for 're_adapt'"):
        resume(checkpoint, make_env(), phase="re_adapt")
    with pytest.raises(ValueError, match="n_steps differs: the checkpoint has 8, you asked for 16"):
        resume(checkpoint, make_env(), n_steps=16)
    with pytest.raises(ValueError, match=r"unknown setting\(s\) \['colour'\]"):
        resume(checkpoint, make_env(), colour="blue")
    with pytest.raises(ValueError, match=r"recipe' differs: the checkpoint has 'default' .* you asked for 'paper'"):
        resume(checkpoint, make_env(), recipe="paper")
    assert resume(checkpoint, make_env(), phase="cooperative", n_steps=8, recipe="default").num_timesteps == 16


def old_config(config: dict) -> dict:
    """``config`` (today's :func:`algorithm_config`) as a checkpoint written before issue 42 held it: the
    recipe a name and one setting per piece (None: the recipe's), the defences and architecture flat."""
    old = {key: value for key, value in config.items() if key != "recipe"}
    old.update(dict.fromkeys(resume_module.LEGACY_PIECES, None), vf_coef=None, max_grad_norm=None)
    old.update(recipe="paper", self_interested_init="copy_actor", self_interested_init_noise=0.0)
    policy = {key: value for key, value in config["policy"].items() if key != "defence"}
    policy.update(robust_aggregation="None", message_dropout="0.0", ablation_subset="None", ablation_samples="None")
    policy.update(filter_bias="True", self_interested_sender_map="True")
    return {**old, "policy": policy}


def test_d_a_checkpoint_of_before_the_recipe_object_is_compared_piece_by_piece() -> None:
    """A run killed before issue 42 (its settings: the recipe ``"paper"``, the old default, plus None
    pieces) resumes under today's ``"default"``, and a piece that differs is named."""
    model = make_model()
    config = resume_module.algorithm_config(model)
    assert config["recipe"]["base"] == "default" and "defence" in config["policy"] and "recipe" not in config["policy"]
    resume_module._compare_config(old_config(config), config, "this model has")  # the same run
    other = resume_module.algorithm_config(make_model(recipe={"credit": "local"}))
    with pytest.raises(ValueError, match=r"setting 'recipe' differs: the checkpoint has 'default' \(credit='paper'\)"):
        resume_module._compare_config(old_config(config), other, "this model has")
    unmapped = {**old_config(config), "recipe": "rllib"}
    with pytest.raises(ValueError, match=r"saved with recipe 'rllib'"):
        resume_module._compare_config(unmapped, config, "this model has")


class Passthrough(VecEnvWrapper):
    """A wrapper the checkpoints know nothing about."""

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        return self.venv.step_wait()


class Opaque(VecEnv):
    """A VecEnv without state methods that is not a DummyVecEnv (as a SubprocVecEnv)."""

    def reset(self):
        raise NotImplementedError

    step_async = step_wait = close = set_attr = env_method = reset

    def get_attr(self, attr_name, indices=None):
        return [None] * self.num_envs

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False] * self.num_envs


def test_d_an_env_whose_state_cannot_be_captured_is_a_clear_error(tmp_path) -> None:
    model = make_model(Passthrough(make_env()))
    with pytest.raises(ValueError, match=r"cannot capture the state of the VecEnv wrapper .*Passthrough"):
        model.learn(32, callback=ResumableCheckpoint(16, tmp_path))
    assert not any(p.name.startswith("checkpoint-") for p in tmp_path.iterdir())

    env = make_env()
    with pytest.raises(ValueError, match=r"cannot capture the state of .*Opaque.*not a DummyVecEnv"):
        vec_env_state(Opaque(2, env.observation_space, env.action_space))
    with pytest.raises(TypeError, match="EpisodeRecorder has no state_dict"):
        ResumableCheckpoint(16, tmp_path, callbacks=[EpisodeRecorder()])


# ---------------------------------------------------------------------------------------- (e) corrupt
def copy_of(checkpoint: Path, tmp_path: Path, name: str) -> Path:
    target = tmp_path / name / checkpoint.name
    shutil.copytree(checkpoint, target)
    return target


def test_e_a_truncated_or_corrupt_checkpoint_is_a_clear_error(checkpoint, tmp_path) -> None:
    truncated = copy_of(checkpoint, tmp_path, "truncated")
    data = (truncated / "state.pkl").read_bytes()
    (truncated / "state.pkl").write_bytes(data[: len(data) // 2])
    with pytest.raises(CorruptCheckpointError, match=r"state.pkl is truncated .* bytes, the manifest says"):
        resume(truncated.parent, make_env())

    flipped = copy_of(checkpoint, tmp_path, "flipped")
    data = bytearray((flipped / "model.zip").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (flipped / "model.zip").write_bytes(bytes(data))
    with pytest.raises(CorruptCheckpointError, match=r"model.zip is corrupt: its SHA-256 differs"):
        resume(flipped, make_env())
    with pytest.raises(CorruptCheckpointError, match=r"model.zip is corrupt"):
        make_model().learn(32, resume_from=flipped)

    missing = copy_of(checkpoint, tmp_path, "missing")
    (missing / "model.zip").unlink()
    with pytest.raises(CorruptCheckpointError, match=r"model.zip is missing"):
        resume(missing, make_env())

    no_manifest = copy_of(checkpoint, tmp_path, "no_manifest")
    (no_manifest / "manifest.json").unlink()
    with pytest.raises(CorruptCheckpointError, match=r"it has no manifest.json"):
        resume(no_manifest, make_env())

    garbled = copy_of(checkpoint, tmp_path, "garbled")
    (garbled / "manifest.json").write_text('{"files": ')
    with pytest.raises(CorruptCheckpointError, match="not a readable checkpoint manifest"):
        resume(garbled, make_env())

    # A state file that matches its manifest but is no pickle (written by something else).
    forged = copy_of(checkpoint, tmp_path, "forged")
    (forged / "state.pkl").write_bytes(b"not a pickle")
    manifest = json.loads((forged / "manifest.json").read_text())
    manifest["files"]["state.pkl"] = {"size": 12, "sha256": hashlib.sha256(b"not a pickle").hexdigest()}
    (forged / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(CorruptCheckpointError, match=r"state.pkl cannot be read"):
        resume(forged, make_env())

    assert issubclass(CorruptCheckpointError, ValueError)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        resume(tmp_path / "nowhere", make_env())
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="no complete checkpoint"):
        resume(tmp_path / "empty", make_env())


# ---------------------------------------------------------------------------------------- schedule
class StopAt(BaseCallback):
    def __init__(self, timesteps: int) -> None:
        super().__init__()
        self.timesteps = timesteps

    def _on_step(self) -> bool:
        return self.num_timesteps < self.timesteps


def test_checkpoints_are_taken_between_iterations_and_only_the_latest_is_kept(tmp_path) -> None:
    model = make_model()
    checkpoints = ResumableCheckpoint(20, tmp_path)
    model.learn(64, callback=checkpoints)  # due at 20, 40 -> written at 32, 48 (rollout starts); the end: 64
    assert checkpoints.last_saved == 64 and checkpoints.next_save == 80
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint-000003-steps-64"]
    # A run stopped by a callback inside a rollout writes no end checkpoint (it would not resume exactly).
    model.learn(40, callback=[checkpoints, StopAt(90)], reset_num_timesteps=False)
    assert model.num_timesteps == 90
    assert [p.name for p in tmp_path.iterdir()] == ["checkpoint-000004-steps-80"]
    with pytest.raises(ValueError, match="save_freq must be an integer >= 1"):
        ResumableCheckpoint(0, tmp_path)


# ---------------------------------------------------------------------------------------- state pieces
def step_randomly(env: VecEnv, n_steps: int, seed: int) -> list:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n_steps):
        actions = rng.integers(0, 5, size=(env.num_envs, 4))
        obs, rewards, dones, _ = env.step(actions)
        out.append(({k: v.copy() for k, v in obs.items()}, rewards.copy(), dones.copy()))
    return out


def test_a_normalized_and_monitored_env_goes_on_exactly_from_its_state() -> None:
    first = VecNormalize(make_env(), norm_obs=False)
    first.reset()
    step_randomly(first, 7, seed=1)
    state = vec_env_state(first)
    expected = step_randomly(first, 20, seed=2)
    second = VecNormalize(make_env(seed=9), norm_obs=False)
    second.reset()
    load_vec_env_state(second, state)
    got = step_randomly(second, 20, seed=2)
    for (obs_a, rew_a, done_a), (obs_b, rew_b, done_b) in zip(expected, got, strict=True):
        assert all(np.array_equal(obs_a[k], obs_b[k]) for k in obs_a)
        np.testing.assert_array_equal(rew_a, rew_b)
        np.testing.assert_array_equal(done_a, done_b)
    assert np.array_equal(first.ret_rms.var, second.ret_rms.var)
    assert np.array_equal(first.venv.episode_returns, second.venv.episode_returns)
    with pytest.raises(ValueError, match="env wrappers differ"):
        load_vec_env_state(make_env(), state)


def test_the_role_eval_callback_state_round_trips() -> None:
    def build() -> RoleEvalCallback:
        stop = StopTrainingOnNoModelImprovement(max_no_improvement_evals=3)
        env = make_env(2, seed=5, early_termination=False)
        return RoleEvalCallback(env, callback_after_eval=stop, n_eval_episodes=2, seed=None, verbose=0)

    callback = build()
    callback.n_calls, callback.best_mean_reward, callback.last_mean_reward = 40, 3.5, 2.0
    callback.evaluations_timesteps, callback.evaluations_results = [40, 80], [[1.0, 2.0], [3.0, 4.0]]
    callback.evaluations_roles["cooperative"].append(np.array([1.0, 2.0]))
    callback.callback.no_improvement_evals, callback.callback.last_best_mean_reward = 2, 3.5
    callback.eval_env.reset()
    step_randomly(callback.eval_env, 5, seed=3)  # seed None: evaluations go on from the eval env's state
    restored = build()
    restored.load_state_dict(callback.state_dict())
    assert restored.n_calls == 40 and restored.best_mean_reward == 3.5 and restored.last_mean_reward == 2.0
    assert restored.evaluations_timesteps == [40, 80] and restored.evaluations_results == [[1.0, 2.0], [3.0, 4.0]]
    np.testing.assert_array_equal(restored.evaluations_roles["cooperative"][0], [1.0, 2.0])
    assert restored.callback.no_improvement_evals == 2 and restored.callback.last_best_mean_reward == 3.5
    a, b = step_randomly(callback.eval_env, 15, seed=4), step_randomly(restored.eval_env, 15, seed=4)
    assert all(
        np.array_equal(x[1], y[1]) and np.array_equal(x[0]["state"], y[0]["state"]) for x, y in zip(a, b, strict=True)
    )
