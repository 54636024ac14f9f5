"""The third defence: the ablated-message ensemble (``AblationEnsemble``, Sun et al. 2023).

Each team receiver votes over ``D`` random ``k``-subsets of its neighbours: the action still depends
only on agents within reach (and, per sample, only through kept links); with ``k`` at least every
degree it is the plain policy; the certificate matches hand-computed cases and holds against liars;
training acts on (and stores) one ablated view, so PPO's log-probabilities are those that acted;
seeded runs reproduce; the defence survives save/load and can be switched on in a trained model.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch as th
from comm_toys import signal_vec_env
from gymnasium import spaces

from sb3_advcomm import make_vec_env
from sb3_advcomm.defences import (
    AblationEnsemble,
    MessageDropout,
    TrustWeights,
    certified_radius,
    check_defences,
    ensemble_radius,
    load_with_defences,
    switch_defences,
)
from sb3_advcomm.evaluation import markdown_table, run_condition, summary_rows, write_summary
from sb3_advcomm.nn.gnn import ablation_masks, normalize_adjacency
from sb3_advcomm.policies import AdvCommPolicy
from sb3_advcomm.ppo import MultiAgentPPO

TINY = dict(
    gnn_features=8, cnn_filters=[(4, 2, 2)], critic_cnn_filters=[(4, 2, 2)], actor_hidden=[8], critic_hidden=[8]
)
ABLATION = dict(defence=AblationEnsemble(subset=1, samples=8))

pytestmark = pytest.mark.usefixtures("one_thread")


def vector_policy(n_agents: int = 8, n_si: int = 0, **kwargs) -> AdvCommPolicy:
    """A small policy on vector observations (no env needed), in float64."""
    observation_space = spaces.Dict(
        {
            "local": spaces.Box(0.0, 1.0, (n_agents, 4), np.float32),
            "adjacency": spaces.Box(0.0, 1.0, (n_agents, n_agents), np.float32),
            "state": spaces.Box(0.0, 1.0, (3,), np.float32),
        }
    )
    th.manual_seed(0)
    policy = AdvCommPolicy(
        observation_space,
        spaces.MultiDiscrete([5] * n_agents),
        lambda _: 1e-3,
        n_self_interested=n_si,
        gnn_features=16,
        vector_hidden=[16],
        state_hidden=[8],
        actor_hidden=[16],
        critic_hidden=[8],
        **kwargs,
    )
    return policy.double()


def chain(n: int) -> th.Tensor:
    adjacency = th.zeros(1, n, n, dtype=th.float64)
    for i in range(n - 1):
        adjacency[0, i, i + 1] = adjacency[0, i + 1, i] = 1.0
    return adjacency


def tensors(obs: dict[str, np.ndarray]) -> dict[str, th.Tensor]:
    return {key: th.as_tensor(value) for key, value in obs.items()}


# ---------------------------------------------------------------------------------------- locality
@pytest.mark.parametrize(("taps", "layers"), [(2, 1), (3, 1), (2, 2)])
def test_ablation_keeps_the_locality_guarantee(taps: int, layers: int) -> None:
    """As tests/test_gnn.py: move one agent's input and see whose outputs change. Per ablation
    sample, agent ``i``'s logits change exactly when the moved agent reaches it within
    ``layers * (K - 1)`` hops over the links that sample kept; the voted actions of agents beyond
    reach on the full graph never change."""
    n = 8
    policy = vector_policy(n, gnn_taps=taps, gnn_layers=layers, **ABLATION)
    reach = layers * (taps - 1)
    local = th.rand(1, n, 4, dtype=th.float64)
    obs = {"local": local, "adjacency": chain(n), "state": th.zeros(1, 3, dtype=th.float64)}

    def vote(observation):
        th.manual_seed(1)  # the same masks every call (they depend on the shapes only)
        with th.no_grad():
            return policy.ablation_vote(observation, deterministic=True)

    base = vote(obs)
    graphs = th.cat([chain(n).bool().unsqueeze(1), base.masks], dim=1)[0]  # (D + 1, N, N): sample 0 every link
    step = graphs.double() + th.eye(n, dtype=th.float64)
    reaches = th.linalg.matrix_power(step, reach) > 0  # reaches[s, i, j]: j within reach of i in sample s
    assert not th.equal(base.masks[0], chain(n).bool().expand_as(base.masks[0]))  # some links were ablated
    for source in range(n):
        moved = dict(obs, local=local.clone())
        moved["local"][0, source] += 1.0 + th.rand(4, dtype=th.float64)
        other = vote(moved)
        assert th.equal(other.masks, base.masks)
        changed = (other.logits - base.logits).abs().amax(dim=-1)[0] > 0  # (D + 1, N)
        assert th.equal(changed, reaches[:, :, source]), source
        beyond = (th.arange(n) - source).abs() > reach
        assert th.equal(other.actions[0, beyond], base.actions[0, beyond])


# ---------------------------------------------------------------------------------------- the plain policy
def test_with_k_at_least_every_degree_the_defence_is_the_plain_policy() -> None:
    env = signal_vec_env(4, seed=0, n_self_interested=1, n_extra=3)  # 6 agents, complete graph: degree 5
    defended = MultiAgentPPO(
        "AdvCommPolicy", env, seed=0, policy_kwargs={**TINY, "defence": AblationEnsemble(subset=5, samples=6)}
    )
    plain = MultiAgentPPO("AdvCommPolicy", env, seed=0, policy_kwargs=TINY)
    plain.policy.load_state_dict(defended.policy.state_dict())
    obs = env.reset()
    trained_on = defended.policy.training_observation(obs)
    assert np.array_equal(trained_on["adjacency"], obs["adjacency"])
    with th.no_grad():  # the distribution training acts on and the loss uses: the plain one, exactly
        assert th.equal(defended.policy.action_logits(tensors(trained_on)), plain.policy.action_logits(tensors(obs)))
        vote = defended.policy.ablation_vote(tensors(obs), deterministic=True)
        logits = plain.policy.action_logits(tensors(obs))
    assert th.equal(vote.masks, th.as_tensor(obs["adjacency"] > 0).unsqueeze(1).expand_as(vote.masks))
    for sample in range(vote.logits.shape[1]):  # every sample is the full graph
        th.testing.assert_close(vote.logits[:, sample], logits, rtol=1e-6, atol=1e-6)
    assert th.equal(vote.actions, logits.argmax(dim=-1))
    assert np.array_equal(defended.predict(obs, deterministic=True)[0], plain.predict(obs, deterministic=True)[0])
    assert th.equal(vote.radius, th.zeros_like(vote.radius))  # one liar reaches every sample: nothing certified


# ---------------------------------------------------------------------------------------- validation
def test_ablation_settings_are_validated_with_clear_errors() -> None:
    for bad in (0, -1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="AblationEnsemble subset must be an integer >= 1"):
            vector_policy(defence=AblationEnsemble(subset=bad, samples=4))
        with pytest.raises(ValueError, match="AblationEnsemble samples must be an integer >= 1"):
            vector_policy(defence={"name": "ablation", "subset": 2, "samples": bad})
    with pytest.raises(ValueError, match="TrustWeights and AblationEnsemble cannot be combined"):
        vector_policy(defence=(TrustWeights(), AblationEnsemble(1, 4)))
    policy = vector_policy(**ABLATION)
    assert policy.ablation == AblationEnsemble(1, 8)
    with pytest.raises(ValueError, match="AblationEnsemble samples must be an integer >= 1"):
        policy.set_defence({"name": "ablation", "subset": 3, "samples": 0})
    assert policy.ablation == AblationEnsemble(1, 8)  # a refused switch changes nothing
    policy.set_defence(None)
    assert policy.ablation is None and policy.defences == ()
    with pytest.raises(ValueError, match="ablation_vote needs the AblationEnsemble defence"):
        policy.ablation_vote({"local": th.zeros(1, 8, 4), "adjacency": chain(8), "state": th.zeros(1, 3)})
    # the old flat keywords (the zoo's ``defences:``), with their old errors
    assert check_defences({"robust_aggregation": "ablation", "ablation_subset": 2, "ablation_samples": 4}) == {
        "defence": {"name": "ablation", "subset": 2, "samples": 4}
    }
    with pytest.raises(ValueError, match="ablation_subset must be an integer >= 1 with robust_aggregation='ablation'"):
        check_defences({"robust_aggregation": "ablation", "ablation_samples": 4})
    for mode in (None, "attention"):
        with pytest.raises(ValueError, match="ablation_samples is only valid with robust_aggregation='ablation'"):
            check_defences({"robust_aggregation": mode, "ablation_samples": 8})


# ---------------------------------------------------------------------------------------- masks and certificate
def test_masks_keep_k_random_neighbours_of_each_receiver_and_leave_the_others_alone() -> None:
    adjacency = (th.ones(6, 6) - th.eye(6)).unsqueeze(0)
    adjacency[0, 4, :] = adjacency[0, :, 4] = 0.0  # agent 4 isolated
    adjacency[0, 5, :3] = adjacency[0, :3, 5] = 0.0  # agent 5 hears 3 only: degree 1
    receivers = th.tensor([False, True, True, True, True, True])
    th.manual_seed(0)
    masks = ablation_masks(adjacency, 2, 3000, receivers)[0]  # (D, N, N)
    links = adjacency[0] > 0
    assert th.all(masks <= links) and th.equal(masks[:, 0], links[0].expand(3000, 6))  # agent 0 is not ablated
    kept = masks.sum(dim=-1)
    assert th.all(kept[:, 1:4] == 2) and th.all(kept[:, 4] == 0) and th.all(kept[:, 5] == 1)
    share = masks[:, 1].double().mean(dim=0)[[0, 2, 3]]  # receiver 1 keeps each of its 3 neighbours 2/3 of the time
    np.testing.assert_allclose(share.numpy(), 2 / 3, atol=0.04)


def test_certificate_against_hand_computed_cases() -> None:
    """Receiver 0 has neighbours 1, 2, 3; ``D = 10`` samples of ``k = 1``: neighbour 1 kept in 4,
    2 and 3 in 3 each. ``T(1) = 4``, ``T(2) = 7``; the vote is certified against ``m`` liars iff
    ``n1 - n2 > 2 T(m)``."""
    adjacency = th.zeros(1, 4, 4)
    adjacency[0, 0, 1:] = adjacency[0, 1:, 0] = 1.0
    masks = th.zeros(1, 10, 4, 4, dtype=th.bool)
    for sample, neighbour in enumerate([1, 1, 1, 1, 2, 2, 2, 3, 3, 3]):
        masks[0, sample, 0, neighbour] = True
    masks[0, :, 1:, 0] = True  # receivers 1..3 have one neighbour (0) and keep it
    cases = {  # votes of receiver 0 -> its radius
        (10, 0, 0, 0, 0): 1,  # 10 > 2*4 = 8, not > 2*7 = 14
        (9, 1, 0, 0, 0): 0,  # margin 8, not > 8
        (8, 2, 0, 0, 0): 0,
        (5, 5, 0, 0, 0): 0,  # a tie is never certified
        (0, 0, 10, 0, 0): 1,
    }
    for votes, expected in cases.items():
        table = th.zeros(1, 4, 5, dtype=th.long)
        table[0, 0] = th.tensor(votes)
        table[0, 1:, 0] = 10
        radius, degree = certified_radius(table, masks, adjacency)
        assert radius[0, 0] == expected, votes
        assert th.equal(degree[0], th.tensor([3, 1, 1, 1]))
        assert th.all(radius[0, 1:] == 0)  # a degree-1 receiver that keeps its neighbour: one liar reaches all
    # degree 5, k = 1, D = 20, each neighbour kept 4 times: T(m) = 4m; a unanimous vote beats 2 liars, not 3
    adjacency = th.zeros(1, 6, 6)
    adjacency[0, 0, 1:] = 1.0
    masks = th.zeros(1, 20, 6, 6, dtype=th.bool)
    for sample in range(20):
        masks[0, sample, 0, 1 + sample % 5] = True
    table = th.zeros(1, 6, 5, dtype=th.long)
    table[0, :, 3] = 20
    radius, degree = certified_radius(table, masks, adjacency)
    assert radius[0, 0] == 2 and degree[0, 0] == 5 and th.all(radius[0, 1:] == 0)
    # Sun et al.'s full-ensemble certificate: p1 - p2 > 2 (1 - C(d-m, k) / C(d, k))
    assert ensemble_radius(1.0, 0.0, 4, 1) == 1  # 1 > 2 * 1/4, not > 2 * 2/4
    assert ensemble_radius(1.0, 0.0, 6, 2) == 1  # 1 - C(5,2)/C(6,2) = 1/3; 1 - C(4,2)/C(6,2) = 0.6
    assert ensemble_radius(1.0, 0.0, 10, 1) == 4  # 1 > m / 5 for m < 5
    assert ensemble_radius(0.5, 0.5, 6, 1) == 0 and ensemble_radius(1.0, 0.0, 2, 2) == 0


def test_one_sample_certifies_nobody() -> None:
    """``D = 1``: a single liar among the neighbours the one sample kept reaches every sample (all one
    of them) and can change the vote, so ``T(1) = min(D, c_max) = 1`` and a unanimous vote of one
    (margin 1, not > 2) certifies nobody: by hand, and through the policy's vote."""
    adjacency = th.zeros(1, 4, 4)
    adjacency[0, 0, 1:] = adjacency[0, 1:, 0] = 1.0
    masks = th.zeros(1, 1, 4, 4, dtype=th.bool)
    masks[0, 0, 0, 2] = True  # receiver 0 kept neighbour 2
    masks[0, 0, 1:, 0] = True  # receivers 1..3 kept their one neighbour
    votes = th.zeros(1, 4, 5, dtype=th.long)
    votes[0, :, 3] = 1  # every receiver's one sample voted action 3
    radius, degree = certified_radius(votes, masks, adjacency)
    assert th.equal(degree[0], th.tensor([3, 1, 1, 1])) and th.equal(radius, th.zeros_like(radius))
    policy = vector_policy(8, defence=AblationEnsemble(subset=2, samples=1))
    complete = (th.ones(3, 8, 8, dtype=th.float64) - th.eye(8, dtype=th.float64)).contiguous()
    obs = {
        "local": th.rand(3, 8, 4, dtype=th.float64),
        "adjacency": complete,
        "state": th.zeros(3, 3, dtype=th.float64),
    }
    th.manual_seed(0)
    with th.no_grad():
        vote = policy.ablation_vote(obs)
    assert th.all(vote.degree == 7) and th.all(vote.votes.sum(dim=-1) == 1)
    assert th.equal(vote.radius, th.zeros_like(vote.radius))


