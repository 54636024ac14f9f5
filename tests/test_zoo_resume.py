"""Resumable zoo.train runs (zoo/resume.py): the same command, rerun after the run was killed, continues
it in its folder and ends as the run that was never interrupted; foreign checkpoints are refused.

Tiny worlds and networks (as tests/test_zoo.py), one torch thread. The reference runs and the reruns
run in this process (a subprocess spends seconds importing torch); the run that is killed with
SIGKILL is a subprocess. Other interruptions are an exception raised a few iterations after a
checkpoint, which leaves the run folder as a kill there would.
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch as th
import yaml
from gymnasium import spaces
from resume_worker import sigkill_when
from stable_baselines3.common.save_util import load_from_zip_file
from stable_baselines3.common.vec_env import VecEnv
from test_zoo import tiny_entry as zoo_tiny_entry

import zoo.resume as zoo_resume
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.resume import read_checkpoint
from zoo.errors import ZooError
from zoo.experiment import AdvCommExperimentManager
from zoo.resume import AppendingCSVOutputFormat, RunLock, ZooCheckpoint
from zoo.train import main as train_main
from zoo.train import prepare

REPO = Path(__file__).resolve().parent.parent
ENV = "AdvComm/Coverage-v0"
FOLDER = "AdvComm-Coverage-v0"
STEPS_PER_ITERATION = 32  # 2 worlds x 16 steps
#: The run killed with SIGKILL (512 env steps): checkpoints at 128, 256, 384 and 512, evaluations at 192 and 384.
SIGKILL_RUN = ("--save-freq", "128", "--eval-freq", "192")
#: Logged values that depend on the clock.
CLOCK_COLUMNS = ("time/fps", "time/time_elapsed")


def tiny_entry(**changes) -> dict:
    """test_zoo's tiny entry with budgets long enough for several checkpoints and evaluations."""
    entry = zoo_tiny_entry()
    for phase, steps in (("cooperative", 512), ("self_interested", 384), ("re_adapt", 64)):
        entry["phases"][phase]["n_timesteps"] = steps
    entry.update(changes)
    return entry


def write_conf(path: Path, **changes) -> Path:
    path.write_text(yaml.safe_dump({ENV: tiny_entry(**changes)}))
    return path


def train_args(conf: Path, logs: Path, *extra: str) -> list[str]:
    return [
        "--env", ENV, "--conf-file", str(conf), "-f", str(logs), "--seed", "1", "--eval-freq", "128",
        "--eval-episodes", "2", "--num-threads", "1", *extra,
    ]  # fmt: skip


def train_here(args: list[str], monkeypatch) -> None:
    """``python -m zoo.train ARGS`` in this process (rl_zoo3 takes sys.argv and sets the torch threads)."""
    threads = th.get_num_threads()
    with monkeypatch.context() as patch:
        patch.setattr(sys, "argv", list(sys.argv))
        try:
            train_main(list(args))
        finally:
            th.set_num_threads(threads)


class Killed(Exception):
    """Stands for the process being killed."""


def train_and_kill(args: list[str], monkeypatch, after: int = 2) -> None:
    """Train in this process and stop ``after`` iterations past the first checkpoint (no final model)."""
    original = ZooCheckpoint._on_rollout_start

    def on_rollout_start(self) -> None:
        original(self)
        if self.last_checkpoint is not None:
            self.rollouts_since = getattr(self, "rollouts_since", -1) + 1
            if self.rollouts_since == after:
                raise Killed

    with monkeypatch.context() as patch:
        patch.setattr(ZooCheckpoint, "_on_rollout_start", on_rollout_start)
        with pytest.raises(Killed):
            train_here(args, monkeypatch)


def run_folder(logs: Path, index: int = 1) -> Path:
    return logs / "ppo_advcomm" / f"{FOLDER}_{index}"


def run_folders(logs: Path) -> list[str]:
    return sorted(path.name for path in (logs / "ppo_advcomm").glob(f"{FOLDER}_*"))


# ---------------------------------------------------------------------------------------- comparisons
def progress_rows(run: Path) -> tuple[list[str], list[dict[str, str]]]:
    """``progress.csv``'s header and rows, clock columns left out."""
    with open(run / "progress.csv") as file:
        reader = csv.DictReader(file)
        rows = [{key: value for key, value in row.items() if key not in CLOCK_COLUMNS} for row in reader]
        return list(reader.fieldnames or []), rows


