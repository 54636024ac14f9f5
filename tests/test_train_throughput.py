"""benchmarks/train_throughput.py runs end to end and reports a sane efficiency (tiny settings)."""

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
            ["--n-envs", "2", "--n-steps", "8", "--batch-size", "8", "--n-epochs", "1", "--threads", "1"]
        )
    finally:
        th.set_num_threads(threads)
    assert result["batch"] == 16 and result["learn_steps_per_s"] > 0 and result["floor_steps_per_s"] > 0
    assert result["efficiency"] > 0 and result["efficiency_cpu_time"] > 0
    assert result["peak_rss_mb"] > 0
    assert "efficiency (floor / learn)" in capsys.readouterr().out
