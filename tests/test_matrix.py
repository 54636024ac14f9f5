"""Every zoo command on every kind of env the library takes: the command x env matrix.

The four kinds: a built-in grid task (``AdvComm/Coverage-v0`` on a tiny world), a PettingZoo env that a
test module registers itself and the commands import with ``--gym-packages`` (``AdvCommTest/Scout-v0``,
tests/wrapped_envs.py), an MPE2 task (``AdvComm/MPE-SpreadClaims-v0``) and a VMAS scenario
(``AdvComm/VMAS-Dispersion-v0``). Each kind trains its three phases once (``zoo.train`` in this process,
a few dozen env steps each); every other verb then runs on those runs, in this process as a user's
command line would (``main(argv)``). Each cell either works and writes what docs/zoo.md says, or gives
the documented one-line error (exit status 2) saying why the verb does not apply: the interpreter and
a video of an env that does not render. Python's ``evaluate_conditions``, the threat models, the
defences and the sweeps run on the same envs.

The grid task and the PettingZoo env are in the default suite; the MPE2 and VMAS cells are slow.
"""

from __future__ import annotations

import csv
import shutil
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th
import yaml

import sb3_advcomm
from sb3_advcomm.defences import AblationEnsemble, MessageDropout, TrustWeights
from sb3_advcomm.evaluation import ATTACK_CONDITIONS, ONE_WAY_CONDITIONS, evaluate_conditions, protocol_conditions
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.roles import COOPERATIVE, RE_ADAPT, SELF_INTERESTED
from sb3_advcomm.sweeps import run_sweeps
from zoo.evaluate import main as evaluate_main
from zoo.interpret import main as interpret_main
from zoo.plot_training import main as plot_training_main
from zoo.registration import import_gym_packages
from zoo.table import main as table_main
from zoo.train import main as train_main

pytestmark = pytest.mark.usefixtures("one_thread")

TINY_GRID_NET = {
    "gnn_features": 8,
    "cnn_filters": [[4, 2, 2]],
    "critic_cnn_filters": [[4, 2, 2]],
    "actor_hidden": [8],
    "critic_hidden": [8],
}
TINY_VECTOR_NET = {
    "gnn_features": 8,
    "vector_hidden": [8],
    "state_hidden": [8],
    "actor_hidden": [8],
    "critic_hidden": [8],
}


@dataclass(frozen=True)
class EnvKind:
    """One kind of env of the matrix: its id, the modules that register it, a tiny world and network."""

    name: str
    env_id: str
    gym_packages: tuple[str, ...] = ()
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    policy_kwargs: dict[str, Any] = field(default_factory=lambda: dict(TINY_VECTOR_NET))
    #: ``render_mode="rgb_array"`` frames exist (the videos).
    renders: bool = True
    #: A grid task: the interpreter applies.
    grid: bool = False
    slow: bool = False

    @property
    def folder(self) -> str:
        return self.env_id.replace("/", "-")

    def gym_args(self) -> list[str]:
        return ["--gym-packages", *self.gym_packages] if self.gym_packages else []


KINDS = (
    EnvKind(
        "grid",
        "AdvComm/Coverage-v0",
        env_kwargs={"world_size": 8, "fov": 5, "n_cooperative": 2, "max_steps": 16},
        policy_kwargs=dict(TINY_GRID_NET),
        grid=True,
    ),
    EnvKind("pettingzoo", "AdvCommTest/Scout-v0", gym_packages=("tests.wrapped_envs",), renders=False),
    EnvKind("mpe2", "AdvComm/MPE-SpreadClaims-v0", env_kwargs={"max_cycles": 8}, slow=True),
    EnvKind("vmas", "AdvComm/VMAS-Dispersion-v0", env_kwargs={"max_steps": 8}, slow=True),
)


def kind_params() -> list[Any]:
    return [pytest.param(kind, id=kind.name, marks=[pytest.mark.slow] if kind.slow else []) for kind in KINDS]


