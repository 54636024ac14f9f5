"""``scripts/restore_runs.py``: committed runs put back where ``zoo.grid`` looks for them.

The round trip a fresh machine makes: ``collect_attacks.py --models`` ships the finished trainings of
a grid's attacks, ``restore_runs.py`` puts them and the pipeline's shipped phases back, and the
grid's own ``step_done`` then finds every restored training finished (and nothing else).
"""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "scripts"))

from restore_runs import restore  # noqa: E402

from zoo.grid import Pipeline as GridPipeline  # noqa: E402
from zoo.grid import Settings, StepJob, pipeline_steps, step_done  # noqa: E402

ENV = "AdvComm-SplitCoverageMini-v0"


def fake_run(run: Path, payload: bytes = b"parameters") -> None:
    """A finished run folder: a final model zip and ``<env>/args.yml``, ``config.yml``."""
    (run / ENV).mkdir(parents=True)
    (run / ENV / "args.yml").write_text("env: AdvComm/SplitCoverageMini-v0\n")
    (run / ENV / "config.yml").write_text("policy: AdvCommPolicy\n")
    with zipfile.ZipFile(run / f"{ENV}.zip", "w") as model:
        model.writestr("data", payload)


def test_shipped_attack_runs_come_back_where_the_grid_finds_them_finished(tmp_path: Path) -> None:
    logs = tmp_path / "logs"
    pipeline = logs / "split_coverage-mini-seed0"
    attacks = pipeline / "beyond" / "attacks"
    finished = [attacks / "k1/ablation/defended", attacks / "k2/team", attacks / "k1/attention/malicious"]
    fake_run(finished[0] / "ppo_advcomm" / f"{ENV}_1", b"ablation")
    (finished[0] / "ppo_advcomm" / f"{ENV}_1" / "evaluations.npz").write_bytes(b"curve")  # zoo.plot_training's
    fake_run(finished[1] / "ppo_advcomm" / f"{ENV}_1", b"team 1")
    fake_run(finished[1] / "ppo_advcomm" / f"{ENV}_2", b"team 2")
    unfinished = attacks / "k1/attention/malicious/ppo_advcomm" / f"{ENV}_1"
    (unfinished / ENV).mkdir(parents=True)  # a training killed before its final model: not shipped
    results = tmp_path / "results"
    done = subprocess.run(
        [sys.executable, "scripts/collect_attacks.py", "--logs", str(logs), "--out", str(results / "beyond/attacks"),
         "--models"],
        cwd=REPO, capture_output=True, text=True, check=False,
    )  # fmt: skip
    # no attack.csv yet: nothing to judge, but the models are shipped all the same
    assert done.returncode != 0 and "no <task>-<scale>-seed<S>/beyond/attacks" in done.stderr
    shipped = sorted(p.relative_to(results) for p in results.rglob("*.zip"))
    assert [str(p) for p in shipped] == [
        f"beyond/attacks/split_coverage/seed0/k1/ablation/defended/models/ppo_advcomm/{ENV}_1/{ENV}.zip",
        f"beyond/attacks/split_coverage/seed0/k2/team/models/ppo_advcomm/{ENV}_1/{ENV}.zip",
        f"beyond/attacks/split_coverage/seed0/k2/team/models/ppo_advcomm/{ENV}_2/{ENV}.zip",
    ]
    curve = results / "beyond/attacks/split_coverage/seed0/k1/ablation/defended/models/ppo_advcomm" / f"{ENV}_1"
    assert (curve / "evaluations.npz").read_bytes() == b"curve"
    for phase in (1, 2, 3):  # the pipeline's phases, as collect_results.py --models ships them
        fake_run(results / "split_coverage/seed0/models/ppo_advcomm" / f"{ENV}_{phase}", f"phase {phase}".encode())

    fresh = tmp_path / "fresh"
    copied = restore(results, fresh, "split_coverage", 0)
    assert len(copied) == 6
    restored = fresh / "split_coverage-mini-seed0"
    with zipfile.ZipFile(restored / "beyond/attacks/k2/team/ppo_advcomm" / f"{ENV}_2" / f"{ENV}.zip") as model:
        assert model.read("data") == b"team 2"
    assert restore(results, fresh, "split_coverage", 0) == []  # what exists is left as it is

    settings = Settings(
        scale="mini", conf_file=Path("hyperparams/ppo_advcomm.yml"), episodes=100, interpret=False,
        n_timesteps=0, save_freq=None, gpus_per_phase=0.0, attacks=True, adversaries=(1, 2),
    )  # fmt: skip
    grid_pipeline = GridPipeline("split_coverage", "mini", 0, "default", restored)
    trainings = [step for step in pipeline_steps(grid_pipeline, settings) if step.kind == "train"]
    found = {
        step.name for step in trainings
        if step_done(StepJob("p", str(step.folder or restored), step, sys.executable, str(REPO)))
    }  # fmt: skip
    assert found == {
        "cooperative", "self_interested", "re_adapt", "attacks.k1.ablation.defended",
        "attacks.k2.cooperative", "attacks.k2.self_interested",
    }  # fmt: skip


def test_a_results_folder_without_shipped_runs_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="holds no shipped runs"):
        restore(tmp_path, tmp_path / "logs", "split_coverage", 0)


def test_a_run_of_another_task_is_refused(tmp_path: Path) -> None:
    fake_run(tmp_path / "coverage/seed0/models/ppo_advcomm" / f"{ENV}_1")
    with pytest.raises(SystemExit, match="is not a run of task 'coverage'"):
        restore(tmp_path, tmp_path / "logs", "coverage", 0)


def test_the_pipelines_phases_can_come_from_another_folder_than_the_attacks(tmp_path: Path) -> None:
    """``--pipelines``: the archived previous default's phases with the attacks of ``results``."""
    results, archive = tmp_path / "results", tmp_path / "archive"
    fake_run(results / "split_coverage/seed0/models/ppo_advcomm" / f"{ENV}_1", b"headline")
    fake_run(archive / "split_coverage/seed0/models/ppo_advcomm" / f"{ENV}_1", b"archived")
    fake_run(results / "beyond/attacks/split_coverage/seed0/k2/team/models/ppo_advcomm" / f"{ENV}_1", b"team")
    copied = restore(results, tmp_path / "logs", "split_coverage", 0, pipelines=archive)
    assert len(copied) == 2
    restored = tmp_path / "logs" / "split_coverage-mini-seed0"
    with zipfile.ZipFile(restored / "ppo_advcomm" / f"{ENV}_1" / f"{ENV}.zip") as model:
        assert model.read("data") == b"archived"
    assert (restored / "beyond/attacks/k2/team/ppo_advcomm" / f"{ENV}_1" / f"{ENV}.zip").is_file()
