"""The heterogeneous AGNN: adjacency normalisation, paper eq. 3, locality, heterogeneity, encoders."""

from __future__ import annotations

import numpy as np
import pytest
import torch as th

from sb3_advcomm.nn.encoders import PAPER_CNN_FILTERS, BoundsScaler, ConvEncoder, check_filters
from sb3_advcomm.nn.gnn import HeterogeneousAGNN, normalize_adjacency
from sb3_advcomm.roles import COOPERATIVE, SELF_INTERESTED


def random_graph(rng: np.random.Generator, n: int, p: float = 0.4, isolated: int | None = None) -> np.ndarray:
    upper = np.triu(rng.random((n, n)) < p, k=1)
    adjacency = (upper | upper.T).astype(np.float32)
    if isolated is not None:
        adjacency[isolated, :] = 0
        adjacency[:, isolated] = 0
    return adjacency


@pytest.mark.parametrize("mode", ["symmetric", "row", "none"])
def test_normalization_matches_formula_and_isolated_rows_are_zero(mode: str) -> None:
    rng = np.random.default_rng(0)
    adjacency = random_graph(rng, 7, isolated=3)
    adjacency[0] = adjacency[:, 0] = 0
    adjacency[0, 1] = adjacency[1, 0] = 1  # make sure agent 0 has a link
    shift = normalize_adjacency(th.as_tensor(adjacency)[None], mode)[0].numpy()
    degree = adjacency.sum(1)
    with np.errstate(divide="ignore"):
        inv = np.where(degree > 0, 1 / degree, 0.0)
    expected = {
        "symmetric": np.sqrt(inv)[:, None] * adjacency * np.sqrt(inv)[None, :],
        "row": inv[:, None] * adjacency,
        "none": adjacency,
    }[mode]
    assert np.all(np.isfinite(shift))
    np.testing.assert_allclose(shift, expected, rtol=1e-6, atol=1e-7)
    assert np.all(shift[3] == 0) and np.all(shift[:, 3] == 0)


def test_symmetric_normalization_of_one_way_links_uses_in_and_out_degrees() -> None:
    """``S_ij = A_ij / sqrt(in_i out_j)``: an agent that hears nobody (a zero row) is still heard."""
    rng = np.random.default_rng(1)
    adjacency = random_graph(rng, 6, p=0.6)
    adjacency[0, 1] = adjacency[1, 0] = 1
    adjacency[1] = 0  # agent 1 hears nobody
    shift = normalize_adjacency(th.as_tensor(adjacency)[None], "symmetric")[0].numpy()
    received, sent = adjacency.sum(1), adjacency.sum(0)
    with np.errstate(divide="ignore", invalid="ignore"):
        expected = adjacency / np.sqrt(np.outer(received, sent))
    expected[adjacency == 0] = 0
    np.testing.assert_allclose(shift, expected, rtol=1e-6)
    assert np.all(shift[1] == 0) and shift[0, 1] > 0


@pytest.mark.parametrize("cut", ["sending", "receiving"])
def test_one_way_cut_stops_influence_in_one_direction_only(cut: str) -> None:
    """On a complete graph with agent 0 cut one way, 0's input reaches the team only if 0 still sends,
    and the team's inputs reach 0 only if 0 still receives."""
    th.manual_seed(0)
    n_agents = 5
    gnn = HeterogeneousAGNN(4, 16, 3, 2, n_agents, 1).double()
    adjacency = th.ones(1, n_agents, n_agents, dtype=th.float64) - th.eye(n_agents, dtype=th.float64)
    if cut == "sending":
        adjacency[0, :, 0] = 0
    else:
        adjacency[0, 0, :] = 0
    x = th.rand(1, n_agents, 4, dtype=th.float64)
    base = gnn(x, adjacency)
    for source in range(n_agents):
        moved = x.clone()
        moved[0, source] += 1.0
        changed = ((gnn(moved, adjacency) - base).abs().amax(dim=-1)[0] > 1e-12).tolist()
        if source == 0:
            assert changed == [True, *[cut == "receiving"] * (n_agents - 1)]
        else:
            assert changed[0] == (cut == "sending") and all(changed[1:])


