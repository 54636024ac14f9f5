"""benchmarks/train_throughput.py runs end to end and reports a sane efficiency per phase and recipe (tiny settings)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import torch as th

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "train_throughput.py"


def test_benchmark_reports_throughput_efficiency_and_memory(capsys) -> None:
    spec = importlib.util.spec_from_file_location("train_throughput", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    threads = th.get_num_threads()
    try:
        result = module.main(
            ["--n-envs", "2", "--n-steps", "8", "--batch-size", "8", "--n-epochs", "1", "--threads", "1", "--baseline"]
        )
    finally:
        th.set_num_threads(threads)
    assert result["batch"] == 16 and result["peak_rss_mb"] > 0
    rows = {(row["recipe"], row["phase"]): row for row in result["rows"]}
    assert set(rows) == {(r, p) for r in ("paper", "release") for p in ("cooperative", "self_interested", "re_adapt")}
    for row in rows.values():
        assert row["learn_steps_per_s"] > 0 and row["floor_steps_per_s"] > 0
        assert row["efficiency"] > 0 and row["efficiency_cpu_time"] > 0 and row["learn_every_critic_steps_per_s"] > 0
    # the floor skips the critics the loss does not use, as learn does
    assert rows["paper", "self_interested"]["critics"] == "self_interested"
    assert rows["paper", "cooperative"]["critics"] == rows["paper", "re_adapt"]["critics"] == "cooperative"
    assert rows["release", "self_interested"]["critics"] == "self_interested+cooperative"
    out = capsys.readouterr().out
    assert "| recipe | phase | critics evaluated |" in out and "efficiency (floor / learn time)" in out
