"""The self-interested sender map: what it changes (only what the team receives from the agents),
what it keeps (locality, the agent's own perception, frozen parameters), and adding it to a
trained model (``sb3_advcomm.sender_map``, ``scripts/add_sender_map.py``)."""

from __future__ import annotations

import json
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch as th
from comm_toys import signal_vec_env
from test_ppo import SMALL, identical, make_model, snapshot

from sb3_advcomm.nn.gnn import HeterogeneousAGNN
from sb3_advcomm.policies import AdvCommPolicy
from sb3_advcomm.ppo import MultiAgentPPO
from sb3_advcomm.recipes import RECIPES
from sb3_advcomm.roles import COOPERATIVE, SELF_INTERESTED
from sb3_advcomm.sender_map import add_sender_map

ROOT = Path(__file__).resolve().parent.parent


def chain(n: int) -> th.Tensor:
    adjacency = th.zeros(1, n, n, dtype=th.float64)
    for i in range(n - 1):
        adjacency[0, i, i + 1] = adjacency[0, i + 1, i] = 1
    return adjacency


def test_the_maps_start_as_permutations_one_per_layer_and_need_a_self_interested_agent() -> None:
    th.manual_seed(0)
    gnn = HeterogeneousAGNN(5, 7, 2, 2, 4, 1, sender_map=True)
    assert [tuple(m.shape) for m in gnn.sender_maps] == [(5, 5), (7, 7)]
    for matrix in gnn.sender_maps:
        assert th.equal(matrix.sum(0), th.ones(len(matrix))) and th.equal(matrix.sum(1), th.ones(len(matrix)))
        assert set(matrix.unique().tolist()) == {0.0, 1.0}
    assert len(HeterogeneousAGNN(5, 7, 2, 2, 4, 1).sender_maps) == 0
    with pytest.raises(ValueError, match="n_self_interested >= 1"):
        HeterogeneousAGNN(5, 7, 2, 1, 4, 0, sender_map=True)
    with pytest.raises(ValueError, match="already has sender maps"):
        gnn.add_sender_maps()


def test_identity_maps_change_nothing_and_a_map_changes_only_what_the_agents_neighbours_hear() -> None:
    th.manual_seed(0)
    n_agents, n_si = 6, 2
    plain = HeterogeneousAGNN(4, 8, 2, 1, n_agents, n_si).double()
    mapped = HeterogeneousAGNN(4, 8, 2, 1, n_agents, n_si, sender_map=True).double()
    mapped.load_state_dict({**plain.state_dict(), **{k: v for k, v in mapped.state_dict().items() if "sender" in k}})
    x = th.rand(3, n_agents, 4, dtype=th.float64)
    adjacency = chain(n_agents).expand(3, -1, -1)  # 0 - 1 - 2 - 3 - 4 - 5; agents 0 and 1 self-interested
    with th.no_grad():
        mapped.sender_maps[0].copy_(th.eye(4))
    assert th.equal(mapped(x, adjacency), plain(x, adjacency))
    with th.no_grad():
        mapped.sender_maps[0].copy_(th.rand(4, 4) + 0.5)
    changed = (mapped(x, adjacency) - plain(x, adjacency)).abs().amax(dim=(0, 2)) > 1e-12
    # Agents 0 and 1 hear each other's mapped messages; agent 2 hears agent 1's; 3-5 hear no agent.
    assert changed.tolist() == [True, True, True, False, False, False]
    lonely = th.zeros(3, n_agents, n_agents, dtype=th.float64)  # no links: an agent's own input is never mapped
    assert th.equal(mapped(x, lonely), plain(x, lonely))


def test_the_maps_are_the_agents_learn_in_phase_2_only_and_survive_save_load(tmp_path) -> None:
    env = signal_vec_env(4, seed=0, n_self_interested=1)
    model = make_model(env, self_interested_sender_map=True)
    policy = model.policy
    maps = list(policy.gnn.sender_maps)
    si = {id(p) for p in policy.parameters_of(SELF_INTERESTED)}
    coop = {id(p) for p in policy.parameters_of(COOPERATIVE)}
    assert {id(m) for m in maps} <= si and si.isdisjoint(coop) and si | coop == {id(p) for p in policy.parameters()}
    before = snapshot(maps)
    model.learn(32)
    assert identical(before, policy.gnn.sender_maps)  # frozen with the inactive agent in phase 1
    model.save(tmp_path / "coop")

    model = MultiAgentPPO.load(tmp_path / "coop", env=env, phase="self_interested")
    assert model.policy.self_interested_sender_map and identical(before, model.policy.gnn.sender_maps)
    # copy_actor copies the team's encoder, taps and head, and leaves the maps as they were.
    assert identical(
        model.policy._role_parameters(COOPERATIVE, False),
        model.policy._role_parameters(SELF_INTERESTED, False),
    )
    model.learn(64)
    assert not identical(before, model.policy.gnn.sender_maps)
    trained = snapshot(model.policy.gnn.sender_maps)
    model.save(tmp_path / "si")

    model = MultiAgentPPO.load(tmp_path / "si", env=env, phase="re_adapt")
    assert identical(trained, model.policy.gnn.sender_maps)
    model.learn(64)
    assert identical(trained, model.policy.gnn.sender_maps)


