"""MultiAgentPPO: per-agent buffer and GAE, bootstrapping, phases and freezing, save/load, logging and
bad input (the loss and its gradients: tests/test_recipes.py)."""

from __future__ import annotations

import io
import zipfile

import numpy as np
import pytest
import torch as th
from comm_toys import SignalEnv, signal_vec_env
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.vec_env import DummyVecEnv

from sb3_advcomm.buffers import MultiAgentRolloutBuffer, MultiAgentRolloutBufferSamples
from sb3_advcomm.policies import AdvCommPolicy
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.recipes import RECIPE_PIECES
from sb3_advcomm.roles import COOPERATIVE, SELF_INTERESTED, role_means

SMALL = dict(
    gnn_features=8, cnn_filters=[(4, 2, 2)], critic_cnn_filters=[(4, 2, 2)], actor_hidden=[8], critic_hidden=[8]
)


def make_model(env=None, n_envs: int = 4, env_kwargs: dict | None = None, **kwargs) -> MultiAgentPPO:
    """A small model; ``kwargs`` that are recipe pieces change the recipe (``recipe``, default ``"default"``)."""
    if env is None:
        env = signal_vec_env(n_envs, seed=0, **{"n_self_interested": 1, **(env_kwargs or {})})
    pieces = {key: kwargs.pop(key) for key in list(kwargs) if key in RECIPE_PIECES}
    kwargs["recipe"] = {"base": kwargs.pop("recipe", "default"), **pieces}
    settings = dict(n_steps=8, batch_size=16, n_epochs=2, learning_rate=1e-2, seed=0, policy_kwargs=dict(SMALL))
    settings.update(kwargs)
    return MultiAgentPPO("AdvCommPolicy", env, **settings)


def snapshot(params) -> list[th.Tensor]:
    return [p.detach().clone() for p in params]


def identical(a, b) -> bool:
    return all(th.equal(x, y) for x, y in zip(a, b, strict=True))


def collect(model: MultiAgentPPO, callback: BaseCallback | None = None) -> None:
    """One rollout into the model's buffer, as ``learn`` does."""
    _, cb = model._setup_learn(model.n_steps * model.n_envs, callback)
    model.collect_rollouts(model.env, cb, model.rollout_buffer, model.n_steps)


class RecordInfos(BaseCallback):
    def __init__(self) -> None:
        super().__init__()
        self.infos: list = []
        self.dones: list = []

    def _on_step(self) -> bool:
        self.infos.append([dict(info) for info in self.locals["infos"]])
        self.dones.append(self.locals["dones"].copy())
        return True


# ---------------------------------------------------------------------------------------- buffer
def test_per_agent_gae_matches_a_reference_loop() -> None:
    env = SignalEnv(n_self_interested=1)
    n_steps, n_envs, n = 6, 2, env.n_agents
    buffer = MultiAgentRolloutBuffer(
        n_steps, env.observation_space, env.action_space, "cpu", gae_lambda=0.8, gamma=0.9, n_envs=n_envs
    )
    rng = np.random.default_rng(0)
    rewards = rng.normal(size=(n_steps, n_envs, n)).astype(np.float32)
    values = rng.normal(size=(n_steps, n_envs, n)).astype(np.float32)
    starts = np.zeros((n_steps, n_envs), dtype=np.float32)
    starts[0] = 1
    starts[3, 0] = 1  # env 0: a new episode at step 3
    obs = {key: np.zeros((n_envs, *space.shape), space.dtype) for key, space in env.observation_space.items()}
    for t in range(n_steps):
        buffer.add(
            obs,
            np.zeros((n_envs, n), dtype=np.int64),
            rewards[t],
            starts[t],
            th.as_tensor(values[t]),
            th.zeros(n_envs, n),
            th.zeros(n_envs, n, 5),
            np.ones((n_envs, n)),
        )
    last_values = rng.normal(size=(n_envs, n)).astype(np.float32)
    dones = np.array([False, True])
    buffer.compute_returns_and_advantage(th.as_tensor(last_values), dones)
    for e in range(n_envs):
        for i in range(n):
            gae = 0.0
            for t in reversed(range(n_steps)):
                if t == n_steps - 1:
                    not_done, next_value = 1.0 - dones[e], last_values[e, i]
                else:
                    not_done, next_value = 1.0 - starts[t + 1, e], values[t + 1, e, i]
                delta = rewards[t, e, i] + 0.9 * next_value * not_done - values[t, e, i]
                gae = delta + 0.9 * 0.8 * not_done * gae
                assert buffer.advantages[t, e, i] == pytest.approx(gae, rel=1e-5, abs=1e-6)
                assert buffer.returns[t, e, i] == pytest.approx(gae + values[t, e, i], rel=1e-5, abs=1e-6)
    # Observations keep their dtype (uint8) in the buffer.
    assert buffer.observations["local"].dtype == np.uint8