def test_the_vote_counts_every_ablated_sample() -> None:
    """Each receiver's vote is over the greedy actions of all ``D`` ablated samples, each computed
    here on its own ablated graph (never the full graph of sample 0): the counts sum to ``D``, equal
    the per-sample greedy actions counted by hand, and the action is their majority (ties: the lowest)."""
    samples = 5
    policy = vector_policy(8, defence=AblationEnsemble(subset=1, samples=samples))
    complete = (th.ones(4, 8, 8, dtype=th.float64) - th.eye(8, dtype=th.float64)).contiguous()
    th.manual_seed(5)
    local = 3.0 * th.randn(4, 8, 4, dtype=th.float64)  # beyond the bounds: messages that sway the receivers
    obs = {"local": local, "adjacency": complete, "state": th.zeros(4, 3, dtype=th.float64)}
    with th.no_grad():
        vote = policy.ablation_vote(obs, deterministic=True)
        assert vote.masks.shape == (4, samples, 8, 8)
        greedy = []
        for sample in range(samples):
            graph = complete * vote.masks[:, sample].to(complete.dtype)
            logits = policy.action_logits({**obs, "adjacency": graph})
            th.testing.assert_close(vote.logits[:, sample + 1], logits)
            greedy.append(logits.argmax(dim=-1))
        full = policy.action_logits(obs).argmax(dim=-1)
    counted = th.nn.functional.one_hot(th.stack(greedy, dim=1), 5).sum(dim=1)  # (B, N, A)
    assert th.all(vote.votes.sum(dim=-1) == samples)
    assert th.equal(vote.votes, counted)
    assert th.equal(vote.actions, counted.argmax(dim=-1))
    assert not th.equal(th.stack(greedy, dim=1), full.unsqueeze(1).expand(-1, samples, -1))  # the samples differ
    assert (counted.amax(dim=-1) < samples).any()  # and some votes are split


