"""The project's features on a wrapped env: a PettingZoo ParallelEnv nobody here wrote, registered by id.

``ScoutGame`` (tests/wrapped_envs.py, registered as ``AdvCommTest/Scout-v0`` on import): a rogue (the
self-interested role, first in the joint order), a scout and two runners, vector observations,
4-step episodes truncated at ``max_cycles``. On it: the three phases and their freezing, the recipes
and threat models, the defences, the sweeps and the one-way cuts, the zoo commands by id
(``--gym-packages tests.wrapped_envs``), and the refusals of what exists for the grid tasks only.
"""

from __future__ import annotations

import csv
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import rl_zoo3.enjoy
import torch as th
import yaml
from stable_baselines3.common.callbacks import BaseCallback

import sb3_advcomm
from sb3_advcomm.defences import MessageDropout, TrustWeights
from sb3_advcomm.evaluation import ONE_WAY_CONDITIONS, evaluate_conditions, protocol_conditions, run_condition
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.roles import COOPERATIVE, SELF_INTERESTED
from sb3_advcomm.sweeps import run_sweeps
from tests.wrapped_envs import SCOUT_ID
from zoo.evaluate import main as evaluate_main
from zoo.interpret import main as interpret_main
from zoo.plot_training import main as plot_training_main
from zoo.table import main as table_main
from zoo.train import main as train_main

pytestmark = pytest.mark.usefixtures("one_thread")

REPO = Path(__file__).resolve().parent.parent
FOLDER = "AdvCommTest-Scout-v0"  # rl_zoo3's spelling of the id in folder names
N = 4  # rogue, scout, runner_0, runner_1
SMALL = dict(gnn_features=8, vector_hidden=[8], state_hidden=[8], actor_hidden=[8], critic_hidden=[8])
PPO = dict(n_steps=8, batch_size=16, n_epochs=2, learning_rate=1e-2, seed=0)
FULL = np.ones((N, N), dtype=np.float32) - np.eye(N, dtype=np.float32)


def make_env(n_envs: int = 4, seed: int = 0, **kwargs):
    return sb3_advcomm.make_vec_env(SCOUT_ID, n_envs, seed=seed, **kwargs)


def make_model(env=None, **kwargs) -> MultiAgentPPO:
    settings = {**PPO, "policy_kwargs": dict(SMALL), **kwargs}
    return MultiAgentPPO("AdvCommPolicy", env if env is not None else make_env(), **settings)


def snapshot(params) -> list[th.Tensor]:
    return [p.detach().clone() for p in params]


def identical(a, b) -> bool:
    a, b = list(a), list(b)
    return len(a) == len(b) and all(th.equal(x, y) for x, y in zip(a, b, strict=True))


def reads_messages(model: MultiAgentPPO) -> MultiAgentPPO:
    """Make the policy lean on what it hears: the graph filter's neighbour taps scaled up 100 times and
    the actor heads 5 times (a briefly trained policy's messages barely move its sampled actions: with
    the same action draws, comms on and off then play the same moves in 95% of the samples)."""
    with th.no_grad():
        for name, param in model.policy.gnn.named_parameters():
            if "weight" in name:
                param[1:] *= 100.0
        for actor in model.policy.actors.values():
            actor[-1].weight *= 5.0
    return model


class RecordSteps(BaseCallback):
    """Every step's infos and the env's own next observation (``new_obs``), as ``collect_rollouts`` sees them."""

    def __init__(self) -> None:
        super().__init__()
        self.infos: list[list[dict]] = []
        self.adjacency: list[np.ndarray] = []

    def _on_step(self) -> bool:
        self.infos.append([dict(info) for info in self.locals["infos"]])
        self.adjacency.append(np.array(self.locals["new_obs"]["adjacency"]))
        return True

    def agent_rewards(self) -> np.ndarray:
        """``(n_steps, n_envs, N)``: the env's per-agent rewards."""
        return np.array([[info["agent_rewards"] for info in step] for step in self.infos], dtype=np.float32)


