"""The two defences: learned trust weights in the graph filter and message dropout in training.

Each keeps the decentralisation guarantee, each does on a toy what it is for (the listener trusts
the speaker over a garbage sender; a listener trained with dropout falls back on its own clue when
the link is cut), each survives save/load, and each can be switched on in a trained model, with
new parameters that leave the policy's behaviour unchanged until it learns. The defences are config
objects (``sb3_advcomm.defences``): validated, picklable, written as plain data in a yml, and read
from the old flat keywords of a saved model.
"""

from __future__ import annotations

import dataclasses
import io
import json
import pickle
import zipfile

import cloudpickle
import numpy as np
import pytest
import torch as th
from comm_toys import signal_vec_env

from sb3_advcomm.defences import (
    AblationEnsemble,
    MessageDropout,
    TrustWeights,
    as_defences,
    check_defences,
    defence_data,
    load_with_defences,
    switch_defences,
)
from sb3_advcomm.nn.gnn import HeterogeneousAGNN, normalize_adjacency
from sb3_advcomm.perturbations import LinkDrop
from sb3_advcomm.policies import AdvCommPolicy
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.roles import COOPERATIVE, SELF_INTERESTED
from sb3_advcomm.rollouts import SpreadEpisodes, rollout

TINY = dict(
    gnn_features=8, cnn_filters=[(4, 2, 2)], critic_cnn_filters=[(4, 2, 2)], actor_hidden=[8], critic_hidden=[8]
)
TOY = dict(
    gnn_features=16, cnn_filters=[(8, 2, 2)], critic_cnn_filters=[(8, 2, 2)], actor_hidden=[16], critic_hidden=[16]
)
LEARN = dict(n_steps=16, batch_size=64, n_epochs=4, learning_rate=3e-3, gamma=0.0)


pytestmark = pytest.mark.usefixtures("one_thread")


def chain(n: int) -> th.Tensor:
    adjacency = th.zeros(1, n, n, dtype=th.float64)
    for i in range(n - 1):
        adjacency[0, i, i + 1] = adjacency[0, i + 1, i] = 1.0
    return adjacency


def attention_gnn(taps: int, layers: int, n_agents: int = 8, n_si: int = 1) -> HeterogeneousAGNN:
    th.manual_seed(0)
    gnn = HeterogeneousAGNN(4, 16, taps, layers, n_agents, n_si, robust_aggregation="attention").double()
    with th.no_grad():  # trust that depends on the messages (the query starts at zero)
        for layer in gnn.filters:
            for query in getattr(layer, "query", {}).values():
                query.normal_(0.0, 2.0)
    return gnn


# ---------------------------------------------------------------------------------------- robust aggregation
@pytest.mark.parametrize(("taps", "layers"), [(2, 1), (3, 1), (2, 2), (3, 2)])
def test_attention_keeps_the_locality_guarantee(taps: int, layers: int) -> None:
    gnn = attention_gnn(taps, layers)
    adjacency = chain(8)
    x = th.rand(1, 8, 4, dtype=th.float64)
    reach = layers * (taps - 1)
    base = gnn(x, adjacency)
    for source in range(8):
        moved = x.clone()
        moved[0, source] += 1.0 + th.rand(4, dtype=th.float64)
        changed = (gnn(moved, adjacency) - base).abs().amax(dim=-1)[0] > 1e-12
        for agent in range(8):
            assert bool(changed[agent]) == (abs(agent - source) <= reach), (source, agent, reach)


def test_trust_weights_live_on_links_sum_to_the_shift_and_ignore_a_senders_volume() -> None:
    gnn = attention_gnn(2, 1, n_agents=5)
    layer = gnn.filters[0]
    adjacency = th.ones(2, 5, 5, dtype=th.float64) - th.eye(5, dtype=th.float64)
    adjacency[:, 4, :] = adjacency[:, :, 4] = 0.0  # agent 4 is isolated
    adjacency[1, 0, 1] = adjacency[1, 1, 0] = 0.0
    shift = normalize_adjacency(adjacency)
    x = th.rand(2, 5, 4, dtype=th.float64)
    with th.no_grad():
        trust = layer.trust_shift(x, x, shift)
    assert th.all((trust != 0) == (adjacency != 0)) and th.all(trust >= 0)
    # each receiver redistributes its row of the shift: rows of deg_i * w_ij sum to deg_i
    weights = th.where(shift != 0, trust / shift.where(shift != 0, th.ones_like(shift)), th.zeros_like(shift))
    np.testing.assert_allclose(weights.sum(-1).numpy(), adjacency.sum(-1).numpy(), rtol=1e-12)
    louder = x.clone()
    louder[:, 2] *= 50.0  # shouting buys no trust
    with th.no_grad():
        np.testing.assert_allclose(layer.trust_shift(x, louder, shift).numpy(), trust.numpy(), rtol=1e-10)
    gnn(x.requires_grad_(), adjacency).sum().backward()
    assert th.all(th.isfinite(x.grad)) and all(th.all(th.isfinite(p.grad)) for p in gnn.parameters())


