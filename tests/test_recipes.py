"""Recipes: the paper's gradient exactly (against SPEC.md section 4, derived here, not from the code),
under the ``"default"`` and the ``"paper"`` recipe; the release's trainer piece by piece (against
SPEC.md section 4a on a fixed small batch); the recipe as one frozen, validated config object,
resolved once, saved with the model, and the models saved under the old names read field by field."""

from __future__ import annotations

import dataclasses
import inspect
import io
import json
import math
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch as th
from comm_toys import signal_vec_env

import sb3_advcomm
from sb3_advcomm import ppo as ppo_module
from sb3_advcomm import recipes as recipes_module
from sb3_advcomm.buffers import MultiAgentRolloutBuffer, MultiAgentRolloutBufferSamples
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.recipes import RECIPE_PIECES, RECIPES, Recipe, as_recipe
from sb3_advcomm.roles import COOPERATIVE, SELF_INTERESTED, credit_matrix

SMALL = dict(
    gnn_features=8, cnn_filters=[(4, 2, 2)], critic_cnn_filters=[(4, 2, 2)], actor_hidden=[8], critic_hidden=[8]
)
N = 4  # self-interested agent, speaker, listener, one idle team member


def make_model(
    phase: str = "cooperative", inactive: tuple = (), n_envs: int = 4, recipe: str = "default", **kwargs
) -> MultiAgentPPO:
    """A small model; ``kwargs`` that are recipe pieces change the recipe ``recipe``."""
    env = signal_vec_env(n_envs, seed=0, n_self_interested=1, n_extra=1, inactive=inactive, episode_length=4)
    pieces = {key: kwargs.pop(key) for key in list(kwargs) if key in RECIPE_PIECES}
    settings = dict(n_steps=8, batch_size=32, n_epochs=2, learning_rate=1e-2, seed=0, policy_kwargs=dict(SMALL))
    settings.update(kwargs)
    model = MultiAgentPPO("AdvCommPolicy", env, phase=phase, recipe={"base": recipe, **pieces}, **settings)
    model.enter_phase()
    return model


def record_updates(model: MultiAgentPPO) -> list[tuple[list[th.Tensor], list[th.Tensor | None]]]:
    """Wrap the optimizer: before each step, record the parameters and their (final) gradients."""
    params = list(model.policy.parameters())
    records: list = []
    original = model.policy.optimizer.step

    def step(*args, **kwargs):
        records.append(
            ([p.detach().clone() for p in params], [None if p.grad is None else p.grad.clone() for p in params])
        )
        return original(*args, **kwargs)

    model.policy.optimizer.step = step  # type: ignore[method-assign]
    return records


def paper_advantages(raw: np.ndarray, active: np.ndarray, phase: str, normalization: str) -> np.ndarray:
    """SPEC.md section 4: every agent's log-probability weighted by the learning role's summed raw
    advantage (the team's in the team phases, the self-interested agent's in phase 2), then the
    normalisation under test."""
    members = [0] if phase == SELF_INTERESTED else [1, 2, 3]
    summed = (raw[:, members] * active[:, members]).sum(axis=1)
    credited = np.repeat(summed[:, None], N, axis=1)
    mask = active > 0
    if normalization == "batch":  # one mean and one (population) std over every active entry
        credited = (credited - credited[mask].mean()) / max(credited[mask].std(), 1e-4)
    elif normalization == "scale":  # divided by the pooled root mean square, no mean removed
        credited = credited / max(np.sqrt(np.mean(credited[mask] ** 2)), 1e-4)
    elif normalization == "minibatch":  # per agent, sample std (the whole batch is one minibatch here)
        for j in range(N):
            values = credited[mask[:, j], j]
            if values.size:
                credited[:, j] = (credited[:, j] - values.mean()) / (values.std(ddof=1) + 1e-8)
    return credited * active


def hand_gradient(model: MultiAgentPPO, params: list[th.Tensor], data, credited: np.ndarray, clip: float):
    """The clipped surrogate's gradient written as the paper's estimator with PPO's indicator:
    ``-sum_j 1/|B_j| sum_b 1[unclipped side] C_bj r_bj grad log pi_j``, at parameters ``params``."""
    policy = model.policy
    with th.no_grad():
        for p, value in zip(policy.parameters(), params, strict=True):
            p.copy_(value)
    policy.optimizer.zero_grad()
    log_prob = policy.evaluate(data.observations, data.actions).log_prob
    ratio = th.exp(log_prob - data.old_log_prob)
    r = ratio.detach().numpy()
    active = data.active.numpy()
    unclipped = ((credited > 0) & (r < 1 + clip)) | ((credited < 0) & (r > 1 - clip))
    weight = credited * unclipped * active / np.maximum(active.sum(axis=0), 1)
    (-(th.as_tensor(weight, dtype=th.float32) * ratio).sum()).backward()
    grads = [None if p.grad is None else p.grad.clone() for p in policy.parameters()]
    policy.optimizer.zero_grad()
    return grads, int((~unclipped & (active > 0) & (credited != 0)).sum())


