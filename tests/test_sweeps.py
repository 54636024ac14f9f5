"""Robustness sweeps: perturbations change only what agents receive, level 0 is the plain protocol,
dropping every link is the comms_off condition, and the sweep writes its table and figure."""

from __future__ import annotations

import csv

import numpy as np
import pytest
import torch as th
from test_rollouts import ENV, SMALL_ENV, loud_model

from sb3_advcomm.envs.vec_env import make_vec_env
from sb3_advcomm.evaluation import run_condition
from sb3_advcomm.nn.gnn import HeterogeneousAGNN
from sb3_advcomm.perturbations import (
    Calibration,
    FaultyMessages,
    LinkDrop,
    MessageNoise,
    MessageStats,
    drop_links,
    make_perturbation,
    n_faulty,
    parse_levels,
)
from sb3_advcomm.plotting import plot_sweep
from sb3_advcomm.sweeps import run_sweeps, write_sweep

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def model():
    threads = th.get_num_threads()
    th.set_num_threads(1)
    model = loud_model()
    th.set_num_threads(threads)
    return model


def protocol(model, condition="comms_on", perturbation=None, n_episodes=4):
    th.manual_seed(7)
    return run_condition(model, ENV, condition, SMALL_ENV, n_episodes, seed=3, n_envs=2, perturbation=perturbation)


@pytest.fixture(scope="module")
def calibrated(model):
    calibration = Calibration()
    result = protocol(model, perturbation=calibration)
    return result, calibration.stats


# ---------------------------------------------------------------------------------------- the channel hook
def test_the_channel_sees_every_round_of_every_layer_and_never_hop_zero() -> None:
    th.manual_seed(0)
    gnn = HeterogeneousAGNN(3, 5, 3, 2, 4, 1).double()
    x = th.rand(2, 4, 3, dtype=th.float64)
    adjacency = th.zeros(2, 4, 4, dtype=th.float64)
    adjacency[:, 0, 1] = adjacency[:, 1, 0] = 1.0  # agents 2 and 3 are isolated
    calls = []

    def garbage(sent, layer, hop):
        calls.append((layer, hop, tuple(sent.shape)))
        return sent + 100.0

    clean, noisy = gnn(x, adjacency), gnn(x, adjacency, garbage)
    assert [(layer, hop) for layer, hop, _ in calls] == [(0, 1), (0, 2), (1, 1), (1, 2)]
    assert calls[0][2] == (2, 4, 3) and calls[2][2] == (2, 4, 5)
    assert th.equal(clean[:, 2:], noisy[:, 2:])  # no links: nothing received, own features untouched
    assert not th.allclose(clean[:, :2], noisy[:, :2])
    assert th.equal(gnn(x, adjacency, lambda sent, layer, hop: sent), clean)
    with pytest.raises(ValueError, match="keep the shape"):
        gnn(x, adjacency, lambda sent, layer, hop: sent[:, :2])


def test_the_policy_uses_a_channel_only_inside_the_block(model) -> None:
    obs = make_vec_env(ENV, 2, seed=0, monitor=False, **SMALL_ENV).reset()
    tensors = {key: th.as_tensor(value) for key, value in obs.items()}
    policy = model.policy
    with th.no_grad():
        before = policy.messages(tensors)[1]
        with policy.using_channel(lambda sent, layer, hop: th.zeros_like(sent)):
            silenced = policy.messages(tensors)[1]
        after = policy.messages(tensors)[1]
    assert th.equal(before, after) and policy.channel is None
    assert not th.equal(before, silenced)


# ---------------------------------------------------------------------------------------- perturbations
def test_drop_links_is_undirected_and_exact_at_zero_and_one() -> None:
    rng = np.random.default_rng(0)
    adjacency = (rng.random((3, 6, 6)) < 0.6).astype(np.float32)
    adjacency = np.maximum(adjacency, np.swapaxes(adjacency, 1, 2)) * (1 - np.eye(6, dtype=np.float32))
    uniform = rng.random((3, 6, 6))
    dropped = drop_links(adjacency, 0.5, uniform)
    assert dropped.dtype == np.float32 and np.array_equal(dropped, np.swapaxes(dropped, 1, 2))
    assert 0 < dropped.sum() < adjacency.sum() and np.all(dropped <= adjacency)
    assert np.array_equal(drop_links(adjacency, 0.0, uniform), adjacency)
    assert not drop_links(adjacency, 1.0, uniform).any()