def monitor_rows(run: Path) -> list[tuple[str, str]]:
    """``monitor.csv``'s episodes (return, length), its clock column left out."""
    with open(run / "monitor.csv") as file:
        assert file.readline().startswith("#{")
        return [(row["r"], row["l"]) for row in csv.DictReader(file)]


def tensorboard_scalars(folder: Path) -> list[tuple[int, str, bytes]]:
    """Every (step, tag, value) of a TensorBoard run folder's event files, clock tags left out, in step
    order: TensorBoard plots by step, and the files' names order them by their second and then by the
    writer's pid, so a resumed run's file can sort before the killed run's when both began in the
    same second."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader

    found = []
    for path in sorted(folder.glob("events.out.tfevents.*")):
        for event in EventFileLoader(str(path)).Load():
            if event.HasField("summary"):
                for value in event.summary.value:
                    if value.tag not in CLOCK_COLUMNS:
                        found.append((event.step, value.tag, value.SerializeToString()))
    return sorted(found)


def same_arrays(a, b) -> bool:
    """Arrays, or dicts of them, equal."""
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same_arrays(a[k], b[k]) for k in a)
    return np.array_equal(a, b)


def assert_same_final_model(run: Path, reference: Path) -> None:
    """Parameters, optimizer state and the zip's data equal (bar the clock and the resumed process's start)."""
    a, b = MultiAgentPPO.load(run / f"{FOLDER}.zip"), MultiAgentPPO.load(reference / f"{FOLDER}.zip")
    assert all(th.equal(x, y) for x, y in zip(a.policy.parameters(), b.policy.parameters(), strict=True))
    sa, sb = a.policy.optimizer.state_dict(), b.policy.optimizer.state_dict()
    assert sa["param_groups"] == sb["param_groups"] and sa["state"].keys() == sb["state"].keys()
    for key, state in sa["state"].items():
        for name, value in state.items():
            assert th.equal(th.as_tensor(value), th.as_tensor(sb["state"][key][name])), (key, name)
    data_a, _, _ = load_from_zip_file(run / f"{FOLDER}.zip", device="cpu")
    data_b, _, _ = load_from_zip_file(reference / f"{FOLDER}.zip", device="cpu")
    # start_time: the clock; _num_timesteps_at_start: where the last learn() call began (the resume);
    # tensorboard_log: the runs' own folders.
    skip = {"start_time", "_num_timesteps_at_start", "tensorboard_log"}
    skip |= {"ep_info_buffer", "_last_obs", "_last_episode_starts"}  # compared below
    assert data_a.keys() == data_b.keys()
    differ = [key for key in sorted(data_a.keys() - skip) if repr(data_a[key]) != repr(data_b[key])]
    assert not differ, [(key, data_a[key], data_b[key]) for key in differ]
    assert [(e["r"], e["l"]) for e in data_a["ep_info_buffer"]] == [(e["r"], e["l"]) for e in data_b["ep_info_buffer"]]
    for key in ("_last_obs", "_last_episode_starts"):
        assert same_arrays(data_a[key], data_b[key]), key


def assert_same_run(run: Path, reference: Path) -> None:
    assert_same_final_model(run, reference)
    assert (run / "best_model.zip").exists() == (reference / "best_model.zip").exists()
    if (run / "best_model.zip").exists():
        a, b = MultiAgentPPO.load(run / "best_model.zip"), MultiAgentPPO.load(reference / "best_model.zip")
        assert all(th.equal(x, y) for x, y in zip(a.policy.parameters(), b.policy.parameters(), strict=True))
    assert progress_rows(run) == progress_rows(reference)
    assert monitor_rows(run) == monitor_rows(reference)
    with np.load(run / "evaluations.npz") as a, np.load(reference / "evaluations.npz") as b:
        assert sorted(a.files) == sorted(b.files)
        for key in a.files:
            assert np.array_equal(a[key], b[key], equal_nan=True), key


# ---------------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("zoo_resume")
    write_conf(root / "tiny.yml")
    return root


@pytest.fixture(scope="module")
def uninterrupted(workspace) -> Path:
    """Run A: 512 env steps in one go, a checkpoint every 128, TensorBoard on."""
    logs = workspace / "uninterrupted"
    mp = pytest.MonkeyPatch()
    try:
        train_here(train_args(workspace / "tiny.yml", logs, *SIGKILL_RUN, "-tb", str(logs / "tb")), mp)
    finally:
        mp.undo()
    return logs


# ---------------------------------------------------------------------------------------- SIGKILL
def test_a_run_killed_with_sigkill_goes_on_in_its_folder_exactly(workspace, uninterrupted, monkeypatch, capsys) -> None:
    """Run B, the same command: SIGKILL two iterations after a checkpoint, a half-written checkpoint
    left beside it; the rerun continues ``_1`` and its model, progress.csv, monitor.csv, evaluations.npz
    and TensorBoard scalars equal A's."""
    logs = workspace / "killed"
    args = train_args(workspace / "tiny.yml", logs, *SIGKILL_RUN, "-tb", str(logs / "tb"))
    run = run_folder(logs)
    log = open(workspace / "killed.log", "wb")  # noqa: SIM115 (closed below; a pipe could fill and block)
    process = subprocess.Popen(
        [sys.executable, "-m", "zoo.train", *args],
        cwd=REPO,
        stdout=log,
        stderr=subprocess.STDOUT,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )

    def ready() -> bool:
        checkpoints = sorted((run / "checkpoints").glob("checkpoint-*")) if (run / "checkpoints").is_dir() else []
        if not (checkpoints and (run / "progress.csv").exists()):
            return False
        steps = int(checkpoints[-1].name.rsplit("-", 1)[1])
        rows = (run / "progress.csv").read_text().count("\n") - 1
        # a row per iteration and per evaluation at the checkpoint, then 2 more: with the checkpoint
        # at 128, the first evaluation's row (new columns: the header is rewritten) is one of them
        return rows >= steps // STEPS_PER_ITERATION + steps // 192 + 2

    try:
        sigkill_when(process, ready, workspace / "killed.log")
    finally:
        log.close()
    assert not (run / f"{FOLDER}.zip").exists()
    checkpoint = read_checkpoint(run / "checkpoints")
    files = checkpoint.state["callbacks"]["callbacks"][-1]["state_dict"]
    past = progress_rows(run)[1][files["progress_rows"] :]
    assert past, "the killed run wrote no rows past its checkpoint: nothing to cut back"
    stale = run / "checkpoints" / ".tmp-checkpoint-000099-steps-99999-1"  # a write the kill cut short
    stale.mkdir()
    (stale / "model.zip").write_bytes((checkpoint.path / "model.zip").read_bytes()[:100])

    train_here(args, monkeypatch)
    out = capsys.readouterr().out
    assert f"Resuming the unfinished run {run} from {checkpoint.path.name}" in out
    assert run_folders(logs) == [f"{FOLDER}_1"]
    reference = run_folder(uninterrupted)
    assert_same_run(run, reference)
    assert tensorboard_scalars(logs / "tb" / FOLDER / "MultiAgentPPO_1") == tensorboard_scalars(
        uninterrupted / "tb" / FOLDER / "MultiAgentPPO_1"
    )
    assert [path.name for path in (run / "checkpoints").iterdir()] == ["checkpoint-000004-steps-512"]
    # --save-freq given: rl_zoo3's snapshots too, one per periodic checkpoint
    snapshots = sorted(path.name for path in run.glob("rl_model_*_steps.zip"))
    assert snapshots == sorted(path.name for path in reference.glob("rl_model_*_steps.zip"))
    assert snapshots == ["rl_model_128_steps.zip", "rl_model_256_steps.zip", "rl_model_384_steps.zip"]


