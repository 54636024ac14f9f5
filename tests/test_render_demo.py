"""Frames show the world; the demo writes one GIF per task and prints the groups' returns."""

import gymnasium as gym
import numpy as np
from PIL import Image

from sb3_advcomm import demo
from sb3_advcomm.baselines import heuristic_for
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


def test_demo_trains_evaluates_and_writes_its_files(tmp_path, capsys):
    demo.main(["--out", str(tmp_path), "--timesteps", "1024", "--episodes", "2", "--no-progress"])
    printed = capsys.readouterr().out
    for condition in ("comms_on", "comms_off", "heuristic"):
        assert f"| {condition} | cooperative |" in printed
    for name in ("evaluation.csv", "evaluation.md", "evaluation.png", "team.gif", "model.zip"):
        assert (tmp_path / name).stat().st_size > 0
    rows = (tmp_path / "evaluation.csv").read_text().splitlines()
    assert rows[0] == "condition,group,mean,std,n_episodes" and len(rows) == 4
    with Image.open(tmp_path / "team.gif") as gif:
        assert gif.n_frames >= 2
        assert gif.size[0] >= demo.GIF_WIDTH  # a size one can watch, not 8 pixels per cell


def test_baseline_gifs_for_every_task(tmp_path):
    for task in ("coverage", "split_coverage", "path_planning", "split_non_shared"):
        returns = demo.record_episode(heuristic_for(task, 0), task, {"max_steps": 6}, 0, tmp_path / f"{task}.gif")
        assert returns.shape[0] >= 6 and returns.min() >= 0
        with Image.open(tmp_path / f"{task}.gif") as gif:
            assert gif.n_frames == 7
            assert gif.size[0] >= demo.GIF_WIDTH


def test_cell_for_width_reaches_the_width_and_links_thicken_with_the_cell():
    from sb3_advcomm.envs.render import LINK, _line, cell_for_width

    assert cell_for_width(12, 400) == 34 and 12 * 34 >= 400 > 12 * 33
    assert cell_for_width(100, 400) == 8  # never below 8 pixels per cell
    frame = np.zeros((40, 40, 3), dtype=np.uint8)
    _line(frame, (20.0, 5.0), (20.0, 35.0), LINK, width=3)
    assert (frame[19:22, 5:36] == LINK).all() and not frame[17, 20].any() and not frame[23, 20].any()