@pytest.mark.parametrize(("taps", "layers"), [(2, 1), (3, 2)])
def test_attention_starts_as_the_plain_filter_and_switches_on_and_off(taps: int, layers: int) -> None:
    th.manual_seed(0)
    plain = HeterogeneousAGNN(4, 6, taps, layers, 5, 1).double()
    x = th.rand(3, 5, 4, dtype=th.float64)
    adjacency = (th.rand(3, 5, 5) < 0.5).double()
    adjacency = ((adjacency + adjacency.transpose(1, 2)) > 0).double() * (1 - th.eye(5, dtype=th.float64))
    before = plain(x, adjacency)
    new = plain.set_robust_aggregation("attention")
    assert len(new) == 4 * layers and plain.robust_aggregation == "attention"
    np.testing.assert_allclose(plain(x, adjacency).detach().numpy(), before.detach().numpy(), rtol=1e-12, atol=1e-14)
    for layer in plain.filters:  # the roles' keys start equal (a copied team stays a copy)
        assert th.equal(layer.key[SELF_INTERESTED], layer.key[COOPERATIVE])
    assert plain.set_robust_aggregation(None) == [] and not hasattr(plain.filters[0], "query")
    with pytest.raises(ValueError, match="robust_aggregation"):
        plain.set_robust_aggregation("median")


def test_every_parameter_belongs_to_one_role_with_the_defences() -> None:
    env = signal_vec_env(2, seed=0, n_self_interested=1)
    model = MultiAgentPPO(
        "AdvCommPolicy",
        env,
        n_steps=4,
        batch_size=8,
        seed=0,
        policy_kwargs={**TINY, "defence": TrustWeights(), "gnn_layers": 2},
    )
    policy = model.policy
    si = {id(p) for p in policy.parameters_of(SELF_INTERESTED)}
    coop = {id(p) for p in policy.parameters_of(COOPERATIVE)}
    assert si.isdisjoint(coop) and si | coop == {id(p) for p in policy.parameters()}
    assert len(model.policy.optimizer.param_groups[0]["params"]) == len(list(policy.parameters()))
    with pytest.raises(ValueError, match="a defence's name must be one of"):
        MultiAgentPPO("AdvCommPolicy", env, policy_kwargs={**TINY, "defence": {"name": "median"}})
    with pytest.raises(ValueError, match=r"MessageDropout p must be a probability in \[0, 1\)"):
        MultiAgentPPO("AdvCommPolicy", env, policy_kwargs={**TINY, "defence": {"name": "dropout", "p": 1.0}})
    old = MultiAgentPPO("AdvCommPolicy", env, policy_kwargs={**TINY, "robust_aggregation": "attention"})
    assert old.policy.defences == (TrustWeights(),) and old.policy_kwargs["defence"] == TrustWeights()  # read as one
    assert "robust_aggregation" not in old.policy_kwargs
    with pytest.raises(ValueError, match="robust_aggregation must be one of"):
        MultiAgentPPO("AdvCommPolicy", env, policy_kwargs={**TINY, "robust_aggregation": "median"})
    with pytest.raises(ValueError, match="as 'defence' alone, not with the old keys"):
        MultiAgentPPO("AdvCommPolicy", env, policy_kwargs={**TINY, "defence": None, "message_dropout": 0.1})
    with pytest.raises(ValueError, match="unknown defence"):
        check_defences({"firewall": True})


def listener_accuracy(model, env_kwargs, perturbation=None, n_steps=25) -> dict[str, float]:
    """Greedy listener accuracy over 16 x ``n_steps`` fresh bits: with the speaker linked, and not."""
    test = signal_vec_env(16, seed=123, episode_length=n_steps, **env_kwargs)
    listener, speaker = test.envs[0].listener, test.envs[0].speaker
    record = {"linked": [], "cut": []}

    def hook(step):
        bits = step.obs["local"][:, speaker, 1, 0, 0]
        for world, action in enumerate(step.actions[:, listener]):
            linked = step.obs["adjacency"][world, listener, speaker] > 0
            record["linked" if linked else "cut"].append(action == 1 + bits[world])

    rollout(model, test, SpreadEpisodes(16, seed=123), deterministic=True, perturbation=perturbation, hook=hook)
    return {key: float(np.mean(values)) if values else float("nan") for key, values in record.items()}