def test_unknown_normalization_and_aggregation_raise() -> None:
    with pytest.raises(ValueError, match="adjacency_normalization"):
        normalize_adjacency(th.zeros(1, 2, 2), "laplacian")
    with pytest.raises(ValueError, match="gnn_aggregation"):
        HeterogeneousAGNN(4, 4, 2, 1, 3, 1, aggregation="median")


def literal_eq3(gnn: HeterogeneousAGNN, x: np.ndarray, adjacency: np.ndarray, n_si: int) -> np.ndarray:
    """Paper eq. 3 executed agent by agent: each agent only adds up messages its neighbours send."""
    shift = normalize_adjacency(th.as_tensor(adjacency, dtype=th.float64), gnn.normalization).numpy()
    n_agents = x.shape[0]
    for layer in gnn.filters:
        taps = layer.taps
        weights = {role: layer.weight[role].detach().double().numpy() for role in layer.roles}
        biases = {role: layer.bias[role].detach().double().numpy() for role in layer.roles}
        # messages[k][i]: what agent i holds after k hops; hop k+1 sums the neighbours' hop-k messages.
        messages = [list(x)]
        for _ in range(1, taps):
            previous = messages[-1]
            messages.append(
                [
                    sum(shift[i, j] * previous[j] for j in range(n_agents) if adjacency[i, j] > 0)
                    + np.zeros_like(previous[i])
                    for i in range(n_agents)
                ]
            )
        out = []
        for i in range(n_agents):
            role = SELF_INTERESTED if i < n_si else COOPERATIVE
            y = sum(messages[k][i] @ weights[role][k] for k in range(taps)) + biases[role]
            out.append(np.maximum(y, 0.0))
        x = np.stack(out)
    return x


@pytest.mark.parametrize(
    ("taps", "layers", "n_si", "normalization"),
    [
        (2, 1, 1, "symmetric"),
        (3, 2, 2, "symmetric"),
        (3, 1, 0, "row"),
        (4, 2, 1, "none"),
    ],
)
def test_batched_filter_equals_per_agent_eq3(taps: int, layers: int, n_si: int, normalization: str) -> None:
    th.manual_seed(0)
    rng = np.random.default_rng(1)
    n_agents, features = 6, 5
    gnn = HeterogeneousAGNN(features, 7, taps, layers, n_agents, n_si, "sum", normalization).double()
    x = rng.normal(size=(3, n_agents, features))
    adjacency = np.stack([random_graph(rng, n_agents, isolated=b) for b in range(3)])
    batched = gnn(th.as_tensor(x), th.as_tensor(adjacency, dtype=th.float64)).detach().numpy()
    for b in range(3):
        np.testing.assert_allclose(batched[b], literal_eq3(gnn, x[b], adjacency[b], n_si), rtol=1e-10, atol=1e-10)


def chain(n: int) -> np.ndarray:
    adjacency = np.zeros((n, n), dtype=np.float32)
    for i in range(n - 1):
        adjacency[i, i + 1] = adjacency[i + 1, i] = 1
    return adjacency


@pytest.mark.parametrize("sender_map", [False, True])
@pytest.mark.parametrize(("taps", "layers"), [(1, 1), (2, 1), (3, 1), (2, 2), (3, 2)])
def test_output_depends_only_on_agents_within_reach(taps: int, layers: int, sender_map: bool) -> None:
    """With or without the self-interested agents' sender maps (agents 0-1 here), which map each
    sender's row on its own."""
    th.manual_seed(0)
    n_agents = 8
    gnn = HeterogeneousAGNN(4, 16, taps, layers, n_agents, 2 if sender_map else 1, sender_map=sender_map).double()
    adjacency = th.as_tensor(chain(n_agents), dtype=th.float64)[None]
    x = th.rand(1, n_agents, 4, dtype=th.float64)
    reach = layers * (taps - 1)
    base = gnn(x, adjacency)
    for source in range(n_agents):
        moved = x.clone()
        moved[0, source] += 1.0 + th.rand(4, dtype=th.float64)
        changed = (gnn(moved, adjacency) - base).abs().amax(dim=-1)[0] > 1e-12
        for agent in range(n_agents):
            assert bool(changed[agent]) == (abs(agent - source) <= reach), (source, agent, reach)


