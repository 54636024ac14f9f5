"""zoo.train's input checked before rl_zoo3 runs, so that bad input writes nothing.

rl_zoo3 reads the hyperparameters, then creates the run folder, the evaluation env, the training env
(its ``monitor.csv``) and the model, and only the model's constructor finds a mistyped key. Here
everything zoo.train can check without training is checked first, one small function per concern,
each raising a :class:`ZooError` that names the flag (or the conf file's entry) the bad value came
from: the numbers and folders of the command line (:func:`check_numbers`, :func:`check_folders`),
the hyperparameter keys (:func:`check_hyperparameter_keys`), the policy and its keywords
(:func:`check_policy`), the env kwargs of the training and evaluation envs (:func:`check_env_kwargs`),
the ``-i`` checkpoint (:func:`check_trained_agent`) or, from scratch, the model the run would build,
on a one-world probe env (:func:`check_model_settings`). :func:`check_train_input` runs them all.
"""

from __future__ import annotations

import argparse
import ast
import difflib
import inspect
import os
import re
from collections.abc import Iterable, Mapping, Sequence
from typing import Any, NamedTuple

from sb3_advcomm.envs.vec_env import is_grid_task, is_joint_env_id, make_config, make_vec_env
from sb3_advcomm.policies import AdvCommPolicy
from sb3_advcomm.ppo import MultiAgentPPO
from zoo.checkpoints import check_checkpoint
from zoo.errors import ZooError
from zoo.hyperparams import (
    MERGED_KEYS,
    as_dict,
    entry_for,
    eval_env_kwargs_of,
    load_hyperparams_file,
    merge_hyperparams,
    resolve_phase,
)
from zoo.registration import ALGO, DEFAULT_CONF_FILE

#: Keys of an entry that rl_zoo3's ExperimentManager takes out before the rest reach the model
#: (``_preprocess_hyperparams``, ``_preprocess_normalization``).
RL_ZOO3_KEYS = (
    "n_timesteps",
    "n_envs",
    "normalize",
    "monitor_kwargs",
    "env_kwargs",
    "frame_stack",
    "env_wrapper",
    "vec_env_wrapper",
    "callback",
)
#: rl_zoo3 keys that the AdvComm envs' ``create_envs`` (zoo/experiment.py) does not apply: their
#: batched VecEnv comes from ``sb3_advcomm.make_vec_env``, not from one gym env per world.
NOT_FOR_JOINT_ENVS = ("env_wrapper", "frame_stack", "monitor_kwargs")
#: Keys the zoo itself reads from an entry (zoo/hyperparams.py, zoo/experiment.py).
ZOO_KEYS = ("eval_env_kwargs", "defences")
#: Constructor arguments of the model that zoo.train's flags set: the flag to use instead.
FLAG_KEYS = {
    "env": "--env",
    "phase": "--phase",
    "seed": "--seed",
    "verbose": "--verbose",
    "device": "--device",
    "tensorboard_log": "-tb/--tensorboard-log",
    "_init_setup_model": None,
}
#: A policy's constructor arguments that the algorithm passes itself.
POLICY_ARGS_GIVEN = ("observation_space", "action_space", "lr_schedule", "recipe")


class Layer(NamedTuple):
    """One source of settings (an entry's shared keys, a phase section, ``-params``) and where it is."""

    where: str
    values: dict[str, Any]


def one_line(text: str) -> str:
    """``text`` with its line breaks and runs of spaces made single spaces (an error is one line)."""
    return " ".join(str(text).split())


def did_you_mean(name: str, choices: Iterable[str]) -> str:
    """``"; did you mean X?"`` for the choice closest to a mistyped ``name``, else ``""``."""
    close = difflib.get_close_matches(name, sorted(choices), n=1)
    return f"; did you mean {close[0]}?" if close else ""


def constructor_keywords(cls: type) -> set[str] | None:
    """The keyword arguments ``cls(...)`` takes, following ``**kwargs`` up the class's MRO; ``None``
    where some ``__init__`` passes ``**kwargs`` on to one that takes anything (nothing to check)."""
    kind = inspect.Parameter
    names: set[str] = set()
    for klass in cls.__mro__:
        init = klass.__dict__.get("__init__")
        if init is None:
            continue
        try:
            parameters = list(inspect.signature(init).parameters.values())
        except (TypeError, ValueError):
            return None
        names |= {p.name for p in parameters[1:] if p.kind in (kind.POSITIONAL_OR_KEYWORD, kind.KEYWORD_ONLY)}
        if not any(p.kind is kind.VAR_KEYWORD for p in parameters):
            return names
    return None