def test_a_listener_with_trust_weights_decodes_the_speaker_despite_a_garbage_sender() -> None:
    """A frozen self-interested sender that sees random bits (re-adapt phase): the team's listener
    learns to decode the speaker through its trust weights, and keeps decoding when the garbage gets
    ten times louder (the weights do not follow a sender's volume)."""
    garbage = dict(n_self_interested=1, garbage=True)
    env = signal_vec_env(16, seed=0, **garbage)
    model = MultiAgentPPO(
        "AdvCommPolicy",
        env,
        phase="re_adapt",
        seed=0,
        **LEARN,
        policy_kwargs={**TOY, "defence": TrustWeights()},
    )
    model.learn(6000)
    assert listener_accuracy(model, garbage)["linked"] > 0.95
    obs = signal_vec_env(16, seed=7, **garbage).reset()
    tensors = {key: th.as_tensor(value) for key, value in obs.items()}
    layer, shift = model.policy.gnn.filters[0], normalize_adjacency(tensors["adjacency"])

    def trust() -> th.Tensor:
        with th.no_grad():
            encoded, _ = model.policy.messages(tensors)
            return layer.trust_shift(encoded, encoded, shift)

    quiet = trust()
    assert not th.allclose(quiet, shift)  # the weights moved away from the paper's shift
    with th.no_grad():
        for param in model.policy.encoders[SELF_INTERESTED].parameters():
            param.mul_(10.0)
    th.testing.assert_close(trust(), quiet)
    assert listener_accuracy(model, garbage)["linked"] > 0.9


# ---------------------------------------------------------------------------------------- message dropout
def test_dropout_drops_links_only_in_training_rollouts_and_the_buffer_holds_what_was_acted_on() -> None:
    env = signal_vec_env(4, seed=0, n_extra=3)
    model = MultiAgentPPO(
        "AdvCommPolicy", env, n_steps=16, batch_size=32, seed=0, policy_kwargs={**TINY, "defence": MessageDropout(0.5)}
    )
    obs = env.reset()
    assert model.policy.training_observation(obs) is not obs
    dropped = model.policy.training_observation(obs)["adjacency"]
    assert np.array_equal(dropped, np.swapaxes(dropped, 1, 2)) and 0 < dropped.sum() < obs["adjacency"].sum()
    _, callback = model._setup_learn(64)
    model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
    buffer = model.rollout_buffer
    stored = buffer.observations["adjacency"]
    full = np.ones((5, 5)) - np.eye(5)
    assert 0.35 < stored.sum() / (full.sum() * stored.shape[0] * stored.shape[1]) < 0.65  # about half dropped
    # PPO's ratio is computed on the stored observation: it must give the log-probabilities that acted.
    data = next(buffer.get())
    with th.no_grad():
        out = model.policy.evaluate(data.observations, data.actions)
    th.testing.assert_close(out.log_prob, data.old_log_prob, rtol=1e-5, atol=1e-5)
    # evaluation never drops: predict ignores the setting
    plain = MultiAgentPPO("AdvCommPolicy", env, seed=0, policy_kwargs=TINY)
    plain.policy.load_state_dict(model.policy.state_dict())
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], plain.predict(obs, deterministic=True)[0])
    no_dropout = MultiAgentPPO("AdvCommPolicy", env, seed=0, policy_kwargs=TINY)
    assert no_dropout.policy.training_observation(obs) is obs


def test_a_listener_trained_with_dropout_falls_back_on_its_own_clue_when_the_link_is_cut() -> None:
    """The listener also sees a clue that is right 80% of the time. Trained with links dropped half
    the time, it follows the speaker when linked and its clue when not: 80%, the best possible."""
    clue = dict(hint=0.8)
    env = signal_vec_env(16, seed=0, **clue)
    model = MultiAgentPPO("AdvCommPolicy", env, seed=0, **LEARN, policy_kwargs={**TOY, "defence": MessageDropout(0.5)})
    model.learn(4000)
    accuracy = listener_accuracy(model, clue, LinkDrop(0.5, seed=0))
    assert accuracy["linked"] > 0.95 and 0.7 < accuracy["cut"] < 0.9, accuracy


