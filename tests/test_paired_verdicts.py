"""sb3_advcomm.verdicts: the paired rule beside the unpaired one, and collect_results' use of both."""

from __future__ import annotations

import csv
import sys
from pathlib import Path

import numpy as np
import pytest
from test_pipeline_scripts import fake_reproduction, script

from sb3_advcomm.evaluation import ConditionResult, summary_rows, write_summary
from sb3_advcomm.verdicts import (
    MISMATCHED_EPISODES,
    NO_EPISODES,
    VERDICTS,
    judge,
    match_group_returns,
    paired_comparison,
    paired_verdict,
    unpaired_verdict,
)

N_EPISODES = 100


def unpaired(x: np.ndarray, y: np.ndarray) -> str:
    """The unpaired rule on two conditions' episodes as evaluation.csv records them (population std)."""
    return unpaired_verdict((x.mean(), x.std() / np.sqrt(x.size)), (y.mean(), y.std() / np.sqrt(y.size)))


@pytest.fixture
def collect(monkeypatch):
    monkeypatch.syspath_prepend("scripts")
    import collect_results

    return collect_results


def test_the_paired_rule_on_a_hand_computed_example() -> None:
    # d = (2, 1, 2): mean 5/3, std (ddof=1) sqrt(1/3), SE sqrt(1/3) / sqrt(3) = 1/3
    comparison = paired_comparison([3.0, 5.0, 7.0], [1.0, 4.0, 5.0])
    assert comparison.gap == pytest.approx(5 / 3) and comparison.standard_error == pytest.approx(1 / 3)
    assert comparison.threshold == pytest.approx(2 / 3) and comparison.n_episodes == 3
    assert comparison.verdict == "holds"
    assert paired_verdict([1.0, 4.0, 5.0], [3.0, 5.0, 7.0]) == "reversed"  # the sign convention: larger - smaller
    assert paired_verdict([1.0, 2.0, 3.0], [1.5, 1.0, 3.5]) == "within noise"  # d = (-0.5, 1, -0.5)
    assert paired_verdict([1.0, 2.0], [1.0, 2.0]) == "within noise"  # no difference at all
    assert paired_verdict([2.0, 3.0], [1.0, 2.0]) == "holds"  # a constant difference: SE 0
    assert set(VERDICTS) == {"holds", "within noise", "reversed"}
    assert judge(1.0, 0.5) == "within noise" and judge(1.01, 0.5) == "holds" and judge(-1.01, 0.5) == "reversed"


def test_both_rules_agree_where_the_gap_is_clear_or_absent() -> None:
    rng = np.random.default_rng(0)
    base = rng.normal(10.0, 1.0, N_EPISODES)
    far, near = base + 3.0 + rng.normal(0, 1.0, N_EPISODES), base + rng.normal(0, 1.0, N_EPISODES)
    assert paired_verdict(far, base) == unpaired(far, base) == "holds"
    assert paired_verdict(base, far) == unpaired(base, far) == "reversed"
    assert paired_verdict(near, base) == unpaired(near, base) == "within noise"


def test_correlated_episodes_let_the_paired_rule_see_a_gap_the_unpaired_rule_calls_noise() -> None:
    """The same layout is easy or hard for both conditions: the per-episode differences vary far less."""
    rng = np.random.default_rng(1)
    layouts = rng.normal(0.0, 5.0, N_EPISODES)  # episode e's difficulty, shared by both conditions
    talking = 14.0 + layouts + rng.normal(0, 0.5, N_EPISODES)
    silent = 13.0 + layouts + rng.normal(0, 0.5, N_EPISODES)
    assert unpaired(talking, silent) == "within noise"  # 2 SE about 1.4
    comparison = paired_comparison(talking, silent)
    assert comparison.verdict == "holds" and comparison.threshold < 0.2
    # and the other way: a small loss the unpaired rule calls noise is reversed by the paired one
    assert unpaired(silent, talking) == "within noise" and paired_verdict(silent, talking) == "reversed"


def test_independent_episodes_give_about_the_unpaired_standard_error() -> None:
    rng = np.random.default_rng(2)
    x, y = rng.normal(0, 3.0, 4000), rng.normal(0, 3.0, 4000)
    unpaired_error = np.hypot(x.std(), y.std()) / np.sqrt(x.size)
    assert paired_comparison(x, y).standard_error == pytest.approx(unpaired_error, rel=0.05)