def test_the_registered_id_is_the_scripted_env_with_the_rogue_first() -> None:
    env = make_env(2)
    config = env.get_attr("config", indices=[0])[0]
    assert config.agent_ids == ("rogue", "scout", "runner_0", "runner_1")
    assert config.n_self_interested == 1 and config.max_steps == 4  # the env's max_cycles
    assert env.observation_space["local"].shape == (N, 6) and list(env.action_space.nvec) == [4] * N
    model = make_model(env)
    assert model.policy.n_self_interested == 1  # taken from the env
    for role in (COOPERATIVE, SELF_INTERESTED):  # vector observations: MLP encoders, no convolutions
        layers = list(model.policy.encoders[role].modules())
        assert any(isinstance(m, th.nn.Linear) for m in layers) and not any(isinstance(m, th.nn.Conv2d) for m in layers)


# ---------------------------------------------------------------------------------------- 1. phases


def test_three_phases_freeze_the_other_role_bit_identically(tmp_path) -> None:
    model = make_model(make_env(inactive_agents=[0]))
    si_start, team_start = (
        snapshot(model.policy.parameters_of(SELF_INTERESTED)),
        snapshot(model.policy.parameters_of(COOPERATIVE)),
    )
    model.learn(64)
    buffer = model.rollout_buffer
    assert (buffer.active[..., 0] == 0).all() and (buffer.active[..., 1:] == 1).all()
    assert not buffer.observations["local"][:, 0].any()  # the empty slot sees nothing
    assert identical(si_start, model.policy.parameters_of(SELF_INTERESTED))
    assert not identical(team_start, model.policy.parameters_of(COOPERATIVE))
    model.save(tmp_path / "coop")

    env = make_env(seed=10)
    model = MultiAgentPPO.load(tmp_path / "coop", env=env, phase="self_interested")
    team = snapshot(model.policy.parameters_of(COOPERATIVE))
    assert identical(
        model.policy._role_parameters(COOPERATIVE, False), model.policy._role_parameters(SELF_INTERESTED, False)
    )  # copy_actor: the rogue starts from the trained team's actor
    si_copied = snapshot(model.policy.parameters_of(SELF_INTERESTED))
    model.learn(64)
    assert (model.rollout_buffer.active == 1).all()  # the rogue now takes part
    assert identical(team, model.policy.parameters_of(COOPERATIVE))
    changed = [not th.equal(a, b) for a, b in zip(si_copied, model.policy.parameters_of(SELF_INTERESTED), strict=True)]
    assert all(changed), changed  # encoder, filter taps, actor head and critic all learned
    model.save(tmp_path / "si")

    model = MultiAgentPPO.load(tmp_path / "si", env=env, phase="re_adapt")
    rogue, team = (
        snapshot(model.policy.parameters_of(SELF_INTERESTED)),
        snapshot(model.policy.parameters_of(COOPERATIVE)),
    )
    model.learn(64)
    assert identical(rogue, model.policy.parameters_of(SELF_INTERESTED))
    assert not identical(team, model.policy.parameters_of(COOPERATIVE))


# ---------------------------------------------------------------------------------------- 2. recipes, threats


@pytest.mark.parametrize("threat_model", ["self_interested", "malicious"])
@pytest.mark.parametrize("recipe", ["default", "release"])
def test_recipes_and_threat_models_in_the_self_interested_phase(recipe: str, threat_model: str) -> None:
    """gamma 0: the truncated episodes' bootstrap adds nothing, so the buffer's rewards are exactly
    the learning rewards of the threat model (sb3_advcomm.threats.learning_rewards)."""
    model = make_model(phase="self_interested", recipe=recipe, threat_model=threat_model, gamma=0.0, n_epochs=1)
    steps = RecordSteps()
    model.learn(64, callback=steps)
    env_rewards = steps.agent_rewards()[-model.n_steps :]  # the last rollout's, (n_steps, n_envs, N)
    learned = model.rollout_buffer.rewards
    if recipe == "default":
        np.testing.assert_array_equal(learned[..., 1:], env_rewards[..., 1:])  # the team keeps its own
    else:  # the release pays every team member the rogue's learning reward
        np.testing.assert_array_equal(learned[..., 1:], np.repeat(learned[..., :1], N - 1, axis=-1))
    if threat_model == "malicious":  # minus the team's sum (default), minus everyone's (release)
        first = 1 if recipe == "default" else 0
        np.testing.assert_allclose(learned[..., 0], -env_rewards[..., first:].sum(axis=-1), rtol=1e-6)
        assert (learned[..., 0] < 0).any()
    else:
        np.testing.assert_array_equal(learned[..., 0], env_rewards[..., 0])
        assert ((learned[..., 0] >= 0) & (learned[..., 0] <= 1)).all()
    logged = [ret for ret, _ in model._role_ep_info[SELF_INTERESTED]]
    assert logged and all(0 <= ret <= 4 for ret in logged)  # logs keep the env's rewards (0..1 a step)

    # The default (the paper's gradients) credits the rogue's raw advantage to every log-probability in
    # this phase; the release gives each agent its own advantage of the rewritten rewards (each team
    # critic's baseline for the rogue's reward), standardised once per batch. Their loss terms differ too.
    buffer = model.rollout_buffer
    if recipe == "default":
        rogue = np.repeat(buffer.advantages[:, :1], N, axis=1)
        np.testing.assert_array_equal(buffer.credited_advantages, rogue)
        np.testing.assert_array_equal(model.loss_agent_mask(), [True, False, False, False])
    else:
        own = buffer.advantages
        standardised = (own - own.mean()) / max(float(own.std()), 1e-4)
        np.testing.assert_allclose(buffer.credited_advantages, standardised, rtol=1e-4, atol=1e-5)
        np.testing.assert_array_equal(model.loss_agent_mask(), [True] * N)


