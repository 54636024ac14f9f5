"""``python -m zoo.grid``: the pipeline's steps, bad input failing fast, and a grid run three ways.

The fast tests check the command line and the steps (they are the commands scripts/reproduce.sh ran,
so the committed records' commands come out again) without starting Ray. The slow ones run one tiny
pipeline serially, on Ray started in-process, and on a real cluster of separate processes on this
machine (``ray start --head`` plus one worker node, loopback only, dashboard off) whose worker is
killed with SIGKILL in the middle of a phase: the three give identical models, evaluations and
tables. ``.ci/run`` runs the slow ones.
"""

from __future__ import annotations

import contextlib
import csv
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pytest
import torch as th
import yaml
from test_zoo import TINY_NET, TINY_WORLD

from zoo.errors import ZooError
from zoo.grid import (
    Pipeline,
    Settings,
    Step,
    StepFailed,
    StepJob,
    StepKilled,
    clear_unresumable_run,
    parse,
    pipeline_folder,
    pipeline_steps,
    run_step,
)

REPO = Path(__file__).resolve().parent.parent
ENV = "AdvComm/CoverageMini-v0"
FOLDER = "AdvComm-CoverageMini-v0"


def grid(*args: str, timeout: float = 600, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """``python -m zoo.grid args`` from the repository root, as a user runs it."""
    return subprocess.run(
        [sys.executable, "-m", "zoo.grid", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "RAY_USAGE_STATS_ENABLED": "0", **(env or {})},
    )


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


# ---------------------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--tasks", "coverage,warehouse"], "--tasks: unknown 'warehouse'"),
        (["--tasks", ""], "--tasks must be a comma-separated list"),
        (["--tasks", "coverage", "--seeds", "0,x"], "--seeds must be non-negative integers"),
        (["--tasks", "coverage", "--seeds", "2-1"], "--seeds must be non-negative integers"),
        (["--tasks", "coverage", "--seeds", "0,1,0"], "--seeds names a seed twice"),
        (["--tasks", "coverage", "--recipes", "paper,rllib"], "--recipes: unknown 'rllib'"),
        (["--tasks", "split_coverage", "--scale", "medium"], "--scale medium exists for coverage and path_planning"),
        (["--tasks", "coverage", "--address", "localhost"], "--address must be HOST:PORT"),
        (["--tasks", "coverage", "--engine", "serial", "--num-cpus", "2"], "are the Ray engine's"),
        (["--tasks", "coverage", "--conf-file", "nowhere.yml"], "--conf-file nowhere.yml does not exist"),
    ],
)
def test_bad_input_is_named_before_anything_runs(args: list[str], message: str) -> None:
    with pytest.raises(ZooError, match=message.replace("(", r"\(")):
        parse(args)


def test_an_address_where_nothing_answers_fails_within_seconds(tmp_path: Path) -> None:
    start = time.monotonic()
    result = grid(
        "--tasks", "coverage", "--scale", "smoke", "-f", str(tmp_path), "--address", f"127.0.0.1:{free_port()}"
    )
    assert result.returncode == 2, result.stderr
    assert "error: nothing answers at --address 127.0.0.1:" in result.stderr
    assert time.monotonic() - start < 20  # the interpreter's start included; never a hang
    assert not any(tmp_path.iterdir())  # nothing written


# ---------------------------------------------------------------------------------------- the steps
def settings(**changes) -> Settings:
    values = dict(
        scale="medium",
        conf_file=Path("hyperparams/ppo_advcomm.yml"),
        episodes=100,
        interpret=True,
        n_timesteps=0,
        save_freq=None,
        gpus_per_phase=0.0,
    )
    return Settings(**{**values, **changes})


