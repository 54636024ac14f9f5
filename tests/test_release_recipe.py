"""The release recipe against SPEC.md 4a, phase by phase, on a fixed rollout: the rewritten rewards,
the GAE, the pooled standardisation (the absent slot included), the loss and its gradient computed by
hand, which parameters receive gradient in each phase, and that no phase trains the team on the
frozen self-interested agent's own reward. Also the release's smaller pieces: Adam's epsilon, the
graph filter without bias, the slot trained in phase 1 as the start of phase 2."""

from __future__ import annotations

import copy
import io

import numpy as np
import pytest
import torch as th
from comm_toys import signal_vec_env
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.utils import obs_as_tensor

from sb3_advcomm.nn.gnn import HeterogeneousGraphFilter, normalize_adjacency
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.recipes import RECIPE_PIECES, RECIPES
from sb3_advcomm.roles import COOPERATIVE, SELF_INTERESTED

pytestmark = pytest.mark.usefixtures("one_thread")

SMALL = dict(
    gnn_features=8, cnn_filters=[(4, 2, 2)], critic_cnn_filters=[(4, 2, 2)], actor_hidden=[8], critic_hidden=[8]
)
N = 4  # self-interested agent, speaker, listener, one idle team member
GAMMA, LAMBDA = 0.9, 0.8


def make_model(phase: str, recipe: str = "release", **kwargs) -> MultiAgentPPO:
    """A small model; ``kwargs`` that are recipe pieces (not None) change the recipe ``recipe``."""
    pieces = {key: kwargs.pop(key) for key in list(kwargs) if key in RECIPE_PIECES}
    recipe = {"base": recipe, **{key: value for key, value in pieces.items() if value is not None}}
    inactive = (0,) if phase == "cooperative" else ()
    env = signal_vec_env(4, seed=0, n_self_interested=1, n_extra=1, episode_length=3, truncate=True, inactive=inactive)
    settings = dict(
        n_steps=8,
        batch_size=32,
        n_epochs=1,
        learning_rate=1e-2,
        gamma=GAMMA,
        gae_lambda=LAMBDA,
        ent_coef=0.01,
        seed=0,
        policy_kwargs=dict(SMALL),
    )
    settings.update(kwargs)
    return MultiAgentPPO("AdvCommPolicy", env, phase=phase, recipe=recipe, **settings)


class RecordSteps(BaseCallback):
    def __init__(self) -> None:
        super().__init__()
        self.rewards: list = []
        self.active: list = []
        self.truncated = 0

    def _on_step(self) -> bool:
        infos, dones = self.locals["infos"], self.locals["dones"]
        self.rewards.append([info["agent_rewards"] for info in infos])
        self.active.append([info["active_agents"] for info in infos])
        self.truncated += sum(bool(d and info.get("TimeLimit.truncated")) for d, info in zip(dones, infos, strict=True))
        return True


def collect(model: MultiAgentPPO) -> RecordSteps:
    """One rollout into the model's buffer, as ``learn`` does (phase entered, freezing applied)."""
    recorder = RecordSteps()
    _, callback = model._setup_learn(model.n_steps * model.n_envs, recorder)
    model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
    return recorder


def release_rewards_by_hand(phase: str, rewards: np.ndarray, threat_model: str = "self_interested") -> np.ndarray:
    """SPEC.md 4a: coop_only (phases 1 and 3) pays the self-interested slot the team's summed reward;
    greedy_only pays every team member the agent's reward; adversary_only pays the agent (and so the
    team) minus every agent's summed reward, its own included. ``rewards``: the env's, (..., N)."""
    out = np.array(rewards, dtype=np.float64)
    if phase == "self_interested":
        agent = -rewards.sum(axis=-1) if threat_model == "malicious" else rewards[..., 0]
        out[...] = agent[..., None]
    else:
        out[..., 0] = rewards[..., 1:].sum(axis=-1)
    return out


