"""Fixtures shared by the test files."""

from __future__ import annotations

import pytest
import torch as th


def pytest_addoption(parser: pytest.Parser) -> None:
    parser.addoption(
        "--all-shipped",
        action="store_true",
        help="re-evaluate every shipped attack run (make test-shipped), not one per defence",
    )


@pytest.fixture
def one_thread():
    """Run the test on one torch thread (tiny networks: fastest, and immune to a busy machine)."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)