def hyperparameter_keys(joint_env: bool = True) -> set[str] | None:
    """The keys an entry (or ``-params``) may hold: MultiAgentPPO's arguments less those zoo.train's
    flags set, rl_zoo3's own keys and the zoo's; ``None`` where the constructor takes anything."""
    model_keys = constructor_keywords(MultiAgentPPO)
    if model_keys is None:
        return None
    keys = (model_keys - set(FLAG_KEYS)) | set(RL_ZOO3_KEYS) | set(ZOO_KEYS)
    return keys - set(NOT_FOR_JOINT_ENVS) if joint_env else keys


def unknown_key_error(where: str, what: str, key: str, allowed: Iterable[str]) -> ZooError:
    allowed = sorted(allowed)
    return ZooError(f"{where}: unknown {what} {key!r}{did_you_mean(key, allowed)} (allowed: {', '.join(allowed)})")


def check_hyperparameter_keys(layers: Sequence[Layer], joint_env: bool = True) -> None:
    """Every key of every layer is one the model, rl_zoo3 or the zoo reads (``phases`` only at the top
    of an entry, the first layer)."""
    allowed = hyperparameter_keys(joint_env)
    for index, layer in enumerate(layers):
        for key in layer.values:
            if key == "phases":
                if index == 0:
                    continue
                raise ZooError(f"{layer.where}: 'phases' belongs at the top of an entry, not here")
            if key in FLAG_KEYS:
                flag = FLAG_KEYS[key]
                how = f"set by {flag}" if flag else "set by zoo.train"
                raise ZooError(f"{layer.where}: {key!r} is not a hyperparameter ({how})")
            if not joint_env or key not in NOT_FOR_JOINT_ENVS:
                if allowed is not None and key not in allowed:
                    raise unknown_key_error(layer.where, f"{ALGO} hyperparameter", key, allowed)
                continue
            raise ZooError(
                f"{layer.where}: {key!r} has no effect on this env (its batched VecEnv comes from "
                "sb3_advcomm.make_vec_env, not one gym env per world); use vec_env_wrapper"
            )


def dict_of(layer: Layer, key: str) -> dict[str, Any]:
    """The dict under ``key`` of ``layer`` (a ZooError naming the layer where it is not one)."""
    try:
        return as_dict(key, layer.values.get(key))
    except ZooError as error:
        raise ZooError(f"{layer.where}: {error}") from None


def policy_class_of(layers: Sequence[Layer]) -> type:
    """The policy class the layers name (the last that sets ``policy``), as MultiAgentPPO resolves it."""
    where, value = "", "AdvCommPolicy"  # MultiAgentPPO's default
    for layer in layers:
        if "policy" in layer.values:
            where, value = layer.where, layer.values["policy"]
    policy: Any = value
    if isinstance(value, str):
        if value in MultiAgentPPO.policy_aliases:
            policy = MultiAgentPPO.policy_aliases[value]
        elif "." in value:  # rl_zoo3 imports a dotted path
            from rl_zoo3.utils import get_class_by_name

            try:
                policy = get_class_by_name(value)
            except Exception as error:
                raise ZooError(f"{where}: policy {value!r} cannot be imported ({one_line(error)})") from None
    if not (isinstance(policy, type) and issubclass(policy, AdvCommPolicy)):
        raise ZooError(
            f"{where}: policy {value!r} is not one {ALGO} trains; use AdvCommPolicy "
            "(or the dotted path package.module.Class of a subclass of it)"
        )
    return policy


def check_policy(layers: Sequence[Layer]) -> type:
    """The policy the layers name, and every ``policy_kwargs`` key one its constructor takes."""
    policy = policy_class_of(layers)
    accepted = constructor_keywords(policy)
    for layer in layers:
        for key in dict_of(layer, "policy_kwargs"):
            if key in POLICY_ARGS_GIVEN:
                raise ZooError(f"{layer.where} policy_kwargs: {key!r} is given by the algorithm, not a setting")
            if accepted is not None and key not in accepted:
                allowed = accepted - set(POLICY_ARGS_GIVEN)
                raise unknown_key_error(f"{layer.where} policy_kwargs", f"{policy.__name__} keyword", key, allowed)
    return policy


