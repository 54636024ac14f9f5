"""Heterogeneous aggregation graph neural network (paper eq. 3).

One layer computes, for every agent ``i`` at once,

    x'_i = reduce_{k=0..K-1} [S^k X]_i H_k^{r(i)} + b^{r(i)},    then ReLU,

where ``S`` is the normalised adjacency (the graph shift operator), ``X`` holds every agent's
message (one row per agent), ``r(i)`` is agent ``i``'s role and ``reduce`` is a sum in the paper.
Each role filters with its own taps ``H_k^r``: the per-agent weights are gathered from the role
parameters and applied in one batched ``einsum``, with no Python loop over agents. Agent ``i``'s
output depends only on agents within ``layers * (K - 1)`` hops, so the network is decentralisable.

The channel. Run decentralised, hop ``k >= 1`` of a layer is one communication round: every agent
sends what it holds after ``k - 1`` rounds (``[S^{k-1} X]_j``; at ``k = 1`` its own input row) and
every agent aggregates what its neighbours sent, ``[S^k X]_i = sum_j S_ij [S^{k-1} X]_j``. A
:class:`Channel` may rewrite the *sent* tensor of every round before it is aggregated: ``channel(sent,
layer, hop)`` gets ``(B, N, F)`` (row ``j``: what agent ``j`` sends at round ``hop`` of layer
``layer``) and returns what the neighbours receive from each sender. Hop 0, an agent's own input,
never passes through the channel. With ``layers > 1`` every round of every layer passes through it
(layer ``l``'s input is what each agent computed in layer ``l - 1``). A channel must transform each
sender's row on its own (no mixing of agents), so locality is kept.

A defence: ``robust_aggregation="attention"`` replaces each layer's shift by learned per-neighbour
trust weights (:class:`HeterogeneousGraphFilter`); they are non-zero only on links, so the
locality guarantee holds.

Another, the ablated-message ensemble (``robust_aggregation="ablation"`` of ``AdvCommPolicy``,
Sun et al. 2023), leaves the filter alone and acts on the adjacency it is given: :func:`ablation_masks`
keeps a random ``k``-subset of every receiver's neighbours, and :func:`certified_radius` turns the
vote over such samples into the number of lying neighbours it is certified against.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterator, Sequence
from typing import Protocol

import torch as th
from torch import nn

from sb3_advcomm.roles import COOPERATIVE, ROLES, SELF_INTERESTED, check_role

#: Adjacency normalisations: ``D^-1/2 A D^-1/2`` (the release), ``D^-1 A`` (mean of neighbours), ``A``.
NORMALIZATIONS = ("symmetric", "row", "none")
#: How the K hop terms are combined (the paper sums them).
AGGREGATIONS = ("sum", "mean", "max")
#: How a receiver weighs its neighbours: None, the graph shift ``S`` (the paper), or ``"attention"``,
#: learned per-neighbour trust weights (a defence, docs/robustness.md).
ROBUST_AGGREGATIONS = (None, "attention")
#: Size of the query and key vectors that score a neighbour's message.
TRUST_FEATURES = 16


class Channel(Protocol):
    """Rewrites what every agent sends at one communication round (see the module docstring)."""

    def __call__(self, sent: th.Tensor, layer: int, hop: int) -> th.Tensor:
        """``sent`` ``(B, N, F)``, row ``j`` agent ``j``'s message; returns the received ``(B, N, F)``."""


def normalize_adjacency(adjacency: th.Tensor, mode: str = "symmetric") -> th.Tensor:
    """Graph shift operator from a 0/1 adjacency ``(..., N, N)``; isolated agents give zero rows.

    Row ``i`` is what agent ``i`` receives. ``symmetric`` divides link ``j -> i`` by the square roots
    of ``i``'s in-degree (its row sum) and ``j``'s out-degree (its column sum): ``D^-1/2 A D^-1/2``
    for the usual symmetric links, and still well defined after a one-way cut
    (``envs.comms.one_way_cut``), where an agent that hears nobody is still heard. ``row`` divides
    by the in-degree. A zero degree gives a zero inverse (never a division by zero).
    """
    if mode == "none":
        return adjacency
    if mode not in NORMALIZATIONS:
        raise ValueError(f"adjacency_normalization must be one of {NORMALIZATIONS}, got {mode!r}")
    in_inverse = _inverse(adjacency.sum(dim=-1), mode == "symmetric")
    if mode == "row":
        return in_inverse.unsqueeze(-1) * adjacency
    out_inverse = _inverse(adjacency.sum(dim=-2), True)
    return in_inverse.unsqueeze(-1) * adjacency * out_inverse.unsqueeze(-2)