def clip_total_norm(grads: list[th.Tensor | None], max_norm: float | None) -> list[th.Tensor | None]:
    if max_norm is None:
        return grads
    total = math.sqrt(sum(float((g.double() ** 2).sum()) for g in grads if g is not None))
    scale = min(1.0, max_norm / (total + 1e-6))
    return [None if g is None else g * scale for g in grads]


# ---------------------------------------------------------------------------------------- the paper, exact
GRADIENT_CASES = [("default", normalization) for normalization in ("batch", "none", "minibatch", "scale")]
GRADIENT_CASES += [("paper", "none")]


@pytest.mark.parametrize(("recipe", "normalization"), GRADIENT_CASES)
@pytest.mark.parametrize(("phase", "inactive"), [("cooperative", (0,)), ("self_interested", ()), ("re_adapt", ())])
def test_update_follows_the_papers_gradient_in_the_first_and_a_clipped_epoch(
    phase, inactive, recipe, normalization
) -> None:
    """Both recipes with the paper's gradients: the default clips the gradient norm at 0.5 (SB3's,
    ours), the paper recipe does not (the paper is silent; the release's trainer does not clip)."""
    clip = 0.02  # small, and a large step, so that the second epoch's ratios leave the clip range
    model = make_model(
        phase,
        inactive,
        recipe=recipe,
        advantage_normalization=normalization,
        clip_range=clip,
        ent_coef=0.0,
        vf_coef=0.0,
        learning_rate=0.05,
    )
    records = record_updates(model)
    model.learn(model.n_steps * model.n_envs)  # one rollout, two epochs of one minibatch each
    assert len(records) == 2
    data = next(model.rollout_buffer.get(None))
    credited = paper_advantages(data.advantages.numpy(), data.active.numpy(), phase, normalization)
    learning = {id(p) for p in model.policy.parameters_of(SELF_INTERESTED if phase == SELF_INTERESTED else COOPERATIVE)}
    max_norm = model.recipe.max_grad_norm
    assert max_norm == (0.5 if recipe == "default" else None)
    clipped_counts = []
    for params, got in records:
        want, n_clipped = hand_gradient(model, params, data, credited, clip)
        clipped_counts.append(n_clipped)
        want = clip_total_norm(want, max_norm)
        for param, g, w in zip(model.policy.parameters(), got, want, strict=True):
            if id(param) in learning:
                g = th.zeros_like(param) if g is None else g
                w = th.zeros_like(param) if w is None else w
                assert th.allclose(g, w, rtol=1e-4, atol=1e-7), (g - w).abs().max()
            else:
                assert g is None and w is None, "a frozen parameter received a gradient"
    assert clipped_counts[0] == 0  # first epoch: ratio 1 everywhere
    assert clipped_counts[1] > 0  # second epoch: the clipping path is exercised


def test_paper_credit_reaches_the_self_interested_agent_through_the_teams_log_probabilities() -> None:
    """In phase 2 the team's log-probabilities, weighted by the SI advantage, move the SI encoder."""
    model = make_model("self_interested", ent_coef=0.0, vf_coef=0.0)
    records = record_updates(model)
    model.learn(model.n_steps * model.n_envs)
    data = next(model.rollout_buffer.get(None))
    credited = paper_advantages(data.advantages.numpy(), data.active.numpy(), SELF_INTERESTED, "none")
    own_only = credited.copy()
    own_only[:, 1:] = 0  # only the SI agent's own log-probability
    params = records[0][0]
    full, _ = hand_gradient(model, params, data, credited, 0.2)
    own, _ = hand_gradient(model, params, data, own_only, 0.2)
    encoder = {id(p) for p in model.policy.encoders[SELF_INTERESTED].parameters()}
    differs = [
        not th.allclose(f, o) for p, f, o in zip(model.policy.parameters(), full, own, strict=True) if id(p) in encoder
    ]
    assert any(differs)