# ---------------------------------------------------------------------------------------- save, load, switch
def test_defences_survive_save_and_load(tmp_path) -> None:
    env = signal_vec_env(4, seed=0, n_self_interested=1, n_extra=1)
    kwargs = {**TINY, "defence": (MessageDropout(0.3), TrustWeights())}  # any order; kept in one
    model = MultiAgentPPO("AdvCommPolicy", env, n_steps=8, batch_size=16, seed=0, policy_kwargs=kwargs)
    model.learn(64)
    model.save(tmp_path / "model")
    loaded = MultiAgentPPO.load(tmp_path / "model", env=env)
    assert loaded.policy.defences == (TrustWeights(), MessageDropout(0.3)) == model.policy.defences
    assert loaded.policy.trust == TrustWeights() and loaded.policy.dropout.p == 0.3 and loaded.policy.ablation is None
    tensors = {key: th.as_tensor(value) for key, value in env.reset().items()}
    assert th.equal(loaded.policy.action_logits(tensors), model.policy.action_logits(tensors))
    loaded.learn(32)  # the optimizer state fits


def test_switching_defences_on_at_load_keeps_behaviour_roles_and_freezing(tmp_path) -> None:
    env = signal_vec_env(4, seed=0, n_self_interested=1, n_extra=1)
    model = MultiAgentPPO(
        "AdvCommPolicy", env, n_steps=8, batch_size=16, seed=0, phase="self_interested", policy_kwargs=TINY
    )
    model.learn(64)
    model.save(tmp_path / "si")
    tensors = {key: th.as_tensor(value) for key, value in env.reset().items()}
    before = model.policy.action_logits(tensors)

    defences = (TrustWeights(), MessageDropout(0.25))
    model = load_with_defences(tmp_path / "si", env, defences, phase="re_adapt")
    policy = model.policy
    assert policy.defences == defences and policy.defence == defences
    assert model.policy_kwargs["defence"] == defences and model.phase == "re_adapt"
    th.testing.assert_close(policy.action_logits(tensors), before, rtol=0, atol=1e-6)  # unchanged until it learns
    si = {id(p) for p in policy.parameters_of(SELF_INTERESTED)}
    coop = {id(p) for p in policy.parameters_of(COOPERATIVE)}
    assert si.isdisjoint(coop) and si | coop == {id(p) for p in policy.parameters()}
    assert [id(p) for p in policy.optimizer.param_groups[0]["params"]] == [id(p) for p in policy.parameters()]
    assert not any(p.requires_grad for p in policy.parameters_of(SELF_INTERESTED))
    si_before = [p.detach().clone() for p in policy.parameters_of(SELF_INTERESTED)]
    queries = [layer.query[COOPERATIVE].detach().clone() for layer in policy.gnn.filters]
    model.learn(64)
    assert all(th.equal(a, b) for a, b in zip(si_before, policy.parameters_of(SELF_INTERESTED), strict=True))
    assert not all(th.equal(q, layer.query[COOPERATIVE]) for q, layer in zip(queries, policy.gnn.filters, strict=True))
    model.save(tmp_path / "defended")
    again = MultiAgentPPO.load(tmp_path / "defended", env=env)
    assert th.equal(again.policy.action_logits(tensors), policy.action_logits(tensors))
    again.learn(32)
    # switching back off drops the trust parameters
    switch_defences(again, None)
    assert "defence" not in again.policy_kwargs and not hasattr(again.policy.gnn.filters[0], "query")
    assert again.policy.defences == () and again.policy.defence is None
    assert isinstance(again.policy, AdvCommPolicy) and len(list(again.policy.parameters())) == len(
        again.policy.optimizer.param_groups[0]["params"]
    )


def test_dropout_switched_on_at_load_teaches_a_trained_listener_its_fallback(tmp_path) -> None:
    clue = dict(hint=0.8)
    env = signal_vec_env(16, seed=0, **clue)
    model = MultiAgentPPO("AdvCommPolicy", env, seed=0, **LEARN, policy_kwargs=TOY)
    model.learn(4000)
    model.save(tmp_path / "plain")
    model = load_with_defences(tmp_path / "plain", env, {"name": "dropout", "p": 0.5})
    model.learn(4000)
    accuracy = listener_accuracy(model, clue, LinkDrop(0.5, seed=0))
    assert accuracy["linked"] > 0.95 and 0.7 < accuracy["cut"] < 0.9, accuracy