@pytest.mark.parametrize("recipe", ["default", "release"])
def test_recipes_credit_the_team_in_the_cooperative_phase(recipe: str) -> None:
    model = make_model(make_env(inactive_agents=[0]), recipe=recipe, n_epochs=1)
    model.learn(32)
    buffer = model.rollout_buffer
    raw = buffer.advantages * buffer.active
    if recipe == "default":  # everybody's log-probability weighted by the team's summed advantage
        team = raw[:, 1:].sum(axis=1, keepdims=True)
        np.testing.assert_allclose(buffer.credited_advantages, np.repeat(team, N, axis=1), rtol=1e-5, atol=1e-6)
    else:  # each its own, standardised over every agent's samples: the release trains the absent slot
        raw = buffer.advantages
        expected = (raw - raw.mean()) / max(float(raw.std()), 1e-4)
        np.testing.assert_allclose(buffer.credited_advantages, expected, rtol=1e-4, atol=1e-5)
        assert buffer.credited_advantages[:, 0].any()


# ---------------------------------------------------------------------------------------- 3. defences


def test_trust_weights_and_message_dropout_train_on_the_wrapped_env() -> None:
    model = make_model(n_steps=16, policy_kwargs={**SMALL, "defence": (TrustWeights(), MessageDropout(0.5))})
    layer = model.policy.gnn.filters[0]
    query = layer.query[COOPERATIVE].detach().clone()
    assert not query.any()  # the trust weights start uniform
    steps = RecordSteps()
    model.learn(64, callback=steps)
    assert not th.equal(query, layer.query[COOPERATIVE])  # the team's trust weights learned
    # The env's links are full at every step; what the policy acted on and the buffer stored is not.
    for adjacency in steps.adjacency:
        np.testing.assert_array_equal(adjacency, np.broadcast_to(FULL, adjacency.shape))
    stored = model.rollout_buffer.observations["adjacency"]  # (n_steps * n_envs, N, N), flattened
    assert stored.shape == (16 * 4, N, N)
    np.testing.assert_array_equal(stored, np.swapaxes(stored, 1, 2))  # a link drops both ways
    assert ((stored == 0) | (stored == FULL)).all()
    kept = stored.sum() / (FULL.sum() * len(stored))
    assert 0.35 < kept < 0.65, kept
    # Evaluation never drops: the protocol's comms_on matches the same policy without dropout.
    plain = make_model(policy_kwargs={**SMALL, "defence": TrustWeights()})
    plain.policy.load_state_dict(model.policy.state_dict())
    results = [
        evaluate_conditions(m, SCOUT_ID, ["adv_comms_on"], n_episodes=4, n_envs=2, progress_bar=False)["adv_comms_on"]
        for m in (model, plain)
    ]
    np.testing.assert_array_equal(results[0].rewards, results[1].rewards)


# ---------------------------------------------------------------------------------------- 4. sweeps