def test_credited_advantages_are_raw_sums_before_any_normalisation() -> None:
    """One team member with unit advantages and two nearly constant ones: the credited advantage is
    their raw sum, so the near-constant members add almost nothing (standardising each agent first
    would blow their noise up to unit variance)."""
    env = signal_vec_env(1, n_self_interested=1, n_extra=1).envs[0]
    buffer = MultiAgentRolloutBuffer(8, env.observation_space, env.action_space, "cpu", n_envs=4)
    rng = np.random.default_rng(0)
    buffer.advantages[..., 1] = rng.normal(size=(8, 4))
    buffer.advantages[..., 2:] = 1e-3 * rng.normal(size=(8, 4, 2))
    buffer.active[..., 0] = 0.0
    buffer.advantages[..., 0] = 5.0  # an inactive agent's advantage counts as zero
    buffer.credit_advantages(credit_matrix("paper", "cooperative", N, 1))
    summed = buffer.advantages[..., 1:].sum(axis=-1)
    want = np.repeat(summed[..., None], N, axis=-1)
    np.testing.assert_allclose(buffer.credited_advantages, want, rtol=1e-6)
    buffer.credit_advantages(credit_matrix("paper", "cooperative", N, 1), normalization="batch")
    mask = buffer.active > 0
    pooled = (want - want[mask].mean()) / want[mask].std()
    np.testing.assert_allclose(buffer.credited_advantages[mask], pooled[mask], rtol=1e-5, atol=1e-6)
    assert np.all(buffer.credited_advantages[~mask] == 0)
    # "scale": the raw sums over their pooled root mean square, no mean removed (the raw direction).
    want = want + 3.0  # a mean that standardising would remove
    buffer.advantages[..., 1] += 3.0
    buffer.credit_advantages(credit_matrix("paper", "cooperative", N, 1), normalization="scale")
    scaled = want / np.sqrt(np.mean(want[mask] ** 2))
    np.testing.assert_allclose(buffer.credited_advantages[mask], scaled[mask], rtol=1e-5, atol=1e-6)
    assert buffer.credited_advantages[mask].mean() > 0.5  # the mean survives
    assert np.all(buffer.credited_advantages[~mask] == 0)


# ---------------------------------------------------------------------------------------- the release, piece by piece
def fixed_batch(model: MultiAgentPPO, size: int = 12, seed: int = 0) -> MultiAgentRolloutBufferSamples:
    """A fixed batch: real observations, arbitrary actions, old log-probabilities away from the current
    ones (so ratios clip on both sides), old values 400 away for some samples (so the value clip at
    250 binds) and one inactive agent-sample."""
    rng = np.random.default_rng(seed)
    env = signal_vec_env(size, seed=seed, n_self_interested=1, n_extra=1)
    obs = {key: th.as_tensor(value) for key, value in env.reset().items()}
    actions = th.as_tensor(rng.integers(0, 5, size=(size, N)))
    with th.no_grad():
        out = model.policy.evaluate(obs, actions)
    shift = th.as_tensor(rng.choice([-400.0, 0.0, 0.5, 400.0], size=(size, N)), dtype=th.float32)
    active = th.ones(size, N)
    active[3, 2] = 0.0
    return MultiAgentRolloutBufferSamples(
        observations=obs,
        actions=actions,
        old_values=out.values + shift,
        old_log_prob=out.log_prob + th.as_tensor(rng.normal(0, 0.4, size=(size, N)), dtype=th.float32),
        old_logits=out.logits + th.as_tensor(rng.normal(0, 0.5, size=(size, N, 5)), dtype=th.float32),
        advantages=th.as_tensor(rng.normal(size=(size, N)), dtype=th.float32),
        credited_advantages=th.as_tensor(rng.normal(size=(size, N)), dtype=th.float32),
        returns=th.as_tensor(rng.normal(0, 300, size=(size, N)), dtype=th.float32),
        active=active,
    )


def hand_loss(model: MultiAgentPPO, data, agents: np.ndarray, vf_coef: float, clip_vf: float | None, kl_coef: float):
    """SPEC.md 4a's loss in float64: sum over agents of the mean over their active samples of
    ``-min(A r, A clip(r)) + vf max((V - R)^2, (clipV - R)^2) - ent H (+ kl KL)``, the value, entropy
    and KL terms for ``agents`` only."""
    with th.no_grad():
        out = model.policy.evaluate(data.observations, data.actions)
    f = {k: v.double().numpy() for k, v in out._asdict().items()}
    a = data.credited_advantages.double().numpy()
    old_lp, old_v = data.old_log_prob.double().numpy(), data.old_values.double().numpy()
    returns, active = data.returns.double().numpy(), data.active.double().numpy()
    r = np.exp(f["log_prob"] - old_lp)
    eps = float(model.clip_range(1.0))
    surrogate = np.minimum(a * r, a * np.clip(r, 1 - eps, 1 + eps))
    value = (f["values"] - returns) ** 2
    if clip_vf is not None:
        clipped_v = old_v + np.clip(f["values"] - old_v, -clip_vf, clip_vf)
        value = np.maximum(value, (clipped_v - returns) ** 2)
    old_p = np.exp(data.old_logits.double().numpy())
    old_p /= old_p.sum(-1, keepdims=True)
    new_p = np.exp(f["logits"])
    new_p /= new_p.sum(-1, keepdims=True)
    kl = (old_p * (np.log(old_p) - np.log(new_p))).sum(-1)

    def mean(x):
        return (x * active).sum(0) / active.sum(0)

    return (
        -mean(surrogate).sum()
        + vf_coef * (mean(value) * agents).sum()
        - model.ent_coef * (mean(f["entropy"]) * agents).sum()
        + kl_coef * (mean(kl) * agents).sum()
    )


def every_sample(data):
    """The release has no absent agents: every agent-sample enters its loss (``self_interested_slot="trained"``)."""
    return data._replace(active=th.ones_like(data.active))


