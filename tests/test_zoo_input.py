"""zoo.train rejects bad input with one ``error:`` line, exit status 2, before it writes anything.

Each bad input (a mistyped hyperparameter, policy keyword or env keyword in ``-params``, the conf
file or the env flags, a bad checkpoint, a number out of range, a folder that is a file) is run
through ``zoo.train.main`` in this process (fast); one subprocess per kind of error shows what the
real command line prints. Every run names ``-f <tmp>/logs``, which must not even exist afterwards.
A grid task and a wrapped env (``AdvCommTest/Scout-v0``, ``tests/wrapped_envs.py``) are covered.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from sb3_advcomm.envs.vec_env import make_vec_env
from sb3_advcomm.ppo import MultiAgentPPO
from tests.test_zoo import ENV, TINY_NET, TINY_WORLD, tiny_entry
from tests.wrapped_envs import SCOUT_ID
from zoo.checkpoints import ENV_ID_ATTRIBUTE
from zoo.train import main as train_main

REPO = Path(__file__).resolve().parent.parent
WRAPPED = ("--gym-packages", "tests.wrapped_envs")


def scout_entry() -> dict:
    """A tiny entry for the wrapped env (vector encoders)."""
    return {
        "policy": "AdvCommPolicy",
        "n_envs": 2,
        "n_steps": 16,
        "batch_size": 16,
        "n_epochs": 1,
        "policy_kwargs": {"vector_hidden": [8], "state_hidden": [8], "gnn_features": 8},
        "env_kwargs": {},
        "phases": {
            "cooperative": {"n_timesteps": 64, "env_kwargs": {"inactive_agents": [0]}},
            "self_interested": {"n_timesteps": 64},
        },
    }


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    """A conf file with both envs, conf files with one typo each, and checkpoints to pass with ``-i``."""
    root = tmp_path_factory.mktemp("zoo_input")
    paths = {"conf": root / "tiny.yml"}
    paths["conf"].write_text(yaml.safe_dump({ENV: tiny_entry(), SCOUT_ID: scout_entry()}))
    typos = {
        "shared_key": lambda e: e.update(n_step=16),
        "phase_key": lambda e: e["phases"]["cooperative"].update(n_timestep=64),
        "yml_policy_kwargs": lambda e: e["policy_kwargs"].update(gnn_taps_=2),
        "yml_env_kwargs": lambda e: e["env_kwargs"].update(fovv=5),
        "phase_env_kwargs": lambda e: e["phases"]["cooperative"]["env_kwargs"].update(inactive_agents=[9]),
        "yml_eval_env_kwargs": lambda e: e.update(eval_env_kwargs={"max_step": 8}),
        "unknown_phase": lambda e: e["phases"].update(betrayal={}),
        "nested_phases": lambda e: e["phases"]["cooperative"].update(phases={}),
        "env_wrapper": lambda e: e.update(env_wrapper="gymnasium.wrappers.TimeLimit"),
    }
    for name, edit in typos.items():
        entry = tiny_entry()
        edit(entry)
        paths[name] = root / f"{name}.yml"
        paths[name].write_text(yaml.safe_dump({ENV: entry}))
    paths["bad_yaml"] = root / "bad.yml"
    paths["bad_yaml"].write_text(f"{ENV}:\n  n_steps: [16\n")
    model = MultiAgentPPO(
        "AdvCommPolicy", make_vec_env(ENV, 1, monitor=False, **TINY_WORLD), n_steps=16, batch_size=16,
        policy_kwargs=dict(TINY_NET), device="cpu",
    )  # fmt: skip
    setattr(model, ENV_ID_ATTRIBUTE, ENV)
    model.save(root / "team.zip")
    setattr(model, ENV_ID_ATTRIBUTE, "AdvComm/SplitCoverage-v0")
    model.save(root / "other_env.zip")
    paths["team"], paths["other_env"] = root / "team.zip", root / "other_env.zip"
    paths["corrupt"] = root / "corrupt.zip"
    paths["corrupt"].write_bytes(np.random.default_rng(0).bytes(512))
    from stable_baselines3 import PPO

    PPO("MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16, device="cpu").save(root / "cartpole.zip")
    paths["cartpole"] = root / "cartpole.zip"
    paths["a_file"] = root / "a_file.txt"
    paths["a_file"].write_text("not a folder")
    return paths


def argv_of(files: dict[str, Path], logs: Path, *extra: str, env: str = ENV, conf: str = "conf") -> list[str]:
    """A zoo.train command line on the tiny conf file, logging into ``logs``."""
    wrapped = WRAPPED if env == SCOUT_ID else ()
    return ["--env", env, *wrapped, "--conf-file", str(files[conf]), "-f", str(logs), "--seed", "1", *extra]


def one_error_line(stderr: str, *fragments: str) -> str:
    """The only non-empty line of ``stderr``: ``error: ...`` holding every fragment, no traceback."""
    assert "Traceback" not in stderr, stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert len(lines) == 1, stderr
    assert lines[0].startswith("error: "), lines[0]
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


def rejected(argv: list[str], capsys, logs: Path, *fragments: str) -> str:
    """Run zoo.train in this process: exit status 2, one error line with ``fragments``, ``logs`` not made."""
    with pytest.raises(SystemExit) as exit_info:
        train_main(argv)
    assert exit_info.value.code == 2
    out, err = capsys.readouterr()
    line = one_error_line(err, *fragments)
    assert out == "", out  # not even the config was printed
    assert not logs.exists(), sorted(p.name for p in logs.rglob("*"))
    return line


# ------------------------------------------------------------------ hyperparameter keys
@pytest.mark.parametrize(
    "extra, conf, fragments",
    [
        (["-params", "lerning_rate:0.001"], "conf", ["-params", "'lerning_rate'", "did you mean learning_rate?"]),
        (["-params", "n_steps:16", "gama:0.9"], "conf", ["-params", "'gama'", "did you mean gamma?", "allowed:"]),
        (["-params", "seed:3"], "conf", ["-params", "'seed'", "set by --seed"]),
        (["-params", "phase:'re_adapt'"], "conf", ["-params", "'phase'", "set by --phase"]),
        (["-params", "phases:{}"], "conf", ["-params", "'phases' belongs at the top of an entry"]),
        ([], "shared_key", ["shared_key.yml entry AdvComm/Coverage-v0:", "'n_step'", "did you mean n_steps?"]),
        ([], "phase_key", ["entry AdvComm/Coverage-v0 phases.cooperative:", "'n_timestep'", "n_timesteps?"]),
        ([], "unknown_phase", ["unknown_phase.yml entry AdvComm/Coverage-v0", "betrayal", "allowed"]),
        ([], "nested_phases", ["phases.cooperative: 'phases' belongs at the top"]),
        ([], "env_wrapper", ["env_wrapper.yml entry", "'env_wrapper' has no effect", "vec_env_wrapper"]),
        ([], "bad_yaml", ["--conf-file", "bad.yml is not valid YAML"]),
        (["--conf-file", "missing.yml"], "conf", ["--conf-file missing.yml does not exist"]),
    ],
    ids=lambda value: value if isinstance(value, str) else None,
)
def test_a_bad_hyperparameter_key_is_one_line_and_writes_nothing(files, tmp_path, capsys, extra, conf, fragments):
    logs = tmp_path / "logs"
    rejected(argv_of(files, logs, *extra, conf=conf), capsys, logs, *fragments)


def test_a_hyperparameter_typo_on_a_wrapped_env_names_the_default_entry(tmp_path, capsys) -> None:
    """The wrapped env takes the shipped file's ``default`` entry; ``-params`` is checked the same."""
    logs = tmp_path / "logs"
    argv = ["--env", SCOUT_ID, *WRAPPED, "-f", str(logs), "-params", "n_epoch:1"]
    rejected(argv, capsys, logs, "-params", "'n_epoch'", "did you mean n_epochs?")


