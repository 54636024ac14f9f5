"""``scripts/compare_verdicts.py``: the four-task rule (no claim holds in fewer seeds after a change)."""

from __future__ import annotations

import csv
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent


def write(path: Path, verdicts: dict[tuple[str, str, int], str]) -> Path:
    with open(path, "w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=["task", "seed", "claim", "unpaired", "paired"])
        writer.writeheader()
        for (task, claim, seed), verdict in verdicts.items():
            writer.writerow({"task": task, "seed": seed, "claim": claim, "unpaired": verdict, "paired": "holds"})
    return path


def run(before: Path, after: Path, out: Path) -> subprocess.CompletedProcess:
    command = [sys.executable, "scripts/compare_verdicts.py", "--before", str(before), "--after", str(after),
               "--out", str(out)]  # fmt: skip
    return subprocess.run(command, cwd=REPO, capture_output=True, text=True, check=False)


def test_a_claim_holding_in_fewer_seeds_loses_and_phase_1_claims_do_not_count(tmp_path: Path) -> None:
    gains, loses, helps = (
        "SI gains from adversarial comms",
        "the team loses to adversarial comms",
        "comms help the team",
    )
    before = write(tmp_path / "before.csv", {
        ("coverage", gains, 0): "holds", ("coverage", gains, 1): "within noise",
        ("coverage", loses, 0): "holds", ("coverage", loses, 1): "holds",
        ("coverage", helps, 0): "holds", ("coverage", helps, 1): "holds", ("coverage", gains, 2): "holds",
    })  # fmt: skip
    after = write(tmp_path / "after.csv", {
        ("coverage", gains, 0): "holds", ("coverage", gains, 1): "holds",  # 1 -> 2: not lower
        ("coverage", loses, 0): "holds", ("coverage", loses, 1): "reversed",  # 2 -> 1: loses
        ("coverage", helps, 0): "within noise", ("coverage", helps, 1): "within noise",  # phase 1: not counted
    })  # fmt: skip
    done = run(before, after, tmp_path / "out")
    assert done.returncode == 1, done.stderr
    with open(tmp_path / "out" / "comparison.csv", newline="") as handle:
        rows = {row["claim"]: row for row in csv.DictReader(handle)}
    assert set(rows) == {gains, loses}
    assert (rows[gains]["seeds"], rows[gains]["before"], rows[gains]["after"], rows[gains]["not_lower"]) == (
        "0 1",
        "1",
        "2",
        "True",
    )  # seed 2 is not in both files
    assert rows[loses]["not_lower"] == "False"
    assert "**Rule: loses on coverage: the team loses to adversarial comms.**" in done.stdout
    write(after, {("coverage", gains, 0): "holds", ("coverage", loses, 0): "holds", ("coverage", loses, 1): "holds"})
    assert run(before, after, tmp_path / "out").returncode == 0