# ---------------------------------------------------------------------------------------- phase 2
def test_a_self_interested_phase_resumes_exactly(workspace, uninterrupted, monkeypatch, capsys) -> None:
    team = run_folder(uninterrupted) / f"{FOLDER}.zip"
    extra = ("--phase", "self_interested", "-i", str(team), "--save-freq", "128")
    reference_logs, logs = workspace / "phase2_reference", workspace / "phase2"
    train_here(train_args(workspace / "tiny.yml", reference_logs, *extra), monkeypatch)
    args = train_args(workspace / "tiny.yml", logs, *extra)
    train_and_kill(args, monkeypatch, after=2)  # checkpoint at 128, stopped at 192
    assert not (run_folder(logs) / f"{FOLDER}.zip").exists()
    train_here(args, monkeypatch)
    assert "Resuming the unfinished run" in capsys.readouterr().out
    assert run_folders(logs) == [f"{FOLDER}_1"]
    assert_same_run(run_folder(logs), run_folder(reference_logs))
    model = MultiAgentPPO.load(run_folder(logs) / f"{FOLDER}.zip")
    assert model.phase == "self_interested" and model.self_interested_initialized
    started = MultiAgentPPO.load(team)
    team_before, team_after = started.policy.parameters_of("cooperative"), model.policy.parameters_of("cooperative")
    assert all(th.equal(a, b) for a, b in zip(team_before, team_after, strict=True))  # frozen across the resume