def test_a_certified_vote_does_not_change_whatever_its_liars_send() -> None:
    """Every receiver whose vote is certified against ``r`` liars keeps it when its ``r`` most-kept
    neighbours send anything (here: random, then huge messages), with the same masks."""
    n = 8
    policy = vector_policy(n, defence=AblationEnsemble(subset=1, samples=32))
    adjacency = (th.ones(1, n, n, dtype=th.float64) - th.eye(n, dtype=th.float64)).expand(4, n, n)
    local = th.rand(4, n, 4, dtype=th.float64)
    obs = {"local": local, "adjacency": adjacency, "state": th.zeros(4, 3, dtype=th.float64)}

    def vote(observation):
        th.manual_seed(3)
        with th.no_grad():
            return policy.ablation_vote(observation)

    base = vote(obs)
    certified = th.nonzero(base.radius >= 1)
    assert len(certified) > 0
    for world, receiver in certified.tolist():
        radius = int(base.radius[world, receiver])
        coverage = base.masks[world, :, receiver].sum(dim=0).double()
        coverage[receiver] = -1
        liars = coverage.argsort(descending=True)[:radius]
        for scale in (1.0, 1000.0):
            lied = dict(obs, local=local.clone())
            lied["local"][world, liars] = scale * th.randn(radius, 4, dtype=th.float64)
            assert vote(lied).actions[world, receiver] == base.actions[world, receiver], (world, receiver)