def test_roles_filter_with_their_own_taps() -> None:
    th.manual_seed(0)
    n_agents, n_si = 5, 2
    gnn = HeterogeneousAGNN(3, 6, 2, 1, n_agents, n_si)
    x = th.rand(2, n_agents, 3)
    adjacency = th.ones(2, n_agents, n_agents) - th.eye(n_agents)
    base = gnn(x, adjacency)
    with th.no_grad():
        gnn.filters[0].weight[SELF_INTERESTED].add_(0.5)
    after = gnn(x, adjacency)
    diff = (after - base).abs().amax(dim=(0, 2))
    assert th.all(diff[:n_si] > 0) and th.all(diff[n_si:] == 0)
    # The same input and neighbourhood give the same output within a role, not across roles.
    same = th.ones(1, n_agents, 3)
    out = gnn(same, adjacency[:1])[0]
    assert th.allclose(out[0], out[1]) and th.allclose(out[2], out[4])
    assert not th.allclose(out[0], out[2])


def test_self_interested_parameters_are_separate_and_absent_without_that_role() -> None:
    gnn = HeterogeneousAGNN(3, 4, 2, 2, 4, 1)
    si = {id(p) for p in gnn.role_parameters(SELF_INTERESTED)}
    coop = {id(p) for p in gnn.role_parameters(COOPERATIVE)}
    assert si.isdisjoint(coop) and si | coop == {id(p) for p in gnn.parameters()}
    assert list(HeterogeneousAGNN(3, 4, 2, 1, 4, 0).role_parameters(SELF_INTERESTED)) == []


@pytest.mark.parametrize("normalization", ["symmetric", "row", "none"])
def test_isolated_agents_give_finite_local_only_outputs(normalization: str) -> None:
    th.manual_seed(0)
    gnn = HeterogeneousAGNN(3, 4, 3, 1, 4, 1, normalization=normalization)
    x = th.rand(2, 4, 3)
    out = gnn(x, th.zeros(2, 4, 4))
    assert th.all(th.isfinite(out))
    layer = gnn.filters[0]
    for i in range(4):
        role = SELF_INTERESTED if i < 1 else COOPERATIVE
        expected = th.relu(x[:, i] @ layer.weight[role][0] + layer.bias[role])
        assert th.allclose(out[:, i], expected, atol=1e-6)


def test_gradient_is_finite_with_isolated_agents() -> None:
    gnn = HeterogeneousAGNN(3, 4, 2, 1, 3, 1)
    x = th.rand(1, 3, 3, requires_grad=True)
    gnn(x, th.zeros(1, 3, 3)).sum().backward()
    assert all(th.all(th.isfinite(p.grad)) for p in gnn.parameters() if p.grad is not None)
    assert th.all(th.isfinite(x.grad))


@pytest.mark.parametrize("fov", [4, 5, 7, 8, 11, 16, 24])
def test_paper_encoder_works_for_any_fov(fov: int) -> None:
    encoder = ConvEncoder(2, (fov, fov), PAPER_CNN_FILTERS)
    out = encoder(th.rand(3, 2, fov, fov))
    assert out.shape == (3, encoder.features_dim)
    if fov == 16:
        assert encoder.features_dim == 32  # the release's 32 features


def test_bad_filters_raise() -> None:
    for bad in ([], [(8, 0, 2)], [(8, 4)], "abc", [(8.5, 4, 2)]):
        with pytest.raises(ValueError, match="cnn_filters"):
            check_filters("cnn_filters", bad)


def test_bounds_scaler_uses_the_space_bounds() -> None:
    low = np.zeros((2, 3), dtype=np.uint8)
    high = np.array([[1, 1, 1], [5, 5, 5]], dtype=np.uint8)
    scaler = BoundsScaler(low, high)
    x = th.tensor([[1, 0, 1], [5, 2, 0]], dtype=th.uint8)
    np.testing.assert_allclose(scaler(x).numpy(), [[1, 0, 1], [1, 0.4, 0]], rtol=1e-6)
    # Infinite bounds are left alone.
    assert th.equal(
        BoundsScaler(np.full(2, -np.inf), np.full(2, np.inf))(th.tensor([3.0, -2.0])), th.tensor([3.0, -2.0])
    )