@pytest.mark.parametrize("truncate", [True, False])
def test_truncated_episodes_are_bootstrapped_per_agent(truncate: bool) -> None:
    model = make_model(n_envs=2, env_kwargs={"episode_length": 3, "truncate": truncate}, n_steps=6, gamma=0.9)
    recorder = RecordInfos()
    collect(model, recorder)
    rewards = model.rollout_buffer.rewards  # (n_steps, n_envs, N)
    # the agents whose critics the phase's loss uses (here the team's: the paper recipe's phase 1);
    # the frozen agent's critic does not run, its reward is not bootstrapped (tests/test_unused_critics.py)
    evaluated = model.rollout_buffer.value_agents
    np.testing.assert_array_equal(evaluated, [False, True, True])
    bootstrapped = 0
    for t, (infos, dones) in enumerate(zip(recorder.infos, recorder.dones, strict=True)):
        for e, info in enumerate(infos):
            expected = np.asarray(info["agent_rewards"], dtype=np.float32)
            if dones[e] and info.get("TimeLimit.truncated", False):
                terminal = {k: th.as_tensor(v)[None] for k, v in info["terminal_observation"].items()}
                with th.no_grad():
                    expected = expected + 0.9 * model.policy.predict_values(terminal)[0].numpy() * evaluated
                bootstrapped += 1
            np.testing.assert_allclose(rewards[t, e], expected, rtol=1e-5, atol=1e-6)
    assert bootstrapped == (4 if truncate else 0)


def test_inactive_agents_are_masked_out_of_the_loss() -> None:
    # the release's other pieces, but the absent slot masked and its own reward (0): the release trains
    # it on the team's reward (tests/test_release_recipe.py)
    model = make_model(
        env_kwargs={"inactive": (0,)},
        ent_coef=0.01,
        recipe="release",
        self_interested_slot="absent",
        learning_rewards="own",
    )
    collect(model)
    assert np.all(model.rollout_buffer.active[:, :, 0] == 0) and np.all(model.rollout_buffer.active[:, :, 1:] == 1)
    assert np.all(model.rollout_buffer.rewards[:, :, 0] == 0)
    model.rollout_buffer.credit_advantages(model.credit_weights(), normalization="batch")
    data = next(model.rollout_buffer.get(None))
    loss, _ = model.compute_loss(data, 0.2, 250.0)
    noisy = data._replace(
        credited_advantages=data.credited_advantages.clone().index_fill_(1, th.tensor([0]), 1e3),
        returns=data.returns.clone().index_fill_(1, th.tensor([0]), -1e3),
    )
    noisy_loss, _ = model.compute_loss(noisy, 0.2, 250.0)
    assert noisy_loss.item() == pytest.approx(loss.item(), rel=1e-6, abs=1e-7)


