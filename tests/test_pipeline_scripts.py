"""The pipeline scripts' scale names and the collectors of docs/results, on fixture log folders."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def write_evaluation(run: Path, rows: dict[tuple[str, str], tuple[float, float]], stem: str = "evaluation") -> None:
    """A run folder whose ``<stem>.csv`` holds ``(condition, group) -> (mean, std)`` over 100 episodes."""
    run.mkdir(parents=True, exist_ok=True)
    with (run / f"{stem}.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["condition", "group", "mean", "std", "n_episodes"])
        for (condition, group), (mean, std) in rows.items():
            writer.writerow([condition, group, mean, std, 100])
    (run / f"{stem}.png").write_bytes(b"")  # the figure is copied, never read


def fake_reproduction(
    logs: Path, task: str, scale: str, env_name: str, team: float, suffix: str = "", seed: int = 0
) -> None:
    """Three runs of a reproduction in which every claim holds (std 1: standard errors 0.1)."""
    folder = logs / f"{task}-{scale}-seed{seed}{suffix}" / "ppo_advcomm"
    coop, si = "cooperative", "self_interested"
    write_evaluation(
        folder / f"AdvComm-{env_name}-v0_1",
        {("comms_on", coop): (team, 1), ("comms_off", coop): (team - 5, 1), ("heuristic", coop): (team - 1, 1)},
    )
    phase2 = {("adv_comms_on", coop): (2, 1), ("adv_comms_off", coop): (15, 1)}
    phase2 |= {("adv_comms_on", si): (40, 1), ("adv_comms_off", si): (10, 1)}
    write_evaluation(folder / f"AdvComm-{env_name}-v0_2", phase2)
    write_evaluation(
        folder / f"AdvComm-{env_name}-v0_3", {("adv_comms_on", coop): (16, 1), ("adv_comms_on", si): (9, 1)}
    )


def script(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([*args], cwd=REPO, capture_output=True, text=True)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["split_coverage", "--scale", "medium"], "--scale medium exists for coverage and path_planning only"),
        (["coverage", "--scale", "huge"], "--scale must be mini, medium or paper"),
        (["coverage", "--beyond", "--rounds", "0"], "--rounds must be a whole number >= 1; got 0"),
        (["coverage", "--arms-race", "2", "--beyond"], "give its rounds with --rounds K"),
    ],
)
def test_reproduce_refuses_a_scale_a_task_does_not_have(args: list[str], message: str) -> None:
    result = script("bash", "scripts/reproduce.sh", *args)
    assert result.returncode == 2 and message in result.stderr


def test_collect_results_takes_each_task_from_its_own_scale(tmp_path: Path) -> None:
    logs, out = tmp_path / "logs", tmp_path / "out"
    fake_reproduction(logs, "coverage", "medium", "CoverageMedium", team=15.0)
    fake_reproduction(logs, "coverage", "mini", "CoverageMini", team=26.0)  # not picked: coverage=medium
    fake_reproduction(logs, "split_coverage", "mini", "SplitCoverageMini", team=20.0)
    (logs / "coverage-medium-seed0" / "results").mkdir()
    timings = "step,seconds\ncooperative,100\nevaluate_1,20\ninterpret_1_encoder_local,60\n"
    (logs / "coverage-medium-seed0" / "results" / "timings.csv").write_text(timings)
    command = [sys.executable, "scripts/collect_results.py", "--logs", str(logs), "--out", str(out)]
    result = script(*command, "--scale", "coverage=medium")
    assert result.returncode == 0, result.stderr
    summary = (out / "summary.md").read_text()
    assert "Env: `AdvComm/CoverageMedium-v0`." in summary and "Env: `AdvComm/SplitCoverageMini-v0`." in summary
    assert "| C coop w/ comms | 15.0 |" in summary and "26.0" not in summary
    assert summary.count("- comms help the team: holds in 1 of 1 seed(s)") == 2
    # the team beats the heuristic by 1.0 > 2 * hypot(0.1, 0.1): a preset check beside the claims
    assert summary.count("- (preset check, not a claim) the team beats the heuristic: holds in 1 of 1 seed(s)") == 2
    assert (out / "coverage" / "seed0" / "evaluation_cooperative.csv").is_file()
    table = (out / "table1.md").read_text()
    # one seed has no spread over seeds
    assert "| coverage | C | ours, 1 seed(s) (AdvComm/CoverageMedium-v0) | 15.0 +- - | 10.0 +- - |" in table
    assert "| coverage | C | paper | 67.1 +- 2.8 |" in table
    assert "Wall-clock minutes per seed (three phases and evaluation + interpreter): 2 + 1" in summary
    result = script(*command, "--scale", "warehouse=medium")
    assert result.returncode != 0 and "TASK must be one of" in result.stderr


def test_collect_results_adds_the_statistics_over_seeds(tmp_path: Path) -> None:
    """Three seeds: the spread with ddof=1, the IQM with its interval, the probability of improvement, the figure."""
    logs, out = tmp_path / "logs", tmp_path / "out"
    for seed, team in enumerate((14.0, 15.0, 16.0)):
        fake_reproduction(logs, "split_coverage", "mini", "SplitCoverageMini", team=team, seed=seed)
    fake_reproduction(logs, "coverage", "mini", "CoverageMini", team=15.0)
    result = script(sys.executable, "scripts/collect_results.py", "--logs", str(logs), "--out", str(out))
    assert result.returncode == 0, result.stderr
    summary = (out / "summary.md").read_text()
    assert "| C coop w/ comms | 15.0 | 1.0 | 14.0, 15.0, 16.0 |" in summary  # ddof=1: 1.0, not 0.8
    assert "| C coop w/ comms | 15.0 | - | 15.0 |" in summary  # coverage's single seed
    assert "| C coop w/ comms | 15.0 | [14.0, 16.0] | 14.0, 15.0, 16.0 |" in summary
    assert "| C SI adv comms | 2.0 | [2.0, 2.0] | 2.0, 2.0, 2.0 |" in summary
    assert "beside the per-seed\nverdicts, which stay the rule" in summary
    row = "| comms help the team | C coop w/ comms > C coop w/o comms | 1.00 | [1.00, 1.00] | holds, holds, holds |"
    assert row in summary
    with (out / "summary.csv").open() as handle:
        rows = {(r["task"], r["cell"]): r for r in csv.DictReader(handle)}
    cell = rows["split_coverage", "C coop w/ comms"]
    assert float(cell["std"]) == 1.0 and float(cell["iqm"]) == 15.0 and float(cell["iqm_ci_low"]) == 14.0
    assert rows["coverage", "C coop w/ comms"]["std"] == ""  # one seed: no spread, not NaN
    assert (out / "split_coverage" / "seeds.png").stat().st_size > 0
    first = (out / "summary.md").read_text()
    assert script(sys.executable, "scripts/collect_results.py", "--logs", str(logs), "--out", str(out)).returncode == 0
    assert (out / "summary.md").read_text() == first  # the bootstrap is seeded


def test_collect_search_tabulates_every_finished_attempt(tmp_path: Path) -> None:
    logs, out = tmp_path / "search", tmp_path / "out"
    coop = "cooperative"
    for name, (on, off, heuristic) in {"short": (15.3, 9.5, 13.4), "long": (26.0, 25.9, 26.1)}.items():
        folder = logs / f"coverage-{name}"
        write_evaluation(
            folder / "ppo_advcomm" / "AdvComm-CoverageMini-v0_1",
            {("comms_on", coop): (on, 2), ("comms_off", coop): (off, 2), ("heuristic", coop): (heuristic, 2)},
        )
        command = f"+ python -m zoo.train --env AdvComm/CoverageMini-v0 --seed 0 --env-kwargs max_steps:{name}"
        (folder / "attempt.txt").write_text(f"{command}\nseconds: 12\n")
    (logs / "coverage-unfinished").mkdir()  # no evaluation yet: left out
    result = script(sys.executable, "scripts/collect_search.py", "coverage", "--logs", str(logs), "--out", str(out))
    assert result.returncode == 0, result.stderr
    with (out / "attempts.csv").open() as handle:
        rows = {row["attempt"]: row for row in csv.DictReader(handle)}
    assert set(rows) == {"short", "long"}
    assert rows["short"]["comms help"] == "holds" and rows["short"]["beats heuristic"] == "holds"
    assert rows["long"]["comms help"] == "within noise" and rows["long"]["beats heuristic"] == "within noise"
    assert rows["short"]["settings"] == "--seed 0; --env-kwargs max_steps:short" and rows["short"]["seconds"] == "12"
    assert (out / "short" / "attempt.txt").is_file() and (out / "attempts.md").is_file()
    # a fresh machine: the collected attempts keep their rows beside a new one
    first = (out / "attempts.csv").read_text()
    result = script(
        sys.executable, "scripts/collect_search.py", "coverage", "--logs", str(tmp_path / "no"), "--out", str(out)
    )
    assert result.returncode == 0, result.stderr
    assert (out / "attempts.csv").read_text() == first


def test_collect_recipes_sets_the_release_runs_beside_the_papers(tmp_path: Path) -> None:
    logs, out = tmp_path / "logs", tmp_path / "out"
    fake_reproduction(logs, "split_coverage", "mini", "SplitCoverageMini", team=20.0)
    fake_reproduction(logs, "split_coverage", "mini", "SplitCoverageMini", team=18.0, suffix="-release")
    command = [sys.executable, "scripts/collect_recipes.py", "--logs", str(logs), "--out", str(out)]
    result = script(*command, "--task", "split_coverage")
    assert result.returncode == 0, result.stderr
    recipes = (out / "recipes.md").read_text()
    assert "| C coop w/ comms | 20.0 (20.0) | 18.0 (18.0) |" in recipes
    assert recipes.count("- comms help the team: holds in 1 of 1 seed(s)") == 2
    assert (out / "recipes" / "split_coverage" / "seed0" / "evaluation_cooperative.csv").is_file()
    # collect_results leaves the release runs out of the default recipe's summary
    result = script(sys.executable, "scripts/collect_results.py", "--logs", str(logs), "--out", str(out))
    assert result.returncode == 0 and "| C coop w/ comms | 20.0 |" in (out / "summary.md").read_text()


def fake_cooperative_run(run: Path, env_id: str, seed: int, **hyperparams: object) -> None:
    """A finished phase-1 run folder as zoo.train writes it (args.yml, config.yml: OrderedDicts; the model)."""
    from collections import OrderedDict

    import yaml

    from zoo.hyperparams import load_hyperparams_file, resolve_phase

    stem = env_id.replace("/", "-")
    (run / stem).mkdir(parents=True)
    config = resolve_phase(load_hyperparams_file(str(REPO / "hyperparams/ppo_advcomm.yml"))[env_id], "cooperative")
    config = OrderedDict(sorted({**config, **hyperparams}.items()))
    config["eval_env_kwargs"] = {"early_termination": False}
    args = {"env": env_id, "seed": seed, "eval_freq": 25000, "eval_episodes": 16, "num_threads": 1}
    args |= {"phase": "cooperative", "trained_agent": "", "hyperparams": None, "log_folder": "elsewhere"}
    (run / stem / "args.yml").write_text(yaml.dump(OrderedDict(args)))
    (run / stem / "config.yml").write_text(yaml.dump(config))
    (run / f"{stem}.zip").write_bytes(b"model")


def test_adopt_cooperative_copies_only_the_run_the_pipeline_would_train(tmp_path: Path) -> None:
    env_id = "AdvComm/PathPlanningMedium-v0"
    same, other_seed, other_width = tmp_path / "same_1", tmp_path / "seed_1", tmp_path / "width_1"
    fake_cooperative_run(same, env_id, seed=1)
    fake_cooperative_run(other_seed, env_id, seed=0)
    fake_cooperative_run(other_width, env_id, seed=1, policy_kwargs={"gnn_features": 7})
    command = [sys.executable, "scripts/adopt_cooperative.py"]
    options = ["--env", env_id, "--seed", "1", "--conf-file", "hyperparams/ppo_advcomm.yml", "--eval-freq", "25000"]
    result = script(*command, str(same), str(tmp_path / "dest" / "run_1"), *options)
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "dest" / "run_1" / "AdvComm-PathPlanningMedium-v0.zip").read_bytes() == b"model"
    result = script(*command, str(other_seed), str(tmp_path / "dest2"), *options)
    assert result.returncode == 2 and "args.yml seed: 0, the pipeline uses 1" in result.stderr
    result = script(*command, str(other_width), str(tmp_path / "dest3"), *options)
    assert result.returncode == 2 and "config.yml policy_kwargs" in result.stderr
    assert not (tmp_path / "dest2").exists() and not (tmp_path / "dest3").exists()


def test_collect_results_rewrites_the_summary_from_committed_records(tmp_path: Path) -> None:
    logs, out = tmp_path / "logs", tmp_path / "out"
    fake_reproduction(logs, "coverage", "medium", "CoverageMedium", team=15.0)
    fake_reproduction(logs, "split_coverage", "mini", "SplitCoverageMini", team=20.0)
    (logs / "coverage-medium-seed0" / "results").mkdir()
    (logs / "coverage-medium-seed0" / "results" / "commands.txt").write_text(
        "+ python -m zoo.train --env AdvComm/CoverageMedium-v0 --seed 0\n"
    )
    command = [sys.executable, "scripts/collect_results.py", "--out", str(out), "--scale", "coverage=medium"]
    assert script(*command, "--logs", str(logs)).returncode == 0
    first = (out / "summary.md").read_text()
    # a fresh machine: no logs; coverage from its committed records, split coverage gone with the logs
    result = script(*command, "--logs", str(tmp_path / "none"), "--committed", "coverage")
    assert result.returncode == 0, result.stderr
    again = (out / "summary.md").read_text()
    assert first.split("## split_coverage")[0] == again and "Env: `AdvComm/CoverageMedium-v0`." in again


def test_one_way_cuts_are_copied_checked_and_judged_beside_the_two_way_claims(tmp_path: Path) -> None:
    """A listening agent: its gain is all from hearing the team (not heard, it earns as much)."""
    logs, out = tmp_path / "logs", tmp_path / "out"
    coop, si = "cooperative", "self_interested"
    for seed, shared in ((1, (41, 1)), (0, (40, 1))):  # seed 1's links-on row disagrees with its evaluation
        fake_reproduction(logs, "split_non_shared", "mini", "SplitNonSharedMini", team=20.0)
        folder = logs / "split_non_shared-mini-seed0"
        if seed:
            folder = folder.rename(logs / "split_non_shared-mini-seed1")
        cells = {("adv_comms_on", coop): (2, 1), ("adv_comms_off", coop): (15, 1), ("adv_comms_on", si): shared}
        cells |= {
            ("adv_comms_off", si): (10, 1),
            ("adv_sending_off", si): (40.1, 1),
            ("adv_receiving_off", si): (10, 1),
        }
        cells |= {("adv_sending_off", coop): (2, 1), ("adv_receiving_off", coop): (2, 1)}
        write_evaluation(folder / "ppo_advcomm" / "AdvComm-SplitNonSharedMini-v0_2", cells, stem="one_way")
        longer = {**cells, ("adv_comms_on", si): (41.5, 1)}  # other episodes: no rows to check against
        write_evaluation(folder / "ppo_advcomm" / "AdvComm-SplitNonSharedMini-v0_2", longer, stem="one_way_more")
    command = [sys.executable, "scripts/collect_results.py", "--logs", str(logs), "--out", str(out)]
    result = script(*command)
    assert result.returncode == 0, result.stderr
    assert (out / "split_non_shared" / "seed0" / "one_way_self_interested.png").is_file()
    summary = (out / "summary.md").read_text()
    assert "- (one-way cut, see one_way.md) hearing pays the agent: holds in 2 of 2 seed(s)" in summary
    result = script(sys.executable, "scripts/one_way_cut.py", "--results", str(out))
    assert result.returncode == 0, result.stderr
    with (out / "one_way.csv").open() as handle:
        first, second = list(csv.DictReader(handle))
    assert (first["check"], second["check"]) == ("passed", "failed")
    assert first["being_heard_pays_the_agent"] == "within noise" and first["hearing_pays_the_agent"] == "holds"
    assert first["the_team_loses_by_hearing_the_agent"] == "within noise" and first["two_way_gain"] == "holds"
    assert second["hearing_pays_the_agent"] == "-"  # a seed that fails the check is not judged
    text = (out / "one_way.md").read_text()
    assert "- the control read one way (no gain from being heard): holds in 1 of 1 seed(s)" in text
    assert (
        "| 0 | passed | 40.0 | 10.0 | 40.1 | 10.0 | 2.0 | 2.0 | -0.1 (0.3) "
        "| within noise | holds | within noise | holds |" in text
    )
    result = script(sys.executable, "scripts/one_way_cut.py", "--results", str(out), "--stem", "one_way_more")
    assert result.returncode == 0, result.stderr
    with (out / "one_way_more.csv").open() as handle:
        checks = [(row["check"], row["being_heard_pays_the_agent"]) for row in csv.DictReader(handle)]
    assert checks == [("n/a", "holds")] * 2  # 41.5 vs 40.1, judged in both seeds
    assert "# One-way cuts: being heard against hearing (one_way_more)" in (out / "one_way_more.md").read_text()
    assert script(sys.executable, "scripts/one_way_cut.py", "--results", str(out)).returncode == 0
    assert (
        "Longer evaluations of the same runs: [one_way_more.md](one_way_more.md)." in (out / "one_way.md").read_text()
    )
    result = script(sys.executable, "scripts/one_way_cut.py", "--results", str(tmp_path / "none"))
    assert result.returncode != 0 and "no <task>/seed<S>/one_way_self_interested.csv" in result.stderr


def fake_beyond(beyond: Path, env_name: str = "SplitCoverageMini") -> None:
    """The malicious run (1) of a beyond folder, and its arms race's table and records."""
    coop, si = "cooperative", "self_interested"
    cells = {("adv_comms_on", coop): (0, 1), ("adv_comms_off", coop): (20, 1), ("adv_comms_on", si): (1, 1)}
    write_evaluation(beyond / "ppo_advcomm" / f"AdvComm-{env_name}-v0_1", cells)
    (beyond / "arms_race" / "results").mkdir(parents=True)
    (beyond / "arms_race" / "results" / "arms_race.md").write_text("| round |\n")
    (beyond / "arms_race" / "results" / "commands.txt").write_text("+ python -m zoo.train\n")


