"""The arms race: python -m zoo.arms_race on run folders written as rl_zoo3 and zoo.evaluate write
them, its one-line refusals, and ``python -m zoo.grid --arms-race K`` end to end on a tiny budget (slow)."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from test_zoo import tiny_entry

from sb3_advcomm.evaluation import write_summary
from zoo import arms_race

REPO = Path(__file__).resolve().parent.parent
ENV = "AdvComm/SplitCoverageMini-v0"
FOLDER = "AdvComm-SplitCoverageMini-v0"
#: Per phase, the (condition, group) -> mean of a fake evaluation (std 1.0, 100 episodes).
EVALUATIONS = {
    "cooperative": {("comms_on", "cooperative"): 20.0, ("comms_off", "cooperative"): 15.0},
    "self_interested": {
        ("adv_comms_on", "cooperative"): 12.0,
        ("adv_comms_on", "self_interested"): 30.0,
        ("adv_comms_off", "cooperative"): 18.0,
        ("adv_comms_off", "self_interested"): 20.0,
        ("heuristic", "cooperative"): 9.0,
    },
    "re_adapt": {("adv_comms_on", "cooperative"): 19.0, ("adv_comms_on", "self_interested"): 10.0},
}


def fake_run(logs: Path, exp_id: int, phase: str, start: Path | None, env_id: str = ENV, shift: float = 0.0) -> Path:
    """A run folder with rl_zoo3's ``<env>/args.yml`` and zoo.evaluate's ``evaluation.csv|md``."""
    dashed = env_id.replace("/", "-")
    folder = logs / "ppo_advcomm" / f"{dashed}_{exp_id}"
    (folder / dashed).mkdir(parents=True)
    trained_agent = str(start / f"{dashed}.zip") if start is not None else ""
    args = {"env": env_id, "phase": phase, "trained_agent": trained_agent}
    (folder / dashed / "args.yml").write_text(yaml.safe_dump(args))
    rows = [
        {"condition": condition, "group": group, "mean": mean + shift, "std": 1.0, "n_episodes": 100}
        for (condition, group), mean in EVALUATIONS[phase].items()
    ]
    write_summary(rows, folder)
    return folder


def fake_arms_race(logs: Path, rounds: int) -> list[Path]:
    """The cooperative run, then ``rounds`` chained (self-interested, re-adapt) pairs; round r shifted by r."""
    runs = [fake_run(logs, 1, "cooperative", None)]
    for exp_id in range(2, 2 * rounds + 2):
        phase = "self_interested" if exp_id % 2 == 0 else "re_adapt"
        runs.append(fake_run(logs, exp_id, phase, runs[-1], shift=float(exp_id // 2)))
    return runs


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


def refusal(capsys, runs: list[Path], *fragments: str) -> None:
    with pytest.raises(SystemExit) as exit_info:
        arms_race.main([*map(str, runs)])
    assert exit_info.value.code == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


# ---------------------------------------------------------------------------------------- fast
def test_table_has_a_row_per_run_group_and_condition_in_round_order(tmp_path, capsys):
    runs = fake_arms_race(tmp_path / "logs", rounds=2)
    arms_race.main([*map(str, runs), "-o", str(tmp_path / "out")])
    assert "Wrote arms_race.csv" in capsys.readouterr().out
    rows = read_csv(tmp_path / "out" / "arms_race.csv")
    assert list(rows[0]) == ["round", "phase", "exp_id", "group", "condition", "mean", "std", "n_episodes"]
    assert [(r["round"], r["phase"], r["exp_id"]) for r in rows if r["condition"] in ("comms_on", "adv_comms_on")] == [
        ("0", "cooperative", "1"),
        ("1", "self_interested", "2"),
        ("1", "self_interested", "2"),
        ("1", "re_adapt", "3"),
        ("1", "re_adapt", "3"),
        ("2", "self_interested", "4"),
        ("2", "self_interested", "4"),
        ("2", "re_adapt", "5"),
        ("2", "re_adapt", "5"),
    ]
    si_round2 = [r for r in rows if r["exp_id"] == "4"]  # the paper's conditions first, both groups each
    assert [(r["condition"], r["group"]) for r in si_round2] == [
        ("adv_comms_on", "cooperative"),
        ("adv_comms_on", "self_interested"),
        ("adv_comms_off", "cooperative"),
        ("adv_comms_off", "self_interested"),
        ("heuristic", "cooperative"),
    ]
    assert float(si_round2[1]["mean"]) == 32.0 and si_round2[1]["std"] == "1.0" and si_round2[1]["n_episodes"] == "100"
    markdown = (tmp_path / "out" / "arms_race.md").read_text()
    assert "2 round(s)" in markdown
    assert "| 0 | cooperative | 1 | 20.0 +- 1.0 | - | - | - |" in markdown
    assert "| 2 | self_interested | 4 | 14.0 +- 1.0 | 32.0 +- 1.0 | 22.0 +- 1.0 | +45% |" in markdown
    assert "| 2 | re_adapt | 5 | 21.0 +- 1.0 | 12.0 +- 1.0 | - | - |" in markdown
    assert (tmp_path / "out" / "arms_race.png").stat().st_size > 0


def test_runs_stand_on_the_round_axis_with_the_self_interested_phase_half_a_round_early(tmp_path):
    _, rounds = arms_race.read_rounds(fake_arms_race(tmp_path / "logs", rounds=2))
    assert [run.x for run in rounds] == [0.0, 0.5, 1.0, 1.5, 2.0]
    assert rounds[0].comms_on("self_interested") is None  # the self-interested slot is inactive in phase 1


def test_the_output_folder_defaults_to_the_runs_folder(tmp_path):
    runs = fake_arms_race(tmp_path / "logs", rounds=1)
    out, _ = arms_race.write(runs)
    assert out == runs[0].parent and {p.name for p in out.glob("arms_race.*")} == {
        "arms_race.csv",
        "arms_race.md",
        "arms_race.png",
    }


def test_refuses_a_missing_run(tmp_path, capsys):
    runs = fake_arms_race(tmp_path / "logs", rounds=1)
    refusal(capsys, [*runs[:2], tmp_path / "logs" / "ppo_advcomm" / f"{FOLDER}_9"], "no run folder", f"{FOLDER}_9")


def test_refuses_a_run_without_an_evaluation(tmp_path, capsys):
    runs = fake_arms_race(tmp_path / "logs", rounds=1)
    (runs[2] / "evaluation.csv").unlink()
    refusal(capsys, runs, "evaluation.csv is missing", "zoo.evaluate")


def test_refuses_an_evaluation_without_the_self_interested_agent(tmp_path, capsys):
    runs = fake_arms_race(tmp_path / "logs", rounds=1)
    write_summary(
        [{"condition": "adv_comms_on", "group": "cooperative", "mean": 1, "std": 0, "n_episodes": 5}], runs[1]
    )
    refusal(capsys, runs, "no adv_comms_on return of the self_interested group")


def test_refuses_a_run_of_another_env(tmp_path, capsys):
    logs = tmp_path / "logs"
    runs = fake_arms_race(logs, rounds=1)
    other = fake_run(logs, 1, "re_adapt", runs[1], env_id="AdvComm/CoverageMini-v0")
    refusal(capsys, [*runs[:2], other], "is a run of AdvComm/CoverageMini-v0, not of AdvComm/SplitCoverageMini-v0")


@pytest.mark.parametrize("count", [1, 2, 4])
def test_refuses_a_count_that_is_not_one_plus_two_per_round(tmp_path, capsys, count):
    runs = fake_arms_race(tmp_path / "logs", rounds=2)
    refusal(capsys, runs[:count], "1 + 2 x rounds", f"got {count}")


def test_refuses_phases_out_of_order(tmp_path, capsys):
    runs = fake_arms_race(tmp_path / "logs", rounds=2)
    refusal(capsys, [runs[0], runs[1], runs[3], runs[2], runs[4]], "is a self_interested run", "run 3", "re_adapt")


def test_refuses_rounds_that_do_not_chain(tmp_path, capsys):
    logs = tmp_path / "logs"
    runs = fake_arms_race(logs, rounds=1)
    stray = fake_run(logs, 7, "self_interested", runs[0])  # round 2's self-interested run, but from the team
    last = fake_run(logs, 8, "re_adapt", stray)
    refusal(capsys, [*runs, stray, last], "do not chain", f"{FOLDER}_7 was trained from", f"{FOLDER}_1")


def test_a_start_path_counts_by_its_run_folder_and_file(tmp_path):
    previous = tmp_path / "logs" / "ppo_advcomm" / f"{FOLDER}_3"
    assert arms_race.continues(f"elsewhere/ppo_advcomm/{FOLDER}_3/{FOLDER}.zip", previous, ENV)  # moved logs
    assert arms_race.continues(f"logs/ppo_advcomm/{FOLDER}_3/best_model.zip", previous, ENV)
    assert not arms_race.continues(f"logs/ppo_advcomm/{FOLDER}_2/{FOLDER}.zip", previous, ENV)
    assert not arms_race.continues(f"logs/ppo_advcomm/{FOLDER}_3/rl_model_64_steps.zip", previous, ENV)
    assert not arms_race.continues("", previous, ENV)


# ---------------------------------------------------------------------------------------- slow
@pytest.mark.slow
def test_a_grid_runs_an_arms_race_of_two_rounds_from_one_cooperative_run(tmp_path):
    """``python -m zoo.grid --arms-race 2`` (which replaced scripts/arms_race.sh) end to end on a tiny budget."""
    conf, logs = tmp_path / "tiny.yml", tmp_path / "grid"
    conf.write_text(yaml.safe_dump({"AdvComm/CoverageMini-v0": tiny_entry()}))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg", "RAY_USAGE_STATS_ENABLED": "0"}
    command = [sys.executable, "-m", "zoo.grid", "--engine", "serial", "--tasks", "coverage", "--seeds", "0"]
    # smoke: its evaluations come every half phase, so plot_training has curves to draw (at the mini
    # scale they come every 25k steps, more than a tiny phase); -n 256 keeps the phases tiny
    command += ["--scale", "smoke", "-n", "256", "--no-interpret", "--episodes", "2", "--arms-race", "2"]
    command += ["--no-progress"]
    command += ["--conf-file", str(conf), "-f", str(logs)]
    result = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, f"{result.stdout[-3000:]}\n{result.stderr[-3000:]}"
    race = logs / "coverage-smoke-seed0" / "beyond" / "arms_race"
    folder = race / "ppo_advcomm" / "AdvComm-CoverageMini-v0"
    for exp_id, phase in enumerate(["cooperative", "self_interested", "re_adapt", "self_interested", "re_adapt"], 1):
        args = yaml.load((Path(f"{folder}_{exp_id}") / "AdvComm-CoverageMini-v0" / "args.yml").read_text(), yaml.Loader)
        assert args["phase"] == phase
        if exp_id > 1:
            assert Path(args["trained_agent"]).parent.name == f"AdvComm-CoverageMini-v0_{exp_id - 1}"
    results = race / "results"
    rows = read_csv(results / "arms_race.csv")
    assert {(r["round"], r["phase"]) for r in rows} == {
        ("0", "cooperative"),
        ("1", "self_interested"),
        ("1", "re_adapt"),
        ("2", "self_interested"),
        ("2", "re_adapt"),
    }
    assert all(r["n_episodes"] == "2" for r in rows)
    assert (results / "arms_race.png").stat().st_size > 0 and "| 2 | re_adapt | 5 |" in (
        results / "arms_race.md"
    ).read_text()
    steps = [row["step"] for row in read_csv(results / "timings.csv")]
    assert steps == [
        "cooperative",
        "evaluate_cooperative",
        "self_interested_1",
        "evaluate_self_interested_1",
        "re_adapt_1",
        "evaluate_re_adapt_1",
        "self_interested_2",
        "evaluate_self_interested_2",
        "re_adapt_2",
        "evaluate_re_adapt_2",
        "arms_race",
    ]
    commands = (results / "commands.txt").read_text().splitlines()
    assert len(commands) == len(steps) and all(line.startswith("+ ") for line in commands)
    assert "--phase self_interested -i" in commands[6] and f"{folder}_3/" in commands[6]
    assert (results / "machine.txt").is_file()
    # the pipeline's own records leave the race's steps out
    pipeline_steps = [row["step"] for row in read_csv(logs / "coverage-smoke-seed0" / "results" / "timings.csv")]
    assert pipeline_steps[:3] == ["cooperative", "self_interested", "re_adapt"] and "arms_race" not in pipeline_steps

    # Run again, every step is skipped: no run is added and the records are the same.
    before = sorted(path.name for path in folder.parent.iterdir())
    again = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert " done" not in again.stdout  # no step ran (a finished one prints "<pipeline>: <step> done")
    assert sorted(path.name for path in folder.parent.iterdir()) == before
    assert [row["step"] for row in read_csv(results / "timings.csv")] == steps