def tiny_entry(kind: EnvKind) -> dict[str, Any]:
    return {
        "policy": "AdvCommPolicy",
        "n_envs": 2,
        "n_steps": 16,
        "batch_size": 16,
        "n_epochs": 1,
        "learning_rate": 0.001,
        "policy_kwargs": dict(kind.policy_kwargs),
        "env_kwargs": dict(kind.env_kwargs),
        "phases": {
            COOPERATIVE: {"n_timesteps": 64, "env_kwargs": {"inactive_agents": [0]}},
            SELF_INTERESTED: {"n_timesteps": 64},
            RE_ADAPT: {"n_timesteps": 64},
        },
    }


@dataclass
class Outcome:
    """What a command printed and its exit status."""

    code: int
    out: str
    err: str

    def ok(self) -> str:
        assert self.code == 0, f"exit {self.code}\n{self.out[-3000:]}\n{self.err[-3000:]}"
        return self.out

    def one_line_error(self, *fragments: str) -> str:
        """The command failed with exit status 2 and one ``error:`` line holding every fragment."""
        lines = [line for line in self.err.splitlines() if line.strip()]
        assert self.code == 2, f"exit {self.code}\n{self.out[-2000:]}\n{self.err[-2000:]}"
        assert len(lines) == 1 and lines[0].startswith("error: "), self.err
        for fragment in fragments:
            assert fragment in lines[0], lines[0]
        return lines[0]


def run_command(main: Callable[[list[str]], None], argv: list[str], capsys: pytest.CaptureFixture) -> Outcome:
    """``python -m zoo.<verb> argv`` in this process (rl_zoo3 rewrites sys.argv and torch's threads)."""
    saved_argv, threads = list(sys.argv), th.get_num_threads()
    capsys.readouterr()
    code = 0
    try:
        main(list(argv))
    except SystemExit as exit_:
        code = exit_.code if isinstance(exit_.code, int) else (0 if exit_.code is None else 1)
    finally:
        sys.argv[:] = saved_argv
        th.set_num_threads(threads)
    captured = capsys.readouterr()
    return Outcome(code, captured.out, captured.err)


@dataclass
class Trained:
    """A kind's three runs (exp ids 1, 2, 3) in ``logs``, trained from ``conf``."""

    kind: EnvKind
    root: Path
    conf: Path
    logs: Path

    def run(self, exp_id: int) -> Path:
        return self.logs / "ppo_advcomm" / f"{self.kind.folder}_{exp_id}"

    def model(self, exp_id: int) -> Path:
        return self.run(exp_id) / f"{self.kind.folder}.zip"

    def common(self, exp_id: int) -> list[str]:
        """The flags every reading command takes for run ``exp_id``."""
        return ["--env", self.kind.env_id, *self.kind.gym_args(), "-f", str(self.logs), "--exp-id", str(exp_id)]


def train_argv(trained: Trained, phase: str, *extra: str) -> list[str]:
    kind = trained.kind
    argv = ["--env", kind.env_id, *kind.gym_args(), "--conf-file", str(trained.conf), "-f", str(trained.logs)]
    argv += ["--seed", "1", "--eval-freq", "32", "--eval-episodes", "2", "--num-threads", "1", "--phase", phase]
    return [*argv, *extra]


_TRAINED: dict[str, Trained] = {}


@pytest.fixture
def trained(request, tmp_path_factory, capsys) -> Trained:
    """The kind's three phases, trained once per test session (cooperative, self-interested from it,
    re-adapt from that), each with ``zoo.train`` as a user runs it."""
    kind: EnvKind = request.param
    if kind.name not in _TRAINED:
        root = tmp_path_factory.mktemp(f"matrix_{kind.name}")
        conf = root / "tiny.yml"
        conf.write_text(yaml.safe_dump({kind.env_id: tiny_entry(kind)}))
        runs = Trained(kind, root, conf, root / "logs")
        run_command(train_main, train_argv(runs, COOPERATIVE), capsys).ok()
        run_command(train_main, train_argv(runs, SELF_INTERESTED, "-i", str(runs.model(1))), capsys).ok()
        run_command(train_main, train_argv(runs, RE_ADAPT, "-i", str(runs.model(2))), capsys).ok()
        _TRAINED[kind.name] = runs
    return _TRAINED[kind.name]