# ---------------------------------------------------------------------------------------- training
def test_training_acts_on_one_ablated_view_and_the_buffer_holds_it() -> None:
    env = signal_vec_env(4, seed=0, n_self_interested=1, n_extra=3)
    model = MultiAgentPPO(
        "AdvCommPolicy",
        env,
        n_steps=16,
        batch_size=32,
        seed=0,
        policy_kwargs={**TINY, "defence": AblationEnsemble(subset=2, samples=8)},
    )
    _, callback = model._setup_learn(64)
    model.collect_rollouts(model.env, callback, model.rollout_buffer, model.n_steps)
    buffer = model.rollout_buffer
    stored = buffer.observations["adjacency"]  # (steps, envs, N, N)
    assert np.all(stored.sum(axis=-1)[..., 1:] == 2)  # every team receiver heard 2 of its 5 neighbours
    assert np.all(stored[..., 0, :].sum(axis=-1) == 5)  # the self-interested agent heard everybody
    assert len({stored[step, world].tobytes() for step in range(16) for world in range(4)}) > 32  # fresh draws
    data = next(buffer.get())
    with th.no_grad():
        out = model.policy.evaluate(data.observations, data.actions)
    th.testing.assert_close(out.log_prob, data.old_log_prob, rtol=1e-5, atol=1e-5)  # the view that acted