@pytest.mark.parametrize("phase", ["cooperative", "self_interested", "re_adapt"])
def test_release_loss_is_spec_4a_on_a_fixed_batch(phase: str) -> None:
    model = make_model(phase, recipe="release", ent_coef=0.01)
    data = fixed_batch(model)
    loss, _ = model.compute_loss(data, 0.2, model.value_clip_range())
    every_agent = np.ones(N)
    want = hand_loss(model, every_sample(data), every_agent, vf_coef=1e-4, clip_vf=250.0, kl_coef=0.0)
    assert loss.item() == pytest.approx(want, rel=1e-5)
    # The inactive agent-sample counts (the release trains the absent slot), unlike the masked form.
    masked = hand_loss(model, data, every_agent, vf_coef=1e-4, clip_vf=250.0, kl_coef=0.0)
    assert abs(want - masked) > 1e-3
    # The max form binds somewhere and differs from SB3's clipped-only form.
    sb3_form = hand_loss(model, data, every_agent, vf_coef=1e-4, clip_vf=None, kl_coef=0.0)
    assert abs(want - sb3_form) > 1e-3


def test_release_keeps_every_agents_entropy_and_the_paper_only_the_learning_roles() -> None:
    for recipe, agents in (("release", np.ones(N)), ("paper", np.array([1.0, 0, 0, 0]))):
        model = make_model("self_interested", recipe=recipe, ent_coef=0.5, vf_coef=0.0)
        data = fixed_batch(model)
        loss, _ = model.compute_loss(data, 0.2, None)
        if recipe == "release":
            data = every_sample(data)
        assert loss.item() == pytest.approx(hand_loss(model, data, agents, 0.0, None, 0.0), rel=1e-5)
        other = hand_loss(model, data, 1.0 - agents if recipe == "paper" else np.array([1.0, 0, 0, 0]), 0.0, None, 0.0)
        assert loss.item() != pytest.approx(other, rel=1e-3)


@pytest.mark.parametrize(("recipe", "vf_coef", "clip_vf"), [("default", 0.5, None), ("paper", 1e-4, 250.0)])
def test_default_and_paper_loss_on_a_fixed_batch(recipe: str, vf_coef: float, clip_vf: float | None) -> None:
    """The learning role's terms only; the default's value loss is SB3's (squared error, 0.5), the
    paper recipe's the release trainer's (the paper is silent: max form clipped at 250, 1e-4)."""
    model = make_model("cooperative", recipe=recipe, ent_coef=0.01)
    data = fixed_batch(model)
    loss, _ = model.compute_loss(data, 0.2, model.value_clip_range())
    team = np.array([0.0, 1, 1, 1])
    assert model.value_clip_range() == clip_vf
    want = hand_loss(model, data, team, vf_coef=vf_coef, clip_vf=clip_vf, kl_coef=0.0)
    assert loss.item() == pytest.approx(want, rel=1e-5)


def test_release_has_no_kl_term_and_the_2021_update_adds_one_per_agent() -> None:
    plain = make_model("self_interested", recipe="release")
    assert plain.recipe.kl_coef == 0.0 and plain.kl_coef_current == 0.0
    update = make_model("self_interested", recipe="release", kl_coef=0.5, kl_target=0.01)
    data = fixed_batch(update)
    loss, _ = update.compute_loss(data, 0.2, 250.0)
    data = every_sample(data)
    want = hand_loss(update, data, np.ones(N), vf_coef=1e-4, clip_vf=250.0, kl_coef=0.5)
    assert loss.item() == pytest.approx(want, rel=1e-5)
    assert want != pytest.approx(hand_loss(update, data, np.ones(N), 1e-4, 250.0, 0.0), rel=1e-4)


def test_release_recipe_credits_each_agent_its_own_advantage_of_the_rewritten_rewards() -> None:
    """The release: each agent's own advantage on its own log-probability in every phase, of the
    rewards its trainer rewrote (tests/test_release_recipe.py checks the rewriting and the loss)."""
    settings = make_model(recipe="release").recipe
    assert (settings.credit, settings.learning_rewards) == ("local", "release")
    for phase in ("cooperative", "self_interested", "re_adapt"):
        np.testing.assert_array_equal(credit_matrix(settings.credit, phase, N, 1), np.eye(N))
    # The credit scheme "release" (its credit approximated on unrewritten rewards, the path planning
    # presets'): in the team phases each team member its own advantage and the agent outside the
    # team the team's sum (the release pays that slot the team's summed reward), never its own.
    team_phases = np.eye(N, dtype=np.float32)
    team_phases[0] = [0.0] + [1.0] * (N - 1)
    np.testing.assert_array_equal(credit_matrix("release", "cooperative", N, 1), team_phases)
    np.testing.assert_array_equal(credit_matrix("release", "re_adapt", N, 1), team_phases)
    phase2 = np.zeros((N, N), dtype=np.float32)
    phase2[:, 0] = 1.0
    np.testing.assert_array_equal(credit_matrix("release", "self_interested", N, 1), phase2)


