"""python -m zoo.enjoy and python -m zoo.record_video on every kind of env, and their one-line errors.

Tiny models are trained once per module (in this process) on a grid task (``AdvComm/Coverage-v0``,
a tiny world) and on a PettingZoo env registered by a test module (``AdvCommTest/Scout-v0``, which
cannot render), and one per test on MPE2 and VMAS. The commands run in this process too
(``main(argv)``), headless as on this machine; one slow test runs the real CLI.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import imageio_ffmpeg
import numpy as np
import pytest
import torch as th
import yaml
from PIL import Image

import zoo.enjoy
from sb3_advcomm.ppo import MultiAgentPPO
from tests.test_wrapped_features import TINY_ENTRY as SCOUT_ENTRY
from tests.test_zoo import tiny_entry
from tests.wrapped_envs import SCOUT_ID
from zoo.enjoy import main as enjoy_main
from zoo.playback import ACTIONS_GREEDY, ACTIONS_SAMPLED, RoleReturnPrinter, no_display_reason
from zoo.record_video import main as record_main
from zoo.train import main as train_main

pytestmark = pytest.mark.usefixtures("one_thread")

REPO = Path(__file__).resolve().parent.parent
GRID = "AdvComm/Coverage-v0"
MPE = "AdvComm/MPE-SpreadClaims-v0"
VMAS = "AdvComm/VMAS-Dispersion-v0"
GRID_STEPS = 16  # tiny_entry's max_steps
SCOUT_STEPS = 4  # ScoutGame's max_cycles
#: sb3_advcomm.demo.save_gif's frame duration (ms).
GIF_FRAME_MS = 80
PER_ROLE = "Per-role return (mean per agent): "
WRAPPED = ("--gym-packages", "tests.wrapped_envs")


def dashed(env_id: str) -> str:
    return env_id.replace("/", "-")


def train(conf: Path, logs: Path, env_id: str, *extra: str) -> Path:
    """A tiny cooperative run of ``env_id`` in this process; returns its run folder."""
    saved_argv, threads = list(sys.argv), th.get_num_threads()
    try:
        train_main(["--env", env_id, *WRAPPED, "--conf-file", str(conf), "-f", str(logs), "--seed", "1",
                    "--eval-freq", "-1", "--num-threads", "1", *extra])  # fmt: skip
    finally:
        sys.argv[:] = saved_argv
        th.set_num_threads(threads)
    return logs / "ppo_advcomm" / f"{dashed(env_id)}_1"


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> Path:
    """A log folder with a tiny cooperative run of the grid task and one of the Scout env."""
    root = tmp_path_factory.mktemp("playback")
    conf = root / "tiny.yml"
    conf.write_text(yaml.safe_dump({GRID: tiny_entry(), SCOUT_ID: SCOUT_ENTRY}))
    for env_id in (GRID, SCOUT_ID):
        train(conf, root / "logs", env_id)
    return root / "logs"


def model_of(logs: Path, env_id: str, exp_id: int = 1) -> Path:
    return logs / "ppo_advcomm" / f"{dashed(env_id)}_{exp_id}" / f"{dashed(env_id)}.zip"


@pytest.fixture(scope="module")
def bad_logs(logs, tmp_path_factory) -> Path:
    """Runs whose model is wrong: run 1 random bytes, run 2 plain SB3 PPO, run 3 no model; and a
    SplitCoverage run holding the Coverage model."""
    from stable_baselines3 import PPO

    root = tmp_path_factory.mktemp("bad") / "logs"
    good = model_of(logs, GRID).parent
    for exp_id in (1, 2, 3):
        shutil.copytree(good, root / "ppo_advcomm" / f"{dashed(GRID)}_{exp_id}")
    rng = np.random.default_rng(0)
    model_of(root, GRID, 1).write_bytes(rng.integers(0, 256, 4096, dtype=np.uint8).tobytes())
    PPO("MlpPolicy", "CartPole-v1", n_steps=32, batch_size=32, device="cpu").save(model_of(root, GRID, 2))
    model_of(root, GRID, 3).unlink()
    split = "AdvComm/SplitCoverage-v0"
    model_of(root, split).parent.mkdir(parents=True)
    shutil.copy(model_of(logs, GRID), model_of(root, split))
    return root


def per_role_lines(out: str) -> list[str]:
    return [line for line in out.splitlines() if line.startswith(PER_ROLE)]


def cooperative_of(line: str) -> float:
    return float(line.split("cooperative=")[1].split()[0])


def one_error_line(capsys, call) -> str:
    """Run ``call``; it must exit with status 2 and print one ``error:`` line, no traceback."""
    with pytest.raises(SystemExit) as exit_info:
        call()
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    return lines[0]


@pytest.fixture
def headless(monkeypatch) -> None:
    """No display, as on this machine (and a CI runner)."""
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)


# ---------------------------------------------------------------------------------------- zoo.enjoy
@pytest.mark.parametrize(
    ("env_id", "steps", "episode"), [(GRID, 40, GRID_STEPS), (SCOUT_ID, 10, SCOUT_STEPS)], ids=["grid", "scout"]
)
def test_enjoy_headless_prints_each_episode_and_the_mean(logs, headless, capsys, env_id, steps, episode) -> None:
    """Without a display and without --no-render it still plays (one note) and prints every episode."""
    enjoy_main(["--env", env_id, *WRAPPED, "-f", str(logs), "-n", str(steps)])
    out = capsys.readouterr().out
    lines = out.splitlines()
    assert lines[0] == ACTIONS_SAMPLED
    assert sum(line.startswith("Rendering: off (") for line in lines) == 1, out
    episodes = per_role_lines(out)
    assert len(episodes) == steps // episode, out
    assert all(f"(length {episode})" in line for line in episodes)
    expected = np.mean([cooperative_of(line) for line in episodes])
    summary = lines[-1]
    assert summary.startswith(f"Mean over {len(episodes)} episodes, per-role return (mean per agent): cooperative=")
    assert cooperative_of(summary) == pytest.approx(expected, abs=0.006)


def test_enjoy_says_when_no_episode_finished(logs, capsys) -> None:
    enjoy_main(["--env", GRID, "-f", str(logs), "-n", "5", "--no-render"])
    out = capsys.readouterr().out
    assert not per_role_lines(out)
    assert out.splitlines()[-1] == f"No episode finished in 5 steps (episodes here last {GRID_STEPS} steps): " + (
        "pass a larger -n to see returns"
    )


@pytest.mark.parametrize(
    ("flags", "deterministic"),
    [([], False), (["--stochastic"], False), (["--deterministic"], True)],
    ids=["default", "stochastic", "deterministic"],
)
def test_enjoy_samples_unless_deterministic(logs, monkeypatch, capsys, flags, deterministic) -> None:
    """Sampled by default, as zoo.evaluate (rl_zoo3's enjoy is greedy on non-Atari envs)."""
    calls: list[bool] = []
    predict = MultiAgentPPO.predict

    def spy(self, *args, **kwargs):
        calls.append(kwargs["deterministic"])
        return predict(self, *args, **kwargs)

    monkeypatch.setattr(MultiAgentPPO, "predict", spy)
    enjoy_main(["--env", GRID, "-f", str(logs), "-n", "6", "--no-render", *flags])
    assert calls == [deterministic] * 6
    assert capsys.readouterr().out.splitlines()[0] == (ACTIONS_GREEDY if deterministic else ACTIONS_SAMPLED)


def test_enjoy_with_a_display_shows_grid_frames_and_plays_scout_without(logs, monkeypatch, capsys) -> None:
    shown: list[np.ndarray] = []
    monkeypatch.setattr(zoo.enjoy, "no_display_reason", lambda: None)
    monkeypatch.setattr(RoleReturnPrinter, "_show", lambda self, frame: shown.append(frame))
    enjoy_main(["--env", GRID, "-f", str(logs), "-n", "5"])
    assert len(shown) == 5 and all(frame.ndim == 3 and frame.shape[2] == 3 for frame in shown)
    assert "Rendering: off" not in capsys.readouterr().out
    shown.clear()
    enjoy_main(["--env", SCOUT_ID, *WRAPPED, "-f", str(logs), "-n", "8"])
    out = capsys.readouterr().out
    assert not shown
    assert "Rendering: off (AdvCommTest/Scout-v0 cannot render: its PettingZoo env lists render_modes []" in out
    assert len(per_role_lines(out)) == 2


def test_no_display_reason(monkeypatch) -> None:
    monkeypatch.setattr(sys, "platform", "linux")
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    monkeypatch.delenv("DISPLAY", raising=False)
    assert no_display_reason() is not None
    import matplotlib

    if matplotlib.get_backend().lower() == "agg":  # the test run's backend (MPLBACKEND=Agg, or headless)
        monkeypatch.setenv("DISPLAY", ":0")
        assert "cannot open a window" in no_display_reason()


# ---------------------------------------------------------------------------------------- zoo.record_video
def gif_frames(path: Path) -> tuple[int, int]:
    """(stored frames, total duration in ms) of a GIF."""
    with Image.open(path) as image:
        durations = []
        for index in range(image.n_frames):
            image.seek(index)
            durations.append(image.info["duration"])
            assert image.convert("RGB").getextrema() != ((0, 0), (0, 0), (0, 0))  # not blank
        return image.n_frames, sum(durations)


def record(logs: Path, env_id: str, out: Path, steps: int, *flags: str) -> Path:
    """zoo.record_video in this process; returns the one file it wrote into ``out``."""
    record_main(["--env", env_id, *WRAPPED, "-f", str(logs), "-n", str(steps), "-o", str(out), *flags])
    files = list(out.iterdir())
    assert len(files) == 1 and files[0].stat().st_size > 0, files
    return files[0]


def check_video(path: Path, steps: int, name: str) -> None:
    """``steps`` steps: the frame after reset and one per step. (moviepy 2.2's ImageSequenceClip drops the
    last frame of some lengths at 30 fps, e.g. 13 and 31 frames: the tests record 16 and 20 steps.)"""
    if path.suffix == ".gif":
        stored, duration = gif_frames(path)
        assert duration == (steps + 1) * GIF_FRAME_MS  # identical neighbours are stored once, longer
        assert 1 <= stored <= steps + 1
    else:
        assert imageio_ffmpeg.count_frames_and_secs(str(path))[0] == steps + 1
    assert path.name == f"final-model-ppo_advcomm-{name}-step-0-to-step-{steps}{path.suffix}"


@pytest.mark.parametrize("flags", [(), ("--gif",)], ids=["mp4", "gif"])
def test_record_video_writes_the_rollout_of_a_grid_task(logs, tmp_path, capsys, flags) -> None:
    path = record(logs, GRID, tmp_path / "videos", 20, *flags)
    assert path.suffix == (".gif" if flags else ".mp4")
    check_video(path, 20, dashed(GRID))
    out = capsys.readouterr().out
    assert out.splitlines()[0] == ACTIONS_SAMPLED and len(per_role_lines(out)) == 1


@pytest.mark.parametrize("flags", [(), ("--gif",)], ids=["mp4", "gif"])
def test_record_video_of_an_env_that_cannot_render_is_one_line(logs, tmp_path, capsys, flags) -> None:
    out = tmp_path / "videos"
    line = one_error_line(capsys, lambda: record_main(["--env", SCOUT_ID, *WRAPPED, "-f", str(logs), "-o", str(out),
                                                       *flags]))  # fmt: skip
    assert line == (
        "error: AdvCommTest/Scout-v0 cannot render: its PettingZoo env lists render_modes [], no 'rgb_array', so "
        "there are no frames to record; watch it with python -m zoo.enjoy --no-render"
    )
    assert not out.exists()


# ---------------------------------------------------------------------------------------- bad input
BAD_MODELS = {
    "no run": (["-f", "{bad}", "--exp-id", "7"], "has no run 7 of AdvComm/Coverage-v0; its runs are [1, 2, 3]"),
    "no log folder": (["-f", "{bad}/nowhere"], "no ppo_advcomm run of AdvComm/Coverage-v0 in"),
    "no model": (["-f", "{bad}", "--exp-id", "3"], "No model found for ppo_advcomm on AdvComm-Coverage-v0"),
    "corrupt zip": (["-f", "{bad}", "--exp-id", "1"], "AdvComm-Coverage-v0.zip is not a readable checkpoint"),
    "other algo": (["-f", "{bad}", "--exp-id", "2"], "is not a ppo_advcomm checkpoint (its policy is"),
    "other env": (
        ["-f", "{bad}", "--env", "AdvComm/SplitCoverage-v0"],
        "was trained on AdvComm/Coverage-v0, not on --env AdvComm/SplitCoverage-v0",
    ),
    "agent count": (
        ["-f", "{logs}", "--env-kwargs", "n_cooperative:3"],
        "--env-kwargs n_cooperative:3 make (agent count differs: the checkpoint has 3 agents, the env has 4)",
    ),
    "observations": (["-f", "{logs}", "--env-kwargs", "fov:7"], "(observation space 'local' differs"),
    "scout agents": (
        ["-f", "{logs}", "--env", SCOUT_ID, "--env-kwargs", "n_runners:3"],
        "(agent count differs: the checkpoint has 4 agents, the env has 5)",
    ),
}
COMMANDS = {"enjoy": (enjoy_main, ()), "mp4": (record_main, ()), "gif": (record_main, ("--gif",))}


@pytest.mark.parametrize(
    ("case", "command"),
    [
        (case, command)
        for case in BAD_MODELS
        for command in COMMANDS
        if not (case == "scout agents" and command != "enjoy")
    ],
)  # (record_video refuses Scout first: it cannot render)
def test_a_bad_model_is_one_line_before_anything_is_written(logs, bad_logs, tmp_path, capsys, command, case) -> None:
    main, flags = COMMANDS[command]
    argv, fragment = BAD_MODELS[case]
    argv = [arg.format(bad=bad_logs, logs=logs) for arg in argv]
    env = [] if "--env" in argv else ["--env", GRID]
    out = tmp_path / "videos"
    if main is record_main:
        flags = ("-o", str(out), *flags)
    line = one_error_line(capsys, lambda: main([*env, *WRAPPED, *argv, "-n", "4", "--no-render", *flags]))
    assert fragment in line, line
    assert not out.exists()


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["--deterministic", "--stochastic"], "--deterministic and --stochastic contradict each other"),
        (["-n", "0"], "-n takes an integer >= 1, got '0'"),
        (["--algo", "ppo"], "plays --algo ppo_advcomm models"),
        (["--env", "AdvComm/Coverag-v0"], "is not a registered env id; did you mean AdvComm/Coverage-v0?"),
        (["--env", "CartPole-v1"], "--env CartPole-v1 is not an sb3_advcomm env"),
        (["--gym-packages", "no_such_module"], "--gym-packages no_such_module: cannot import it"),
        (["--env-kwargs", "fov:seven"], "--env-kwargs 'fov:seven': the value after ':' is evaluated as Python"),
    ],
)
@pytest.mark.parametrize("main", [enjoy_main, record_main], ids=["enjoy", "record_video"])
def test_bad_flags_are_one_line(logs, capsys, main, argv, fragment) -> None:
    env = [] if "--env" in argv else ["--env", GRID]
    line = one_error_line(capsys, lambda: main([*env, "-f", str(logs), *argv]))
    assert fragment in line, line