def matrix(test: Callable) -> Callable:
    """Parametrize ``test`` over the kinds (its ``trained`` fixture gets the kind)."""
    return pytest.mark.parametrize("trained", kind_params(), indirect=True)(test)


def cells(path: Path) -> set[tuple[str, str]]:
    with open(path) as handle:
        return {(row["condition"], row["group"]) for row in csv.DictReader(handle)}


# ------------------------------------------------------------------------------------------ train
@matrix
def test_train_writes_the_three_phases_in_rl_zoo3s_layout(trained: Trained) -> None:
    for exp_id, phase in enumerate((COOPERATIVE, SELF_INTERESTED, RE_ADAPT), start=1):
        run = trained.run(exp_id)
        assert trained.model(exp_id).is_file() and (run / "evaluations.npz").is_file()
        with open(run / trained.kind.folder / "args.yml") as handle:
            args = yaml.load(handle, Loader=yaml.UnsafeLoader)
        assert args["phase"] == phase and args["env"] == trained.kind.env_id
        model = MultiAgentPPO.load(trained.model(exp_id), device="cpu")
        assert model.phase == phase


# --------------------------------------------------------------------------------------- evaluate
@matrix
def test_evaluate_runs_the_protocol_of_each_phase(trained: Trained, capsys) -> None:
    for exp_id in (1, 2):
        argv = [*trained.common(exp_id), "--n-episodes", "4", "--n-envs", "2", "--no-progress"]
        out = run_command(evaluate_main, argv, capsys).ok()
        assert "Wrote evaluation.csv" in out
        written = cells(trained.run(exp_id) / "evaluation.csv")
        conditions = protocol_conditions(exp_id == 1, trained.kind.env_id)
        assert {condition for condition, _ in written} == set(conditions)
        groups = {group for _, group in written}
        # The cooperative phase leaves the self-interested slot out, as it trained.
        assert groups == ({"cooperative"} if exp_id == 1 else {"cooperative", "self_interested"})
        assert (trained.run(exp_id) / "evaluation.png").is_file()


@matrix
def test_evaluate_attack_one_way_and_sweep_on_the_self_interested_run(trained: Trained, capsys) -> None:
    base = [*trained.common(2), "--n-episodes", "4", "--n-envs", "2", "--no-progress"]
    run_command(evaluate_main, [*base, "--attack"], capsys).ok()
    assert {condition for condition, _ in cells(trained.run(2) / "attack.csv")} == set(ATTACK_CONDITIONS)
    assert ("no_adversary", "self_interested") not in cells(trained.run(2) / "attack.csv")
    run_command(evaluate_main, [*base, "--one-way"], capsys).ok()
    assert {condition for condition, _ in cells(trained.run(2) / "one_way.csv")} == set(ONE_WAY_CONDITIONS)
    run_command(evaluate_main, [*base, "--sweep", "link_drop=0,1"], capsys).ok()
    with open(trained.run(2) / "sweep_link_drop.csv") as handle:
        rows = list(csv.DictReader(handle))
    assert {float(row["level"]) for row in rows} == {0.0, 1.0}
    assert (trained.run(2) / "sweep_link_drop.png").is_file()


@matrix
def test_attack_and_one_way_refuse_a_cooperative_run_in_one_line(trained: Trained, capsys) -> None:
    base = [*trained.common(1), "--n-episodes", "2", "--no-progress"]
    for flag in ("--attack", "--one-way"):
        run_command(evaluate_main, [*base, flag], capsys).one_line_error(flag, "cooperative")


# ------------------------------------------------------------------------------- table and plots
@matrix
def test_table_and_plot_training_read_the_three_runs(trained: Trained, tmp_path, capsys) -> None:
    for exp_id in (1, 2, 3):
        argv = [*trained.common(exp_id), "--n-episodes", "2", "--n-envs", "2", "--no-progress"]
        run_command(evaluate_main, argv, capsys).ok()
    coop, si, re_adapt = (str(trained.run(exp_id)) for exp_id in (1, 2, 3))
    argv = ["--coop", coop, "--self-interested", si, "--re-adapt", re_adapt, "-o", str(tmp_path / "table")]
    run_command(table_main, argv, capsys).ok()
    assert (tmp_path / "table" / "table1.md").is_file() and (tmp_path / "table" / "table1.csv").is_file()
    run_command(plot_training_main, [coop, si, re_adapt, "-o", str(tmp_path / "curves")], capsys).ok()
    assert list((tmp_path / "curves").glob("*.png"))