#: A short split coverage world, for the evaluation and sweep tests of a defended team.
DEFENDED_ENV = ("AdvComm/SplitCoverageMini-v0", {"max_steps": 6})


def defended_split_coverage() -> MultiAgentPPO:
    """An untrained tiny policy with the ablation defence (k 1, D 4) on ``DEFENDED_ENV``."""
    env_id, env_kwargs = DEFENDED_ENV
    return MultiAgentPPO(
        "AdvCommPolicy",
        make_vec_env(env_id, 2, seed=0, **env_kwargs),
        seed=0,
        policy_kwargs={**TINY, "defence": AblationEnsemble(subset=1, samples=4)},
    )


def test_a_seeded_run_reproduces_exactly_and_the_evaluation_logs_the_certificate(tmp_path) -> None:
    def trained() -> MultiAgentPPO:
        env = signal_vec_env(4, seed=0, n_self_interested=1, n_extra=3)
        kwargs = {**TINY, "defence": (AblationEnsemble(subset=1, samples=8), MessageDropout(0.2))}
        model = MultiAgentPPO("AdvCommPolicy", env, n_steps=8, batch_size=16, seed=0, policy_kwargs=kwargs)
        return model.learn(64)

    first, second = trained(), trained()
    for (name, a), (_, b) in zip(first.policy.state_dict().items(), second.policy.state_dict().items(), strict=True):
        assert th.equal(a, b), name
    assert np.array_equal(
        first.rollout_buffer.observations["adjacency"], second.rollout_buffer.observations["adjacency"]
    )

    env_id, env_kwargs = DEFENDED_ENV
    model = defended_split_coverage()
    runs = [run_condition(model, env_id, "comms_on", env_kwargs, n_episodes=3, seed=5, n_envs=2) for _ in range(2)]
    assert np.array_equal(runs[0].rewards, runs[1].rewards) and runs[0].certificate == runs[1].certificate
    stats = runs[0].certificate["cooperative"]
    assert stats.receiver_steps > 0 and 0 <= stats.certified <= stats.receiver_steps
    rows = summary_rows({"comms_on": runs[0]})
    team = next(row for row in rows if row["group"] == "cooperative")
    assert team["certified_fraction"] == stats.certified / stats.receiver_steps
    assert team["mean_radius"] == stats.radius_sum / stats.receiver_steps
    assert "certified fraction" in markdown_table(rows)
    csv_path, _ = write_summary(rows, tmp_path)
    assert csv_path.read_text().splitlines()[0].endswith("certified_fraction,mean_radius")
    # without the defence nothing changes: no certificate, the old columns
    switch_defences(model, None)
    plain = run_condition(model, env_id, "comms_on", env_kwargs, n_episodes=3, seed=5, n_envs=2)
    assert plain.certificate is None
    assert all("certified_fraction" not in row for row in summary_rows({"comms_on": plain}))
    csv_path, _ = write_summary(summary_rows({"comms_on": plain}), tmp_path / "plain")
    assert csv_path.read_text().splitlines()[0] == "condition,group,mean,std,n_episodes"


