"""``scripts/collect_attacks.py``: the attacks aimed at the defences gathered and judged by the fixed rule.

A hand-made grid layout (``<pipeline>/beyond/attacks/k<k>/<defence>/<run>/ppo_advcomm/<env>_1/``, the
undefended team as the pipeline's run 3) with per-episode rewards chosen so that each goal comes out
as computed by hand.
"""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
ENV = "AdvComm-SplitCoverageMini-v0"
EPISODES, STEPS, AGENTS = 20, 5, 3  # agent 0 the attacker, agents 1 and 2 the team


def write_run(run: Path, team: dict[str, np.ndarray], attacker: float, certified: float | None = None) -> None:
    """``attack.csv`` and ``attack_rewards.npz`` whose team returns per episode are ``team[condition]``
    (both team members earn it, spread evenly over the steps) and whose attacker earns ``attacker``."""
    run.mkdir(parents=True)
    rewards, rows = {}, []
    for condition, returns in team.items():
        per_step = np.zeros((EPISODES, STEPS, AGENTS))
        per_step[:, :, 1:] = (returns / STEPS)[:, None, None]
        if condition != "no_adversary":
            per_step[:, :, 0] = attacker / STEPS
        rewards[condition] = per_step
        sums = per_step.sum(axis=1)
        groups = {"cooperative": sums[:, 1:].mean(axis=1)}
        if condition != "no_adversary":
            groups["self_interested"] = sums[:, 0]
        for group, values in groups.items():
            row = {"condition": condition, "group": group, "mean": repr(float(values.mean())),
                   "std": repr(float(values.std())), "n_episodes": EPISODES}  # fmt: skip
            if certified is not None and group == "cooperative":
                row.update(certified_fraction=certified, mean_radius=certified)
            rows.append(row)
    np.savez_compressed(run / "attack_rewards.npz", **rewards)
    names = ["condition", "group", "mean", "std", "n_episodes"]
    if certified is not None:
        names += ["certified_fraction", "mean_radius"]
    with open(run / "attack.csv", "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=names, restval="")
        writer.writeheader()
        writer.writerows(rows)


def team(under: float, ignoring: np.ndarray | float, alone: float, noise: np.ndarray) -> dict[str, np.ndarray]:
    return {
        "adv_comms_on": under + noise,
        "adv_comms_off": np.full(EPISODES, alone),
        "comms_off": ignoring + 0 * noise,
        "no_adversary": np.full(EPISODES, alone),
    }


def test_the_goals_come_out_as_computed_by_hand(tmp_path: Path) -> None:
    noise = np.random.default_rng(0).normal(0.0, 1.0, EPISODES)
    pipeline = tmp_path / "logs" / "split_coverage-mini-seed0"
    attacks = pipeline / "beyond" / "attacks" / "k1"
    write_run(pipeline / "ppo_advcomm" / f"{ENV}_3", team(10.0, 9.0, 20.0, noise), attacker=5.0)  # undefended
    # the malicious agent against no defence: the team falls to 4 (keeps no), ignoring gives 9 (reversed)
    write_run(attacks / "none/malicious/ppo_advcomm" / f"{ENV}_1", team(4.0, 9.0, 20.0, noise), attacker=1.0)
    # the ablation: no-adversary 19.5 (costs 2.5% <= 5%), under its malicious attacker 17 (85%: keeps),
    # ignoring every message 9 (beats it, paired)
    write_run(attacks / "ablation/defended/ppo_advcomm" / f"{ENV}_1", team(18.0, 9.0, 19.5, noise), 3.0, 0.75)
    write_run(attacks / "ablation/malicious/ppo_advcomm" / f"{ENV}_1", team(17.0, 9.0, 19.5, noise), 2.0, 0.5)
    # dropout: without an adversary 18.0 (costs 10%: no), under attack 16.0 (keeps: 16 >= 14.4), and
    # ignoring every message is as good, episode by episode up to noise (within noise)
    write_run(attacks / "dropout/malicious/ppo_advcomm" / f"{ENV}_1", team(16.0, 16.0 + noise, 18.0, noise), 2.0)
    out = tmp_path / "out"
    done = subprocess.run(
        [sys.executable, "scripts/collect_attacks.py", "--logs", str(tmp_path / "logs"), "--out", str(out)],
        cwd=REPO, capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    with open(out / "summary.csv", newline="") as handle:
        rows = {(row["defence"], row["run"]): row for row in csv.DictReader(handle)}
    assert list(rows) == [("none", "defended"), ("none", "malicious"), ("dropout", "malicious"),
                          ("ablation", "defended"), ("ablation", "malicious")]  # fmt: skip
    judged = {key: (row["keeps"], row["costs"], row["beats_ignoring"]) for key, row in rows.items()}
    assert judged[("none", "malicious")] == ("False", "True", "reversed")
    assert judged[("ablation", "malicious")] == ("True", "True", "holds")
    assert judged[("dropout", "malicious")] == ("True", "False", "within noise")
    assert float(rows[("ablation", "malicious")]["certified_fraction"]) == 0.5
    assert rows[("none", "malicious")]["certified_fraction"] == ""
    assert float(rows[("ablation", "malicious")]["attacker"]) == 2.0
    gap = float(rows[("ablation", "malicious")]["beats_ignoring_gap"])
    assert np.isclose(gap, 8.0 + noise.mean())
    two_se = float(rows[("ablation", "malicious")]["beats_ignoring_2se"])
    assert np.isclose(two_se, 2 * noise.std(ddof=1) / EPISODES**0.5)
    copied = out / "split_coverage" / "seed0" / "k1" / "ablation" / "malicious"
    assert (copied / "attack.csv").is_file() and (copied / "attack_rewards.npz").is_file()
    text = (out / "summary.md").read_text()
    assert f"| 0 | 1 | ablation | malicious, trained against it | {17 + noise.mean():.1f} +- " in text


def test_nothing_to_collect_is_an_error(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "scripts/collect_attacks.py", "--logs", str(tmp_path), "--out", str(tmp_path / "out")],
        cwd=REPO, capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert done.returncode != 0 and "no <task>-<scale>-seed<S>/beyond/attacks" in done.stderr
