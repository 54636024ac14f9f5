"""Reading rl_zoo3 run folders: ``<log>/ppo_advcomm/<env>_<id>/`` with ``<env>/args.yml``.

Also what ``python -m zoo.evaluate`` writes into one (``evaluation.csv``), which the tables read, and
:func:`ship_run`: the part of a run that ``zoo.evaluate`` / ``zoo.enjoy`` need, kept small, for
shipping trained models beside their records.
"""

from __future__ import annotations

import csv
import shutil
import zipfile
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import yaml

from zoo.errors import ZooError
from zoo.registration import ALGO

if TYPE_CHECKING:
    from sb3_advcomm.ppo import MultiAgentPPO


def dashed(env_id: str) -> str:
    """rl_zoo3 writes ``AdvComm/Coverage-v0`` as ``AdvComm-Coverage-v0`` in folder names."""
    return env_id.replace("/", "-")


def run_folder(log_folder: str | Path, env_id: str, exp_id: int) -> Path:
    """The folder of run ``exp_id`` of ``env_id`` (``exp_id`` 0: the latest); a missing one is a
    :class:`ZooError` that says which runs the log folder does hold."""
    if Path(log_folder).exists() and not Path(log_folder).is_dir():
        raise ZooError(f"-f {log_folder} is a file, not a log folder")
    if exp_id < 0:
        raise ZooError(f"--exp-id must be >= 0 (0: the latest run), got {exp_id}")
    base = Path(log_folder) / ALGO
    ids = run_ids(base, env_id)
    if not ids:
        raise ZooError(f"no {ALGO} run of {env_id} in {base} ({held_runs(base)}; train one with python -m zoo.train)")
    exp_id = exp_id or max(ids)
    if exp_id not in ids:
        raise ZooError(f"--exp-id {exp_id}: {base} has no run {exp_id} of {env_id}; its runs are {ids}")
    return base / f"{dashed(env_id)}_{exp_id}"


def run_ids(base: Path, env_id: str) -> list[int]:
    """The ids of ``env_id``'s run folders in ``base`` (``<log>/ppo_advcomm``), sorted."""
    names = (p.name.rsplit("_", 1) for p in base.glob(f"{dashed(env_id)}_*") if p.is_dir())
    return sorted(int(parts[1]) for parts in names if parts[0] == dashed(env_id) and parts[1].isdigit())


def held_runs(base: Path) -> str:
    """What ``base`` holds, for an error message: ``"it holds runs of A (ids [1, 2]), B (ids [1])"``."""
    held: dict[str, list[int]] = {}
    for path in sorted(base.glob("*_*")) if base.is_dir() else ():
        name, _, number = path.name.rpartition("_")
        if path.is_dir() and number.isdigit():
            held.setdefault(name, []).append(int(number))
    if not held:
        return "it holds no runs" if base.is_dir() else "it does not exist"
    return "it holds runs of " + ", ".join(f"{name} (ids {sorted(ids)})" for name, ids in held.items())


def read_args(run: str | Path) -> dict[str, Any]:
    """The run's ``args.yml`` (the command line it was trained with, phase included)."""
    files = sorted(Path(run).glob("*/args.yml"))
    if not files:
        raise ZooError(f"{run} has no <env>/args.yml: is it an rl_zoo3 run folder?")
    with open(files[0]) as file:
        args = yaml.load(file, Loader=yaml.UnsafeLoader)
    if not isinstance(args, dict) or "env" not in args:
        raise ZooError(f"{files[0]} is not an rl_zoo3 args.yml")
    return dict(args)


def read_evaluation(run: str | Path) -> dict[tuple[str, str], tuple[float, float, int]]:
    """The run's ``evaluation.csv``: ``(condition, group) -> (mean, std, n_episodes)``."""
    path = Path(run) / "evaluation.csv"
    if not path.is_file():
        raise ZooError(f"{path} is missing: run python -m zoo.evaluate on {run} first")
    with path.open() as handle:
        return {
            (row["condition"], row["group"]): (float(row["mean"]), float(row["std"]), int(row["n_episodes"]))
            for row in csv.DictReader(handle)
        }


def model_file(run: str | Path, env_id: str, best: bool = False) -> Path:
    """The run's final model (``<env>.zip``) or its ``best_model.zip``."""
    path = Path(run) / ("best_model.zip" if best else f"{dashed(env_id)}.zip")
    if not path.is_file():
        raise ZooError(f"{path} does not exist (did the run finish?)")
    return path