# ------------------------------------------------------------------ policy and policy_kwargs
@pytest.mark.parametrize(
    "extra, conf, fragments",
    [
        (
            ["-params", "policy_kwargs:dict(gnn_featurs=8)"],
            "conf",
            ["-params policy_kwargs:", "AdvCommPolicy keyword 'gnn_featurs'", "did you mean gnn_features?", "gnn_taps"],
        ),
        (["-params", "policy_kwargs:dict(lr_schedule=1)"], "conf", ["policy_kwargs", "'lr_schedule' is given by"]),
        (["-params", "policy_kwargs:'dict(gnn_features=nope)'"], "conf", ["policy_kwargs", "NameError"]),
        (["-params", "policy_kwargs:[1]"], "conf", ["-params", "policy_kwargs must be a mapping"]),
        ([], "yml_policy_kwargs", ["yml_policy_kwargs.yml entry AdvComm/Coverage-v0 policy_kwargs", "'gnn_taps_'"]),
        (["-params", "policy:'MlpPolicy'"], "conf", ["-params", "policy 'MlpPolicy'", "use AdvCommPolicy"]),
        (["-params", "policy:'no_such.module.Policy'"], "conf", ["-params", "'no_such.module.Policy' cannot be"]),
    ],
    ids=lambda value: value if isinstance(value, str) else None,
)
def test_a_bad_policy_or_policy_keyword_is_one_line_and_writes_nothing(files, tmp_path, capsys, extra, conf, fragments):
    logs = tmp_path / "logs"
    rejected(argv_of(files, logs, *extra, conf=conf), capsys, logs, *fragments)


