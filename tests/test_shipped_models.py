"""The trained models shipped beside the records re-evaluate to the committed numbers, to the last digit.

``docs/results/<task>/seed<S>/models/`` holds each phase's final model in rl_zoo3's layout
(``scripts/collect_results.py --models``, ``zoo.runs.ship_run``). Re-evaluating one with
``zoo.evaluate`` (the protocol's 100 seeded episodes) must give the committed
``evaluation_<phase>.csv`` byte for byte: the guard that tells every later change to the envs, the
policy or the protocol whether it moved a published number. The default suite checks coverage seed
0's self-interested run (the paper's headline cells) and plays a shipped model with ``zoo.enjoy``;
the slow suite checks every shipped phase of every seed and, of the shipped attack runs, the
malicious attacker of each defence (``--all-shipped``, ``make test-shipped``: every one).
"""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest
import torch as th

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "docs" / "results"
PHASES = ("cooperative", "self_interested", "re_adapt")


def shipped(root: Path = RESULTS) -> list[tuple[str, int, str, int]]:
    """(task, seed, env id, exp id) of every model shipped under ``root/<task>/seed<S>/models/``."""
    found = []
    for models in sorted(root.glob("*/seed*/models/ppo_advcomm")):
        seed_folder = models.parent.parent
        for run in sorted(models.iterdir()):
            stem, exp_id = run.name.rsplit("_", 1)
            env_id = stem.replace("-", "/", 1)
            found.append((seed_folder.parent.name, int(seed_folder.name.removeprefix("seed")), env_id, int(exp_id)))
    return found


def run_folder(models: Path, env_id: str, exp_id: int) -> Path:
    """Run ``exp_id`` of ``env_id`` in a ``models/`` folder (rl_zoo3's ``ppo_advcomm/<env>_<k>``)."""
    return models / "ppo_advcomm" / f"{env_id.replace('/', '-')}_{exp_id}"


def evaluate_copy(shipped: Path, env_id: str, exp_id: int, tmp_path: Path, *more: str) -> subprocess.CompletedProcess:
    """The protocol's ``zoo.evaluate`` (plus ``more``) on a copy of the ``models/`` folder ``shipped``
    in ``tmp_path/models``."""
    models = tmp_path / "models"
    shutil.copytree(shipped, models)
    command = [sys.executable, "-m", "zoo.evaluate", "--env", env_id, "-f", str(models), "--exp-id", str(exp_id)]
    command += ["--n-episodes", "100", "--seed", "0", "--no-progress", *more]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    return subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=900, env=env)


def check_reproduces(task: str, seed: int, env_id: str, exp_id: int, tmp_path: Path, root: Path = RESULTS) -> str:
    """Re-evaluate ``root/<task>/seed<S>``'s shipped run; it must give that folder's CSV, returned."""
    folder = root / task / f"seed{seed}"
    result = evaluate_copy(folder / "models", env_id, exp_id, tmp_path)
    assert result.returncode == 0, result.stdout + result.stderr
    csv = (run_folder(tmp_path / "models", env_id, exp_id) / "evaluation.csv").read_text()
    committed = folder / f"evaluation_{PHASES[exp_id - 1]}.csv"
    assert csv == committed.read_text(), f"{task} seed {seed} run {exp_id} moved"
    return csv


def test_the_shipped_models_are_those_of_every_headline_record() -> None:
    """Each shipped seed has its three phases, each small: SB3's zip members, LZMA-compressed; the
    headline's self-interested runs carry sender maps (the default since issue 29), the archived
    previous default's none."""
    runs = shipped()
    assert ("coverage", 0, "AdvComm/CoverageMedium-v0", 2) in runs
    assert len(runs) == len(shipped(PREVIOUS_DEFAULT)) == 33
    for task, seed, env_id, exp_id in runs:
        run = run_folder(RESULTS / task / f"seed{seed}" / "models", env_id, exp_id)
        names = {path.name for path in run.iterdir()}
        assert names - {"evaluations.npz"} == {f"{env_id.replace('/', '-')}.zip", env_id.replace("/", "-")}
        with zipfile.ZipFile(run / f"{env_id.replace('/', '-')}.zip") as archive:
            assert {"data", "policy.pth", "policy.optimizer.pth"} <= set(archive.namelist())
            assert all(info.compress_type == zipfile.ZIP_LZMA for info in archive.infolist())
        assert (RESULTS / task / f"seed{seed}" / f"evaluation_{PHASES[exp_id - 1]}.csv").is_file()
    for task, seed in {(task, seed) for task, seed, *_ in runs}:
        assert sorted(exp for t, s, _, exp in runs if (t, s) == (task, seed)) == [1, 2, 3], (task, seed)
    for root, maps in ((RESULTS, True), (PREVIOUS_DEFAULT, False)):
        for task, seed, env_id, exp_id in shipped(root):
            run = run_folder(root / task / f"seed{seed}" / "models", env_id, exp_id)
            with zipfile.ZipFile(run / f"{env_id.replace('/', '-')}.zip") as archive:
                kwargs = json.loads(archive.read("data"))["policy_kwargs"]
            assert kwargs.get("self_interested_sender_map", False) is maps, (root, task, seed, exp_id)


def test_a_shipped_self_interested_run_reevaluates_to_its_committed_csv(tmp_path: Path) -> None:
    check_reproduces("coverage", 0, "AdvComm/CoverageMedium-v0", 2, tmp_path)


