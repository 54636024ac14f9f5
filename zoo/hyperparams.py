"""The hyperparameter file and its phases: reading a ``--conf-file``, resolving one phase, merging.

An entry of ``hyperparams/ppo_advcomm.yml`` holds the keys the three phases share and, under
``phases:``, what each phase changes (docs/zoo.md, "The hyperparameter file"). A phase, an Optuna
trial and ``-params`` all update an entry the same way (:func:`merge_hyperparams`): plain keys are
replaced, the dicts under :data:`MERGED_KEYS` are updated key by key. The evaluation env's settings
are derived from the training world here too (:func:`eval_env_kwargs_of`).
"""

from __future__ import annotations

import copy
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from sb3_advcomm.evaluation import EVALUATION_SETTINGS
from sb3_advcomm.roles import COOPERATIVE, PHASES
from zoo.errors import ZooError

#: Phases that continue a trained team and therefore need ``-i checkpoint.zip``.
PHASES_NEEDING_CHECKPOINT = tuple(phase for phase in PHASES if phase != COOPERATIVE)
#: Keys of a yml entry whose dict values a phase (or ``-params``) updates rather than replaces.
MERGED_KEYS = ("env_kwargs", "eval_env_kwargs", "policy_kwargs", "defences")


def as_dict(key: str, value: Any) -> dict[str, Any]:
    """The dict a yml value under ``key`` stands for (``None``: empty; a string: a Python expression)."""
    if value is None:
        return {}
    if isinstance(value, str):  # rl_zoo3 lets policy_kwargs be a Python expression (in its namespace)
        import rl_zoo3.exp_manager

        try:
            value = eval(value, vars(rl_zoo3.exp_manager).copy())
        except Exception as error:
            reason = " ".join(f"{type(error).__name__}: {error}".split())
            raise ZooError(f"{key} {value!r} is not a Python expression of a dict ({reason})") from None
    if not isinstance(value, Mapping):
        raise ZooError(f"{key} must be a mapping, got {value!r}")
    return dict(value)


def merge_hyperparams(base: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``overrides``; the dicts under :data:`MERGED_KEYS` are updated key by key."""
    merged = copy.deepcopy(dict(base))
    for key, value in overrides.items():
        if key in MERGED_KEYS:
            merged[key] = {**as_dict(key, merged.get(key)), **as_dict(key, value)}
        else:
            merged[key] = copy.deepcopy(value)
    return merged


def resolve_phase(entry: Mapping[str, Any], phase: str) -> dict[str, Any]:
    """The hyperparameters of one phase: the entry's shared keys updated by ``phases[phase]``.

    The result also holds ``phase`` (a MultiAgentPPO argument, so config.yml records it).
    """
    check_phase_name(phase)
    if not isinstance(entry, Mapping):
        raise ZooError(f"a hyperparameter entry must be a mapping, got {entry!r}")
    shared = {key: value for key, value in entry.items() if key != "phases"}
    phases = entry.get("phases") or {}
    unknown = sorted(set(phases) - set(PHASES))
    if unknown:
        raise ZooError(f"unknown phase(s) {unknown} under 'phases:' in the hyperparameter file; allowed: {PHASES}")
    hyperparams = merge_hyperparams(shared, phases.get(phase) or {})
    hyperparams["phase"] = phase
    return hyperparams


def check_phase_name(phase: str) -> str:
    if phase not in PHASES:
        raise ZooError(f"--phase must be one of {', '.join(PHASES)}; got {phase!r}")
    return phase


def load_hyperparams_file(path: str) -> dict[str, Any]:
    """The table of a ``--conf-file``: a yml file, a ``.py`` file or a module holding ``hyperparams``."""
    if path.endswith((".yml", ".yaml", ".py")) and not os.path.isfile(path):
        raise ZooError(f"--conf-file {path} does not exist")
    if path.endswith((".yml", ".yaml")):
        with open(path) as file:
            try:
                table = yaml.safe_load(file)
            except yaml.YAMLError as error:
                raise ZooError(f"--conf-file {path} is not valid YAML ({' '.join(str(error).split())})") from None
    elif path.endswith(".py"):
        namespace: dict[str, Any] = {}
        exec(Path(path).read_text(), namespace)
        if "hyperparams" not in namespace:
            raise ZooError(f"--conf-file {path} must define a dict named hyperparams")
        table = namespace["hyperparams"]
    else:
        import importlib

        try:
            table = importlib.import_module(path).hyperparams
        except ImportError as error:
            raise ZooError(f"--conf-file {path} is not a .yml/.py file nor a module that imports ({error})") from None
        except AttributeError:
            raise ZooError(f"--conf-file {path}: the module has no dict named hyperparams") from None
    if not isinstance(table, Mapping):
        raise ZooError(f"--conf-file {path} must map env ids to hyperparameters")
    return dict(table)


def entry_for(table: Mapping[str, Any], env_id: str, path: str) -> tuple[str, Any]:
    """The name and the entry of ``env_id`` in a conf file's ``table``: its own, else ``default``."""
    if env_id in table:
        return env_id, table[env_id]
    if "default" in table:
        return "default", table["default"]
    raise ZooError(f"no hyperparameters for {env_id} in {path}; it has {sorted(table)}")


def eval_env_kwargs_of(
    env_kwargs: Mapping[str, Any], *overrides: Mapping[str, Any] | None, grid: bool = True
) -> dict[str, Any]:
    """The evaluation env's settings: the training world, the paper's evaluation rules (grid tasks
    only: a wrapped env keeps its own), then overrides."""
    kwargs = copy.deepcopy({**env_kwargs, **EVALUATION_SETTINGS} if grid else dict(env_kwargs))
    for override in overrides:
        kwargs.update(copy.deepcopy(dict(override or {})))
    return kwargs


__all__ = [
    "MERGED_KEYS",
    "PHASES_NEEDING_CHECKPOINT",
    "as_dict",
    "check_phase_name",
    "entry_for",
    "eval_env_kwargs_of",
    "load_hyperparams_file",
    "merge_hyperparams",
    "resolve_phase",
]
