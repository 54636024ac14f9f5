"""Playing a saved model for a user to watch: what ``zoo.enjoy`` and ``zoo.record_video`` share.

Both commands check their input here first (:func:`prepare`): the flags, the env id (after
importing ``--gym-packages``), the model that ``-f`` / ``--exp-id`` / ``--load-best`` /
``--load-checkpoint`` pick (a readable ppo_advcomm zip, trained on ``--env``), whether actions are
sampled (the default, as ``zoo.evaluate``) or greedy (``--deterministic``), and whether there is a
display to show frames on. Then rl_zoo3's own loop runs with two of its functions replaced: its
``create_test_env`` becomes :func:`make_test_env_factory`'s (our batched env on the run's
evaluation settings, checked against the model before the model is loaded, giving frames where the
env can render, wrapped in :class:`RoleReturnPrinter`, which prints each finished episode's
per-role return), and its ``get_model_path`` returns the model :func:`prepare` checked.
:func:`record_gif` is ``zoo.record_video --gif``'s own loop. Every bad input is one
:class:`ZooError` line before anything is written.
"""

from __future__ import annotations

import argparse
import contextlib
import difflib
import io
import os
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecEnvWrapper

from sb3_advcomm.envs.vec_env import is_grid_task, is_joint_env_id, make_vec_env
from sb3_advcomm.roles import COOPERATIVE, SELF_INTERESTED, role_means
from zoo.errors import ZooError
from zoo.registration import ALGO, import_gym_packages, with_defaults
from zoo.runs import run_folder

