"""Exact resume of an interrupted training run: checkpoints that hold everything ``learn`` needs.

:class:`ResumableCheckpoint` is a callback that every ``save_freq`` env steps writes one checkpoint
folder; :func:`resume` (a new model from a checkpoint) or ``MultiAgentPPO.learn(..., resume_from=...)``
(a model built with the same settings) continue from it so that the finished run has bit for bit the
parameters, optimizer state, episodes and logged values of a run that was never interrupted.

A checkpoint is taken between two iterations (after an update, before the next rollout), never in
the middle of a rollout, and holds:

- ``model.zip``: SB3's ``save`` (policy and optimizer state, the algorithm's settings);
- ``state.pkl``: the counters (``num_timesteps``, ``_n_updates``, ``_total_timesteps``,
  ``_current_progress_remaining``, the iteration count), ``_last_obs``, ``_last_episode_starts``,
  ``_last_original_obs``, SB3's ``ep_info_buffer`` / ``ep_success_buffer``, MultiAgentPPO's per-role
  episode records and running returns, the adaptive KL coefficient, the random generators (Python
  ``random``, numpy's global one, torch's CPU one and CUDA's when available, the action space's), the
  VecEnv's full state (:func:`vec_env_state`) and the state of the callbacks given to the checkpoint
  callback (their ``state_dict()``);
- ``manifest.json``: the size and SHA-256 of both files, written last.

Writing is atomic: the files go into a ``.tmp-checkpoint-...`` folder beside the checkpoints, each is
fsynced, the folder is renamed to ``checkpoint-<sequence>-steps-<num_timesteps>`` and the parent
folder fsynced; only then are older checkpoints removed. A process killed while writing leaves a
temporary folder, which is never loaded (and removed by the next save). A file that is missing,
truncated or altered is a :class:`CorruptCheckpointError` (a ``ValueError``) when loading. The files
are pickles, as SB3's zips are: load only checkpoints you wrote.

Exact continuation needs a VecEnv whose state can be captured: ``sb3_advcomm``'s grid worlds
(``AdvCommVecEnv``, through ``VecMonitor`` / ``VecNormalize``; their torch twin ``TorchAdvCommVecEnv``
saves the same format and counts as the same env class, so a run checkpointed on one goes on on the
other, on a CPU bit for bit, e.g. from the host rollout to the device-resident one), an env exposing
``state_dict()`` / ``load_state_dict()``, or a ``DummyVecEnv`` (its envs are pickled). Anything else
(``SubprocVecEnv``, ``VmasVecEnv``, an unknown wrapper) is refused with a ``ValueError`` naming it.
"""

from __future__ import annotations

import ast
import copy
import dataclasses
import hashlib
import io
import json
import os
import pickle
import random
import re
import shutil
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cloudpickle
import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback, CallbackList, EventCallback
from stable_baselines3.common.vec_env import (
    DummyVecEnv,
    VecCheckNan,
    VecEnv,
    VecEnvWrapper,
    VecExtractDictObs,
    VecMonitor,
    VecNormalize,
    VecTransposeImage,
)

from sb3_advcomm.defences import LEGACY_DEFENCE_KEYS, defence_value, legacy_defences
from sb3_advcomm.envs.config import ENV_IDS
from sb3_advcomm.envs.vec_env import AdvCommVecEnv
from sb3_advcomm.ppo import MultiAgentPPO, _check_env_fits
from sb3_advcomm.recipes import ARCHITECTURE_PIECES, LEGACY_PIECES, RECIPE_PIECES, as_recipe, legacy_recipe

FORMAT = "sb3_advcomm.resume"
FORMAT_VERSION = 1
MODEL_FILE = "model.zip"
STATE_FILE = "state.pkl"
MANIFEST_FILE = "manifest.json"
#: Complete checkpoints are folders named ``checkpoint-<sequence>-steps-<num_timesteps>``.
CHECKPOINT_NAME = re.compile(r"^checkpoint-(\d+)-steps-(\d+)$")
TMP_PREFIX = ".tmp-checkpoint-"
TRASH_PREFIX = ".trash-checkpoint-"

#: The model attributes that change as ``learn`` runs (beyond parameters and optimizer).
TRAINING_ATTRIBUTES = (
    "num_timesteps",
    "_n_updates",
    "_total_timesteps",
    "_current_progress_remaining",
    "_num_timesteps_at_start",
    "_episode_num",
    "_last_obs",
    "_last_episode_starts",
    "_last_original_obs",
    "ep_info_buffer",
    "ep_success_buffer",
    "kl_coef_current",
    "self_interested_initialized",
    "_role_ep_info",
    "_ep_returns",
    "_ep_lengths",
)
#: VecEnv wrappers without state of their own.
STATELESS_WRAPPERS = (VecTransposeImage, VecCheckNan, VecExtractDictObs)
#: Callback attributes that are never part of a callback's own state.
_NOT_CALLBACK_STATE = frozenset(
    {"model", "parent", "locals", "globals", "logger", "training_env", "eval_env", "callback", "callbacks"}
)


class CorruptCheckpointError(ValueError):
    """A checkpoint folder whose files are missing, truncated, altered or unreadable."""


def _qualname(obj: Any) -> str:
    cls = obj if isinstance(obj, type) else type(obj)
    return f"{cls.__module__}.{cls.__qualname__}"