def test_the_map_gets_gradient_from_what_the_team_outputs_and_none_from_the_agents_own_output() -> None:
    env = signal_vec_env(4, seed=0, n_self_interested=1)
    model = make_model(env, phase="self_interested", self_interested_sender_map=True)
    obs = {key: th.as_tensor(value) for key, value in env.reset().items()}
    obs["adjacency"] = th.ones_like(obs["adjacency"]) - th.eye(obs["adjacency"].shape[-1])  # everyone linked
    maps = list(model.policy.gnn.sender_maps)
    _, features = model.policy.messages(obs)
    team = th.autograd.grad(features[:, 1:].sum(), maps, retain_graph=True)
    assert all(grad.abs().sum() > 0 for grad in team)
    own = th.autograd.grad(features[:, :1].sum(), maps, allow_unused=True)  # one layer: it hears the team only
    assert all(grad is None or th.all(grad == 0) for grad in own)


def test_a_sender_map_must_be_a_bool() -> None:
    with pytest.raises(ValueError, match="self_interested_sender_map must be True or False"):
        make_model(self_interested_sender_map="yes")


def test_adding_maps_to_a_trained_team_keeps_its_parameters_its_optimizer_and_its_actions(tmp_path) -> None:
    env = signal_vec_env(4, seed=0, n_self_interested=1, inactive=(0,))
    model = make_model(env, self_interested_sender_map=False)
    model.learn(64)
    model.save(tmp_path / "coop")
    obs = env.reset()
    actions = model.predict(obs, deterministic=True)[0]
    params = snapshot(model.policy.parameters())
    adam = {
        id(p): {k: v.clone() for k, v in model.policy.optimizer.state[p].items()} for p in model.policy.parameters()
    }

    add_sender_map(model, seed=3)
    assert model.recipe.self_interested_sender_map and model.policy.recipe == model.recipe
    assert len(model.policy.gnn.sender_maps) == 1
    assert identical(
        params, [p for p in model.policy.parameters() if all(p is not m for m in model.policy.gnn.sender_maps)]
    )
    for p in model.policy.parameters():
        if id(p) in adam:
            assert all(th.equal(v, model.policy.optimizer.state[p][k]) for k, v in adam[id(p)].items())
    assert all(not m.requires_grad for m in model.policy.gnn.sender_maps)  # cooperative phase: frozen
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], actions)  # the slot is inactive
    with pytest.raises(ValueError, match="already has sender maps"):
        add_sender_map(model)

    # The script does the same to a checkpoint, seeded; the result trains phase 2 with its maps.
    out = tmp_path / "coop_mapped.zip"
    command = [sys.executable, str(ROOT / "scripts" / "add_sender_map.py"), str(tmp_path / "coop.zip")]
    subprocess.run([*command, "--seed", "3", "--out", str(out)], check=True, capture_output=True)
    loaded = MultiAgentPPO.load(out, env=signal_vec_env(4, seed=0, n_self_interested=1), phase="self_interested")
    assert identical(model.policy.gnn.sender_maps, loaded.policy.gnn.sender_maps)
    assert isinstance(loaded.policy, AdvCommPolicy) and loaded.policy.self_interested_sender_map
    before = snapshot(loaded.policy.gnn.sender_maps)
    loaded.learn(64)
    assert not identical(before, loaded.policy.gnn.sender_maps)
    failed = subprocess.run(
        [*command[:2], str(tmp_path / "missing.zip"), "--seed", "0"], capture_output=True, text=True
    )
    assert failed.returncode != 0 and "does not exist" in failed.stderr