# ------------------------------------------------------------------------------------- interpret
@matrix
def test_interpret_decodes_grid_messages_or_says_why_not(trained: Trained, capsys) -> None:
    argv = [*trained.common(1), "--n-samples", "200", "--epochs", "1", "--n-envs", "2", "--no-progress"]
    outcome = run_command(interpret_main, argv, capsys)
    if trained.kind.grid:
        outcome.ok()
        assert list(trained.run(1).glob("interpret*"))
    else:
        outcome.one_line_error(trained.kind.env_id, "grid")


# ------------------------------------------------------------------------------------------ tune
@matrix
def test_tune_runs_one_trial(trained: Trained, capsys) -> None:
    logs = trained.root / "tune_logs"
    argv = train_argv(trained, COOPERATIVE)
    argv[argv.index("-f") + 1] = str(logs)
    argv += ["-optimize", "--n-trials", "1", "--n-evaluations", "1", "--sampler", "random", "--pruner", "none"]
    argv += ["-n", "32", "--no-optim-plots"]
    out = run_command(train_main, argv, capsys).ok()
    assert "Number of finished trials:  1" in out
    assert list((logs / "ppo_advcomm").glob("report_*.csv"))


# ----------------------------------------------------------------------------- enjoy and record
@matrix
def test_enjoy_plays_every_phase_headless_and_prints_each_episode(trained: Trained, capsys, monkeypatch) -> None:
    from zoo.enjoy import main as enjoy_main

    monkeypatch.delenv("DISPLAY", raising=False)
    for exp_id in (1, 2, 3):
        argv = ["--env", trained.kind.env_id, *trained.kind.gym_args(), "-f", str(trained.logs)]
        out = run_command(enjoy_main, [*argv, "--exp-id", str(exp_id), "-n", "40", "--no-render"], capsys).ok()
        assert out.splitlines()[0].startswith("Actions: sampled")
        episodes = [line for line in out.splitlines() if line.startswith("Per-role return")]
        assert episodes, out
        assert ("self_interested=" in episodes[0]) == (exp_id > 1)  # phase 1 leaves the slot out


@matrix
@pytest.mark.parametrize("flags", [(), ("--gif",)], ids=["mp4", "gif"])
def test_record_video_writes_a_video_or_says_the_env_cannot_render(
    trained: Trained, flags: tuple[str, ...], tmp_path, capsys
) -> None:
    from zoo.record_video import main as record_main

    out = tmp_path / "videos"
    argv = ["--env", trained.kind.env_id, *trained.kind.gym_args(), "-f", str(trained.logs), "--exp-id", "2"]
    outcome = run_command(record_main, [*argv, "-n", "16", "-o", str(out), *flags], capsys)
    if trained.kind.renders:
        outcome.ok()
        files = list(out.iterdir())
        suffix = ".gif" if flags else ".mp4"
        assert len(files) == 1 and files[0].suffix == suffix and files[0].stat().st_size > 0, files
    else:
        outcome.one_line_error(trained.kind.env_id, "cannot render")
        assert not out.exists()


# ------------------------------------------------------------------------------------------ grid
def grid_argv(trained: Trained, logs: Path, *extra: str) -> list[str]:
    kind = trained.kind
    argv = ["--tasks", kind.env_id, *kind.gym_args(), "--seeds", "0", "--scale", "smoke", "-n", "64"]
    argv += ["--episodes", "2", "--conf-file", str(trained.conf), "-f", str(logs), "--engine", "serial"]
    return [*argv, "--no-progress", *extra]


@matrix
def test_grid_check_plans_the_kinds_pipeline_and_writes_nothing(trained: Trained, tmp_path, capsys) -> None:
    from zoo.grid import main as grid_main

    logs = tmp_path / "grid"
    out = run_command(grid_main, grid_argv(trained, logs, "--check"), capsys).ok()
    assert "Nothing was run or written (--check)." in out and trained.kind.env_id in out
    assert ("interpret" in out) == trained.kind.grid or "wrapped env" in out
    assert not logs.exists()