# ---------------------------------------------------------------------------------------- env state
def _env_layers(env: VecEnv) -> tuple[list[VecEnvWrapper], VecEnv]:
    """The wrappers of ``env`` from the outside in, and the VecEnv they wrap."""
    wrappers = []
    while isinstance(env, VecEnvWrapper):
        wrappers.append(env)
        env = env.venv
    return wrappers, env


def _state_class(env: VecEnv) -> str:
    """The class an env's state is saved as: its own, but the grid worlds on torch (``TorchAdvCommVecEnv``,
    a subclass) save and load the numpy core's format, so they count as ``AdvCommVecEnv`` and a checkpoint
    of either goes on in the other (a run may move between the host and the device rollout)."""
    return _qualname(AdvCommVecEnv) if isinstance(env, AdvCommVecEnv) else _qualname(env)


def _has_state_methods(obj: Any) -> bool:
    """Does the object's class define ``state_dict`` and ``load_state_dict``? (Looked up on the class: a
    VecEnvWrapper forwards unknown attributes to the env it wraps.)"""
    cls = type(obj)
    return callable(getattr(cls, "state_dict", None)) and callable(getattr(cls, "load_state_dict", None))


def _wrapper_state(wrapper: VecEnvWrapper) -> dict[str, Any]:
    if _has_state_methods(wrapper):
        return {"state_dict": wrapper.state_dict()}  # type: ignore[attr-defined]
    kind = type(wrapper)
    if kind is VecMonitor:
        return {
            "episode_returns": wrapper.episode_returns.copy(),
            "episode_lengths": wrapper.episode_lengths.copy(),
            "episode_count": wrapper.episode_count,
        }
    if kind is VecNormalize:
        names = ("obs_rms", "ret_rms", "returns", "old_obs", "old_reward")
        return {name: copy.deepcopy(getattr(wrapper, name)) for name in names if hasattr(wrapper, name)}
    if kind in STATELESS_WRAPPERS:
        return {}
    raise ValueError(
        f"cannot capture the state of the VecEnv wrapper {_qualname(wrapper)} for an exact resume: "
        "give it state_dict() and load_state_dict() methods, or train without it"
    )


def _load_wrapper_state(wrapper: VecEnvWrapper, state: dict[str, Any]) -> None:
    if "state_dict" in state:
        wrapper.load_state_dict(state["state_dict"])  # type: ignore[attr-defined]
        return
    for name, value in state.items():
        current = getattr(wrapper, name, None)
        if isinstance(current, np.ndarray) and isinstance(value, np.ndarray) and current.shape == value.shape:
            current[...] = value
        else:
            setattr(wrapper, name, copy.deepcopy(value))


def vec_env_state(env: VecEnv) -> dict[str, Any]:
    """The full state of a VecEnv and its wrappers (copies), for :func:`load_vec_env_state`.

    Each wrapper: its ``state_dict()`` if it has one; ``VecMonitor``: running episode returns,
    lengths and count (not its clock); ``VecNormalize``: running statistics and returns; stateless
    wrappers: nothing. The wrapped env: its ``state_dict()`` if it has one (``AdvCommVecEnv``),
    else, for a ``DummyVecEnv``, a pickle of it (its envs with their generators, its buffers). The
    pending reset seeds and options are kept too. Anything else is a ``ValueError`` naming the class.
    """
    wrappers, base = _env_layers(env)
    layers = [{"class": _qualname(wrapper), "state": _wrapper_state(wrapper)} for wrapper in wrappers]
    pending = {
        name: copy.deepcopy(getattr(base, name))
        for name in ("_seeds", "_options", "reset_infos")
        if hasattr(base, name)
    }
    if _has_state_methods(base):
        state = {"state_dict": base.state_dict()}  # type: ignore[attr-defined]
    elif isinstance(base, DummyVecEnv):
        try:
            state = {"pickle": cloudpickle.dumps(vars(base))}
        except Exception as error:
            kinds = sorted({_qualname(sub) for sub in base.envs})
            raise ValueError(
                f"cannot capture the state of the DummyVecEnv of {kinds} for an exact resume: pickling it failed "
                f"({type(error).__name__}: {error})"
            ) from error
    else:
        raise ValueError(
            f"cannot capture the state of {_qualname(base)} for an exact resume: it has no state_dict()/"
            "load_state_dict() and is not a DummyVecEnv (a SubprocVecEnv's envs, for one, live in other "
            "processes); use sb3_advcomm.make_vec_env, a DummyVecEnv, or give the env those two methods"
        )
    return {"wrappers": layers, "class": _state_class(base), "pending": pending, "state": state}


def load_vec_env_state(env: VecEnv, state: dict[str, Any]) -> None:
    """Put ``env`` (the same classes, wrapped the same way) back in a state from :func:`vec_env_state`."""
    wrappers, base = _env_layers(env)
    saved = [layer["class"] for layer in state["wrappers"]]
    current = [_qualname(wrapper) for wrapper in wrappers]
    if saved != current or state["class"] != _state_class(base):
        raise ValueError(
            f"env wrappers differ: the checkpoint has {[*saved, state['class']]}, the env has "
            f"{[*current, _state_class(base)]}"
        )
    for wrapper, layer in zip(wrappers, state["wrappers"], strict=True):
        _load_wrapper_state(wrapper, layer["state"])
    if "state_dict" in state["state"]:
        base.load_state_dict(state["state"]["state_dict"])  # type: ignore[attr-defined]
    else:
        base.__dict__.update(pickle.loads(state["state"]["pickle"]))
    for name, value in state["pending"].items():
        setattr(base, name, copy.deepcopy(value))