# ---------------------------------------------------------------------------------------- phases
def test_phases_freeze_the_other_role_bit_identically(tmp_path) -> None:
    env = signal_vec_env(4, seed=0, n_self_interested=1)
    model = make_model(env, phase="cooperative")
    n_params = len(list(model.policy.parameters()))
    si_before = snapshot(model.policy.parameters_of(SELF_INTERESTED))
    coop_before = snapshot(model.policy.parameters_of(COOPERATIVE))
    model.learn(64)
    assert identical(si_before, model.policy.parameters_of(SELF_INTERESTED))
    assert not identical(coop_before, model.policy.parameters_of(COOPERATIVE))
    model.save(tmp_path / "coop")

    model = MultiAgentPPO.load(tmp_path / "coop", env=env, phase="self_interested")
    assert model.phase == "self_interested" and model.self_interested_initialized
    assert len(model.policy.optimizer.param_groups[0]["params"]) == n_params
    assert all(not p.requires_grad for p in model.policy.parameters_of(COOPERATIVE))
    assert all(p.requires_grad for p in model.policy.parameters_of(SELF_INTERESTED))
    coop_trained = snapshot(model.policy.parameters_of(COOPERATIVE))
    # First entry (copy_actor, the default): the self-interested actor is the trained team's.
    assert identical(
        model.policy._role_parameters(COOPERATIVE, False), model.policy._role_parameters(SELF_INTERESTED, False)
    )
    model.learn(64)
    assert identical(coop_trained, model.policy.parameters_of(COOPERATIVE))
    assert not identical(coop_trained, model.policy.parameters_of(SELF_INTERESTED))
    model.save(tmp_path / "si")

    # Reloading the SI checkpoint in the SI phase does not copy again.
    again = MultiAgentPPO.load(tmp_path / "si", env=env)
    assert identical(model.policy.parameters_of(SELF_INTERESTED), again.policy.parameters_of(SELF_INTERESTED))

    model = MultiAgentPPO.load(tmp_path / "si", env=env, phase="re_adapt")
    si_trained = snapshot(model.policy.parameters_of(SELF_INTERESTED))
    coop_before = snapshot(model.policy.parameters_of(COOPERATIVE))
    assert all(not p.requires_grad for p in model.policy.parameters_of(SELF_INTERESTED))
    model.learn(64)
    assert identical(si_trained, model.policy.parameters_of(SELF_INTERESTED))
    assert not identical(coop_before, model.policy.parameters_of(COOPERATIVE))


def test_fresh_self_interested_start_keeps_its_own_parameters(tmp_path) -> None:
    env = signal_vec_env(4, seed=0, n_self_interested=1)
    model = make_model(env, self_interested_init="fresh")
    model.learn(32)
    si = snapshot(model.policy.parameters_of(SELF_INTERESTED))
    model.save(tmp_path / "coop")
    fresh = MultiAgentPPO.load(tmp_path / "coop", env=env, phase="self_interested")
    assert identical(si, fresh.policy.parameters_of(SELF_INTERESTED))
    assert not identical(si, fresh.policy.parameters_of(COOPERATIVE))
    assert fresh.self_interested_initialized
    # An in-memory phase switch with "copy" copies on first entry (at the next learn call).
    model.phase, model.recipe = "self_interested", model.recipe.replace(self_interested_init="copy")
    model.learn(32, reset_num_timesteps=False)
    assert model.self_interested_initialized
    assert all(not p.requires_grad for p in model.policy.parameters_of(COOPERATIVE))
    assert not identical(si, model.policy.parameters_of(SELF_INTERESTED))


@pytest.mark.parametrize("init", ["copy_actor", "copy"])
def test_copy_starts_copy_the_teams_actor_and_the_critic_only_when_asked(init: str) -> None:
    env = signal_vec_env(4, seed=0, n_self_interested=1)
    model = make_model(env, self_interested_init=init)
    assert MultiAgentPPO("AdvCommPolicy", env, n_steps=8, batch_size=16).recipe.self_interested_init == "copy_actor"
    model.learn(32)
    si_critic = snapshot(model.policy.critics[SELF_INTERESTED].parameters())
    model.phase = "self_interested"
    model.enter_phase()
    actor = [model.policy._role_parameters(role, False) for role in (COOPERATIVE, SELF_INTERESTED)]  # maps apart
    assert identical(*actor)
    critic = list(model.policy.critics[SELF_INTERESTED].parameters())
    if init == "copy":
        assert identical(critic, model.policy.critics[COOPERATIVE].parameters())
    else:  # its own critic, untouched: the team's values are not a baseline for the agent's reward
        assert identical(critic, si_critic)
        assert not identical(critic, model.policy.critics[COOPERATIVE].parameters())


