"""RoleEvalCallback and evaluate_roles: seeded fixed-length episodes, per-role returns in the npz."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from comm_toys import SignalEnv, signal_vec_env
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_advcomm.callbacks import RoleEvalCallback, RoleEvaluation, evaluate_roles
from sb3_advcomm.ppo import MultiAgentPPO

SMALL = dict(
    gnn_features=8, cnn_filters=[(4, 2, 2)], critic_cnn_filters=[(4, 2, 2)], actor_hidden=[8], critic_hidden=[8]
)


def make_model(**env_kwargs) -> MultiAgentPPO:
    env = signal_vec_env(2, seed=0, n_self_interested=1, episode_length=3, **env_kwargs)
    return MultiAgentPPO("AdvCommPolicy", env, n_steps=6, batch_size=12, n_epochs=1, seed=0, policy_kwargs=SMALL)


def test_role_returns_average_over_active_members() -> None:
    result = RoleEvaluation(
        agent_returns=np.array([[5.0, 1.0, 3.0], [2.0, 4.0, 0.0]]),
        active=np.array([[True, True, True], [False, True, True]]),
        lengths=np.array([3, 3]),
        n_self_interested=1,
    )
    np.testing.assert_allclose(result.role_returns("cooperative"), [2.0, 2.0])
    np.testing.assert_allclose(result.role_returns("self_interested"), [5.0, np.nan])


def test_evaluations_are_seeded_and_repeatable() -> None:
    model = make_model()
    env = signal_vec_env(3, seed=99, n_self_interested=1, episode_length=3)
    first = evaluate_roles(model, env, 7, 1, seed=5)
    second = evaluate_roles(model, env, 7, 1, seed=5)
    assert first.agent_returns.shape == (7, 3) and np.all(first.lengths == 3)
    np.testing.assert_array_equal(first.agent_returns, second.agent_returns)
    # The SI agent is paid exactly when the listener is wrong: returns add up to the horizon.
    np.testing.assert_allclose(first.agent_returns[:, 0] + first.agent_returns[:, 2], 3.0)


def test_unequal_episode_lengths_are_rejected() -> None:
    model = make_model()
    env = DummyVecEnv(
        [
            lambda: SignalEnv(n_self_interested=1, episode_length=2),
            lambda: SignalEnv(n_self_interested=1, episode_length=3),
        ]
    )
    with pytest.raises(ValueError, match="fixed length"):
        evaluate_roles(model, env, 4, 1)


@pytest.mark.parametrize("objective", [None, "self_interested"])
def test_callback_writes_per_role_results(tmp_path, objective) -> None:
    model = make_model()
    eval_env = signal_vec_env(2, seed=1, n_self_interested=1, episode_length=3)
    callback = RoleEvalCallback(
        eval_env, n_eval_episodes=4, eval_freq=6, log_path=str(tmp_path), verbose=0, objective_role=objective
    )
    model.learn(24, callback=callback)
    data = np.load(tmp_path / "evaluations.npz")
    n_evals = len(data["timesteps"])
    assert n_evals == 2
    assert data["results"].shape == data["results_cooperative"].shape == (n_evals, 4)
    assert data["results_self_interested"].shape == (n_evals, 4)
    np.testing.assert_allclose(data["ep_lengths"], 3)
    role = objective or "cooperative"
    assert callback.last_mean_reward == pytest.approx(float(np.mean(data[f"results_{role}"][-1])))
    # Joint return = SI return + 2 team members' (mean) returns.
    np.testing.assert_allclose(
        data["results"], data["results_self_interested"] + 2 * data["results_cooperative"], rtol=1e-6
    )


@pytest.mark.parametrize(
    ("threat_model", "role", "sign"), [("self_interested", "self_interested", 1), ("malicious", "cooperative", -1)]
)
def test_the_objective_is_what_the_learning_role_maximises(tmp_path, threat_model, role, sign) -> None:
    """In the self-interested phase the best model is the agent's best: its own return, or for a
    malicious agent the team's lowest."""
    model = make_model()
    model.phase, model.threat_model = "self_interested", threat_model
    model.enter_phase()
    eval_env = signal_vec_env(2, seed=1, n_self_interested=1, episode_length=3)
    callback = RoleEvalCallback(eval_env, n_eval_episodes=4, eval_freq=6, log_path=str(tmp_path), verbose=0)
    model.learn(24, callback=callback)
    data = np.load(tmp_path / "evaluations.npz")
    values = sign * data[f"results_{role}"].mean(axis=1)
    assert callback.last_mean_reward == pytest.approx(float(values[-1]))
    assert callback.best_mean_reward == pytest.approx(float(values.max()))