def test_a_policy_keyword_typo_on_a_wrapped_env(files, tmp_path, capsys) -> None:
    logs = tmp_path / "logs"
    argv = argv_of(files, logs, "-params", "policy_kwargs:dict(vector_hiden=[8])", env=SCOUT_ID)
    rejected(argv, capsys, logs, "-params policy_kwargs", "'vector_hiden'", "did you mean vector_hidden?")


# ------------------------------------------------------------------ values the model checks
@pytest.mark.parametrize(
    "extra, fragments",
    [
        (
            ["-params", "recipe:'releas'"],
            ["-params)", "recipe must be one of ('default', 'paper', 'release')", "got 'releas'"],
        ),
        (["-params", "threat_model:'evil'"], ["-params)", "threat_model must be one of", "'evil'"]),
        (["-optimize", "-params", "recipe:'releas'"], ["-params) with the settings a trial samples", "'releas'"]),
        (["-params", "learning_rate:'fast'"], ["-params)", "learning_rate 'fast' must be a number or 'lin_"]),
        (["-params", "policy_kwargs:dict(gnn_taps=0)"], ["-params)", "gnn_taps must be an integer >= 1, got 0"]),
        (["-params", "n_envs:0"], ["n_envs of AdvComm/Coverage-v0 phase cooperative must be an integer >= 1"]),
        (["-params", "defences:dict(robust_aggregation='vote')"], ["robust_aggregation must be one of", "'vote'"]),
        (["-params", "defences:dict(robust=1)"], ["defences of AdvComm/Coverage-v0", "unknown defence(s) ['robust']"]),
    ],
    ids=lambda value: value if isinstance(value, str) else None,
)
def test_a_bad_setting_value_is_one_line_and_writes_nothing(files, tmp_path, capsys, extra, fragments) -> None:
    """The model the run would build is built on a one-world probe first: its checks speak before the folder."""
    logs = tmp_path / "logs"
    rejected(argv_of(files, logs, *extra), capsys, logs, "AdvComm/Coverage-v0", *fragments)