def test_the_steps_are_the_commands_the_committed_coverage_records_ran() -> None:
    """Coverage Medium seed 0 as docs/results/coverage/seed0/commands.txt lists it (bar the folder)."""
    committed = REPO / "docs/results/coverage/seed0/commands.txt"
    lines = [line.split(" ", 2)[2] for line in committed.read_text().splitlines() if line.startswith("+ ")]
    old = next(arg for arg in lines[0].split() if "/logs/" in arg)  # the reproduction's folder then
    folder = Path("/somewhere/coverage-medium-seed0")
    steps = pipeline_steps(Pipeline("coverage", "medium", 0, "paper", folder), settings())
    ours = {" ".join(step.argv).replace(str(folder), old) for step in steps}
    assert set(lines) <= ours  # every committed command is a step, word for word
    names = [step.name for step in steps]
    assert names[:3] == ["cooperative", "self_interested", "re_adapt"]
    assert {"evaluate_one_way_2", "evaluate_one_way_3", "table", "plot_training"} <= set(names)
    after = {step.name: step.after for step in steps}
    assert after["self_interested"] == ("cooperative",) and after["re_adapt"] == ("self_interested",)
    assert after["table"] == ("evaluate_1", "evaluate_2", "evaluate_3")
    assert after["interpret_2_gnn_global"] == ("self_interested",)
    budgets = {step.name: step.budget for step in steps if step.kind == "train"}
    assert budgets == {"cooperative": 200_000, "self_interested": 400_000, "re_adapt": 200_000}


def test_scales_recipes_and_tasks_change_what_they_should() -> None:
    folder = Path("/x")
    smoke = pipeline_steps(Pipeline("path_planning", "smoke", 1, "release", folder), settings(scale="smoke"))
    train = " ".join(smoke[0].argv)
    assert "--env AdvComm/PathPlanningMini-v0" in train and "--seed 1" in train
    assert "-params recipe:'release'" in train and "-n 2048" in train and "--save-freq 1024" in train
    assert smoke[0].budget == 2048
    assert "interpret_2_gnn_local" in [step.name for step in smoke]  # path planning's GNN target: the own goal
    external = pipeline_steps(Pipeline("mpe_spread", "mini", 0, "paper", folder), settings(scale="mini"))
    assert not [step for step in external if step.name.startswith("interpret")]  # it decodes grid views only
    assert "--env AdvComm/MPE-SimpleSpread-v0" in " ".join(external[0].argv)
    plain = pipeline_steps(Pipeline("coverage", "paper", 0, "paper", folder), settings(scale="paper", interpret=False))
    assert "-params" not in plain[0].argv and "-n" not in plain[0].argv and "--save-freq" not in plain[0].argv
    assert "--eval-freq 250000" in " ".join(plain[0].argv)
    gpu = pipeline_steps(Pipeline("coverage", "mini", 0, "paper", folder), settings(scale="mini", gpus_per_phase=1))
    assert "--device cuda" in " ".join(gpu[0].argv) and "--device" not in gpu[3].argv
    assert pipeline_folder(Path("logs"), "coverage", "mini", 2, "release") == Path("logs/coverage-mini-seed2-release")
    assert pipeline_folder(Path("logs"), "coverage", "mini", 2, "paper") == Path("logs/coverage-mini-seed2")


def job(tmp_path: Path, argv: tuple[str, ...], kind: str = "report", exp_id: int = 0) -> StepJob:
    step = Step("probe", argv, (), kind, exp_id)
    return StepJob("p", str(tmp_path), step, sys.executable, str(REPO))


def test_a_step_is_marked_logged_skipped_when_done_and_failures_are_told_apart(tmp_path: Path) -> None:
    probe = job(tmp_path, ("-c", "print('hello')"))
    record = run_step(probe)
    assert record["seconds"] >= 0 and (tmp_path / "results/steps/probe.done").is_file()
    assert "hello" in (tmp_path / "results/logs/probe.log").read_text()
    assert run_step(probe) == {"step": "probe", "skipped": True}
    with pytest.raises(StepFailed, match=r"p: probe exited with status 3; see .*probe\.log") as failed:
        run_step(job(tmp_path / "bad", ("-c", "raise SystemExit(3)")))
    assert not isinstance(failed.value, StepKilled)
    with pytest.raises(StepKilled):
        run_step(job(tmp_path / "killed", ("-c", "import os, signal; os.kill(os.getpid(), signal.SIGKILL)")))


def test_a_run_killed_before_its_first_checkpoint_is_cleared_and_one_with_a_checkpoint_kept(tmp_path: Path) -> None:
    argv = ("-m", "zoo.train", "--env", ENV)
    run = tmp_path / "ppo_advcomm" / f"{FOLDER}_1"
    (run / FOLDER).mkdir(parents=True)
    clear_unresumable_run(job(tmp_path, argv, "train", 1))
    assert not run.exists()  # else rl_zoo3 would number the phase's new run 2
    checkpoint = run / "checkpoints" / "checkpoint-1-steps-32"
    checkpoint.mkdir(parents=True)
    (checkpoint / "manifest.json").write_text("{}")
    clear_unresumable_run(job(tmp_path, argv, "train", 1))
    assert checkpoint.exists()  # the same command resumes it


