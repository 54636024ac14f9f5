"""Write a ``--conf-file`` in which one phase of one env id takes the settings of a tuning trial.

``python -m zoo.train -optimize`` stores each trial's sampled values in an Optuna study; rl_zoo3's
``--trial-id`` trains one phase with them, but a pipeline (``scripts/reproduce.sh --conf-file``) reads
every phase from a hyperparameter file. This script copies the base file line by line and, inside
``ENV``'s ``phases: {PHASE: ...}`` block, replaces the keys the trial sets (and adds the missing ones),
with a comment naming the study and the trial, so the copy differs from the base only there::

    python scripts/conf_from_trial.py --storage logs/study.log --study-name NAME --env ENV \\
        --phase self_interested [--trial-id K] --out FILE [--base hyperparams/ppo_advcomm.yml] [--table T.md]

Without ``--trial-id`` the study's best trial is taken. ``--table`` also writes every completed trial
(objective, the returns it recorded, seconds, settings), best first, as Markdown and CSV. The written
conf file is read back and checked: the phase resolves to the trial's settings and every other phase
and env id to the base's.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import optuna
import yaml

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from information_value import write_rows

from sb3_advcomm.roles import PHASES
from zoo.hyperparams import load_hyperparams_file, resolve_phase
from zoo.train import postgresql_url
from zoo.tuning import convert_ppo_advcomm_params, within_rollout

PHASE_INDENT = "    "
KEY_INDENT = "      "


def open_storage(path: str) -> optuna.storages.BaseStorage | str:
    """A journal file as Optuna's storage; a database URL as ``zoo.train`` passes it (psycopg2 named)."""
    if path.startswith(("postgresql://", "postgres://")):
        return postgresql_url(path)
    if "://" in path:
        return path
    if not Path(path).is_file():
        raise SystemExit(f"error: --storage {path} does not exist (a journal file or a database URL)")
    return optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(path))


def load_trials(storage: str, study_name: str) -> tuple[optuna.Study, list[optuna.trial.FrozenTrial]]:
    """The study and its completed trials (at least one)."""
    try:
        study = optuna.load_study(study_name=study_name, storage=open_storage(storage))
    except KeyError as error:
        raise SystemExit(f"error: --study-name {study_name!r} is not in {storage}") from error
    complete = [t for t in study.get_trials(deepcopy=False) if t.state == optuna.trial.TrialState.COMPLETE]
    if not complete:
        raise SystemExit(f"error: study {study_name!r} has no completed trial")
    return study, complete


def settings_of(trial: optuna.trial.FrozenTrial, n_envs: int) -> dict[str, Any]:
    """The trial's settings as MultiAgentPPO keywords, as it trained them with ``n_envs`` envs (a
    minibatch at most the rollout)."""
    settings = within_rollout(convert_ppo_advcomm_params(trial.params), n_envs)
    if "policy_kwargs" in settings:
        raise SystemExit("error: the trial tunes the architecture (gnn_features, gnn_taps); a phase cannot take it")
    return settings


def pick(
    study: optuna.Study, complete: list[optuna.trial.FrozenTrial], trial_id: int | None
) -> optuna.trial.FrozenTrial:
    """The completed trial ``trial_id``, or the study's best one."""
    if trial_id is None:
        return study.best_trial
    numbers = [t.number for t in complete]
    if trial_id not in numbers:
        raise SystemExit(f"error: --trial-id must be a completed trial of {study.study_name!r}: one of {numbers}")
    return next(t for t in complete if t.number == trial_id)


def trial_rows(complete: list[optuna.trial.FrozenTrial], n_envs: int) -> list[dict[str, Any]]:
    """One row per completed trial, best first: objective, the returns it recorded, seconds, settings."""
    rows = []
    for trial in sorted(complete, key=lambda t: -float(t.value)):
        row: dict[str, Any] = {"trial": trial.number, "objective": float(trial.value)}
        for name in ("adv_comms_returns", "comms_returns"):  # keyed by the protocol's conditions
            row.update({key: float(value) for key, value in (trial.user_attrs.get(name) or {}).items()})
        for role, value in (trial.user_attrs.get("role_returns") or {}).items():  # the trial's last evaluation
            row[f"last eval {role}"] = float(value)
        row["seconds"] = round((trial.datetime_complete - trial.datetime_start).total_seconds())
        row.update(settings_of(trial, n_envs))
        rows.append(row)
    return rows


