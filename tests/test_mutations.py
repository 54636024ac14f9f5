"""Deterministic tests for three mutations the rest of the default suite let through (issue 29):
(a) the adaptive KL's statistic switched between the per-agent mean and the sum over agents;
(b) the self-interested agent's learning reward replaced by the team's sum in phase 2;
(c) the attention defence scoring trust on the clean features instead of the received message."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from comm_toys import signal_vec_env
from stable_baselines3.common.callbacks import BaseCallback

from sb3_advcomm.defences import TrustWeights
from sb3_advcomm.nn.gnn import HeterogeneousGraphFilter, normalize_adjacency
from sb3_advcomm.policies import AdvCommPolicy
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.recipes import RECIPE_PIECES
from sb3_advcomm.roles import COOPERATIVE, SELF_INTERESTED

pytestmark = pytest.mark.usefixtures("one_thread")

SMALL = dict(
    gnn_features=8, cnn_filters=[(4, 2, 2)], critic_cnn_filters=[(4, 2, 2)], actor_hidden=[8], critic_hidden=[8]
)
N = 4  # self-interested agent, speaker, listener, one idle team member


def make_model(phase: str = "cooperative", recipe: str = "default", env_kwargs: dict | None = None, **kwargs):
    """A small model; ``kwargs`` that are recipe pieces change the recipe ``recipe``."""
    recipe = {"base": recipe, **{key: kwargs.pop(key) for key in list(kwargs) if key in RECIPE_PIECES}}
    inactive = (0,) if phase == "cooperative" else ()
    env_kwargs = {"episode_length": 3, "inactive": inactive, **(env_kwargs or {})}
    env = signal_vec_env(4, seed=0, n_self_interested=1, n_extra=1, **env_kwargs)
    settings = dict(n_steps=8, batch_size=32, n_epochs=2, learning_rate=3e-2, seed=0, policy_kwargs=dict(SMALL))
    settings.update(kwargs)
    return MultiAgentPPO("AdvCommPolicy", env, phase=phase, recipe=recipe, **settings)


# ---------------------------------------------------------------------------------------- (a) the KL statistic
def kl_by_hand(model: MultiAgentPPO, data) -> np.ndarray:
    """Each agent's mean over its loss samples of KL(old || new), float64, (N,)."""
    with th.no_grad():
        logits = model.policy.evaluate(data.observations, data.actions).logits.double().numpy()
    old = data.old_logits.double().numpy()
    old_p = np.exp(old - old.max(-1, keepdims=True))
    old_p /= old_p.sum(-1, keepdims=True)
    new_p = np.exp(logits - logits.max(-1, keepdims=True))
    new_p /= new_p.sum(-1, keepdims=True)
    kl = (old_p * (np.log(old_p) - np.log(new_p))).sum(-1)
    active = data.active.double().numpy()
    if model.recipe.self_interested_slot == "trained":
        active = np.ones_like(active)
    return (kl * active).sum(0) / np.maximum(active.sum(0), 1.0)


@pytest.mark.parametrize(
    ("recipe", "phase"),
    [("default", "cooperative"), ("paper", "cooperative"), ("release", "cooperative"), ("release", "re_adapt")],
)
def test_kl_statistic_is_the_recipes_on_a_fixed_batch(recipe: str, phase: str) -> None:
    """Default recipe: the mean over the learning role's agents (here the team's 3) of each one's KL;
    paper recipe (the release's statistic, the paper being silent): their sum; release (Ray 1.3): the
    batch mean of the KL summed over every agent. Then the adaptive rule reads that statistic."""

    def run(kl_target: float):
        model = make_model(phase, recipe, kl_coef=0.5, kl_target=kl_target)
        seen = []
        original = model.compute_loss

        def spy(data, *args, **kwargs):
            loss, stats = original(data, *args, **kwargs)
            seen.append((kl_by_hand(model, data), stats["kl"]))
            return loss, stats

        model.compute_loss = spy  # type: ignore[method-assign]
        model.learn(model.n_steps * model.n_envs)  # one rollout, two epochs of one minibatch
        return model, seen

    model, seen = run(1.0)
    assert len(seen) == 2
    per_agent, got = seen[-1]  # the second epoch: the policy has moved, the KL is not zero
    team = per_agent[1:]  # the learning role's agents (the loss's, but under the release)
    want = {"default": team.mean(), "paper": team.sum(), "release": per_agent.sum()}[recipe]
    assert want > 1e-6
    assert got == pytest.approx(want, rel=1e-4)
    assert model.logger.name_to_value["train/kl"] == pytest.approx(want, rel=1e-4)  # what the rule reads
    # With the target at the statistic, the coefficient stays (t/2 < KL < 2t); the other statistic
    # (sum vs mean over 3 or 4 agents) would move it.
    other = {"default": team.sum(), "paper": team.mean(), "release": per_agent.mean()}[recipe]
    assert not 0.5 < other / want < 2.0
    model, _ = run(float(want))
    assert model.kl_coef_current == pytest.approx(0.5)


# ---------------------------------------------------------------------------------------- (b) learning rewards
class RecordRewards(BaseCallback):
    def __init__(self) -> None:
        super().__init__()
        self.rewards: list = []
        self.active: list = []

    def _on_step(self) -> bool:
        self.rewards.append([info["agent_rewards"] for info in self.locals["infos"]])
        self.active.append([info["active_agents"] for info in self.locals["infos"]])
        return True


