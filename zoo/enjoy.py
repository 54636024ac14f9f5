"""``python -m zoo.enjoy``: rl_zoo3's enjoy command for ``ppo_advcomm``, printing per-role returns.

Every rl_zoo3 enjoy flag works (``--algo`` defaults to ``ppo_advcomm``, ``-f`` to ``logs``;
``--gym-packages MODULE`` imports the module that registers your own env first). The model runs in
the phase it was saved in, on the run's evaluation env settings (``eval_env_kwargs`` in its
``args.yml``: the training world with fixed-length episodes), updated by ``--env-kwargs``.

Unlike rl_zoo3's enjoy, actions are sampled by default, as ``zoo.evaluate`` and the training-time
evaluation sample them (a young team's greedy policy often stands still and scores 0 where its
sampled one scores well): ``--deterministic`` plays greedily (``--stochastic`` is accepted, and is
the default). The first line says which. Without a display (or with a matplotlib backend that
cannot open a window) it plays as with ``--no-render`` and says so in one line; so does an env that
cannot render (a PettingZoo env without ``rgb_array``). Each finished episode prints
``Per-role return (mean per agent): cooperative=... self_interested=... (length T)``, and the end a
line with the mean over the finished episodes. The model is checked before it is played (zoo/playback.py).
"""

from __future__ import annotations

import sys

from zoo.errors import user_errors
from zoo.playback import RoleReturnPrinter, make_test_env_factory, no_display_reason, prepare, rendering_off, replaced
from zoo.registration import register

EXTRA_HELP = """zoo.enjoy adds to / changes in rl_zoo3's enjoy flags (below):
  --gym-packages MODULE [MODULE ...]
                        modules imported first (e.g. one registering your own wrapped env)
  --deterministic       greedy actions (default: sampled, as zoo.evaluate; --stochastic is accepted)
  --algo defaults to ppo_advcomm, -f to logs; without a display it plays as with --no-render
"""


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    with user_errors():
        playback = prepare(argv, "zoo.enjoy")
        if playback.help:
            print(EXTRA_HELP)
        else:
            playback.print_header()
            reason = no_display_reason() if playback.render else None
            if reason is not None:
                print(rendering_off(reason))
                playback.render = False
                playback.argv.append("--no-render")
        register()
        import rl_zoo3.enjoy

        printers: list[RoleReturnPrinter] = []
        found = (playback.name_prefix, playback.model_path, playback.log_path)
        factory = make_test_env_factory(rl_zoo3.enjoy.create_test_env, playback, printers)
        saved_argv = list(sys.argv)
        with replaced(rl_zoo3.enjoy, create_test_env=factory, get_model_path=lambda *args, **kwargs: found):
            sys.argv = ["python -m zoo.enjoy", *playback.argv]
            try:
                rl_zoo3.enjoy.enjoy()
            finally:
                sys.argv = saved_argv
        for printer in printers:
            print(printer.summary())


if __name__ == "__main__":
    main()