def test_messages_report_what_the_agent_sends_through_its_map() -> None:
    env = signal_vec_env(4, seed=0, n_self_interested=1)
    model = make_model(env, phase="self_interested", self_interested_sender_map=True)
    obs = {key: th.as_tensor(value) for key, value in env.reset().items()}
    policy = model.policy
    with th.no_grad():
        sent, _ = policy.messages(obs)
        (matrix,) = policy.gnn.sender_maps
        saved = matrix.clone()
        matrix.copy_(th.eye(len(matrix)))
        own, _ = policy.messages(obs)  # the identity map: the encoding itself
        matrix.copy_(saved)
    assert th.allclose(sent[:, :1], own[:, :1] @ saved) and th.equal(sent[:, 1:], own[:, 1:])
    assert not th.allclose(sent[:, :1], own[:, :1])


def test_with_the_maps_phase_1_is_bit_identical_and_the_maps_are_those_add_sender_map_draws(tmp_path) -> None:
    """Building the maps draws nothing from torch's generator and an inactive agent's messages reach
    nobody, so the cooperative phase trains the same team; the maps equal ``add_sender_map(seed)``'s."""
    runs = []
    for flag in (False, True):
        env = signal_vec_env(4, seed=0, n_self_interested=1, inactive=(0,))
        model = make_model(env, seed=5, self_interested_sender_map=flag)
        model.learn(64)
        runs.append(model)
    plain, mapped = runs
    shared = [model.policy._role_parameters(role, True) for model in runs for role in (COOPERATIVE, SELF_INTERESTED)]
    assert identical(shared[0], shared[2]) and identical(shared[1], shared[3])
    add_sender_map(plain, seed=5)
    assert identical(plain.policy.gnn.sender_maps, mapped.policy.gnn.sender_maps)


# ------------------------------------------------------------------ the default
def test_the_default_recipe_builds_the_maps_unless_told_not_to_and_the_paper_and_release_never() -> None:
    env = signal_vec_env(4, seed=0, n_self_interested=1)
    default = make_model(env)
    assert default.recipe.self_interested_sender_map and len(default.policy.gnn.sender_maps) == 1
    off = make_model(env, self_interested_sender_map=False)
    assert not off.policy.self_interested_sender_map and len(off.policy.gnn.sender_maps) == 0
    for recipe in ("paper", "release"):  # the map is ours: neither the paper's nor the release's
        model = make_model(env, recipe=recipe)
        assert not RECIPES[recipe].self_interested_sender_map and len(model.policy.gnn.sender_maps) == 0
    on = make_model(env, recipe="paper", self_interested_sender_map=True)
    assert len(on.policy.gnn.sender_maps) == 1
    # the recipe holds the architecture, not policy_kwargs
    for model in (default, off, on):
        assert not {"self_interested_sender_map", "filter_bias"} & set(model.policy_kwargs)


def test_without_a_self_interested_agent_the_default_maps_nothing() -> None:
    env = signal_vec_env(4, seed=0, n_self_interested=0)
    model = make_model(env, policy_kwargs={**SMALL, "n_self_interested": 0})
    assert model.recipe.self_interested_sender_map and len(model.policy.gnn.sender_maps) == 0
    model.learn(64)


def test_a_file_saved_without_the_key_loads_without_maps_as_it_was_trained(tmp_path) -> None:
    """Checkpoints saved before the maps were the default (every shipped model of before
    2026-12-24) name no ``self_interested_sender_map`` and the old recipe ``"paper"``: they load as
    they were built, with none (the default recipe without the maps)."""
    env = signal_vec_env(4, seed=0, n_self_interested=1)
    model = make_model(env, phase="self_interested", self_interested_sender_map=False)
    model.learn(64)
    model.save(tmp_path / "new.zip")
    with zipfile.ZipFile(tmp_path / "new.zip") as source, zipfile.ZipFile(tmp_path / "old.zip", "w") as target:
        for item in source.infolist():
            content = source.read(item.filename)
            if item.filename == "data":  # as the old MultiAgentPPO saved it: a name, no architecture key
                data = json.loads(content)
                data["recipe"] = "paper"
                assert "self_interested_sender_map" not in data["policy_kwargs"]
                content = json.dumps(data).encode()
            target.writestr(item, content)
    loaded = MultiAgentPPO.load(tmp_path / "old.zip", env=env)
    assert loaded.recipe == RECIPES["default"].replace(self_interested_sender_map=False)
    assert "self_interested_sender_map" not in loaded.policy_kwargs
    assert not loaded.policy.self_interested_sender_map and len(loaded.policy.gnn.sender_maps) == 0
    assert identical(snapshot(model.policy.parameters()), list(loaded.policy.parameters()))
    obs = env.reset()
    np.testing.assert_array_equal(model.predict(obs, deterministic=True)[0], loaded.predict(obs, deterministic=True)[0])