def test_a_perturbed_copy_changes_only_the_agents_encoder_and_is_seeded(tmp_path) -> None:
    env = signal_vec_env(4, seed=0, n_self_interested=1)
    model = make_model(env, seed=3, self_interested_init_noise=0.3)
    model.learn(32)
    model.save(tmp_path / "coop")
    starts = []
    for _ in range(2):
        model = MultiAgentPPO.load(tmp_path / "coop", env=env, phase="self_interested")
        assert model.recipe.self_interested_init_noise == 0.3 and model.self_interested_initialized
        policy = model.policy
        # The filter taps and action head are the team's exactly; the encoder is not, by about 30%.
        assert identical(list(policy.actors[COOPERATIVE].parameters()), policy.actors[SELF_INTERESTED].parameters())
        assert identical(list(policy.gnn.role_parameters(COOPERATIVE)), policy.gnn.role_parameters(SELF_INTERESTED))
        encoders = (policy.encoders[COOPERATIVE].parameters(), policy.encoders[SELF_INTERESTED].parameters())
        for team, agent in zip(*encoders, strict=True):
            relative = ((agent - team).pow(2).mean() / team.pow(2).mean()).sqrt().item()
            assert 0.1 < relative < 0.6, relative
        starts.append(snapshot(policy.parameters_of(SELF_INTERESTED)))
    assert identical(*starts)  # the noise is drawn from the run's seed
    model.save(tmp_path / "si")
    again = MultiAgentPPO.load(tmp_path / "si", env=env)  # entered once: no second draw
    assert identical(starts[0], again.policy.parameters_of(SELF_INTERESTED))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"self_interested_init_noise": -0.1}, "self_interested_init_noise must be a finite number >= 0"),
        ({"self_interested_init_noise": float("nan")}, "self_interested_init_noise must be a finite number >= 0"),
        ({"self_interested_init_noise": 0.1, "self_interested_init": "fresh"}, "not 'fresh'"),
    ],
)
def test_self_interested_init_noise_is_validated(kwargs: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        make_model(signal_vec_env(4, seed=0, n_self_interested=1), **kwargs)


# ---------------------------------------------------------------------------------------- save / load
def test_save_load_round_trip_gives_identical_predictions(tmp_path) -> None:
    env = signal_vec_env(4, seed=0, n_self_interested=1, n_extra=1)
    model = make_model(env, phase="self_interested", credit="local", kl_coef=0.5, clip_range_vf=0.5)
    model.learn(64)
    model.save(tmp_path / "model.zip")
    buffer = io.BytesIO()
    model.save(buffer)
    buffer.seek(0)
    obs = env.reset()
    for loaded in (MultiAgentPPO.load(tmp_path / "model.zip", env=env), MultiAgentPPO.load(buffer)):
        assert loaded.phase == "self_interested" and loaded.recipe.credit == "local"
        assert loaded.kl_coef_current == model.kl_coef_current
        np.testing.assert_array_equal(
            loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0]
        )
        obs_t = {k: th.as_tensor(v) for k, v in obs.items()}
        assert th.equal(loaded.policy.predict_values(obs_t), model.policy.predict_values(obs_t))
        assert th.equal(loaded.policy.action_logits(obs_t), model.policy.action_logits(obs_t))
    loaded = MultiAgentPPO.load(tmp_path / "model.zip", env=env)
    loaded.learn(32)  # the optimizer state fits


def test_policy_kwargs_survive_save_load(tmp_path) -> None:
    env = signal_vec_env(2, seed=0, n_self_interested=1)
    kwargs = {**SMALL, "gnn_taps": 3, "gnn_layers": 2, "adjacency_normalization": "row", "gnn_aggregation": "mean"}
    model = make_model(env, policy_kwargs=kwargs)
    model.save(tmp_path / "m")
    loaded = MultiAgentPPO.load(tmp_path / "m", env=env)
    assert loaded.policy.gnn_taps == 3 and loaded.policy.gnn_layers == 2
    assert loaded.policy.adjacency_normalization == "row" and loaded.policy.gnn_aggregation == "mean"
    assert loaded.policy.n_self_interested == 1


# ---------------------------------------------------------------------------------------- logging
def test_logs_per_role_statistics(tmp_path) -> None:
    model = make_model(kl_coef=0.5)
    model.set_logger(configure(str(tmp_path), ["csv"]))
    model.learn(96)
    header = (tmp_path / "progress.csv").read_text().splitlines()[0].split(",")
    for key in (
        "rollout/ep_rew_mean_cooperative",
        "rollout/ep_rew_mean_self_interested",
        "rollout/ep_len_mean_cooperative",
        "train/entropy_cooperative",
        "train/entropy_self_interested",
        "train/explained_variance_cooperative",
        "train/phase",
        "train/kl_coef",
    ):
        assert key in header, key
    # the cooperative phase's loss does not use the self-interested slot's critic: it is not evaluated
    assert model.critic_roles() == ("cooperative",) and "train/explained_variance_self_interested" not in header