@pytest.mark.parametrize("recipe", ["release", "paper"])
def test_advantages_are_standardised_once_per_batch_pooled_over_agents(recipe: str) -> None:
    """The release standardises; the paper recipe does when asked (``advantage_normalization="batch"``)."""
    model = make_model(
        "cooperative", inactive=(0,), recipe=recipe, n_epochs=1, batch_size=8, advantage_normalization="batch"
    )
    seen = []
    original = model.compute_loss

    def spy(data, *args, **kwargs):
        seen.append((data.advantages.numpy().copy(), data.credited_advantages.numpy().copy(), data.active.numpy()))
        return original(data, *args, **kwargs)

    model.compute_loss = spy  # type: ignore[method-assign]
    model.learn(model.n_steps * model.n_envs)
    raw = np.concatenate([s[0] for s in seen])
    credited = np.concatenate([s[1] for s in seen])
    active = np.concatenate([s[2] for s in seen])
    assert len(seen) == 4 and np.all(active[:, 0] == 0)
    if recipe == "release":  # the absent slot is trained: its advantages enter the pooled statistics
        active = np.ones_like(active)
    summed = raw * active if recipe == "release" else np.repeat((raw * active).sum(1, keepdims=True), N, axis=1)
    mask = active > 0
    want = (summed - summed[mask].mean()) / summed[mask].std()
    np.testing.assert_allclose(credited[mask], want[mask], rtol=1e-4, atol=1e-5)
    assert np.all(credited[~mask] == 0)
    # One mean and one std for the whole batch: the minibatches are not standardised again.
    assert any(abs(c[m].mean()) > 1e-3 for _, c, a in seen for m in [a > 0])


@pytest.mark.parametrize(("recipe", "expected"), [("release", None), ("paper", None), ("default", 0.5)])
def test_gradient_clipping_by_recipe(recipe: str, expected, monkeypatch) -> None:
    calls = []
    monkeypatch.setattr(th.nn.utils, "clip_grad_norm_", lambda params, max_norm, **kw: calls.append(max_norm))
    make_model(recipe=recipe).learn(32)
    assert calls == ([] if expected is None else [expected] * 2)


# ---------------------------------------------------------------------------------------- the named recipes
#: Every piece of every recipe, written out from docs/learner.md's table (paper: SPEC.md 4 and the
#: paper's eq. 3; release: SPEC.md 4a; the paper recipe takes the release's where the paper is silent).
WANT = {
    "default": dict(
        credit="paper",
        advantage_normalization="none",
        loss_agents="learning",
        vf_coef=0.5,
        clip_range_vf=None,
        max_grad_norm=0.5,
        kl_coef=0.0,
        kl_target=0.01,
        kl_statistic="mean",
        learning_rewards="own",
        freeze_critics=True,
        self_interested_slot="absent",
        malicious_reward="team",
        bootstrap_truncated=True,
        adam_eps=None,
        filter_bias=True,
        self_interested_sender_map=True,
        self_interested_init="copy_actor",
        self_interested_init_noise=0.0,
    ),
    "paper": dict(
        credit="paper",
        advantage_normalization="none",
        loss_agents="learning",
        vf_coef=1e-4,
        clip_range_vf=250.0,
        max_grad_norm=None,
        kl_coef=0.0,
        kl_target=0.01,
        kl_statistic="sum",
        learning_rewards="own",
        freeze_critics=True,
        self_interested_slot="absent",
        malicious_reward="all",
        bootstrap_truncated=False,
        adam_eps=1e-8,
        filter_bias=False,
        self_interested_sender_map=False,
        self_interested_init="fresh",
        self_interested_init_noise=0.0,
    ),
    "release": dict(
        credit="local",
        advantage_normalization="batch",
        loss_agents="all",
        vf_coef=1e-4,
        clip_range_vf=250.0,
        max_grad_norm=None,
        kl_coef=0.0,
        kl_target=0.01,
        kl_statistic="sum",
        learning_rewards="release",
        freeze_critics=False,
        self_interested_slot="trained",
        malicious_reward="all",
        bootstrap_truncated=False,
        adam_eps=1e-8,
        filter_bias=False,
        self_interested_sender_map=False,
        self_interested_init="fresh",
        self_interested_init_noise=0.0,
    ),
}


def test_recipes_define_every_piece_in_one_place() -> None:
    assert set(RECIPES) == set(WANT) and sb3_advcomm.Recipe is Recipe and sb3_advcomm.RECIPES is RECIPES
    for name, recipe in RECIPES.items():
        assert set(WANT[name]) == set(RECIPE_PIECES)
        assert {piece: getattr(recipe, piece) for piece in RECIPE_PIECES} == WANT[name], name
        assert recipe.base == name and recipe.name == name and recipe.changes() == {}
    # the default is the paper with ours: the pieces where they differ are exactly the ones the table marks ours
    differ = {piece for piece in RECIPE_PIECES if WANT["default"][piece] != WANT["paper"][piece]}
    assert differ == OURS_IN_DEFAULT