# ---------------------------------------------------------------------------------------- refused / not taken
@pytest.fixture
def killed_run(tmp_path, monkeypatch) -> tuple[Path, list[str]]:
    """A short cooperative run stopped 1 iteration after its first checkpoint (at 64 env steps)."""
    conf = write_conf(tmp_path / "tiny.yml")
    logs = tmp_path / "logs"
    args = train_args(conf, logs, "--save-freq", "64", "-n", "256", "--eval-freq", "-1")
    train_and_kill(args, monkeypatch, after=1)
    return logs, args


def main_error(args: list[str], monkeypatch, capsys) -> str:
    with pytest.raises(SystemExit) as exit_info:
        train_here(args, monkeypatch)
    assert exit_info.value.code == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    return lines[0]


def test_a_run_with_other_hyperparameters_is_refused_naming_its_folder(killed_run, monkeypatch, capsys) -> None:
    logs, args = killed_run
    conf = Path(args[args.index("--conf-file") + 1])
    write_conf(conf, learning_rate=0.002)  # the same command, but its yml changed
    message = main_error(args, monkeypatch, capsys)
    assert f"cannot resume {run_folder(logs)}" in message and "learning_rate (0.001 there, 0.002 now)" in message
    assert "--no-resume" in message
    assert run_folders(logs) == [f"{FOLDER}_1"] and not (run_folder(logs) / f"{FOLDER}.zip").exists()
    # --no-resume: a new run, the unfinished one left as it was
    train_here([*args, "--no-resume"], monkeypatch)
    assert run_folders(logs) == [f"{FOLDER}_1", f"{FOLDER}_2"]
    assert (run_folder(logs, 2) / f"{FOLDER}.zip").exists() and not (run_folder(logs) / f"{FOLDER}.zip").exists()


def test_a_checkpoint_of_another_config_or_phase_is_refused_naming_the_folder(
    killed_run, tmp_path, monkeypatch, capsys
) -> None:
    logs, args = killed_run
    # A finished run with two epochs per update: its last checkpoint replaces the killed run's.
    other = tmp_path / "other"
    conf = write_conf(tmp_path / "epochs.yml", n_epochs=2)
    train_here(train_args(conf, other, "-n", "64", "--eval-freq", "-1"), monkeypatch)
    checkpoints = run_folder(logs) / "checkpoints"
    shutil.rmtree(checkpoints)
    shutil.copytree(run_folder(other) / "checkpoints", checkpoints)
    logs_before = {name: (run_folder(logs) / name).read_bytes() for name in ("progress.csv", "monitor.csv")}
    message = main_error(args, monkeypatch, capsys)
    assert f"cannot resume {run_folder(logs)} from checkpoint-" in message
    assert "setting 'n_epochs' differs: the checkpoint has 2, this model has 1" in message
    # A checkpoint of the self-interested phase in a cooperative run
    phase2 = tmp_path / "phase2"
    team = run_folder(other) / f"{FOLDER}.zip"
    conf2 = write_conf(tmp_path / "epochs2.yml", n_epochs=2)
    phase2_args = ("--phase", "self_interested", "-i", str(team), "-n", "64", "--eval-freq", "-1")
    train_here(train_args(conf2, phase2, *phase2_args), monkeypatch)
    shutil.rmtree(checkpoints)
    shutil.copytree(run_folder(phase2) / "checkpoints", checkpoints)
    message = main_error(args, monkeypatch, capsys)
    assert f"cannot resume {run_folder(logs)}" in message
    # (the phase's env differs first: agent 0, the self-interested slot, sits out the cooperative phase)
    assert "env setting 'inactive_agents' differs: the checkpoint has (), the env has (0,)" in message
    # A damaged checkpoint
    state = next(checkpoints.glob("checkpoint-*")) / "state.pkl"
    state.write_bytes(state.read_bytes()[:-10])
    message = main_error(args, monkeypatch, capsys)
    assert f"cannot resume {run_folder(logs)}: {state} is truncated or overwritten" in message
    assert run_folders(logs) == [f"{FOLDER}_1"]  # nothing removed, nothing new
    assert {name: (run_folder(logs) / name).read_bytes() for name in logs_before} == logs_before