# ---------------------------------------------------------------------------------------- three engines
def write_tiny_conf(path: Path) -> Path:
    entry = {
        "policy": "AdvCommPolicy",
        "n_envs": 2,
        "n_steps": 16,
        "batch_size": 16,
        "n_epochs": 1,
        "learning_rate": 0.001,
        "policy_kwargs": dict(TINY_NET),
        "env_kwargs": dict(TINY_WORLD),
        "phases": {
            "cooperative": {"n_timesteps": 64, "env_kwargs": {"inactive_agents": [0]}},
            "self_interested": {"n_timesteps": 64},
            "re_adapt": {"n_timesteps": 64},
        },
    }
    path.write_text(yaml.safe_dump({ENV: entry}))
    return path


TINY_GRID = ("--tasks", "coverage", "--seeds", "3", "--scale", "smoke", "--episodes", "4", "--no-interpret")


def results_of(folder: Path) -> dict[str, object]:
    """What must not depend on the engine: parameters, evaluations, tables (not clocks or logs)."""
    from sb3_advcomm.ppo import MultiAgentPPO

    pipeline = folder / "coverage-smoke-seed3"
    out: dict[str, object] = {}
    for exp_id in (1, 2, 3):
        run = pipeline / "ppo_advcomm" / f"{FOLDER}_{exp_id}"
        model = MultiAgentPPO.load(run / f"{FOLDER}.zip", device="cpu")
        out[f"params_{exp_id}"] = [param.detach().clone() for param in model.policy.parameters()]
        for name in ("evaluation.csv", "one_way.csv", "evaluations.npz", "evaluation_rewards.npz"):
            if (run / name).exists():
                out[f"{name}_{exp_id}"] = (
                    (run / name).read_bytes() if name.endswith(".csv") else dict(np.load(run / name))
                )
        with (run / "progress.csv").open() as handle:
            rows = list(csv.DictReader(handle))
        out[f"progress_{exp_id}"] = [{k: v for k, v in row.items() if not k.startswith("time/")} for row in rows]
    out["table1"] = (pipeline / "results" / "table1.csv").read_bytes()
    return out


def assert_same(a: dict[str, object], b: dict[str, object]) -> None:
    assert a.keys() == b.keys()
    for key, value in a.items():
        other = b[key]
        if key.startswith("params"):
            assert all(th.equal(x, y) for x, y in zip(value, other, strict=True)), key
        elif isinstance(value, dict):
            assert value.keys() == other.keys(), key
            for name in value:  # the agent's evaluation results are NaN in phase 1 (it is inactive)
                floats = np.issubdtype(value[name].dtype, np.floating)
                assert np.array_equal(value[name], other[name], equal_nan=floats), (key, name)
        else:
            assert value == other, key


@pytest.fixture(scope="module")
def tiny_conf(tmp_path_factory) -> Path:
    return write_tiny_conf(tmp_path_factory.mktemp("conf") / "tiny.yml")


