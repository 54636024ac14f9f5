"""Tiny runs shared by tests/test_resume.py and, run as a script, its SIGKILL worker; and
:func:`sigkill_when`, which both SIGKILL tests (library and zoo) kill their subprocess with.

``python tests/resume_worker.py FOLDER SAVE_FREQ`` trains the tiny model with a ``ResumableCheckpoint``
every ``SAVE_FREQ`` env steps into ``FOLDER`` for far longer than any test waits: the test kills it.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch as th

import sb3_advcomm
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.resume import ResumableCheckpoint

ENV_ID = "AdvComm/CoverageMini-v0"
#: An 8x8 world, 1 + 3 agents, 12-step episodes: many episodes, coverage maps, contests and resets.
TINY_TASK: dict[str, Any] = {"world_size": 8, "fov": 4, "comm_range": 4.0, "max_steps": 12}
SMALL_POLICY: dict[str, Any] = dict(
    gnn_features=8, cnn_filters=[(4, 2, 2)], critic_cnn_filters=[(4, 2, 2)], actor_hidden=[8], critic_hidden=[8]
)
#: 2 worlds x 8 steps = 16 env steps per iteration.
SETTINGS: dict[str, Any] = dict(n_steps=8, batch_size=16, n_epochs=2, learning_rate=1e-2, seed=0)


def make_env(n_envs: int = 2, seed: int = 0, **env_kwargs: Any):
    return sb3_advcomm.make_vec_env(ENV_ID, n_envs, seed=seed, **{**TINY_TASK, **env_kwargs})


def make_model(env: Any = None, **kwargs: Any) -> MultiAgentPPO:
    settings = {**SETTINGS, "policy_kwargs": dict(SMALL_POLICY), **kwargs}
    return MultiAgentPPO("AdvCommPolicy", make_env() if env is None else env, **settings)


def sigkill_when(
    process: subprocess.Popen, ready: Callable[[], bool], log: Path, timeout: float = 120, poll: float = 0.01
) -> None:
    """Kill ``process`` with SIGKILL as soon as ``ready()`` is true; fail (showing the end of its
    ``log``) if it ends first or ``timeout`` seconds pass. The process is killed and reaped either way."""
    try:
        deadline = time.monotonic() + timeout
        while not ready():
            assert process.poll() is None, f"the process ended before it was killed:\n{log.read_text()[-3000:]}"
            assert time.monotonic() < deadline, f"not ready to be killed in {timeout} s"
            time.sleep(poll)
    finally:
        os.kill(process.pid, signal.SIGKILL)
        process.wait()
    assert process.returncode == -signal.SIGKILL


def main(argv: list[str]) -> None:
    folder, save_freq = argv
    th.set_num_threads(1)
    make_model().learn(10**7, callback=ResumableCheckpoint(int(save_freq), folder))


if __name__ == "__main__":
    main(sys.argv[1:])