# ------------------------------------------------------------------ env kwargs
@pytest.mark.parametrize(
    "extra, conf, fragments",
    [
        (["--env-kwargs", "n_cooprative:2"], "conf", ["--env-kwargs for", "'n_cooprative'", "n_cooperative?"]),
        (["--env-kwargs", "n_cooperative:-1"], "conf", ["--env-kwargs for", "n_cooperative must be", "-1"]),
        (["--eval-env-kwargs", "max_step:8"], "conf", ["--eval-env-kwargs for", "'max_step'", "max_steps?"]),
        (["--eval-env-kwargs", "fov:0"], "conf", ["--eval-env-kwargs for", "fov must be an integer >= 1"]),
        (["-params", "env_kwargs:dict(wrld_size=8)"], "conf", ["-params env_kwargs for", "'wrld_size'"]),
        ([], "yml_env_kwargs", ["yml_env_kwargs.yml entry AdvComm/Coverage-v0 env_kwargs for", "'fovv'", "fov?"]),
        ([], "phase_env_kwargs", ["phases.cooperative env_kwargs for", "inactive_agents", "9"]),
        ([], "yml_eval_env_kwargs", ["yml_eval_env_kwargs.yml entry AdvComm/Coverage-v0 eval_env_kwargs", "max_st"]),
    ],
    ids=lambda value: value if isinstance(value, str) else None,
)
def test_a_bad_env_keyword_is_blamed_on_where_it_was_given(files, tmp_path, capsys, extra, conf, fragments) -> None:
    logs = tmp_path / "logs"
    line = rejected(argv_of(files, logs, *extra, conf=conf), capsys, logs, *fragments)
    if extra and extra[0] == "--env-kwargs":
        assert "--eval-env-kwargs" not in line  # the flag the user typed, not the evaluation env's


@pytest.mark.parametrize(
    "flag, fragments",
    [
        ("--env-kwargs", ["--env-kwargs for AdvCommTest/Scout-v0", "'n_runnrs'"]),
        ("--eval-env-kwargs", ["--eval-env-kwargs for AdvCommTest/Scout-v0", "'n_runnrs'"]),
    ],
)
def test_an_env_keyword_typo_on_a_wrapped_env(files, tmp_path, capsys, flag, fragments) -> None:
    logs = tmp_path / "logs"
    line = rejected(argv_of(files, logs, flag, "n_runnrs:2", env=SCOUT_ID), capsys, logs, *fragments)
    assert line.startswith(f"error: {flag} ")


# ------------------------------------------------------------------ -i checkpoints
@pytest.mark.parametrize(
    "checkpoint, extra, fragments",
    [
        ("missing.zip", [], ["-i must name an existing .zip checkpoint", "missing.zip"]),
        ("conf", [], ["-i must name an existing .zip checkpoint", "tiny.yml"]),
        ("corrupt", [], ["corrupt.zip is not a readable checkpoint", "zip"]),
        ("cartpole", [], ["cartpole.zip is not a ppo_advcomm checkpoint"]),
        ("other_env", [], ["other_env.zip was trained on AdvComm/SplitCoverage-v0, not on --env AdvComm/Coverage-v0"]),
        ("team", ["--env-kwargs", "n_cooperative:3"], ["team.zip has 3 agents, the env of this run has 4"]),
        ("team", ["--env-kwargs", "fov:3"], ["team.zip was trained on other observations", "Box(3, 2, 5, 5) uint8"]),
    ],
)
def test_a_bad_checkpoint_is_one_line_and_writes_nothing(files, tmp_path, capsys, checkpoint, extra, fragments):
    logs = tmp_path / "logs"
    path = str(files.get(checkpoint, tmp_path / checkpoint))
    argv = argv_of(files, logs, "--phase", "self_interested", "-i", path, *extra)
    rejected(argv, capsys, logs, *fragments)