def config_error(env_id: str, env_kwargs: Mapping[str, Any]) -> str | None:
    """Why ``env_id`` cannot be built with ``env_kwargs`` (``make_config``'s error), or ``None``."""
    try:
        make_config(env_id, **env_kwargs)
    except (TypeError, ValueError) as error:  # TypeError: a wrapped env's constructor refusing a keyword
        return one_line(error)
    return None


def env_kwargs_hint(error: str, given: Iterable[str]) -> str:
    """ "did you mean" for a given key the error's ``allowed: [...]`` list does not hold."""
    match = re.search(r"allowed: (\[[^\]]*\])", error)
    if match is None:
        return ""
    try:
        allowed = [str(name) for name in ast.literal_eval(match.group(1))]
    except (SyntaxError, ValueError):
        return ""
    for key in given:
        if key not in allowed:
            hint = did_you_mean(key, allowed)
            if hint:
                return hint
    return ""


def check_env_kwargs(env_id: str, layers: Sequence[Layer], base: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The env kwargs the layers make (each updating ``base`` and the layers before it), checked by
    ``make_config``; a failure is blamed on the first layer with which they fail."""
    merged = dict(base or {})
    for layer in layers:
        merged.update(layer.values)
    if config_error(env_id, merged) is None:
        return merged
    so_far = dict(base or {})
    if base:
        error = config_error(env_id, so_far)
        if error is not None:
            raise ZooError(f"the evaluation env of {env_id}: {error}")
    for layer in layers:
        if not layer.values:
            continue
        so_far.update(layer.values)
        error = config_error(env_id, so_far)
        if error is not None:
            raise ZooError(f"{layer.where} for {env_id}: {error}{env_kwargs_hint(error, layer.values)}")
    raise ZooError(f"the env kwargs {merged} of {env_id}: {config_error(env_id, merged)}")  # not reached


def check_trained_agent(path: str, env_id: str, env_kwargs: Mapping[str, Any]) -> None:
    """``-i path`` is a ppo_advcomm checkpoint of ``env_id`` that fits the env ``env_kwargs`` build
    (agent count, observations): zoo/checkpoints.py, on a one-world probe env."""
    if not is_joint_env_id(env_id):
        return
    probe = make_vec_env(env_id, 1, monitor=False, **env_kwargs)  # check_env_kwargs passed them
    try:
        check_checkpoint(path, env_id, probe)
    finally:
        probe.close()


#: Settings rl_zoo3 turns into schedules: a number, or ``"lin_<initial value>"`` for a linear one.
SCHEDULE_KEYS = ("learning_rate", "clip_range")


def _is_schedule(value: str) -> bool:
    parts = value.split("_")
    try:
        return len(parts) == 2 and float(parts[1]) == float(parts[1])
    except ValueError:
        return False


def check_model_settings(
    env_id: str, hyperparams: Mapping[str, Any], env_kwargs: Mapping[str, Any], phase: str, where: str
) -> None:
    """Build the model the run would build from scratch, on a one-world probe env, so that a bad value
    (``recipe``, ``threat_model``, a policy keyword's value...) is a ZooError now rather than a
    traceback after the run folder is made. Only a ``ValueError`` (the library's checks) is reported:
    anything else the probe cannot judge is left to the run."""
    import random
    import warnings

    import numpy as np
    import torch as th
    from rl_zoo3.exp_manager import ExperimentManager

    settings = {key: value for key, value in hyperparams.items() if key not in (*RL_ZOO3_KEYS, *ZOO_KEYS, "phases")}
    settings["phase"] = phase
    from sb3_advcomm.defences import check_defences

    defences = check_defences(as_dict("defences", hyperparams.get("defences")))
    if defences or "policy_kwargs" in settings:
        settings["policy_kwargs"] = {**as_dict("policy_kwargs", settings.get("policy_kwargs")), **defences}
    for key in SCHEDULE_KEYS:
        value = settings.get(key)
        if isinstance(value, str) and not _is_schedule(value):
            raise ZooError(f"{where}: {key} {value!r} must be a number or 'lin_<initial value>' (rl_zoo3's schedule)")
    states = random.getstate(), np.random.get_state(), th.random.get_rng_state()
    try:
        settings = ExperimentManager._preprocess_schedules(settings)  # as rl_zoo3 hands them to the model
        probe = make_vec_env(env_id, 1, monitor=False, **env_kwargs)
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # e.g. a minibatch that does not divide the probe's rollout
                MultiAgentPPO(env=probe, device="cpu", **settings)
        finally:
            probe.close()
    except ValueError as error:
        raise ZooError(f"{where}: {one_line(error)}") from None
    except Exception:
        pass  # the run reports it where the probe (one world, the CPU) cannot judge
    finally:
        random.setstate(states[0])
        np.random.set_state(states[1])
        th.random.set_rng_state(states[2])


def with_probe_trial(hyperparams: dict[str, Any], n_envs: int) -> dict[str, Any]:
    """``hyperparams`` updated as a tuning trial updates them, with :data:`zoo.tuning.PROBE_TRIAL`'s point."""
    import optuna

    from zoo.tuning import PROBE_TRIAL, sample_ppo_advcomm_params

    additional = {"policy_kwargs": hyperparams.get("policy_kwargs")}
    sampled = sample_ppo_advcomm_params(optuna.trial.FixedTrial(PROBE_TRIAL), 0, n_envs, additional)
    return merge_hyperparams(hyperparams, sampled)


def as_int(value: str | None) -> int | None:
    """``value`` as an int, ``None`` where it is not given or not one (rl_zoo3's parser reports that)."""
    try:
        return None if value is None else int(value)
    except ValueError:
        return None


#: Integer flags and the least value each takes (``None`` values are not given).
MINIMA = (
    ("-n/--n-timesteps", "n_timesteps", 1, "leave it out for the conf file's n_timesteps"),
    ("--eval-episodes", "eval_episodes", 1, ""),
    ("--n-eval-envs", "n_eval_envs", 1, ""),
    ("--n-trials", "n_trials", 1, ""),
    ("--max-total-trials", "max_total_trials", 1, ""),
    ("--n-evaluations", "n_evaluations", 1, ""),
    ("--n-startup-trials", "n_startup_trials", 0, ""),
)


def check_numbers(args: argparse.Namespace) -> None:
    """The integer flags within their range; ``--trial-id`` with the study it is read from."""
    for flag, name, least, note in MINIMA:
        value = as_int(getattr(args, name, None))
        if value is not None and value < least:
            raise ZooError(f"{flag} must be >= {least}{f' ({note})' if note else ''}; got {value}")
    if getattr(args, "trial_id", None) is not None and not (args.storage and args.study_name):
        raise ZooError("--trial-id reads a trial of a study: pass --storage and --study-name too")


def check_folder(flag: str, path: str, below: str = "") -> None:
    """``path`` (and ``path/below``) is a folder, or one that can be made: no file in the way, and
    the nearest existing folder writable."""
    target = os.path.join(path, below) if below else path
    probe = os.path.abspath(target)
    while not os.path.exists(probe):
        parent = os.path.dirname(probe)
        if parent == probe:
            break
        probe = parent
    if not os.path.isdir(probe):
        what = "is a file" if probe == os.path.abspath(path) else f"is under the file {probe}"
        raise ZooError(f"{flag} {path} {what}, not a folder")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ZooError(f"{flag} {path}: cannot write in {probe}")


def check_folders(args: argparse.Namespace) -> None:
    """The folders rl_zoo3 will make: ``-f`` (with ``ppo_advcomm/`` in it), ``-tb``, ``--optimization-log-path``."""
    check_folder("-f/--log-folder", args.log_folder, ALGO)
    if args.tensorboard_log:
        check_folder("-tb/--tensorboard-log", args.tensorboard_log)
    if args.optimization_log_path:
        check_folder("--optimization-log-path", args.optimization_log_path)


def hyperparameter_layers(conf_file: str, env_id: str) -> tuple[Layer, dict[str, Layer]]:
    """The entry of ``env_id`` in ``conf_file``: its shared keys and each phase section, as layers."""
    table = load_hyperparams_file(conf_file)
    name, entry = entry_for(table, env_id, conf_file)
    where = f"--conf-file {conf_file} entry {name}" + (f" (for {env_id})" if name != env_id else "")
    if not isinstance(entry, Mapping):
        raise ZooError(f"{where} must be a mapping of hyperparameters, got {entry!r}")
    phases = entry.get("phases") or {}
    if not isinstance(phases, Mapping):
        raise ZooError(f"{where}: 'phases' must map phase names to settings, got {phases!r}")
    sections = {}
    for phase, section in phases.items():
        if not isinstance(section or {}, Mapping):
            raise ZooError(f"{where} phases.{phase} must be a mapping of hyperparameters, got {section!r}")
        sections[str(phase)] = Layer(f"{where} phases.{phase}", dict(section or {}))
    return Layer(where, dict(entry)), sections


def check_train_input(
    args: argparse.Namespace,
    phase: str,
    params: Mapping[str, Any],
    env_kwargs: Mapping[str, Any],
    eval_env_kwargs: Mapping[str, Any],
) -> None:
    """Everything zoo.train checks before rl_zoo3 runs (``args``: its flags as given, ``params``,
    ``env_kwargs`` and ``eval_env_kwargs``: the dicts of ``-params``, ``--env-kwargs`` and
    ``--eval-env-kwargs``)."""
    check_numbers(args)
    check_folders(args)
    env_id = args.env
    joint = is_joint_env_id(env_id)
    conf_file = args.conf_file or DEFAULT_CONF_FILE
    shared, sections = hyperparameter_layers(conf_file, env_id)
    try:
        resolve_phase(shared.values, phase)
    except ZooError as error:
        raise ZooError(f"{shared.where}: {error}") from None
    given = Layer("-params", dict(params))
    check_hyperparameter_keys([shared, *sections.values(), given], joint)
    for layer in (shared, *sections.values(), given):
        for key in MERGED_KEYS:  # dicts (or Python expressions of them) before they are merged
            dict_of(layer, key)
    used = [shared, *([sections[phase]] if phase in sections else []), given]
    merged: dict[str, Any] = {}
    for layer in used:
        merged = merge_hyperparams(merged, layer.values)
    merged.pop("phases", None)
    if "n_timesteps" not in merged and args.n_timesteps is None:
        raise ZooError(f"no n_timesteps for {env_id} phase {phase} in {conf_file}: add one or pass -n")
    n_envs = merged.get("n_envs", 1)
    if isinstance(n_envs, bool) or not isinstance(n_envs, int) or n_envs < 1:
        raise ZooError(f"n_envs of {env_id} phase {phase} must be an integer >= 1, got {n_envs!r}")
    if not joint:
        return  # rl_zoo3's own envs and policies: rl_zoo3 checks them
    check_policy([shared, *sections.values(), given])
    from sb3_advcomm.defences import check_defences

    try:
        check_defences(as_dict("defences", merged.get("defences")))
    except ValueError as error:
        raise ZooError(f"defences of {env_id} phase {phase}: {error}") from None
    train_layers = [Layer(f"{layer.where} env_kwargs", dict_of(layer, "env_kwargs")) for layer in used]
    train = check_env_kwargs(env_id, [*train_layers, Layer("--env-kwargs", dict(env_kwargs))])
    eval_layers = [Layer(f"{layer.where} eval_env_kwargs", dict_of(layer, "eval_env_kwargs")) for layer in used]
    eval_layers.append(Layer("--eval-env-kwargs", dict(eval_env_kwargs)))
    base = eval_env_kwargs_of(train, grid=is_grid_task(env_id))
    if base != train or any(layer.values for layer in eval_layers):  # else the same env, checked above
        check_env_kwargs(env_id, eval_layers, base)
    if args.trained_agent:
        check_trained_agent(args.trained_agent, env_id, train)
    else:
        sources = f"{shared.where}" + (", -params" if params else "")
        where = f"the settings of {env_id} phase {phase} ({sources})"
        if args.optimize_hyperparameters:  # each trial builds its model: the entry with sampled settings
            merged, where = with_probe_trial(merged, n_envs), f"{where} with the settings a trial samples"
        check_model_settings(env_id, merged, train, phase, where)


__all__ = [
    "Layer",
    "check_env_kwargs",
    "check_folders",
    "check_hyperparameter_keys",
    "check_numbers",
    "check_policy",
    "check_train_input",
    "check_trained_agent",
    "constructor_keywords",
    "hyperparameter_keys",
]