def test_other_arguments_a_live_run_or_a_finished_run_start_a_new_folder(killed_run, monkeypatch, capsys) -> None:
    logs, args = killed_run
    capsys.readouterr()
    train_here([*args[:-2], "--eval-freq", "64"], monkeypatch)  # another --eval-freq: another command
    assert f"Not resuming {run_folder(logs)}: another command (eval_freq (-1 there, 64 now))" in capsys.readouterr().out
    assert run_folders(logs) == [f"{FOLDER}_1", f"{FOLDER}_2"]
    lock = RunLock(run_folder(logs))  # stands for a process still training _1
    assert lock.acquire()
    try:
        train_here(args, monkeypatch)
    finally:
        lock.release()
    assert f"Not resuming {run_folder(logs)}: another process is training it" in capsys.readouterr().out
    assert run_folders(logs) == [f"{FOLDER}_1", f"{FOLDER}_2", f"{FOLDER}_3"]
    train_here(args, monkeypatch)  # no process holds _1 now: it is resumed and finished
    assert "Resuming the unfinished run" in capsys.readouterr().out
    train_here(args, monkeypatch)
    assert "Resuming" not in capsys.readouterr().out
    assert run_folders(logs) == [f"{FOLDER}_1", f"{FOLDER}_2", f"{FOLDER}_3", f"{FOLDER}_4"]
    # killed before its first checkpoint: nothing to go on from
    early = run_folder(logs, 5)
    shutil.copytree(run_folder(logs, 4), early, ignore=shutil.ignore_patterns(f"{FOLDER}.zip", "checkpoints"))
    train_here(args, monkeypatch)
    assert f"Not resuming {early}: it has no complete checkpoint" in capsys.readouterr().out
    assert run_folders(logs)[-1] == f"{FOLDER}_6" and (run_folder(logs, 6) / f"{FOLDER}.zip").exists()


