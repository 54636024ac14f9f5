"""The zoo face: python -m zoo.train / zoo.enjoy / zoo.record_video and tuning, run as a user runs them.

Subprocess runs with tiny worlds and step counts (as rl_zoo3's own tests do); in-process checks of
the yml, the phase resolution and the sampler.
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import optuna
import pytest
import torch as th
import yaml

from sb3_advcomm.defences import MessageDropout, TrustWeights
from sb3_advcomm.envs.config import REGISTERED
from sb3_advcomm.evaluation import ATTACK_CONDITIONS, ONE_WAY_CONDITIONS
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.roles import COOPERATIVE, PHASES, SELF_INTERESTED
from sb3_advcomm.wrappers import JOINT_ENVS
from zoo.errors import ZooError
from zoo.evaluate import main as evaluate_main
from zoo.experiment import AdvCommExperimentManager
from zoo.hyperparams import resolve_phase
from zoo.playback import role_returns
from zoo.registration import DEFAULT_CONF_FILE, register
from zoo.train import main as train_main
from zoo.train import postgresql_url, prepare
from zoo.tuning import convert_ppo_advcomm_params, learning_role_return, sample_ppo_advcomm_params

REPO = Path(__file__).resolve().parent.parent
ENV = "AdvComm/Coverage-v0"
FOLDER = "AdvComm-Coverage-v0"
TINY_WORLD = {"world_size": 8, "fov": 5, "n_cooperative": 2, "max_steps": 16}
TINY_NET = {
    "gnn_features": 8,
    "cnn_filters": [[4, 2, 2]],
    "critic_cnn_filters": [[4, 2, 2]],
    "actor_hidden": [8],
    "critic_hidden": [8],
}


def tiny_entry() -> dict:
    return {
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


def run(module: str, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """``python -m module args`` from the repository root, as a user runs it."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    return subprocess.run(
        [sys.executable, "-m", module, *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def ok(result: subprocess.CompletedProcess) -> str:
    assert result.returncode == 0, f"exit {result.returncode}\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result.stdout


def one_line_error(result: subprocess.CompletedProcess, *fragments: str) -> None:
    assert result.returncode != 0, result.stdout[-2000:]
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("error: ") and "Traceback" not in result.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def load_yml(path: Path) -> dict:
    with open(path) as file:
        return dict(yaml.load(file, Loader=yaml.UnsafeLoader))


def train_args(conf: Path, logs: Path, *extra: str) -> list[str]:
    return [
        "--algo", "ppo_advcomm", "--env", ENV, "--conf-file", str(conf), "-f", str(logs), "--seed", "1",
        "--eval-freq", "32", "--eval-episodes", "2", "--num-threads", "1", *extra,
    ]  # fmt: skip


def coop_params(model: MultiAgentPPO, role: str = COOPERATIVE) -> list[th.Tensor]:
    return [p.detach().clone() for p in model.policy.parameters_of(role)]


def identical(a: list[th.Tensor], b: list[th.Tensor]) -> bool:
    return len(a) == len(b) and all(th.equal(x, y) for x, y in zip(a, b, strict=True))


@pytest.fixture(scope="module")
def workspace(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("zoo")
    (root / "tiny.yml").write_text(yaml.safe_dump({ENV: tiny_entry(), "AdvComm/SplitCoverage-v0": tiny_entry()}))
    return root


@pytest.fixture(scope="module")
def phase1(workspace) -> tuple[Path, str]:
    """One tiny cooperative run (``logs/ppo_advcomm/AdvComm-Coverage-v0_1``) and its stdout."""
    logs = workspace / "logs"
    out = ok(run("zoo.train", *train_args(workspace / "tiny.yml", logs)))
    return logs / "ppo_advcomm" / f"{FOLDER}_1", out


# ---------------------------------------------------------------------------------------- fast
def test_train_keeps_rl_zoo3_layout_and_records_the_phase(phase1) -> None:
    run_dir, out = phase1
    params = run_dir / FOLDER
    files = [f"{FOLDER}.zip", "best_model.zip", "evaluations.npz", "monitor.csv"]
    files += [f"{FOLDER}/config.yml", f"{FOLDER}/args.yml", f"{FOLDER}/command.txt"]
    for name in files:
        assert (run_dir / name).is_file(), name
    args = load_yml(params / "args.yml")
    assert args["phase"] == "cooperative" and args["algo"] == "ppo_advcomm"
    assert args["deterministic_eval"] is False  # the periodic evaluation samples, as the protocol
    # The phase's env settings reach the training env and, with evaluation rules, the eval env.
    assert args["env_kwargs"] == {**TINY_WORLD, "inactive_agents": [0]}
    assert args["eval_env_kwargs"] == {
        **TINY_WORLD, "inactive_agents": [0], "early_termination": False, "ensure_connectivity": False,
    }  # fmt: skip
    config = load_yml(params / "config.yml")
    assert config["phase"] == "cooperative" and config["n_timesteps"] == 64
    assert config["policy_kwargs"]["gnn_features"] == 8
    evaluations = np.load(run_dir / "evaluations.npz")
    assert evaluations["results_cooperative"].shape == (2, 2)  # 2 evaluations x 2 episodes
    assert np.isnan(evaluations["results_self_interested"]).all()  # agent 0 inactive in phase 1
    assert (evaluations["ep_lengths"] == 16).all()  # fixed-length evaluation episodes
    assert "mean return per role: cooperative=" in out
    model = MultiAgentPPO.load(run_dir / f"{FOLDER}.zip")
    assert model.phase == "cooperative" and model.zoo_env_id == ENV
    assert model.policy.n_agents == 3 and model.policy.gnn_features == 8


def test_unknown_phase_is_one_line() -> None:
    one_line_error(run("zoo.train", "--env", ENV, "--phase", "betrayal"), "--phase", "betrayal", "cooperative")


@pytest.mark.parametrize(
    "argv, fragment",
    [
        (["--env", ENV, "--phase", "self_interested"], "pass its checkpoint with -i"),
        (["--env", ENV, "--phase", "re_adapt"], "pass its checkpoint with -i"),
        (["--env", ENV, "-i", "missing.zip"], "existing .zip"),
        (["--env", "AdvComm/Coverag-v0"], "did you mean AdvComm/Coverage-v0"),
        (["--env", ENV, "--algo", "ppo"], "python -m rl_zoo3.train"),
        (["--env", ENV, "--tuning-objective", "luck"], "must be one of role_return, comms_gap, adv_gain"),
        (["--env", ENV, "--phase", "re_adapt", "--tuning-objective", "comms_gap"], "scores a cooperative team"),
        (["--env", ENV, "--tuning-objective", "adv_gain"], "scores a self-interested agent"),
        (["--env", ENV, "-params", "recipe:release"], "-params 'recipe:release': the value after ':'"),
        (["--env", ENV, "-params", "n_steps:8", "recipe:release"], "-params \"recipe:'release'\""),
        (["--env", ENV, "--hyperparams", "n_steps"], "-params takes KEY:VALUE items"),
        (["--env", ENV, "--env-kwargs", "layout:warehouse"], "--env-kwargs 'layout:warehouse'"),
        (["--env", ENV, "--eval-env-kwargs", "max_steps"], "--eval-env-kwargs takes KEY:VALUE items"),
    ],
)
def test_bad_arguments_are_rejected_before_training(argv, fragment) -> None:
    with pytest.raises(ZooError, match=fragment.replace(".", r"\.")):
        prepare(argv)


def test_checkpoint_from_another_agent_count_is_one_line(phase1, workspace) -> None:
    run_dir, _ = phase1
    logs = workspace / "logs_bad"
    args = train_args(workspace / "tiny.yml", logs, "--phase", "self_interested", "-i", str(run_dir / f"{FOLDER}.zip"))
    one_line_error(run("zoo.train", *args, "--env-kwargs", "n_cooperative:3"), "has 3 agents", "has 4")
    assert not list((logs / "ppo_advcomm").glob(f"{FOLDER}_*"))  # no run folder left behind


def test_checkpoint_from_another_env_is_one_line(phase1, workspace) -> None:
    run_dir, _ = phase1
    args = train_args(workspace / "tiny.yml", workspace / "logs_bad", "-i", str(run_dir / f"{FOLDER}.zip"))
    args[args.index(ENV)] = "AdvComm/SplitCoverage-v0"
    one_line_error(run("zoo.train", *args, "--phase", "self_interested"), f"trained on {ENV}")


def test_a_second_self_interested_phase_from_a_re_adapt_checkpoint_does_not_copy_the_team(
    phase1, workspace, monkeypatch
) -> None:
    """An arms race's round 2 (zoo.grid --arms-race): ``--phase self_interested -i`` a re-adapt model keeps
    the self-interested agent it was trained with (with the recipe's ``self_interested_init="copy"`` the team is copied
    into it only on the first entry).

    zoo.train runs in this process (a subprocess would take most of the time importing torch)."""
    run_dir, _ = phase1
    model = MultiAgentPPO.load(
        run_dir / f"{FOLDER}.zip", phase="self_interested", recipe={"self_interested_init": "copy"}
    )
    with th.no_grad():
        for param in model.policy.parameters_of(SELF_INTERESTED):
            param.add_(1.0)  # stands for the self-interested training: no longer the team's
    model.phase = "re_adapt"
    model.enter_phase()
    model.save(workspace / "re_adapt.zip")
    logs = workspace / "logs_round2"
    # Learning rate 0: the run's parameters are those it started from, so the start can be read back.
    args = ["--phase", "self_interested", "-i", str(workspace / "re_adapt.zip"), "-params", "learning_rate:0.0"]
    monkeypatch.setattr(sys, "argv", list(sys.argv))  # zoo.train hands rl_zoo3 its argv through sys.argv
    threads = th.get_num_threads()  # and rl_zoo3 sets --num-threads on this process
    try:
        train_main(train_args(workspace / "tiny.yml", logs, *args, "--eval-freq", "-1"))
    finally:
        th.set_num_threads(threads)
    started = MultiAgentPPO.load(logs / "ppo_advcomm" / f"{FOLDER}_1" / f"{FOLDER}.zip")
    assert started.phase == "self_interested" and started.self_interested_initialized
    assert identical(coop_params(model, SELF_INTERESTED), coop_params(started, SELF_INTERESTED))
    assert not identical(coop_params(model), coop_params(started, SELF_INTERESTED))
    assert identical(coop_params(model), coop_params(started))


def test_training_evaluation_samples_unless_deterministic_eval_is_asked(tmp_path) -> None:
    """rl_zoo3 evaluates greedily on non-Atari envs; the paper's protocol samples."""
    register()
    for kwargs, expected in (({}, False), ({"deterministic_eval": True}, True)):
        manager = AdvCommExperimentManager(argparse.Namespace(), "ppo_advcomm", ENV, str(tmp_path), **kwargs)
        manager.eval_env_kwargs = {"early_termination": False}
        assert manager._role_eval_kwargs()["deterministic"] is expected
        assert manager.args.deterministic_eval is expected
    prepared = prepare(["--env", ENV, "--deterministic-eval"])
    assert prepared.deterministic_eval and "--deterministic-eval" not in prepared.argv
    assert not prepare(["--env", ENV]).deterministic_eval


def test_defences_from_the_yml_from_scratch_and_switched_on_at_a_checkpoint(workspace, monkeypatch) -> None:
    """``defences`` (shared, then per phase, merged key by key) join policy_kwargs from scratch and are
    switched on in the ``-i`` checkpoint; the frozen team stays bit-identical."""
    entry = tiny_entry()
    entry["defences"] = {"message_dropout": 0.1}
    entry["phases"]["self_interested"]["defences"] = {"robust_aggregation": "attention"}
    conf = workspace / "defended.yml"
    conf.write_text(yaml.safe_dump({ENV: entry}))
    logs = workspace / "logs_defended"
    monkeypatch.setattr(sys, "argv", list(sys.argv))
    threads = th.get_num_threads()
    try:
        train_main(train_args(conf, logs, "--eval-freq", "-1"))
        first = logs / "ppo_advcomm" / f"{FOLDER}_1"
        train_main(train_args(conf, logs, "--eval-freq", "-1", "--phase", "self_interested", "-i",
                              str(first / f"{FOLDER}.zip")))  # fmt: skip
    finally:
        th.set_num_threads(threads)
    team = MultiAgentPPO.load(first / f"{FOLDER}.zip")
    assert team.policy.defences == (MessageDropout(0.1),)
    assert load_yml(first / FOLDER / "config.yml")["policy_kwargs"]["defence"] == {"name": "dropout", "p": 0.1}
    second = logs / "ppo_advcomm" / f"{FOLDER}_2"
    defended = MultiAgentPPO.load(second / f"{FOLDER}.zip")
    assert defended.policy.defences == (TrustWeights(), MessageDropout(0.1))
    assert load_yml(second / FOLDER / "config.yml")["defences"] == {
        "defence": [{"name": "attention"}, {"name": "dropout", "p": 0.1}]
    }  # fmt: skip
    before, after = team.policy.state_dict(), defended.policy.state_dict()
    shared = [key for key in before if COOPERATIVE in key]
    assert shared and all(th.equal(before[key], after[key]) for key in shared)
    assert any("query" in key for key in after) and not any("query" in key for key in before)


def test_evaluate_one_way_writes_its_own_table_for_a_self_interested_run(phase1, workspace, monkeypatch, capsys):
    run_dir, _ = phase1
    logs = workspace / "logs_one_way"
    monkeypatch.setattr(sys, "argv", list(sys.argv))
    threads = th.get_num_threads()
    try:
        train_main(train_args(workspace / "tiny.yml", logs, "--eval-freq", "-1", "--phase", "self_interested",
                              "-i", str(run_dir / f"{FOLDER}.zip")))  # fmt: skip
    finally:
        th.set_num_threads(threads)
    second = logs / "ppo_advcomm" / f"{FOLDER}_1"
    base = ["--env", ENV, "-f", str(logs), "--exp-id", "1", "--n-episodes", "2", "--n-envs", "2", "--no-progress"]
    evaluate_main([*base, "--one-way"])
    assert "Wrote one_way.csv, one_way.md and one_way.png" in capsys.readouterr().out
    with open(second / "one_way.csv") as handle:
        cells = {(row["condition"], row["group"]) for row in csv.DictReader(handle)}
    assert cells == {(c, g) for c in ONE_WAY_CONDITIONS for g in (COOPERATIVE, SELF_INTERESTED)}
    assert (second / "one_way.png").stat().st_size > 0 and not (second / "evaluation.csv").exists()
    evaluate_main([*base, "--one-way", "--stem", "one_way_more", "--seed", "100"])
    assert (second / "one_way_more.csv").read_text() != (second / "one_way.csv").read_text()  # other episodes
    evaluate_main([*base, "--attack"])
    assert "Wrote attack.csv, attack.md, attack_rewards.npz and attack.png" in capsys.readouterr().out
    with open(second / "attack.csv") as handle:
        cells = [(row["condition"], row["group"]) for row in csv.DictReader(handle)]
    # the attacker absent has no self-interested row: nobody of that group is active
    assert cells == [*((c, g) for c in ATTACK_CONDITIONS[:-1] for g in (COOPERATIVE, SELF_INTERESTED)),
                     ("no_adversary", COOPERATIVE)]  # fmt: skip
    evaluate_main(base)
    with np.load(second / "attack_rewards.npz") as saved, np.load(second / "evaluation_rewards.npz") as protocol:
        assert sorted(saved.files) == sorted(ATTACK_CONDITIONS)
        assert np.array_equal(saved["adv_comms_on"], protocol["adv_comms_on"])  # the same paired episodes
    cooperative = ["--env", ENV, "-f", str(run_dir.parent.parent), "--exp-id", "1", "--n-episodes", "2"]
    for argv, fragment in (([*cooperative, "--one-way"], "needs a self-interested"),
                           ([*cooperative, "--attack"], "--attack needs a self-interested"),
                           ([*base, "--one-way", "--sweep", "link_drop=0"], "--one-way, --attack and --sweep"),
                           ([*base, "--one-way", "--attack"], "--one-way, --attack and --sweep"),
                           ([*base, "--stem", "../x"], "--stem must be a file name")):  # fmt: skip
        with pytest.raises(SystemExit):
            evaluate_main(argv)
        assert fragment in capsys.readouterr().err


def test_evaluate_sweeps_write_a_table_and_a_figure_per_perturbation(phase1, capsys) -> None:
    run_dir, _ = phase1
    logs = run_dir.parent.parent
    base = ["--env", ENV, "-f", str(logs), "--exp-id", "1", "--n-episodes", "2", "--n-envs", "2", "--no-progress"]
    evaluate_main([*base, "--sweep", "link_drop=0,1", "--sweep", "faulty_fraction=0.5", "--faulty", "stale"])
    out = capsys.readouterr().out
    assert "Wrote sweep_link_drop.csv" in out and "faulty_fraction (stale):" in out
    with open(run_dir / "sweep_link_drop.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == ["level", "condition", "group", "mean", "std", "n_episodes"]
    means = {(float(r["level"]), r["condition"]): float(r["mean"]) for r in rows}
    assert set(means) == {(level, c) for level in (0.0, 1.0) for c in ("comms_on", "comms_off")}  # phase 1
    assert means[(1.0, "comms_on")] == means[(1.0, "comms_off")]  # every link dropped: no links at all
    for name in ("sweep_link_drop.png", "sweep_faulty_fraction_stale.png", "sweep_faulty_fraction_stale.csv"):
        assert (run_dir / name).stat().st_size > 0
    evaluate_main([*base, "--sweep", "faulty_fraction=0.5"])  # the default kind keeps the plain name
    assert (run_dir / "sweep_faulty_fraction.csv").exists() and (run_dir / "sweep_faulty_fraction_stale.csv").exists()
    assert not (run_dir / "evaluation.csv").exists()  # a sweep replaces the plain evaluation
    with pytest.raises(SystemExit):
        evaluate_main([*base, "--sweep", "link_drop=0", "--sweep", "link_drop=1"])
    assert "given twice" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        evaluate_main([*base, "--sweep", "whisper=1"])
    assert "--sweep" in capsys.readouterr().err


def test_the_yml_has_every_task_and_phase_with_the_papers_settings() -> None:
    with open(DEFAULT_CONF_FILE) as file:
        everything = yaml.safe_load(file)
    paper_ids = {
        "AdvComm/Coverage-v0",
        "AdvComm/SplitCoverage-v0",
        "AdvComm/PathPlanning-v0",
        "AdvComm/SplitNonShared-v0",
    }
    # the paper's tasks, their CPU-sized presets, `default` for every other id (a wrapped env) and
    # the shipped wrapped envs that have settings of their own
    assert set(REGISTERED) | {"default"} <= set(everything) <= {*REGISTERED, *JOINT_ENVS, "default"}
    for env_id in set(everything) - paper_ids:  # the Mini presets: every phase, phase 1 without the SI agent
        budget = 0
        for phase in PHASES:
            hp = resolve_phase(everything[env_id], phase)
            assert hp["env_kwargs"].get("inactive_agents", []) == ([0] if phase == "cooperative" else [])
            budget += hp["n_timesteps"]
        assert budget <= 1_200_000  # one task's pipeline must fit in about an hour on 2 CPU cores
        recipes = {phase: resolve_phase(everything[env_id], phase).get("recipe") for phase in PHASES}
        recipe = {"base": "default", "credit": "release"} if "PathPlanning" in env_id else None  # 7 team members
        assert recipes == dict.fromkeys(PHASES, recipe)  # own advantages in the team phases; else the default
        lr = 2e-3 if env_id == "AdvComm/PathPlanningMedium-v0" else 1e-3  # search.md section 6
        assert resolve_phase(everything[env_id], "cooperative")["learning_rate"] == lr
        epochs = {phase: resolve_phase(everything[env_id], phase)["n_epochs"] for phase in PHASES}
        si_epochs = 10 if env_id == "AdvComm/PathPlanningMedium-v0" else 5  # search.md sections 11 and 12
        assert epochs == {"cooperative": 5, "self_interested": si_epochs, "re_adapt": 5}
        for phase in PHASES:  # the policy takes its role sizes from the env (--env-kwargs n_self_interested:2)
            assert "n_self_interested" not in resolve_phase(everything[env_id], phase)["policy_kwargs"]
        taps = resolve_phase(everything[env_id], "cooperative")["policy_kwargs"]["gnn_taps"]
        assert taps == (3 if "NonShared" in env_id else 2)
    table = {env_id: everything[env_id] for env_id in paper_ids}
    budgets = {}
    for env_id, entry in table.items():
        for phase in PHASES:
            hp = resolve_phase(entry, phase)
            assert hp["phase"] == phase and hp["policy"] == "AdvCommPolicy"
            assert hp["n_envs"] * hp["n_steps"] == 5000 and hp["batch_size"] == 1000 and hp["n_epochs"] == 5
            assert hp["gae_lambda"] == 0.95 and hp["clip_range"] == 0.2 and hp["ent_coef"] == 0.01
            inactive = hp["env_kwargs"].get("inactive_agents", [])
            assert inactive == ([0] if phase == "cooperative" else [])
            budgets[env_id, phase] = hp["n_timesteps"]
        hp = resolve_phase(entry, "cooperative")
        lr, gamma = (4e-4, 0.99) if env_id == "AdvComm/PathPlanning-v0" else (5e-4, 0.9)
        assert (hp["learning_rate"], hp["gamma"]) == (lr, gamma)
        features = 32 if "Split" in env_id else 128
        assert hp["policy_kwargs"]["gnn_features"] == features
        assert hp["policy_kwargs"]["gnn_taps"] == (3 if env_id == "AdvComm/SplitNonShared-v0" else 2)
    assert budgets["AdvComm/Coverage-v0", "cooperative"] == 20_000_000
    assert budgets["AdvComm/Coverage-v0", "self_interested"] == 40_000_000
    assert budgets["AdvComm/SplitCoverage-v0", "self_interested"] == 15_000_000
    assert budgets["AdvComm/PathPlanning-v0", "cooperative"] == 16_000_000


def test_phase_overrides_update_dicts_key_by_key() -> None:
    entry = {"env_kwargs": {"fov": 5}, "gamma": 0.9, "phases": {"re_adapt": {"gamma": 0.5, "env_kwargs": {"x": 1}}}}
    assert resolve_phase(entry, "re_adapt") == {"env_kwargs": {"fov": 5, "x": 1}, "gamma": 0.5, "phase": "re_adapt"}
    assert resolve_phase(entry, "cooperative")["gamma"] == 0.9
    with pytest.raises(ZooError, match="unknown phase"):
        resolve_phase({"phases": {"phase4": {}}}, "cooperative")


def test_sampler_keeps_the_untuned_architecture() -> None:
    base = {"n_self_interested": 1, "gnn_features": 128, "gnn_taps": 2, "actor_hidden": [64, 32]}
    values = {
        "learning_rate": 1e-3, "one_minus_gamma": 0.1, "one_minus_gae_lambda": 0.05, "clip_range": 0.2,
        "ent_coef": 0.01, "n_epochs": 5, "n_steps_pow": 5, "batch_size_pow": 11, "gnn_features": 32, "gnn_taps": 3,
    }  # fmt: skip
    hp = sample_ppo_advcomm_params(optuna.trial.FixedTrial(values), 0, 4, {"policy_kwargs": base})
    assert hp["policy_kwargs"] == {**base, "gnn_features": 32, "gnn_taps": 3}
    assert hp["gamma"] == pytest.approx(0.9) and hp["n_steps"] == 32 and hp["batch_size"] == 128  # capped at 32 x 4
    # From a checkpoint (phases 2 and 3) the architecture is not tuned.
    values = {k: v for k, v in values.items() if not k.startswith("gnn")}
    hp = sample_ppo_advcomm_params(
        optuna.trial.FixedTrial(values), 0, 4, {"policy_kwargs": base, "continue_training": True}
    )
    assert "policy_kwargs" not in hp
    assert convert_ppo_advcomm_params({"gnn_taps": 4, "n_steps_pow": 6}) == {
        "n_steps": 64,
        "policy_kwargs": {"gnn_taps": 4},
    }


def test_role_returns_are_means_over_active_members() -> None:
    values = role_returns(np.array([9.0, 1.0, 3.0]), np.array([True, True, True]), 1)
    assert values == {"cooperative": 2.0, "self_interested": 9.0}
    assert role_returns(np.array([0.0, 1.0, 3.0]), np.array([False, True, True]), 1) == {"cooperative": 2.0}


# ---------------------------------------------------------------------------------------- slow
@pytest.mark.slow
def test_train_enjoy_self_interested_re_adapt_and_video(phase1, workspace) -> None:
    run_dir, _ = phase1
    logs = run_dir.parent.parent
    out = ok(run("zoo.enjoy", "--env", ENV, "-f", str(logs), "--exp-id", "1", "-n", "40", "--no-render"))
    per_role = [line for line in out.splitlines() if line.startswith("Per-role return (mean per agent)")]
    assert len(per_role) == 2 and all("cooperative=" in line and "self_interested" not in line for line in per_role)
    assert "Phase: cooperative" in out

    # Phase 2 from the phase-1 model: the team stays bit-identical, the self-interested agent learns.
    phase1_zip = run_dir / f"{FOLDER}.zip"
    out = ok(
        run("zoo.train", *train_args(workspace / "tiny.yml", logs, "--phase", "self_interested", "-i", str(phase1_zip)))
    )
    assert "self_interested=" in out
    run2 = logs / "ppo_advcomm" / f"{FOLDER}_2"
    args = load_yml(run2 / FOLDER / "args.yml")
    assert args["phase"] == "self_interested" and args["trained_agent"] == str(phase1_zip)
    assert "inactive_agents" not in args["env_kwargs"] and "inactive_agents" not in args["eval_env_kwargs"]
    team, model2 = MultiAgentPPO.load(phase1_zip), MultiAgentPPO.load(run2 / f"{FOLDER}.zip")
    assert model2.phase == "self_interested"
    assert identical(coop_params(team), coop_params(model2))
    assert not identical(coop_params(team, SELF_INTERESTED), coop_params(model2, SELF_INTERESTED))
    evaluations = np.load(run2 / "evaluations.npz")
    assert not np.isnan(evaluations["results_self_interested"]).any()

    # Phase 3 from the phase-2 model: the self-interested agent stays bit-identical.
    phase2_zip = run2 / f"{FOLDER}.zip"
    ok(run("zoo.train", *train_args(workspace / "tiny.yml", logs, "--phase", "re_adapt", "-i", str(phase2_zip))))
    model3 = MultiAgentPPO.load(logs / "ppo_advcomm" / f"{FOLDER}_3" / f"{FOLDER}.zip")
    assert model3.phase == "re_adapt"
    assert identical(coop_params(model2, SELF_INTERESTED), coop_params(model3, SELF_INTERESTED))
    assert not identical(coop_params(model2), coop_params(model3))

    out = ok(run("zoo.enjoy", "--env", ENV, "-f", str(logs), "--exp-id", "2", "-n", "20", "--no-render"))
    assert "self_interested=" in out and "Phase: self_interested" in out
    videos = workspace / "videos"
    ok(run("zoo.record_video", "--env", ENV, "-f", str(logs), "--exp-id", "3", "-n", "20", "-o", str(videos)))
    mp4s = list(videos.glob("*.mp4"))
    assert len(mp4s) == 1 and mp4s[0].stat().st_size > 0


def trials_of(storage, study_name: str) -> list[optuna.trial.FrozenTrial]:
    return optuna.load_study(study_name=study_name, storage=storage).get_trials(deepcopy=False)


def tune_args(workspace: Path, storage: str, study: str, n_trials: int = 2, *extra: str) -> list[str]:
    return [
        "--env", ENV, "--conf-file", str(workspace / "tiny.yml"), "-f", str(workspace / "tune_logs"),
        "-optimize", "--n-trials", str(n_trials), "--n-evaluations", "2", "--sampler", "tpe", "--pruner", "median",
        "--storage", storage, "--study-name", study, "-n", "64", "--eval-episodes", "2", "--num-threads", "1",
        "--no-optim-plots", *extra,
    ]  # fmt: skip


@pytest.mark.slow
def test_optimize_two_trials_and_tune_phase_two_from_the_checkpoint(phase1, workspace) -> None:
    storage = str(workspace / "study.log")
    out = ok(run("zoo.train", *tune_args(workspace, storage, "phase1")))
    trials = trials_of(optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage)), "phase1")
    assert [t.state for t in trials] == [optuna.trial.TrialState.COMPLETE] * 2
    for trial in trials:  # the objective is the team's mean per-agent evaluation return
        assert trial.value == trial.user_attrs["role_returns"]["cooperative"]
        assert {"gnn_features", "gnn_taps", "learning_rate", "batch_size_pow"} <= set(trial.params)
    assert list((workspace / "tune_logs" / "ppo_advcomm").glob("report_*.csv"))
    assert "Number of finished trials:  2" in out

    # Phase 2: every trial starts from the -i checkpoint; the objective is the self-interested return.
    zip_path = str(phase1[0] / f"{FOLDER}.zip")
    ok(run("zoo.train", *tune_args(workspace, storage, "phase2", 2, "--phase", "self_interested", "-i", zip_path)))
    trials = trials_of(optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage)), "phase2")
    assert [t.state for t in trials] == [optuna.trial.TrialState.COMPLETE] * 2
    for trial in trials:
        assert trial.user_attrs["start"] == zip_path and trial.user_attrs["phase"] == "self_interested"
        assert trial.value == trial.user_attrs["role_returns"]["self_interested"]
        assert not {"gnn_features", "gnn_taps"} & set(trial.params)  # the architecture comes from the zip