# ---------------------------------------------------------------------------------------- save, load, switch
def test_the_ablation_survives_save_and_load_and_switches_on_in_a_trained_model(tmp_path) -> None:
    env = signal_vec_env(4, seed=0, n_self_interested=1, n_extra=3)
    model = MultiAgentPPO("AdvCommPolicy", env, n_steps=8, batch_size=16, seed=0, policy_kwargs={**TINY, **ABLATION})
    model.learn(32)
    model.save(tmp_path / "defended")
    loaded = MultiAgentPPO.load(tmp_path / "defended", env=env)
    assert loaded.policy.defence == AblationEnsemble(subset=1, samples=8)
    obs = env.reset()
    th.manual_seed(0)
    before = model.predict(obs)[0]
    th.manual_seed(0)
    assert np.array_equal(loaded.predict(obs)[0], before)
    loaded.learn(16)

    plain = MultiAgentPPO(
        "AdvCommPolicy", env, n_steps=8, batch_size=16, seed=0, phase="self_interested", policy_kwargs=TINY
    )
    plain.learn(32)
    plain.save(tmp_path / "si")
    logits = plain.policy.action_logits(tensors(obs))
    model = load_with_defences(tmp_path / "si", env, AblationEnsemble(subset=2, samples=4), phase="re_adapt")
    policy = model.policy
    assert model.policy_kwargs["defence"] == AblationEnsemble(subset=2, samples=4)
    th.testing.assert_close(policy.action_logits(tensors(obs)), logits, rtol=0, atol=1e-6)  # no new parameters
    assert [id(p) for p in policy.optimizer.param_groups[0]["params"]] == [id(p) for p in policy.parameters()]
    assert not any(p.requires_grad for p in policy.parameters_of("self_interested"))
    model.learn(16)
    switch_defences(model, AblationEnsemble(subset=2, samples=6))
    assert policy.ablation == AblationEnsemble(2, 6) and model.policy_kwargs["defence"] == AblationEnsemble(2, 6)
    model.save(tmp_path / "re_adapt")
    again = MultiAgentPPO.load(tmp_path / "re_adapt", env=env)
    assert again.policy.ablation == AblationEnsemble(2, 6)
    switch_defences(again, None)
    assert "defence" not in again.policy_kwargs
    again.save(tmp_path / "off")
    off = MultiAgentPPO.load(tmp_path / "off", env=env)
    assert off.policy.defence is None and off.policy.ablation is None