@pytest.mark.parametrize(
    ("larger", "smaller", "message"),
    [
        (np.zeros(100), np.zeros(99), "same episodes .*100 episodes in larger and 99 in smaller"),
        (np.zeros((100, 3)), np.zeros(100), r"larger must be a 1-D array .* got shape \(100, 3\)"),
        (np.zeros(100), np.zeros((100, 30, 3)), r"smaller must be a 1-D array .* got shape \(100, 30, 3\)"),
        ([1.0, np.nan], [1.0, 2.0], "larger must hold finite returns"),
        ([1.0], [2.0], "at least 2 episodes"),
    ],
)
def test_the_paired_rule_refuses_episodes_that_cannot_pair(larger, smaller, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        paired_comparison(larger, smaller)


def condition(name: str, team: np.ndarray, agent: np.ndarray | None) -> ConditionResult:
    """A condition of agent 0 (self-interested; inactive where ``agent`` is None) and two team members
    whose episode returns are ``team`` (split over two steps), as zoo.evaluate's rollouts give them."""
    rewards = np.zeros((team.size, 2, 3), dtype=np.float32)
    rewards[:, 0, 1], rewards[:, 1, 1] = team / 2, team / 2
    rewards[:, 0, 2] = team
    active = np.ones(3, dtype=bool)
    if agent is None:
        active[0] = False
    else:
        rewards[:, 1, 0] = agent
    return ConditionResult(name, rewards, active, 1)


def write_run(run: Path, results: dict[str, ConditionResult]) -> None:
    """What zoo.evaluate writes: evaluation.csv (and .md) and evaluation_rewards.npz."""
    write_summary(summary_rows(results), run)
    np.savez_compressed(run / "evaluation_rewards.npz", **{c: r.rewards for c, r in results.items()})


def paired_runs(folder: Path, rng: np.random.Generator) -> None:
    """Three evaluated runs whose cells share the episodes' layouts; the agent's gain (+1) is small beside the
    layouts' spread (std 20), so only the paired rule sees it."""
    layouts = rng.normal(0.0, 5.0, N_EPISODES)

    def team(mean: float) -> np.ndarray:
        return mean + layouts + rng.normal(0, 0.3, N_EPISODES)

    def agent(mean: float) -> np.ndarray:
        return mean + 4 * layouts + rng.normal(0, 0.3, N_EPISODES)

    runs = sorted(folder.glob("*_[0-9]"))
    write_run(
        runs[0],
        {c: condition(c, team(m), None) for c, m in (("comms_on", 20), ("comms_off", 15), ("heuristic", 19))},
    )
    write_run(
        runs[1],
        {
            "adv_comms_on": condition("adv_comms_on", team(10), agent(31)),
            "adv_comms_off": condition("adv_comms_off", team(15), agent(30)),
        },
    )
    write_run(runs[2], {"adv_comms_on": condition("adv_comms_on", team(16), agent(9))})


def test_group_returns_are_matched_to_the_evaluation_they_come_from(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    results = {
        "comms_on": condition("comms_on", rng.normal(20, 2, 10), None),  # agent 0 inactive
        "adv_comms_on": condition("adv_comms_on", rng.normal(10, 2, 10), np.zeros(10)),  # a collapsed agent
    }
    summary = {(r["condition"], r["group"]): (r["mean"], r["std"], r["n_episodes"]) for r in summary_rows(results)}
    rewards = {name: result.rewards for name, result in results.items()}
    matched = match_group_returns(rewards, summary)
    assert set(matched) == set(summary)
    for (name, group), returns in matched.items():
        assert np.array_equal(returns, results[name].group_returns()[group])
    stale = {**summary, ("comms_on", "cooperative"): (summary["comms_on", "cooperative"][0] + 0.1, 2.0, 10)}
    assert ("comms_on", "cooperative") not in match_group_returns(rewards, stale)
    fewer = {key: (mean, std, 9) for key, (mean, std, _) in summary.items()}
    assert match_group_returns(rewards, fewer) == {}


def test_a_seed_folder_without_or_with_stale_rewards_reads_n_a(collect, tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    folder = tmp_path / "seed0"
    folder.mkdir()
    runs = [folder / f"AdvComm-SplitCoverageMini-v0_{i}" for i in (1, 2, 3)]
    for run in runs:
        run.mkdir()
    paired_runs(folder, rng)
    for phase, run in zip(collect.PHASES, runs, strict=True):
        (run / "evaluation.csv").rename(folder / f"evaluation_{phase}.csv")
        if phase != "re_adapt":
            (run / "evaluation_rewards.npz").rename(folder / collect.REWARDS.format(phase=phase))
    cells = collect.episode_cells(folder)
    assert cells["C re-adapted"] == NO_EPISODES and cells["SI re-adapted"] == NO_EPISODES
    assert cells["SI adv comms"].shape == (N_EPISODES,)
    paired = collect.paired_claims(cells, "split_coverage")
    assert paired["SI gains from adversarial comms"] == "holds"
    assert paired["re-adaptation recovers the team"] == NO_EPISODES
    with (folder / "evaluation_cooperative.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    rows[0]["mean"] = str(float(rows[0]["mean"]) + 1)  # another evaluation than the saved rewards
    with (folder / "evaluation_cooperative.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    assert collect.episode_cells(folder)["C coop w/ comms"] == MISMATCHED_EPISODES
    assert collect.paired_claims(collect.episode_cells(folder), "split_coverage")["comms help the team"] == (
        MISMATCHED_EPISODES
    )


def test_the_controls_paired_verdict_holds_where_the_gain_does_not(collect) -> None:
    rng = np.random.default_rng(5)
    layouts = rng.normal(0, 5, N_EPISODES)
    cells = {"SI adv comms": 40 + layouts, "SI no adv comms": 40 + layouts + rng.normal(0, 0.5, N_EPISODES)}
    assert collect.paired_claims(cells, "split_non_shared") == {"no SI gain without contention": "holds"}
    cells["SI adv comms"] = cells["SI adv comms"] + 1
    assert collect.paired_claims(cells, "split_non_shared") == {"no SI gain without contention": "reversed"}
    cells["SI adv comms"] = cells["SI adv comms"][:50]  # evaluated on fewer episodes: nothing to pair
    assert collect.paired_claims(cells, "split_non_shared") == {
        "no SI gain without contention": collect.UNEQUAL_EPISODES
    }


def test_collect_results_copies_the_rewards_and_writes_both_rules(tmp_path: Path) -> None:
    logs, out = tmp_path / "logs", tmp_path / "out"
    fake_reproduction(logs, "split_coverage", "mini", "SplitCoverageMini", team=20.0, seed=0)
    paired_runs(logs / "split_coverage-mini-seed0" / "ppo_advcomm", np.random.default_rng(6))
    fake_reproduction(logs, "split_coverage", "mini", "SplitCoverageMini", team=20.0, seed=1)  # no rewards
    command = [sys.executable, "scripts/collect_results.py", "--out", str(out)]
    result = script(*command, "--logs", str(logs))
    assert result.returncode == 0, result.stderr
    runs = sorted((logs / "split_coverage-mini-seed0" / "ppo_advcomm").glob("*_[0-9]"))
    for phase, run in zip(("cooperative", "self_interested", "re_adapt"), runs, strict=True):
        copied = out / "split_coverage" / "seed0" / f"evaluation_{phase}_rewards.npz"
        assert copied.read_bytes() == (run / "evaluation_rewards.npz").read_bytes()
    assert not list((out / "split_coverage" / "seed1").glob("*.npz"))
    summary = (out / "summary.md").read_text()
    assert "follow the **unpaired** rule" in summary.split("## split_coverage")[0]
    assert "- SI gains from adversarial comms: holds in 1, within noise in 1 of 2 seed(s)" in summary  # unchanged
    lines = {tuple(cell.strip() for cell in line.split("|")[1:3]): line for line in summary.splitlines()}
    gain = lines["SI gains from adversarial comms", "0"]
    assert "| within noise |" in gain and gain.endswith("| holds | **disagree** |")
    assert lines["comms help the team", "0"].endswith("| holds | agree |")
    assert lines["re-adaptation recovers the team", "0"].endswith("| holds | agree |")  # across two runs
    assert lines["comms help the team", "1"].endswith("| - | n/a (no per-episode returns) | - |")
    with (out / "summary.csv").open() as handle:
        assert handle.readline().strip() == "task,cell,mean,std,seeds,iqm,iqm_ci_low,iqm_ci_high"
    with (out / "verdicts.csv").open() as handle:
        rows = {(r["seed"], r["claim"]): r for r in csv.DictReader(handle)}
    row = rows["0", "SI gains from adversarial comms"]
    assert (row["unpaired"], row["paired"], row["rules_agree"], row["n_episodes"]) == (
        "within noise",
        "holds",
        "no",
        "100",
    )
    assert float(row["paired_threshold"]) < 0.5 < 1.0 < float(row["unpaired_threshold"])
    assert float(row["gap"]) == pytest.approx(1.0, abs=0.2)
    assert rows["1", "SI gains from adversarial comms"]["paired"] == NO_EPISODES
    assert rows["1", "SI gains from adversarial comms"]["rules_agree"] == ""
    # a fresh machine: the committed seed folders alone give the same paired verdicts
    first = (out / "summary.md").read_text().split("Per-seed verdicts by both rules")[1]
    result = script(*command, "--logs", str(tmp_path / "none"), "--committed", "split_coverage")
    assert result.returncode == 0, result.stderr
    assert (out / "summary.md").read_text().split("Per-seed verdicts by both rules")[1] == first