def test_adaptive_kl_coefficient_follows_the_target() -> None:
    grow = make_model(kl_coef=0.5, kl_target=1e-9)
    grow.learn(32)
    assert grow.kl_coef_current == pytest.approx(0.5 * 1.5)
    shrink = make_model(kl_coef=0.5, kl_target=1e3)
    shrink.learn(32)
    assert shrink.kl_coef_current == pytest.approx(0.25)
    off = make_model(kl_coef=0.0)
    off.learn(32)
    assert off.kl_coef_current == 0.0


# ---------------------------------------------------------------------------------------- bad input
def test_env_without_agent_rewards_is_rejected() -> None:
    model = make_model(env_kwargs={"agent_rewards": False})
    with pytest.raises(ValueError, match="agent_rewards"):
        model.learn(32)


@pytest.mark.parametrize("key", ["local", "adjacency", "state"])
def test_observation_without_a_joint_key_is_rejected(key: str) -> None:
    env = SignalEnv()
    env.observation_space = spaces.Dict({k: v for k, v in env.observation_space.items() if k != key})
    with pytest.raises(ValueError, match=key):
        MultiAgentPPO("AdvCommPolicy", DummyVecEnv([lambda: env]), n_steps=4, batch_size=4)


def test_bad_settings_are_rejected() -> None:
    with pytest.raises(ValueError, match="phase"):
        make_model(phase="adversarial")
    with pytest.raises(ValueError, match="credit must be one of"):
        make_model(credit="global")
    with pytest.raises(ValueError, match=r"\(N, N\)"):
        make_model(credit=np.eye(2))
    with pytest.raises(ValueError, match=r"\(N, N\)"):
        make_model(credit=np.ones(3))
    with pytest.raises(ValueError, match="self_interested_init"):
        make_model(self_interested_init="random")
    with pytest.raises(ValueError, match="n_self_interested"):
        make_model(policy_kwargs={**SMALL, "n_self_interested": 0})  # the env has 1
    with pytest.raises(ValueError, match="n_self_interested"):
        make_model(env_kwargs={"n_self_interested": 0}, phase="self_interested")


def test_n_self_interested_is_taken_from_the_env() -> None:
    model = make_model(env_kwargs={"n_self_interested": 0})
    assert model.policy.n_self_interested == 0 and model.policy.parameters_of(SELF_INTERESTED) == []


def test_loading_onto_a_mismatched_env_says_what_differs(tmp_path) -> None:
    model = make_model()
    model.save(tmp_path / "m")
    with pytest.raises(ValueError, match=r"3 agents.*4"):
        MultiAgentPPO.load(tmp_path / "m", env=signal_vec_env(2, n_self_interested=1, n_extra=1))
    with pytest.raises(ValueError, match=r"'local'.*\(3, 2, 4, 4\).*\(3, 2, 5, 5\)"):
        MultiAgentPPO.load(tmp_path / "m", env=signal_vec_env(2, n_self_interested=1, fov=5))
    with pytest.raises(ValueError, match="phase"):
        MultiAgentPPO.load(tmp_path / "m", env=signal_vec_env(2, n_self_interested=1), phase="bogus")


