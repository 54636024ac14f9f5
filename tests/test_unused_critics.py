"""Critics a phase's loss does not use are not evaluated (issue 29 item 6), and skipping them changes
no learned bit: the same training with every critic evaluated (the instance setting
``model.skip_unused_critics`` off) ends with the same parameters, optimizer state, credited
advantages, KL coefficient and logs (but the skipped role's explained variance, not logged)."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest
import torch as th
from comm_toys import signal_vec_env
from stable_baselines3.common.logger import configure

from sb3_advcomm.buffers import MultiAgentRolloutBuffer
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.recipes import RECIPE_PIECES
from sb3_advcomm.roles import COOPERATIVE, PHASES, SELF_INTERESTED

SMALL = dict(
    gnn_features=8, cnn_filters=[(4, 2, 2)], critic_cnn_filters=[(4, 2, 2)], actor_hidden=[8], critic_hidden=[8]
)
SETTINGS = dict(n_steps=8, batch_size=16, n_epochs=2, learning_rate=1e-2, seed=0, ent_coef=0.01)
BOTH = {SELF_INTERESTED, COOPERATIVE}


@pytest.fixture(autouse=True)
def one_thread():
    """One torch thread: small networks, and the machine may be busy."""
    threads = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(threads)


def make_env(inactive: tuple[int, ...] = ()):
    """Three-step episodes cut by the time limit, so that the truncation bootstrap runs too."""
    return signal_vec_env(4, seed=0, n_self_interested=1, n_extra=1, episode_length=3, truncate=True, inactive=inactive)


def make_model(phase: str, **kwargs) -> MultiAgentPPO:
    """A small model; ``kwargs`` that are recipe pieces change the recipe (``recipe``, default ``"default"``)."""
    env = make_env((0,) if phase == "cooperative" else ())
    recipe = {"base": kwargs.pop("recipe", "default"), **{k: kwargs.pop(k) for k in list(kwargs) if k in RECIPE_PIECES}}
    return MultiAgentPPO(
        "AdvCommPolicy", env, phase=phase, recipe=recipe, policy_kwargs=dict(SMALL), **SETTINGS, **kwargs
    )


class CriticCalls:
    """Counts each role's critic calls, separately during ``collect_rollouts`` and ``train``."""

    def __init__(self, model: MultiAgentPPO) -> None:
        self.counts = {stage: dict.fromkeys(model.policy.roles, 0) for stage in ("collect_rollouts", "train")}
        self.stage: str | None = None
        for role, critic in model.policy.critics.items():
            critic.register_forward_hook(self._hook(role))
        for stage in self.counts:
            setattr(model, stage, self._wrap(stage, getattr(model, stage)))

    def _hook(self, role: str):
        def hook(module, inputs, output) -> None:
            assert self.stage is not None, "a critic ran outside collect_rollouts and train"
            self.counts[self.stage][role] += 1

        return hook

    def _wrap(self, stage: str, method):
        def wrapped(*args, **kwargs):
            self.stage = stage
            try:
                return method(*args, **kwargs)
            finally:
                self.stage = None

        return wrapped

    def called(self, stage: str) -> set[str]:
        return {role for role, count in self.counts[stage].items() if count > 0}