def env_identity(env: VecEnv) -> dict[str, Any]:
    """What identifies the env a run trains on: the env id (``AdvCommVecEnv``: its task's registered id;
    envs from ``gymnasium.make``: their spec's id; else the class), the classes, the number of envs
    and the settings (the grid task's ``TaskConfig`` fields but ``render_mode``, or the spec's kwargs)."""
    wrappers, base = _env_layers(env)
    settings: dict[str, Any] = {}
    config = getattr(base, "config", None)
    if dataclasses.is_dataclass(config) and getattr(config, "task", None) in ENV_IDS:
        env_id: Any = ENV_IDS[config.task]
        settings = {
            field.name: getattr(config, field.name)
            for field in dataclasses.fields(config)
            if field.compare and field.name != "render_mode"
        }
        settings["team_view"] = getattr(base, "team_view", False)
    elif isinstance(base, DummyVecEnv):
        ids = []
        for sub in base.envs:
            spec = getattr(sub, "spec", None)
            ids.append(spec.id if spec is not None else _qualname(sub.unwrapped))
            if spec is not None:
                settings.setdefault("kwargs", repr(dict(sorted(spec.kwargs.items()))))
        env_id = ids[0] if len(set(ids)) == 1 else ids
    else:
        env_id = _qualname(base)
    return {
        "env_id": env_id,
        "env_class": _state_class(base),
        "wrappers": [_qualname(wrapper) for wrapper in wrappers],
        "n_envs": env.num_envs,
        "settings": settings,
    }


def _base_env_id(env: Any) -> Any:
    """The env id of a VecEnv or of a single gymnasium env (see :func:`env_identity`)."""
    if isinstance(env, VecEnv):
        return env_identity(env)["env_id"]
    spec = getattr(env, "spec", None)
    return spec.id if spec is not None else _qualname(getattr(env, "unwrapped", env))


# ---------------------------------------------------------------------------------------- callback state
def callback_state(callback: BaseCallback | None) -> dict[str, Any] | None:
    """A callback's state: its ``state_dict()`` if it has one, else its plain attributes (numbers,
    strings, arrays and containers of them: the counters of SB3's stopping callbacks), with the class."""
    if callback is None:
        return None
    if _has_state_methods(callback):
        return {"class": _qualname(callback), "state_dict": callback.state_dict()}  # type: ignore[attr-defined]
    plain = {
        name: copy.deepcopy(value)
        for name, value in vars(callback).items()
        if name not in _NOT_CALLBACK_STATE and _is_plain(value)
    }
    return {"class": _qualname(callback), "attributes": plain}


def load_callback_state(callback: BaseCallback | None, state: dict[str, Any] | None, where: str = "callback") -> None:
    """Restore :func:`callback_state` into a callback of the same class (``where`` names it in errors)."""
    if (callback is None) != (state is None):
        saved = None if state is None else state["class"]
        current = None if callback is None else _qualname(callback)
        raise ValueError(f"{where} differs: the checkpoint has {saved}, this run has {current}")
    if callback is None or state is None:
        return
    if state["class"] != _qualname(callback):
        raise ValueError(f"{where} differs: the checkpoint has {state['class']}, this run has {_qualname(callback)}")
    if "state_dict" in state:
        callback.load_state_dict(copy.deepcopy(state["state_dict"]))  # type: ignore[attr-defined]
    else:
        for name, value in state["attributes"].items():
            setattr(callback, name, copy.deepcopy(value))


def _is_plain(value: Any) -> bool:
    if value is None or isinstance(value, (bool, int, float, str, np.generic, np.ndarray)):
        return True
    if isinstance(value, (list, tuple)):
        return all(_is_plain(item) for item in value)
    if isinstance(value, dict):
        return all(isinstance(key, str) and _is_plain(item) for key, item in value.items())
    return False


# ---------------------------------------------------------------------------------------- settings
def _schedule_points(schedule: Any) -> Any:
    """A float, or a schedule's values at progress 1, 0.5 and 0 (schedules compare by their values)."""
    if callable(schedule):
        return tuple(float(schedule(progress)) for progress in (1.0, 0.5, 0.0))
    return schedule