def _inverse(degree: th.Tensor, square_root: bool) -> th.Tensor:
    """``1/sqrt(degree)`` (or ``1/degree``), 0 where the degree is 0."""
    safe = th.where(degree > 0, degree, th.ones_like(degree))
    inverse = safe.rsqrt() if square_root else 1.0 / safe
    return th.where(degree > 0, inverse, th.zeros_like(degree))


class HeterogeneousGraphFilter(nn.Module):
    """One graph filter layer with per-role filter taps ``H_k^r`` of shape ``(K, F_in, F_out)``.

    :param in_features: message size ``F_in``
    :param out_features: output size ``F_out``
    :param taps: ``K``, the number of filter taps (hops ``0..K-1``)
    :param n_agents: ``N``
    :param n_self_interested: agents ``0..k-1`` use the self-interested taps, the rest the team's
    :param aggregation: how hop terms are combined, one of ``AGGREGATIONS``
    :param robust_aggregation: None (the graph shift ``S``) or ``"attention"``: each receiver ``i``
        scores every neighbour's received message, ``e_ij = q_i . k_ij / sqrt(d)`` with
        ``q_i = x_i Q^{r(i)}`` from its own input and ``k_ij = m_j K^{r(i)}`` from what ``j`` sent,
        both with the receiver's role parameters; ``w_ij`` is the softmax of ``e_ij`` over ``i``'s
        neighbours, and the layer's shift becomes ``A_ij = deg_i w_ij S_ij``. ``Q`` starts at zero,
        so ``w_ij = 1 / deg_i`` and ``A = S``: switching the defence on leaves the output unchanged
        until it learns. The weights come from the first round and serve every round of the layer.
    :param bias: whether the layer adds a per-role bias (False: none, as the release's graph filter)
    """

    def __init__(
        self,
        in_features: int,
        out_features: int,
        taps: int,
        n_agents: int,
        n_self_interested: int,
        aggregation: str = "sum",
        robust_aggregation: str | None = None,
        bias: bool = True,
    ) -> None:
        super().__init__()
        if aggregation not in AGGREGATIONS:
            raise ValueError(f"gnn_aggregation must be one of {AGGREGATIONS}, got {aggregation!r}")
        self.in_features = in_features
        self.taps = taps
        self.aggregation = aggregation
        self.roles = [role for role in ROLES if role == COOPERATIVE or n_self_interested > 0]
        self.weight = nn.ParameterDict(
            {role: nn.Parameter(th.empty(taps, in_features, out_features)) for role in self.roles}
        )
        self.bias = (
            nn.ParameterDict({role: nn.Parameter(th.empty(out_features)) for role in self.roles}) if bias else None
        )
        # Index into the stacked role parameters for every agent (self-interested first).
        order = [self.roles.index(SELF_INTERESTED)] * n_self_interested if n_self_interested else []
        order += [self.roles.index(COOPERATIVE)] * (n_agents - n_self_interested)
        self.register_buffer("agent_role", th.tensor(order, dtype=th.long), persistent=False)
        self.reset_parameters()
        self.robust_aggregation: str | None = None
        self.set_robust_aggregation(robust_aggregation)

    def set_robust_aggregation(self, mode: str | None) -> list[nn.Parameter]:
        """Switch the neighbour weighting to ``mode`` (``ROBUST_AGGREGATIONS``); returns the new
        parameters (the trust query and key of every role; none with one tap, where nothing is
        received). The key starts from one draw shared by the roles, the query at zero."""
        if mode not in ROBUST_AGGREGATIONS:
            raise ValueError(f"robust_aggregation must be one of {ROBUST_AGGREGATIONS}, got {mode!r}")
        if mode == self.robust_aggregation:
            return []
        self.robust_aggregation = mode
        if mode is None:
            if hasattr(self, "query"):
                del self.query, self.key
            return []
        if self.taps == 1:
            return []
        device = self.weight[COOPERATIVE].device
        dtype = self.weight[COOPERATIVE].dtype
        bound = 1.0 / math.sqrt(self.in_features)
        key = th.empty(self.in_features, TRUST_FEATURES, device=device, dtype=dtype).uniform_(-bound, bound)
        self.query = nn.ParameterDict(
            {
                role: nn.Parameter(th.zeros(self.in_features, TRUST_FEATURES, device=device, dtype=dtype))
                for role in self.roles
            }
        )
        self.key = nn.ParameterDict({role: nn.Parameter(key.clone()) for role in self.roles})
        return [*self.query.values(), *self.key.values()]

    def _has_trust(self) -> bool:
        return self.robust_aggregation == "attention" and self.taps > 1

    def reset_parameters(self) -> None:
        """Uniform init with bound ``1 / sqrt(F_in * K)``, as the release's graph filter."""
        bound = 1.0 / math.sqrt(self.weight[COOPERATIVE].shape[1] * self.taps)
        for role in self.roles:
            nn.init.uniform_(self.weight[role], -bound, bound)
            if self.bias is not None:
                nn.init.uniform_(self.bias[role], -bound, bound)

    def role_parameters(self, role: str) -> Iterator[nn.Parameter]:
        """This layer's parameters that belong to ``role`` (none if the role has no agents)."""
        if check_role(role) in self.roles:
            yield self.weight[role]
            if self.bias is not None:
                yield self.bias[role]
            if self._has_trust():
                yield self.query[role]
                yield self.key[role]

    def trust_shift(self, x: th.Tensor, received: th.Tensor, shift: th.Tensor) -> th.Tensor:
        """The attention shift ``A_ij = deg_i w_ij S_ij`` (see the class docstring), ``(B, N, N)``."""
        links = shift != 0
        query = th.stack([self.query[role] for role in self.roles])[self.agent_role]  # (N, F_in, d)
        q = th.einsum("bif,ifd->bid", x, query)
        # Each receiver scores with its own role's key: every role's keys, then pick the receiver's.
        # Unit keys: a message's score depends on its direction, not its size (shouting buys no trust).
        keys = th.stack([nn.functional.normalize(received @ self.key[role], dim=-1) for role in self.roles], dim=1)
        scores = th.einsum("bid,brjd->birj", q, keys)  # (B, N_i, R, N_j)
        scores = scores[:, th.arange(q.shape[1], device=q.device), self.agent_role]  # (B, N_i, N_j)
        scores = scores.masked_fill(~links, th.finfo(scores.dtype).min)
        weights = th.softmax(scores, dim=-1) * links  # a receiver without neighbours gets zeros
        degree = links.sum(dim=-1, keepdim=True).to(shift.dtype)
        return degree * weights * shift

    def forward(
        self, x: th.Tensor, shift: th.Tensor, transmit: Callable[[th.Tensor, int], th.Tensor] | None = None
    ) -> th.Tensor:
        """``x``: ``(B, N, F_in)`` messages; ``shift``: ``(B, N, N)`` normalised adjacency;
        ``transmit(sent, hop)``: what the neighbours receive at round ``hop`` (None: what was sent)."""
        hops = [x]
        for hop in range(1, self.taps):
            sent = hops[-1] if transmit is None else transmit(hops[-1], hop)
            if hop == 1 and self._has_trust():
                shift = self.trust_shift(x, sent, shift)
            hops.append(th.bmm(shift, sent))
        z = th.stack(hops, dim=1)  # (B, K, N, F_in): [S^k X] for every hop k
        weight = th.stack([self.weight[role] for role in self.roles])[self.agent_role]  # (N, K, F_in, F_out)
        y = th.einsum("bknf,nkfg->bkng", z, weight)
        if self.aggregation == "sum":
            out = y.sum(dim=1)
        elif self.aggregation == "mean":
            out = y.mean(dim=1)
        else:
            out = y.amax(dim=1)
        if self.bias is None:
            return out
        return out + th.stack([self.bias[role] for role in self.roles])[self.agent_role]  # (N, F_out)


