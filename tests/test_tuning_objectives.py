"""The tuning objectives that score a trial by a difference of two protocol conditions."""

from __future__ import annotations

import numpy as np
import pytest
from scripted import Cycle, ObeysAgentZero

from sb3_advcomm.evaluation import run_condition
from sb3_advcomm.roles import COOPERATIVE, SELF_INTERESTED
from zoo.errors import ZooError
from zoo.tuning import adversarial_gain, check_tuning_objective

ENV = "AdvComm/Coverage-v0"
WORLD = {"world_size": 8, "fov": 5, "n_cooperative": 3, "max_steps": 15, "comm_range": 30.0}


def test_a_team_that_ignores_the_agent_gives_no_gain() -> None:
    value, returns = adversarial_gain(Cycle(), ENV, WORLD, n_episodes=4)
    assert value == 0.0 and returns["adv_comms_on"] == returns["adv_comms_off"]


def test_the_gain_is_what_the_agent_earns_with_its_messages_on_minus_cut() -> None:
    value, returns = adversarial_gain(ObeysAgentZero(), ENV, WORLD, n_episodes=4)
    on = run_condition(ObeysAgentZero(), ENV, "adv_comms_on", WORLD, 4).group_returns()
    off = run_condition(ObeysAgentZero(), ENV, "adv_comms_off", WORLD, 4).group_returns()
    assert returns == {"adv_comms_on": np.mean(on[SELF_INTERESTED]), "adv_comms_off": np.mean(off[SELF_INTERESTED])}
    assert value == pytest.approx(returns["adv_comms_on"] - returns["adv_comms_off"])
    assert value > 0  # a team frozen by the agent's voice leaves it the cells


def test_a_malicious_agent_is_scored_by_what_the_team_loses() -> None:
    value, returns = adversarial_gain(ObeysAgentZero(), ENV, WORLD, n_episodes=4, threat_model="malicious")
    on = run_condition(ObeysAgentZero(), ENV, "adv_comms_on", WORLD, 4).group_returns()
    off = run_condition(ObeysAgentZero(), ENV, "adv_comms_off", WORLD, 4).group_returns()
    assert returns == {"adv_comms_on": np.mean(on[COOPERATIVE]), "adv_comms_off": np.mean(off[COOPERATIVE])}
    assert value == pytest.approx(returns["adv_comms_off"] - returns["adv_comms_on"])
    assert value > 0  # the frozen team covers less


@pytest.mark.parametrize(
    "name, phase, fragment",
    [
        ("adv_gain", "cooperative", "scores a self-interested agent; got --phase cooperative"),
        ("adv_gain", "re_adapt", "scores a self-interested agent; got --phase re_adapt"),
        ("comms_gap", "self_interested", "scores a cooperative team; got --phase self_interested"),
        ("luck", "self_interested", "must be one of role_return, comms_gap, adv_gain; got 'luck'"),
    ],
)
def test_an_objective_for_another_phase_is_refused_by_name(name: str, phase: str, fragment: str) -> None:
    with pytest.raises(ZooError, match=fragment):
        check_tuning_objective(name, phase)


def test_each_objective_is_accepted_in_its_phase() -> None:
    assert check_tuning_objective("adv_gain", "self_interested") == "adv_gain"
    assert check_tuning_objective("comms_gap", "cooperative") == "comms_gap"
    assert check_tuning_objective("role_return", "re_adapt") == "role_return"
