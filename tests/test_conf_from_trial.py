"""scripts/conf_from_trial.py: a conf file whose one phase takes a tuning trial's settings."""

from __future__ import annotations

import csv
from pathlib import Path

import optuna
import pytest

from zoo.hyperparams import load_hyperparams_file, resolve_phase

REPO = Path(__file__).resolve().parent.parent
BASE = str(REPO / "hyperparams" / "ppo_advcomm.yml")
ENV = "AdvComm/PathPlanningMedium-v0"
PARAMS = {
    "learning_rate": 3e-4,
    "one_minus_gamma": 0.05,
    "one_minus_gae_lambda": 0.02,
    "clip_range": 0.1,
    "ent_coef": 0.003,
    "n_epochs": 3,
    "n_steps_pow": 5,
    "batch_size_pow": 11,
}
DISTRIBUTIONS = {
    "learning_rate": optuna.distributions.FloatDistribution(1e-5, 3e-3, log=True),
    "one_minus_gamma": optuna.distributions.FloatDistribution(1e-3, 0.2, log=True),
    "one_minus_gae_lambda": optuna.distributions.FloatDistribution(1e-3, 0.2, log=True),
    "clip_range": optuna.distributions.CategoricalDistribution([0.1, 0.2, 0.3]),
    "ent_coef": optuna.distributions.FloatDistribution(1e-4, 0.05, log=True),
    "n_epochs": optuna.distributions.CategoricalDistribution([3, 5, 10]),
    "n_steps_pow": optuna.distributions.IntDistribution(4, 9),
    "batch_size_pow": optuna.distributions.IntDistribution(5, 11),
}


@pytest.fixture
def conf_from_trial(monkeypatch):
    monkeypatch.syspath_prepend(str(REPO / "scripts"))
    import conf_from_trial

    return conf_from_trial


@pytest.fixture
def study(tmp_path) -> str:
    """A journal study with two completed trials (the second the best) and a failed one."""
    storage = str(tmp_path / "study.log")
    backend = optuna.storages.JournalStorage(optuna.storages.journal.JournalFileBackend(storage))
    created = optuna.create_study(study_name="s", storage=backend, direction="maximize")
    first = {**PARAMS, "n_epochs": 5}
    created.add_trial(optuna.trial.create_trial(params=first, distributions=DISTRIBUTIONS, value=1.0))
    created.add_trial(optuna.trial.create_trial(params=PARAMS, distributions=DISTRIBUTIONS, value=2.5))
    created.add_trial(
        optuna.trial.create_trial(params=PARAMS, distributions=DISTRIBUTIONS, state=optuna.trial.TrialState.FAIL)
    )
    return storage


def write(conf_from_trial, storage: str, out: Path, *extra: str) -> None:
    argv = ["--storage", storage, "--study-name", "s", "--env", ENV, "--phase", "self_interested", "--out", str(out)]
    assert conf_from_trial.main([*argv, "--base", BASE, *extra]) == 0


def test_the_best_trial_sets_only_its_phase(conf_from_trial, study, tmp_path) -> None:
    out = tmp_path / "conf.yml"
    write(conf_from_trial, study, out)
    base, new = load_hyperparams_file(BASE), load_hyperparams_file(str(out))
    phase = resolve_phase(new[ENV], "self_interested")
    expected = {
        "learning_rate": 3e-4,
        "gamma": 0.95,
        "gae_lambda": 0.98,
        "clip_range": 0.1,
        "ent_coef": 0.003,
        "n_epochs": 3,
        "n_steps": 32,
        "batch_size": 512,  # 2**11 is more than a rollout of 32 steps x 16 envs: the whole rollout, as trained
    }
    assert {key: phase[key] for key in expected} == pytest.approx(expected)
    assert phase["n_timesteps"] == resolve_phase(base[ENV], "self_interested")["n_timesteps"]
    for other in ("cooperative", "re_adapt"):
        assert resolve_phase(new[ENV], other) == resolve_phase(base[ENV], other)
    assert {env: new[env] for env in new if env != ENV} == {env: base[env] for env in base if env != ENV}
    # the text is the base's but for the phase's block, which names the study and the trial
    old_lines, new_lines = Path(BASE).read_text().splitlines(), out.read_text().splitlines()
    changed = [line for line in new_lines if line not in old_lines]
    assert changed[0].strip() == "# study s, trial 1 (objective 2.5)" and len(changed) == 1 + len(expected)
    assert [line for line in old_lines if line not in new_lines] == ["      n_epochs: 10"]


def test_the_table_lists_every_completed_trial_best_first(conf_from_trial, study, tmp_path) -> None:
    table = tmp_path / "out" / "trials.md"
    write(conf_from_trial, study, tmp_path / "conf.yml", "--table", str(table))
    with open(table.with_suffix(".csv")) as handle:
        rows = list(csv.DictReader(handle))
    assert [row["trial"] for row in rows] == ["1", "0"]  # the failed trial 2 is left out
    assert [float(row["objective"]) for row in rows] == [2.5, 1.0]
    assert [row["n_epochs"] for row in rows] == ["3", "5"] and rows[0]["batch_size"] == "512"
    text = table.read_text()
    assert text.startswith("Study s: every completed trial") and "| 1 | 2.5 |" in text


def test_a_table_must_be_markdown(conf_from_trial, study, tmp_path, capsys) -> None:
    with pytest.raises(SystemExit):
        write(conf_from_trial, study, tmp_path / "conf.yml", "--table", str(tmp_path / "trials.csv"))
    assert "--table must name a .md file" in capsys.readouterr().err


def test_a_chosen_trial(conf_from_trial, study, tmp_path) -> None:
    out = tmp_path / "conf.yml"
    write(conf_from_trial, study, out, "--trial-id", "0")
    assert resolve_phase(load_hyperparams_file(str(out))[ENV], "self_interested")["n_epochs"] == 5
    assert "# study s, trial 0 (objective 1)" in out.read_text()


@pytest.mark.parametrize(
    "extra, fragment",
    [
        (["--trial-id", "2"], "--trial-id must be a completed trial of 's': one of [0, 1]"),
        (["--study-name", "t"], "--study-name 't' is not in"),
        (["--env", "AdvComm/Warehouse-v0"], "--env AdvComm/Warehouse-v0 is not in"),
    ],
)
def test_bad_choices_are_refused_by_name(conf_from_trial, study, tmp_path, extra, fragment, capsys) -> None:
    argv = ["--storage", study, "--study-name", "s", "--env", ENV, "--phase", "self_interested"]
    with pytest.raises(SystemExit) as raised:
        conf_from_trial.main([*argv, "--out", str(tmp_path / "c.yml"), "--base", BASE, *extra])
    assert fragment in str(raised.value) + capsys.readouterr().err
    assert not (tmp_path / "c.yml").exists()


def test_a_missing_storage_is_refused(conf_from_trial, tmp_path) -> None:
    argv = ["--storage", str(tmp_path / "none.log"), "--study-name", "s", "--env", ENV, "--phase", "re_adapt"]
    with pytest.raises(SystemExit, match=r"--storage .* does not exist"):
        conf_from_trial.main([*argv, "--out", str(tmp_path / "c.yml"), "--base", BASE])


def test_a_postgresql_url_names_the_driver_as_zoo_train_does(conf_from_trial) -> None:
    from zoo.train import postgresql_url

    url = "postgresql://optuna@db.example:5432/optuna"
    assert conf_from_trial.open_storage(url) == postgresql_url(url)
    assert conf_from_trial.open_storage("sqlite:///study.db") == "sqlite:///study.db"
