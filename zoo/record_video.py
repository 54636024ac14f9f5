"""``python -m zoo.record_video``: rl_zoo3's record_video for ``ppo_advcomm`` (an MP4 of a rollout).

Every rl_zoo3 record_video flag works (``--algo`` defaults to ``ppo_advcomm``, ``-f`` to ``logs``;
``-o DIR`` is the output folder, default ``<run>/videos``). Frames are the env's ``rgb_array``
renders; the env takes the run's evaluation settings from its ``args.yml``, updated by
``--env-kwargs``. rl_zoo3's record_video is a ``__main__`` script, so it runs through ``runpy``.
"""

from __future__ import annotations

import runpy
import sys

from zoo.enjoy import cli_env_kwargs
from zoo.errors import user_errors
from zoo.playback import make_test_env_factory, model_path_guard
from zoo.registration import ALGO, register, with_defaults


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    with user_errors():
        argv = with_defaults(argv, {"--algo": ALGO, "-f": "logs"}, {"-f": ("-f", "--folder")})
        register()
        import rl_zoo3.utils

        # record_video imports these from rl_zoo3.utils when it runs.
        rl_zoo3.utils.create_test_env = make_test_env_factory(rl_zoo3.utils.create_test_env, cli_env_kwargs(argv))
        rl_zoo3.utils.get_model_path = model_path_guard(rl_zoo3.utils.get_model_path)
        sys.argv = ["python -m zoo.record_video", *argv]
        runpy.run_module("rl_zoo3.record_video", run_name="__main__", alter_sys=True)


if __name__ == "__main__":
    main()
