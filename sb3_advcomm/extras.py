"""Optional dependencies: each is imported where it is used, and a missing one names the extra to install.

The core package needs only SB3, Gymnasium, torch and numpy; PettingZoo, MPE2 and VMAS come with
``sb3_advcomm[envs]``, rl_zoo3, Optuna and scikit-learn with ``[zoo]``, Ray with ``[grid]``, rliable
with ``[experiments]`` (setup.py).
"""

from __future__ import annotations

import importlib
from types import ModuleType


class MissingExtraError(ModuleNotFoundError):
    """An optional dependency is not installed; the message names the extra that brings it."""


def require(module: str, extra: str, purpose: str) -> ModuleType:
    """Import ``module``, or raise :class:`MissingExtraError` saying that ``purpose`` needs it and
    which extra installs it (``pip install "sb3_advcomm[extra]"``)."""
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as error:
        top = module.split(".")[0]
        if error.name is not None and error.name.split(".")[0] != top:
            raise  # the package is there but one of its own imports failed: show that
        raise MissingExtraError(
            f'{purpose} needs {top}, which is not installed: pip install "sb3_advcomm[{extra}]"', name=top
        ) from error


def require_installed(module: str, extra: str, purpose: str) -> None:
    """Like :func:`require`, without importing ``module`` (for a command that imports it later)."""
    import importlib.util
    import sys

    blocked = module in sys.modules and sys.modules[module] is None  # how Python marks an import as refused
    if blocked or importlib.util.find_spec(module) is None:
        raise MissingExtraError(
            f'{purpose} needs {module}, which is not installed: pip install "sb3_advcomm[{extra}]"', name=module
        )


__all__ = ["MissingExtraError", "require", "require_installed"]
