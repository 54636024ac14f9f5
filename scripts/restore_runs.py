"""Put the committed runs back into a grid's log folder, so that ``zoo.grid`` goes on from them.

    python scripts/restore_runs.py [--results docs/results] [--pipelines DIR] [--logs logs/grid]
                                   [--tasks split_coverage,coverage] [--seeds 0,1] [--no-attacks]

A grid skips a training step whose run folder holds its final model (``zoo/grid.py``, ``step_done``),
so a machine that starts without ``logs/`` needs only the models that were committed:

- each pipeline's three phases, shipped by ``collect_results.py --models`` in
  ``<pipelines>/<task>/seed<S>/models/ppo_advcomm/<env>_<k>/`` (``--pipelines``, default
  ``<results>``; ``docs/results/archive/copy_default`` holds the previous default's, without sender
  maps, on which the issue-28 attack grids were started), go to
  ``<logs>/<task>-<scale>-seed<S>/ppo_advcomm/<env>_<k>/`` (the scale read off the env id);
- the attacks' runs, shipped by ``collect_attacks.py --models`` in
  ``<results>/beyond/attacks/<task>/seed<S>/<path>/models/ppo_advcomm/<env>_<k>/``, go to
  ``<pipeline>/beyond/attacks/<path>/ppo_advcomm/<env>_<k>/``.

Only models and their ``args.yml`` / ``config.yml`` come back: the grid runs the evaluations again
(they are deterministic, so they also check the restored runs). A run folder that exists already is
left as it is.
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from zoo.grid import ALGO, DEFAULT_RECIPE, GRID_TASKS, env_id_of, parse_list, parse_seeds, pipeline_folder
from zoo.runs import final_model

#: The grid scales whose env ids the shipped runs can carry (``smoke`` trains on the Mini ids too).
SCALES = ("mini", "medium", "paper")


def scale_of(task: str, run: Path) -> str:
    """The grid scale whose env id names run folder ``run`` (``<env>_<k>``)."""
    stem = run.name.rsplit("_", 1)[0]
    for scale in SCALES:
        if env_id_of(task, scale).replace("/", "-") == stem:
            return scale
    raise SystemExit(f"error: {run} is not a run of task {task!r} at any of the scales {SCALES}")


def shipped_runs(models: Path) -> list[Path]:
    """The run folders under one ``models/`` folder (``models/ppo_advcomm/<env>_<k>``), sorted."""
    return sorted(run for run in (models / ALGO).glob("*_*") if run.is_dir())


def restore_run(run: Path, target: Path) -> bool:
    """Copy shipped run ``run`` to ``target`` unless it exists; True when copied."""
    if not final_model(run).is_file():
        raise SystemExit(f"error: {run} has no model {final_model(run).name}")
    if target.exists():
        return False
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(run, target)
    return True


def restore(
    results: Path, logs: Path, task: str, seed: int, attacks: bool = True, pipelines: Path | None = None
) -> list[Path]:
    """Restore one task and seed's shipped runs under ``logs``: the pipeline's phases from
    ``pipelines`` (default ``results``), the attacks' from ``results/beyond/attacks``; returns the run
    folders copied."""
    source = (results if pipelines is None else pipelines) / task / f"seed{seed}" / "models"
    runs = shipped_runs(source)
    if not runs:
        raise SystemExit(f"error: {source} holds no shipped runs ({ALGO}/<env>_<k>/)")
    scales = {scale_of(task, run) for run in runs}
    if len(scales) != 1:
        raise SystemExit(f"error: {source} mixes scales {sorted(scales)}")
    pipeline = pipeline_folder(logs, task, scales.pop(), seed, DEFAULT_RECIPE)
    copied = [pipeline / ALGO / run.name for run in runs if restore_run(run, pipeline / ALGO / run.name)]
    shipped_attacks = results / "beyond" / "attacks" / task / f"seed{seed}"
    if attacks and shipped_attacks.is_dir():
        for models in sorted(shipped_attacks.rglob("models")):
            path = models.parent.relative_to(shipped_attacks)
            for run in shipped_runs(models):
                target = pipeline / "beyond" / "attacks" / path / ALGO / run.name
                if restore_run(run, target):
                    copied.append(target)
    return copied


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", type=Path, default=Path("docs/results"), help="the committed records")
    parser.add_argument(
        "--pipelines", type=Path, default=None, help="where the pipelines' phases are shipped (default: --results)"
    )
    parser.add_argument("--logs", type=Path, default=Path("logs/grid"), help="the grid's log folder (-f)")
    parser.add_argument("--tasks", default="split_coverage,coverage", help="comma-separated grid tasks")
    parser.add_argument("--seeds", default="0,1", help="comma-separated seeds (or ranges 0-2)")
    parser.add_argument("--no-attacks", action="store_true", help="the pipelines' phases only")
    args = parser.parse_args(argv)
    tasks = parse_list(args.tasks, "--tasks", tuple(GRID_TASKS))
    total = 0
    for task in tasks:
        for seed in parse_seeds(args.seeds):
            copied = restore(args.results, args.logs, task, seed, not args.no_attacks, args.pipelines)
            total += len(copied)
            print(f"{task} seed {seed}: restored {len(copied)} run(s)")
    print(f"restored {total} run(s) under {args.logs}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