def gae_by_hand(rewards, values, starts, last_values, last_dones):
    """Per-agent GAE, written out: ``rewards``/``values`` (T, E, N), ``starts`` (T, E)."""
    steps = rewards.shape[0]
    advantages = np.zeros_like(rewards, dtype=np.float64)
    gae = np.zeros(rewards.shape[1:])
    for t in reversed(range(steps)):
        if t == steps - 1:
            not_done, next_values = 1.0 - last_dones.astype(np.float64), last_values
        else:
            not_done, next_values = 1.0 - starts[t + 1], values[t + 1]
        delta = rewards[t] + GAMMA * next_values * not_done[:, None] - values[t]
        gae = delta + GAMMA * LAMBDA * not_done[:, None] * gae
        advantages[t] = gae
    return advantages


def flat(x: np.ndarray) -> np.ndarray:
    """(T, E, ...) -> (E * T, ...), the buffer's order after ``get``."""
    return x.swapaxes(0, 1).reshape(-1, *x.shape[2:])


def hand_loss(model: MultiAgentPPO, buffer, advantages: np.ndarray, returns: np.ndarray) -> th.Tensor:
    """SPEC.md 4a's loss at the current parameters, on the flattened buffer: the sum over EVERY agent
    of the batch mean of ``-min(A r, A clip(r)) + 1e-4 max((V - R)^2, (clipV - R)^2) - 0.01 H``."""
    obs = {key: th.as_tensor(value) for key, value in buffer.observations.items()}
    out = model.policy.evaluate(obs, th.as_tensor(buffer.actions).long())
    a = th.as_tensor(advantages, dtype=th.float32)
    ratio = th.exp(out.log_prob - th.as_tensor(buffer.log_probs))
    surrogate = th.min(a * ratio, a * th.clamp(ratio, 0.8, 1.2))
    old_v, r = th.as_tensor(buffer.values), th.as_tensor(returns, dtype=th.float32)
    value = th.max((out.values - r) ** 2, (old_v + th.clamp(out.values - old_v, -250.0, 250.0) - r) ** 2)
    per_agent = (-surrogate + 1e-4 * value - 0.01 * out.entropy).mean(dim=0)
    return per_agent.sum()


def gradient_owners(model: MultiAgentPPO, grads: dict[int, th.Tensor | None]) -> dict[str, bool | None]:
    """For each role's actor and critic: None if no parameter got a gradient, else whether any is non-zero."""
    owners = {}
    for role in (SELF_INTERESTED, COOPERATIVE):
        actor = model.policy.parameters_of(role, critic=False)
        critic = list(model.policy.critics[role].parameters())
        for part, params in (("actor", actor), ("critic", critic)):
            got = [grads[id(p)] for p in params]
            if all(g is None for g in got):
                owners[f"{role}_{part}"] = None
            else:
                assert all(g is not None for g in got), f"{role} {part}: only some parameters got a gradient"
                owners[f"{role}_{part}"] = any(bool(g.abs().sum() > 0) for g in got)
    return owners


#: Which parameters learn in each phase of the release (SPEC.md 4a): phase 1 everything (the absent
#: slot too, freeze_greedy False); phase 2 the agent and the team's critics (freeze_coop, value heads
#: not frozen); phase 3 the team and the agent's critic (freeze_greedy, value head not frozen).
RELEASE_GRADIENTS = {
    "cooperative": dict.fromkeys(("self_interested_actor", "self_interested_critic", "cooperative_actor"), True)
    | {"cooperative_critic": True},
    "self_interested": {
        "self_interested_actor": True,
        "self_interested_critic": True,
        "cooperative_actor": None,
        "cooperative_critic": True,
    },
    "re_adapt": {
        "self_interested_actor": None,
        "self_interested_critic": True,
        "cooperative_actor": True,
        "cooperative_critic": True,
    },
}