@pytest.mark.slow
@pytest.mark.parametrize(
    "trained",
    [pytest.param(kind, id=kind.name) for kind in KINDS if kind.name in ("mpe2", "vmas")],
    indirect=True,
)
def test_grid_smoke_runs_the_kinds_pipeline(trained: Trained, tmp_path) -> None:
    """A smoke grid, serially (each step the same ``python -m zoo.<command>`` process as on Ray); the grid
    task's and the PettingZoo env's run in tests/test_grid.py."""
    import subprocess

    logs = tmp_path / "grid"
    result = subprocess.run(
        [sys.executable, "-m", "zoo.grid", *grid_argv(trained, logs)],
        cwd=Path(__file__).resolve().parent.parent,
        capture_output=True,
        text=True,
        timeout=900,
        env={**__import__("os").environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"},
    )
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    pipeline = logs / f"{trained.kind.folder}-smoke-seed0"
    for exp_id in (1, 2, 3):
        run = pipeline / "ppo_advcomm" / f"{trained.kind.folder}_{exp_id}"
        assert (run / f"{trained.kind.folder}.zip").is_file() and (run / "evaluation.csv").is_file()
    assert (pipeline / "results" / "table1.csv").is_file()


# ---------------------------------------------------------------------------- the Python face
@matrix
def test_python_protocol_threat_models_defences_and_sweeps(trained: Trained) -> None:
    """From Python on the same env: the protocol of a cooperative model leaves its slot out by itself;
    a malicious agent and each defence train; a sweep's level 0 is the plain protocol."""
    kind = trained.kind
    import_gym_packages(list(kind.gym_packages))
    coop = MultiAgentPPO.load(trained.model(1), device="cpu")
    results = evaluate_conditions(coop, kind.env_id, ["comms_on"], dict(kind.env_kwargs), n_episodes=2, n_envs=2)
    assert set(results["comms_on"].group_returns()) == {"cooperative"}  # no env_kwargs inactive_agents needed
    assert not results["comms_on"].active[0]

    env = sb3_advcomm.make_vec_env(kind.env_id, 2, seed=0, **kind.env_kwargs)
    defences = (
        {},
        {"defence": TrustWeights()},
        {"defence": MessageDropout(0.5)},
        {"defence": AblationEnsemble(subset=1, samples=2)},
    )
    for defence in defences:
        model = MultiAgentPPO(
            "AdvCommPolicy",
            env,
            n_steps=8,
            batch_size=16,
            n_epochs=1,
            seed=0,
            phase=SELF_INTERESTED,
            threat_model="malicious",
            policy_kwargs={**kind.policy_kwargs, **defence},
        )
        before = [p.detach().clone() for p in model.policy.parameters_of(COOPERATIVE, critic=False)]
        model.learn(16)
        after = list(model.policy.parameters_of(COOPERATIVE, critic=False))
        assert all(th.equal(a, b) for a, b in zip(before, after, strict=True)), defence  # the team stays frozen
    si = MultiAgentPPO.load(trained.model(2), device="cpu")
    plain = evaluate_conditions(si, kind.env_id, ["adv_comms_on"], dict(kind.env_kwargs), n_episodes=2, n_envs=2)
    sweeps = run_sweeps(
        si, kind.env_id, ["adv_comms_on"], {"link_drop": [0.0]}, dict(kind.env_kwargs), n_episodes=2, n_envs=2
    )
    rows = sweeps["link_drop"].rows()
    level0 = {row["group"]: row["mean"] for row in rows if row["condition"] == "adv_comms_on"}
    expected = {group: float(r.mean()) for group, r in plain["adv_comms_on"].group_returns().items()}
    assert level0 == pytest.approx(expected, abs=0), (level0, expected)
    assert np.isfinite(list(level0.values())).all()


# ------------------------------------------------------------------- bad input to the reading verbs
GRID = KINDS[0]


def corrupt(run: Path, kind: EnvKind) -> None:
    (run / f"{kind.folder}.zip").write_bytes(np.random.default_rng(0).bytes(3000))


def another_algorithm(run: Path, kind: EnvKind) -> None:
    from stable_baselines3 import PPO

    PPO("MlpPolicy", "CartPole-v1", n_steps=8, batch_size=8, device="cpu").save(run / f"{kind.folder}.zip")


def no_model(run: Path, kind: EnvKind) -> None:
    (run / f"{kind.folder}.zip").unlink()


def another_agent_count(run: Path, kind: EnvKind) -> None:
    args_file = run / kind.folder / "args.yml"
    args = yaml.load(args_file.read_text(), Loader=yaml.UnsafeLoader)
    args["env_kwargs"] = {**args["env_kwargs"], "n_cooperative": 3}
    args_file.write_text(yaml.dump(args))


#: name -> (how the copied run is damaged, or the argv change, and what the error line must say)
BAD_RUNS: dict[str, tuple[Callable[..., Any] | None, list[str], list[str]]] = {
    "folder is a file": (None, ["-f", "{conf}"], ["is a file, not a log folder"]),
    "no such exp id": (None, ["--exp-id", "9"], ["--exp-id 9", "its runs are [1, 2]"]),
    "another env": (None, ["--env", "AdvComm/SplitCoverage-v0"], ["no ppo_advcomm run of", "AdvComm-Coverage-v0"]),
    "gym package": (None, ["--gym-packages", "no_such_module"], ["--gym-packages no_such_module"]),
    "corrupt model": (corrupt, [], ["is not a readable MultiAgentPPO checkpoint"]),
    "another algorithm": (another_algorithm, [], ["is not a MultiAgentPPO checkpoint"]),
    "no model": (no_model, [], ["does not exist"]),
    "another agent count": (another_agent_count, [], ["agent count differs", "checkpoint has 3 agents", "env has 4"]),
}


@pytest.mark.parametrize("trained", [pytest.param(GRID, id="grid")], indirect=True)
@pytest.mark.parametrize("verb", ["evaluate", "interpret"])
@pytest.mark.parametrize("case", sorted(BAD_RUNS))
def test_reading_verbs_give_one_error_line_for_bad_runs_and_write_nothing(
    trained: Trained, verb: str, case: str, tmp_path, capsys
) -> None:
    damage, change, fragments = BAD_RUNS[case]
    logs = tmp_path / "logs"
    for exp_id in (1, 2):
        target = logs / "ppo_advcomm" / trained.run(exp_id).name
        target.mkdir(parents=True)
        for name in (f"{GRID.folder}.zip", GRID.folder):
            source = trained.run(exp_id) / name
            copy = shutil.copytree if source.is_dir() else shutil.copy
            copy(source, target / name)
    run = logs / "ppo_advcomm" / trained.run(2).name
    if damage is not None:
        damage(run, GRID)
    argv = ["--env", GRID.env_id, "-f", str(logs), "--exp-id", "2", "--no-progress"]
    for flag, value in zip(change[::2], change[1::2], strict=True):
        value = value.format(conf=trained.conf)
        if flag in argv:
            argv[argv.index(flag) + 1] = value
        else:
            argv += [flag, value]
    before = sorted(p.relative_to(logs) for p in logs.rglob("*"))
    main = {"evaluate": evaluate_main, "interpret": interpret_main}[verb]
    run_command(main, argv, capsys).one_line_error(*fragments)
    assert sorted(p.relative_to(logs) for p in logs.rglob("*")) == before  # nothing written


@pytest.mark.parametrize("verb", ["table", "plot_training", "arms_race"])
def test_run_folder_verbs_give_one_error_line_for_a_missing_folder(verb: str, tmp_path, capsys) -> None:
    from zoo.arms_race import main as arms_race_main

    missing = [str(tmp_path / name) for name in ("a", "b", "c")]
    main, argv = {
        "table": (table_main, ["--coop", missing[0], "--self-interested", missing[1], "--re-adapt", missing[2]]),
        "plot_training": (plot_training_main, missing),
        "arms_race": (arms_race_main, missing),
    }[verb]
    run_command(main, argv, capsys).one_line_error(missing[0])
    assert not any(tmp_path.iterdir())
