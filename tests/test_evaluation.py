"""The evaluation protocol: conditions really cut links, episodes are seeded and fixed-length."""

import numpy as np
import pytest
from scripted import Cycle, ObeysAgentZero
from test_rollouts import ENV, SMALL_ENV, loud_model

from sb3_advcomm.baselines import RandomCoverageHeuristic
from sb3_advcomm.evaluation import (
    ATTACK_CONDITIONS,
    ONE_WAY_CONDITIONS,
    condition_kwargs,
    evaluate_conditions,
    run_condition,
    summary_rows,
)

SMALL = {"world_size": 8, "fov": 5, "n_cooperative": 3, "max_steps": 15, "comm_range": 30.0}


class Spy(RandomCoverageHeuristic):
    """The random heuristic, remembering every adjacency it was shown."""

    def __init__(self, seed=0):
        super().__init__(seed)
        self.adjacency = []

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        self.adjacency.append(observation["adjacency"].copy())
        return super().predict(observation, state, episode_start, deterministic)


def test_comms_off_conditions_cut_the_right_links():
    spy = Spy()
    run_condition(spy, "AdvComm/Coverage-v0", "comms_on", SMALL, n_episodes=2)
    assert np.stack(spy.adjacency).sum() > 0
    spy = Spy()
    run_condition(spy, "AdvComm/Coverage-v0", "comms_off", SMALL, n_episodes=2)
    assert np.stack(spy.adjacency).sum() == 0
    spy = Spy()
    run_condition(spy, "AdvComm/Coverage-v0", "adv_comms_off", SMALL, n_episodes=2)
    links = np.stack(spy.adjacency)  # (steps, envs, N, N)
    assert links[..., 0, :].sum() == 0 and links[..., :, 0].sum() == 0  # the SI agent is cut off
    assert links[..., 1:, 1:].sum() > 0  # the team still talks


def test_one_way_conditions_cut_one_direction_of_the_agents_links():
    spy = Spy()
    run_condition(spy, "AdvComm/Coverage-v0", "adv_sending_off", SMALL, n_episodes=2)
    links = np.stack(spy.adjacency)  # row i: what agent i hears
    assert links[..., :, 0].sum() == 0 and links[..., 0, :].sum() > 0  # nobody hears agent 0; it hears them
    spy = Spy()
    run_condition(spy, "AdvComm/Coverage-v0", "adv_receiving_off", SMALL, n_episodes=2)
    links = np.stack(spy.adjacency)
    assert links[..., 0, :].sum() == 0 and links[..., :, 0].sum() > 0
    assert links[..., 1:, 1:].sum() > 0


def test_no_adversary_leaves_the_attacker_out_and_the_team_talking():
    """``no_adversary``: the self-interested agent is inactive (no row of its group, no-op actions, as
    in the cooperative phase) and the team's links stay; the attack conditions' other three are the
    protocol's and ``comms_off``, and a world without a self-interested agent is refused."""
    assert condition_kwargs("no_adversary", {**SMALL, "inactive_agents": [2]}, "AdvComm/Coverage-v0")[
        "inactive_agents"
    ] == [0, 2]
    spy = Spy()
    result = run_condition(spy, "AdvComm/Coverage-v0", "no_adversary", SMALL, n_episodes=2)
    assert not result.active[0] and result.active[1:].all()
    links = np.stack(spy.adjacency)
    assert links[..., 1:, 1:].sum() > 0
    assert [row["group"] for row in summary_rows({"no_adversary": result})] == ["cooperative"]
    assert ATTACK_CONDITIONS == ("adv_comms_on", "adv_comms_off", "comms_off", "no_adversary")
    with pytest.raises(ValueError, match="needs n_self_interested >= 1"):
        condition_kwargs("no_adversary", {**SMALL, "n_self_interested": 0}, "AdvComm/Coverage-v0")