#: The line each command prints first: how actions are chosen.
ACTIONS_SAMPLED = "Actions: sampled (as zoo.evaluate; --deterministic for greedy)"
ACTIONS_GREEDY = "Actions: greedy (--deterministic; zoo.evaluate samples unless --deterministic too)"
#: matplotlib backends that cannot open a window.
NON_INTERACTIVE_BACKENDS = ("agg", "cairo", "pdf", "pgf", "ps", "svg", "template")
#: What rl_zoo3's enjoy / record_video pass to ``load`` (schedules are not needed to act).
CUSTOM_OBJECTS: dict[str, Any] = {"learning_rate": 0.0, "lr_schedule": lambda _: 0.0, "clip_range": lambda _: 0.0}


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
    matplotlib window when rendered in ``"human"`` mode; without it, ``"human"`` renders nothing.
    ``episode_steps`` (the episodes' length where the env has one) goes into :meth:`summary`.
    A frame the env fails to render is a :class:`ZooError` naming ``env_id``.
    """

    def __init__(
        self,
        venv: VecEnv,
        n_self_interested: int,
        show_human: bool = False,
        env_id: str = "the env",
        episode_steps: int | None = None,
    ) -> None:
        super().__init__(venv)
        self.n_self_interested = n_self_interested
        self.show_human = show_human
        self.env_id = env_id
        self.episode_steps = episode_steps
        self.episodes: list[dict[str, float]] = []
        self.steps = 0
        self._image = None

    def reset(self):
        return self.venv.reset()

    def step_wait(self):
        obs, rewards, dones, infos = self.venv.step_wait()
        self.steps += 1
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

    def summary(self) -> str:
        """One line: the mean over the finished episodes of each role's return, or why there is none."""
        if not self.episodes:
            length = f" (episodes here last {self.episode_steps} steps)" if self.episode_steps else ""
            return f"No episode finished in {self.steps} steps{length}: pass a larger -n to see returns"
        means = {}
        for role in (COOPERATIVE, SELF_INTERESTED):
            values = [episode[role] for episode in self.episodes if role in episode]
            if values:
                means[role] = float(np.mean(values))
        episodes = f"{len(self.episodes)} episode{'s' if len(self.episodes) > 1 else ''}"
        return f"Mean over {episodes}, per-role return (mean per agent): {format_role_returns(means)}"

    def render(self, mode: str | None = None):
        with render_errors(self.env_id):
            if mode == "human":
                if self.show_human:
                    self._show(self.venv.get_images()[0])
                return None
            return self.venv.render(mode)

    def get_images(self) -> Sequence[np.ndarray | None]:
        with render_errors(self.env_id):
            return self.venv.get_images()

    def _show(self, frame: np.ndarray) -> None:
        import matplotlib.pyplot as plt

        if self._image is None:
            plt.ion()
            self._image = plt.figure("sb3_advcomm").gca().imshow(frame)
            plt.gca().set_axis_off()
        else:
            self._image.set_data(frame)
        plt.pause(1.0 / 8)


@contextmanager
def render_errors(env_id: str) -> Iterator[None]:
    """A frame that fails (a missing display library, say) is one line, not a traceback."""
    try:
        yield
    except ZooError:
        raise
    except Exception as error:
        first = (str(error).strip().splitlines() or [""])[0]
        raise ZooError(
            f"{env_id} cannot render rgb_array frames on this machine ({type(error).__name__}: {first})"
        ) from error


def no_display_reason() -> str | None:
    """Why a matplotlib window cannot open here (None: it can, as far as one can tell without opening one)."""
    import matplotlib

    try:
        backend = matplotlib.get_backend(auto_select=False)  # matplotlib >= 3.10; None: not chosen yet
    except TypeError:
        backend = os.environ.get("MPLBACKEND") or None
    if backend and backend.lower().removeprefix("module://") in NON_INTERACTIVE_BACKENDS:
        return f"matplotlib's backend is {backend}, which cannot open a window"
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return "no display: DISPLAY is not set"
    return None


# ---------------------------------------------------------------------------------------- the command line
@dataclass
class Playback:
    """What :func:`prepare` found: the checked model, the env and how to play it."""

    command: str
    env_id: str
    #: The argv left for rl_zoo3 (our flags removed, ``--algo``, ``-f`` and the action flag added).
    argv: list[str]
    name_prefix: str
    model_path: str
    log_path: str
    #: ``<run>/<env>``, where ``args.yml`` is (None where the run has none).
    stats_path: str | None
    deterministic: bool
    n_timesteps: int
    n_envs: int
    seed: int
    #: Show / record frames (zoo.enjoy: off with --no-render or without a display).
    render: bool
    #: The command's own ``--env-kwargs``.
    env_kwargs: dict[str, Any]
    #: The zip's saved data (spaces, policy class, ...), read by :func:`check_model`.
    saved: dict[str, Any] | None = None
    #: What rl_zoo3's model lookup printed ("Loading latest experiment, id=N").
    lookup_output: str = ""
    output_folder: str | None = None
    gif: bool = False
    help: bool = False

    def print_header(self) -> None:
        """The Actions line first, then what the model lookup printed."""
        print(ACTIONS_GREEDY if self.deterministic else ACTIONS_SAMPLED)
        print(self.lookup_output, end="")


def _integer(flag: str, value: str, least: int | None = None) -> int:
    try:
        number = int(value)
    except ValueError:
        number = None
    if number is None or (least is not None and number < least):
        bound = f" >= {least}" if least is not None else ""
        raise ZooError(f"{flag} takes an integer{bound}, got {value!r}")
    return number


def _peek(argv: list[str]) -> argparse.Namespace:
    """rl_zoo3's flags that the checks read (as strings: :func:`prepare` says what is wrong with them)."""
    peek = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    peek.add_argument("--env", default=None)
    peek.add_argument("-f", "--folder", default="logs")
    peek.add_argument("--algo", default=ALGO)
    peek.add_argument("-n", "--n-timesteps", default="1000")
    peek.add_argument("--n-envs", default="1")
    peek.add_argument("--exp-id", default="0")
    peek.add_argument("--seed", default="0")
    peek.add_argument("--no-render", action="store_true")
    peek.add_argument("--load-best", action="store_true")
    peek.add_argument("--load-checkpoint", default=None)
    peek.add_argument("--load-last-checkpoint", action="store_true")
    peek.add_argument("--env-kwargs", nargs="+", default=[])
    peek.add_argument("-o", "--output-folder", default=None)
    peek.add_argument("-h", "--help", action="store_true")
    seen, _ = peek.parse_known_args(argv)
    return seen


def _env_kwargs(items: list[str]) -> dict[str, Any]:
    """``--env-kwargs KEY:VALUE ...`` as rl_zoo3 reads them (checked first: a bad item is one line)."""
    from rl_zoo3.utils import StoreDict

    from zoo.train import check_key_values

    if not items:
        return {}
    check_key_values("--env-kwargs", items)
    parser = argparse.ArgumentParser(add_help=False)
    parser.add_argument("--env-kwargs", nargs="+", action=StoreDict)
    return dict(parser.parse_args(["--env-kwargs", *items]).env_kwargs)


def _check_env_id(env_id: str | None, command: str) -> str:
    import gymnasium as gym

    if env_id is None:
        raise ZooError(f"--env is required, e.g. python -m {command} --env AdvComm/Coverage-v0 -f logs")
    if env_id not in gym.registry:
        close = difflib.get_close_matches(env_id, list(gym.registry), n=1)
        hint = f"; did you mean {close[0]}?" if close else ""
        raise ZooError(f"--env {env_id} is not a registered env id{hint} (--gym-packages MODULE imports your own)")
    if not is_joint_env_id(env_id):
        raise ZooError(
            f"--env {env_id} is not an sb3_advcomm env (a grid task or one registered with "
            f"sb3_advcomm.wrappers.register_joint_env): use python -m rl_zoo3.{command[4:]} for other algorithms' envs"
        )
    return env_id


def find_model(seen: argparse.Namespace, env_id: str) -> tuple[str, str, str]:
    """rl_zoo3's ``(name_prefix, model_path, log_path)`` for the flags, a lookup failure as a :class:`ZooError`."""
    from huggingface_sb3 import EnvironmentName
    from rl_zoo3.utils import get_model_path

    exp_id = _integer("--exp-id", seen.exp_id)
    if exp_id >= 0:  # (-1: rl_zoo3's "no exp folder") the zoo's message: which runs the folder does hold
        run_folder(seen.folder, env_id, exp_id)
    checkpoint = None if seen.load_checkpoint is None else str(_integer("--load-checkpoint", seen.load_checkpoint))
    lookup = model_path_guard(get_model_path)
    return lookup(
        exp_id, seen.folder, ALGO, EnvironmentName(env_id), seen.load_best, checkpoint, seen.load_last_checkpoint
    )


def _without_flag(error: ZooError) -> ZooError:
    """``zoo.checkpoints``' messages name ``-i`` (zoo.train's flag); here the path comes from ``-f``/``--exp-id``."""
    text = str(error)
    return ZooError(text.removeprefix("-i ")) if text.startswith("-i ") else error


def check_model(model_path: str, env_id: str) -> dict[str, Any]:
    """The zip's saved data: a readable ppo_advcomm checkpoint trained on ``env_id`` (else a :class:`ZooError`)."""
    from zoo.checkpoints import checkpoint_env_id, read_checkpoint

    try:
        data = read_checkpoint(model_path)
    except ZooError as error:
        raise _without_flag(error) from error
    trained_on = checkpoint_env_id(model_path, data)
    if trained_on is not None and trained_on != env_id:
        raise ZooError(
            f"{model_path} was trained on {trained_on}, not on --env {env_id} (play it with --env {trained_on})"
        )
    return data


def check_model_fits(model_path: str, data: Mapping[str, Any], env: VecEnv, cli_env_kwargs: Mapping[str, Any]) -> None:
    """The model's agent count and spaces are the env's (SB3 would fail deep inside ``predict`` otherwise)."""
    from sb3_advcomm.ppo import check_env_fits

    try:
        check_env_fits(data["observation_space"], data["action_space"], env)
    except ValueError as error:
        if cli_env_kwargs:
            given = " ".join(f"{key}:{value!r}" for key, value in cli_env_kwargs.items())
            raise ZooError(
                f"{model_path} does not fit the env that the run's settings and --env-kwargs {given} make "
                f"({error}); drop --env-kwargs or give the settings it was trained with"
            ) from error
        raise ZooError(f"{model_path} does not fit the env of the run's own settings ({error})") from error


def prepare(argv: list[str], command: str, gif_flag: bool = False) -> Playback:
    """Check ``argv`` of ``python -m <command>`` and the model it picks; the rest of ``argv`` goes to rl_zoo3.

    Takes ``--gym-packages`` (imported first), ``--deterministic`` / ``--stochastic`` (sampled by
    default) and, with ``gif_flag``, ``--gif`` off the argv.
    """
    own = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    own.add_argument("--gym-packages", nargs="+", default=[])
    own.add_argument("--deterministic", action="store_true")
    own.add_argument("--stochastic", action="store_true")
    if gif_flag:
        own.add_argument("--gif", action="store_true")
    known, rest = own.parse_known_args(argv)
    gif = bool(getattr(known, "gif", False))
    seen = _peek(rest)
    rest = with_defaults(rest, {"--algo": ALGO, "-f": "logs"}, {"-f": ("-f", "--folder")})
    if seen.help:
        return Playback(command, "", rest, "", "", "", None, False, 0, 1, 0, False, {}, help=True)
    if seen.algo != ALGO:
        raise ZooError(f"{command} plays --algo {ALGO} models; use python -m rl_zoo3.{command[4:]} for {seen.algo!r}")
    if known.deterministic and known.stochastic:
        raise ZooError("--deterministic and --stochastic contradict each other: give one (sampled is the default)")
    n_timesteps = _integer("-n", seen.n_timesteps, least=1)
    n_envs = _integer("--n-envs", seen.n_envs, least=1)
    seed = _integer("--seed", seen.seed)
    import_gym_packages(known.gym_packages)  # e.g. the module that registers your own wrapped env
    env_id = _check_env_id(seen.env, command)
    env_kwargs = _env_kwargs(seen.env_kwargs)
    with contextlib.redirect_stdout(io.StringIO()) as lookup_output:  # printed after the Actions line
        name_prefix, model_path, log_path = find_model(seen, env_id)
    saved = check_model(model_path, env_id)
    stats_path = os.path.join(log_path, env_id.replace("/", "-"))
    rest.append("--deterministic" if known.deterministic else "--stochastic")
    return Playback(
        command=command,
        env_id=env_id,
        argv=rest,
        name_prefix=name_prefix,
        model_path=model_path,
        log_path=log_path,
        stats_path=stats_path if os.path.isdir(stats_path) else None,
        deterministic=known.deterministic,
        n_timesteps=n_timesteps,
        n_envs=n_envs,
        seed=seed,
        render=not seen.no_render,
        env_kwargs=env_kwargs,
        saved=saved,
        lookup_output=lookup_output.getvalue(),
        output_folder=seen.output_folder,
        gif=gif,
    )


# ---------------------------------------------------------------------------------------- the env
def _pettingzoo_render_modes(env: VecEnv) -> list[str] | None:
    """The render modes the PettingZoo env under a ``DummyVecEnv`` of ``JointAgentEnv`` s lists (None: not one)."""
    inner = env
    while isinstance(inner, VecEnvWrapper):
        inner = inner.venv
    if not isinstance(inner, DummyVecEnv):
        return None
    wrapped = getattr(inner.envs[0], "env", None)
    if wrapped is None or not hasattr(wrapped, "possible_agents"):
        return None
    return list((getattr(wrapped, "metadata", None) or {}).get("render_modes", []))


def _with_frames(env_id: str, env: VecEnv, build: Callable[..., VecEnv]) -> tuple[VecEnv, str | None]:
    """A wrapped env that gives ``rgb_array`` frames (rebuilt with ``render_mode="rgb_array"`` where its
    PettingZoo env lists that mode), or the env as it is and why it cannot."""
    modes = _pettingzoo_render_modes(env)
    if modes is not None:
        if env.render_mode == "rgb_array":
            return env, None
        if "rgb_array" in modes:
            env.close()
            return build(render_mode="rgb_array"), None
        return env, f"{env_id} cannot render: its PettingZoo env lists render_modes {modes}, no 'rgb_array'"
    if env.render_mode != "rgb_array":
        return env, f"{env_id} cannot render: its env has render_mode {env.render_mode!r}, not 'rgb_array'"
    try:  # a batched env of its own (VMAS): one frame now, before anything is written
        with render_errors(env_id):
            env.get_images()
    except ZooError as error:
        return env, str(error)
    return env, None


def rendering_off(reason: str) -> str:
    """The one-line note of a command that plays without frames."""
    return f"Rendering: off ({reason}): per-episode returns only, as with --no-render"


def _episode_steps(env: VecEnv) -> int | None:
    try:
        return getattr(env.get_attr("config", indices=[0])[0], "max_steps", None)
    except Exception:  # an env of one's own without a config: the summary just says less
        return None


def make_test_env_factory(
    original: Callable[..., VecEnv],
    playback: Playback,
    printers: list[RoleReturnPrinter] | None = None,
    record: bool = False,
) -> Callable[..., VecEnv]:
    """A replacement for rl_zoo3's ``create_test_env`` that builds our batched env for our ids.

    The env takes the run's evaluation settings (``eval_env_kwargs`` in its ``args.yml``: the
    training world with fixed-length episodes), updated by the command's ``--env-kwargs``; the model
    must fit it. It gives ``rgb_array`` frames when ``record`` (else a :class:`ZooError` if it cannot)
    or when ``playback.render`` (else a one-line note, and no window). The env prints per-role returns
    and is appended to ``printers``. Other env ids go to rl_zoo3's own function.
    """

    def create_test_env(env_id: str, n_envs: int = 1, stats_path: str | None = None, seed: int = 0, **kwargs):
        if not is_joint_env_id(env_id):
            return original(env_id, n_envs=n_envs, stats_path=stats_path, seed=seed, **kwargs)
        env_kwargs: dict[str, Any] = {}
        args_file = Path(stats_path or "") / "args.yml"
        if stats_path is not None and args_file.is_file():
            with open(args_file) as file:
                args = yaml.load(file, Loader=yaml.UnsafeLoader) or {}
            env_kwargs = dict(args.get("eval_env_kwargs") or args.get("env_kwargs") or {})
            if args.get("phase"):
                print(f"Phase: {args['phase']} (trained with --phase {args['phase']})")
        cli = {key: value for key, value in playback.env_kwargs.items() if key != "render_mode"}
        env_kwargs.update(cli)
        env_kwargs.pop("render_mode", None)  # frames or not is decided here
        frames = record or playback.render

        def build(**extra: Any) -> VecEnv:
            try:
                return make_vec_env(env_id, n_envs, seed=seed, **env_kwargs, **extra)
            except (ValueError, TypeError) as error:
                raise ZooError(f"env settings for {env_id}: {error}") from error

        cannot = None
        if is_grid_task(env_id):
            env = build(render_mode="rgb_array" if frames else None)
        else:
            env = build()
            if frames:
                env, cannot = _with_frames(env_id, env, build)
        if cannot is not None and record:
            env.close()
            raise ZooError(f"{cannot}, so there are no frames to record; watch it with python -m zoo.enjoy --no-render")
        check_model_fits(playback.model_path, playback.saved or {}, env, cli)
        if cannot is not None:
            print(rendering_off(cannot))
        n_si = env.get_attr("n_self_interested")[0]
        show = frames and cannot is None and not record
        printer = RoleReturnPrinter(env, n_si, show_human=show, env_id=env_id, episode_steps=_episode_steps(env))
        if printers is not None:
            printers.append(printer)
        return printer

    return create_test_env


def model_path_guard(original: Callable[..., tuple[str, str, str]]) -> Callable[..., tuple[str, str, str]]:
    """rl_zoo3's ``get_model_path`` with its assertion/lookup errors turned into :class:`ZooError`."""

    def get_model_path(*args: Any, **kwargs: Any) -> tuple[str, str, str]:
        try:
            return original(*args, **kwargs)
        except (AssertionError, ValueError) as error:
            raise ZooError(f"{error} (train one with python -m zoo.train, or check -f / --exp-id)") from error

    return get_model_path


@contextmanager
def replaced(module: Any, **values: Any) -> Iterator[None]:
    """Set attributes of an rl_zoo3 module for the command's run and put the originals back after."""
    saved = {name: getattr(module, name) for name in values}
    for name, value in values.items():
        setattr(module, name, value)
    try:
        yield
    finally:
        for name, value in saved.items():
            setattr(module, name, value)


def record_gif(playback: Playback, printers: list[RoleReturnPrinter] | None = None) -> Path:
    """``-n`` steps of the model as ``<out>/<name_prefix>-step-0-to-step-<n>.gif``: the frame after reset
    and one after each step (``n + 1``, as rl_zoo3's mp4; the GIF writer merges identical neighbours
    into one longer frame), written with ``sb3_advcomm.demo.save_gif``. Returns its path."""
    from rl_zoo3.utils import create_test_env
    from stable_baselines3.common.utils import set_random_seed

    from sb3_advcomm.demo import save_gif
    from sb3_advcomm.ppo import MultiAgentPPO

    set_random_seed(playback.seed)
    factory = make_test_env_factory(create_test_env, playback, printers, record=True)
    env = factory(playback.env_id, n_envs=playback.n_envs, stats_path=playback.stats_path, seed=playback.seed)
    model = MultiAgentPPO.load(playback.model_path, env=env, custom_objects=CUSTOM_OBJECTS, seed=playback.seed)
    obs = env.reset()
    frames = [env.render()]
    for _ in range(playback.n_timesteps):
        action, _ = model.predict(obs, deterministic=playback.deterministic)
        obs, _, _, _ = env.step(action)
        frames.append(env.render())
    env.close()
    if any(not isinstance(frame, np.ndarray) for frame in frames):
        raise ZooError(f"{playback.env_id} gave no rgb_array frame to record")
    folder = Path(playback.output_folder or os.path.join(playback.log_path, "videos"))
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{playback.name_prefix}-step-0-to-step-{playback.n_timesteps}.gif"
    save_gif(frames, path)
    print(f"Saving GIF to {path} ({len(frames)} frames)")
    return path


__all__ = [
    "ACTIONS_GREEDY",
    "ACTIONS_SAMPLED",
    "Playback",
    "RoleReturnPrinter",
    "check_model",
    "check_model_fits",
    "format_role_returns",
    "make_test_env_factory",
    "model_path_guard",
    "no_display_reason",
    "prepare",
    "record_gif",
    "replaced",
    "role_returns",
]