class HeterogeneousAGNN(nn.Module):
    """``layers`` heterogeneous graph filters, each followed by ReLU, over a normalised adjacency.

    ``forward(x, adjacency)`` maps messages ``(B, N, F_in)`` and a 0/1 adjacency ``(B, N, N)`` to
    ``(B, N, features)``. ``robust_aggregation="attention"`` gives every layer learned trust weights
    over its neighbours (:class:`HeterogeneousGraphFilter`); ``bias=False`` drops every layer's bias.
    """

    def __init__(
        self,
        in_features: int,
        features: int,
        taps: int,
        layers: int,
        n_agents: int,
        n_self_interested: int,
        aggregation: str = "sum",
        normalization: str = "symmetric",
        robust_aggregation: str | None = None,
        bias: bool = True,
        sender_map: bool = False,
    ) -> None:
        super().__init__()
        if normalization not in NORMALIZATIONS:
            raise ValueError(f"adjacency_normalization must be one of {NORMALIZATIONS}, got {normalization!r}")
        self.normalization = normalization
        self.filters = nn.ModuleList(
            HeterogeneousGraphFilter(
                in_features if index == 0 else features,
                features,
                taps,
                n_agents,
                n_self_interested,
                aggregation,
                robust_aggregation,
                bias,
            )
            for index in range(layers)
        )
        self.features_dim = features
        self.n_self_interested = n_self_interested
        #: With ``sender_map``, one ``(F_in, F_in)`` matrix per layer through which the self-interested
        #: agents' rows of every sent tensor pass (their own input at hop 0 does not), initialised as a
        #: random permutation of the features: they perceive as the team does but say other things.
        #: The permutations come from a generator of their own seeded with ``torch.initial_seed()``
        #: (the run's seed under SB3), so building them draws nothing from torch's global generator:
        #: every other parameter is the one the same seed gives without the maps.
        self.sender_maps = nn.ParameterList()
        if sender_map:
            generator = th.Generator()
            generator.manual_seed(th.initial_seed())
            self.add_sender_maps(generator)

    def add_sender_maps(self, generator: th.Generator | None = None) -> list[nn.Parameter]:
        """Give the self-interested agents a sender map per layer (random permutations drawn from
        ``generator``, torch's global one when None); returns the new parameters. Needs
        self-interested agents, and none yet."""
        if self.n_self_interested < 1:
            raise ValueError("a sender map needs n_self_interested >= 1: only self-interested agents have one")
        if len(self.sender_maps):
            raise ValueError("the graph filter already has sender maps")
        device = self.filters[0].weight[COOPERATIVE].device
        for layer in self.filters:
            size = layer.weight[COOPERATIVE].shape[1]
            permutation = th.randperm(size, generator=generator)
            self.sender_maps.append(nn.Parameter(th.eye(size)[permutation].to(device)))
        return list(self.sender_maps)

    @property
    def robust_aggregation(self) -> str | None:
        return self.filters[0].robust_aggregation

    def set_robust_aggregation(self, mode: str | None) -> list[nn.Parameter]:
        """Switch every layer's neighbour weighting (see :class:`HeterogeneousGraphFilter`); returns
        the new parameters."""
        return [param for layer in self.filters for param in layer.set_robust_aggregation(mode)]

    def role_parameters(self, role: str) -> Iterator[nn.Parameter]:
        """Every filter tap and bias of ``role`` (the sender maps apart: :attr:`sender_maps`)."""
        for layer in self.filters:
            yield from layer.role_parameters(role)

    def forward(self, x: th.Tensor, adjacency: th.Tensor, channel: Channel | None = None) -> th.Tensor:
        """Filter ``x`` over ``adjacency``; ``channel`` (None: a perfect one) rewrites what is sent."""
        shift = normalize_adjacency(adjacency.to(x.dtype), self.normalization)
        for index, layer in enumerate(self.filters):
            sender_map = self.sender_maps[index] if len(self.sender_maps) else None
            if channel is None and sender_map is None:
                transmit = None
            else:
                transmit = functools.partial(_transmit, channel, index, sender_map, self.n_self_interested)
            x = th.relu(layer(x, shift, transmit))
        return x