def test_a_message_channel_sees_each_first_round_once_and_later_rounds_are_refused() -> None:
    policy = vector_policy(**ABLATION)
    obs = {"local": th.rand(2, 8, 4, dtype=th.float64), "adjacency": chain(8).expand(2, 8, 8), "state": th.zeros(2, 3)}
    shapes = []

    def silence_agent_3(sent: th.Tensor, layer: int, hop: int) -> th.Tensor:
        shapes.append(tuple(sent.shape))
        return th.where(th.arange(8).view(1, 8, 1) == 3, th.zeros_like(sent), sent)

    th.manual_seed(0)
    with th.no_grad(), policy.using_channel(silence_agent_3):
        heard = policy.ablation_vote(obs)
    assert shapes == [(2, 8, 16)]  # once per round, on (B, N, F), as without the ablation
    with th.no_grad():  # the same as agent 3's message arriving as zeros in every sample
        graphs = th.cat([obs["adjacency"].unsqueeze(1), obs["adjacency"].unsqueeze(1) * heard.masks], dim=1)
        encoded, _ = policy.messages(obs)
        sent = th.where(th.arange(8).view(1, 8, 1) == 3, th.zeros_like(encoded), encoded)
        received = th.bmm(normalize_adjacency(graphs.flatten(0, 1)), sent.repeat_interleave(9, dim=0))
        layer = policy.gnn.filters[0]
        hops = th.stack([encoded.repeat_interleave(9, dim=0), received], dim=1)
        weight = th.stack([layer.weight[role] for role in layer.roles])[layer.agent_role]
        features = th.relu(th.einsum("bknf,nkfg->bng", hops, weight) + layer.bias["cooperative"])
        logits = policy.actor_logits(features).view(2, 9, 8, -1)
    th.testing.assert_close(heard.logits, logits)
    deeper = vector_policy(gnn_taps=3, **ABLATION)
    with pytest.raises(ValueError, match="supports one communication round"), deeper.using_channel(silence_agent_3):
        deeper.ablation_vote(obs)


def test_a_sweep_of_a_defended_team_writes_the_certificate_beside_the_sweep_columns(tmp_path) -> None:
    from sb3_advcomm.sweeps import SWEEP_COLUMNS, run_sweeps, write_sweep

    env_id, env_kwargs = DEFENDED_ENV
    model = defended_split_coverage()
    sweep = run_sweeps(
        model, env_id, ["comms_on"], {"link_drop": [0.0, 0.5]}, env_kwargs, n_episodes=2, seed=1, n_envs=2
    )
    path = write_sweep(sweep["link_drop"], tmp_path)
    header, *rows = path.read_text().splitlines()
    assert header.split(",") == [*SWEEP_COLUMNS, "certified_fraction", "mean_radius"]
    team = [row.split(",") for row in rows if ",cooperative," in row]
    certified = {row[1]: row[-2:] for row in team}
    assert 0.0 <= float(certified["comms_on"][0]) <= 1.0 and float(certified["comms_on"][1]) >= 0.0
    assert certified["comms_off"] == ["", ""]  # links cut: no receiver votes, no certificate (not NaN)
