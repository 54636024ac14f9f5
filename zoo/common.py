"""What the zoo commands share: registration in rl_zoo3, phases in the yml, the tuning sampler,
checkpoint checks, test envs that print per-role returns, and one-line errors.

rl_zoo3 is used as a library (the maintainers' route in the zoo's ``docs/guide/sbx.md``): the
algorithm goes into ``rl_zoo3.ALGOS`` and the Optuna sampler/converter tables, then rl_zoo3's own
``train()`` / ``enjoy()`` / ``record_video`` run. Everything here is plain functions and classes;
nothing in rl_zoo3 is changed but those tables and, per command, the few module attributes named in
``zoo/train.py``, ``zoo/enjoy.py`` and ``zoo/record_video.py``.
"""

from __future__ import annotations

import copy
import os
import sys
import warnings
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import optuna
import yaml
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

import sb3_advcomm  # noqa: F401  (registers the env ids)
from sb3_advcomm.envs.config import REGISTERED
from sb3_advcomm.envs.vec_env import make_vec_env
from sb3_advcomm.evaluation import EVALUATION_SETTINGS
from sb3_advcomm.policies import AdvCommPolicy
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.roles import COOPERATIVE, PHASES, ROLES, SELF_INTERESTED, learning_role, role_means

#: The name of the algorithm in rl_zoo3 (``--algo``).
ALGO = "ppo_advcomm"
#: The hyperparameter file ``zoo.train`` reads unless ``--conf-file`` names another.
DEFAULT_CONF_FILE = str(Path(__file__).resolve().parent.parent / "hyperparams" / f"{ALGO}.yml")
#: Phases that continue a trained team and therefore need ``-i checkpoint.zip``.
PHASES_NEEDING_CHECKPOINT = tuple(phase for phase in PHASES if phase != COOPERATIVE)
#: Keys of a yml entry whose dict values a phase (or ``-params``) updates rather than replaces.
MERGED_KEYS = ("env_kwargs", "eval_env_kwargs", "policy_kwargs")
#: Attribute set on every model the zoo trains, saved in its zip: the env id it was trained on.
ENV_ID_ATTRIBUTE = "zoo_env_id"


class ZooError(Exception):
    """Bad input from the user: the commands print the message on one line and exit with status 2."""


@contextmanager
def user_errors() -> Iterator[None]:
    """Turn a :class:`ZooError` into one line on stderr and exit status 2 (no traceback)."""
    try:
        yield
    except ZooError as error:
        print(f"error: {error}", file=sys.stderr)
        sys.exit(2)


# ---------------------------------------------------------------------------------------- registration
def register() -> None:
    """Make ``ppo_advcomm`` known to rl_zoo3: ``ALGOS`` and the Optuna sampler/converter tables.

    rl_zoo3's modules import these dicts by name, so they are updated in place.
    """
    import rl_zoo3
    from rl_zoo3 import hyperparams_opt

    rl_zoo3.ALGOS[ALGO] = MultiAgentPPO
    hyperparams_opt.HYPERPARAMS_SAMPLER[ALGO] = sample_ppo_advcomm_params
    hyperparams_opt.HYPERPARAMS_CONVERTER[ALGO] = convert_ppo_advcomm_params


def with_defaults(argv: list[str], defaults: Mapping[str, str], aliases: Mapping[str, tuple[str, ...]]) -> list[str]:
    """``argv`` with ``flag value`` appended for each default flag that is not given in any spelling."""
    argv = list(argv)
    for flag, value in defaults.items():
        spellings = aliases.get(flag, (flag,))
        given = any(arg == name or arg.startswith(name + "=") for arg in argv for name in spellings)
        if not given:
            argv += [flag, value]
    return argv