def test_a_checkpoint_of_the_grid_task_on_the_wrapped_env(files, tmp_path, capsys) -> None:
    logs = tmp_path / "logs"
    argv = argv_of(files, logs, "--phase", "self_interested", "-i", str(files["team"]), env=SCOUT_ID)
    rejected(argv, capsys, logs, "team.zip was trained on AdvComm/Coverage-v0, not on --env AdvCommTest/Scout-v0")


# ------------------------------------------------------------------ flags, numbers, folders
@pytest.mark.parametrize(
    "extra, fragments",
    [
        (["--phase", "betrayal"], ["--phase must be one of", "'betrayal'"]),
        (["--tuning-objective", "luck"], ["--tuning-objective must be one of", "'luck'"]),
        (["-n", "-5"], ["-n/--n-timesteps must be >= 1", "got -5"]),
        (["--n-timesteps", "0"], ["-n/--n-timesteps must be >= 1", "got 0"]),
        (["--eval-episodes", "0"], ["--eval-episodes must be >= 1", "got 0"]),
        (["--n-eval-envs", "0"], ["--n-eval-envs must be >= 1"]),
        (["-optimize", "--n-trials", "0"], ["--n-trials must be >= 1", "got 0"]),
        (["-optimize", "--max-total-trials", "0"], ["--max-total-trials must be >= 1"]),
        (["-optimize", "--n-evaluations", "0"], ["--n-evaluations must be >= 1"]),
        (["-optimize", "--n-startup-trials", "-1"], ["--n-startup-trials must be >= 0"]),
        (["--trial-id", "3"], ["--trial-id reads a trial of a study", "--storage and --study-name"]),
        (["--gym-packages", "no_such_module_here"], ["--gym-packages no_such_module_here: cannot import it"]),
        (["--env-kwargs", "n_cooperative"], ["--env-kwargs takes KEY:VALUE items"]),
    ],
    ids=lambda value: value if isinstance(value, str) else None,
)
def test_a_bad_flag_is_one_line_and_writes_nothing(files, tmp_path, capsys, extra, fragments) -> None:
    logs = tmp_path / "logs"
    rejected(argv_of(files, logs, *extra), capsys, logs, *fragments)


@pytest.mark.parametrize(
    "flag, under, fragments",
    [
        ("-f", "", ["-f/--log-folder", "a_file.txt is a file, not a folder"]),
        ("-f", "logs", ["-f/--log-folder", "is under the file", "a_file.txt"]),
        ("-tb", "", ["-tb/--tensorboard-log", "a_file.txt is a file, not a folder"]),
        ("--optimization-log-path", "", ["--optimization-log-path", "a_file.txt is a file"]),
    ],
)
def test_a_folder_that_is_a_file_is_one_line(files, tmp_path, capsys, flag, under, fragments) -> None:
    logs = tmp_path / "logs"
    path = str(files["a_file"] / under) if under else str(files["a_file"])
    argv = argv_of(files, logs, flag, path) if flag != "-f" else argv_of(files, Path(path))
    rejected(argv, capsys, logs, *fragments)
    assert files["a_file"].read_text() == "not a folder"


def test_the_algorithm_folder_being_a_file_is_one_line(files, tmp_path, capsys) -> None:
    """rl_zoo3 makes ``<-f>/ppo_advcomm/``: a file there is reported, and the folder is left as it was."""
    logs = tmp_path / "logs"
    logs.mkdir()
    (logs / "ppo_advcomm").write_text("")
    with pytest.raises(SystemExit) as exit_info:
        train_main(argv_of(files, logs))
    assert exit_info.value.code == 2
    one_error_line(capsys.readouterr().err, "-f/--log-folder", "is under the file", "ppo_advcomm")
    assert sorted(os.listdir(logs)) == ["ppo_advcomm"]