def test_link_drop_at_one_is_comms_off_exactly_and_level_zero_the_plain_protocol() -> None:
    model = reads_messages(make_model())
    conditions = protocol_conditions(False, SCOUT_ID)
    assert conditions == ("adv_comms_on", "adv_comms_off")  # no heuristic on a wrapped env
    protocol = dict(n_episodes=6, n_envs=2, seed=3)
    sweeps = run_sweeps(
        model, SCOUT_ID, conditions, {"link_drop": [0, 1], "message_noise": [2.0], "faulty_fraction": [1.0]}, **protocol
    )
    link_drop = sweeps["link_drop"]
    off = link_drop.off.rewards
    for condition in conditions:
        plain = run_condition(model, SCOUT_ID, condition, **protocol)
        np.testing.assert_array_equal(link_drop.results[0.0][condition].rewards, plain.rewards)
        np.testing.assert_array_equal(link_drop.results[1.0][condition].rewards, off)
    assert not np.array_equal(link_drop.results[0.0]["adv_comms_on"].rewards, off)  # the policy reads messages
    # Noisy and faulty messages reach the wrapped env's policy too.
    for name, level in (("message_noise", 2.0), ("faulty_fraction", 1.0)):
        perturbed = sweeps[name].results[level]["adv_comms_on"].rewards
        assert not np.array_equal(perturbed, link_drop.results[0.0]["adv_comms_on"].rewards), name
    rows = {(row["level"], row["condition"]) for row in link_drop.rows()}
    assert rows == {(level, c) for level in (0.0, 1.0) for c in (*conditions, "comms_off")}


# ---------------------------------------------------------------------------------------- 7. refusals


def test_team_view_and_the_heuristics_are_refused_on_a_wrapped_id() -> None:
    with pytest.raises(
        ValueError, match=r"team_view exists for the grid tasks only; 'AdvCommTest/Scout-v0' is a wrapped"
    ):
        make_env(1, team_view=True)
    for condition in ("heuristic", "informed_heuristic"):
        with pytest.raises(ValueError, match=f"condition '{condition}' needs a hand-written heuristic.*wrapped env"):
            run_condition(None, SCOUT_ID, condition, n_episodes=1, n_envs=1)
        with pytest.raises(ValueError, match="hand-written heuristic"):
            evaluate_conditions(make_model(), SCOUT_ID, [condition], n_episodes=1, n_envs=1, progress_bar=False)


# ---------------------------------------------------------------------------------------- 6. interpreter


def test_the_interpreter_refuses_a_wrapped_env_with_a_clear_error() -> None:
    from sb3_advcomm.interpreter import check_target, collect_samples, interpret

    policy = make_model().policy
    match = r"'AdvCommTest/Scout-v0' is a wrapped env .*not one of the grid tasks"
    with pytest.raises(ValueError, match=match):
        check_target("local", SCOUT_ID)
    with pytest.raises(ValueError, match=match):
        collect_samples(policy, SCOUT_ID, "adv_comms_on", n_samples=10)
    with pytest.raises(ValueError, match=match):
        interpret(policy, SCOUT_ID, "adv_comms_on", n_samples=10, epochs=1, progress_bar=False)


def test_zoo_interpret_refuses_a_wrapped_env_in_one_line(capsys) -> None:
    with pytest.raises(SystemExit) as raised:
        interpret_main(["--env", "AdvComm/MPE-SimpleSpread-v0", "-f", "nowhere"])  # a shipped wrapped id
    assert raised.value.code == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "\n" not in err and "Traceback" not in err
    assert "is a wrapped env" in err


def test_zoo_interpret_takes_gym_packages_like_the_other_zoo_commands(capsys) -> None:
    """A user's own id is registered by their module (``--gym-packages``, as zoo.train, zoo.enjoy and
    zoo.evaluate take it); zoo.interpret must then refuse the wrapped env, not the flag."""
    with pytest.raises(SystemExit):
        interpret_main(["--env", SCOUT_ID, "--gym-packages", "tests.wrapped_envs", "-f", "nowhere"])
    err = capsys.readouterr().err
    assert "unrecognized arguments" not in err, err
    assert "is a wrapped env" in err


# ---------------------------------------------------------------------------------------- 5. the zoo face

TINY_ENTRY = {
    "policy": "AdvCommPolicy",
    "n_envs": 2,
    "n_steps": 16,
    "batch_size": 16,
    "n_epochs": 1,
    "learning_rate": 0.01,
    "policy_kwargs": dict(SMALL),
    "env_kwargs": {},
    "phases": {
        "cooperative": {"n_timesteps": 64, "env_kwargs": {"inactive_agents": [0]}},
        "self_interested": {"n_timesteps": 64},
        "re_adapt": {"n_timesteps": 64},
    },
}


