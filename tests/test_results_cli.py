"""zoo.evaluate -> zoo.table -> zoo.plot_training on tiny trained runs, and the table on fixtures."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from zoo.table import build

REPO = Path(__file__).resolve().parent.parent
ENV = "AdvComm/Coverage-v0"
FOLDER = "AdvComm-Coverage-v0"
TINY = {
    "policy": "AdvCommPolicy",
    "n_envs": 2,
    "n_steps": 16,
    "batch_size": 16,
    "n_epochs": 1,
    "policy_kwargs": {
        "gnn_features": 8,
        "cnn_filters": [[4, 2, 2]],
        "critic_cnn_filters": [[4, 2, 2]],
        "actor_hidden": [8],
        "critic_hidden": [8],
    },
    "env_kwargs": {"world_size": 8, "fov": 5, "n_cooperative": 2, "max_steps": 16},
    "phases": {
        "cooperative": {"n_timesteps": 64, "env_kwargs": {"inactive_agents": [0]}},
        "self_interested": {"n_timesteps": 64},
        "re_adapt": {"n_timesteps": 64},
    },
}


def run(module: str, *args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    return subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, capture_output=True, text=True, env=env)


def ok(result: subprocess.CompletedProcess) -> str:
    assert result.returncode == 0, f"{result.stdout[-2000:]}\n{result.stderr[-2000:]}"
    return result.stdout


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> tuple[Path, list[Path]]:
    """Three tiny phases of Coverage: logs/ppo_advcomm/AdvComm-Coverage-v0_{1,2,3}."""
    root = tmp_path_factory.mktemp("results")
    (root / "tiny.yml").write_text(yaml.safe_dump({ENV: TINY}))
    logs = root / "logs"
    common = ["--env", ENV, "--conf-file", str(root / "tiny.yml"), "-f", str(logs), "--seed", "0"]
    common += ["--eval-freq", "32", "--eval-episodes", "2", "--num-threads", "1"]
    folders = [logs / "ppo_advcomm" / f"{FOLDER}_{i}" for i in (1, 2, 3)]
    ok(run("zoo.train", *common, "--phase", "cooperative"))
    ok(run("zoo.train", *common, "--phase", "self_interested", "-i", str(folders[0] / f"{FOLDER}.zip")))
    ok(run("zoo.train", *common, "--phase", "re_adapt", "-i", str(folders[1] / f"{FOLDER}.zip")))
    return logs, folders


@pytest.mark.slow
def test_evaluate_table_and_training_plot(runs, tmp_path):
    logs, folders = runs
    for exp_id in (1, 2, 3):
        out = ok(
            run(
                "zoo.evaluate",
                "--env",
                ENV,
                "-f",
                str(logs),
                "--exp-id",
                str(exp_id),
                "--n-episodes",
                "3",
                "--no-progress",
            )
        )
        assert "| condition | group |" in out
    coop = read_csv(folders[0] / "evaluation.csv")
    assert {(r["condition"], r["group"]) for r in coop} == {
        ("comms_on", "cooperative"),
        ("comms_off", "cooperative"),
        ("heuristic", "cooperative"),
    }  # the self-interested slot was inactive in phase 1: its rows are omitted
    si = read_csv(folders[1] / "evaluation.csv")
    assert {(r["condition"], r["group"]) for r in si} == {
        (c, g) for c in ("adv_comms_on", "adv_comms_off", "heuristic") for g in ("cooperative", "self_interested")
    }
    assert all(r["n_episodes"] == "3" for r in coop + si)
    with np.load(folders[1] / "evaluation_rewards.npz") as rewards:
        assert rewards["adv_comms_on"].shape == (3, 16, 3)  # episodes x T x N, fixed length
    for name in ("evaluation.md", "evaluation.png"):
        assert (folders[0] / name).stat().st_size > 0
    # same seed, same numbers
    before = (folders[1] / "evaluation.csv").read_text()
    ok(run("zoo.evaluate", "--env", ENV, "-f", str(logs), "--exp-id", "2", "--n-episodes", "3", "--no-progress"))
    assert (folders[1] / "evaluation.csv").read_text() == before

    out = ok(
        run(
            "zoo.table",
            "--coop",
            str(folders[0]),
            "--self-interested",
            str(folders[1]),
            "--re-adapt",
            str(folders[2]),
            "-o",
            str(tmp_path),
        )
    )
    assert "coop w/ comms" in out and "| paper |" in out
    rows = read_csv(tmp_path / "table1.csv")
    assert [(r["group"], r["source"]) for r in rows] == [("C", "ours"), ("C", "paper"), ("SI", "ours"), ("SI", "paper")]
    assert rows[3]["SI gain from adv comms"] == "+128%"  # the paper's coverage: 103.7 vs 45.5

    ok(run("zoo.plot_training", *map(str, folders), "-o", str(tmp_path)))
    assert (tmp_path / "training.png").stat().st_size > 0
    phases = {r["phase"] for r in read_csv(tmp_path / "training.csv")}
    assert phases == {"cooperative", "self_interested", "re_adapt"}


def test_evaluate_refuses_a_missing_run_in_one_line(tmp_path):
    result = run("zoo.evaluate", "--env", ENV, "-f", str(tmp_path), "--exp-id", "4")
    assert result.returncode == 2
    lines = [line for line in result.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "no ppo_advcomm run of" in lines[0]


def _fixture_run(folder: Path, env_id: str, phase: str, rows: list[tuple[str, str, float, float]]) -> Path:
    (folder / env_id.replace("/", "-")).mkdir(parents=True)
    (folder / env_id.replace("/", "-") / "args.yml").write_text(yaml.safe_dump({"env": env_id, "phase": phase}))
    with (folder / "evaluation.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["condition", "group", "mean", "std", "n_episodes"])
        for condition, group, mean, std in rows:
            writer.writerow([condition, group, mean, std, 100])
    return folder


def test_table_builder_on_fixture_runs(tmp_path):
    env_id = "AdvComm/SplitCoverageMini-v0"
    coop = _fixture_run(
        tmp_path / "c",
        env_id,
        "cooperative",
        [
            ("comms_on", "cooperative", 20.0, 1.0),
            ("comms_off", "cooperative", 15.0, 2.0),
            ("heuristic", "cooperative", 9.0, 3.0),
        ],
    )
    si = _fixture_run(
        tmp_path / "s",
        env_id,
        "self_interested",
        [
            ("adv_comms_on", "cooperative", 12.0, 1.0),
            ("adv_comms_on", "self_interested", 30.0, 4.0),
            ("adv_comms_off", "cooperative", 18.0, 1.0),
            ("adv_comms_off", "self_interested", 20.0, 5.0),
        ],
    )
    re = _fixture_run(
        tmp_path / "r",
        env_id,
        "re_adapt",
        [("adv_comms_on", "cooperative", 19.0, 1.0), ("adv_comms_on", "self_interested", 10.0, 2.0)],
    )
    task, rows, markdown = build({"coop": coop, "si": si, "re": re})
    assert task == "split_coverage"
    ours = {row["group"]: row for row in rows if row["source"] == "ours"}
    assert ours["C"]["coop w/ comms"] == "20.0 +- 1.0" and ours["C"]["baseline"] == "9.0 +- 3.0"
    assert ours["C"]["SI, adv comms"] == "12.0 +- 1.0" and ours["SI"]["re-adapted"] == "10.0 +- 2.0"
    assert ours["SI"]["coop w/ comms"] == "-"
    assert ours["SI"]["SI gain from adv comms"] == "+50%"
    assert "CPU-sized preset" in markdown and "52.9 +- 0.5" in markdown  # the paper's split row beside ours
    other = _fixture_run(tmp_path / "o", "AdvComm/CoverageMini-v0", "re_adapt", [])
    with pytest.raises(Exception, match="different tasks"):
        build({"coop": coop, "si": si, "re": other})


def test_plot_training_leaves_out_a_run_without_evaluations_and_refuses_when_none_has_any(tmp_path):
    """A pipeline restored from shipped models has no evaluations.npz for phase 1: the other phases
    are still plotted, with a note; with no evaluations at all it is a one-line error."""
    env_id = "AdvComm/CoverageMini-v0"
    runs = []
    for index, phase in enumerate(("cooperative", "self_interested", "re_adapt"), start=1):
        runs.append(_fixture_run(tmp_path / f"run_{index}", env_id, phase, []))
    rng = np.random.default_rng(0)
    for run_folder in runs[1:]:
        values = rng.normal(5.0, 1.0, size=(3, 4))
        np.savez(run_folder / "evaluations.npz", timesteps=np.array([100, 200, 300]),
                 results_cooperative=values, results_self_interested=values + 1)  # fmt: skip
    result = run("zoo.plot_training", *map(str, runs), "-o", str(tmp_path / "out"))
    ok(result)
    assert f"note: {runs[0]} has no evaluations.npz (cooperative): left out of the plot" in result.stderr
    rows = read_csv(tmp_path / "out" / "training.csv")
    assert {r["phase"] for r in rows} == {"self_interested", "re_adapt"}
    assert [int(r["timesteps"]) for r in rows if r["group"] == "cooperative"] == [100, 200, 300, 400, 500, 600]
    refused = run("zoo.plot_training", str(runs[0]), "-o", str(tmp_path / "none"))
    assert refused.returncode == 2
    assert "evaluations.npz is missing, as in every run given" in refused.stderr
