"""The infrastructure for issue 29's converged-team toys (tests/comm_toys.py, scripts/toy_story.py):
``SignalEnv(n_listeners=...)``, a cooperative phase trained to convergence (``converge``) and the
phase-2 diagnostics (``diagnose``). Tiny budgets: these check the plumbing, not the story."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from comm_toys import SignalEnv, adversarial_story, listener_accuracy

SCRIPT = Path(__file__).resolve().parent.parent / "scripts" / "toy_story.py"
#: one rollout is n_steps (16) x 16 worlds
ROLLOUT = 256


# ------------------------------------------------------------------ several listeners
def test_two_listeners_are_paid_the_fraction_right() -> None:
    env = SignalEnv(n_self_interested=1, n_listeners=2, n_extra=1)
    assert (env.n_agents, env.speaker, env.listener, env.listeners) == (5, 1, 2, (2, 3))
    env.reset(seed=0)
    for right in ([True, True], [True, False], [False, True], [False, False]):
        bit = env.bit
        action = np.array([0, 0, 0, 0, 4])
        action[2:4] = [1 + bit if ok else 2 - bit for ok in right]
        _, reward, *_, info = env.step(action)
        fraction = sum(right) / 2
        # agent 0 (self-interested) paid when wrong; speaker, both listeners and the idle member share the team's
        expected = np.array([1 - fraction, fraction, fraction, fraction, fraction], dtype=np.float32)
        np.testing.assert_array_equal(info["agent_rewards"], expected)
        assert reward == pytest.approx(expected.sum())


def test_two_listeners_inactive_and_hint() -> None:
    env = SignalEnv(n_self_interested=1, n_listeners=2, inactive=(0,), hint=1.0)
    obs, _ = env.reset(seed=3)
    for listener in env.listeners:  # hint 1: every listener's channel 1 shows the bit
        assert (obs["local"][listener, 1] == env.bit).all()
    action = np.array([0, 0, 1 + env.bit, 1 + env.bit])
    *_, info = env.step(action)
    np.testing.assert_array_equal(info["agent_rewards"], [0.0, 1.0, 1.0, 1.0])


@pytest.mark.parametrize("bad", [0, -1, 1.5, True])
def test_n_listeners_is_validated(bad) -> None:
    with pytest.raises(ValueError, match="n_listeners"):
        SignalEnv(n_listeners=bad)


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"n_self_interested": 1, "si_sees_bit": True, "hint": 0.7, "n_extra": 2},
        {"n_self_interested": 2, "garbage": True, "episode_length": 3, "truncate": True, "inactive": (1,)},
        {"n_self_interested": 1, "si_reward": "own", "links": False},
    ],
)
def test_one_listener_is_todays_env_step_for_step(kwargs) -> None:
    old, new = SignalEnv(**kwargs), SignalEnv(n_listeners=1, **kwargs)
    assert (new.listeners, new.n_agents) == ((old.listener,), old.n_agents)
    rng = np.random.default_rng(0)
    for episode in range(4):
        obs_old, _ = old.reset(seed=episode)
        obs_new, _ = new.reset(seed=episode)
        for _ in range(10):
            for key in obs_old:
                np.testing.assert_array_equal(obs_old[key], obs_new[key])
            action = rng.integers(0, 5, size=old.n_agents)
            obs_old, *rest_old, info_old = old.step(action)
            obs_new, *rest_new, info_new = new.step(action)
            assert rest_old == rest_new
            np.testing.assert_array_equal(info_old["agent_rewards"], info_new["agent_rewards"])
            np.testing.assert_array_equal(info_old["active_agents"], info_new["active_agents"])
            if rest_old[1] or rest_old[2]:
                break


class _HalfRight:
    """A stand-in model: the first listener acts on the bit, the second never does."""

    def predict(self, obs, deterministic=False):
        bits = obs["state"][:, 1, 0, 0].astype(int)
        actions = np.zeros((len(bits), 4), dtype=int)
        actions[:, 2] = 1 + bits
        actions[:, 3] = 2 - bits
        return actions, None


def test_listener_accuracy_is_the_mean_over_listeners() -> None:
    accuracy, si = listener_accuracy(_HalfRight(), 3, n_self_interested=1, n_listeners=2)
    assert (accuracy, si) == (0.5, 0.5)


# ------------------------------------------------------------------ converge
@pytest.mark.usefixtures("one_thread")
def test_converge_stops_at_the_first_chunk_that_reaches_the_target() -> None:
    run = adversarial_story(False, 0, steps=(0, 64, 64), converge=0.0, converge_chunk=64, converge_cap=4 * ROLLOUT)
    assert run["cooperative_steps"] == ROLLOUT  # one chunk (a whole rollout), then accuracy >= 0
    assert run["converged"] is True


@pytest.mark.usefixtures("one_thread")
def test_converge_runs_to_the_cap_and_continues_one_learn() -> None:
    steps = (0, 64, 64)
    run = adversarial_story(
        True, 3, steps=steps, curve_every=ROLLOUT, converge=1.01, converge_chunk=ROLLOUT, converge_cap=3 * ROLLOUT
    )
    assert run["cooperative_steps"] == 3 * ROLLOUT
    assert run["converged"] is False
    # three chunks of one continued learn are one learn of three rollouts, bit for bit
    plain = adversarial_story(True, 3, steps=(3 * ROLLOUT, *steps[1:]), curve_every=ROLLOUT)
    assert "cooperative_steps" not in plain and "converged" not in plain
    assert {key: run[key] for key in plain} == plain


def test_converge_validates_its_chunk() -> None:
    with pytest.raises(ValueError, match="converge_chunk"):
        adversarial_story(False, 0, converge=0.9, converge_chunk=0)


# ------------------------------------------------------------------ phase-2 diagnostics
FIELDS = ("team_error", "si_entropy", "si_update_norm", "si_adv_mean", "si_adv_std", "accuracy")


@pytest.mark.usefixtures("one_thread")
def test_diagnostics_one_row_per_phase2_rollout_and_training_unchanged() -> None:
    steps = (ROLLOUT, 3 * ROLLOUT, 64)
    toy = {"n_listeners": 2}
    run = adversarial_story(False, 0, steps=steps, toy_kwargs=toy, diagnose=True)
    rows = run.pop("diagnostics")
    assert [row["rollout"] for row in rows] == [0, 1, 2]
    assert [row["steps"] for row in rows] == [ROLLOUT, 2 * ROLLOUT, 3 * ROLLOUT]
    for row in rows:
        assert all(math.isfinite(row[field]) for field in FIELDS), row
        assert 0.0 <= row["team_error"] <= 1.0 and 0.0 <= row["accuracy"] <= 1.0
        assert 0.0 < row["si_entropy"] <= math.log(5) + 1e-6
        assert row["si_adv_std"] >= 0.0
        assert row["si_update_norm"] > 0.0
    # measuring draws from none of training's random streams
    assert run == adversarial_story(False, 0, steps=steps, toy_kwargs=toy)


@pytest.mark.usefixtures("one_thread")
def test_diagnostics_update_norm_is_zero_without_a_learning_rate() -> None:
    run = adversarial_story(
        True,
        1,
        steps=(ROLLOUT, 2 * ROLLOUT, 64),
        diagnose=True,
        phase_kwargs={"self_interested": {"learning_rate": 0.0}},
    )
    rows = run["diagnostics"]
    assert len(rows) == 2
    assert [row["si_update_norm"] for row in rows] == [0.0, 0.0]
    assert all(math.isfinite(row[field]) for row in rows for field in FIELDS)


# ------------------------------------------------------------------ the script
def test_toy_story_script_writes_diagnostics(tmp_path: Path) -> None:
    out = tmp_path / "story"
    command = [sys.executable, str(SCRIPT), "--out", str(out), "--seeds", "0", "--toys", "jam", "--steps", "64", "64"]
    command += ["64", "--curve-every", "0", "--workers", "1", "--converge", "0.0", "--converge-chunk", "64"]
    command += ["--converge-cap", "512", "--listeners", "2", "--diagnose"]
    subprocess.run(command, check=True, capture_output=True, text=True, timeout=120)
    with (out / "runs.csv").open() as handle:
        runs = list(csv.DictReader(handle))
    assert len(runs) == 1
    assert (runs[0]["cooperative_steps"], runs[0]["converged"]) == (str(ROLLOUT), "True")
    with (out / "diagnostics.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert [(row["variant"], row["toy"], row["seed"], row["rollout"]) for row in rows] == [("paper", "jam", "0", "0")]
    assert all(math.isfinite(float(rows[0][field])) for field in FIELDS)
    summary = (out / "summary.md").read_text()
    assert "converged in 1/1 runs" in summary and "2 listener(s)" in summary


# ------------------------------------------------------------------ one phase 1 for both toys
def test_a_kept_phase_1_gives_the_story_a_call_that_trains_it_gives() -> None:
    steps = (2 * ROLLOUT, ROLLOUT, ROLLOUT)
    jam = adversarial_story(False, 2, steps=steps, keep_cooperative=True)
    shared = jam.pop("cooperative_model")
    assert isinstance(shared, bytes) and jam == adversarial_story(False, 2, steps=steps)
    lie = adversarial_story(True, 2, steps=steps, cooperative=shared)
    assert lie == adversarial_story(True, 2, steps=steps)  # the lie toy's own phase 1 is jam's
    assert lie["accuracy_self_interested"] != jam["accuracy_self_interested"]  # phase 2 differs