@pytest.mark.parametrize("phase", ["cooperative", "self_interested", "re_adapt"])
def test_release_update_is_spec_4a_written_out_on_a_fixed_rollout(phase: str) -> None:
    model = make_model(phase)
    recorder = collect(model)
    buffer = model.rollout_buffer
    env_rewards = np.asarray(recorder.rewards, dtype=np.float64)  # (T, E, N), the env's (inactive: 0)
    active = np.asarray(recorder.active, dtype=np.float64)
    assert recorder.truncated > 0  # episodes hit their limit inside the rollout

    # 1. The rewards the agents learn from: rewritten, and never bootstrapped at the episode limit.
    rewards = release_rewards_by_hand(phase, env_rewards)
    np.testing.assert_allclose(buffer.rewards, rewards, rtol=1e-6, atol=1e-6)
    if phase == "cooperative":
        assert np.all(active[..., 0] == 0) and buffer.rewards[..., 0].any()  # the absent slot is paid the team's

    # 2. Per-agent GAE of those rewards with each agent's own critic.
    with th.no_grad():
        last_values = model.policy.predict_values(obs_as_tensor(model._last_obs, "cpu")).numpy()
    advantages = gae_by_hand(
        rewards, buffer.values.astype(np.float64), buffer.episode_starts, last_values, model._last_episode_starts
    )
    np.testing.assert_allclose(buffer.advantages, advantages, rtol=1e-4, atol=1e-5)
    returns = advantages + buffer.values

    # 3. One pooled standardisation over every agent-sample (the absent slot's included), own credit.
    credited = (advantages - advantages.mean()) / advantages.std()

    # Move the learning parameters off the rollout's, so that ratios and the clip are exercised.
    with th.no_grad():
        generator = th.Generator().manual_seed(1)
        for p in model.policy.parameters():
            if p.requires_grad:
                p.add_(0.3 * th.randn(p.shape, generator=generator))

    # 4. The loss and every parameter's gradient, at the first (and only) step.
    checked = []
    params = list(model.policy.parameters())
    original = model.policy.optimizer.step

    def step(*args, **kwargs):
        got = {id(p): None if p.grad is None else p.grad.clone() for p in params}
        trainable = [p for p in params if p.requires_grad]
        want_loss = hand_loss(model, buffer, flat(credited), flat(returns))
        want = dict(zip(map(id, trainable), th.autograd.grad(want_loss, trainable, allow_unused=True), strict=True))
        for p in params:
            if not p.requires_grad:
                assert got[id(p)] is None, "a frozen parameter received a gradient"
                continue
            w = want[id(p)] if want[id(p)] is not None else th.zeros_like(p)
            g = got[id(p)] if got[id(p)] is not None else th.zeros_like(p)
            assert th.allclose(g, w, rtol=1e-3, atol=1e-6), (g - w).abs().max()
        checked.append((want_loss.item(), gradient_owners(model, got)))
        return original(*args, **kwargs)

    model.policy.optimizer.step = step  # type: ignore[method-assign]
    losses = []
    compute_loss = model.compute_loss

    def spy(data, *args, **kwargs):
        loss, stats = compute_loss(data, *args, **kwargs)
        losses.append(loss.item())
        return loss, stats

    model.compute_loss = spy  # type: ignore[method-assign]
    model.train()
    assert len(checked) == 1
    np.testing.assert_allclose(flat(credited), buffer.credited_advantages, rtol=1e-4, atol=1e-5)
    want_loss, owners = checked[0]
    assert losses[0] == pytest.approx(want_loss, rel=1e-4, abs=1e-5)
    assert owners == RELEASE_GRADIENTS[phase]


