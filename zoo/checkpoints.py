"""Checks on an ``-i checkpoint.zip`` before rl_zoo3 loads it: a ppo_advcomm zip, of this env, that fits.

rl_zoo3 would load any zip and fail deep inside SB3 (or, worse, train on a mismatched env); these
checks read the zip's pickled attributes first and raise a :class:`ZooError` that names what is
wrong. Every model the zoo trains records the env id it was trained on (:data:`ENV_ID_ATTRIBUTE`).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml
from gymnasium import spaces
from stable_baselines3.common.vec_env import VecEnv

from sb3_advcomm.policies import AdvCommPolicy
from zoo.errors import ZooError
from zoo.registration import ALGO

#: Attribute set on every model the zoo trains, saved in its zip: the env id it was trained on.
ENV_ID_ATTRIBUTE = "zoo_env_id"


def describe_space(space: Any) -> str:
    """A space on one line by its shapes and dtypes (a Box's bounds print as whole arrays)."""
    if isinstance(space, spaces.Dict):
        return "{" + ", ".join(f"{key}: {describe_space(value)}" for key, value in space.spaces.items()) + "}"
    shape, dtype = getattr(space, "shape", None), getattr(space, "dtype", None)
    if shape is None:
        return " ".join(str(space).split())
    return f"{type(space).__name__}{tuple(shape)} {dtype}"


def read_checkpoint(path: str) -> dict[str, Any]:
    """The pickled attributes of a ppo_advcomm zip; anything else is a :class:`ZooError`."""
    from stable_baselines3.common.save_util import load_from_zip_file

    if not path.endswith(".zip") or not os.path.isfile(path):
        raise ZooError(f"-i must name an existing .zip checkpoint, got {path!r}")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            data, _, _ = load_from_zip_file(path, device="cpu", load_data=True)
    except Exception as error:
        reason = " ".join(f"{type(error).__name__}: {error}".split())  # one line, whatever the error says
        raise ZooError(f"-i {path} is not a readable checkpoint ({reason})") from error
    policy_class = (data or {}).get("policy_class")
    if not (isinstance(policy_class, type) and issubclass(policy_class, AdvCommPolicy)):
        raise ZooError(f"-i {path} is not a {ALGO} checkpoint (its policy is {policy_class!r})")
    return data


def checkpoint_env_id(path: str, data: Mapping[str, Any]) -> str | None:
    """The env id a checkpoint was trained on: saved in the zip, else in the run's ``args.yml``."""
    if data.get(ENV_ID_ATTRIBUTE):
        return str(data[ENV_ID_ATTRIBUTE])
    folder = Path(path).parent
    for args_file in folder.glob("*/args.yml"):
        try:
            with open(args_file) as file:
                args = yaml.load(file, Loader=yaml.UnsafeLoader)
        except (OSError, yaml.YAMLError):
            continue  # not the run's record: the zip is checked on its own
        if isinstance(args, Mapping) and args.get("env"):
            return str(args["env"])
    return None


def check_checkpoint(path: str, env_id: str, env: VecEnv | None = None) -> dict[str, Any]:
    """Check that ``-i path`` is a ppo_advcomm zip trained on ``env_id`` (and fits ``env``)."""
    data = read_checkpoint(path)
    trained_on = checkpoint_env_id(path, data)
    if trained_on is not None and trained_on != env_id:
        raise ZooError(f"-i {path} was trained on {trained_on}, not on --env {env_id}")
    if env is not None:
        saved, given = data["action_space"], env.action_space
        saved_n = len(getattr(saved, "nvec", ()))
        given_n = len(getattr(given, "nvec", ()))
        if saved_n != given_n:
            raise ZooError(
                f"-i {path} has {saved_n} agents, the env of this run has {given_n} "
                "(n_cooperative + n_self_interested must match the checkpoint)"
            )
        if data["observation_space"] != env.observation_space:
            trained, this_env = describe_space(data["observation_space"]), describe_space(env.observation_space)
            raise ZooError(
                f"-i {path} was trained on other observations than this run's env "
                f"(checkpoint {trained}, env {this_env}); pass the env kwargs it was trained with"
            )
    return data


__all__ = ["ENV_ID_ATTRIBUTE", "check_checkpoint", "checkpoint_env_id", "read_checkpoint"]