def test_the_default_period_a_kill_after_the_last_checkpoint_and_save_freq_minus_one(
    tmp_path, monkeypatch, capsys
) -> None:
    conf = write_conf(tmp_path / "tiny.yml")
    logs = tmp_path / "logs"
    train_here(train_args(conf, logs, "-n", "64", "--eval-freq", "-1"), monkeypatch)
    run = run_folder(logs)
    args = yaml.load((run / FOLDER / "args.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert args["save_freq"] == zoo_resume.DEFAULT_SAVE_FREQ == 100_000
    # shorter than the period: the one checkpoint is the one at the end; no rl_zoo3 snapshots
    assert [path.name for path in (run / "checkpoints").iterdir()] == ["checkpoint-000001-steps-64"]
    assert not list(run.glob("rl_model_*"))
    # killed while writing the final model, after the last checkpoint: the rerun trains no more, saves it
    final = MultiAgentPPO.load(run / f"{FOLDER}.zip")
    (run / f"{FOLDER}.zip").unlink()
    train_here(train_args(conf, logs, "-n", "64", "--eval-freq", "-1"), monkeypatch)
    assert "(64 of 64 env steps done" in capsys.readouterr().out
    resumed = MultiAgentPPO.load(run / f"{FOLDER}.zip")
    assert all(th.equal(a, b) for a, b in zip(final.policy.parameters(), resumed.policy.parameters(), strict=True))
    assert len(progress_rows(run)[1]) == 2 and run_folders(logs) == [f"{FOLDER}_1"]
    train_here(train_args(conf, logs, "-n", "64", "--eval-freq", "-1", "--save-freq", "-1"), monkeypatch)
    assert not (run_folder(logs, 2) / "checkpoints").exists()
    header, rows = progress_rows(run_folder(logs, 2))
    assert len(rows) == 2 and "time/total_timesteps" in header


class OpaqueVecEnv(VecEnv):
    """A VecEnv whose state sb3_advcomm.resume cannot capture (as VMAS's)."""

    def __init__(self) -> None:
        super().__init__(1, spaces.Discrete(2), spaces.Discrete(2))

    def reset(self):
        raise NotImplementedError

    def step_async(self, actions) -> None:
        raise NotImplementedError

    def step_wait(self):
        raise NotImplementedError

    def close(self) -> None:
        pass

    def get_attr(self, attr_name, indices=None):
        return [None]

    def set_attr(self, attr_name, value, indices=None) -> None:
        pass

    def env_method(self, method_name, *args, indices=None, **kwargs):
        return []

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False]


@pytest.mark.parametrize("given", [False, True])
def test_an_env_that_cannot_be_checkpointed(tmp_path, given, capsys) -> None:
    """The default period: a note and no checkpoints; an explicit ``--save-freq``: an error."""
    manager = AdvCommExperimentManager(
        argparse.Namespace(), "ppo_advcomm", ENV, str(tmp_path), save_freq=64, save_freq_given=given
    )
    manager.callbacks = []
    manager._add_checkpoint()
    model = types.SimpleNamespace(env=OpaqueVecEnv())
    if given:
        with pytest.raises(ZooError, match=r"--save-freq 64: cannot capture the state of .*OpaqueVecEnv"):
            manager._check_capturable(model)
    else:
        manager._check_capturable(model)
        assert "No resumable checkpoints for this run" in capsys.readouterr().out
        assert manager.callbacks == [] and manager._checkpoint is None


def test_prepare_splits_off_no_resume_and_adds_the_save_freq() -> None:
    prepared = prepare(["--env", ENV])
    assert prepared.resume and not prepared.save_freq_given and prepared.random_seed
    assert prepared.argv[prepared.argv.index("--save-freq") + 1] == "100000"
    prepared = prepare(["--env", ENV, "--no-resume", "--save-freq", "-1", "--seed", "3"])
    assert not prepared.resume and prepared.save_freq_given and not prepared.random_seed
    assert "--no-resume" not in prepared.argv and prepared.argv.count("--save-freq") == 1


def test_a_run_with_a_drawn_seed_resumes_with_its_own_seed(tmp_path, monkeypatch, capsys) -> None:
    """Without ``--seed`` rl_zoo3 draws one: the rerun takes the unfinished run's and ends as that seed's run."""
    conf = write_conf(tmp_path / "tiny.yml")

    def without_seed(logs: Path) -> list[str]:
        args = train_args(conf, logs, "--save-freq", "64", "-n", "192")
        index = args.index("--seed")
        return args[:index] + args[index + 2 :]

    args = without_seed(tmp_path / "logs")
    train_and_kill(args, monkeypatch, after=1)
    seed = yaml.load((run_folder(tmp_path / "logs") / FOLDER / "args.yml").read_text(), Loader=yaml.UnsafeLoader)[
        "seed"
    ]
    capsys.readouterr()
    train_here(args, monkeypatch)
    assert f"with its seed {seed}" in capsys.readouterr().out
    assert run_folders(tmp_path / "logs") == [f"{FOLDER}_1"]
    saved = yaml.load((run_folder(tmp_path / "logs") / FOLDER / "args.yml").read_text(), Loader=yaml.UnsafeLoader)
    assert saved["seed"] == seed
    reference = tmp_path / "reference"
    train_here([*without_seed(reference), "--seed", str(seed)], monkeypatch)
    assert_same_run(run_folder(tmp_path / "logs"), run_folder(reference))


def test_the_csv_writer_goes_on_from_a_checkpoint_as_if_never_stopped(tmp_path) -> None:
    """progress.csv: rows past the checkpoint go, the header they widened stays, and the rest is appended
    as the uninterrupted run writes it (new columns in sorted order, older rows padded)."""
    dumps = [{"b": 1, "a": 2}, {"a": 3, "b": 4}, {"a": 5, "z": 6, "c": 7}, {"a": 8}, {"a": 9, "d": 0}]

    def write(path: Path, rows: list[dict], keep_rows: int | None = None) -> AppendingCSVOutputFormat:
        writer = AppendingCSVOutputFormat(path, keep_rows)
        for row in rows:
            writer.write(row, dict.fromkeys(row))
        return writer

    write(tmp_path / "uninterrupted.csv", dumps).close()
    killed = write(tmp_path / "run.csv", dumps[:4])  # the checkpoint came after 2 rows
    killed.close()
    assert killed.rows == 4
    resumed = write(tmp_path / "run.csv", dumps[2:], keep_rows=2)
    resumed.close()
    assert resumed.rows == 5
    text = (tmp_path / "uninterrupted.csv").read_text()
    assert (tmp_path / "run.csv").read_text() == text
    assert text.splitlines()[0] == "a,b,c,z,d" and text.splitlines()[1] == "2,1,,,"
