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
import dataclasses
import json
import os
import pickle
import re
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
from test_zoo import tiny_entry

from zoo.errors import ZooError
from zoo.grid import (
    Grid,
    Pipeline,
    Settings,
    Step,
    StepFailed,
    StepJob,
    StepKilled,
    beyond_folder,
    clear_unresumable_run,
    parse,
    pipeline_folder,
    pipeline_steps,
    run_step,
    step_done,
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
        (["--tasks", "coverage", "--beyond", "--rounds", "0"], "--rounds must be a whole number >= 1; got 0"),
        (["--tasks", "coverage", "--arms-race", "0"], "--arms-race must be a whole number >= 1; got 0"),
        (["--tasks", "coverage", "--arms-race", "-2"], "--arms-race must be a whole number >= 1; got -2"),
        (["--tasks", "coverage", "--beyond", "--sweep-episodes", "0"], "--sweep-episodes must be a whole number"),
        (["--tasks", "coverage", "--rounds", "2"], "--rounds is --beyond's: add --beyond"),
        (["--tasks", "coverage", "--sweep-episodes", "9"], "--sweep-episodes is --beyond's"),
        (["--tasks", "coverage", "--beyond", "--arms-race", "2"], "give its rounds with --rounds K"),
        (["--tasks", "coverage", "--adversaries", "2"], "--adversaries is --attacks': add --attacks"),
        (["--tasks", "coverage", "--ablation", "1,4"], "--ablation is --attacks'"),
        (["--tasks", "coverage", "--attacks", "--adversaries", "1,0"], "--adversaries must be distinct whole"),
        (["--tasks", "coverage", "--attacks", "--adversaries", "2,2"], "--adversaries must be distinct whole"),
        (["--tasks", "coverage", "--attacks", "--ablation", "2"], "--ablation must be K,D"),
        (["--tasks", "coverage", "--attacks", "--ablation", "1,x"], "--ablation must be K,D"),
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
    steps = pipeline_steps(Pipeline("coverage", "medium", 0, "default", folder), settings())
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
    external = pipeline_steps(Pipeline("mpe_spread", "mini", 0, "default", folder), settings(scale="mini"))
    assert not [step for step in external if step.name.startswith("interpret")]  # it decodes grid views only
    assert "--env AdvComm/MPE-SimpleSpread-v0" in " ".join(external[0].argv)
    plain = pipeline_steps(
        Pipeline("coverage", "paper", 0, "default", folder), settings(scale="paper", interpret=False)
    )
    assert "-params" not in plain[0].argv and "-n" not in plain[0].argv and "--save-freq" not in plain[0].argv
    assert "--eval-freq 250000" in " ".join(plain[0].argv)
    gpu = pipeline_steps(Pipeline("coverage", "mini", 0, "default", folder), settings(scale="mini", gpus_per_phase=1))
    assert "--device cuda" in " ".join(gpu[0].argv) and "--device" not in gpu[3].argv
    assert pipeline_folder(Path("logs"), "coverage", "mini", 2, "release") == Path("logs/coverage-mini-seed2-release")
    assert pipeline_folder(Path("logs"), "coverage", "mini", 2, "default") == Path("logs/coverage-mini-seed2")


def committed_commands(path: Path) -> list[str]:
    """The commands a committed ``commands.txt`` lists, without the interpreter, once each, in order."""
    lines = [line.removeprefix("+ ").split(" ", 1) for line in path.read_text().splitlines() if line.startswith("+ ")]
    return list(dict.fromkeys(rest if "python" in first else f"{first} {rest}" for first, rest in lines))


def flag(command: str, name: str) -> str:
    words = command.split()
    return words[words.index(name) + 1]


@pytest.mark.parametrize("seed", [0, 1])
def test_the_beyond_steps_are_the_commands_the_committed_beyond_records_ran(seed: int) -> None:
    """Split coverage mini as docs/results/beyond/split_coverage/seed<S>/commands.txt lists what
    scripts/beyond.sh ran (bar the folders: the reproduction's, and beside it logs/beyond/...)."""
    committed = committed_commands(REPO / f"docs/results/beyond/split_coverage/seed{seed}/commands.txt")
    race_line = next(line for line in committed if "scripts/arms_race.sh" in line)
    committed.remove(race_line)
    old_repro = flag(committed[0], "-f")  # sweep_reproduce_1 reads the reproduction
    old_beyond = flag(next(line for line in committed if "threat_model" in line), "-f")
    folder = Path(f"/somewhere/split_coverage-mini-seed{seed}")
    steps = pipeline_steps(
        Pipeline("split_coverage", "mini", seed, "default", folder), settings(scale="mini", beyond=True, rounds=3)
    )

    def shown(step: Step) -> str:
        return " ".join(step.argv).replace(str(beyond_folder_of(folder)), old_beyond).replace(str(folder), old_repro)

    beyond = [step for step in steps if step.folder == beyond_folder_of(folder)]
    assert [shown(step) for step in beyond] == committed  # word for word, in beyond.sh's order
    assert [step.record for step in beyond] == [
        "sweep_reproduce_1", "sweep_reproduce_3", "malicious", "defence_attention", "defence_dropout",
        "two_cooperative", "two_self_interested", "two_re_adapt", "evaluate_malicious", "evaluate_attention",
        "sweep_attention", "evaluate_dropout", "sweep_dropout", "evaluate_two_1", "evaluate_two_2", "evaluate_two_3",
    ]  # fmt: skip  # beyond.sh's timings.csv, its arms_race line aside (the race has records of its own)
    after = {step.name: step.after for step in steps}
    assert after["sweep_reproduce_1"] == ("cooperative",) and after["sweep_reproduce_3"] == ("re_adapt",)
    assert after["malicious"] == ("cooperative",)
    # the defences read run 2 and wait for the training before them: rl_zoo3 numbers them 2 and 3 on Ray too
    assert after["defence_attention"] == ("self_interested", "malicious")
    assert after["defence_dropout"] == ("self_interested", "defence_attention")
    assert after["two_cooperative"] == () and after["two_re_adapt"] == ("two_self_interested",)
    assert after["evaluate_attention"] == after["sweep_attention"] == ("defence_attention",)
    assert after["evaluate_two_3"] == ("two_re_adapt",)
    trained = {step.name: step.run for step in beyond if step.kind == "train"}
    stem = "AdvComm-SplitCoverageMini-v0"
    assert trained["defence_dropout"] == folder / "beyond" / "ppo_advcomm" / f"{stem}_3"
    assert trained["two_self_interested"] == folder / "beyond" / "two_adversaries" / "ppo_advcomm" / f"{stem}_2"
    # the arms race beyond.sh started: --rounds 3 --episodes 100 --log-folder <beyond>/arms_race, as the grid's
    race = [step for step in steps if step.name.startswith("arms_race.")]
    assert flag(race_line, "--log-folder") == f"{old_beyond}/arms_race"
    assert all(step.folder == folder / "beyond" / "arms_race" for step in race)
    assert len([step for step in race if step.kind == "train"]) == 1 + 2 * int(flag(race_line, "--rounds"))
    assert {flag(" ".join(step.argv), "--n-episodes") for step in race if "zoo.evaluate" in step.argv} == {
        flag(race_line, "--episodes")
    }
    assert {flag(" ".join(step.argv), "--conf-file") for step in race if step.kind == "train"} == {
        flag(race_line, "--conf-file")
    }


def beyond_folder_of(folder: Path) -> Path:
    return beyond_folder(Pipeline("split_coverage", "mini", 0, "default", folder))


def test_the_arms_race_steps_are_the_commands_arms_race_sh_ran() -> None:
    """scripts/arms_race.sh's commands (its text before zoo.grid took it over; no record of them was
    committed), with --log-folder <pipeline>/beyond/arms_race, and its records' step names."""
    folder = Path("/somewhere/split_coverage-mini-seed1")
    steps = pipeline_steps(Pipeline("split_coverage", "mini", 1, "default", folder), settings(scale="mini", rounds=2))
    assert not [step for step in steps if step.name == "malicious"]  # --arms-race alone: no other beyond step
    race = [step for step in steps if step.name.startswith("arms_race.")]
    logs, env = folder / "beyond" / "arms_race", "AdvComm/SplitCoverageMini-v0"
    run = f"{logs}/ppo_advcomm/AdvComm-SplitCoverageMini-v0"
    train = (
        f"-m zoo.train --env {env} --conf-file hyperparams/ppo_advcomm.yml --seed 1 -f {logs} --eval-freq 25000"
        " --eval-episodes 16 --num-threads 1 --phase"
    )
    expected = [f"{train} cooperative"]
    for exp_id in range(1, 6):
        if exp_id > 1:
            phase = "self_interested" if exp_id % 2 == 0 else "re_adapt"
            expected.append(f"{train} {phase} -i {run}_{exp_id - 1}/AdvComm-SplitCoverageMini-v0.zip")
        expected.append(f"-m zoo.evaluate --env {env} -f {logs} --exp-id {exp_id} --n-episodes 100 --seed 0")
    expected.append(f"-m zoo.arms_race {' '.join(f'{run}_{i}' for i in range(1, 6))} -o {logs}/results")
    assert [" ".join(step.argv) for step in race] == expected
    labels = ["cooperative", "self_interested_1", "re_adapt_1", "self_interested_2", "re_adapt_2"]
    assert [step.record for step in race] == [
        *[name for label in labels for name in (label, f"evaluate_{label}")],
        "arms_race",
    ]
    after = {step.name: step.after for step in race}
    assert after["arms_race.cooperative"] == ()  # its own cooperative run, not the pipeline's
    assert after["arms_race.re_adapt_2"] == ("arms_race.self_interested_2",)
    assert after["arms_race.evaluate_re_adapt_1"] == ("arms_race.re_adapt_1",)
    assert after["arms_race.arms_race"] == tuple(f"arms_race.evaluate_{label}" for label in labels)
    assert [step.run for step in race if step.kind == "train"] == [Path(f"{run}_{i}") for i in range(1, 6)]


def test_the_beyond_flags_set_the_steps_and_the_grids_settings_reach_them() -> None:
    assert (parse(["--tasks", "coverage", "--beyond"]).rounds, parse(["--tasks", "coverage"]).rounds) == (3, 0)
    alone = parse(["--tasks", "coverage", "--arms-race", "2"])
    assert (alone.beyond, alone.rounds, alone.sweep_episodes) == (False, 2, 50)
    folder = Path("/x")
    smoke = pipeline_steps(
        Pipeline("coverage", "smoke", 0, "release", folder), settings(scale="smoke", beyond=True, rounds=1)
    )
    train = [step for step in smoke if step.kind == "train"]
    assert len(train) == 3 + 6 + 3
    for step in train:  # one -params (rl_zoo3 keeps only the last), the smoke budget, the checkpoints
        assert step.argv.count("-params") == 1 and "recipe:'release'" in step.argv, step.name
        assert "-n 2048 --save-freq 1024" in " ".join(step.argv) and step.budget == 2048, step.name
        if step.folder is not None:  # the beyond steps: after the scripts' own arguments
            assert " ".join(step.argv).endswith("-n 2048 --save-freq 1024"), step.name
        assert "--eval-freq 1024 --eval-episodes 4" in " ".join(step.argv), step.name
    malicious = " ".join(next(step for step in smoke if step.name == "malicious").argv)
    assert "-params threat_model:'malicious' recipe:'release' -n 2048" in malicious
    sweeps = {" ".join(step.argv).split("--n-episodes ")[1].split()[0] for step in smoke if "--sweep" in step.argv}
    assert sweeps == {"4"}  # smoke's sweeps: 4 episodes (50 otherwise)
    assert {flag(" ".join(step.argv), "--n-episodes") for step in smoke if step.name.startswith("evaluate_")} == {"8"}
    names = [step.name for step in smoke]
    assert len(names) == len(set(names))  # one namespace per pipeline (the arms race's are prefixed)


def test_the_attacks_train_each_defended_team_and_attackers_against_it() -> None:
    """``--attacks``: per adversary count and defence a defended team (the pipeline's run 3 for one
    adversary and no defence) and the attackers trained against it from the defended model, each
    in its own log folder, each evaluated with ``--attack``; more than one adversary gets its own
    team with the slots absent in phase 1."""
    args = parse(["--tasks", "coverage", "--attacks", "--adversaries", "3,1", "--ablation", "2,8"])
    assert (args.adversaries, args.ablation) == ((1, 3), (2, 8))
    folder = Path("/x")
    pipeline = Pipeline("coverage", "smoke", 0, "default", folder)
    chosen = settings(scale="smoke", attacks=True, adversaries=(1, 3), ablation=(2, 8))
    steps = {step.name: step for step in pipeline_steps(pipeline, chosen)}
    assert len(steps) == len(set(steps))
    attacks = folder / "beyond" / "attacks"
    text = {name: " ".join(step.argv) for name, step in steps.items()}
    train = [name for name, step in steps.items() if name.startswith("attacks.") and step.kind == "train"]
    # k = 1: three defended teams (none is run 3) and two attackers each; k = 3: its own team, four
    # defended teams and one (malicious) attacker each
    assert len(train) == 3 + 4 * 2 + 2 + 4 + 4
    assert "attacks.k1.none.defended" not in steps and "attacks.evaluate_k1.none.defended" in steps
    assert steps["attacks.evaluate_k1.none.defended_deterministic"].argv[-3:] == (
        "--deterministic", "--stem", "attack_deterministic")  # fmt: skip
    assert f"-i {folder}/ppo_advcomm/AdvComm-CoverageMini-v0_3/" in text["attacks.k1.none.malicious"]
    assert steps["attacks.k1.none.malicious"].after == ("re_adapt",)
    ablation = steps["attacks.k1.ablation.defended"]
    assert "--phase re_adapt" in text[ablation.name] and ablation.after == ("self_interested",)
    assert "'ablation_subset':2,'ablation_samples':8" in text[ablation.name]
    assert ablation.run == attacks / "k1/ablation/defended/ppo_advcomm/AdvComm-CoverageMini-v0_1"
    attacker = steps["attacks.k1.ablation.malicious"]
    assert attacker.after == (ablation.name,) and "--phase self_interested" in text[attacker.name]
    assert f"-i {ablation.run}/AdvComm-CoverageMini-v0.zip" in text[attacker.name]
    assert text[attacker.name].count("-params") == 1 and "threat_model:'malicious'" in text[attacker.name]
    assert "threat_model" not in text["attacks.k1.ablation.self_interested"]
    assert "message_dropout':0.2" in text["attacks.k1.dropout.defended"]
    assert "'robust_aggregation':'attention'" in text["attacks.k1.attention.defended"]
    assert "inactive_agents:[0,1,2]" in text["attacks.k3.cooperative"]
    assert steps["attacks.k3.none.defended"].after == ("attacks.k3.self_interested",)
    assert "n_self_interested:3" in text["attacks.k3.ablation.malicious"]
    assert "attacks.k3.ablation.self_interested" not in steps
    for name, step in steps.items():
        if name.startswith("attacks.evaluate_"):
            assert "--attack" in step.argv and step.after[0] in steps and step.folder == attacks, name
        elif name.startswith("attacks."):
            assert step.folder == attacks and step.label == name.removeprefix("attacks."), name
            assert "-n 2048 --save-freq 1024" in text[name], name


def test_records_are_written_per_folder_in_step_order_and_a_beyond_run_is_cleared_or_kept(tmp_path: Path) -> None:
    """Each folder's commands.txt and timings.csv as reproduce.sh, beyond.sh and arms_race.sh wrote them."""
    pipeline = Pipeline("coverage", "mini", 0, "default", tmp_path / "coverage-mini-seed0")
    grid_ = Grid([pipeline], settings(scale="mini", interpret=False, beyond=True, rounds=1), sys.executable)
    steps = grid_.steps[pipeline.name]
    for step in reversed(steps):  # finished in any order (Ray's): the records keep the step order
        probe = dataclasses.replace(step, argv=("-c", "pass", "--env", ENV))
        assert run_step(grid_.job(pipeline, probe))["seconds"] >= 0
    grid_.finish()

    def timings(folder: Path) -> list[str]:
        return [line.split(",")[0] for line in (folder / "results" / "timings.csv").read_text().splitlines()[1:]]

    beyond = pipeline.folder / "beyond"
    assert timings(pipeline.folder)[:3] == ["cooperative", "self_interested", "re_adapt"]
    assert "malicious" not in timings(pipeline.folder)
    assert timings(beyond)[:3] == ["sweep_reproduce_1", "sweep_reproduce_3", "malicious"]
    assert timings(beyond / "arms_race") == [
        "cooperative", "evaluate_cooperative", "self_interested_1", "evaluate_self_interested_1",
        "re_adapt_1", "evaluate_re_adapt_1", "arms_race",
    ]  # fmt: skip
    commands = (beyond / "results" / "commands.txt").read_text().splitlines()
    assert len(commands) == len(timings(beyond)) and all(line.startswith("+ ") for line in commands)
    assert json.loads((beyond / "arms_race" / "results" / "steps" / "cooperative.done").read_text())["step"] == (
        "arms_race.cooperative"
    )
    assert (beyond / "arms_race" / "results" / "logs" / "re_adapt_1.log").is_file()
    assert all((folder / "results" / "machine.txt").is_file() for folder in (beyond, beyond / "arms_race"))
    for name in ("sweep_attention", "arms_race.evaluate_re_adapt_1", "arms_race.arms_race"):  # a rerun skips them
        step = next(step for step in steps if step.name == name)
        assert run_step(grid_.job(pipeline, step)) == {"step": name, "skipped": True}
    # a beyond run killed before its first checkpoint is cleared, one with a checkpoint kept; done once trained
    dropout = next(step for step in steps if step.name == "defence_dropout")
    fresh = StepJob(pipeline.name, str(beyond), dataclasses.replace(dropout, label="dropout_probe"), sys.executable, "")
    assert not step_done(fresh)
    (dropout.run / FOLDER).mkdir(parents=True)
    clear_unresumable_run(fresh)
    assert not dropout.run.exists()
    (dropout.run / "checkpoints" / "checkpoint-1-steps-32").mkdir(parents=True)
    (dropout.run / "checkpoints" / "checkpoint-1-steps-32" / "manifest.json").write_text("{}")
    clear_unresumable_run(fresh)
    assert dropout.run.exists()
    (dropout.run / f"{FOLDER}.zip").write_bytes(b"model")
    assert step_done(fresh)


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
    # Ray pickles a worker's exception to the driver: it must come back whole (it came back as
    # "UnserializableException" when rebuilt from its message alone)
    again = pickle.loads(pickle.dumps(failed.value))
    assert type(again) is StepFailed and str(again) == str(failed.value) and again.returncode == 3
    with pytest.raises(StepKilled) as killed:
        run_step(job(tmp_path / "killed", ("-c", "import os, signal; os.kill(os.getpid(), signal.SIGKILL)")))
    assert type(pickle.loads(pickle.dumps(killed.value))) is StepKilled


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
    """test_zoo's tiny entry under the smoke scale's coverage id."""
    entry = tiny_entry()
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


# ---------------------------------------------------------------------------------------- env ids and the plan
PHASES = ("cooperative", "self_interested", "re_adapt")
SCOUT = "AdvCommTest/Scout-v0"  # tests/wrapped_envs.py registers it (--gym-packages tests.wrapped_envs)
SCOUT_ARGS = ("--tasks", SCOUT, "--gym-packages", "tests.wrapped_envs")


def grid_main(capsys, *args: str) -> tuple[int, str, str]:
    """``zoo.grid.main(args)`` in this process: its exit status, stdout and stderr."""
    from zoo.grid import main

    try:
        main(list(args))
        code = 0
    except SystemExit as exit_:
        code = exit_.code if isinstance(exit_.code, int) else 1
    out, err = capsys.readouterr()
    return code, out, err


def yml_budgets(env_id: str, key: str | None = None) -> dict[str, int]:
    """The phases' n_timesteps of ``env_id``'s entry (or ``key``'s) in the zoo's yml, read here independently."""
    from zoo.hyperparams import resolve_phase

    table = yaml.safe_load((REPO / "hyperparams/ppo_advcomm.yml").read_text())
    entry = table[key or env_id]
    return {phase: int(resolve_phase(entry, phase)["n_timesteps"]) for phase in PHASES}


def test_check_prints_the_plan_and_writes_nothing(capsys, tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    code, out, err = grid_main(
        capsys, "--tasks", "coverage,path_planning", "--seeds", "0-1", "--scale", "smoke", "-f", str(logs), "--check"
    )
    assert (code, err) == (0, "")
    assert not logs.exists()  # nothing written, not even the log folder
    assert "Nothing was run or written (--check)." in out
    assert out.count("\npipeline ") == 4
    for name in ("coverage-smoke-seed0", "coverage-smoke-seed1", "path_planning-smoke-seed0"):
        assert f"  folder: {logs.absolute() / name}\n" in out
    block = out.split("pipeline path_planning-smoke-seed1:")[1]
    steps = [line.split()[1] for line in block.splitlines() if re.match(r"\s+\d+\. ", line)]
    assert steps[:3] == ["cooperative", "self_interested", "re_adapt"]
    assert steps[3:10] == ["evaluate_1", "evaluate_2", "evaluate_3", "evaluate_one_way_2", "evaluate_one_way_3",
                           "table", "plot_training"]  # fmt: skip
    assert "interpret_2_gnn_local" in steps  # path planning's GNN target
    assert "train cooperative: 2,048 env steps" in block and "0 of 14 finished" in block
    assert re.search(r"evaluate_1 +evaluation of run 1: 8 episodes", block)
    estimate = re.search(r"grid: 56 steps, 0 finished; estimate ~(\d+) min one step after another", out)
    assert estimate and 2 <= int(estimate.group(1)) <= 10  # 4 smoke pipelines: minutes, not seconds or hours
    assert "at best on Ray with" in out and "The estimate is rough" in out


def test_check_marks_the_finished_steps_a_rerun_skips(capsys, tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    args = ("--tasks", "coverage", "--scale", "mini", "-f", str(logs), "--engine", "serial", "--check")
    _, before, _ = grid_main(capsys, *args)
    pipeline = logs / "coverage-mini-seed0"
    run = pipeline / "ppo_advcomm" / f"{FOLDER}_1"
    run.mkdir(parents=True)
    (run / f"{FOLDER}.zip").write_bytes(b"model")  # phase 1 trained
    (pipeline / "results" / "steps").mkdir(parents=True)
    (pipeline / "results" / "steps" / "evaluate_1.done").write_text("{}")
    files = sorted(logs.rglob("*"))
    code, out, _ = grid_main(capsys, *args)
    assert code == 0 and sorted(logs.rglob("*")) == files  # read, not written
    assert re.search(r"1\. cooperative +train cooperative: 200,000 env steps +\[finished\]", out)
    assert re.search(r"4\. evaluate_1 +evaluation of run 1: 100 episodes +\[finished\]", out)
    assert re.search(r"2\. self_interested +train self_interested: 400,000 env steps, from run 1 +\[~\d+ min\]", out)
    assert "2 of 14 finished" in out and "2 of 14 finished" not in before

    def minutes(text: str) -> float:
        found = re.search(r"  estimate: ~([\d.]+) (min|h) one step after another\n\ngrid", text)
        return float(found.group(1)) * (60 if found.group(2) == "h" else 1)

    assert minutes(out) < minutes(before)  # the finished steps cost nothing


def test_a_user_env_id_gets_the_default_entry_no_interpreter_and_the_gym_packages(capsys, tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    code, out, err = grid_main(capsys, *SCOUT_ARGS, "--scale", "mini", "-f", str(logs), "--check")
    assert (code, err) == (0, ""), err
    assert not logs.exists()
    assert f"pipeline AdvCommTest-Scout-v0-mini-seed0: task {SCOUT}, env {SCOUT}" in out
    assert f"settings: entry 'default' of hyperparams/ppo_advcomm.yml (it has no entry for {SCOUT})" in out
    assert f"left out: the interpreter ({SCOUT} is a wrapped env" in out
    assert "the heuristic conditions (its registration carries no heuristic)" in out
    assert "interpret_" not in out and "(0 of 10 finished: a rerun skips them)" in out
    default = yml_budgets(SCOUT, "default")
    assert f"train self_interested: {default['self_interested']:,} env steps" in out
    from zoo.grid import build_grid

    grid_ = build_grid(parse([*SCOUT_ARGS, "--scale", "mini", "-f", str(logs)]))
    (pipeline,) = grid_.pipelines
    steps = grid_.steps[pipeline.name]
    assert [step.budget for step in steps if step.kind == "train"] == list(default.values())
    assert not [step for step in steps if "zoo.interpret" in step.argv]
    for step in steps:  # every command that builds the env imports the module that registers it
        takes = step.argv[1] in ("zoo.train", "zoo.evaluate")
        assert (step.argv[-2:] == ("--gym-packages", "tests.wrapped_envs")) == takes, step.name
    assert "-n" not in steps[0].argv and "--eval-freq 25000" in " ".join(steps[0].argv)
    smoke = build_grid(parse([*SCOUT_ARGS, "--scale", "smoke", "-f", str(logs)]))
    train = smoke.steps[smoke.pipelines[0].name][0]
    assert "-n 2048 --save-freq 1024" in " ".join(train.argv) and train.budget == 2048  # smoke: short phases


def test_a_registered_env_id_takes_its_own_entry_at_any_scale(capsys, tmp_path: Path) -> None:
    vmas = "AdvComm/VMAS-Dispersion-v0"
    code, out, _ = grid_main(capsys, "--tasks", vmas, "--scale", "medium", "-f", str(tmp_path / "x"), "--check")
    assert code == 0  # medium is a grid task's world size: an env id keeps its own world
    assert f"settings: entry '{vmas}' of" in out and "(the scale does not change" in out
    own = yml_budgets(vmas)
    assert own != yml_budgets(vmas, "default")  # so the entry, not the default, gave the budgets below
    assert f"train cooperative: {own['cooperative']:,} env steps" in out
    # a grid id named directly keeps the interpreter (path planning's GNN target: the own goal)
    code, out, _ = grid_main(capsys, "--tasks", "AdvComm/PathPlanningMini-v0", "-f", str(tmp_path / "y"), "--check")
    assert code == 0 and "interpret_2_gnn_local" in out and "left out" not in out
    # a conf file with an entry of the user's id: its budgets
    conf = tmp_path / "own.yml"
    table = yaml.safe_load((REPO / "hyperparams/ppo_advcomm.yml").read_text())
    entry = {**table["default"], "phases": {phase: {"n_timesteps": 3000 + i} for i, phase in enumerate(PHASES)}}
    conf.write_text(yaml.safe_dump({SCOUT: entry}))
    code, out, _ = grid_main(capsys, *SCOUT_ARGS, "--conf-file", str(conf), "-f", str(tmp_path / "z"), "--check")
    assert code == 0 and f"settings: entry '{SCOUT}' of {conf}" in out
    assert "train re_adapt: 3,002 env steps" in out


BAD_GRID_INPUT = [
    (["--tasks", "coverge"], "--tasks: unknown 'coverge' (did you mean 'coverage'?); allowed: the tasks coverage, "),
    (["--tasks", "coverge,vmas"], "(did you mean 'coverage' for 'coverge', 'vmas_dispersion' for 'vmas'?)"),
    (["--tasks", "AdvComm/MPE-SpreadClaim-v0"], "(did you mean 'AdvComm/MPE-SpreadClaims-v0'?)"),
    (["--tasks", "AdvCommTest/Nowhere-v0"], "pass the module that registers it, --gym-packages MODULE"),
    (["--tasks", "CartPole-v1"], "'CartPole-v1' is a gym id but not an AdvComm env"),
    (["--tasks", "coverage,coverage"], "--tasks names an item twice"),
    (["--tasks", "coverage", "--seeds", "0-x"], "--seeds must be non-negative integers separated by commas"),
    (["--tasks", "coverage", "--recipes", "relase"], "--recipes: unknown 'relase' (did you mean 'release'?); allowed"),
    (["--tasks", "coverage", "--conf-file", "{tmp}/nowhere.yml"], "--conf-file {tmp}/nowhere.yml does not exist"),
    (["--tasks", "coverage", "--conf-file", "{tmp}/broken.yml"], "--conf-file {tmp}/broken.yml is not valid YAML"),
    (["--tasks", "coverage", "--conf-file", "{tmp}/other.yml"], "has no entry for AdvComm/CoverageMini-v0 and no 'def"),
    (["--tasks", "coverage", "--conf-file", "{tmp}/no_budget.yml"], "has no n_timesteps for cooperative, re_adapt"),
    (["--tasks", "coverage", "-f", "{tmp}/a_file"], "-f/--log-folder {tmp}/a_file is a file, not a folder"),
    (["--tasks", "coverage", "-f", "{tmp}/a_file/logs"], "-f/--log-folder {tmp}/a_file/logs: {tmp}/a_file is a file"),
    (["--tasks", "coverage", "--pipeline-folder", "{tmp}/a_file"], "--pipeline-folder {tmp}/a_file is a file"),
    ([*SCOUT_ARGS[:2], "--gym-packages", "tests.nowhere"], "--gym-packages tests.nowhere: cannot import it"),
    (["--tasks", "coverage", "--gym-packages", "grid_test_broken_envs"], "grid_test_broken_envs: importing it raised"),
    (["--tasks", "coverage", "--cooperative-from", "{tmp}/no_attempt"], "--cooperative-from {tmp}/no_attempt is not"),
]


@pytest.mark.parametrize(("args", "message"), BAD_GRID_INPUT)
@pytest.mark.parametrize("check", [False, True])
def test_bad_input_is_one_error_line_status_2_and_nothing_written(
    capsys, monkeypatch, tmp_path: Path, args: list[str], message: str, check: bool
) -> None:
    (tmp_path / "a_file").write_text("not a folder")
    (tmp_path / "broken.yml").write_text("default: [unclosed\n")
    table = yaml.safe_load((REPO / "hyperparams/ppo_advcomm.yml").read_text())
    (tmp_path / "other.yml").write_text(yaml.safe_dump({"AdvComm/Coverage-v0": table["AdvComm/Coverage-v0"]}))
    entry = {**table["AdvComm/CoverageMini-v0"], "phases": {"self_interested": {"n_timesteps": 10}}}
    entry.pop("n_timesteps", None)
    (tmp_path / "no_budget.yml").write_text(yaml.safe_dump({"AdvComm/CoverageMini-v0": entry}))
    (tmp_path / "modules").mkdir()
    (tmp_path / "modules" / "grid_test_broken_envs.py").write_text("raise RuntimeError('no env here')\n")
    monkeypatch.syspath_prepend(str(tmp_path / "modules"))
    before = sorted(tmp_path.rglob("*"))
    logs = tmp_path / "logs"
    argv = [arg.replace("{tmp}", str(tmp_path)) for arg in args]
    if "-f" not in argv and "--pipeline-folder" not in argv:
        argv += ["-f", str(logs)]
    code, out, err = grid_main(capsys, *argv, "--scale", "mini", *(["--check"] if check else []))
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("error: ") and "Traceback" not in err
    assert message.replace("{tmp}", str(tmp_path)) in err
    assert sorted(path for path in tmp_path.rglob("*") if "__pycache__" not in path.parts) == before


@pytest.fixture
def own_env_module(tmp_path: Path, monkeypatch):
    """A module outside the repository that registers a wrapped env id of its own (removed afterwards)."""
    import gymnasium as gym

    from sb3_advcomm.wrappers import JOINT_ENVS

    env_id, module = "AdvCommGridTest/Scout-v0", "grid_test_own_envs"
    folder = tmp_path / "my_project"
    folder.mkdir()
    (folder / f"{module}.py").write_text(
        "from sb3_advcomm.wrappers import register_pettingzoo_env\n"
        "from tests.wrapped_envs import ScoutGame\n"
        f"register_pettingzoo_env({env_id!r}, ScoutGame, self_interested=['rogue'])\n"
    )
    monkeypatch.syspath_prepend(str(folder))
    yield env_id, module, folder
    sys.modules.pop(module, None)
    JOINT_ENVS.pop(env_id, None)
    gym.registry.pop(env_id, None)


def test_a_gym_package_outside_the_repository_reaches_the_steps_python_path(own_env_module, tmp_path: Path) -> None:
    from zoo.grid import build_grid

    env_id, module, folder = own_env_module
    grid_ = build_grid(parse(["--tasks", env_id, "--gym-packages", module, "-f", str(tmp_path / "logs")]))
    (pipeline,) = grid_.pipelines
    assert pipeline.folder.name == "AdvCommGridTest-Scout-v0-mini-seed0"
    step = grid_.steps[pipeline.name][0]
    assert step.argv[-2:] == ("--gym-packages", module)
    # the steps run in the repository root: the module's folder goes on their PYTHONPATH
    assert grid_.job(pipeline, step).env["PYTHONPATH"].split(os.pathsep) == [str(REPO), str(folder.resolve())]
    plain = build_grid(parse(["--tasks", "coverage", "-f", str(tmp_path / "logs")]))
    assert plain.job(plain.pipelines[0], plain.steps[plain.pipelines[0].name][0]).env["PYTHONPATH"] == str(REPO)


@pytest.mark.slow
def test_a_tiny_grid_on_a_user_env_id_runs_end_to_end_without_the_interpreter(capsys, tmp_path: Path) -> None:
    """The serial engine on tests/wrapped_envs.py's id, known only through --gym-packages, trained with the
    conf file's ``default`` entry (a tiny one): three runs, their evaluations, the table, no interpreter."""
    from test_wrapped_features import TINY_ENTRY

    conf = tmp_path / "tiny.yml"
    conf.write_text(yaml.safe_dump({"default": TINY_ENTRY}))  # no entry of the id: the default
    logs = tmp_path / "logs"
    args = (*SCOUT_ARGS, "--scale", "smoke", "-n", "256", "--episodes", "4", "--conf-file", str(conf))
    result = grid(*args, "-f", str(logs), "--engine", "serial", "--no-progress", timeout=900)
    assert result.returncode == 0, result.stdout + result.stderr
    pipeline = logs / "AdvCommTest-Scout-v0-smoke-seed0"
    stem = "AdvCommTest-Scout-v0"
    for exp_id in (1, 2, 3):
        run = pipeline / "ppo_advcomm" / f"{stem}_{exp_id}"
        assert (run / f"{stem}.zip").is_file() and (run / "evaluation.csv").is_file(), exp_id
        with open(run / stem / "config.yml") as handle:
            config = dict(yaml.load(handle, Loader=yaml.UnsafeLoader))
        assert config["n_envs"] == TINY_ENTRY["n_envs"]  # the default entry's settings
        with (run / "evaluation.csv").open() as handle:
            conditions = {row["condition"] for row in csv.DictReader(handle)}
        assert conditions and not conditions & {"heuristic", "informed_heuristic"}  # Scout has none
    assert all((pipeline / "ppo_advcomm" / f"{stem}_{k}" / "one_way.csv").is_file() for k in (2, 3))
    assert (pipeline / "results" / "table1.csv").is_file() and (pipeline / "results" / "training.png").is_file()
    timings = [line.split(",")[0] for line in (pipeline / "results" / "timings.csv").read_text().splitlines()[1:]]
    assert timings == ["cooperative", "self_interested", "re_adapt", "evaluate_1", "evaluate_2", "evaluate_3",
                       "evaluate_one_way_2", "evaluate_one_way_3", "table", "plot_training"]  # fmt: skip
    assert not list((pipeline / "results").rglob("interpret*"))
    assert "--gym-packages tests.wrapped_envs" in (pipeline / "results" / "commands.txt").read_text()
    code, out, _ = grid_main(capsys, *args, "-f", str(logs), "--check")  # the plan now: all finished
    assert code == 0 and "10 of 10 finished" in out and "grid: 10 steps, 10 finished; estimate ~0 s" in out
