"""``python -m zoo.enjoy``: rl_zoo3's enjoy command for ``ppo_advcomm``, printing per-role returns.

Every rl_zoo3 enjoy flag works (``--algo`` defaults to ``ppo_advcomm``, ``-f`` to ``logs``). The
model runs in the phase it was saved in, on the run's evaluation env settings (``eval_env_kwargs``
in its ``args.yml``: the training world with fixed-length episodes), updated by ``--env-kwargs``.
Each finished episode prints ``Per-role return (mean per agent): cooperative=... self_interested=...``.
"""

from __future__ import annotations

import argparse
import sys

from zoo.errors import user_errors
from zoo.playback import make_test_env_factory, model_path_guard
from zoo.registration import ALGO, register, with_defaults


def cli_env_kwargs(argv: list[str]) -> dict | None:
    """The command's own ``--env-kwargs`` (parsed as rl_zoo3 parses them)."""
    from rl_zoo3.utils import StoreDict

    parser = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    parser.add_argument("--env-kwargs", type=str, nargs="+", action=StoreDict)
    known, _ = parser.parse_known_args(argv)
    return known.env_kwargs


def main(argv: list[str] | None = None) -> None:
    argv = list(sys.argv[1:] if argv is None else argv)
    with user_errors():
        argv = with_defaults(argv, {"--algo": ALGO, "-f": "logs"}, {"-f": ("-f", "--folder")})
        register()
        import rl_zoo3.enjoy

        rl_zoo3.enjoy.create_test_env = make_test_env_factory(rl_zoo3.enjoy.create_test_env, cli_env_kwargs(argv))
        rl_zoo3.enjoy.get_model_path = model_path_guard(rl_zoo3.enjoy.get_model_path)
        sys.argv = ["python -m zoo.enjoy", *argv]
        rl_zoo3.enjoy.enjoy()


if __name__ == "__main__":
    main()