def _plain_value(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value


def algorithm_config(model: MultiAgentPPO) -> dict[str, Any]:
    """The settings a resumed run must share with its checkpoint: algorithm and policy class, phase,
    agent and env counts, the PPO settings (schedules by their values), the recipe (every piece, as
    ``Recipe.to_dict``) and the policy's architecture (its other constructor parameters, as ``repr``)."""
    policy = model.policy
    policy_settings = {
        name: repr(value)
        for name, value in sorted(policy._get_constructor_parameters().items())
        if name not in ("observation_space", "action_space", "lr_schedule", "recipe")
    }
    config: dict[str, Any] = {
        "algorithm": _qualname(model),
        "policy_class": _qualname(model.policy_class),
        "phase": model.phase,
        "n_agents": policy.n_agents,
        "n_self_interested": policy.n_self_interested,
        "n_envs": model.n_envs,
        "learning_rate": _schedule_points(model.lr_schedule),
        "clip_range": _schedule_points(model.clip_range),
        "clip_range_vf": _schedule_points(model.clip_range_vf),
        "stats_window_size": model._stats_window_size,
    }
    for name in (
        "n_steps",
        "batch_size",
        "n_epochs",
        "gamma",
        "gae_lambda",
        "ent_coef",
        "target_kl",
        "threat_model",
        "clip_rewards",
    ):
        config[name] = _plain_value(getattr(model, name))
    config["recipe"] = {key: _plain_value(value) for key, value in model.recipe.to_dict().items()}
    config["policy"] = policy_settings
    return config


def _upgraded_config(config: dict[str, Any]) -> dict[str, Any]:
    """A checkpoint's :func:`algorithm_config` written before issue 42 (the recipe a name plus one
    setting per piece, the defences and architecture flat policy settings) in today's form; today's as is."""
    if not isinstance(config.get("recipe"), str):
        return config
    config = dict(config)
    policy = dict(config.get("policy", {}))
    literal = {
        name: _literal(policy.pop(name)) for name in (*ARCHITECTURE_PIECES, *LEGACY_DEFENCE_KEYS) if name in policy
    }
    flat = {name: literal[name] for name in LEGACY_DEFENCE_KEYS if name in literal}
    policy["defence"] = repr(defence_value(legacy_defences(flat)))
    pieces = {name: config.pop(name) for name in (*LEGACY_PIECES, "vf_coef", "max_grad_norm") if name in config}
    if isinstance(pieces.get("clip_range_vf"), (list, tuple)):  # a schedule, by its values
        pieces["clip_range_vf"] = pieces["clip_range_vf"][0]
    recipe = legacy_recipe(config.pop("recipe"), pieces, {k: literal[k] for k in ARCHITECTURE_PIECES if k in literal})
    config["recipe"] = {key: _plain_value(value) for key, value in recipe.to_dict().items()}
    config["clip_range_vf"] = None
    config["policy"] = policy
    return config


def _literal(text: Any) -> Any:
    """A policy setting's value from its ``repr`` (None, a bool, a number, a string)."""
    try:
        return ast.literal_eval(text) if isinstance(text, str) else text
    except (ValueError, SyntaxError):
        return text


def _recipe_differs(saved: dict[str, Any], current: dict[str, Any], whose: str) -> ValueError | None:
    """The first recipe piece that differs, with each side's recipe named (``Recipe.name``)."""
    for piece in RECIPE_PIECES:
        if saved.get(piece) != current.get(piece):
            ours, theirs = as_recipe(saved).name, as_recipe(current).name
            return ValueError(
                f"setting 'recipe' differs: the checkpoint has {ours!r} ({piece}={saved.get(piece)!r}), "
                f"{whose} {theirs!r} ({piece}={current.get(piece)!r})"
            )
    return None


def _differs(what: str, saved: Any, current: Any, whose: str) -> ValueError:
    """``whose`` ends the message before the other value: ``"this model has"``, ``"you asked for"``."""
    return ValueError(f"{what} differs: the checkpoint has {saved!r}, {whose} {current!r}")


def _compare_config(saved: dict[str, Any], current: dict[str, Any], whose: str) -> None:
    """The first setting that differs, named with both values (what the run is first, then its settings)."""
    saved = _upgraded_config(saved)
    first = ("algorithm", "phase", "n_agents", "n_self_interested", "n_envs")
    names = [*first, *sorted((saved.keys() | current.keys()) - {*first, "policy"})]
    for name in names:
        if name == "recipe":
            error = _recipe_differs(saved.get(name, {}), current.get(name, {}), whose)
            if error is not None:
                raise error
        elif saved.get(name) != current.get(name):
            raise _differs(name if name in first else f"setting {name!r}", saved.get(name), current.get(name), whose)
    saved_policy, current_policy = saved.get("policy", {}), current.get("policy", {})
    for name in sorted(saved_policy.keys() | current_policy.keys()):
        if saved_policy.get(name) != current_policy.get(name):
            raise ValueError(
                f"policy setting {name!r} differs: the checkpoint has {saved_policy.get(name)}, "
                f"{whose} {current_policy.get(name)}"
            )


def _check_env_id(compat: dict[str, Any], env: Any) -> None:
    saved, current = compat["env"]["env_id"], _base_env_id(env)
    if saved != current:
        raise ValueError(f"env id differs: the checkpoint was made on {saved!r}, the env is {current!r}")


def _check_env(compat: dict[str, Any], env: VecEnv) -> None:
    """The env id, agent count, spaces, settings, number of envs and wrappers of ``env`` against the checkpoint's."""
    _check_env_id(compat, env)
    _check_env_fits({"observation_space": compat["observation_space"], "action_space": compat["action_space"]}, env)
    saved, current = compat["env"], env_identity(env)
    for name in sorted(saved["settings"].keys() | current["settings"].keys()):
        a, b = saved["settings"].get(name), current["settings"].get(name)
        if a != b:
            raise ValueError(f"env setting {name!r} differs: the checkpoint has {a!r}, the env has {b!r}")
    for name, label in (("n_envs", "number of envs"), ("env_class", "env class"), ("wrappers", "env wrappers")):
        if saved[name] != current[name]:
            raise ValueError(f"{label} differs: the checkpoint has {saved[name]!r}, the env has {current[name]!r}")


# ---------------------------------------------------------------------------------------- capture / restore
def rng_state() -> dict[str, Any]:
    """The global random generators: Python ``random``, numpy's, torch's CPU one and CUDA's (if available)."""
    return {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": th.get_rng_state(),
        "cuda": th.cuda.get_rng_state_all() if th.cuda.is_available() else None,
    }


def load_rng_state(state: dict[str, Any]) -> None:
    """Restore :func:`rng_state`; CUDA's only where CUDA is available (a warning if it was saved but is not)."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    th.set_rng_state(state["torch"])
    if state["cuda"] is not None:
        if th.cuda.is_available() and th.cuda.device_count() == len(state["cuda"]):
            th.cuda.set_rng_state_all(state["cuda"])
        else:
            warnings.warn("the checkpoint holds CUDA generator states that this machine cannot restore", stacklevel=3)


def _space_rng(space: spaces.Space) -> Any:
    generator = getattr(space, "_np_random", None)
    return None if generator is None else generator.bit_generator.state


def _load_space_rng(space: spaces.Space, state: Any) -> None:
    if state is None:
        space._np_random = None
        return
    bit_generator = getattr(np.random, state["bit_generator"])()
    bit_generator.state = state
    space._np_random = np.random.Generator(bit_generator)


def _iteration(model: MultiAgentPPO) -> int:
    """The run's iteration count at a rollout boundary, as SB3's ``learn`` counts it (plus a resumed offset)."""
    schedule = getattr(model, "_log_schedule", None)
    offset = schedule[0] if schedule is not None else 0
    per_iteration = model.n_steps * model.n_envs
    return offset + (model.num_timesteps - model._num_timesteps_at_start) // per_iteration


#: The SB3 ``Logger`` attributes holding what was recorded since the last dump.
LOGGER_PENDING = ("name_to_value", "name_to_count", "name_to_excluded")


def _pending_log(model: MultiAgentPPO) -> dict[str, dict[str, Any]] | None:
    """What the model's logger recorded and has not dumped yet (the last update's ``train/`` values:
    SB3 dumps them with the next iteration's rollout values)."""
    logger = getattr(model, "_logger", None)
    if logger is None:
        return None
    return {name: copy.deepcopy(dict(getattr(logger, name))) for name in LOGGER_PENDING}


def training_state(model: MultiAgentPPO, callbacks: dict[str, Any] | None = None) -> dict[str, Any]:
    """Everything of a run at a rollout boundary but what SB3's ``save`` writes (see the module's doc)."""
    assert model.env is not None, "the model has no env"
    return {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "compat": {
            "algorithm_config": algorithm_config(model),
            "env": env_identity(model.env),
            "observation_space": model.observation_space,
            "action_space": model.action_space,
        },
        "training": {name: copy.deepcopy(getattr(model, name, None)) for name in TRAINING_ATTRIBUTES},
        "iteration": _iteration(model),
        "log": _pending_log(model),
        "rng": rng_state(),
        "action_space_rng": _space_rng(model.action_space),
        "env": vec_env_state(model.env),
        "callbacks": callbacks,
    }


def fsync_path(path: str | os.PathLike) -> None:
    """Push a file's or a folder's written data to the disk (an fsync on any descriptor of it does)."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_synced(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` and fsync it before returning."""
    with open(path, "wb") as file:
        file.write(data)
        file.flush()
        os.fsync(file.fileno())


def atomic_write(path: str | os.PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file, fsynced and renamed: whole or not at all."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.partial-{os.getpid()}")
    write_synced(tmp, data)
    os.replace(tmp, path)


def model_bytes(model: MultiAgentPPO) -> bytes:
    """The model's SB3 zip (``model.save``), in memory."""
    buffer = io.BytesIO()
    model.save(buffer)
    return buffer.getvalue()


def _complete_checkpoints(folder: Path) -> list[tuple[int, Path]]:
    found = []
    for entry in folder.iterdir():
        match = CHECKPOINT_NAME.match(entry.name)
        if match and entry.is_dir():
            found.append((int(match.group(1)), entry))
    return sorted(found)


def save_checkpoint(
    model: MultiAgentPPO, save_path: str | os.PathLike, callbacks: dict[str, Any] | None = None
) -> Path:
    """Write one checkpoint of ``model`` into ``save_path`` atomically and remove the older ones.

    Call it between iterations (``ResumableCheckpoint`` does, at the start of a rollout or the end of
    training): a checkpoint taken inside a rollout would not continue exactly. ``callbacks`` is the
    checkpoint callback's state. Returns the checkpoint's folder.
    """
    folder = Path(save_path)
    folder.mkdir(parents=True, exist_ok=True)
    state_bytes = cloudpickle.dumps(training_state(model, callbacks))
    model_zip = model_bytes(model)
    sequence = 1 + max((seq for seq, _ in _complete_checkpoints(folder)), default=0)
    name = f"checkpoint-{sequence:06d}-steps-{model.num_timesteps}"
    tmp = folder / f"{TMP_PREFIX}{name}-{os.getpid()}"
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir()
    files = {MODEL_FILE: model_zip, STATE_FILE: state_bytes}
    for file_name, data in files.items():
        write_synced(tmp / file_name, data)
    manifest = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "algorithm": type(model).__name__,
        "num_timesteps": model.num_timesteps,
        "phase": model.phase,
        "env_id": env_identity(model.env)["env_id"],  # type: ignore[arg-type]
        "files": {
            file_name: {"size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
            for file_name, data in files.items()
        },
    }
    write_synced(tmp / MANIFEST_FILE, json.dumps(manifest, indent=1, default=str).encode())
    fsync_path(tmp)
    final = folder / name
    os.replace(tmp, final)  # `final` does not exist yet (a new sequence number): an atomic rename
    fsync_path(folder)
    _prune(folder, keep=final)
    return final


def _prune(folder: Path, keep: Path) -> None:
    """Remove every checkpoint but ``keep`` (renamed away first) and leftover temporary folders."""
    for _, old in _complete_checkpoints(folder):
        if old != keep:
            trash = folder / f"{TRASH_PREFIX}{old.name}-{os.getpid()}"
            os.replace(old, trash)
    for entry in folder.iterdir():
        if entry.name.startswith((TMP_PREFIX, TRASH_PREFIX)) and entry.is_dir():
            shutil.rmtree(entry, ignore_errors=True)


def find_checkpoint(path: str | os.PathLike) -> Path:
    """``path`` itself if it is a checkpoint folder, else the latest complete checkpoint inside it
    (temporary folders of a write that never finished are ignored); ``FileNotFoundError`` if none."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}: it does not exist")
    if not path.is_dir():
        raise CorruptCheckpointError(f"{path} is not a checkpoint: a checkpoint is a folder with {MANIFEST_FILE}")
    if (path / MANIFEST_FILE).exists() or CHECKPOINT_NAME.match(path.name):
        return path
    found = _complete_checkpoints(path)
    if not found:
        raise FileNotFoundError(
            f"no complete checkpoint in {path} (folders named checkpoint-<n>-steps-<t>; "
            f"half-written ones, named {TMP_PREFIX}..., are ignored)"
        )
    return found[-1][1]


@dataclass
class Checkpoint:
    """A verified checkpoint: its folder, manifest, training state and the bytes of its model zip."""

    path: Path
    manifest: dict[str, Any]
    state: dict[str, Any]
    model_bytes: bytes


def read_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Read and verify the checkpoint at ``path`` (see :func:`find_checkpoint`).

    Every file must be there with the size and SHA-256 that the manifest records, else
    :class:`CorruptCheckpointError`; nothing unverified is unpickled.
    """
    folder = find_checkpoint(path)
    manifest_path = folder / MANIFEST_FILE
    if not manifest_path.exists():
        raise CorruptCheckpointError(f"{folder} is not a complete checkpoint: it has no {MANIFEST_FILE}")
    try:
        manifest = json.loads(manifest_path.read_bytes())
        files = manifest["files"]
        if manifest["format"] != FORMAT:
            raise ValueError(f"format {manifest['format']!r}")
    except Exception as error:
        raise CorruptCheckpointError(
            f"{manifest_path} is not a readable checkpoint manifest ({type(error).__name__}: {error})"
        ) from error
    if manifest["version"] != FORMAT_VERSION:
        raise CorruptCheckpointError(
            f"{folder} has checkpoint format version {manifest['version']}, this sb3_advcomm reads {FORMAT_VERSION}"
        )
    contents = {}
    for file_name in (MODEL_FILE, STATE_FILE):
        file_path = folder / file_name
        if file_name not in files:
            raise CorruptCheckpointError(f"{manifest_path} does not list {file_name}")
        if not file_path.exists():
            raise CorruptCheckpointError(f"{folder} is not a complete checkpoint: {file_name} is missing")
        data = file_path.read_bytes()
        expected = files[file_name]
        if len(data) != expected["size"]:
            raise CorruptCheckpointError(
                f"{file_path} is truncated or overwritten: it has {len(data)} bytes, "
                f"the manifest says {expected['size']}"
            )
        if hashlib.sha256(data).hexdigest() != expected["sha256"]:
            raise CorruptCheckpointError(f"{file_path} is corrupt: its SHA-256 differs from the one in the manifest")
        contents[file_name] = data
    try:
        state = pickle.loads(contents[STATE_FILE])
    except Exception as error:
        raise CorruptCheckpointError(
            f"{folder / STATE_FILE} cannot be read ({type(error).__name__}: {error})"
        ) from error
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CorruptCheckpointError(f"{folder / STATE_FILE} is not a checkpoint's training state")
    return Checkpoint(folder, manifest, state, contents[MODEL_FILE])


def _checkpoint_callbacks(callback: Any) -> Iterator[ResumableCheckpoint]:
    """The :class:`ResumableCheckpoint` callbacks in a callback, a list or a ``CallbackList`` (nested)."""
    if callback is None:
        return
    if isinstance(callback, (list, tuple)):
        for item in callback:
            yield from _checkpoint_callbacks(item)
    elif isinstance(callback, ResumableCheckpoint):
        yield callback
    elif isinstance(callback, CallbackList):
        yield from _checkpoint_callbacks(callback.callbacks)
    elif isinstance(callback, EventCallback):
        yield from _checkpoint_callbacks(callback.callback)


def _restore_state(model: MultiAgentPPO, checkpoint: Checkpoint, callback: Any) -> None:
    """Everything but the parameters, in an order that leaves the random generators as saved."""
    state = checkpoint.state
    assert model.env is not None
    for name, value in state["training"].items():
        setattr(model, name, value)
    load_vec_env_state(model.env, state["env"])
    found = list(_checkpoint_callbacks(callback))
    if state["callbacks"] is not None:
        for checkpoint_callback in found:
            checkpoint_callback.load_state_dict(state["callbacks"])
        tracked = state["callbacks"]["callbacks"]
        if tracked and not found:
            warnings.warn(
                f"the checkpoint holds the state of the callbacks {[entry['class'] for entry in tracked]}, but no "
                "ResumableCheckpoint was passed: they start afresh (pass ResumableCheckpoint(callbacks=...))",
                stacklevel=3,
            )
    model._iteration_offset = int(state["iteration"])
    model._pending_log = state["log"]
    _load_space_rng(model.action_space, state["action_space_rng"])
    load_rng_state(state["rng"])


def restore(model: MultiAgentPPO, path: str | os.PathLike, callback: Any = None) -> Path:
    """Continue the run of the checkpoint at ``path`` in ``model`` (the route of ``learn(..., resume_from=...)``).

    ``model`` must have the checkpoint's settings (:func:`algorithm_config`), spaces and env (id,
    settings, number of envs, wrappers), else ``ValueError`` naming what differs and both values.
    Restores parameters and optimizer, counters, episode records, ``_last_obs``, the env's state,
    the random generators and, for each :class:`ResumableCheckpoint` in ``callback``, its state and
    that of its ``callbacks``. The next ``learn(..., reset_num_timesteps=False)`` continues the run;
    returns the checkpoint's folder.
    """
    checkpoint = read_checkpoint(path)
    compat = checkpoint.state["compat"]
    if model.env is None:
        raise ValueError("the model has no env: build it with the env the checkpoint's run trained on")
    _check_env(compat, model.env)
    _compare_config(compat["algorithm_config"], algorithm_config(model), "this model has")
    model.set_parameters(io.BytesIO(checkpoint.model_bytes), exact_match=True, device=model.device)
    _restore_state(model, checkpoint, callback)
    return checkpoint.path


def resume(
    path: str | os.PathLike,
    env: Any,
    callback: Any = None,
    device: th.device | str = "auto",
    **expected: Any,
) -> MultiAgentPPO:
    """A new model that continues the run of the checkpoint at ``path`` exactly.

    Finish the run with ``model.learn(total_timesteps - model.num_timesteps, callback=callback,
    reset_num_timesteps=False)`` (SB3's way to go on counting). The other route, without this
    function: build the model as the run did and call ``model.learn(total_timesteps,
    callback=callback, resume_from=path)``.

    :param path: a checkpoint folder, or the folder :class:`ResumableCheckpoint` writes into (its
        latest complete checkpoint is taken)
    :param env: the env to go on with, built as the run's was (same id, settings, number of envs and
        wrappers; its state is overwritten by the checkpoint's); another one is a ``ValueError``
    :param callback: the callbacks the run goes on with: every :class:`ResumableCheckpoint` in it gets
        the checkpoint callback's state and its ``callbacks`` theirs
    :param device: where the model goes (exactness across devices is not promised)
    :param expected: settings the checkpoint must have (:func:`algorithm_config`'s keys, e.g.
        ``phase="self_interested"``, ``n_steps=16``): a differing one is a ``ValueError`` naming both values
    """
    checkpoint = read_checkpoint(path)
    compat = checkpoint.state["compat"]
    saved_config = _upgraded_config(compat["algorithm_config"])
    unknown = sorted(set(expected) - set(saved_config))
    if unknown:
        raise ValueError(f"unknown setting(s) {unknown} to check; the settings are {sorted(saved_config)}")
    for name, value in expected.items():
        if name == "recipe":
            wanted = {key: _plain_value(item) for key, item in as_recipe(value).to_dict().items()}
            error = _recipe_differs(saved_config[name], wanted, "you asked for")
            if error is not None:
                raise error
        elif _plain_value(value) != saved_config[name]:
            raise _differs(name, saved_config[name], _plain_value(value), "you asked for")
    if env is None:
        raise ValueError("resume needs the env to go on with")
    _check_env_id(compat, env)
    model = MultiAgentPPO.load(io.BytesIO(checkpoint.model_bytes), env=env, device=device, force_reset=False)
    assert model.env is not None
    _check_env(compat, model.env)
    _compare_config(saved_config, algorithm_config(model), "the loaded model has")
    _restore_state(model, checkpoint, callback)
    return model


# ---------------------------------------------------------------------------------------- the callback
class ResumableCheckpoint(BaseCallback):
    """Every ``save_freq`` env steps, write one checkpoint that an interrupted run resumes from exactly.

    Checkpoints are taken between iterations: at the start of the first rollout at or after each
    multiple of ``save_freq`` env steps (``model.num_timesteps``), and at the end of training if it
    ended after an update (not when a callback stopped it inside a rollout). Each is written
    atomically into ``save_path`` and replaces the previous one (see :func:`save_checkpoint`).

    :param save_freq: env steps (all envs together) between checkpoints
    :param save_path: the folder the checkpoints go into
    :param callbacks: other callbacks of the run whose state belongs in the checkpoint (e.g. a
        :class:`sb3_advcomm.callbacks.RoleEvalCallback`); each must have ``state_dict()`` and
        ``load_state_dict()`` and be passed to ``learn`` as well (``callback=[checkpoint, *callbacks]``;
        else ``ValueError`` when training starts). When resuming, pass a new ``ResumableCheckpoint``
        with new callbacks of the same classes in the same order
    :param save_on_training_end: also write one when training ends after an update
    :param verbose: 1: print each checkpoint's folder
    """

    def __init__(
        self,
        save_freq: int,
        save_path: str | os.PathLike,
        callbacks: Sequence[BaseCallback] = (),
        save_on_training_end: bool = True,
        verbose: int = 0,
    ) -> None:
        super().__init__(verbose)
        if isinstance(save_freq, bool) or not isinstance(save_freq, (int, np.integer)) or save_freq < 1:
            raise ValueError(f"save_freq must be an integer >= 1 (env steps), got {save_freq!r}")
        self.save_freq = int(save_freq)
        self.save_path = Path(save_path)
        self.callbacks = list(callbacks)
        for tracked in self.callbacks:
            if isinstance(tracked, ResumableCheckpoint):
                raise ValueError("a ResumableCheckpoint cannot track another ResumableCheckpoint")
            if not _has_state_methods(tracked):
                raise TypeError(
                    f"{_qualname(tracked)} has no state_dict()/load_state_dict(): its state cannot go into a "
                    "checkpoint, so a resumed run would not be exact"
                )
        self.save_on_training_end = bool(save_on_training_end)
        #: The env step count at or after which the next checkpoint is written.
        self.next_save: int | None = None
        #: ``num_timesteps`` of the last checkpoint written or restored, and its folder.
        self.last_saved: int | None = None
        self.last_checkpoint: Path | None = None
        self._in_rollout = False

    def _init_callback(self) -> None:
        if not isinstance(self.model, MultiAgentPPO):
            raise TypeError(f"ResumableCheckpoint works with MultiAgentPPO, got {_qualname(self.model)}")
        self.save_path.mkdir(parents=True, exist_ok=True)

    def _next_multiple(self, timesteps: int) -> int:
        return (timesteps // self.save_freq + 1) * self.save_freq

    def _on_training_start(self) -> None:
        for tracked in self.callbacks:
            if getattr(tracked, "model", None) is not self.model:
                raise ValueError(
                    f"the checkpoint tracks a {_qualname(tracked)} that is not among the callbacks of this learn: "
                    "pass it to learn too (callback=[checkpoint, *tracked])"
                )
        if self.next_save is None:
            self.next_save = self._next_multiple(self.model.num_timesteps)
        self._in_rollout = False

    def _on_rollout_start(self) -> None:
        self._in_rollout = True
        assert self.next_save is not None
        if self.model.num_timesteps >= self.next_save:
            self.save()

    def _on_rollout_end(self) -> None:
        self._in_rollout = False

    def _on_step(self) -> bool:
        return True

    def _on_training_end(self) -> None:
        if self.save_on_training_end and not self._in_rollout and self.model.num_timesteps != self.last_saved:
            self.save()
        elif self._in_rollout and self.verbose >= 1:
            print("Training stopped inside a rollout: no checkpoint at the end (it would not resume exactly)")

    def save(self) -> Path:
        """Write a checkpoint now (call it only between iterations) and return its folder."""
        timesteps = self.model.num_timesteps
        self.next_save = self._next_multiple(timesteps)
        self.last_saved = timesteps
        self.last_checkpoint = save_checkpoint(self.model, self.save_path, self.state_dict())
        if self.verbose >= 1:
            print(f"Saving a resumable checkpoint to {self.last_checkpoint}")
        return self.last_checkpoint

    def state_dict(self) -> dict[str, Any]:
        """The schedule (``save_freq``, ``next_save``, ``last_saved``), the call count and, per tracked
        callback, its class and ``state_dict()``."""
        return {
            "save_freq": self.save_freq,
            "next_save": self.next_save,
            "last_saved": self.last_saved,
            "n_calls": self.n_calls,
            "callbacks": [
                {"class": _qualname(tracked), "state_dict": tracked.state_dict()}  # type: ignore[attr-defined]
                for tracked in self.callbacks
            ],
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore :meth:`state_dict`; the tracked callbacks must be of the saved classes, in order."""
        saved = [entry["class"] for entry in state["callbacks"]]
        current = [_qualname(tracked) for tracked in self.callbacks]
        if saved != current:
            raise ValueError(
                f"the checkpoint callback's callbacks differ: the checkpoint has {saved}, this run has {current}"
            )
        for tracked, entry in zip(self.callbacks, state["callbacks"], strict=True):
            tracked.load_state_dict(copy.deepcopy(entry["state_dict"]))  # type: ignore[attr-defined]
        self.n_calls = state["n_calls"]
        self.last_saved = state["last_saved"]
        # another save_freq on resume: the next multiple of the new one
        self.next_save = state["next_save"] if state["save_freq"] == self.save_freq else None


__all__ = [
    "Checkpoint",
    "CorruptCheckpointError",
    "ResumableCheckpoint",
    "algorithm_config",
    "atomic_write",
    "env_identity",
    "find_checkpoint",
    "fsync_path",
    "load_vec_env_state",
    "model_bytes",
    "read_checkpoint",
    "restore",
    "resume",
    "save_checkpoint",
    "vec_env_state",
    "write_synced",
]
