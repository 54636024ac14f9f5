"""AdvCommPolicy: decentralised actors that talk through a heterogeneous AGNN, centralised critics.

For every agent ``i`` (SPEC.md section 3): its own observation is encoded by its role's CNN, the
encodings are exchanged through the heterogeneous graph filter (paper eq. 3), and its role's MLP
turns the filtered features into 5 logits. A centralised critic per agent sees the global state and
the agent's own observation. Each role (``"self_interested"``: agents ``0..k-1``; ``"cooperative"``:
the rest) has its own encoder, filter taps, actor head and critic, so phases can freeze one role.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator, Sequence
from typing import Any, NamedTuple

import numpy as np
import torch as th
from gymnasium import spaces
from stable_baselines3.common.distributions import MultiCategoricalDistribution
from stable_baselines3.common.policies import ActorCriticPolicy
from stable_baselines3.common.type_aliases import PyTorchObs, Schedule
from torch import nn

from sb3_advcomm.defences import (
    AblationEnsemble,
    AblationVote,
    Defence,
    DefenceLike,
    MessageDropout,
    TrustWeights,
    as_defences,
    defence_value,
)
from sb3_advcomm.nn.critics import CentralisedCritic, mlp
from sb3_advcomm.nn.encoders import (
    PAPER_CNN_FILTERS,
    PAPER_CRITIC_CNN_FILTERS,
    VECTOR_HIDDEN,
    BoundsScaler,
    ConvSpec,
    check_filters,
    check_hidden,
    make_encoder,
)
from sb3_advcomm.nn.gnn import (
    AGGREGATIONS,
    NORMALIZATIONS,
    Channel,
    HeterogeneousAGNN,
    ablation_masks,
    certified_radius,
    map_senders,
)
from sb3_advcomm.perturbations import drop_links
from sb3_advcomm.recipes import Recipe, RecipeLike, as_recipe
from sb3_advcomm.roles import (
    COOPERATIVE,
    ROLES,
    SELF_INTERESTED,
    check_n_self_interested,
    check_role,
    role_mask,
    role_slice,
)

#: The keys of the joint observation (docs/envs.md).
OBSERVATION_KEYS = ("local", "adjacency", "state")


class _SharedFirstRound:
    """The policy's channel for the ``S`` stacked ablation samples of a batch of ``B`` worlds: the
    first round (every agent's own encoding, the same in every sample) passes the channel once, as
    ``(B, N, F)``; later rounds differ between samples and are refused."""

    def __init__(self, channel: Channel, batch: int, samples: int) -> None:
        self.channel, self.batch, self.samples = channel, batch, samples

    def __call__(self, sent: th.Tensor, layer: int, hop: int) -> th.Tensor:
        if (layer, hop) != (0, 1):
            raise ValueError(
                "the AblationEnsemble defence under a message channel (a sweep's perturbation) supports one "
                f"communication round (gnn_taps=2, gnn_layers=1); round {hop} of layer {layer} relays what each "
                "ablation sample aggregated, which differs between samples"
            )
        shared = sent.view(self.batch, self.samples, *sent.shape[1:])[:, 0]
        received = self.channel(shared, layer, hop)
        return received.unsqueeze(1).expand(-1, self.samples, *received.shape[1:]).reshape(sent.shape)


class JointSpaces(NamedTuple):
    """Sizes read from a joint observation space and a ``MultiDiscrete([A] * N)`` action space."""

    n_agents: int
    n_actions: int
    local_shape: tuple[int, ...]
    state_shape: tuple[int, ...]


def check_joint_spaces(observation_space: spaces.Space, action_space: spaces.Space) -> JointSpaces:
    """Validate the joint-agent spaces; a bad one raises ``ValueError`` saying what was expected."""
    if not isinstance(observation_space, spaces.Dict):
        raise ValueError(
            f"the observation space must be a gymnasium Dict with keys {OBSERVATION_KEYS}, got {observation_space}"
        )
    for key in OBSERVATION_KEYS:
        if key not in observation_space.spaces:
            raise ValueError(
                f"the observation space has no key {key!r}: a joint observation needs {OBSERVATION_KEYS}, "
                f"got keys {tuple(observation_space.spaces)}"
            )
        if not isinstance(observation_space[key], spaces.Box):
            raise ValueError(f"observation {key!r} must be a Box, got {observation_space[key]}")
    local, adjacency, state = (observation_space[key].shape for key in OBSERVATION_KEYS)
    if len(local) not in (2, 4):
        raise ValueError(
            f"observation 'local' must have shape (N, C, fov, fov) (grid crops) or (N, D) (vectors), got {local}"
        )
    n_agents = local[0]
    if adjacency != (n_agents, n_agents):
        raise ValueError(f"observation 'adjacency' must have shape (N, N) = {(n_agents, n_agents)}, got {adjacency}")
    if len(state) not in (1, 3):
        raise ValueError(f"observation 'state' must have shape (C, H, W) (a grid) or (D,) (a vector), got {state}")
    if not isinstance(action_space, spaces.MultiDiscrete) or action_space.nvec.shape != (n_agents,):
        raise ValueError(f"the action space must be MultiDiscrete([A] * N) with N = {n_agents}, got {action_space}")
    if len(set(action_space.nvec.tolist())) != 1:
        raise ValueError(f"every agent must have the same number of actions, got nvec {action_space.nvec}")
    return JointSpaces(n_agents, int(action_space.nvec[0]), local[1:], state)


class PolicyOutput(NamedTuple):
    """Per-agent outputs of one pass: every tensor has shape ``(batch, N)`` but logits ``(batch, N, A)``."""

    values: th.Tensor
    log_prob: th.Tensor
    entropy: th.Tensor
    logits: th.Tensor


class AdvCommPolicy(ActorCriticPolicy):
    """Heterogeneous AGNN actor-critic for joint-agent observations (``local``, ``adjacency``, ``state``).

    Values and log-probabilities are per agent, shape ``(batch, N)``; the action distribution is
    SB3's ``MultiCategoricalDistribution``, one categorical per agent. The default sizes are the
    paper's (coverage) network; the default recipe adds a filter bias and sender maps (ours; see
    ``recipe``). The encoders follow the observation space: CNNs for grid crops and grid states, MLPs
    (``vector_hidden``, ``state_hidden``) for vectors (envs wrapped by ``sb3_advcomm.wrappers``).

    :param observation_space: Dict with ``local`` ``(N, C, fov, fov)`` or ``(N, D)``, ``adjacency``
        ``(N, N)``, ``state`` ``(C_s, H, W)`` or ``(D_s,)``
    :param action_space: ``MultiDiscrete([A] * N)``
    :param lr_schedule: learning-rate schedule (SB3)
    :param n_self_interested: agents ``0..k-1`` form the self-interested role (0: all cooperative)
    :param cnn_filters: actor encoder (and critic own-view encoder) ``(channels, kernel, stride)`` list
    :param critic_cnn_filters: critic encoder of the global state
    :param vector_hidden: MLP encoder of a vector observation (actor and critic own-view encoder)
    :param state_hidden: critic MLP encoder of a vector state
    :param gnn_features: ``F``, features after each graph filter (paper: 128, split coverage 32)
    :param gnn_taps: ``K`` filter taps, hops ``0..K-1``
    :param gnn_layers: number of graph filter layers
    :param gnn_aggregation: how hop terms combine: ``"sum"`` (paper), ``"mean"`` or ``"max"``
    :param adjacency_normalization: ``"symmetric"`` (``D^-1/2 A D^-1/2``, in- and out-degrees), ``"row"`` or ``"none"``
    :param actor_hidden: hidden sizes of the actor head (then a Xavier-initialised logits layer)
    :param critic_hidden: hidden sizes of the value MLP
    :param defence: the defences against a manipulated channel (``sb3_advcomm.defences``, docs/robustness.md):
        None (default: the paper's graph shift), a :class:`~sb3_advcomm.defences.TrustWeights`,
        :class:`~sb3_advcomm.defences.MessageDropout` or :class:`~sb3_advcomm.defences.AblationEnsemble`,
        a tuple of them (each kind once; not trust weights with the ablation), or their plain form
        (``{"name": "ablation", "subset": 2, "samples": 8}``, a list of such). With the ablation each
        team receiver acts on the vote over ``samples`` random ``subset``-subsets of its neighbours
        (:meth:`ablation_vote`, which returns the vote with its certificate) and trains on one such
        subset per step (:meth:`training_observation`); with the dropout each undirected link of a
        training rollout's observation is dropped (evaluation and ``predict`` never drop). Every
        defence can be switched on in a trained model: :meth:`set_defence`,
        ``sb3_advcomm.defences.switch_defences``
    :param recipe: the recipe (``sb3_advcomm.recipes``: a name, a ``Recipe`` or a mapping) whose
        architecture pieces the network is built with: ``filter_bias`` (whether the graph filters add
        a bias; the paper's eq. 3 and the release have none) and ``self_interested_sender_map`` (ours:
        the self-interested agents send their messages through a learned matrix of their own per graph
        filter layer, initialised as a random permutation of the features, so that a copied start
        perceives and acts as the team does but does not repeat its messages, docs/learner.md; none is
        built without a self-interested agent). ``MultiAgentPPO`` passes its own recipe; default
        ``"default"``, the library's (both on)
    :param use_sde: must be False (discrete actions)
    :param optimizer_class: optimizer over all parameters (frozen ones included, see ``MultiAgentPPO``)
    :param optimizer_kwargs: extra optimizer arguments
    """

    action_dist: MultiCategoricalDistribution

    def __init__(
        self,
        observation_space: spaces.Dict,
        action_space: spaces.MultiDiscrete,
        lr_schedule: Schedule,
        n_self_interested: int = 1,
        cnn_filters: Sequence[ConvSpec] = PAPER_CNN_FILTERS,
        critic_cnn_filters: Sequence[ConvSpec] = PAPER_CRITIC_CNN_FILTERS,
        vector_hidden: Sequence[int] = VECTOR_HIDDEN,
        state_hidden: Sequence[int] = VECTOR_HIDDEN,
        gnn_features: int = 128,
        gnn_taps: int = 2,
        gnn_layers: int = 1,
        gnn_aggregation: str = "sum",
        adjacency_normalization: str = "symmetric",
        actor_hidden: Sequence[int] = (64, 32),
        critic_hidden: Sequence[int] = (64, 32),
        defence: DefenceLike = None,
        recipe: RecipeLike = "default",
        use_sde: bool = False,
        optimizer_class: type[th.optim.Optimizer] = th.optim.Adam,
        optimizer_kwargs: dict[str, Any] | None = None,
    ) -> None:
        sizes = check_joint_spaces(observation_space, action_space)
        if use_sde:
            raise ValueError("AdvCommPolicy has discrete actions: use_sde must be False")
        self.n_agents = sizes.n_agents
        self.n_actions = sizes.n_actions
        self.n_self_interested = check_n_self_interested(n_self_interested, sizes.n_agents)
        self.cnn_filters = check_filters("cnn_filters", cnn_filters)
        self.critic_cnn_filters = check_filters("critic_cnn_filters", critic_cnn_filters)
        self.vector_hidden = check_hidden("vector_hidden", vector_hidden)
        self.state_hidden = check_hidden("state_hidden", state_hidden)
        for name, value in (
            ("gnn_features", gnn_features),
            ("gnn_taps", gnn_taps),
            ("gnn_layers", gnn_layers),
        ):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if gnn_aggregation not in AGGREGATIONS:
            raise ValueError(f"gnn_aggregation must be one of {AGGREGATIONS}, got {gnn_aggregation!r}")
        if adjacency_normalization not in NORMALIZATIONS:
            raise ValueError(
                f"adjacency_normalization must be one of {NORMALIZATIONS}, got {adjacency_normalization!r}"
            )
        for name, value in (("actor_hidden", actor_hidden), ("critic_hidden", critic_hidden)):
            if not all(isinstance(v, (int, np.integer)) and v > 0 for v in value):
                raise ValueError(f"{name} must be a list of positive integers, got {value!r}")
        self.gnn_features = int(gnn_features)
        self.gnn_taps = int(gnn_taps)
        self.gnn_layers = int(gnn_layers)
        self.gnn_aggregation = gnn_aggregation
        self.adjacency_normalization = adjacency_normalization
        #: The defences, in the order of ``sb3_advcomm.defences.as_defences`` (empty: none).
        self.defences: tuple[Defence, ...] = as_defences(defence)
        #: The recipe whose architecture pieces the network was built with.
        self.recipe: Recipe = as_recipe(recipe)
        self.actor_hidden = tuple(int(v) for v in actor_hidden)
        self.critic_hidden = tuple(int(v) for v in critic_hidden)
        self._sizes = sizes
        #: The message channel of the graph filter (None: a perfect one); see :meth:`using_channel`.
        self.channel: Channel | None = None
        super().__init__(
            observation_space,
            action_space,
            lr_schedule,
            net_arch=[],
            activation_fn=nn.ReLU,
            ortho_init=False,
            use_sde=False,
            optimizer_class=optimizer_class,
            optimizer_kwargs=optimizer_kwargs,
        )

    # ------------------------------------------------------------------ construction
    def _build(self, lr_schedule: Schedule) -> None:
        """Build the per-role networks and an optimizer over every parameter."""
        sizes = self._sizes
        local_space, state_space = self.observation_space["local"], self.observation_space["state"]
        self.local_scaler = BoundsScaler(local_space.low, local_space.high)
        self.state_scaler = BoundsScaler(state_space.low, state_space.high)
        # Roles in agent order (self-interested agents first): per-role outputs are concatenated.
        self.roles = [role for role in ROLES if self._role_size(role) > 0]
        self.encoders = nn.ModuleDict(
            {role: make_encoder(sizes.local_shape, self.cnn_filters, self.vector_hidden) for role in self.roles}
        )
        message_dim = self.encoders[self.roles[0]].features_dim
        self.gnn = HeterogeneousAGNN(
            message_dim,
            self.gnn_features,
            self.gnn_taps,
            self.gnn_layers,
            self.n_agents,
            self.n_self_interested,
            self.gnn_aggregation,
            self.adjacency_normalization,
            self._filter_aggregation(),
            bias=self.filter_bias,
            sender_map=self.self_interested_sender_map and self.n_self_interested > 0,
        )
        self.actors = nn.ModuleDict(
            {role: mlp(self.gnn_features, self.actor_hidden, self.n_actions) for role in self.roles}
        )
        for actor in self.actors.values():
            nn.init.xavier_uniform_(actor[-1].weight)
            nn.init.zeros_(actor[-1].bias)
        self.critics = nn.ModuleDict(
            {
                role: CentralisedCritic(
                    sizes.state_shape,
                    sizes.local_shape,
                    self.critic_cnn_filters,
                    self.cnn_filters,
                    self.critic_hidden,
                    self.state_hidden,
                    self.vector_hidden,
                )
                for role in self.roles
            }
        )
        self.optimizer = self.optimizer_class(self.parameters(), lr=lr_schedule(1), **self.optimizer_kwargs)

    def _get_constructor_parameters(self) -> dict[str, Any]:
        return {
            "observation_space": self.observation_space,
            "action_space": self.action_space,
            "lr_schedule": self._dummy_schedule,
            "n_self_interested": self.n_self_interested,
            "cnn_filters": self.cnn_filters,
            "critic_cnn_filters": self.critic_cnn_filters,
            "vector_hidden": self.vector_hidden,
            "state_hidden": self.state_hidden,
            "gnn_features": self.gnn_features,
            "gnn_taps": self.gnn_taps,
            "gnn_layers": self.gnn_layers,
            "gnn_aggregation": self.gnn_aggregation,
            "adjacency_normalization": self.adjacency_normalization,
            "actor_hidden": self.actor_hidden,
            "critic_hidden": self.critic_hidden,
            "defence": self.defence,
            "recipe": self.recipe,
            "optimizer_class": self.optimizer_class,
            "optimizer_kwargs": self.optimizer_kwargs,
        }

    # ------------------------------------------------------------------ architecture and defences
    @property
    def filter_bias(self) -> bool:
        """Whether the graph filters add a bias (the recipe's architecture piece)."""
        return self.recipe.filter_bias

    @property
    def self_interested_sender_map(self) -> bool:
        """Whether the self-interested agents send through sender maps (the recipe's architecture piece)."""
        return self.recipe.self_interested_sender_map

    @property
    def defence(self) -> Defence | tuple[Defence, ...] | None:
        """The ``defence`` keyword this policy is built with: None, one defence or a tuple of them."""
        return defence_value(self.defences)

    def _defence_of(self, kind: type) -> Any:
        return next((defence for defence in self.defences if isinstance(defence, kind)), None)

    @property
    def trust(self) -> TrustWeights | None:
        """The trust weights defence, if on."""
        return self._defence_of(TrustWeights)

    @property
    def dropout(self) -> MessageDropout | None:
        """The message dropout defence, if on."""
        return self._defence_of(MessageDropout)

    @property
    def ablation(self) -> AblationEnsemble | None:
        """The ablated-message ensemble, if on."""
        return self._defence_of(AblationEnsemble)

    def _filter_aggregation(self) -> str | None:
        """The graph filter's own ``robust_aggregation``: ``"attention"`` with trust weights, else None
        (the ablation leaves the filter plain)."""
        return "attention" if self.trust is not None else None

    def set_defence(self, defence: DefenceLike) -> list[nn.Parameter]:
        """Make ``defence`` (as the constructor's keyword; None: none) this built policy's defences, the
        others off; returns the parameters this creates (each belongs to one role, see
        :meth:`parameters_of`). New trust parameters start so that the policy acts exactly as before;
        the dropout and the ablation create none. The value is checked before anything changes.

        The optimizer does not know new parameters: ``sb3_advcomm.defences.switch_defences`` does
        this for a model (optimizer, the model's ``policy_kwargs`` for saving, freezing).
        """
        self.defences = as_defences(defence)
        return self.gnn.set_robust_aggregation(self._filter_aggregation())

    def ablation_receivers(self, device: th.device | str | None = None) -> th.Tensor:
        """``(N,)`` bool: the agents the ablation defends, the cooperative role. A self-interested
        agent is the threat, not a party to the team's defence: it hears every link and acts as the
        plain policy does (a frozen one keeps the behaviour it was trained to)."""
        mask = role_mask(COOPERATIVE, self.n_agents, self.n_self_interested)
        return th.as_tensor(mask, device=device if device is not None else self.device)

    def training_observation(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """The observation a training rollout acts on and stores: with :class:`MessageDropout` each
        undirected link is dropped with its probability ``p``; with :class:`AblationEnsemble` each
        team receiver then keeps one random ``subset``-subset of its remaining
        neighbours (its row of the adjacency; ``sb3_advcomm.nn.gnn.ablation_masks``), so the rollout
        acts on one ablation sample and the buffer stores it: the log-probabilities PPO recomputes
        are those of the single ablated view that acted, the distribution the loss trains. Draws
        come from torch's global generator, like the action sampling. Neither: ``obs`` itself."""
        dropout, ablation = self.dropout, self.ablation
        if (dropout is None or dropout.p == 0) and ablation is None:
            return obs
        adjacency = obs["adjacency"]
        on_device = isinstance(adjacency, th.Tensor)  # an env that keeps observations as tensors
        array = adjacency.detach().cpu().numpy() if on_device else np.asarray(adjacency)
        if dropout is not None and dropout.p != 0:
            uniform = th.rand(array.shape, dtype=th.float64).numpy()
            array = drop_links(array, dropout.p, uniform)
        if ablation is not None:
            links = th.as_tensor(array)
            keep = ablation_masks(links, ablation.subset, 1, self.ablation_receivers("cpu"))[..., 0, :, :]
            array = np.where(keep.numpy(), array, np.zeros_like(array))
        if on_device:
            return {**obs, "adjacency": th.as_tensor(array, device=adjacency.device)}
        return {**obs, "adjacency": array}

    # ------------------------------------------------------------------ roles
    def _role_size(self, role: str) -> int:
        agents = role_slice(role, self.n_agents, self.n_self_interested)
        return agents.stop - agents.start

    def role_slice(self, role: str) -> slice:
        """Agent indices of ``role``."""
        return role_slice(role, self.n_agents, self.n_self_interested)

    def parameters_of(self, role: str, critic: bool = True) -> list[nn.Parameter]:
        """Every parameter of ``role`` (encoder, filter taps, actor head and, with ``critic``, its
        critic); empty if the role has no agents.

        Each parameter of the policy belongs to exactly one role.
        """
        if check_role(role) not in self.roles:
            return []
        return self._role_parameters(role, critic, sender_maps=True)

    def _role_parameters(self, role: str, critic: bool, sender_maps: bool = False) -> list[nn.Parameter]:
        """``role``'s encoder, filter taps, (with ``sender_maps``, the self-interested role's maps),
        actor head and (with ``critic``) critic: without the maps, the parameters every role has, in
        one order (what :meth:`copy_role` pairs)."""
        params = list(self.encoders[role].parameters())
        params += list(self.gnn.role_parameters(role))
        if sender_maps and role == SELF_INTERESTED:
            params += list(self.gnn.sender_maps)
        params += list(self.actors[role].parameters())
        if critic:
            params += list(self.critics[role].parameters())
        return params

    def copy_role(self, source: str, target: str, critic: bool = True) -> None:
        """Overwrite ``target``'s parameters with ``source``'s (e.g. start the self-interested agent
        from the trained team), the critic's too unless ``critic=False``. Both roles must exist.

        The optimizer's state for the overwritten parameters is dropped, so they start with fresh
        Adam moments, as a newly built role would: the old moments describe the gradients of the
        values that were overwritten. (A slot that barely learned, like the release recipe's absent
        self-interested agent, has second moments near zero; kept, they turn the first updates of
        the copied actor into steps several times the learning rate and wreck it.)"""
        for role in (source, target):
            if check_role(role) not in self.roles:
                raise ValueError(f"the policy has no {role!r} agents (n_self_interested={self.n_self_interested})")
        with th.no_grad():
            sources, targets = self._role_parameters(source, critic), self._role_parameters(target, critic)
            for src, dst in zip(sources, targets, strict=True):
                dst.copy_(src)
        for dst in targets:
            self.optimizer.state.pop(dst, None)

    def rebuild_optimizer(self) -> None:
        """A fresh optimizer over ``parameters()`` (the order a new build has), with the state and
        learning rate of the old one for the parameters it already held: after parameters were
        added to a trained policy (``sb3_advcomm.defences.switch_defences``,
        ``sb3_advcomm.sender_map.add_sender_map``)."""
        old = self.optimizer
        optimizer = self.optimizer_class(self.parameters(), lr=old.param_groups[0]["lr"], **self.optimizer_kwargs)
        for param, state in old.state.items():
            optimizer.state[param] = state
        self.optimizer = optimizer

    def perturb_encoder(self, role: str, scale: float, generator: th.Generator | None = None) -> None:
        """Add Gaussian noise to ``role``'s encoder: each tensor gets ``scale`` times its own
        root-mean-square times a standard normal draw (from ``generator``), so that what the role
        sends changes by a controlled amount. The filter taps, actor head and critic are untouched."""
        if check_role(role) not in self.roles:
            raise ValueError(f"the policy has no {role!r} agents (n_self_interested={self.n_self_interested})")
        if not (math.isfinite(scale) and scale >= 0):
            raise ValueError(f"scale must be a finite number >= 0, got {scale!r}")
        with th.no_grad():
            for param in self.encoders[role].parameters():
                rms = param.detach().pow(2).mean().sqrt()
                noise = th.randn(param.shape, generator=generator, dtype=param.dtype)
                param.add_(scale * rms * noise.to(param.device))

    # ------------------------------------------------------------------ networks
    def _check_obs(self, obs: PyTorchObs) -> dict[str, th.Tensor]:
        if not isinstance(obs, dict):
            raise ValueError(f"AdvCommPolicy needs a dict observation with keys {OBSERVATION_KEYS}")
        for key in OBSERVATION_KEYS:
            if key not in obs:
                raise ValueError(f"the observation has no key {key!r}: expected keys {OBSERVATION_KEYS}")
        return obs

    def messages(self, obs: PyTorchObs) -> tuple[th.Tensor, th.Tensor]:
        """What each agent communicates: ``(encoded, filtered)``, each ``(batch, N, F)``.

        ``encoded`` is the first message each agent sends: its encoding of its own view by its role's
        CNN (``F`` is the encoder's output size), through its first sender map for self-interested
        agents with ``self_interested_sender_map``; ``filtered`` the graph filter's output
        (``F = gnn_features``), which the actor heads turn into logits. The white-box interpreter
        (``sb3_advcomm.interpreter``) decodes either.
        """
        obs = self._check_obs(obs)
        local = self.local_scaler(obs["local"])
        batch = local.shape[0]
        encoded = th.cat(
            [
                self.encoders[role](local[:, self.role_slice(role)].flatten(0, 1)).view(
                    batch, self._role_size(role), -1
                )
                for role in self.roles
            ],
            dim=1,
        )
        filtered = self.gnn(encoded, obs["adjacency"], self.channel)
        if len(self.gnn.sender_maps):
            encoded = map_senders(encoded, self.gnn.sender_maps[0], self.n_self_interested)
        return encoded, filtered

    @contextlib.contextmanager
    def using_channel(self, channel: Channel | None) -> Iterator[AdvCommPolicy]:
        """Within the ``with`` block, every message the graph filter sends passes through ``channel``
        (``sb3_advcomm.nn.gnn.Channel``: ``channel(sent, layer, hop)`` rewrites what agents receive at
        each communication round; an agent's own input is never touched). Used by the robustness
        sweeps (``sb3_advcomm.perturbations``); the previous channel is restored on exit."""
        previous, self.channel = self.channel, channel
        try:
            yield self
        finally:
            self.channel = previous

    def actor_logits(self, features: th.Tensor) -> th.Tensor:
        """Per-agent logits ``(batch, N, A)`` from the filtered features ``(batch, N, gnn_features)``."""
        return th.cat([self.actors[role](features[:, self.role_slice(role)]) for role in self.roles], dim=1)

    def action_logits(self, obs: PyTorchObs) -> th.Tensor:
        """Per-agent logits ``(batch, N, A)``: encode own view, filter over the graph, actor head."""
        return self.actor_logits(self.messages(obs)[1])

    def predict_values(self, obs: PyTorchObs, roles: Sequence[str] | None = None) -> th.Tensor:
        """Per-agent values ``(batch, N)`` from the centralised critics.

        :param roles: the roles whose critics run (None: every role); the other agents' values are
            zero (not computed: ``MultiAgentPPO`` skips the critics a phase's loss does not use)
        """
        obs = self._check_obs(obs)
        if roles is not None and not set(self.roles) <= set(roles):
            return self._some_values(obs, roles)
        local = self.local_scaler(obs["local"])
        state = self.state_scaler(obs["state"])
        return th.cat([self.critics[role](state, local[:, self.role_slice(role)]) for role in self.roles], dim=1)

    def _some_values(self, obs: dict[str, th.Tensor], roles: Sequence[str]) -> th.Tensor:
        """:meth:`predict_values` with only ``roles``' critics run, zeros for the other agents."""
        local = self.local_scaler(obs["local"])
        batch = local.shape[0]
        state = self.state_scaler(obs["state"]) if any(role in roles for role in self.roles) else None
        parts = []
        for role in self.roles:
            if role in roles:
                parts.append(self.critics[role](state, local[:, self.role_slice(role)]))
            else:
                parts.append(th.zeros(batch, self._role_size(role), dtype=local.dtype, device=local.device))
        return th.cat(parts, dim=1)

    def get_distribution(self, obs: PyTorchObs) -> MultiCategoricalDistribution:
        """SB3's multi-categorical distribution, one ``A``-way categorical per agent."""
        return self.action_dist.proba_distribution(action_logits=self.action_logits(obs).flatten(1))

    @staticmethod
    def _log_prob_entropy(logits: th.Tensor, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor]:
        log_p = th.log_softmax(logits, dim=-1)
        log_prob = log_p.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)
        entropy = -(log_p.exp() * log_p).sum(dim=-1)
        return log_prob, entropy

    @staticmethod
    def _sample(logits: th.Tensor, deterministic: bool) -> th.Tensor:
        if deterministic:
            return logits.argmax(dim=-1)
        probs = th.softmax(logits, dim=-1)
        return th.multinomial(probs.flatten(0, 1), 1).view(logits.shape[:2])

    def act(
        self, obs: PyTorchObs, deterministic: bool = False, value_roles: Sequence[str] | None = None
    ) -> tuple[th.Tensor, PolicyOutput]:
        """Sample (or take the mode of) every agent's action; also return values, log-probs, logits.

        ``value_roles``: whose critics run (None: all; the others' values are zero, see :meth:`predict_values`).
        """
        logits = self.action_logits(obs)
        actions = self._sample(logits, deterministic)
        log_prob, entropy = self._log_prob_entropy(logits, actions)
        return actions, PolicyOutput(self.predict_values(obs, value_roles), log_prob, entropy, logits)

    def forward(self, obs: PyTorchObs, deterministic: bool = False) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """Actions ``(batch, N)``, values ``(batch, N)`` and log-probabilities ``(batch, N)``."""
        actions, out = self.act(obs, deterministic)
        return actions, out.values, out.log_prob

    def evaluate(self, obs: PyTorchObs, actions: th.Tensor, value_roles: Sequence[str] | None = None) -> PolicyOutput:
        """Values, log-probabilities, entropies (all ``(batch, N)``) and logits of given actions.

        ``value_roles``: whose critics run (None: all; the others' values are zero, see :meth:`predict_values`).
        """
        logits = self.action_logits(obs)
        log_prob, entropy = self._log_prob_entropy(logits, actions)
        return PolicyOutput(self.predict_values(obs, value_roles), log_prob, entropy, logits)

    def evaluate_actions(self, obs: PyTorchObs, actions: th.Tensor) -> tuple[th.Tensor, th.Tensor, th.Tensor]:
        """SB3's interface, per agent: values, log-probabilities and entropies, each ``(batch, N)``."""
        out = self.evaluate(obs, actions)
        return out.values, out.log_prob, out.entropy

    def ablated_logits(self, obs: PyTorchObs, adjacency: th.Tensor) -> th.Tensor:
        """Per-agent logits ``(B, S, N, A)`` of ``S`` adjacencies per world (``adjacency`` ``(B, S,
        N, N)``) in one pass: each agent's view is encoded once, and the graph filter and actor heads
        run over the ``B * S`` stacked graphs (no loop over samples or agents)."""
        obs = self._check_obs(obs)
        local = self.local_scaler(obs["local"])
        batch, samples, n = adjacency.shape[0], adjacency.shape[1], self.n_agents
        encoded = th.cat(
            [
                self.encoders[role](local[:, self.role_slice(role)].flatten(0, 1)).view(
                    batch, self._role_size(role), -1
                )
                for role in self.roles
            ],
            dim=1,
        )
        stacked = encoded.unsqueeze(1).expand(-1, samples, -1, -1).reshape(batch * samples, n, -1)
        channel = None if self.channel is None else _SharedFirstRound(self.channel, batch, samples)
        features = self.gnn(stacked, adjacency.reshape(batch * samples, n, n), channel)
        return self.actor_logits(features).view(batch, samples, n, -1)

    def ablation_vote(self, obs: PyTorchObs, deterministic: bool = False) -> AblationVote:
        """The ablated-message ensemble's decision and its certificate (:class:`AblationEnsemble`).

        Each team receiver draws ``D = samples`` random ``k = subset``-subsets of its
        neighbours (:func:`~sb3_advcomm.nn.gnn.ablation_masks`; itself always kept), the policy
        computes its action distribution on each ablated graph (one batched pass,
        :meth:`ablated_logits`, with the unablated graph as sample 0), and it acts on the majority
        of the ``D`` samples' *greedy* actions (ties: the lowest action). Greedy, not sampled, per
        sample: the certificate (Sun et al.) is a statement about a vote of per-sample actions that
        are functions of the kept messages alone, and its margin should measure how much the action
        depends on a few neighbours, not the policy's own action noise (a 60/40 policy whose every
        ablated view agrees would split a vote of sampled actions about 60/40 and be certified
        against nobody). So with the ablation on, ``deterministic`` does not change the team's
        actions (compare against the undefended team evaluated with ``deterministic=True``); the
        self-interested agents, whom the team's defence does not concern, act as the plain policy
        does on every link (sampled unless ``deterministic``).
        """
        ablation = self.ablation
        if ablation is None:
            raise ValueError(
                f"ablation_vote needs the AblationEnsemble defence, and the policy's defence is {self.defence!r}"
            )
        obs = self._check_obs(obs)
        adjacency = obs["adjacency"]
        receivers = self.ablation_receivers(adjacency.device)
        masks = ablation_masks(adjacency, ablation.subset, ablation.samples, receivers)
        graphs = th.cat([adjacency.unsqueeze(1), adjacency.unsqueeze(1) * masks.to(adjacency.dtype)], dim=1)
        logits = self.ablated_logits(obs, graphs)
        votes = nn.functional.one_hot(logits[:, 1:].argmax(dim=-1), self.n_actions).sum(dim=1)  # (B, N, A)
        plain = self._sample(logits[:, 0], deterministic)
        actions = th.where(receivers, votes.argmax(dim=-1), plain)
        radius, degree = certified_radius(votes, masks, adjacency)
        return AblationVote(actions, votes, logits, masks, radius, degree, receivers)

    def _predict(self, observation: PyTorchObs, deterministic: bool = False) -> th.Tensor:
        if self.ablation is not None:
            return self.ablation_vote(observation, deterministic).actions
        return self._sample(self.action_logits(observation), deterministic)

    def predict_with_certificate(
        self, observation: dict[str, np.ndarray], deterministic: bool = False
    ) -> tuple[np.ndarray, AblationVote]:
        """SB3's ``predict`` for a batch of joint observations under the :class:`AblationEnsemble`,
        returning the vote it acted on (its certificate included) with the actions: the same actions,
        from the same random draws, as ``predict``. The evaluation protocol logs the certificates
        this way (``sb3_advcomm.evaluation``)."""
        if self.ablation is None:
            raise ValueError(
                f"a certificate needs the AblationEnsemble defence, and the policy's defence is {self.defence!r}"
            )
        self.set_training_mode(False)
        obs_tensor, vectorized = self.obs_to_tensor(observation)
        if not vectorized:
            raise ValueError("predict_with_certificate needs a batch of observations (a VecEnv's)")
        with th.no_grad():
            vote = self.ablation_vote(obs_tensor, deterministic)  # type: ignore[arg-type]
        return vote.actions.cpu().numpy().reshape((-1, *self.action_space.shape)), vote