def test_rl_zoo3_choices_stay_argparse_errors_and_write_nothing(files, tmp_path, capsys, monkeypatch) -> None:
    """``--sampler``/``--pruner`` are rl_zoo3's argparse choices: its usage line and one error line."""
    monkeypatch.setattr(sys, "argv", list(sys.argv))  # zoo.train hands rl_zoo3 its argv through sys.argv
    logs = tmp_path / "logs"
    with pytest.raises(SystemExit) as exit_info:
        train_main(argv_of(files, logs, "-optimize", "--sampler", "grid"))
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "error: argument --sampler: invalid choice: 'grid'" in err and "Traceback" not in err
    assert not logs.exists()


# ------------------------------------------------------------------ good input passes
@pytest.mark.parametrize(
    "env, extra",
    [
        (ENV, ["-params", "n_steps:16", "policy_kwargs:dict(gnn_taps=3)", "--env-kwargs", "fov:5"]),
        (ENV, ["--phase", "self_interested", "-i", "team"]),
        (ENV, ["-optimize", "--n-trials", "2", "--eval-env-kwargs", "max_steps:8"]),
        (SCOUT_ID, ["--env-kwargs", "n_runners:3", "-params", "n_epochs:2"]),
    ],
)
def test_good_input_passes_and_leaves_the_random_state_alone(files, tmp_path, env, extra) -> None:
    """The checks build a probe env and model: nothing written, and the global random generators as they were."""
    import random

    import torch as th

    from zoo.train import prepare

    logs = tmp_path / "logs"
    extra = [str(files[arg]) if arg in files else arg for arg in extra]
    states = random.getstate(), np.random.get_state()[1].copy(), th.random.get_rng_state()
    prepared = prepare(argv_of(files, logs, *extra, env=env))
    assert prepared.argv[prepared.argv.index("--env") + 1] == env
    assert random.getstate() == states[0] and np.array_equal(np.random.get_state()[1], states[1])
    assert th.equal(th.random.get_rng_state(), states[2])
    assert not logs.exists()


# ------------------------------------------------------------------ the real command line
def command(*argv: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(
        [sys.executable, "-m", "zoo.train", *argv], cwd=REPO, capture_output=True, text=True, timeout=300, env=env
    )


@pytest.mark.parametrize(
    "family, extra, env, fragments",
    [
        pytest.param(
            "hyperparameter",
            ["-params", "lerning_rate:0.001"],
            ENV,
            ["-params", "did you mean learning_rate?"],
            marks=pytest.mark.slow,  # the same route as policy_kwargs' (each command takes ~4 s to import torch)
        ),
        ("policy_kwargs", ["-params", "policy_kwargs:dict(gnn_featurs=8)"], ENV, ["policy_kwargs", "gnn_featurs"]),
        pytest.param(
            "env_kwargs",
            ["--env-kwargs", "n_cooprative:2"],
            ENV,
            ["--env-kwargs for", "n_cooprative"],
            marks=pytest.mark.slow,  # the same route as the wrapped env's
        ),
        ("wrapped env_kwargs", ["--env-kwargs", "n_runnrs:2"], SCOUT_ID, ["--env-kwargs for", "n_runnrs"]),
        ("checkpoint", ["-i", "corrupt"], ENV, ["corrupt.zip is not a readable checkpoint"]),
        ("flag", ["--eval-episodes", "0"], ENV, ["--eval-episodes must be >= 1"]),
    ],
    ids=lambda value: value.replace(" ", "_") if isinstance(value, str) and "/" not in value else None,
)
def test_the_command_line_shows_one_line(files, tmp_path, family, extra, env, fragments) -> None:
    logs = tmp_path / "logs"
    extra = [str(files[arg]) if arg in files else arg for arg in extra]
    result = command(*argv_of(files, logs, *extra, env=env))
    assert result.returncode == 2, result.stderr[-2000:]
    one_error_line(result.stderr, *fragments)
    assert result.stdout == ""
    assert not logs.exists()