# ---------------------------------------------------------------------------------------- phases
def _as_dict(key: str, value: Any) -> dict[str, Any]:
    if value is None:
        return {}
    if isinstance(value, str):  # rl_zoo3 lets policy_kwargs be a Python expression
        value = eval(value)
    if not isinstance(value, Mapping):
        raise ZooError(f"{key} must be a mapping, got {value!r}")
    return dict(value)


def merge_hyperparams(base: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``base`` updated by ``overrides``; the dicts under :data:`MERGED_KEYS` are updated key by key."""
    merged = copy.deepcopy(dict(base))
    for key, value in overrides.items():
        if key in MERGED_KEYS:
            merged[key] = {**_as_dict(key, merged.get(key)), **_as_dict(key, value)}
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
    if path.endswith((".yml", ".yaml")):
        if not os.path.isfile(path):
            raise ZooError(f"--conf-file {path} does not exist")
        with open(path) as file:
            table = yaml.safe_load(file)
    elif path.endswith(".py"):
        namespace: dict[str, Any] = {}
        exec(Path(path).read_text(), namespace)
        table = namespace["hyperparams"]
    else:
        import importlib

        table = importlib.import_module(path).hyperparams
    if not isinstance(table, Mapping):
        raise ZooError(f"--conf-file {path} must map env ids to hyperparameters")
    return dict(table)


def eval_env_kwargs_of(env_kwargs: Mapping[str, Any], *overrides: Mapping[str, Any] | None) -> dict[str, Any]:
    """The evaluation env's settings: the training world, the paper's evaluation rules, then overrides."""
    kwargs = copy.deepcopy({**env_kwargs, **EVALUATION_SETTINGS})
    for override in overrides:
        kwargs.update(copy.deepcopy(dict(override or {})))
    return kwargs


# ---------------------------------------------------------------------------------------- checkpoints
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
        raise ZooError(f"-i {path} is not a readable checkpoint ({type(error).__name__}: {error})") from error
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
        with open(args_file) as file:
            args = yaml.load(file, Loader=yaml.UnsafeLoader)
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
            raise ZooError(
                f"-i {path} was trained on other observations than this run's env "
                f"(checkpoint {data['observation_space']}, env {env.observation_space}); "
                "pass the env kwargs it was trained with"
            )
    return data


# ---------------------------------------------------------------------------------------- per-role returns
def role_returns(returns: np.ndarray, active: np.ndarray, n_self_interested: int) -> dict[str, float]:
    """Each role's mean over its active agents of their episode returns (roles without one left out)."""
    means = role_means(returns, active, n_self_interested)
    return {role: float(means[role]) for role in (COOPERATIVE, SELF_INTERESTED) if not np.isnan(means[role])}


def format_role_returns(values: Mapping[str, float]) -> str:
    return " ".join(f"{role}={value:.2f}" for role, value in values.items())


class RoleReturnPrinter(VecEnvWrapper):
    """Prints each finished episode's per-role return (mean per agent of the role).

    Reads ``episode_agent_returns`` and ``active_agents`` from the info of a finished world
    (``sb3_advcomm.make_vec_env``). With ``show_human`` it displays ``rgb_array`` frames in a
    matplotlib window when rendered in ``"human"`` mode.
    """

    def __init__(self, venv: VecEnv, n_self_interested: int, show_human: bool = False) -> None:
        super().__init__(venv)
        self.n_self_interested = n_self_interested
        self.show_human = show_human
        self.episodes: list[dict[str, float]] = []
        self._image = None

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        for index in np.flatnonzero(dones):
            info = infos[index]
            if "episode_agent_returns" not in info:
                continue
            values = role_returns(info["episode_agent_returns"], info["active_agents"], self.n_self_interested)
            self.episodes.append(values)
            where = f" (env {index})" if self.num_envs > 1 else ""
            length = info.get("episode_length", "?")
            print(
                f"Per-role return (mean per agent){where}: {format_role_returns(values)} (length {length})",
                flush=True,
            )
        return obs, rewards, dones, infos

    def render(self, mode: str | None = None):
        if mode == "human" and self.show_human:
            import matplotlib.pyplot as plt

            frame = self.venv.get_images()[0]
            if self._image is None:
                plt.ion()
                self._image = plt.figure("sb3_advcomm").gca().imshow(frame)
                plt.gca().set_axis_off()
            else:
                self._image.set_data(frame)
            plt.pause(1.0 / 8)
            return None
        return self.venv.render(mode)


def make_test_env_factory(
    original: Callable[..., VecEnv], cli_env_kwargs: Mapping[str, Any] | None
) -> Callable[..., VecEnv]:
    """A replacement for rl_zoo3's ``create_test_env`` that builds our batched env for our ids.

    The env takes the run's evaluation settings (``eval_env_kwargs`` in its ``args.yml``: the
    training world with fixed-length episodes), updated by the command's ``--env-kwargs``, and
    prints per-role returns. Other env ids go to rl_zoo3's own function.
    """

    def create_test_env(env_id: str, n_envs: int = 1, stats_path: str | None = None, seed: int = 0, **kwargs):
        if env_id not in REGISTERED:
            return original(env_id, n_envs=n_envs, stats_path=stats_path, seed=seed, **kwargs)
        given = dict(kwargs.get("env_kwargs") or {})
        env_kwargs = dict(given)
        args_file = Path(stats_path or "") / "args.yml"
        if stats_path is not None and args_file.is_file():
            with open(args_file) as file:
                args = yaml.load(file, Loader=yaml.UnsafeLoader) or {}
            env_kwargs = dict(args.get("eval_env_kwargs") or args.get("env_kwargs") or {})
            if args.get("phase"):
                print(f"Phase: {args['phase']} (trained with --phase {args['phase']})")
        env_kwargs.update(cli_env_kwargs or {})
        render_mode = given.get("render_mode")
        if "render_mode" not in given and kwargs.get("should_render", True):
            render_mode = "human"
        env_kwargs["render_mode"] = "rgb_array" if render_mode in ("human", "rgb_array") else None
        try:
            env = make_vec_env(env_id, n_envs, seed=seed, **env_kwargs)
        except ValueError as error:
            raise ZooError(f"env settings for {env_id}: {error}") from error
        n_si = env.get_attr("n_self_interested")[0]
        return RoleReturnPrinter(env, n_si, show_human=render_mode == "human")

    return create_test_env


def model_path_guard(original: Callable[..., tuple[str, str, str]]) -> Callable[..., tuple[str, str, str]]:
    """rl_zoo3's ``get_model_path`` with its assertion/lookup errors turned into :class:`ZooError`."""

    def get_model_path(*args: Any, **kwargs: Any) -> tuple[str, str, str]:
        try:
            return original(*args, **kwargs)
        except (AssertionError, ValueError) as error:
            raise ZooError(f"{error} (train one with python -m zoo.train, or check -f / --exp-id)") from error

    return get_model_path


# ---------------------------------------------------------------------------------------- tuning
#: Values ``gnn_features`` is tuned over.
GNN_FEATURES = (16, 32, 64, 128)


#: Rollout lengths (``n_steps``) are tuned over ``2**4 .. 2**N_STEPS_POW``.
N_STEPS_POW = 9


def _max_n_steps_pow(n_envs: int, n_timesteps: int | None) -> int:
    """At most :data:`N_STEPS_POW`, and no rollout longer than the trial's budget (but at least 2**4)."""
    if not n_timesteps:
        return N_STEPS_POW
    return int(min(N_STEPS_POW, max(4, np.floor(np.log2(max(1.0, n_timesteps / max(1, n_envs)))))))


def sample_ppo_advcomm_params(
    trial: optuna.Trial, n_actions: int, n_envs: int, additional_args: dict[str, Any]
) -> dict[str, Any]:
    """Sample MultiAgentPPO settings; keeps every architecture kwarg it does not tune.

    ``additional_args`` may hold ``policy_kwargs`` (the yml's, re-added around the tuned ones) and
    ``continue_training`` (phases 2 and 3: the architecture comes from the checkpoint, so
    ``gnn_features`` and ``gnn_taps`` are not tuned and no ``policy_kwargs`` are returned) and
    ``n_timesteps`` (a trial's budget: ``n_steps * n_envs`` is kept within it).
    """
    params: dict[str, Any] = {
        "learning_rate": trial.suggest_float("learning_rate", 1e-5, 3e-3, log=True),
        "one_minus_gamma": trial.suggest_float("one_minus_gamma", 1e-3, 0.2, log=True),
        "one_minus_gae_lambda": trial.suggest_float("one_minus_gae_lambda", 1e-3, 0.2, log=True),
        "clip_range": trial.suggest_categorical("clip_range", [0.1, 0.2, 0.3]),
        "ent_coef": trial.suggest_float("ent_coef", 1e-4, 0.05, log=True),
        "n_epochs": trial.suggest_categorical("n_epochs", [3, 5, 10]),
        "n_steps_pow": trial.suggest_int(
            "n_steps_pow", 4, _max_n_steps_pow(n_envs, additional_args.get("n_timesteps"))
        ),
        "batch_size_pow": trial.suggest_int("batch_size_pow", 5, 11),
    }
    if not additional_args.get("continue_training", False):
        params["gnn_features"] = trial.suggest_categorical("gnn_features", list(GNN_FEATURES))
        # K >= 2: one tap (hop 0 only) would switch communication off, the thing under study.
        params["gnn_taps"] = trial.suggest_int("gnn_taps", 2, 4)
    hyperparams = convert_ppo_advcomm_params(params, additional_args.get("policy_kwargs"))
    # A minibatch larger than the rollout is the whole rollout.
    hyperparams["batch_size"] = min(hyperparams["batch_size"], hyperparams["n_steps"] * max(1, n_envs))
    if additional_args.get("continue_training", False):
        hyperparams.pop("policy_kwargs", None)
    return hyperparams


def convert_ppo_advcomm_params(
    sampled: Mapping[str, Any], policy_kwargs: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Turn sampled values (Optuna's names) into MultiAgentPPO keyword arguments."""
    params = dict(sampled)
    hyperparams: dict[str, Any] = {}
    if "one_minus_gamma" in params:
        hyperparams["gamma"] = 1 - params.pop("one_minus_gamma")
    if "one_minus_gae_lambda" in params:
        hyperparams["gae_lambda"] = 1 - params.pop("one_minus_gae_lambda")
    for name in ("n_steps", "batch_size"):
        if f"{name}_pow" in params:
            hyperparams[name] = 2 ** params.pop(f"{name}_pow")
    architecture = {key: params.pop(key) for key in ("gnn_features", "gnn_taps") if key in params}
    hyperparams.update(params)
    if architecture:
        hyperparams["policy_kwargs"] = {**_as_dict("policy_kwargs", policy_kwargs), **architecture}
    return hyperparams


def learning_role_return(role_means: Mapping[str, float], phase: str) -> float:
    """The tuning objective: the mean per-agent return of the role that learns in ``phase``."""
    role = learning_role(phase)
    if role not in role_means:
        raise ZooError(f"the evaluation has no {role} return (phase {phase}); roles seen: {sorted(role_means)}")
    return float(role_means[role])


__all__ = [
    "ALGO",
    "DEFAULT_CONF_FILE",
    "PHASES",
    "ROLES",
    "RoleReturnPrinter",
    "ZooError",
    "check_checkpoint",
    "convert_ppo_advcomm_params",
    "eval_env_kwargs_of",
    "learning_role_return",
    "merge_hyperparams",
    "register",
    "resolve_phase",
    "role_returns",
    "sample_ppo_advcomm_params",
    "user_errors",
]
