"""``python -m zoo.record_video``: rl_zoo3's record_video for ``ppo_advcomm`` (an MP4, or a GIF, of a rollout).

Every rl_zoo3 record_video flag works (``--algo`` defaults to ``ppo_advcomm``, ``-f`` to ``logs``;
``-o DIR`` is the output folder, default ``<run>/videos``), and the zoo's others take
``--gym-packages MODULE`` (imported first, so that your own env id is known; rl_zoo3's
record_video has no such flag, so it is taken off the command line here). Frames are the env's
``rgb_array`` renders: the grid tasks, MPE2 and VMAS have them; an env that has none (a PettingZoo
env whose ``render_modes`` lack ``rgb_array``) is a one-line error. The env takes the run's
evaluation settings from its ``args.yml``, updated by ``--env-kwargs``. Actions are sampled unless
``--deterministic``, as in ``zoo.enjoy`` and ``zoo.evaluate``. The model is checked first
(zoo/playback.py).

The MP4 is rl_zoo3's own (its ``VecVideoRecorder``, through ``runpy``: rl_zoo3's record_video is a
``__main__`` script). ``--gif`` writes ``DIR/<name>-step-0-to-step-<n>.gif`` instead, the same
rollout (the frame after reset and one per step) written by ``sb3_advcomm.demo.save_gif``. It is a
flag here rather than a ``zoo.record`` verb because it is the same command with another container:
the same model lookup (``--exp-id``, ``--load-best``, ``--load-checkpoint``), the same ``-n``, ``-o``
and env flags, the same name; a second verb would repeat all of them and leave users to guess which
one to reach for.
"""

from __future__ import annotations

import importlib.util
import runpy
import sys

from zoo.errors import ZooError, user_errors
from zoo.playback import RoleReturnPrinter, make_test_env_factory, prepare, record_gif, replaced
from zoo.registration import register

EXTRA_HELP = """zoo.record_video adds to / changes in rl_zoo3's record_video flags (below):
  --gif                 write <out>/<name>-step-0-to-step-<n>.gif instead of the mp4
  --gym-packages MODULE [MODULE ...]
                        modules imported first (e.g. one registering your own wrapped env)
  --deterministic       greedy actions (default: sampled, as zoo.evaluate; --stochastic is accepted)
  --algo defaults to ppo_advcomm, -f to logs
"""


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    with user_errors():
        playback = prepare(argv, "zoo.record_video", gif_flag=True)
        if playback.help:
            print(EXTRA_HELP)
        else:
            playback.print_header()
        register()
        printers: list[RoleReturnPrinter] = []
        if playback.gif and not playback.help:
            record_gif(playback, printers)
        else:
            if importlib.util.find_spec("moviepy") is None:  # VecVideoRecorder would fail after the model loads
                raise ZooError("the mp4 needs moviepy (pip install moviepy); --gif needs only Pillow")
            import rl_zoo3.utils

            found = (playback.name_prefix, playback.model_path, playback.log_path)
            factory = make_test_env_factory(rl_zoo3.utils.create_test_env, playback, printers, record=True)
            saved_argv = list(sys.argv)
            # record_video imports these from rl_zoo3.utils when it runs.
            with replaced(rl_zoo3.utils, create_test_env=factory, get_model_path=lambda *args, **kwargs: found):
                sys.argv = ["python -m zoo.record_video", *playback.argv]
                try:
                    runpy.run_module("rl_zoo3.record_video", run_name="__main__", alter_sys=True)
                finally:
                    sys.argv = saved_argv
        for printer in printers:
            print(printer.summary())


if __name__ == "__main__":
    main()