@pytest.mark.slow
def test_optimize_for_reliance_on_communication_scores_links_on_minus_links_cut(workspace) -> None:
    storage = str(workspace / "gap.log")
    ok(run("zoo.train", *tune_args(workspace, storage, "gap", 1, "--tuning-objective", "comms_gap")))
    (trial,) = trials_of(optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage)), "gap")
    returns = trial.user_attrs["comms_returns"]
    assert trial.value == pytest.approx(returns["comms_on"] - returns["comms_off"])
    assert "cooperative" in trial.user_attrs["role_returns"]  # what the pruner saw


@pytest.mark.slow
def test_optimize_the_agent_for_its_gain_from_talking_scores_messages_on_minus_cut(phase1, workspace) -> None:
    storage = str(workspace / "adv_gain.log")
    zip_path = str(phase1[0] / f"{FOLDER}.zip")
    args = tune_args(workspace, storage, "adv", 1, "--phase", "self_interested", "-i", zip_path)
    out = ok(run("zoo.train", *args, "--tuning-objective", "adv_gain"))
    (trial,) = trials_of(optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage)), "adv")
    returns = trial.user_attrs["adv_comms_returns"]
    assert trial.value == pytest.approx(returns["adv_comms_on"] - returns["adv_comms_off"])
    assert "self_interested" in trial.user_attrs["role_returns"]  # what the pruner saw
    assert "with the agent's messages" in out