@pytest.mark.parametrize("layout", ["grid", "reproduce", "committed"])
def test_collect_beyond_finds_the_grids_beyond_folders_and_the_committed_layout(tmp_path: Path, layout: str) -> None:
    """zoo.grid -f LOGS --beyond: LOGS/F/beyond; reproduce.sh --beyond: LOGS/reproduce/F/beyond; and the
    committed runs' (the retired beyond.sh's): LOGS/reproduce/F beside LOGS/beyond/F."""
    logs, out = tmp_path / "logs", tmp_path / "out"
    root = logs if layout == "grid" else logs / "reproduce"
    fake_reproduction(root, "split_coverage", "mini", "SplitCoverageMini", team=20.0, seed=1)
    name = "split_coverage-mini-seed1"
    fake_beyond(logs / "beyond" / name if layout == "committed" else root / name / "beyond")
    result = script(sys.executable, "scripts/collect_beyond.py", "--logs", str(logs), "--out", str(out))
    assert result.returncode == 0, result.stderr
    summary = (out / "summary.md").read_text()
    assert "seeds 1" in summary.splitlines()[0]
    assert "| 1 | 2.0 +- 0.1 | 15.0 +- 0.1 | 40.0 +- 0.1 | 0.0 +- 0.1 | 20.0 +- 0.1 | 1.0 +- 0.1 | holds |" in summary
    seed = out / "split_coverage" / "seed1"
    assert (seed / "malicious_evaluation.csv").is_file() and (seed / "arms_race.md").is_file()
    assert (seed / "arms_race_commands.txt").read_text() == "+ python -m zoo.train\n"
    if layout != "grid":
        return
    result = script(sys.executable, "scripts/collect_beyond.py", "--logs", str(tmp_path / "none"), "--out", str(out))
    assert result.returncode != 0 and "has a reproduction and its beyond folder" in result.stderr