#: The default's pieces that are ours (docs/learner.md): SB3's value loss, gradient clipping, bootstrap
#: and Adam epsilon, our KL statistic, malicious reward, filter bias, sender map and copied start.
OURS_IN_DEFAULT = {
    "vf_coef",
    "clip_range_vf",
    "max_grad_norm",
    "kl_statistic",
    "malicious_reward",
    "bootstrap_truncated",
    "adam_eps",
    "filter_bias",
    "self_interested_sender_map",
    "self_interested_init",
}


def test_the_paper_recipe_trains_through_three_phases(tmp_path) -> None:
    """No sender map, no filter bias, no gradient clipping, a fresh phase-2 start: the three phases run."""
    model = make_model(recipe="paper", inactive=(0,))
    assert not model.policy.gnn.sender_maps and not model.policy.filter_bias
    si_before = [p.detach().clone() for p in model.policy.parameters_of(SELF_INTERESTED)]
    model.learn(32)
    model.save(tmp_path / "coop")
    env = signal_vec_env(4, seed=0, n_self_interested=1, n_extra=1, episode_length=4)
    model = MultiAgentPPO.load(tmp_path / "coop", env=env, phase="self_interested")
    assert model.recipe == RECIPES["paper"]
    # "fresh": the slot's own (untrained) parameters, not a copy of the team's
    assert all(th.equal(a, b) for a, b in zip(si_before, model.policy.parameters_of(SELF_INTERESTED), strict=True))
    model.learn(32)
    MultiAgentPPO.load(io.BytesIO(save_bytes(model)), env=env, phase="re_adapt").learn(32)


def save_bytes(model: MultiAgentPPO) -> bytes:
    buffer = io.BytesIO()
    model.save(buffer)
    return buffer.getvalue()


# ---------------------------------------------------------------------------------------- one config object
def test_the_constructor_takes_the_recipe_as_one_argument() -> None:
    import stable_baselines3

    parameters = inspect.signature(MultiAgentPPO).parameters
    assert len(parameters) <= len(inspect.signature(stable_baselines3.PPO).parameters) + 4
    assert not set(parameters) & set(RECIPE_PIECES)  # no per-piece keyword, no None meaning "the recipe's"
    assert parameters["recipe"].default == "default"
    with pytest.raises(TypeError):
        make_model_raw(kl_coef=0.5)


def make_model_raw(**kwargs) -> MultiAgentPPO:
    env = signal_vec_env(2, seed=0, n_self_interested=1, n_extra=1, episode_length=4)
    kwargs = {"policy_kwargs": dict(SMALL), **kwargs}
    return MultiAgentPPO("AdvCommPolicy", env, n_steps=8, batch_size=16, **kwargs)


def test_a_recipe_is_frozen_and_replace_validates_every_piece() -> None:
    recipe = RECIPES["release"].replace(kl_coef=0.5, credit="paper", max_grad_norm=math.inf)
    assert (recipe.kl_coef, recipe.credit, recipe.max_grad_norm) == (0.5, "paper", None)
    assert recipe.base == "release" and recipe.name == "release+credit='paper'+kl_coef=0.5"
    assert RECIPES["release"].kl_coef == 0.0  # untouched
    with pytest.raises(dataclasses.FrozenInstanceError):
        recipe.kl_coef = 1.0  # type: ignore[misc]
    assert hash(recipe) == hash(RECIPES["release"].replace(kl_coef=0.5, credit="paper", max_grad_norm=None))
    matrix = RECIPES["default"].replace(credit=np.eye(N))  # an explicit matrix, kept as a tuple of rows
    assert matrix.credit == tuple(tuple(row) for row in np.eye(N)) and as_recipe(matrix.to_dict()) == matrix
    for form in ("release", {"base": "release"}, RECIPES["release"]):
        assert as_recipe(form) is RECIPES["release"] or as_recipe(form) == RECIPES["release"]
    assert as_recipe({"kl_coef": 0.5}) == RECIPES["default"].replace(kl_coef=0.5)  # no base: the default's