def test_env_is_required(capsys) -> None:
    line = one_error_line(capsys, lambda: enjoy_main(["-f", "logs"]))
    assert line == "error: --env is required, e.g. python -m zoo.enjoy --env AdvComm/Coverage-v0 -f logs"


# ---------------------------------------------------------------------------------------- MPE2 and VMAS
@pytest.mark.parametrize("env_id", [MPE, VMAS], ids=["mpe2", "vmas"])
def test_mpe2_and_vmas_play_and_record(tmp_path, capsys, monkeypatch, env_id) -> None:
    """A tiny run of each (a few seconds: both render headless here, VMAS through pyglet's EGL)."""
    conf = tmp_path / "tiny.yml"
    conf.write_text(yaml.safe_dump({env_id: SCOUT_ENTRY}))
    logs = tmp_path / "logs"
    train(conf, logs, env_id)
    episode = 25 if env_id == MPE else 50
    enjoy_main(["--env", env_id, "-f", str(logs), "-n", str(episode), "--no-render"])
    out = capsys.readouterr().out
    assert len(per_role_lines(out)) == 1 and out.splitlines()[-1].startswith("Mean over 1 episode, per-role")
    for flags in ((), ("--gif",)):
        out_dir = tmp_path / f"videos{len(flags)}"
        check_video(record(logs, env_id, out_dir, 16, *flags), 16, dashed(env_id))
    if env_id == VMAS:  # where VMAS cannot draw (no EGL, no display): one line, nothing written
        from sb3_advcomm.wrappers.vmas import VmasVecEnv

        def no_gl(self, world, **kwargs):
            raise ImportError('Library "GL" not found.\nmore detail')

        monkeypatch.setattr(VmasVecEnv, "_render", no_gl)
        out_dir = tmp_path / "no_gl"
        capsys.readouterr()
        line = one_error_line(capsys, lambda: record(logs, env_id, out_dir, 4, "--gif"))
        assert line.startswith(
            f'error: {VMAS} cannot render rgb_array frames on this machine (ImportError: Library "GL" not found.), '
            "so there are no frames to record"
        )
        assert not out_dir.exists()


# ---------------------------------------------------------------------------------------- slow
@pytest.mark.slow
def test_the_commands_as_a_user_runs_them(logs, tmp_path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MPLBACKEND": "Agg"}
    env.pop("DISPLAY", None)

    def run(module: str, *args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", module, *args], cwd=REPO, capture_output=True, text=True,
                              timeout=300, env=env)  # fmt: skip

    result = run("zoo.enjoy", "--env", GRID, "-f", str(logs), "-n", "32")
    assert result.returncode == 0, result.stderr
    assert len(per_role_lines(result.stdout)) == 2 and "Rendering: off (" in result.stdout
    out = tmp_path / "videos"
    result = run("zoo.record_video", "--env", SCOUT_ID, *WRAPPED, "-f", str(logs), "--gif", "-o", str(out))
    assert result.returncode == 2 and result.stderr.startswith("error: AdvCommTest/Scout-v0 cannot render")
    assert len(result.stderr.splitlines()) == 1 and not out.exists()
    result = run("zoo.record_video", "--env", GRID, "-f", str(logs), "--gif", "-n", "16", "-o", str(out))
    assert result.returncode == 0, result.stderr
    check_video(next(out.glob("*.gif")), 16, dashed(GRID))