def test_a_shipped_model_plays_with_enjoy_and_records_a_video_from_the_repository(tmp_path: Path) -> None:
    models = tmp_path / "models"
    shutil.copytree(RESULTS / "coverage" / "seed0" / "models", models)
    command = [sys.executable, "-m", "zoo.enjoy", "--env", "AdvComm/CoverageMedium-v0", "-f", str(models)]
    command += ["--exp-id", "3", "-n", "60", "--no-render"]
    result = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "Per-role return (mean per agent): cooperative=" in result.stdout
    videos = tmp_path / "videos"
    command = [sys.executable, "-m", "zoo.record_video", "--env", "AdvComm/CoverageMedium-v0", "-f", str(models)]
    command += ["--exp-id", "2", "-n", "20", "-o", str(videos)]
    result = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stdout + result.stderr
    mp4s = list(videos.glob("*.mp4"))
    assert len(mp4s) == 1 and mp4s[0].stat().st_size > 0


@pytest.mark.slow
@pytest.mark.parametrize(("task", "seed", "env_id", "exp_id"), shipped())
def test_every_shipped_run_reevaluates_to_its_committed_csv(task, seed, env_id, exp_id, tmp_path: Path) -> None:
    check_reproduces(task, seed, env_id, exp_id, tmp_path)


ATTACKS = RESULTS / "beyond" / "attacks"


def shipped_attacks(every: bool = True) -> list[tuple[str, str]]:
    """(record folder, env id) of the shipped attack trainings with an ``attack.csv``
    (``<task>/seed<S>/k<k>/<defence>/<run>/``: ``scripts/collect_attacks.py --models``).

    Every one, or (``every=False``) only the malicious attacker of each (task, seed, adversary count,
    defence): its model holds the defended team it was trained against, frozen, so each defended
    team's weights are still re-evaluated, at under half the cost (``--all-shipped`` for the rest).
    A defended team whose malicious attacker is not shipped yet is taken itself.
    """
    found = []
    for record in sorted(path.parent for path in ATTACKS.glob("*/seed*/k*/*/*/attack.csv")):
        carried = (record.parent / "malicious" / "attack.csv").exists()
        sampled = record.name == "malicious" or (record.name == "defended" and not carried)
        if not (every or sampled):
            continue
        for run in sorted((record / "models" / "ppo_advcomm").glob("*_1")):
            found.append((str(record.relative_to(ATTACKS)), run.name.rsplit("_", 1)[0].replace("-", "/", 1)))
    return found


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    """``shipped_attack``: the sample of ``shipped_attacks``, or every run with ``--all-shipped``."""
    if "shipped_attack" in metafunc.fixturenames:
        every = metafunc.config.getoption("--all-shipped")
        metafunc.parametrize("shipped_attack", shipped_attacks(every), ids=lambda case: case[0])


@pytest.mark.slow
def test_the_shipped_attack_runs_reevaluate_to_their_committed_attack_csv(shipped_attack, tmp_path: Path) -> None:
    """``zoo.evaluate --attack`` on a shipped defended team or attacker gives its committed
    ``attack.csv`` (the certified fraction of the ablation's vote included) to the last digit."""
    record, env_id = shipped_attack
    result = evaluate_copy(ATTACKS / record / "models", env_id, 1, tmp_path, "--attack")
    assert result.returncode == 0, result.stdout + result.stderr
    run = run_folder(tmp_path / "models", env_id, 1)
    assert (run / "attack.csv").read_text() == (ATTACKS / record / "attack.csv").read_text(), f"{record} moved"


def team_weights(record: Path) -> dict:
    """The team's (every non-self-interested) tensors of a shipped attack record's model."""
    (model,) = (record / "models" / "ppo_advcomm").glob("*_1/*.zip")
    with zipfile.ZipFile(model) as archive:
        state = th.load(io.BytesIO(archive.read("policy.pth")), map_location="cpu")
    return {name: tensor for name, tensor in state.items() if "self_interested" not in name.split(".")}


def test_each_shipped_malicious_attacker_carries_its_defended_team_bit_for_bit() -> None:
    """The slow suite's sample rests on this: an attacker's model holds the defended team it was
    trained against, every team tensor identical, so re-evaluating the attacker re-evaluates the team."""
    pairs = [path.parent for path in ATTACKS.glob("*/seed*/k*/*/malicious/models")]
    pairs = [folder for folder in pairs if (folder.parent / "defended" / "models").is_dir()]
    assert len(pairs) >= 40, len(pairs)
    for folder in pairs:
        team, attacker = team_weights(folder.parent / "defended"), team_weights(folder)
        assert team.keys() == attacker.keys() and team, folder
        for name, tensor in team.items():
            assert attacker[name].equal(tensor), f"{folder}: {name} differs from the defended team's"


PREVIOUS_DEFAULT = RESULTS / "archive" / "copy_default"


@pytest.mark.slow
@pytest.mark.parametrize(("task", "seed", "env_id", "exp_id"), shipped(PREVIOUS_DEFAULT))
def test_every_previous_default_run_reevaluates_to_its_committed_csv(task, seed, env_id, exp_id, tmp_path) -> None:
    """The previous default's models (phases 2-3 without sender maps; the issue-28 attack grids restore
    them, ``scripts/restore_runs.py --pipelines``) re-evaluate to the archive's CSVs; their phase 1
    also to the headline's, which is the same team with the maps added: the maps change nothing while
    the agent is inactive."""
    csv = check_reproduces(task, seed, env_id, exp_id, tmp_path, PREVIOUS_DEFAULT)
    if exp_id == 1:
        assert csv == (RESULTS / task / f"seed{seed}" / "evaluation_cooperative.csv").read_text()