BAD_PIECES = [
    ({"base": "rllib"}, r"recipe must be one of \('default', 'paper', 'release'\)"),
    ({"base": "papr"}, r"did you mean 'paper'\?"),
    ({"advantage_normalisation": "batch"}, r"unknown recipe piece\(s\) \['advantage_normalisation'\] \(did you mean"),
    ({"advantage_normalization": "agent"}, r"advantage_normalization must be one of \('none', 'minibatch'"),
    ({"loss_agents": "team"}, r"loss_agents must be one of \('learning', 'all'\)"),
    ({"vf_coef": -1.0}, "vf_coef must be a number >= 0"),
    ({"vf_coef": "0.5"}, "vf_coef must be a number >= 0"),
    ({"max_grad_norm": 0.0}, "max_grad_norm must be a number > 0"),
    ({"kl_coef": -0.5}, "kl_coef must be a number >= 0"),
    ({"kl_target": 0.0}, "kl_target must be a number > 0"),
    ({"clip_range_vf": -1.0}, "clip_range_vf must be a number > 0"),
    ({"clip_range_vf": lambda _: 0.2}, "clip_range_vf is a recipe piece: a number > 0 or None"),
    ({"credit": "global"}, "credit must be one of"),
    ({"credit": np.ones(3)}, r"\(N, N\)"),
    ({"kl_statistic": "max"}, r"kl_statistic must be one of \('mean', 'sum'\)"),
    ({"learning_rewards": "team"}, r"learning_rewards must be one of \('own', 'release'\)"),
    ({"self_interested_slot": "gone"}, r"self_interested_slot must be one of \('absent', 'trained'\)"),
    ({"malicious_reward": "own"}, r"malicious_reward must be one of \('team', 'all'\)"),
    ({"freeze_critics": "yes"}, "freeze_critics must be True or False"),
    ({"bootstrap_truncated": 1}, "bootstrap_truncated must be True or False"),
    ({"filter_bias": None}, "filter_bias must be True or False"),
    ({"self_interested_sender_map": 0}, "self_interested_sender_map must be True or False"),
    ({"adam_eps": -1.0}, "adam_eps must be a number > 0"),
    ({"self_interested_init": "random"}, r"self_interested_init must be one of \('copy_actor', 'copy', 'fresh'\)"),
    ({"self_interested_init_noise": -0.1}, "self_interested_init_noise must be a finite number >= 0"),
    ({"self_interested_init_noise": float("nan")}, "self_interested_init_noise must be a finite number >= 0"),
    ({"self_interested_init_noise": math.inf}, "self_interested_init_noise must be a finite number >= 0"),
    ({"base": "release", "self_interested_init_noise": 0.1}, "not 'fresh'"),
]


