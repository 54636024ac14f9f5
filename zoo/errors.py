"""Bad input from the user, and how every zoo command reports it: one ``error:`` line, exit status 2.

Functions anywhere in ``zoo/`` raise :class:`ZooError` where the bad value enters; each command's
``main`` runs inside :func:`user_errors`, so a user sees one sentence instead of a traceback.
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager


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


__all__ = ["ZooError", "user_errors"]