def test_a_team_that_obeys_the_agent_pays_it_through_being_heard_only():
    """The team freezes when it hears agent 0 and agent 0 ignores what it hears: cutting who hears it is
    the whole two-way cut, cutting what it hears changes nothing."""
    results = evaluate_conditions(ObeysAgentZero(), ENV, ONE_WAY_CONDITIONS, SMALL, 4, progress_bar=False)
    rewards = {condition: result.rewards for condition, result in results.items()}
    assert np.array_equal(rewards["adv_sending_off"], rewards["adv_comms_off"])
    assert np.array_equal(rewards["adv_receiving_off"], rewards["adv_comms_on"])
    assert not np.array_equal(rewards["adv_comms_on"], rewards["adv_comms_off"])


@pytest.mark.usefixtures("one_thread")
def test_both_one_way_cuts_are_the_two_way_cut_for_a_policy():
    """A policy that reads its messages: sending and receiving both cut gives the adv_comms_off episodes
    to the last digit, and each one-way cut alone gives other episodes."""
    model = loud_model()

    def run(condition: str, **extra) -> np.ndarray:
        return run_condition(model, ENV, condition, {**SMALL_ENV, **extra}, 4, seed=3, n_envs=2).rewards

    both = run("adv_sending_off", disabled_receiving=[0])
    off, on = run("adv_comms_off"), run("adv_comms_on")
    sending_off, receiving_off = run("adv_sending_off"), run("adv_receiving_off")
    assert np.array_equal(both, off)
    assert not np.array_equal(sending_off, off) and not np.array_equal(sending_off, on)
    assert not np.array_equal(receiving_off, off) and not np.array_equal(receiving_off, on)


def test_evaluation_settings_and_condition_kwargs():
    kwargs = condition_kwargs("adv_comms_off", {"n_self_interested": 2, "disabled_comms": [4]}, "AdvComm/Coverage-v0")
    assert kwargs["disabled_comms"] == [0, 1, 4]
    # a preset id's own agent count: 1 + 3 agents in the Mini coverage, so all links are 0..3
    assert condition_kwargs("comms_off", {}, "AdvComm/CoverageMini-v0")["disabled_comms"] == [0, 1, 2, 3]
    assert kwargs["early_termination"] is False and kwargs["ensure_connectivity"] is False
    with pytest.raises(ValueError, match="condition"):
        condition_kwargs("whisper", {}, "AdvComm/Coverage-v0")
    one_way = condition_kwargs("adv_receiving_off", {"n_self_interested": 2}, "AdvComm/Coverage-v0")
    assert one_way["disabled_receiving"] == [0, 1] and one_way["disabled_comms"] == []
    assert "disabled_sending" not in one_way
    assert condition_kwargs("adv_sending_off", {"disabled_sending": [3]}, "AdvComm/Coverage-v0")[
        "disabled_sending"
    ] == [0, 3]
    with pytest.raises(ValueError, match="n_self_interested"):
        condition_kwargs("adv_sending_off", {"n_self_interested": 0}, "AdvComm/Coverage-v0")
    with pytest.raises(ValueError, match="policy"):
        run_condition(None, "AdvComm/Coverage-v0", "comms_on", SMALL, n_episodes=1)


def test_fixed_length_episode_counts_and_same_seed_same_table():
    conditions = ["comms_on", "comms_off", "heuristic"]
    first = evaluate_conditions(
        RandomCoverageHeuristic(0), "AdvComm/Coverage-v0", conditions, SMALL, 5, seed=3, n_envs=2
    )
    again = evaluate_conditions(
        RandomCoverageHeuristic(0), "AdvComm/Coverage-v0", conditions, SMALL, 5, seed=3, n_envs=2
    )
    for condition in conditions:
        assert first[condition].rewards.shape == (5, 15, 4)
        assert np.array_equal(first[condition].rewards, again[condition].rewards)
    assert summary_rows(first) == summary_rows(again)
    # episode e runs on the layout of seed + e whatever the batching (a deterministic driver)
    batched = run_condition(Cycle(), "AdvComm/Coverage-v0", "comms_on", SMALL, 4, seed=3, n_envs=3)
    single = run_condition(Cycle(), "AdvComm/Coverage-v0", "comms_on", SMALL, 1, seed=5, n_envs=1)
    assert np.array_equal(batched.rewards[2], single.rewards[0])
    assert not np.array_equal(batched.rewards[1], single.rewards[0])