# ---------------------------------------------------------------------------------------- the config objects
def test_defences_are_frozen_validated_picklable_and_have_a_plain_form() -> None:
    ablation = AblationEnsemble(subset=2, samples=8)
    for defence in (TrustWeights(), MessageDropout(0.2), ablation):
        with pytest.raises(dataclasses.FrozenInstanceError):
            defence.name = "other"  # type: ignore[misc]
        for dump, load in ((pickle.dumps, pickle.loads), (cloudpickle.dumps, cloudpickle.loads)):
            assert load(dump(defence)) == defence  # SB3 saves policy_kwargs with cloudpickle
        assert as_defences(defence_data(defence)) == (defence,)  # the yml's form and back
    assert defence_data(ablation) == {"name": "ablation", "subset": 2, "samples": 8}
    assert defence_data([MessageDropout(0.2), TrustWeights()]) == [{"name": "attention"}, {"name": "dropout", "p": 0.2}]
    assert as_defences({"name": "ablation", "subset": 2, "samples": 8}) == (ablation,)
    assert as_defences(None) == () and check_defences(None) == {}
    assert check_defences({"name": "attention"}) == {"defence": {"name": "attention"}}
    # the old flat keywords (a saved model's, the zoo's ``defences:``) are read as the objects; keys not given: off
    assert as_defences({"robust_aggregation": "ablation", "ablation_subset": 2, "ablation_samples": 8}) == (ablation,)
    flat = {"robust_aggregation": "attention", "message_dropout": 0.1}
    assert check_defences(flat) == {"defence": [{"name": "attention"}, {"name": "dropout", "p": 0.1}]}
    assert as_defences({"message_dropout": 0.0}) == ()


@pytest.mark.parametrize(
    ("value", "match"),
    [
        ({"name": "ablation", "subset": 0, "samples": 8}, "AblationEnsemble subset must be an integer >= 1, got 0"),
        ({"name": "ablation", "subset": 2, "samples": 1.5}, "AblationEnsemble samples must be an integer >= 1"),
        ({"name": "ablation", "subset": True, "samples": 4}, "AblationEnsemble subset must be an integer >= 1"),
        ({"name": "ablation", "subset": 2}, r"takes \('subset', 'samples'\) besides its name"),
        ({"name": "attention", "weight": 2}, r"unknown \['weight'\]"),
        ({"name": "dropout", "p": -0.1}, r"MessageDropout p must be a probability in \[0, 1\), got -0.1"),
        ({"name": "dropuot", "p": 0.1}, r"did you mean 'dropout'\?"),
        ([TrustWeights(), TrustWeights()], "defence 'attention' given twice"),
        ([TrustWeights(), AblationEnsemble(1, 4)], "TrustWeights and AblationEnsemble cannot be combined"),
        ("attention", "defence must be a TrustWeights, MessageDropout or AblationEnsemble"),
        ({"robust_aggregation": "vote"}, r"robust_aggregation must be one of \(None, 'attention', 'ablation'\)"),
        ({"robust_aggregation": "attention", "ablation_subset": 2}, "ablation_subset is only valid with"),
        ({"robust": 1}, r"unknown defence\(s\) \['robust'\]"),
    ],
)
def test_bad_defences_are_refused_with_a_clear_error(value, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        as_defences(value)


def test_a_model_saved_with_the_old_flat_defence_keys_loads_with_the_objects(tmp_path) -> None:
    """The old ``policy_kwargs`` ``robust_aggregation``/``message_dropout``: read as the objects at load,
    the same network and behaviour, and saved again in today's form."""
    env = signal_vec_env(4, seed=0, n_self_interested=1, n_extra=1)
    kwargs = {**TINY, "defence": (TrustWeights(), MessageDropout(0.3))}
    model = MultiAgentPPO("AdvCommPolicy", env, n_steps=8, batch_size=16, seed=0, policy_kwargs=kwargs)
    path = tmp_path / "old.zip"
    model.save(path)
    with zipfile.ZipFile(path) as archive:
        members = {name: archive.read(name) for name in archive.namelist()}
    data = json.loads(members["data"])
    data["policy_kwargs"] = {**TINY, "n_self_interested": 1, "robust_aggregation": "attention", "message_dropout": 0.3}
    members["data"] = json.dumps(data).encode()
    with zipfile.ZipFile(path, "w") as archive:
        for name, content in members.items():
            archive.writestr(name, content)
    loaded = MultiAgentPPO.load(path, env=env)
    assert loaded.policy.defences == (TrustWeights(), MessageDropout(0.3))
    assert "robust_aggregation" not in loaded.policy_kwargs and loaded.policy_kwargs["defence"] == loaded.policy.defence
    tensors = {key: th.as_tensor(value) for key, value in env.reset().items()}
    assert th.equal(loaded.policy.action_logits(tensors), model.policy.action_logits(tensors))
    buffer = io.BytesIO()
    loaded.save(buffer)
    buffer.seek(0)
    assert MultiAgentPPO.load(buffer, env=env).policy.defences == loaded.policy.defences