def documented_rewards(recipe: str, phase: str, threat_model: str, rewards: np.ndarray, active: np.ndarray):
    """sb3_advcomm.threats and docs/learner.md, written out for one self-interested agent (agent 0)."""
    rewards = rewards * active
    out = rewards.astype(np.float64)
    team, everyone = rewards[..., 1:].sum(-1), rewards.sum(-1)
    if threat_model == "malicious":  # minus the team's sum (default recipe) or everyone's (paper, release)
        out[..., 0] = -(team if recipe == "default" else everyone) * active[..., 0]
    if recipe == "release":  # the release's rewriting
        if phase == "self_interested":
            out[..., 1:] = out[..., :1]
        else:
            out[..., 0] = team
    return out


@pytest.mark.parametrize("threat_model", ["self_interested", "malicious"])
@pytest.mark.parametrize("phase", ["cooperative", "self_interested", "re_adapt"])
@pytest.mark.parametrize("recipe", ["default", "paper", "release"])
def test_buffer_learning_rewards_are_the_envs_after_the_documented_transform(recipe, phase, threat_model) -> None:
    """Episodes end by termination (no bootstrap under any recipe), so the buffer's rewards are
    exactly the learning rewards. The agent is paid when the listener is wrong, the team when right:
    its own reward and the team's sum always differ."""
    model = make_model(phase, recipe, threat_model=threat_model, n_epochs=1)
    recorder = RecordRewards()
    model.learn(model.n_steps * model.n_envs, callback=recorder)
    env_rewards = np.asarray(recorder.rewards, dtype=np.float64)
    active = np.asarray(recorder.active, dtype=np.float64)
    want = documented_rewards(recipe, phase, threat_model, env_rewards, active)
    np.testing.assert_allclose(model.rollout_buffer.rewards, want, rtol=1e-6, atol=1e-6)
    if phase != "cooperative":
        assert (env_rewards[..., 0] != env_rewards[..., 1:].sum(-1)).all()


# ---------------------------------------------------------------------------------------- (c) attention and a Channel
class ReplaceSender:
    """A ``sb3_advcomm.nn.gnn.Channel``: every neighbour receives ``message`` instead of what agent
    ``sender`` sent (in every layer and round)."""

    def __init__(self, sender: int, message: th.Tensor) -> None:
        self.sender, self.message = sender, message

    def __call__(self, sent: th.Tensor, layer: int, hop: int) -> th.Tensor:
        received = sent.clone()
        received[:, self.sender] = self.message
        return received


def test_attention_scores_trust_on_the_message_as_received_through_a_channel() -> None:
    generator = th.Generator().manual_seed(0)
    layer = HeterogeneousGraphFilter(6, 5, 2, N, 1, robust_aggregation="attention")
    with th.no_grad():  # a trained query (it starts at zero, i.e. uniform trust)
        for role in (SELF_INTERESTED, COOPERATIVE):
            layer.query[role].copy_(th.randn(layer.query[role].shape, generator=generator))
    x = th.randn(3, N, 6, generator=generator)
    shift = normalize_adjacency(th.ones(3, N, N) - th.eye(N))
    channel = ReplaceSender(0, th.randn(6, generator=generator))
    received = channel(x, 0, 1)

    # The trust weights w_ij = A_ij / (deg_i S_ij) change when what arrives from agent 0 changes.
    clean, perturbed = layer.trust_shift(x, x, shift), layer.trust_shift(x, received, shift)
    assert not th.allclose(clean, perturbed, atol=1e-4)
    degree = (shift != 0).sum(-1, keepdim=True)
    weights = th.where(shift != 0, perturbed / (degree * shift), th.zeros_like(shift))
    assert th.allclose(weights.sum(-1), th.ones(3, N), atol=1e-5)

    # The layer's output through the channel: own features at hop 0, the received messages weighted
    # by the trust computed FROM those received messages at hop 1 (plus the bias).
    def output(trust: th.Tensor) -> th.Tensor:
        out = th.empty(3, N, 5)
        for i in range(N):
            role = SELF_INTERESTED if i == 0 else COOPERATIVE
            h = layer.weight[role]
            out[:, i] = x[:, i] @ h[0] + (trust @ received)[:, i] @ h[1] + layer.bias[role]
        return out

    got = layer(x, shift, lambda sent, hop: channel(sent, 0, hop))
    assert th.allclose(got, output(perturbed), atol=1e-5)
    assert not th.allclose(got, output(clean), atol=1e-4)


def test_attention_policy_acts_on_trust_in_the_received_message() -> None:
    """Through the policy's ``using_channel``: the trust scores of the (only) scoring round are taken
    on the messages as the channel delivered them, not on the clean encodings."""
    env = signal_vec_env(2, seed=0, n_self_interested=1, n_extra=1)
    model = MultiAgentPPO(
        "AdvCommPolicy",
        env,
        n_steps=4,
        batch_size=8,
        seed=0,
        policy_kwargs={**SMALL, "defence": TrustWeights()},
    )
    policy: AdvCommPolicy = model.policy
    layer = policy.gnn.filters[0]
    with th.no_grad():
        for role in layer.query:
            layer.query[role].copy_(3.0 * th.randn(layer.query[role].shape, generator=th.Generator().manual_seed(1)))
    obs = {k: th.as_tensor(v) for k, v in env.reset().items()}
    encoded, _ = policy.messages(obs)
    channel = ReplaceSender(0, th.randn(encoded.shape[-1], generator=th.Generator().manual_seed(2)))
    calls = []
    original = layer.trust_shift

    def spy(x, received, shift):
        calls.append(received.detach().clone())
        return original(x, received, shift)

    layer.trust_shift = spy  # type: ignore[method-assign]
    with policy.using_channel(channel), th.no_grad():
        policy.action_logits(obs)
    assert len(calls) == 1
    assert th.equal(calls[0], channel(encoded, 0, 1))  # scored on what was received, not the clean encoding