def markdown(rows: list[dict[str, Any]], columns: tuple[str, ...], title: str) -> str:
    """``rows`` as a Markdown table of ``columns`` with ``title`` above (floats to 4 significant digits)."""

    def cell(value: Any) -> str:
        return "-" if value is None else f"{value:.4g}" if isinstance(value, float) else str(value)

    lines = [title, "", "| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(cell(row.get(key)) for key in columns) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def yaml_value(value: Any) -> str:
    """``value`` as one line of YAML (floats in full precision)."""
    return yaml.safe_dump(value, default_flow_style=True, width=10_000).strip().removesuffix("...").strip()


def rewrite(lines: list[str], env: str, phase: str, settings: dict[str, Any], comment: str) -> list[str]:
    """``lines`` of the base file with ``settings`` set in ``env``'s ``phases: {phase: ...}`` block."""
    try:
        start = lines.index(f"{env}:\n")
    except ValueError:
        raise SystemExit(f"error: --env {env} has no top-level entry in the base file") from None
    end = next((i for i in range(start + 1, len(lines)) if lines[i][:1] not in ("", " ", "\n", "#")), len(lines))
    try:
        phases = next(i for i in range(start, end) if lines[i] == "  phases:\n")
        head = next(i for i in range(phases, end) if lines[i] == f"{PHASE_INDENT}{phase}:\n")
    except StopIteration:
        raise SystemExit(f"error: the entry {env} has no 'phases: {{{phase}: ...}}' block in the base file") from None
    stop = next((i for i in range(head + 1, end) if not lines[i].startswith(KEY_INDENT)), end)
    kept = [line for line in lines[head + 1 : stop] if line.strip().split(":")[0] not in settings]
    added = [f"{KEY_INDENT}# {comment}\n"]
    added += [f"{KEY_INDENT}{key}: {yaml_value(settings[key])}\n" for key in sorted(settings)]
    return lines[: head + 1] + kept + added + lines[stop:]


def check(old: dict[str, Any], out: str, env: str, phase: str, settings: dict[str, Any]) -> None:
    """The copy ``out`` resolves to the trial's settings in ``phase`` and to the base table ``old``
    everywhere else."""
    new = load_hyperparams_file(out)
    if set(old) != set(new):
        raise SystemExit(f"error: {out} lost or gained env ids")
    for env_id in old:
        for other in PHASES:
            expected = resolve_phase(old[env_id], other)
            if env_id == env and other == phase:
                expected = {**expected, **settings}
            if resolve_phase(new[env_id], other) != expected:
                raise SystemExit(f"error: {out} resolves {env_id} phase {other} differently than intended")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--storage", required=True, help="the study's journal file or database URL")
    parser.add_argument("--study-name", required=True)
    parser.add_argument("--trial-id", type=int, default=None, help="a completed trial (default: the best)")
    parser.add_argument("--env", required=True, help="the env id whose phase takes the settings")
    parser.add_argument("--phase", required=True, choices=PHASES)
    parser.add_argument("--base", default="hyperparams/ppo_advcomm.yml", help="the file copied")
    parser.add_argument("--out", required=True, help="the conf file written")
    parser.add_argument("--table", default=None, help="also write every completed trial's settings here (.md, .csv)")
    args = parser.parse_args(argv)
    if args.table is not None and not args.table.endswith(".md"):
        parser.error(f"--table must name a .md file (the .csv is written beside it); got {args.table}")
    if not Path(args.base).is_file():
        parser.error(f"--base {args.base} does not exist")
    base = load_hyperparams_file(args.base)
    if args.env not in base:
        parser.error(f"--env {args.env} is not in {args.base}")
    n_envs = int(resolve_phase(base[args.env], args.phase).get("n_envs", 1))
    study, complete = load_trials(args.storage, args.study_name)
    trial = pick(study, complete, args.trial_id)
    settings = settings_of(trial, n_envs)
    comment = f"study {args.study_name}, trial {trial.number} (objective {trial.value:.4g})"
    lines = Path(args.base).read_text().splitlines(keepends=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text("".join(rewrite(lines, args.env, args.phase, settings, comment)))
    check(base, args.out, args.env, args.phase, settings)
    print(f"{args.out}: {args.env} phase {args.phase} takes {comment}: {settings}")
    if args.table is not None:
        title = (
            f"Study {args.study_name}: every completed trial, best first, with the settings it trained "
            f"{args.env}'s {args.phase} phase with ({n_envs} envs)."
        )
        rows = trial_rows(complete, n_envs)
        table = Path(args.table)
        columns = tuple(dict.fromkeys(key for row in rows for key in row))
        write_rows(table.parent, table.stem, columns, rows, markdown(rows, columns, title))
        print(f"{args.table} and its .csv: the study's completed trials")
    return 0


if __name__ == "__main__":
    sys.exit(main())