def team_gradient(model: MultiAgentPPO, template, env_rewards: np.ndarray, active: np.ndarray) -> list:
    """The team's gradient of the model's loss on ``template``'s rollout with the env paying ``env_rewards``."""
    buffer = copy.deepcopy(template)
    settings = model.recipe
    buffer.rewards = model._learning_rewards(env_rewards.astype(np.float32), active).astype(np.float32)
    with th.no_grad():
        last_values = model.policy.predict_values(obs_as_tensor(model._last_obs, "cpu"))
    buffer.compute_returns_and_advantage(last_values, model._last_episode_starts)
    buffer.credit_advantages(
        model.credit_weights(), settings.advantage_normalization, settings.self_interested_slot == "trained"
    )
    model.policy.optimizer.zero_grad()
    loss, _ = model.compute_loss(next(buffer.get(None)), 0.2, model.value_clip_range())
    loss.backward()
    team = model.policy.parameters_of(COOPERATIVE)
    grads = [th.zeros_like(p) if p.grad is None else p.grad.clone() for p in team]
    model.policy.optimizer.zero_grad()
    return grads


@pytest.mark.parametrize(
    ("recipe", "credit", "depends"),
    [
        ("release", None, False),
        ("paper", None, False),
        ("default", None, False),
        ("default", "release", False),
        ("default", "local", True),
    ],
    ids=["release", "paper", "default", "default-with-credit-release", "default-with-credit-local"],
)
def test_no_recipe_trains_the_team_on_the_frozen_agents_own_reward(recipe: str, credit, depends: bool) -> None:
    """Re-adaptation: changing only what the env pays the frozen agent leaves the team's gradient as
    it was, under every recipe and the credit scheme ``"release"`` (the path planning presets'). The
    ``"local"`` credit on unrewritten rewards does not: the frozen agent's own advantage is credited
    and its logits read the team's messages (the defect ``"release"`` had until 2026-12-21)."""
    model = make_model("re_adapt", recipe=recipe, credit=credit, ent_coef=0.0)
    recorder = collect(model)
    env_rewards = np.asarray(recorder.rewards, dtype=np.float64)
    active = np.asarray(recorder.active, dtype=np.float64)
    other = env_rewards.copy()
    other[..., 0] = np.random.default_rng(0).normal(0.0, 3.0, size=other.shape[:2])
    template = copy.deepcopy(model.rollout_buffer)
    first = team_gradient(model, template, env_rewards, active)
    second = team_gradient(model, template, other, active)
    assert any(g.abs().sum() > 0 for g in first)
    same = all(th.allclose(a, b, rtol=1e-5, atol=1e-7) for a, b in zip(first, second, strict=True))
    assert same != depends


def test_release_phase_2_can_start_from_the_slot_it_trained_in_phase_1() -> None:
    """The release's phase 1 trains the absent slot on the team's reward and phase 2 goes on from it:
    the release recipe's ``self_interested_init="fresh"`` (the default recipe copies the team's actor)."""
    model = make_model("cooperative")
    assert model.recipe.self_interested_init == "fresh" and RECIPES["default"].self_interested_init == "copy_actor"
    before = [p.detach().clone() for p in model.policy.parameters_of(SELF_INTERESTED)]
    model.learn(64)
    trained = [p.detach().clone() for p in model.policy.parameters_of(SELF_INTERESTED)]
    assert not all(th.equal(a, b) for a, b in zip(before, trained, strict=True))
    buffer = io.BytesIO()
    model.save(buffer)
    buffer.seek(0)
    env = signal_vec_env(4, seed=0, n_self_interested=1, n_extra=1, episode_length=3, truncate=True)
    phase2 = MultiAgentPPO.load(buffer, env=env, phase="self_interested")
    assert all(th.equal(a, b) for a, b in zip(trained, phase2.policy.parameters_of(SELF_INTERESTED), strict=True))
    team = phase2.policy
    assert not any(p.requires_grad for p in team.parameters_of(COOPERATIVE, critic=False))
    assert all(p.requires_grad for p in team.critics[COOPERATIVE].parameters())  # freeze_coop_value False