def test_faulty_counts_round_half_up_and_the_chosen_sets_are_nested_team_members() -> None:
    assert [n_faulty(q, 3) for q in (0.0, 0.1, 0.17, 0.5, 0.84, 1.0)] == [0, 0, 1, 2, 3, 3]
    env = make_vec_env(ENV, 3, monitor=False, **SMALL_ENV)
    chosen = []
    for level in (0.34, 0.67, 1.0):
        faulty = FaultyMessages(level, "zero", seed=5)
        faulty.bind(env)
        faulty.start(np.arange(3), np.array([10, 11, 12]))
        chosen.append(faulty.faulty.copy())
    assert [mask.sum(axis=1).tolist() for mask in chosen] == [[1, 1, 1], [2, 2, 2], [3, 3, 3]]
    assert np.all(chosen[0] <= chosen[1]) and np.all(chosen[1] <= chosen[2])
    assert not any(mask[:, 0].any() for mask in chosen)  # agent 0 is the self-interested agent
    assert len({tuple(row) for row in chosen[0]}) > 1  # a different member per episode


def test_faulty_kinds_send_zero_first_or_random_messages() -> None:
    env = make_vec_env(ENV, 2, monitor=False, **SMALL_ENV)
    stats = MessageStats()
    stats(th.as_tensor(np.random.default_rng(0).normal(3.0, 2.0, size=(500, 4, 6))), 0, 1)
    first, second = th.rand(2, 4, 6) + 10.0, th.rand(2, 4, 6) - 10.0
    out = {}
    for kind in ("zero", "stale", "random"):
        faulty = FaultyMessages(1.0, kind, stats, seed=1)
        faulty.bind(env)
        faulty.start(np.arange(2), np.array([0, 1]))
        faulty.channel(first, 0, 1)
        out[kind] = faulty.channel(second, 0, 1)
        assert th.equal(out[kind][:, 0], second[:, 0])  # the self-interested agent is no team member
    assert th.equal(out["zero"][:, 1:], th.zeros(2, 3, 6))
    assert th.equal(out["stale"][:, 1:], first[:, 1:])
    assert abs(float(out["random"][:, 1:].mean()) - 3.0) < 1.5 and not th.equal(out["random"], second)


def test_message_noise_is_scaled_by_the_clean_std_per_feature() -> None:
    env = make_vec_env(ENV, 2, monitor=False, **SMALL_ENV)
    stats = MessageStats()
    clean = th.as_tensor(np.random.default_rng(0).normal(0.0, [0.0, 1.0, 4.0], size=(2000, 4, 3)))
    stats(clean, 0, 1)
    noise = MessageNoise(0.5, stats, seed=0)
    noise.bind(env)
    noise.start(np.arange(2), np.array([0, 1]))
    sent = th.zeros(2, 4, 3, dtype=th.float64)
    draws = th.cat([noise.channel(sent, 0, 1) for _ in range(500)])
    np.testing.assert_allclose(draws.std(dim=(0, 1)).numpy(), [0.0, 0.5, 2.0], rtol=0.1)


@pytest.mark.parametrize(
    ("name", "faulty"),
    [
        ("link_drop", None),
        ("message_noise", None),
        ("faulty_fraction", "random"),
        ("faulty_fraction", "zero"),
        ("faulty_fraction", "stale"),
    ],
)
def test_level_zero_is_the_plain_protocol_and_a_positive_level_is_not(model, calibrated, name, faulty) -> None:
    clean, stats = calibrated
    plain = protocol(model)
    assert np.array_equal(clean.rewards, plain.rewards)  # recording the statistics changes nothing
    at_zero = make_perturbation(name, 0.0, faulty or "random", stats, seed=3)
    result = protocol(model, perturbation=at_zero)
    assert at_zero.n_draws > 0  # its generators drew, and the action sampling did not notice
    np.testing.assert_array_equal(result.rewards, plain.rewards)
    strong = make_perturbation(name, 3.0 if name == "message_noise" else 1.0, faulty or "random", stats, seed=3)
    assert not np.array_equal(protocol(model, perturbation=strong).rewards, plain.rewards)


@pytest.mark.parametrize("condition", ["comms_on", "adv_comms_off"])
def test_dropping_every_link_is_the_comms_off_condition(model, condition) -> None:
    dropped = protocol(model, condition, LinkDrop(1.0, seed=0))
    off = protocol(model, "comms_off")
    np.testing.assert_array_equal(dropped.rewards, off.rewards)


