"""Adopt a cooperative run trained elsewhere (a search attempt) as phase 1 of a pipeline.

``scripts/reproduce.sh TASK --cooperative-from DIR`` calls this instead of training phase 1 again.
The runs are deterministic for a given command, so a search attempt (``scripts/search_setting.sh``)
trained with the pipeline's env id, seed, training-time evaluation and hyperparameters IS the run the
pipeline would train; this script checks that it is (refusing with the first difference) and copies
it to ``DEST``::

    python scripts/adopt_cooperative.py SOURCE_RUN DEST --env ENV --seed S --conf-file FILE
"""

from __future__ import annotations

import argparse
import shutil
import sys
from pathlib import Path
from typing import Any

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from zoo.hyperparams import load_hyperparams_file, resolve_phase

#: The training-time settings of the pipeline's phase-1 command (scripts/reproduce.sh COMMON) that a
#: run must share to be the same run; the env id and the seed are checked separately.
PIPELINE_ARGS = {"eval_episodes": 16, "num_threads": 1, "phase": "cooperative", "trained_agent": ""}
#: Keys zoo.train adds to config.yml beyond the resolved hyperparameters.
DERIVED_KEYS = ("eval_env_kwargs", "defences")


def read_yml(path: Path) -> dict[str, Any]:
    """A yml file zoo.train wrote (args.yml, config.yml: OrderedDicts) as a plain dict."""
    if not path.is_file():
        raise SystemExit(f"error: {path} does not exist; SOURCE_RUN must be a zoo.train run folder")
    with open(path) as file:
        return dict(yaml.load(file, Loader=yaml.UnsafeLoader))


def differences(run: Path, env_id: str, seed: int, conf_file: str, eval_freq: int) -> list[str]:
    """What differs between ``run`` and the pipeline's phase 1 (empty: the same run)."""
    stem = env_id.replace("/", "-")
    args = read_yml(run / stem / "args.yml")
    config = read_yml(run / stem / "config.yml")
    found = []
    expected_args = {**PIPELINE_ARGS, "env": env_id, "seed": seed, "eval_freq": eval_freq, "hyperparams": None}
    for key, value in expected_args.items():
        if args.get(key) != value:
            found.append(f"args.yml {key}: {args.get(key)!r}, the pipeline uses {value!r}")
    table = load_hyperparams_file(conf_file)
    if env_id not in table:
        return [*found, f"--conf-file {conf_file} has no entry for {env_id}"]
    resolved = resolve_phase(table[env_id], "cooperative")
    for key in sorted(set(resolved) | set(config) - set(DERIVED_KEYS)):
        if config.get(key) != resolved.get(key):
            found.append(f"config.yml {key}: {config.get(key)!r}, {conf_file} gives {resolved.get(key)!r}")
    if not (run / f"{stem}.zip").is_file():
        found.append(f"{run / (stem + '.zip')} is missing (the run did not finish)")
    return found


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("source", type=Path, help="the run folder of the attempt (.../ppo_advcomm/<env>_1)")
    parser.add_argument("dest", type=Path, help="the pipeline's phase-1 run folder (must not exist)")
    parser.add_argument("--env", required=True, help="the pipeline's env id")
    parser.add_argument("--seed", type=int, required=True, help="the pipeline's seed")
    parser.add_argument("--conf-file", required=True, help="the pipeline's hyperparameter file")
    parser.add_argument("--eval-freq", type=int, required=True, help="the pipeline's training-time evaluation period")
    args = parser.parse_args(argv)
    if args.dest.exists():
        raise SystemExit(f"error: {args.dest} exists already")
    found = differences(args.source, args.env, args.seed, args.conf_file, args.eval_freq)
    if found:
        print(f"error: {args.source} is not the pipeline's phase 1:", *found, sep="\n  ", file=sys.stderr)
        return 2
    args.dest.parent.mkdir(parents=True, exist_ok=True)
    shutil.copytree(args.source, args.dest)
    print(f"adopted {args.source} as {args.dest}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