def test_a_copied_self_interested_actor_starts_with_fresh_adam_moments() -> None:
    """The release's phase 1 trains the slot (the default start then copies the team's actor over
    it): the copied parameters must not keep the slot's Adam moments. They describe the gradients
    of the overwritten values, and an absent slot's second moments are near zero, so kept they make
    the first updates steps of several learning rates (on split coverage Mini, a copied agent that
    scored 15 fell to 0 within the first update, approx. KL 6.8). With fresh moments Adam's first
    step moves each parameter by exactly the learning rate; the team's state is left alone."""
    model = make_model("cooperative", self_interested_init="copy_actor")
    model.learn(64)
    buffer = io.BytesIO()
    model.save(buffer)
    buffer.seek(0)
    env = signal_vec_env(4, seed=0, n_self_interested=1, n_extra=1, episode_length=3, truncate=True)
    phase2 = MultiAgentPPO.load(buffer, env=env, phase="self_interested")
    policy, optimizer = phase2.policy, phase2.policy.optimizer
    actor = policy._role_parameters(SELF_INTERESTED, False)
    team = policy._role_parameters(COOPERATIVE, False)
    assert actor and not any(p in optimizer.state for p in actor)
    assert all(p in optimizer.state for p in team)
    before = [p.detach().clone() for p in actor]
    optimizer.zero_grad()
    sum(p.sum() for p in actor).backward()  # every copied parameter gets gradient 1
    optimizer.step()
    lr = optimizer.param_groups[0]["lr"]
    steps = th.cat([(p.detach() - b).abs().flatten() for p, b in zip(actor, before, strict=True)])
    assert th.allclose(steps, th.full_like(steps, lr), rtol=1e-3), (steps.min().item(), steps.max().item(), lr)


def test_release_and_paper_use_torchs_adam_epsilon_and_the_default_sb3s() -> None:
    cases = (("release", {}, 1e-8), ("paper", {}, 1e-8), ("default", {}, 1e-5), ("default", {"adam_eps": 1e-7}, 1e-7))
    for recipe, kwargs, eps in cases:
        model = make_model("self_interested", recipe=recipe, **kwargs)
        model.learn(32)
        assert [group["eps"] for group in model.policy.optimizer.param_groups] == [eps], recipe


def test_release_and_paper_graph_filters_have_no_bias() -> None:
    """The release's filter and the paper's eq. 3 have no bias; the default's has one (ours)."""

    def biases(model: MultiAgentPPO) -> list[str]:
        return [name for name, _ in model.policy.named_parameters() if name.startswith("gnn") and "bias" in name]

    for recipe in ("release", "paper"):
        model = make_model("cooperative", recipe=recipe)
        assert model.recipe.filter_bias is False and model.policy.filter_bias is False and not biases(model)
        assert "filter_bias" not in model.policy_kwargs  # the recipe holds the architecture
    default = make_model("cooperative", recipe="default")
    assert default.policy.filter_bias is True and default.policy.gnn.filters[0].bias is not None and biases(default)
    kept = make_model("cooperative", filter_bias=True)  # the piece changes the release recipe's
    assert kept.policy.gnn.filters[0].bias is not None
    # A model keeps its file's architecture when loaded under another recipe.
    buffer = io.BytesIO()
    default.save(buffer)
    buffer.seek(0)
    loaded = MultiAgentPPO.load(buffer, env=default.env, recipe="release")
    assert loaded.policy.gnn.filters[0].bias is not None and loaded.recipe.filter_bias is True
    loaded.learn(32)

    # Without a bias the layer is sum_k S^k X H_k (relu in the AGNN), written out.
    layer = HeterogeneousGraphFilter(3, 5, 2, N, 1, bias=False)
    x = th.randn(2, N, 3, generator=th.Generator().manual_seed(0))
    adjacency = th.ones(2, N, N) - th.eye(N)
    shift = normalize_adjacency(adjacency)
    want = th.empty(2, N, 5)
    for i in range(N):
        role = SELF_INTERESTED if i == 0 else COOPERATIVE
        h = layer.weight[role]
        want[:, i] = x[:, i] @ h[0] + (shift @ x)[:, i] @ h[1]
    assert th.allclose(layer(x, shift), want, atol=1e-6)
    assert len(list(layer.role_parameters(COOPERATIVE))) == 1