#: (recipe, phase, overrides) -> the critics the loss uses.
CASES = [
    ("default", "cooperative", {}, {COOPERATIVE}),  # the absent slot is frozen, masked, credited nothing
    ("default", "self_interested", {}, {SELF_INTERESTED}),  # the team frozen, its advantages unused
    ("default", "re_adapt", {}, {COOPERATIVE}),
    ("default", "self_interested", {"advantage_normalization": "batch"}, {SELF_INTERESTED}),
    ("default", "self_interested", {"freeze_critics": False}, BOTH),  # the team's critics can move
    ("default", "self_interested", {"loss_agents": "all"}, BOTH),  # the team's value terms in the loss
    ("default", "re_adapt", {"credit": "release"}, {COOPERATIVE}),  # the frozen agent gets the team's sum
    ("default", "re_adapt", {"credit": "local"}, BOTH),  # the frozen agent's own advantage is credited
    ("default", "cooperative", {"self_interested_slot": "trained"}, BOTH),  # the slot trains in phase 1
    ("paper", "cooperative", {}, {COOPERATIVE}),  # the paper's phases train and fit the learning role only
    ("paper", "self_interested", {}, {SELF_INTERESTED}),
    ("release", "cooperative", {}, BOTH),
    ("release", "self_interested", {}, BOTH),  # the team's critics learn (freeze_critics False)
    ("release", "re_adapt", {}, BOTH),
    (
        "release",
        "self_interested",
        {"freeze_critics": True, "loss_agents": "learning", "credit": "paper"},
        {SELF_INTERESTED},
    ),
]


@pytest.mark.parametrize(("recipe", "phase", "overrides", "used"), CASES)
def test_only_the_critics_the_loss_uses_run(recipe: str, phase: str, overrides: dict, used: set[str]) -> None:
    model = make_model(phase, recipe=recipe, **overrides)
    calls = CriticCalls(model)
    model.learn(64)  # two iterations
    assert set(model.critic_roles()) == used
    assert calls.called("collect_rollouts") == used
    assert calls.called("train") == used
    n_agents = model.policy.n_agents
    np.testing.assert_array_equal(model.rollout_buffer.value_agents, model.value_agent_mask())
    skipped = ~model.rollout_buffer.value_agents
    assert skipped.sum() == (0 if used == BOTH else (1 if used == {COOPERATIVE} else n_agents - 1))
    for name in ("values", "returns", "advantages"):
        assert not getattr(model.rollout_buffer, name)[:, skipped].any(), name


def test_the_switch_off_runs_every_critic() -> None:
    model = make_model("self_interested")
    other = make_model("self_interested")
    model.skip_unused_critics = False  # an instance setting: the other model still skips
    calls, other_calls = CriticCalls(model), CriticCalls(other)
    model.learn(32)
    other.learn(32)
    assert model.critic_roles() == (SELF_INTERESTED, COOPERATIVE) and other.critic_roles() == (SELF_INTERESTED,)
    assert calls.called("collect_rollouts") == calls.called("train") == BOTH
    assert other_calls.called("collect_rollouts") == other_calls.called("train") == {SELF_INTERESTED}
    assert (
        "skip_unused_critics" in model._excluded_save_params()
        and MultiAgentPPO.load(io.BytesIO(saved(model)), env=make_env()).skip_unused_critics
    )


def saved(model: MultiAgentPPO) -> bytes:
    buffer = io.BytesIO()
    model.save(buffer)
    return buffer.getvalue()


def digest(model: MultiAgentPPO) -> dict[str, object]:
    """What training learned: parameters, optimizer state, credited advantages, KL coefficient."""
    state = model.policy.optimizer.state_dict()
    return {
        "params": {k: v.detach().clone() for k, v in model.policy.state_dict().items()},
        "moments": {k: {n: v.clone() for n, v in s.items()} for k, s in state["state"].items()},
        "groups": [{k: v for k, v in g.items() if k != "params"} for g in state["param_groups"]],
        "credited": model.rollout_buffer.credited_advantages.copy(),
        "kl_coef": model.kl_coef_current,
        "value_agents": model.rollout_buffer.value_agents.copy(),
        "rewards": model.rollout_buffer.rewards.copy(),
    }


def train_three_phases(skip: bool, tmp_path, **kwargs) -> list[tuple[dict, list[dict[str, str]]]]:
    """Two iterations per phase, each phase from the last one's file, as the zoo runs them."""
    out = []
    model = make_model("cooperative", **kwargs)
    for index, phase in enumerate(PHASES):
        if index:
            buffer = io.BytesIO()
            model.save(buffer)
            buffer.seek(0)
            model = MultiAgentPPO.load(buffer, env=make_env(), phase=phase)
            model.set_random_seed(0)
        model.skip_unused_critics = skip
        folder = tmp_path / f"{skip}-{phase}"
        model.set_logger(configure(str(folder), ["csv"]))
        model.learn(64)
        with open(folder / "progress.csv") as handle:
            out.append((digest(model), list(csv.DictReader(handle))))
    return out