def ablation_masks(
    adjacency: th.Tensor, subset: int, samples: int, receivers: th.Tensor | Sequence[bool] | None = None
) -> th.Tensor:
    """``samples`` random ablations of ``adjacency`` ``(..., N, N)``: bool ``(..., samples, N, N)``.

    In every sample each receiver ``i`` (a row; only those where ``receivers`` ``(N,)`` is True, all
    when None) keeps a uniformly random ``subset``-subset of its neighbours (the non-zero
    off-diagonal entries of its row), all of them if it has ``subset`` or fewer; the samples are
    independent. Other rows, and the diagonal (an agent's own input is never ablated), keep every
    link. The scores come from torch's global CPU generator (like the action sampling and
    ``message_dropout``), so a seeded run draws the same masks on any device: a ``(..., samples, N,
    N)`` uniform draw, whose ``subset`` largest scores among a row's neighbours are kept.
    """
    links = adjacency != 0
    n = links.shape[-1]
    eye = th.eye(n, dtype=th.bool, device=links.device)
    neighbours = (links & ~eye).unsqueeze(-3)  # (..., 1, N, N)
    shape = (*links.shape[:-2], samples, n, n)
    scores = th.rand(shape, dtype=th.float64).to(links.device)
    scores = scores.masked_fill(~neighbours, -1.0)  # non-neighbours rank last
    chosen = scores.topk(min(subset, n), dim=-1).indices
    keep = th.zeros(shape, dtype=th.bool, device=links.device).scatter_(-1, chosen, True) & neighbours
    keep = keep | (links & eye).unsqueeze(-3)
    if receivers is None:
        return keep
    ablated = th.as_tensor(receivers, dtype=th.bool, device=links.device).view(n, 1)
    return th.where(ablated, keep, links.unsqueeze(-3))


