"""How rl_zoo3 comes to run ``ppo_advcomm``: its name, its tables, its defaults on the command line.

rl_zoo3 is used as a library (the maintainers' route in the zoo's ``docs/guide/sbx.md``): the
algorithm goes into ``rl_zoo3.ALGOS`` and the Optuna sampler/converter tables (:func:`register`),
then rl_zoo3's own ``train()`` / ``enjoy()`` / ``record_video`` run on an ``argv`` that names
``--algo ppo_advcomm`` and our hyperparameter file unless the user named others
(:func:`with_defaults`). Nothing in rl_zoo3 is changed but those tables and, per command, the few
module attributes named in ``zoo/train.py``, ``zoo/enjoy.py`` and ``zoo/record_video.py``.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from pathlib import Path

import sb3_advcomm  # noqa: F401  (registers the env ids, which zoo.train checks before rl_zoo3 runs)
from sb3_advcomm.ppo import MultiAgentPPO
from zoo.errors import ZooError
from zoo.tuning import convert_ppo_advcomm_params, sample_ppo_advcomm_params

#: The name of the algorithm in rl_zoo3 (``--algo``).
ALGO = "ppo_advcomm"
#: The hyperparameter file ``zoo.train`` reads unless ``--conf-file`` names another.
DEFAULT_CONF_FILE = str(Path(__file__).resolve().parent.parent / "hyperparams" / f"{ALGO}.yml")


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


__all__ = ["ALGO", "DEFAULT_CONF_FILE", "register", "with_defaults"]


def import_gym_packages(modules: list[str]) -> None:
    """Import rl_zoo3's ``--gym-packages`` modules (e.g. one that registers your own wrapped env)."""
    for module in modules:
        try:
            importlib.import_module(module)
        except ImportError as error:
            raise ZooError(f"--gym-packages {module}: cannot import it ({error})") from error