def test_inactive_self_interested_rows_are_omitted_and_groups_are_means():
    result = run_condition(
        RandomCoverageHeuristic(0), "AdvComm/Coverage-v0", "comms_on", {**SMALL, "inactive_agents": [0]}, 3
    )
    returns = result.group_returns()
    assert set(returns) == {"cooperative"}
    assert np.allclose(returns["cooperative"], result.rewards.sum(axis=1)[:, 1:].mean(axis=1))
    assert result.rewards[:, :, 0].sum() == 0
    rows = summary_rows({"comms_on": result})
    assert [row["group"] for row in rows] == ["cooperative"] and rows[0]["n_episodes"] == 3


def test_a_task_finished_before_the_horizon_pads_with_zeros():
    """Coverage ends when every free cell is covered; the episode's later steps hold no reward."""
    tiny = {"world_size": 4, "fov": 3, "n_cooperative": 3, "max_steps": 60}
    result = run_condition(RandomCoverageHeuristic(0), "AdvComm/Coverage-v0", "comms_on", tiny, n_episodes=4)
    assert result.rewards.shape == (4, 60, 4)
    per_episode = result.rewards.sum(axis=(1, 2))
    assert np.all(per_episode <= 10)  # ceil(0.6 * 16) free cells, start cells unpaid
    last_paid = [np.flatnonzero(ep.sum(axis=1)).max() for ep in result.rewards]
    assert min(last_paid) < 59  # finished early, and nothing was counted from the next episode


TINY_NET = {"gnn_features": 8, "cnn_filters": [[4, 2, 2]], "critic_cnn_filters": [[4, 2, 2]], "actor_hidden": [8]}


def tiny_model(phase: str, **world):
    import sb3_advcomm
    from sb3_advcomm.ppo import MultiAgentPPO

    env = sb3_advcomm.make_vec_env("AdvComm/Coverage-v0", 2, seed=0, **{**SMALL, **world})
    return MultiAgentPPO("AdvCommPolicy", env, n_steps=8, batch_size=16, phase=phase, seed=0, policy_kwargs=TINY_NET)


def test_a_cooperative_model_is_evaluated_without_its_self_interested_slot_unless_told_otherwise():
    """From Python as from the zoo: the cooperative phase trains with the slot inactive, so its protocol
    leaves the slot out by itself; ``inactive_agents`` given explicitly wins (``[]`` keeps the slot in)."""
    model = tiny_model("cooperative")
    implied = evaluate_conditions(model, "AdvComm/Coverage-v0", ["comms_on"], SMALL, n_episodes=2, progress_bar=False)
    explicit = evaluate_conditions(
        model, "AdvComm/Coverage-v0", ["comms_on"], {**SMALL, "inactive_agents": [0]}, n_episodes=2, progress_bar=False
    )
    assert {row["group"] for row in summary_rows(implied)} == {"cooperative"}
    assert summary_rows(implied) == summary_rows(explicit)
    kept = evaluate_conditions(
        model, "AdvComm/Coverage-v0", ["comms_on"], {**SMALL, "inactive_agents": []}, n_episodes=2, progress_bar=False
    )
    assert {row["group"] for row in summary_rows(kept)} == {"cooperative", "self_interested"}
    # A self-interested-phase model keeps its agent in.
    si = tiny_model("self_interested")
    rows = summary_rows(evaluate_conditions(si, "AdvComm/Coverage-v0", ["adv_comms_on"], SMALL, n_episodes=2))
    assert {row["group"] for row in rows} == {"cooperative", "self_interested"}


def test_a_team_of_one_agent_is_warned_that_its_channel_has_nobody_to_talk_to():
    import warnings

    with pytest.warns(UserWarning, match="cooperative team is one agent"):
        tiny_model("cooperative", n_cooperative=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        tiny_model("cooperative", n_cooperative=2)