def certified_radius(votes: th.Tensor, masks: th.Tensor, adjacency: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
    """The certificate of a vote over sampled ablations: ``(radius, degree)``, each ``(..., N)``.

    :param votes: ``(..., N, A)`` how many of the ``D`` samples gave receiver ``i`` each action
    :param masks: ``(..., D, N, N)`` the samples' kept links (:func:`ablation_masks`)
    :param adjacency: ``(..., N, N)`` the links the samples were drawn from

    ``radius[i]`` is the largest ``m <= degree[i]`` such that no ``m`` of ``i``'s neighbours, whatever
    they send, can change ``i``'s vote. Liars change only the samples that keep one of them, at most
    ``T(m)`` samples, and each such sample moves one vote: the top action's count ``n1`` falls by at
    most ``T(m)`` and any other's rises by at most ``T(m)``, so the vote stands if
    ``n1 - n2 > 2 T(m)`` (``n2`` the runner-up's count; a tie is not certified). For the drawn
    samples, ``T(m) <= min(D, c_(1) + ... + c_(m))`` with ``c_(1) >= c_(2) >= ...`` the numbers of
    samples keeping each neighbour: exact at ``m = 1`` (``T(1) = max_j c_j``, so ``radius >= 1`` is
    exact), a union bound beyond (two liars in one sample are counted twice), so ``radius`` is a
    lower bound on the true one. A receiver with at most ``k`` neighbours keeps them all in every
    sample, and gets radius 0 (one liar reaches every sample). ``degree[i]`` counts ``i``'s
    neighbours (0: nobody can lie to it, radius 0).
    """
    n = adjacency.shape[-1]
    eye = th.eye(n, dtype=th.bool, device=adjacency.device)
    neighbours = (adjacency != 0) & ~eye
    degree = neighbours.sum(dim=-1)
    samples = masks.shape[-3]
    coverage = (masks & neighbours.unsqueeze(-3)).sum(dim=-3)  # (..., N, N): samples keeping each neighbour
    touched = coverage.sort(dim=-1, descending=True).values.cumsum(dim=-1).clamp(max=samples)  # T(1..N)
    top = votes.topk(min(2, votes.shape[-1]), dim=-1).values
    margin = top[..., 0] - (top[..., 1] if top.shape[-1] > 1 else 0)
    m = th.arange(1, n + 1, device=adjacency.device)
    certified = (margin.unsqueeze(-1) > 2 * touched) & (m <= degree.unsqueeze(-1))
    return certified.sum(dim=-1), degree


def ensemble_radius(top: float, runner_up: float, degree: int, subset: int) -> int:
    """Sun et al.'s certificate for the *full* ensemble (every ``subset``-subset of ``degree``
    neighbours once): the largest ``m <= degree`` with ``top - runner_up > 2 (1 - C(d - m, k) / C(d, k))``,
    ``top`` and ``runner_up`` the fractions of subsets voting the top action and the runner-up;
    ``C(d - m, k) / C(d, k)`` is the fraction of subsets that hold none of ``m`` liars, whichever
    they are. Not what the policy logs (it votes over ``D`` sampled subsets: :func:`certified_radius`),
    but the limit its certificate approaches; for reference and the docs."""
    if degree <= subset:
        return 0
    total = math.comb(degree, subset)
    radius = 0
    for m in range(1, degree + 1):
        if top - runner_up > 2 * (1 - math.comb(degree - m, subset) / total):
            radius = m
        else:
            break
    return radius


def map_senders(sent: th.Tensor, sender_map: th.Tensor, n_mapped: int) -> th.Tensor:
    """``sent`` ``(B, N, F)`` with the first ``n_mapped`` senders' rows (the self-interested agents)
    multiplied by ``sender_map`` ``(F, F)``, each row on its own; the other rows as they were."""
    return th.cat([sent[:, :n_mapped] @ sender_map, sent[:, n_mapped:]], dim=1)


def _transmit(
    channel: Channel | None, layer: int, sender_map: th.Tensor | None, n_mapped: int, sent: th.Tensor, hop: int
) -> th.Tensor:
    """What the neighbours receive at round ``hop``: the first ``n_mapped`` senders' rows through
    ``sender_map`` (:func:`map_senders`), then ``channel``."""
    if sender_map is not None:
        sent = map_senders(sent, sender_map, n_mapped)
    if channel is None:
        return sent
    received = channel(sent, layer, hop)
    if received.shape != sent.shape:  # a per-link tensor would need another aggregation
        raise ValueError(f"a channel must keep the shape ({tuple(sent.shape)}), got {tuple(received.shape)}")
    return received
