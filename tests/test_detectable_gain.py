"""scripts/detectable_gain.py: the smallest self-interested gain the protocol's rule can see."""

from __future__ import annotations

import csv
import math

import pytest


@pytest.fixture
def detectable_gain(monkeypatch):
    monkeypatch.syspath_prepend("scripts")
    import detectable_gain

    return detectable_gain


def write_evaluation(folder, on: tuple[float, float], off: tuple[float, float], n: int = 100) -> None:
    """An evaluation_self_interested.csv with the agent's (mean, std) with links and with them cut."""
    folder.mkdir(parents=True)
    rows = [
        ("adv_comms_on", "self_interested", *on),
        ("adv_comms_off", "self_interested", *off),
        ("adv_comms_on", "cooperative", 5.0, 1.0),
        ("adv_comms_off", "cooperative", 6.0, 1.0),
    ]
    with (folder / "evaluation_self_interested.csv").open("w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(["condition", "group", "mean", "std", "n_episodes"])
        writer.writerows([(*row, n) for row in rows])


def test_a_noisier_agent_needs_a_larger_gain_to_show(detectable_gain, tmp_path) -> None:
    write_evaluation(tmp_path / "calm", on=(12.0, 5.0), off=(10.0, 5.0))
    write_evaluation(tmp_path / "noisy", on=(12.0, 12.0), off=(10.0, 12.0))
    write_evaluation(tmp_path / "collapsed", on=(0.0, 0.0), off=(0.0, 0.0))
    out = tmp_path / "out"
    runs = [f"{name}={tmp_path / name}" for name in ("calm", "noisy", "collapsed")]
    detectable_gain.main([*runs, "--out", str(out)])
    with (out / "detectable_gain.csv").open() as handle:
        calm, noisy, collapsed = list(csv.DictReader(handle))
    assert float(calm["threshold"]) == pytest.approx(2 * math.hypot(0.5, 0.5))
    assert float(calm["episodes_sd"]) == pytest.approx(5.0)
    assert float(noisy["threshold"]) == pytest.approx(2 * math.hypot(1.2, 1.2))
    assert float(calm["gain_relative"]) == pytest.approx(0.2) == float(noisy["gain_relative"])
    assert (calm["verdict"], noisy["verdict"]) == ("holds", "within noise")  # the same +20%, seen once
    assert collapsed["threshold_relative"] == "" and collapsed["verdict"] == "within noise"
    text = (out / "detectable_gain.md").read_text()
    assert "| noisy | 12.0 | 10.0 | 3.39 (34%) | +2.00 (+20%) | within noise |" in text
    assert "baseline 0" in text


def test_bad_runs_are_refused_by_name(detectable_gain, tmp_path, capsys) -> None:
    for argv, message in (
        (["no-label"], "runs must be LABEL=SEED_FOLDER"),
        ([f"empty={tmp_path}"], "empty: no evaluation_self_interested.csv"),
    ):
        with pytest.raises(SystemExit):
            detectable_gain.main([*argv, "--out", str(tmp_path / "out")])
        assert message in capsys.readouterr().err
