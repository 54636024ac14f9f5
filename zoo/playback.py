"""Playing a saved model for a user to watch: what ``zoo.enjoy`` and ``zoo.record_video`` put into rl_zoo3.

Both commands run rl_zoo3's own loop; this module holds the two functions they replace in it. Its
``create_test_env`` becomes :func:`make_test_env_factory`'s: our batched env on the run's
evaluation settings, wrapped in :class:`RoleReturnPrinter` so that each finished episode prints
each role's return. Its ``get_model_path`` becomes :func:`model_path_guard`'s, which turns a failed
lookup into a one-line :class:`ZooError`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from stable_baselines3.common.vec_env import VecEnv, VecEnvWrapper

from sb3_advcomm.envs.vec_env import is_grid_task, is_joint_env_id, make_vec_env
from sb3_advcomm.roles import COOPERATIVE, SELF_INTERESTED, role_means
from zoo.errors import ZooError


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
        if not is_joint_env_id(env_id):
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
        if is_grid_task(env_id):  # a wrapped env renders as its own library does, or not at all
            env_kwargs["render_mode"] = "rgb_array" if render_mode in ("human", "rgb_array") else None
        else:
            render_mode = None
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


__all__ = ["RoleReturnPrinter", "format_role_returns", "make_test_env_factory", "model_path_guard", "role_returns"]