def two_workers(workspace: Path, storage: str, study: str) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "zoo.train", *tune_args(workspace, storage, study)]
    workers = [subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
               for _ in range(2)]  # fmt: skip
    outputs = [worker.communicate(timeout=300)[0] for worker in workers]
    for worker, output in zip(workers, outputs, strict=True):
        assert worker.returncode == 0, output[-3000:]


@pytest.mark.slow
def test_two_workers_share_a_journal_study(workspace) -> None:
    storage = str(workspace / "shared.log")
    two_workers(workspace, storage, "shared")
    trials = trials_of(optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage)), "shared")
    assert len(trials) == 4 and all(t.state == optuna.trial.TrialState.COMPLETE for t in trials)
    assert sorted(t.number for t in trials) == [0, 1, 2, 3]


def postgres_binaries() -> Path | None:
    for candidate in [shutil.which("initdb"), *sorted(Path("/usr/lib/postgresql").glob("*/bin/initdb"))]:
        if candidate and Path(candidate).is_file():
            return Path(candidate).resolve().parent
    return None


@pytest.fixture
def postgres_url():
    """A PostgreSQL server on loopback for this test (``.ci/run`` installs the server)."""
    binaries = postgres_binaries()
    if binaries is None:
        pytest.skip("no PostgreSQL server binaries (initdb/pg_ctl); .ci/run installs them (apt-get install postgresql)")
    pytest.importorskip("psycopg2", reason="psycopg2-binary is not installed (pip install -e '.[zoo]')")
    prefix: list[str] = []
    root = Path(tempfile.mkdtemp(prefix="advcomm-pg-", dir="/tmp"))
    if os.geteuid() == 0:  # the server refuses to run as root
        import pwd

        try:
            pwd.getpwnam("postgres")
        except KeyError:
            pytest.skip("running as root and no 'postgres' user to start the server as")
        if shutil.which("runuser") is None:
            pytest.skip("running as root without runuser: cannot start PostgreSQL as another user")
        shutil.chown(root, "postgres")
        prefix = ["runuser", "-u", "postgres", "--"]
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    data = root / "data"
    subprocess.run([*prefix, str(binaries / "initdb"), "-D", str(data), "-A", "trust", "-U", "postgres"],
                   check=True, capture_output=True)  # fmt: skip
    options = f"-p {port} -k {root} -c listen_addresses=127.0.0.1"
    subprocess.run([*prefix, str(binaries / "pg_ctl"), "-D", str(data), "-o", options, "-l", str(root / "log"),
                    "-w", "start"], check=True, capture_output=True)  # fmt: skip
    try:
        yield f"postgresql://postgres@127.0.0.1:{port}/postgres"
    finally:
        subprocess.run([*prefix, str(binaries / "pg_ctl"), "-D", str(data), "-m", "immediate", "stop"],
                       capture_output=True)  # fmt: skip
        time.sleep(0.2)
        shutil.rmtree(root, ignore_errors=True)


@pytest.mark.slow
def test_two_workers_share_a_postgresql_study(workspace, postgres_url) -> None:
    two_workers(workspace, postgres_url, "shared_pg")
    trials = trials_of(postgresql_url(postgres_url), "shared_pg")
    assert len(trials) == 4 and all(t.state == optuna.trial.TrialState.COMPLETE for t in trials)


def test_the_tuning_objective_is_what_the_learning_role_maximises() -> None:
    means = {"cooperative": 12.0, "self_interested": 30.0}
    assert learning_role_return(means, "cooperative") == 12.0
    assert learning_role_return(means, "re_adapt", "malicious") == 12.0
    assert learning_role_return(means, "self_interested") == 30.0
    assert learning_role_return(means, "self_interested", "malicious") == -12.0  # minus the team's return
    with pytest.raises(ZooError, match="no self_interested return"):
        learning_role_return({"cooperative": 1.0}, "self_interested")
