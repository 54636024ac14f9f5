"""Frames show the world; the demo writes one GIF per task and prints the groups' returns."""

import gymnasium as gym
import numpy as np
from PIL import Image

from sb3_advcomm import demo
from sb3_advcomm.envs.render import OBSTACLE, SELF_INTERESTED, TEAM


def test_rgb_array_frame_shows_obstacles_agents_and_roles():
    env = gym.make("AdvComm/PathPlanning-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (12 * 16, 12 * 16, 3) and frame.dtype == np.uint8
    core = env.unwrapped.core
    r, c = core.positions[0, 0] * 16 + 8
    assert np.array_equal(frame[r, c], SELF_INTERESTED)
    r, c = core.positions[0, 1] * 16 + 8
    assert np.array_equal(frame[r, c], TEAM)
    assert np.array_equal(frame[1 * 16 + 8, 1 * 16 + 8], OBSTACLE)  # a shelf cell


def test_demo_prints_returns_and_writes_gifs(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(demo, "EVALUATION", {**demo.EVALUATION, "max_steps": 6})
    demo.main(["--out", str(tmp_path)])
    printed = capsys.readouterr().out
    for task in ("coverage", "split_coverage", "path_planning", "split_non_shared"):
        assert task in printed
        with Image.open(tmp_path / f"{task}.gif") as gif:
            assert gif.n_frames >= 2