@pytest.mark.parametrize(("mapping", "match"), BAD_PIECES)
def test_bad_recipe_pieces_name_the_piece_and_its_values(mapping: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        as_recipe(mapping)
    with pytest.raises(ValueError, match=match):
        make_model_raw(recipe=mapping)
    pieces = {key: value for key, value in mapping.items() if key != "base"}
    if pieces and set(pieces) <= set(RECIPE_PIECES):
        with pytest.raises(ValueError, match=match):  # the same check, in one place
            RECIPES[mapping.get("base", "default")].replace(**pieces)


def test_the_recipe_is_resolved_once_not_per_minibatch(monkeypatch) -> None:
    """``train`` reads the recipe as plain attributes: no validation and no credit matrix per minibatch
    or epoch (what a phase makes of the recipe is computed when it is entered)."""
    calls = {"checks": 0, "credit": 0}
    checks, credit = recipes_module._checked_pieces, ppo_module.credit_matrix

    def counted_checks(recipe):
        calls["checks"] += 1
        return checks(recipe)

    def counted_credit(*args, **kwargs):
        calls["credit"] += 1
        return credit(*args, **kwargs)

    monkeypatch.setattr(recipes_module, "_checked_pieces", counted_checks)
    monkeypatch.setattr(ppo_module, "credit_matrix", counted_credit)
    counts = []
    for n_epochs in (1, 4):
        model = make_model(n_epochs=n_epochs, batch_size=8)  # 4 minibatches per epoch
        calls.update(checks=0, credit=0)
        model.learn(64)  # two rollouts and updates
        counts.append(dict(calls))
    assert counts[0] == counts[1] and counts[0]["checks"] == 0 and counts[0]["credit"] <= 2, counts


# ---------------------------------------------------------------------------------------- save, load, switch
def test_the_recipe_survives_save_load_and_switches_at_load() -> None:
    model = make_model("self_interested", recipe="release", kl_coef=0.5)
    model.learn(32)
    buffer = io.BytesIO(save_bytes(model))
    loaded = MultiAgentPPO.load(buffer, env=model.env)
    assert loaded.recipe == model.recipe == RECIPES["release"].replace(kl_coef=0.5)
    assert not hasattr(loaded, "kl_coef") and not hasattr(loaded, "vf_coef")  # the recipe is the one place
    assert loaded.kl_coef_current == model.kl_coef_current
    buffer.seek(0)
    changed = MultiAgentPPO.load(buffer, env=model.env, recipe={"kl_coef": 0.0})  # no base: the file's, changed
    assert changed.recipe == RECIPES["release"] and changed.kl_coef_current == 0.0
    buffer.seek(0)
    switched = MultiAgentPPO.load(buffer, env=model.env, recipe="paper")
    assert switched.recipe == RECIPES["paper"] and switched.kl_coef_current == 0.0
    switched.learn(32)
    # the architecture stays the file's: a default model switched to the paper recipe keeps its maps and bias
    default = make_model("self_interested")
    kept = MultiAgentPPO.load(io.BytesIO(save_bytes(default)), env=default.env, recipe="paper")
    assert kept.recipe == RECIPES["paper"].replace(filter_bias=True, self_interested_sender_map=True)
    assert len(kept.policy.gnn.sender_maps) == 1
    with pytest.raises(ValueError, match=r"kl_coef is a piece of the recipe: load\(\.\.\., recipe=\{'kl_coef'"):
        MultiAgentPPO.load(io.BytesIO(save_bytes(default)), env=default.env, kl_coef=0.5)


def test_architecture_keys_in_policy_kwargs_point_to_the_recipe() -> None:
    for key in ("filter_bias", "self_interested_sender_map", "recipe"):
        with pytest.raises(ValueError, match=f"policy_kwargs '{key}': the policy takes it from MultiAgentPPO's recipe"):
            make_model_raw(policy_kwargs={**SMALL, key: False})
    model = make_model_raw(recipe={"filter_bias": False, "self_interested_sender_map": False})
    assert model.policy.filter_bias is False and not model.policy.gnn.sender_maps
    assert all(layer.bias is None or not len(layer.bias) for layer in model.policy.gnn.filters)


# ---------------------------------------------------------------------------------------- saved under the old names
RESULTS = Path(__file__).resolve().parent.parent / "docs" / "results"


def shipped_model(*parts: str) -> Path:
    (path,) = (RESULTS.joinpath(*parts) / "models" / "ppo_advcomm").glob("*/*.zip")
    return path


def old_data(path: Path) -> dict:
    with zipfile.ZipFile(path) as archive:
        return json.loads(archive.read("data"))


@pytest.mark.parametrize(
    ("parts", "exp_id", "want"),
    [
        # the old "paper" with sender maps in its policy_kwargs: the old default, exactly "default"
        (("coverage", "seed0"), 2, RECIPES["default"]),
        # saved before the maps were the default: the default without them, as it was built
        (
            ("archive", "copy_default", "coverage", "seed0"),
            2,
            RECIPES["default"].replace(self_interested_sender_map=False),
        ),
    ],
)
def test_a_model_saved_under_the_old_names_loads_field_by_field(parts, exp_id, want) -> None:
    folder = RESULTS.joinpath(*parts) / "models" / "ppo_advcomm"
    (path,) = folder.glob(f"*_{exp_id}/*.zip")
    data = old_data(path)
    assert data["recipe"] == "paper" and data["credit"] is None  # the old form: a name and None pieces
    model = MultiAgentPPO.load(path, device="cpu")
    assert model.recipe == want
    assert model.policy.self_interested_sender_map == want.self_interested_sender_map
    assert len(model.policy.gnn.sender_maps) == int(want.self_interested_sender_map)
    assert "self_interested_sender_map" not in model.policy_kwargs and not hasattr(model, "credit")


def test_an_old_override_is_read_into_the_recipe(tmp_path) -> None:
    """An old file's explicit pieces (here ``credit="release"`` and ``kl_coef``, the rest None) and its
    release-recipe architecture (``filter_bias: False`` in its policy_kwargs)."""
    model = make_model("self_interested", filter_bias=False)  # the network the old file describes
    path = tmp_path / "old.zip"
    model.save(path)
    rewrite_data(path, recipe="release", credit="release", kl_coef=0.5, vf_coef=None, policy_bias=False)
    loaded = MultiAgentPPO.load(path, env=model.env)
    want = RECIPES["release"].replace(credit="release", kl_coef=0.5, self_interested_init="copy_actor")
    assert loaded.recipe == want.replace(self_interested_sender_map=True)  # the maps the file's network has
    rewrite_data(path, recipe="rllib")
    with pytest.raises(
        ValueError, match=r"saved with recipe 'rllib'.*'paper' \(now 'default'\), 'release' \(now 'release'\)"
    ):
        MultiAgentPPO.load(path, env=model.env)


def rewrite_data(path: Path, recipe: str, policy_bias: bool | None = None, **pieces) -> None:
    """Turn a file into one saved before issue 42: ``recipe`` a name, the pieces as attributes (the old
    MultiAgentPPO's, None unless given), the architecture in policy_kwargs."""
    with zipfile.ZipFile(path) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(members["data"])
    data["recipe"] = recipe
    for piece in recipes_module.LEGACY_PIECES:
        data[piece] = pieces.get(piece)
    data["self_interested_init"] = "copy_actor"
    data["self_interested_init_noise"] = 0.0
    kwargs = dict(data["policy_kwargs"]) if ":serialized:" not in data["policy_kwargs"] else {}
    kwargs["self_interested_sender_map"] = True
    if policy_bias is not None:
        kwargs["filter_bias"] = policy_bias
    data["policy_kwargs"] = kwargs
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(path, "w") as archive:
        for name, content in members.items():
            archive.writestr(name, content)


def test_a_recipe_set_in_memory_keeps_the_networks_architecture() -> None:
    """``model.recipe = ...`` between learns: the update's pieces change at the next phase entry, the
    architecture pieces stay those of the network that was built."""
    model = make_model("cooperative")
    model.recipe = "release"
    model.learn(32)
    assert model.recipe == RECIPES["release"].replace(filter_bias=True, self_interested_sender_map=True)
    assert model.policy.recipe == model.recipe and len(model.policy.gnn.sender_maps) == 1
