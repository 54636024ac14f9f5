"""The one rollout loop: it reproduces the numbers of the loops it replaced, seeds its episodes as
its callers ask, and its hook sees (and may stop) every step.

The pinned numbers below were produced by the three loops that ``sb3_advcomm.rollouts`` replaced
(``evaluation.run_condition``, ``callbacks.evaluate_roles``, ``interpreter.collect_samples``) before
the change, on a fixed seeded policy whose messages change what agents do.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from scripted import Cycle

from sb3_advcomm.baselines import RandomCoverageHeuristic, _neighbours
from sb3_advcomm.callbacks import evaluate_roles
from sb3_advcomm.envs.vec_env import make_vec_env
from sb3_advcomm.evaluation import run_condition
from sb3_advcomm.interpreter import collect_episode, collect_samples
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.rollouts import PairedSeeds, SpreadEpisodes, Step, rollout

ENV = "AdvComm/Coverage-v0"
SMALL_ENV = {"world_size": 8, "fov": 5, "n_cooperative": 3, "max_steps": 15, "comm_range": 4.0}
NET = dict(gnn_features=8, cnn_filters=[(4, 2, 2)], critic_cnn_filters=[(4, 2, 2)], actor_hidden=[8], critic_hidden=[8])
#: The pinned policy has no sender map (it predates them, and they are not what these tests check).
RECIPE = {"base": "default", "self_interested_sender_map": False}


pytestmark = pytest.mark.usefixtures("one_thread")


def loud_model() -> MultiAgentPPO:
    """An untrained seeded model with loud messages and sharp actions: communication changes actions."""
    env = make_vec_env(ENV, 2, seed=0, **SMALL_ENV)
    model = MultiAgentPPO("AdvCommPolicy", env, n_steps=4, batch_size=8, seed=0, recipe=RECIPE, policy_kwargs=NET)
    with th.no_grad():
        for layer in model.policy.gnn.filters:
            for weight in layer.weight.values():
                weight[1:].mul_(20.0)
        for actor in model.policy.actors.values():
            actor[-1].weight.mul_(5.0)
    return model


@pytest.fixture(scope="module")
def model() -> MultiAgentPPO:
    threads = th.get_num_threads()
    th.set_num_threads(1)
    model = loud_model()
    th.set_num_threads(threads)
    return model


# Since run_condition reseeds its action sampling with ``seed`` (so that a condition does not depend
# on what ran before it), these are the numbers of that protocol; the layouts are the old loop's.
PINNED_PROTOCOL = {
    "comms_on": ([3.0, 1.0, 2 / 3, 14 / 3, 2.0], [5.0, 4.0, 2.0, 3.0, 2.0]),
    "comms_off": ([14 / 3, 14 / 3, 2.0, 11 / 3, 10 / 3], [5.0, 7.0, 3.0, 2.0, 2.0]),
    "adv_comms_off": ([3.0, 1.0, 2 / 3, 5.0, 2.0], [5.0, 7.0, 4.0, 3.0, 2.0]),
}


@pytest.mark.parametrize("condition", sorted(PINNED_PROTOCOL))
def test_protocol_reproduces_the_pinned_group_returns(model, condition) -> None:
    result = run_condition(model, ENV, condition, SMALL_ENV, n_episodes=5, seed=3, n_envs=2)
    returns = result.group_returns()
    cooperative, self_interested = PINNED_PROTOCOL[condition]
    np.testing.assert_allclose(returns["cooperative"], cooperative, rtol=1e-12)
    np.testing.assert_array_equal(returns["self_interested"], self_interested)
    assert result.rewards.shape == (5, 15, 4)


def test_protocol_reproduces_the_pinned_heuristic_and_greedy_returns(model) -> None:
    result = run_condition(RandomCoverageHeuristic(0), ENV, "heuristic", SMALL_ENV, n_episodes=5, seed=3, n_envs=2)
    np.testing.assert_allclose(result.group_returns()["cooperative"], [22 / 3, 11 / 3, 6.0, 9.0, 16 / 3], rtol=1e-12)
    np.testing.assert_array_equal(result.group_returns()["self_interested"], [6.0, 13.0, 2.0, 1.0, 9.0])
    th.manual_seed(7)
    greedy = run_condition(model, ENV, "comms_on", SMALL_ENV, n_episodes=3, seed=3, n_envs=2, deterministic=True)
    np.testing.assert_allclose(
        greedy.group_returns()["cooperative"], [1.0, 0.0, 2 / 3], rtol=1e-12
    )  # greedy: unchanged
    np.testing.assert_array_equal(greedy.group_returns()["self_interested"], [7.0, 2.0, 2.0])


PINNED_ROLES = {
    True: [[2, 1, 1, 0], [3, 4, 2, 1], [2, 0, 1, 0], [0, 5, 3, 2], [1, 2, 0, 3], [1, 1, 0, 0], [1, 2, 3, 1]],
    False: [[2, 1, 1, 0], [3, 7, 0, 4], [5, 1, 5, 1], [1, 6, 8, 2], [1, 4, 3, 6], [5, 0, 3, 3], [1, 5, 2, 2]],
}


@pytest.mark.parametrize("deterministic", [True, False])
def test_training_evaluation_reproduces_the_pinned_returns(model, deterministic) -> None:
    env = make_vec_env(ENV, 3, monitor=False, early_termination=False, ensure_connectivity=False, **SMALL_ENV)
    th.manual_seed(11)
    result = evaluate_roles(model, env, 7, 1, seed=5, deterministic=deterministic)
    np.testing.assert_array_equal(result.agent_returns, PINNED_ROLES[deterministic])
    np.testing.assert_array_equal(result.lengths, 15)


def test_interpreter_sampling_reproduces_the_pinned_samples(model) -> None:
    th.manual_seed(0)
    samples = collect_samples(model.policy, ENV, "adv_comms_on", SMALL_ENV, n_samples=60, seed=1, n_envs=4)
    assert len(samples) == 80 and int(samples.self_interested.sum()) == 20
    assert int((samples.episode * 100 + samples.step).sum()) == 83320
    assert int((samples.agent * samples.step).sum()) == 780
    assert int(samples.targets.sum()) == 253 and int(samples.positions.sum()) == 479
    np.testing.assert_allclose(samples.messages.astype(np.float64).sum(), 195.26565600931644, rtol=1e-6)
    samples = collect_samples(
        model.policy, ENV, "comms_on", SMALL_ENV, n_samples=60, seed=2, n_envs=3, source="gnn", target="global"
    )
    assert len(samples) == 80 and int((samples.episode * 100 + samples.step).sum()) == 65704
    assert int(samples.targets.sum()) == 508 and int(samples.positions.sum()) == 461
    assert int(samples.masks.sum()) == 1074
    np.testing.assert_allclose(samples.messages.astype(np.float64).sum(), 636.7822515591979, rtol=1e-6)
    episode = collect_episode(model.policy, ENV, "adv_comms_on", SMALL_ENV, seed=4)
    assert len(episode) == 60 and set(episode.episode.tolist()) == {4} and int(episode.step.sum()) == 420
    assert int(episode.targets.sum()) == 183 and int(episode.positions.sum()) == 476
    np.testing.assert_allclose(episode.messages.astype(np.float64).sum(), 167.5834134966135, rtol=1e-6)


# ---------------------------------------------------------------------------------------- the loop itself


class FirstFresh:
    """Deterministic coverage from the observation alone: the first uncovered free neighbour, else the
    first free one (so a world's episode does not depend on the other worlds of its batch)."""

    def predict(self, observation, state=None, episode_start=None, deterministic=False):
        local = observation["local"]
        free = _neighbours(local[:, :, 0]) == 0
        fresh = free & (_neighbours(local[:, :, 1]) == 0)
        choice = np.where(fresh.any(axis=-1, keepdims=True), fresh, free)
        return np.where(choice.any(axis=-1), 1 + choice.argmax(axis=-1), 0), None


TINY_ENV = {"world_size": 5, "fov": 3, "n_cooperative": 3, "max_steps": 40}


def test_paired_episodes_are_in_seed_order_whatever_world_finishes_first() -> None:
    """Tiny coverage worlds finish at different steps; episode e is still the world seeded seed + e."""
    env = make_vec_env(ENV, 4, monitor=False, early_termination=False, **TINY_ENV)
    batched = rollout(FirstFresh(), env, PairedSeeds(10, 6), max_steps=40)
    assert batched.keys.tolist() == list(range(10, 16))
    assert len(set(batched.lengths.tolist())) > 1  # they did finish at different steps
    assert batched.lengths.tolist() != sorted(batched.lengths.tolist())  # and not in key order
    for episode in range(6):
        single_env = make_vec_env(ENV, 1, monitor=False, early_termination=False, **TINY_ENV)
        single = rollout(FirstFresh(), single_env, PairedSeeds(10 + episode, 1), max_steps=40)
        np.testing.assert_array_equal(batched.rewards[episode], single.rewards[0])


def test_spread_episodes_follow_evaluate_policy_and_keys_count_per_world() -> None:
    env = make_vec_env(ENV, 3, monitor=False, early_termination=False, ensure_connectivity=False, **SMALL_ENV)
    result = rollout(Cycle(), env, SpreadEpisodes(7, seed=5))
    # worlds 0, 1, 2 run 2, 2, 3 episodes of 15 steps; keys seed + k * n_envs + world
    assert sorted(result.keys.tolist()) == [5, 6, 7, 8, 9, 10, 13]
    assert result.lengths.tolist() == [15] * 7 and result.returns().shape == (7, 4)


def test_the_hook_sees_every_step_before_the_env_and_can_stop() -> None:
    env = make_vec_env(ENV, 2, monitor=False, early_termination=False, ensure_connectivity=False, **SMALL_ENV)
    seen = []

    def hook(step: Step) -> bool:
        seen.append((step.t, step.keys.tolist(), step.recording.tolist(), step.actions.copy()))
        return len(seen) == 20

    result = rollout(Cycle(), env, PairedSeeds(0), max_steps=15, hook=hook)
    assert [t for t, *_ in seen] == list(range(15)) + list(range(5))
    assert seen[0][1] == [0, 1] and seen[15][1] == [2, 3]  # the second batch of episodes
    assert len(result) == 2 and result.keys.tolist() == [0, 1]  # the stopped batch records nothing
    assert np.array_equal(seen[0][3], np.full((2, 4), 4))


def test_fixed_length_refuses_early_termination() -> None:
    env = make_vec_env(ENV, 2, monitor=False, early_termination=True, **TINY_ENV)
    with pytest.raises(ValueError, match="early_termination=False"):
        rollout(RandomCoverageHeuristic(0), env, SpreadEpisodes(2), fixed_length=True)
    with pytest.raises(ValueError, match="n_episodes"):
        rollout(RandomCoverageHeuristic(0), env, PairedSeeds(0, 0))