def same(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, th.Tensor):
        return a.dtype == b.dtype and a.shape == b.shape and a.numpy().tobytes() == b.numpy().tobytes()
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    return a == b


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"kl_coef": 0.5, "advantage_normalization": "batch"},
        {"advantage_normalization": "minibatch", "clip_range_vf": 0.5},
        {"recipe": "release", "freeze_critics": True, "loss_agents": "learning", "credit": "paper"},
    ],
    ids=["default", "default-kl-batch", "default-minibatch-clipvf", "release-frozen-paper-credit"],
)
def test_skipping_changes_no_learned_bit(kwargs: dict, tmp_path) -> None:
    skipped = train_three_phases(True, tmp_path, **kwargs)
    full = train_three_phases(False, tmp_path, **kwargs)
    for phase, ((got, got_log), (want, want_log)) in zip(PHASES, zip(skipped, full, strict=True), strict=True):
        for key in ("params", "moments", "groups", "credited", "kl_coef"):
            assert same(got[key], want[key]), (phase, key)
        assert want["value_agents"].all()
        used = got["value_agents"]
        # the learning rewards of the agents whose critics ran: bit for bit (the others' are not
        # bootstrapped at the time limit: nothing reads them)
        assert same(np.ascontiguousarray(got["rewards"][..., used]), np.ascontiguousarray(want["rewards"][..., used]))
        # the logs: the same, but the explained variance of a role whose critic did not run (not logged)
        assert len(got_log) == len(want_log) == 2
        unlogged = {f"train/explained_variance_{role}" for role in skipped_roles(used)}
        for got_row, want_row in zip(got_log, want_log, strict=True):
            assert set(got_row) - unlogged == set(want_row) - unlogged
            assert all(got_row.get(key, "") == "" for key in unlogged), (phase, got_row)
            for key, value in got_row.items():
                if key in unlogged:
                    continue
                if key != "time/time_elapsed" and not key.startswith("time/fps"):
                    assert value == want_row[key], (phase, key)


def skipped_roles(value_agents: np.ndarray) -> list[str]:
    """Roles (of the signalling toy: agent 0 self-interested) whose agents' values were not computed."""
    roles = []
    if not value_agents[0]:
        roles.append(SELF_INTERESTED)
    if not value_agents[1:].all():
        roles.append(COOPERATIVE)
    return roles


def test_credit_cannot_read_advantages_that_were_not_computed() -> None:
    env = make_env()
    buffer = MultiAgentRolloutBuffer(2, env.observation_space, env.action_space, "cpu", n_envs=4)
    n = buffer.n_agents
    obs = {key: np.zeros((4, *space.shape), space.dtype) for key, space in env.observation_space.items()}
    for _ in range(2):
        buffer.add(obs, np.zeros((4, n)), np.ones((4, n)), np.zeros(4), th.ones(4, n), th.zeros(4, n),
                   th.zeros(4, n, 5), np.ones((4, n)))  # fmt: skip
    used = np.arange(n) > 0  # the team's critics ran, not agent 0's
    buffer.compute_returns_and_advantage(th.ones(4, n), np.zeros(4), value_agents=used)
    assert not buffer.advantages[..., 0].any() and buffer.advantages[..., 1:].all()
    weights = np.zeros((n, n), dtype=np.float32)
    weights[:, 1:] = 1.0  # every agent credited the team's summed advantage: fine
    buffer.credit_advantages(weights)
    with pytest.raises(ValueError, match=r"agents \[0\]"):
        buffer.credit_advantages(np.eye(n, dtype=np.float32))