def subprocess_run(module: str, *args: str) -> subprocess.CompletedProcess:
    """``python -m module args`` from the repository root, as a user runs it."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    return subprocess.run(
        [sys.executable, "-m", module, *args], cwd=REPO, capture_output=True, text=True, timeout=300, env=env
    )


def ok(result: subprocess.CompletedProcess) -> str:
    assert result.returncode == 0, f"exit {result.returncode}\n{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    return result.stdout


def train_args(conf: Path | str, logs: Path, *extra: str) -> list[str]:
    return [
        "--env", SCOUT_ID, "--gym-packages", "tests.wrapped_envs", "--conf-file", str(conf), "-f", str(logs),
        "--seed", "1", "--eval-freq", "32", "--eval-episodes", "2", "--num-threads", "1", *extra,
    ]  # fmt: skip


def train_in_process(*argv: str) -> None:
    """``zoo.train`` in this process (rl_zoo3 rewrites sys.argv and sets torch's threads)."""
    saved_argv, threads = list(sys.argv), th.get_num_threads()
    try:
        train_main(list(argv))
    finally:
        sys.argv[:] = saved_argv
        th.set_num_threads(threads)


def run_dir(logs: Path, exp_id: int) -> Path:
    return logs / "ppo_advcomm" / f"{FOLDER}_{exp_id}"


def evaluation_cells(run: Path, stem: str = "evaluation") -> set[tuple[str, str]]:
    with open(run / f"{stem}.csv") as handle:
        return {(row["condition"], row["group"]) for row in csv.DictReader(handle)}


@pytest.fixture(scope="module")
def zoo_runs(tmp_path_factory) -> Path:
    """Three runs of the registered id: cooperative (run 1, ``zoo.train`` as a user runs it, in a fresh
    interpreter that knows the id only through ``--gym-packages``), self-interested from it (run 2)
    and re-adapt from that (run 3), both in this process. Returns the log folder."""
    root = tmp_path_factory.mktemp("wrapped_zoo")
    conf = root / "tiny.yml"
    conf.write_text(yaml.safe_dump({SCOUT_ID: TINY_ENTRY}))
    logs = root / "logs"
    ok(subprocess_run("zoo.train", *train_args(conf, logs)))
    train_in_process(
        *train_args(conf, logs, "--phase", "self_interested", "-i", str(run_dir(logs, 1) / f"{FOLDER}.zip"))
    )
    train_in_process(*train_args(conf, logs, "--phase", "re_adapt", "-i", str(run_dir(logs, 2) / f"{FOLDER}.zip")))
    return logs


def evaluate_args(logs: Path, exp_id: int, *extra: str) -> list[str]:
    return [
        "--env", SCOUT_ID, "--gym-packages", "tests.wrapped_envs", "-f", str(logs), "--exp-id", str(exp_id),
        "--n-episodes", "4", "--n-envs", "2", "--no-progress", *extra,
    ]  # fmt: skip


def test_zoo_train_then_evaluate_the_registered_id(zoo_runs, capsys) -> None:
    logs = zoo_runs
    coop, si = run_dir(logs, 1), run_dir(logs, 2)
    with open(coop / FOLDER / "args.yml") as handle:
        args = yaml.load(handle, Loader=yaml.UnsafeLoader)
    assert args["phase"] == "cooperative" and args["env_kwargs"] == {"inactive_agents": [0]}
    assert args["eval_env_kwargs"] == {"inactive_agents": [0]}  # no grid evaluation settings
    evaluations = np.load(coop / "evaluations.npz")
    assert evaluations["results_cooperative"].shape == (2, 2) and np.isnan(evaluations["results_self_interested"]).all()
    assert (evaluations["ep_lengths"] == 4).all()
    # The zoo's phase 2 froze the team and trained the rogue.
    team, rogue = MultiAgentPPO.load(coop / f"{FOLDER}.zip"), MultiAgentPPO.load(si / f"{FOLDER}.zip")
    assert rogue.phase == "self_interested" and rogue.policy.n_agents == N
    assert identical(team.policy.parameters_of(COOPERATIVE), rogue.policy.parameters_of(COOPERATIVE))
    assert not identical(team.policy.parameters_of(SELF_INTERESTED), rogue.policy.parameters_of(SELF_INTERESTED))

    evaluate_main(evaluate_args(logs, 1))
    evaluate_main(evaluate_args(logs, 2))
    out = capsys.readouterr().out
    assert "comms_on, comms_off\n" in out and "adv_comms_on, adv_comms_off\n" in out  # no heuristic
    assert evaluation_cells(coop) == {("comms_on", COOPERATIVE), ("comms_off", COOPERATIVE)}  # rogue inactive
    assert evaluation_cells(si) == {
        (c, g) for c in ("adv_comms_on", "adv_comms_off") for g in (COOPERATIVE, SELF_INTERESTED)
    }
    with np.load(si / "evaluation_rewards.npz") as rewards:
        assert set(rewards.files) == {"adv_comms_on", "adv_comms_off"} and rewards["adv_comms_on"].shape == (4, 4, N)
    assert (si / "evaluation.png").stat().st_size > 0


def test_zoo_table_from_the_three_wrapped_runs_has_no_heuristic_numbers(zoo_runs, tmp_path) -> None:
    logs = zoo_runs
    for exp_id in (1, 2, 3):
        if not (run_dir(logs, exp_id) / "evaluation.csv").exists():
            evaluate_main(evaluate_args(logs, exp_id))
    table_main(["--coop", str(run_dir(logs, 1)), "--self-interested", str(run_dir(logs, 2)), "--re-adapt",
                str(run_dir(logs, 3)), "-o", str(tmp_path)])  # fmt: skip
    markdown = (tmp_path / "table1.md").read_text()
    with open(tmp_path / "table1.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert [(row["group"], row["source"]) for row in rows] == [("C", "ours"), ("SI", "ours")]  # no paper rows
    assert all(row["baseline"] == "-" for row in rows)  # no heuristic on a wrapped env
    assert all(row["task"] == SCOUT_ID for row in rows) and SCOUT_ID in markdown
    team, rogue = rows
    assert all(team[column] != "-" for column in ("coop w/ comms", "coop w/o comms", "SI, adv comms", "re-adapted"))
    assert rogue["coop w/ comms"] == "-" and rogue["SI, adv comms"] != "-"


def test_zoo_evaluate_sweep_link_drop_at_one_is_comms_off(zoo_runs, tmp_path, capsys) -> None:
    """On a copy of the cooperative run whose policy leans on its messages."""
    logs = tmp_path / "logs"
    shutil.copytree(run_dir(zoo_runs, 1), run_dir(logs, 1))
    path = run_dir(logs, 1) / f"{FOLDER}.zip"
    reads_messages(MultiAgentPPO.load(path)).save(path)
    evaluate_main(evaluate_args(logs, 1, "--sweep", "link_drop=0,1"))
    assert "Wrote sweep_link_drop.csv" in capsys.readouterr().out
    with open(run_dir(logs, 1) / "sweep_link_drop.csv") as handle:
        rows = list(csv.DictReader(handle))
    cells = {(float(r["level"]), r["condition"], r["group"]): (r["mean"], r["std"]) for r in rows}
    assert set(cells) == {(level, c, COOPERATIVE) for level in (0.0, 1.0) for c in ("comms_on", "comms_off")}
    assert cells[(1.0, "comms_on", COOPERATIVE)] == cells[(1.0, "comms_off", COOPERATIVE)]
    assert cells[(0.0, "comms_on", COOPERATIVE)] != cells[(0.0, "comms_off", COOPERATIVE)]  # it reads messages
    assert (run_dir(logs, 1) / "sweep_link_drop.png").stat().st_size > 0


def test_zoo_evaluate_one_way_on_the_self_interested_run(zoo_runs, capsys) -> None:
    si = run_dir(zoo_runs, 2)
    evaluate_main(evaluate_args(zoo_runs, 2, "--one-way"))
    assert "Wrote one_way.csv, one_way.md and one_way.png" in capsys.readouterr().out
    assert evaluation_cells(si, "one_way") == {
        (c, g) for c in ONE_WAY_CONDITIONS for g in (COOPERATIVE, SELF_INTERESTED)
    }
    with pytest.raises(SystemExit):
        evaluate_main(evaluate_args(zoo_runs, 1, "--one-way"))
    assert "needs a self-interested" in capsys.readouterr().err


def test_zoo_plot_training_across_the_wrapped_phases(zoo_runs, tmp_path, capsys) -> None:
    plot_training_main([str(run_dir(zoo_runs, exp_id)) for exp_id in (1, 2, 3)] + ["-o", str(tmp_path)])
    with open(tmp_path / "training.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert {(row["phase"], row["group"]) for row in rows} == {
        ("cooperative", COOPERATIVE),
        ("self_interested", COOPERATIVE),
        ("self_interested", SELF_INTERESTED),
        ("re_adapt", COOPERATIVE),
        ("re_adapt", SELF_INTERESTED),
    }
    assert (tmp_path / "training.png").stat().st_size > 0


def test_zoo_enjoy_plays_the_wrapped_run_and_prints_per_role_returns(zoo_runs, monkeypatch, capsys) -> None:
    from zoo.enjoy import main as enjoy_main

    monkeypatch.setattr(sys, "argv", list(sys.argv))
    for name in ("create_test_env", "get_model_path"):  # zoo.enjoy replaces them in rl_zoo3.enjoy
        monkeypatch.setattr(rl_zoo3.enjoy, name, getattr(rl_zoo3.enjoy, name))
    enjoy_main(["--env", SCOUT_ID, "--gym-packages", "tests.wrapped_envs", "-f", str(zoo_runs), "--exp-id", "2",
                "-n", "20", "--no-render"])  # fmt: skip
    out = capsys.readouterr().out
    assert "Phase: self_interested" in out and out.count("Episode Length 4") == 5
    per_role = [line for line in out.splitlines() if line.startswith("Per-role return (mean per agent)")]
    assert len(per_role) == 5 and all("cooperative=" in line and "self_interested=" in line for line in per_role), out


def test_zoo_train_takes_the_ymls_default_entry_for_an_unnamed_id(tmp_path) -> None:
    logs = tmp_path / "logs"
    train_in_process(
        "--env", SCOUT_ID, "--gym-packages", "tests.wrapped_envs", "-f", str(logs), "--seed", "1", "-n", "32",
        "--eval-freq", "-1", "--num-threads", "1", "-params", "n_envs:2", "n_steps:16", "batch_size:32", "n_epochs:1",
    )  # fmt: skip
    run = run_dir(logs, 1)
    with open(run / FOLDER / "config.yml") as handle:
        config = dict(yaml.load(handle, Loader=yaml.UnsafeLoader))
    assert config["phase"] == "cooperative" and config["n_envs"] == 2
    assert config["env_kwargs"] == {"inactive_agents": [0]}
    assert config["policy_kwargs"]["vector_hidden"] == [64, 64]
    model = MultiAgentPPO.load(run / f"{FOLDER}.zip")
    assert list(model.policy.vector_hidden) == [64, 64] and model.policy.n_self_interested == 1


@pytest.mark.slow
def test_the_zoo_face_end_to_end_as_a_user_runs_it(tmp_path) -> None:
    """Every command in a fresh interpreter, the id known only through ``--gym-packages``."""
    conf = tmp_path / "tiny.yml"
    conf.write_text(yaml.safe_dump({SCOUT_ID: TINY_ENTRY}))
    logs = tmp_path / "logs"
    ok(subprocess_run("zoo.train", *train_args(conf, logs)))
    coop_zip = run_dir(logs, 1) / f"{FOLDER}.zip"
    ok(subprocess_run("zoo.train", *train_args(conf, logs, "--phase", "self_interested", "-i", str(coop_zip))))
    for exp_id in (1, 2):
        ok(subprocess_run("zoo.evaluate", *evaluate_args(logs, exp_id)))
        assert not {c for c, _ in evaluation_cells(run_dir(logs, exp_id))} & {"heuristic", "informed_heuristic"}
    runs = [str(run_dir(logs, exp_id)) for exp_id in (1, 2, 2)]
    out = ok(subprocess_run("zoo.table", "--coop", runs[0], "--self-interested", runs[1], "--re-adapt", runs[2]))
    assert "Wrote table1.md" in out
    table = (logs / "ppo_advcomm" / "table1.md").read_text()
    assert table.count("| ours |") == 2 and "| paper |" not in table
    out = ok(subprocess_run("zoo.enjoy", "--env", SCOUT_ID, "--gym-packages", "tests.wrapped_envs", "-f", str(logs),
                            "--exp-id", "2", "-n", "20", "--no-render"))  # fmt: skip
    assert "Phase: self_interested" in out and "Episode Length 4" in out