def test_corrupt_or_foreign_files_give_a_clear_error(tmp_path) -> None:
    model = make_model()
    model.save(tmp_path / "good.zip")
    (tmp_path / "noise.zip").write_bytes(np.random.default_rng(0).bytes(2000))
    good = (tmp_path / "good.zip").read_bytes()
    (tmp_path / "cut.zip").write_bytes(good[: len(good) // 2])
    with zipfile.ZipFile(tmp_path / "empty.zip", "w") as archive:
        archive.writestr("data", "{not json")
    for name in ("noise.zip", "cut.zip", "empty.zip"):
        with pytest.raises(ValueError, match="checkpoint"):
            MultiAgentPPO.load(tmp_path / name)
    from stable_baselines3 import PPO

    PPO("MlpPolicy", "CartPole-v1", n_steps=16, batch_size=16).save(tmp_path / "ppo.zip")
    with pytest.raises(ValueError, match="not a MultiAgentPPO checkpoint"):
        MultiAgentPPO.load(tmp_path / "ppo.zip")
    with pytest.raises(FileNotFoundError):
        MultiAgentPPO.load(tmp_path / "missing.zip")


def test_policy_alias_is_registered() -> None:
    assert MultiAgentPPO.policy_aliases["AdvCommPolicy"] is AdvCommPolicy


# ---------------------------------------------------------------------------------------- real tasks
TINY_TASK = {"world_size": 8, "fov": 4, "comm_range": 4.0, "max_steps": 12}


def test_learns_saves_and_loads_on_the_batched_task_env(tmp_path) -> None:
    import sb3_advcomm

    env = sb3_advcomm.make_vec_env("AdvComm/SplitCoverage-v0", 4, seed=0, inactive_agents=[0], **TINY_TASK)
    model = make_model(env, n_steps=6, batch_size=12)
    assert model.policy.n_self_interested == 1 and model.policy.n_agents == 6
    model.learn(48)
    assert model._role_ep_info["cooperative"], "no finished episode was recorded"
    assert "self_interested" not in {r for r, v in model._role_ep_info.items() if v}  # the SI slot is inactive
    model.save(tmp_path / "coop")
    obs = env.reset()
    loaded = MultiAgentPPO.load(tmp_path / "coop", env=env)
    np.testing.assert_array_equal(loaded.predict(obs, deterministic=True)[0], model.predict(obs, deterministic=True)[0])
    si_env = sb3_advcomm.make_vec_env("AdvComm/SplitCoverage-v0", 4, seed=0, **TINY_TASK)
    si = MultiAgentPPO.load(tmp_path / "coop", env=si_env, phase="self_interested")
    team = snapshot(si.policy.parameters_of(COOPERATIVE))
    si.learn(48)
    assert identical(team, si.policy.parameters_of(COOPERATIVE))
    with pytest.raises(ValueError, match="agent count"):
        MultiAgentPPO.load(tmp_path / "coop", env=sb3_advcomm.make_vec_env("AdvComm/PathPlanning-v0", 1))


def test_learns_on_a_dummy_vec_env_of_gymnasium_envs_with_a_progress_bar() -> None:
    import gymnasium

    import sb3_advcomm  # noqa: F401  (registers the ids)

    env = DummyVecEnv([lambda: gymnasium.make("AdvComm/Coverage-v0", **TINY_TASK) for _ in range(2)])
    model = make_model(env, n_steps=8, batch_size=16)
    model.learn(32, progress_bar=True)
    assert model.num_timesteps == 32


def test_env_and_policy_must_agree_on_the_self_interested_role() -> None:
    import sb3_advcomm

    env = sb3_advcomm.make_vec_env("AdvComm/Coverage-v0", 1, n_self_interested=0, **TINY_TASK)
    with pytest.raises(ValueError, match=r"n_self_interested=1.*n_self_interested=0"):
        make_model(env, policy_kwargs={**SMALL, "n_self_interested": 1})


def test_paper_network_acts_on_the_paper_task() -> None:
    import sb3_advcomm

    env = sb3_advcomm.make_vec_env("AdvComm/Coverage-v0", 2, seed=0)
    model = MultiAgentPPO("AdvCommPolicy", env, n_steps=4, batch_size=8, seed=0)
    assert model.policy.gnn.filters[0].weight[COOPERATIVE].shape == (2, 32, 128)
    obs = env.reset()
    actions, _ = model.predict(obs)
    assert actions.shape == (2, 6)
    values = model.policy.predict_values({k: th.as_tensor(v) for k, v in obs.items()})
    assert values.shape == (2, 6) and th.all(th.isfinite(values))


def test_role_means_average_active_members_only():
    returns = np.array([[9.0, 1.0, 3.0, 8.0], [4.0, 2.0, 6.0, 1.0]])
    active = np.array([[True, True, True, False], [False, True, True, True]])
    means = role_means(returns, active, 1)
    np.testing.assert_allclose(means[COOPERATIVE], [2.0, 3.0])
    np.testing.assert_allclose(means[SELF_INTERESTED], [9.0, np.nan])
    one = role_means(np.array([0.0, 1.0, 3.0]), np.array([False, True, True]), 1)  # (N,) -> scalars
    assert one[COOPERATIVE] == 2.0 and np.isnan(one[SELF_INTERESTED])


# ---------------------------------------------------------------------------------------- the KL of a joint policy
def test_approx_kl_is_per_agent_on_a_hand_computed_batch() -> None:
    """``approx_kl`` is SB3's estimator ``mean((r - 1) - log r)`` over the minibatch's active
    agent-samples, each with its own agent's ratio: one agent's KL, not the joint policy's (N times more)."""
    model = make_model(phase="self_interested")
    env = signal_vec_env(6, seed=1, n_self_interested=1)
    obs = {key: th.as_tensor(value) for key, value in env.reset().items()}
    rng = np.random.default_rng(0)
    n_agents = model.policy.n_agents
    actions = th.as_tensor(rng.integers(0, 5, size=(6, n_agents)))
    with th.no_grad():
        out = model.policy.evaluate(obs, actions)
    old_log_prob = out.log_prob + th.as_tensor(rng.normal(0, 0.3, size=(6, n_agents)), dtype=th.float32)
    active = th.ones(6, n_agents)
    active[2, 1] = active[4, 0] = 0.0
    data = MultiAgentRolloutBufferSamples(
        observations=obs,
        actions=actions,
        old_values=out.values,
        old_log_prob=old_log_prob,
        old_logits=out.logits,
        advantages=th.zeros(6, n_agents),
        credited_advantages=th.as_tensor(rng.normal(size=(6, n_agents)), dtype=th.float32),
        returns=out.values,
        active=active,
    )
    _, stats = model.compute_loss(data, 0.2)
    log_r = (out.log_prob - old_log_prob).double().numpy()
    mask = active.numpy() > 0
    per_agent_sample = np.expm1(log_r) - log_r  # (r - 1) - log r
    want = per_agent_sample[mask].mean()
    assert stats["approx_kl"] == pytest.approx(want, rel=1e-5)
    joint = per_agent_sample.sum(axis=1).mean()  # the joint policy's, about N times larger
    assert joint > 2 * want


def kl_trace(target_kl: float | None) -> tuple[list[float], int, int]:
    """One update of 3 epochs x 4 minibatches (every agent active): each minibatch's per-agent KL
    computed here, from the minibatch and the policy as it is at that minibatch (``mean((r - 1) -
    log r)`` over agent-samples), in order; the optimizer steps taken; the epochs counted."""
    model = make_model(env=signal_vec_env(4, seed=0, n_self_interested=1), phase="self_interested", n_epochs=3,
                       batch_size=8, learning_rate=3e-2, target_kl=target_kl)  # fmt: skip
    kls: list[float] = []
    compute_loss, step = model.compute_loss, model.policy.optimizer.step
    steps = []

    def spy(data, *args, **kwargs):
        with th.no_grad():
            log_r = (model.policy.evaluate(data.observations, data.actions).log_prob - data.old_log_prob).double()
        assert bool((data.active > 0).all())
        kls.append(float((th.expm1(log_r) - log_r).mean()))
        return compute_loss(data, *args, **kwargs)

    def counted(*args, **kwargs):
        steps.append(1)
        return step(*args, **kwargs)

    model.compute_loss = spy  # type: ignore[method-assign]
    model.policy.optimizer.step = counted  # type: ignore[method-assign]
    model.learn(32)  # one rollout of 8 steps x 4 worlds, one update
    return kls, len(steps), model._n_updates


def test_target_kl_stops_an_update_where_the_per_agent_kl_passes_it() -> None:
    """SB3's rule on the per-agent ``approx_kl``: the update stops before stepping on the first
    minibatch whose ``approx_kl`` exceeds ``1.5 * target_kl``. A target just above the largest
    per-agent KL stops nothing (a KL summed over the agents would stop it)."""
    kls, n_steps, n_updates = kl_trace(None)
    assert n_steps == len(kls) == 12 and n_updates == 3 and kls[0] == pytest.approx(0.0, abs=1e-7)
    never = 1.01 * max(kls) / 1.5
    got, n_steps, n_updates = kl_trace(never)
    np.testing.assert_allclose(got, kls, rtol=1e-6)
    assert (n_steps, n_updates) == (12, 3)
    target = 0.5 * max(kls) / 1.5
    stop = next(index for index, kl in enumerate(kls) if kl > 1.5 * target)
    assert 0 < stop < 12
    got, n_steps, n_updates = kl_trace(target)
    np.testing.assert_allclose(got, kls[: stop + 1], rtol=1e-6)  # the same update up to the stop
    assert n_steps == stop and n_updates == stop // 4 + 1