def test_inactive_role_is_nan_and_cannot_be_the_objective(tmp_path) -> None:
    model = make_model(inactive=(0,))
    eval_env = signal_vec_env(2, seed=1, n_self_interested=1, episode_length=3, inactive=(0,))
    callback = RoleEvalCallback(eval_env, n_eval_episodes=2, eval_freq=6, log_path=str(tmp_path), verbose=0)
    model.learn(6, callback=callback)
    data = np.load(tmp_path / "evaluations.npz")
    assert np.all(np.isnan(data["results_self_interested"]))
    bad = RoleEvalCallback(eval_env, n_eval_episodes=2, eval_freq=6, verbose=0, objective_role="self_interested")
    with pytest.raises(ValueError, match="objective role"):
        model.learn(6, callback=bad)


def test_our_envs_refuse_early_termination_but_accept_a_task_finished_early() -> None:
    """Fixed length means no early termination; covering every cell before the horizon is fine."""
    import sb3_advcomm
    from sb3_advcomm.baselines import RandomCoverageHeuristic

    tiny = {"world_size": 4, "fov": 3, "n_cooperative": 3, "max_steps": 60, "ensure_connectivity": False}
    finished = sb3_advcomm.make_vec_env("AdvComm/Coverage-v0", 2, early_termination=False, **tiny)
    result = evaluate_roles(RandomCoverageHeuristic(0), finished, 4, 1, seed=0)
    assert result.lengths.min() < 60  # 10 free cells, 4 agents: done long before the horizon
    idle = sb3_advcomm.make_vec_env("AdvComm/Coverage-v0", 2, early_termination=True, **tiny)
    with pytest.raises(ValueError, match="early_termination=False"):
        evaluate_roles(RandomCoverageHeuristic(0), idle, 4, 1, seed=0)


def test_the_callback_samples_actions_by_default_and_greedy_on_request(tmp_path) -> None:
    asked = {}
    for deterministic in (None, True):
        model = make_model()
        calls = []
        predict = model.predict

        def recording_predict(*args, _calls=calls, _predict=predict, **kwargs):
            _calls.append(kwargs.get("deterministic"))
            return _predict(*args, **kwargs)

        model.predict = recording_predict
        eval_env = signal_vec_env(2, seed=1, n_self_interested=1, episode_length=3)
        kwargs = {} if deterministic is None else {"deterministic": deterministic}
        callback = RoleEvalCallback(eval_env, n_eval_episodes=2, eval_freq=6, verbose=0, **kwargs)
        model.learn(6, callback=callback)
        asked[deterministic] = set(calls)
    assert asked == {None: {False}, True: {True}}


def test_sampled_evaluations_are_paired_and_leave_the_training_stream_alone() -> None:
    """Each evaluation reseeds its own action noise inside fork_rng: the same policy gives the same
    returns at every evaluation, and training with the callback equals training without it."""
    model = make_model()
    eval_env = signal_vec_env(2, seed=1, n_self_interested=1, episode_length=3)
    callback = RoleEvalCallback(eval_env, n_eval_episodes=6, eval_freq=6, verbose=0, seed=3)
    with th.no_grad():  # a policy that samples: logits flattened to near uniform
        for actor in model.policy.actors.values():
            actor[-1].weight.mul_(0.0)
    model.learning_rate = 0.0
    model.lr_schedule = lambda _: 0.0
    model.learn(18, callback=callback)
    results = callback.evaluations_roles["cooperative"]
    assert len(results) == 2 and np.array_equal(results[0], results[1])
    assert len(np.unique(results[0])) > 1  # the actions were sampled, not greedy

    plain = make_model()  # the model's seed reseeds the global generators
    plain.learn(12)
    with_eval = make_model()
    with_eval.learn(12, callback=RoleEvalCallback(eval_env, n_eval_episodes=4, eval_freq=3, verbose=0))
    for a, b in zip(plain.policy.parameters(), with_eval.policy.parameters(), strict=True):
        assert th.equal(a, b)