def test_message_perturbations_need_a_policy_that_communicates() -> None:
    from sb3_advcomm.baselines import RandomCoverageHeuristic

    stats = MessageStats()
    with pytest.raises(ValueError, match="heuristic does not communicate"):
        run_condition(RandomCoverageHeuristic(0), ENV, "comms_on", SMALL_ENV, 1, perturbation=MessageNoise(1, stats))
    with pytest.raises(ValueError, match="level of link_drop"):
        LinkDrop(1.5)
    with pytest.raises(ValueError, match="faulty must be"):
        FaultyMessages(0.5, "loud")


def test_parse_levels() -> None:
    assert parse_levels("link_drop=0,0.5,1") == ("link_drop", (0.0, 0.5, 1.0))
    assert parse_levels("message_noise=2") == ("message_noise", (2.0,))
    for bad, match in (
        ("shout=1", "NAME"),
        ("link_drop=a", "numbers"),
        ("link_drop=", "no levels"),
        ("faulty_fraction=2", "in \\[0, 1\\]"),
        ("link_drop", "NAME"),
    ):
        with pytest.raises(ValueError, match=match):
            parse_levels(bad)


# ---------------------------------------------------------------------------------------- the sweep
def test_sweep_rows_files_and_references(model, tmp_path) -> None:
    sweeps = run_sweeps(
        model,
        ENV,
        ["adv_comms_on", "adv_comms_off", "heuristic"],
        {"link_drop": [0.0, 1.0], "faulty_fraction": [0.5]},
        SMALL_ENV,
        n_episodes=3,
        seed=3,
        n_envs=2,
        faulty="stale",
    )
    link = sweeps["link_drop"]
    assert set(link.clean) == {"adv_comms_on", "adv_comms_off"}
    th.manual_seed(3)
    plain = run_condition(model, ENV, "adv_comms_on", SMALL_ENV, 3, seed=3, n_envs=2)
    np.testing.assert_array_equal(link.results[0.0]["adv_comms_on"].rewards, plain.rewards)
    np.testing.assert_array_equal(link.results[1.0]["adv_comms_on"].rewards, link.off.rewards)
    rows = link.rows()
    assert {(row["level"], row["condition"]) for row in rows} == {
        (level, condition) for level in (0.0, 1.0) for condition in ("adv_comms_on", "adv_comms_off", "comms_off")
    }
    assert all(row["n_episodes"] == 3 for row in rows) and {row["group"] for row in rows} == {
        "cooperative",
        "self_interested",
    }
    path = write_sweep(link, tmp_path)
    with path.open() as handle:
        table = list(csv.DictReader(handle))
    assert path.name == "sweep_link_drop.csv" and list(table[0]) == [
        "level",
        "condition",
        "group",
        "mean",
        "std",
        "n_episodes",
    ]
    assert len(table) == len(rows)
    assert sweeps["faulty_fraction"].faulty == "stale"
    figure = plot_sweep(sweeps["faulty_fraction"], tmp_path / "sweep_faulty_fraction.png", title="test")
    assert figure.stat().st_size > 1000
    with pytest.raises(ValueError, match="communication to perturb"):
        run_sweeps(model, ENV, ["comms_off", "heuristic"], {"link_drop": [0.5]}, SMALL_ENV, n_episodes=1)


def test_level_zero_equals_the_plain_evaluation_whatever_ran_before(model) -> None:
    """zoo.evaluate's numbers (evaluate_conditions) and a sweep's level 0 are the same episodes: every
    condition reseeds its action sampling, so neither the order of conditions nor the caller's torch
    stream changes them."""
    from sb3_advcomm.evaluation import evaluate_conditions

    plain = evaluate_conditions(
        model, ENV, ["adv_comms_off", "adv_comms_on"], SMALL_ENV, 3, seed=3, n_envs=2, progress_bar=False
    )
    th.manual_seed(12345)  # a different caller stream
    alone = run_condition(model, ENV, "adv_comms_on", SMALL_ENV, 3, seed=3, n_envs=2)
    sweep = run_sweeps(
        model, ENV, ["adv_comms_on"], {"message_noise": [0.0]}, SMALL_ENV, n_episodes=3, seed=3, n_envs=2
    )
    np.testing.assert_array_equal(plain["adv_comms_on"].rewards, alone.rewards)
    np.testing.assert_array_equal(
        plain["adv_comms_on"].rewards, sweep["message_noise"].results[0.0]["adv_comms_on"].rewards
    )
    other_seed = run_condition(model, ENV, "adv_comms_on", SMALL_ENV, 3, seed=4, n_envs=2)
    assert not np.array_equal(other_seed.rewards, alone.rewards)