class TrainedRun(NamedTuple):
    """A run folder, its ``args.yml``, the model file and the model loaded from it."""

    folder: Path
    args: dict[str, Any]
    path: Path
    model: MultiAgentPPO


def load_run(log_folder: str | Path, env_id: str, exp_id: int, best: bool = False) -> TrainedRun:
    """Find run ``exp_id`` of ``env_id``, check it was trained on ``env_id`` and load its model on the CPU."""
    folder = run_folder(log_folder, env_id, exp_id)
    return load_run_folder(folder, best, expected_env=env_id)


def load_run_folder(folder: str | Path, best: bool = False, expected_env: str | None = None) -> TrainedRun:
    """Load the run in ``folder`` (its env id from ``args.yml``; ``expected_env``: refuse another) on the CPU."""
    from sb3_advcomm.ppo import MultiAgentPPO

    folder = Path(folder)
    args = read_args(folder)
    env_id = args["env"]
    if expected_env is not None and env_id != expected_env:
        raise ZooError(f"{folder} was trained on {env_id}, not on --env {expected_env}")
    path = model_file(folder, env_id, best)
    try:
        model = MultiAgentPPO.load(path, device="cpu")
    except ValueError as error:  # the message names the file
        raise ZooError(str(error)) from error
    check_model_fits(model, path, env_id, dict(args.get("env_kwargs") or {}))
    return TrainedRun(folder, args, path, model)


def check_model_fits(model: MultiAgentPPO, path: Path, env_id: str, env_kwargs: dict[str, Any]) -> None:
    """The model must fit the env its run's ``args.yml`` makes (one world): same agent count and
    observations; else a :class:`ZooError` naming both (a model copied into another run, an edited yml)."""
    from sb3_advcomm.envs.vec_env import make_vec_env
    from sb3_advcomm.ppo import check_env_fits

    try:
        env = make_vec_env(env_id, 1, monitor=False, **env_kwargs)
    except ValueError as error:
        raise ZooError(f"the env_kwargs in {path.parent}'s args.yml do not make {env_id}: {error}") from error
    try:
        check_env_fits(model.observation_space, model.action_space, env)
    except ValueError as error:
        raise ZooError(f"{path} does not fit the env of its run's args.yml ({env_id}): {error}") from error
    finally:
        env.close()


#: What a shipped run keeps: the final model and the two files that say how it was trained.
SHIPPED_FILES = ("args.yml", "config.yml")


def final_model(run: str | Path) -> Path:
    """The final model a run folder ``<env>_<k>`` holds when its training finished: ``<env>.zip``."""
    run = Path(run)
    return run / f"{run.name.rsplit('_', 1)[0]}.zip"


def ship_run(run: str | Path, target: str | Path) -> Path:
    """Copy run folder ``run``'s final model, its ``<env>/args.yml`` and ``config.yml`` (and its
    training-time ``evaluations.npz``, where there is one) into
    ``target`` (a run folder of the same name in another log folder), for ``zoo.evaluate`` /
    ``zoo.enjoy`` / ``zoo.record_video``.

    The model is SB3's zip with the same members, recompressed with LZMA (about a third smaller than
    SB3's stored members; ``zipfile`` reads it back as SB3's ``load`` does), so it loads to the same
    parameters, optimizer state and counters. Returns the copied model's path.
    """
    run, target = Path(run), Path(target)
    args = read_args(run)
    env = dashed(str(args["env"]))
    model = run / f"{env}.zip"
    if not model.is_file():
        raise ZooError(f"{run} has no final model {model.name}: the run did not finish")
    (target / env).mkdir(parents=True, exist_ok=True)
    for name in SHIPPED_FILES:
        shutil.copy(run / env / name, target / env / name)
    if (run / "evaluations.npz").is_file():  # the training curve, for zoo.plot_training on a restored run
        shutil.copy(run / "evaluations.npz", target / "evaluations.npz")
    shipped = target / model.name
    temporary = shipped.with_name(shipped.name + ".tmp")
    with zipfile.ZipFile(model) as source, zipfile.ZipFile(temporary, "w", compression=zipfile.ZIP_LZMA) as copy:
        for info in source.infolist():
            copy.writestr(info, source.read(info.filename), compress_type=zipfile.ZIP_LZMA)
    temporary.replace(shipped)
    return shipped
