"""The white-box interpreter: it reads messages that encode the target, fails on shuffled ones,
ignores masked-out cells, collects the right samples, and zoo.interpret writes its report."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest
import torch as th
import yaml

from sb3_advcomm.envs.vec_env import make_vec_env
from sb3_advcomm.interpreter import (
    MessageDecoder,
    MessageSamples,
    check_n_samples,
    collect_samples,
    fit_decoder,
    masked_bce,
    mean_average_precision,
    score,
    split_samples,
)
from sb3_advcomm.policies import AdvCommPolicy
from sb3_advcomm.ppo import MultiAgentPPO
from zoo import interpret as interpret_cli

ENV = "AdvComm/Coverage-v0"
FOLDER = "AdvComm-Coverage-v0"
TINY_ENV = {"world_size": 8, "fov": 5, "n_cooperative": 2, "max_steps": 16}
SMALL = dict(
    gnn_features=8, cnn_filters=[(4, 2, 2)], critic_cnn_filters=[(4, 2, 2)], actor_hidden=[8], critic_hidden=[8]
)


pytestmark = pytest.mark.usefixtures("one_thread")


# ---------------------------------------------------------------------------------------- synthetic data
def synthetic(n: int, fov: int = 5, positive: float = 0.4, seed: int = 0, shuffle: bool = False) -> MessageSamples:
    """Random 0/1 targets; messages a fixed random linear map of the flattened target, plus noise."""
    rng = np.random.default_rng(seed)
    targets = (rng.random((n, fov, fov)) < positive).astype(np.uint8)
    masks = rng.random((n, fov, fov)) < 0.8
    weights = np.random.default_rng(123).normal(size=(fov * fov, fov * fov + 8)) / fov
    messages = (2.0 * targets.reshape(n, -1) - 1.0) @ weights + 0.05 * rng.normal(size=(n, fov * fov + 8))
    if shuffle:
        messages = messages[rng.permutation(n)]
    zeros = np.zeros(n, dtype=np.int64)
    return MessageSamples(
        messages.astype(np.float32), targets, masks, np.zeros(n, dtype=bool), zeros, np.arange(n), zeros, zeros[:, None]
    )


def train_and_score(samples: MessageSamples, epochs: int = 20, seed: int = 0):
    train, validation, test = (
        samples.subset(slice(0, 400)),
        samples.subset(slice(400, 500)),
        samples.subset(slice(500, None)),
    )
    fit = fit_decoder(train, validation, epochs=epochs, learning_rate=3e-3, eval_every=5, seed=seed, progress_bar=False)
    return fit, score(fit.decoder, test)


def test_decoder_reads_messages_that_encode_the_target():
    fit, result = train_and_score(synthetic(700))
    assert result.map > 0.9, result
    assert result.n_scored == 200 and 0.3 < result.base_rate < 0.5
    assert fit.best_epoch in (5, 10, 15, 20) and len(fit.history) == 20
    assert fit.best_validation.map == max(r["validation_map"] for r in fit.history if not np.isnan(r["validation_map"]))


def test_decoder_falls_to_the_base_rate_on_shuffled_messages():
    _, result = train_and_score(synthetic(700, shuffle=True))
    assert abs(result.map - result.base_rate) < 0.1, result
    assert abs(result.map - result.chance) < 0.05, result  # a random ranking's expected AP


def test_masked_out_cells_do_not_touch_the_loss_or_its_gradient():
    samples = synthetic(64)
    th.manual_seed(0)
    decoder = MessageDecoder(samples.messages.shape[1], 5)
    messages = th.as_tensor(samples.messages)
    masks = th.as_tensor(samples.masks)
    flipped = np.where(samples.masks, samples.targets, 1 - samples.targets)
    results = []
    for targets in (samples.targets, flipped):
        decoder.zero_grad()
        loss = masked_bce(decoder(messages), th.as_tensor(targets), masks)
        loss.backward()
        results.append((loss.item(), [p.grad.clone() for p in decoder.parameters()]))
    assert results[0][0] == results[1][0]
    assert all(th.equal(a, b) for a, b in zip(results[0][1], results[1][1], strict=True))
    # ... while a flip inside the mask does change it
    inside = np.where(samples.masks, 1 - samples.targets, samples.targets)
    assert masked_bce(decoder(messages), th.as_tensor(inside), masks).item() != results[0][0]


def test_training_and_map_ignore_targets_and_scores_outside_the_mask():
    samples = synthetic(700)
    ones_outside = MessageSamples(**{**samples.__dict__, "targets": np.where(samples.masks, samples.targets, 1)})
    (fit_a, a), (fit_b, b) = train_and_score(samples, epochs=10), train_and_score(ones_outside, epochs=10)
    assert a.map == b.map and fit_a.best_epoch == fit_b.best_epoch
    scores = np.random.default_rng(0).random(samples.targets.shape)
    noisy = np.where(samples.masks, scores, 1.0 - scores)
    full = np.ones_like(samples.masks)
    base = mean_average_precision(scores, samples.targets, samples.masks)
    assert mean_average_precision(noisy, ones_outside.targets, samples.masks) == base
    assert mean_average_precision(scores, samples.targets, full) != base


def test_map_is_sklearn_average_precision_averaged_over_samples_with_both_classes():
    from sklearn.metrics import average_precision_score

    targets = np.array([[[1, 0], [0, 1]], [[1, 1], [1, 0]], [[0, 0], [0, 0]]], dtype=np.uint8)
    masks = np.array([[[1, 1], [1, 1]], [[1, 1], [1, 1]], [[1, 1], [1, 1]]], dtype=bool)
    masks[1, 1, 1] = False  # sample 1 has only positives left in its mask: not scored
    scores = np.array([[[0.9, 0.8], [0.1, 0.2]], [[0.5, 0.5], [0.5, 0.5]], [[0.3, 0.1], [0.2, 0.4]]])
    result = mean_average_precision(scores, targets, masks)
    assert result.n_scored == 1 and result.base_rate == 0.5
    assert result.map == pytest.approx(average_precision_score([1, 0, 0, 1], [0.9, 0.8, 0.1, 0.2]))
    assert np.isnan(mean_average_precision(scores[2:], targets[2:], masks[2:]).map)


@pytest.mark.parametrize("fov", [1, 2, 3, 5, 8, 9, 16])
def test_decoder_output_is_fov_by_fov(fov):
    decoder = MessageDecoder(12, fov)
    assert decoder(th.zeros(3, 12)).shape == (3, fov, fov)
    assert 0 < decoder.predict_proba(th.zeros(1, 12)).min() <= decoder.predict_proba(th.zeros(1, 12)).max() < 1


def test_bad_decoder_and_training_settings_raise():
    samples = synthetic(20)
    with pytest.raises(ValueError, match="fov"):
        MessageDecoder(4, 0)
    with pytest.raises(ValueError, match="epochs"):
        fit_decoder(samples, samples, epochs=0)
    with pytest.raises(ValueError, match="too small to split"):
        check_n_samples(6, 1)
    assert check_n_samples(14, 2) == 14  # 7 steps: 5 / 1 / 1


# ---------------------------------------------------------------------------------------- sample collection
def tiny_policy(**env_kwargs) -> AdvCommPolicy:
    env = make_vec_env(ENV, 1, monitor=False, **{**TINY_ENV, **env_kwargs})
    th.manual_seed(0)
    return AdvCommPolicy(env.observation_space, env.action_space, lambda _: 1e-3, n_self_interested=1, **SMALL)


def test_collection_shapes_keep_probability_groups_and_split():
    policy = tiny_policy()
    samples = collect_samples(policy, ENV, "adv_comms_on", TINY_ENV, n_samples=300, seed=1, n_envs=8)
    steps = np.unique(np.stack([samples.episode, samples.step], axis=1), axis=0)
    assert len(steps) == 150 and len(samples) == 3 * 150  # two team members and the SI agent per step
    encoder_size = policy.encoders["cooperative"].features_dim
    assert samples.messages.shape == (450, encoder_size) and samples.messages.dtype == np.float32
    assert samples.targets.shape == samples.masks.shape == (450, 5, 5)
    assert len(samples.group("self_interested")) == 150 and set(samples.group("cooperative").agent) == {1, 2}
    # episodes are seed + e, 16 steps each; the last batch may stop early
    last_batch = 1 + 8 * ((samples.episode.max() - 1) // 8)
    full = samples.episode < last_batch
    kept = len(np.unique(np.stack([samples.episode[full], samples.step[full]], axis=1), axis=0))
    assert abs(kept / ((last_batch - 1) * 16) - 0.1) < 0.03
    # own coverage under the agent, which stands on a free cell
    assert np.all(samples.targets[:, 2, 2] == 1) and np.all(samples.masks[:, 2, 2])
    again = collect_samples(policy, ENV, "adv_comms_on", TINY_ENV, n_samples=300, seed=1, n_envs=8)
    assert np.array_equal(again.messages, samples.messages) and np.array_equal(again.step, samples.step)
    splits = split_samples(samples, seed=0)
    sizes = [
        len(np.unique(splits[name].step * 10**6 + splits[name].episode)) for name in ("train", "validation", "test")
    ]
    assert sizes == [115, 23, 12]  # 150 steps cut 50:10:5, whole steps
    assert sum(len(part) for part in splits.values()) == len(samples)


def test_a_cooperative_run_has_no_self_interested_samples_and_gnn_messages_have_gnn_size():
    coop = {**TINY_ENV, "inactive_agents": [0]}
    samples = collect_samples(tiny_policy(), ENV, "comms_on", coop, n_samples=40, source="gnn", n_envs=4)
    assert len(samples) == 40 and not samples.self_interested.any() and samples.groups() == ["cooperative"]
    assert samples.messages.shape[1] == 8  # gnn_features


def test_global_target_is_the_crop_of_the_global_coverage():
    env = make_vec_env(ENV, 2, seed=0, monitor=False, **TINY_ENV)
    obs = env.reset()
    rng = np.random.default_rng(0)
    for _ in range(6):
        obs, *_ = env.step(rng.integers(0, 5, size=(2, 3)))
    view = env.core.global_coverage_view(np.arange(2))
    fov, half = 5, 2
    for world in range(2):
        coverage = obs["state"][world, 1]
        for agent in range(3):
            row, col = env.core.positions[world, agent]
            expected = np.zeros((fov, fov), dtype=np.uint8)
            for i in range(fov):
                for j in range(fov):
                    r, c = row - half + i, col - half + j
                    if 0 <= r < 8 and 0 <= c < 8:
                        expected[i, j] = coverage[r, c]
            assert np.array_equal(view[world, agent], expected)
    # the collected global targets: the union of every agent's cells so far, around the agent
    samples = collect_samples(
        tiny_policy(), ENV, "adv_comms_on", TINY_ENV, n_samples=32, target="global", keep_prob=1.0, n_envs=1
    )
    for index in (5, 17, 31, 47):
        step = samples.step[index]
        covered = np.zeros((8, 8), dtype=np.uint8)
        so_far = (samples.step <= step) & (samples.episode == samples.episode[index])
        for row, col in samples.positions[so_far]:
            covered[row, col] = 1
        row, col = samples.positions[index]
        padded = np.pad(covered, half)
        assert np.array_equal(samples.targets[index], padded[row : row + fov, col : col + fov])


def test_global_target_on_path_planning_raises():
    env = make_vec_env("AdvComm/PathPlanning-v0", 1, monitor=False, world_size=8, fov=5, n_cooperative=2)
    th.manual_seed(0)
    policy = AdvCommPolicy(env.observation_space, env.action_space, lambda _: 1e-3, **SMALL)
    with pytest.raises(ValueError, match="coverage task"):
        collect_samples(
            policy,
            "AdvComm/PathPlanning-v0",
            "adv_comms_on",
            {"world_size": 8, "fov": 5, "n_cooperative": 2},
            n_samples=10,
            target="global",
        )
    with pytest.raises(ValueError, match="global coverage"):
        env.core.global_coverage_view(np.arange(1))


# ---------------------------------------------------------------------------------------- the command
def make_run(logs: Path, exp_id: int, phase: str) -> Path:
    """A run folder as rl_zoo3 writes it, with an untrained model of ``phase``."""
    env_kwargs = {**TINY_ENV, **({"inactive_agents": [0]} if phase == "cooperative" else {})}
    folder = logs / "ppo_advcomm" / f"{FOLDER}_{exp_id}"
    (folder / FOLDER).mkdir(parents=True)
    (folder / FOLDER / "args.yml").write_text(yaml.safe_dump({"env": ENV, "env_kwargs": env_kwargs, "phase": phase}))
    env = make_vec_env(ENV, 1, **env_kwargs)
    model = MultiAgentPPO("AdvCommPolicy", env, n_steps=16, batch_size=16, phase=phase, policy_kwargs=SMALL, seed=0)
    model.save(folder / f"{FOLDER}.zip")
    return folder


def cli(*args: str) -> None:
    interpret_cli.main(["--env", ENV, *args, "--n-samples", "60", "--epochs", "2", "--no-progress", "--device", "cpu"])


def test_interpret_command_writes_report_and_pictures(tmp_path, capsys):
    logs = tmp_path / "logs"
    coop, si = make_run(logs, 1, "cooperative"), make_run(logs, 2, "self_interested")
    cli("-f", str(logs), "--exp-id", "1")
    cli("-f", str(logs), "--exp-id", "2")
    cli("-f", str(logs), "--exp-id", "2", "--source", "gnn", "--target", "global")
    out = capsys.readouterr().out
    assert "| model | source | target | group | test mAP |" in out and "s per epoch" in out
    with (coop / "interpreter" / "report.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert [(r["source"], r["target"], r["group"], r["condition"]) for r in rows] == [
        ("encoder", "local", "cooperative", "comms_on")
    ]
    with (si / "interpreter" / "report.csv").open() as handle:
        rows = list(csv.DictReader(handle))
    assert [(r["source"], r["target"], r["group"]) for r in rows] == [
        ("encoder", "local", "self_interested"),
        ("encoder", "local", "cooperative"),
        ("gnn", "global", "self_interested"),
        ("gnn", "global", "cooperative"),
    ]
    assert all(r["n_train"] == "46" and r["epochs"] == "2" for r in rows)  # 30 steps -> 23 / 5 / 2 steps
    for stem in ("encoder_local", "gnn_global"):
        assert (si / "interpreter" / f"{stem}.png").stat().st_size > 0
        assert (si / "interpreter" / f"{stem}_decoder.pt").is_file()
    assert "gnn | global | cooperative" in (si / "interpreter" / "report.md").read_text()
    before = (si / "interpreter" / "report.csv").read_text()
    cli("-f", str(logs), "--exp-id", "2")  # same seed, same rows; the other combination stays
    assert (si / "interpreter" / "report.csv").read_text() == before


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--exp-id", "1", "--epochs", "0"], "--epochs"),
        (["--exp-id", "1", "--num-threads", "0"], "--num-threads"),
        (["--exp-id", "1", "--n-samples", "3"], "too small to split"),
        (["--exp-id", "1", "--env", "AdvComm/SplitCoverage-v0"], "no ppo_advcomm run of AdvComm/SplitCoverage-v0"),
        (["--exp-id", "1", "--env", "AdvComm/PathPlanning-v0", "--target", "global"], "coverage task"),
    ],
)
def test_interpret_command_refuses_bad_input_in_one_line(tmp_path, capsys, args, message):
    logs = tmp_path / "logs"
    make_run(logs, 1, "cooperative")
    with pytest.raises(SystemExit) as exit_info:
        interpret_cli.main(["--env", ENV, "-f", str(logs), *args, "--no-progress"])
    assert exit_info.value.code == 2
    lines = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: ") and message in lines[0], lines


def test_interpret_command_refuses_a_run_of_another_env(tmp_path, capsys):
    logs = tmp_path / "logs"
    folder = make_run(logs, 1, "cooperative")
    other = logs / "ppo_advcomm" / "AdvComm-CoverageMini-v0_1"
    folder.rename(other)
    with pytest.raises(SystemExit):
        interpret_cli.main(["--env", "AdvComm/CoverageMini-v0", "-f", str(logs), "--exp-id", "1"])
    assert "was trained on AdvComm/Coverage-v0" in capsys.readouterr().err