@pytest.fixture(scope="module")
def serial_grid(tiny_conf, tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("serial")
    result = grid(*TINY_GRID, "--conf-file", str(tiny_conf), "-f", str(folder), "--engine", "serial", "-n", "256")
    assert result.returncode == 0, result.stdout + result.stderr
    return folder


@pytest.mark.slow
def test_a_grid_on_ray_equals_the_grid_run_serially_and_a_rerun_skips_it(serial_grid, tiny_conf, tmp_path) -> None:
    result = grid(*TINY_GRID, "--conf-file", str(tiny_conf), "-f", str(tmp_path), "--num-cpus", "2", "-n", "256")
    assert result.returncode == 0, result.stdout + result.stderr
    assert_same(results_of(tmp_path), results_of(serial_grid))
    pipeline = tmp_path / "coverage-smoke-seed3"
    timings = (pipeline / "results" / "timings.csv").read_text().splitlines()
    assert timings[0] == "step,seconds" and [row.split(",")[0] for row in timings[1:4]] == [
        "cooperative",
        "self_interested",
        "re_adapt",
    ]
    assert "commit: " in (pipeline / "results" / "machine.txt").read_text()
    before = sorted(path.name for path in (pipeline / "ppo_advcomm").iterdir())
    again = grid(*TINY_GRID, "--conf-file", str(tiny_conf), "-f", str(tmp_path), "--engine", "serial", "-n", "256")
    assert again.returncode == 0, again.stderr
    assert again.stdout.count("skipped") == len(timings) - 1  # every step finished before
    assert sorted(path.name for path in (pipeline / "ppo_advcomm").iterdir()) == before


def ray_command(*args: str, temp_dir: str) -> list[str]:
    return [
        str(Path(sys.executable).parent / "ray"),
        "start",
        *args,
        "--node-ip-address",
        "127.0.0.1",
        "--disable-usage-stats",
    ]


#: Set in the environment of the test cluster's ``ray start`` commands, so that every process they
#: start (whatever name Ray gives it) can be found and stopped.
CLUSTER_MARK = "SB3_ADVCOMM_TEST_CLUSTER"


def stop_cluster(mark: str) -> None:
    """Kill this test's Ray processes only (``ray stop`` would stop every Ray on the machine)."""
    needle = f"{CLUSTER_MARK}={mark}".encode()
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            environ = (entry / "environ").read_bytes()
        except OSError:
            continue
        if needle in environ.split(b"\0"):
            with contextlib.suppress(ProcessLookupError):
                os.kill(int(entry.name), signal.SIGKILL)


def training_process(folder: Path, phase: str) -> tuple[int, int] | None:
    """(pid, parent pid) of the zoo.train process of ``phase`` in ``folder``, if one runs."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().split(b"\0")
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        words = [word.decode(errors="replace") for word in cmdline]
        if "zoo.train" in words and str(folder) in " ".join(words) and phase in words:
            return int(entry.name), int(stat.rsplit(")", 1)[1].split()[1])
    return None


@pytest.mark.slow
def test_a_cluster_whose_worker_is_killed_mid_phase_completes_the_grid_identically(
    serial_grid, tiny_conf, tmp_path
) -> None:
    temp_dir = tempfile.mkdtemp(prefix="ray", dir="/tmp")  # short: Ray's socket paths must fit 107 bytes
    port, client = free_port(), free_port()
    ray = str(Path(sys.executable).parent / "ray")
    common = ["--node-ip-address", "127.0.0.1", "--disable-usage-stats"]
    # token authentication on every node (the head makes the token if there is none), the driver too
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_AUTH_MODE": "token", CLUSTER_MARK: temp_dir}
    try:
        head = [ray, "start", "--head", "--port", str(port), "--num-cpus", "0", "--include-dashboard", "false"]
        head += ["--ray-client-server-port", str(client), "--temp-dir", temp_dir, *common]
        subprocess.run(head, check=True, capture_output=True, timeout=120, env=env)
        worker = [ray, "start", "--address", f"127.0.0.1:{port}", "--num-cpus", "1", *common]
        subprocess.run(worker, check=True, capture_output=True, timeout=120, env=env)
        command = [sys.executable, "-m", "zoo.grid", *TINY_GRID, "--conf-file", str(tiny_conf), "-f", str(tmp_path)]
        command += ["--address", f"127.0.0.1:{port}", "-n", "256", "--save-freq", "32", "--no-progress"]
        driver = subprocess.Popen(
            command, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
        )
        run = tmp_path / "coverage-smoke-seed3" / "ppo_advcomm" / f"{FOLDER}_1"
        deadline, killed = time.monotonic() + 300, None
        while killed is None and time.monotonic() < deadline and driver.poll() is None:
            checkpoints = list((run / "checkpoints").glob("checkpoint-*")) if run.is_dir() else []
            found = training_process(tmp_path, "cooperative")
            if checkpoints and found and not (run / f"{FOLDER}.zip").exists():
                os.kill(found[1], signal.SIGKILL)  # the Ray worker running the phase; its child dies with it
                killed = found
            time.sleep(0.05)
        output, _ = driver.communicate(timeout=600)
        assert killed is not None, "the phase ended before it could be killed:\n" + output
        assert driver.returncode == 0, output
        log = (tmp_path / "coverage-smoke-seed3" / "results" / "logs" / "cooperative.log").read_text()
        assert "Resuming the unfinished run" in log  # the retried task went on from the checkpoint
        assert_same(results_of(tmp_path), results_of(serial_grid))
    finally:
        stop_cluster(temp_dir)
        shutil.rmtree(temp_dir, ignore_errors=True)
