"""The deadlines follow the period: 0.75 T torque wait, 0.9 T apply deadline, 0.5 T dynamics
budget, unless a value is given (which wins); what the role nodes use."""

import math

import pytest

from bus.model.config import ConfigError, Deadlines, RuntimeConfig, SimConfig
from bus.node import RoleNode
from bus.transports.inproc import InProcTransport
from bus.transports.transport import TransportConfig


@pytest.mark.parametrize("period", [0.001, 0.002, 0.005, 0.01])
def test_default_deadlines_are_fractions_of_the_period(period):
    d = RuntimeConfig().deadlines(period)
    assert d == Deadlines(
        torque_wait=pytest.approx(0.75 * period),
        apply_deadline=pytest.approx(0.9 * period),
        dynamics_budget=pytest.approx(0.5 * period),
    )
    assert d.torque_wait < d.apply_deadline < period  # a command can be in before the next sample


def test_an_explicit_deadline_wins_and_the_others_stay_fractions():
    d = RuntimeConfig(torque_wait=0.006).deadlines(0.01)
    assert d.torque_wait == 0.006
    assert d.apply_deadline == pytest.approx(0.009) and d.dynamics_budget == pytest.approx(0.005)
    d = RuntimeConfig(apply_deadline=0.001, dynamics_budget=0.0002).deadlines(0.002)
    assert (d.torque_wait, d.apply_deadline, d.dynamics_budget) == (pytest.approx(0.0015), 0.001, 0.0002)


@pytest.mark.parametrize("name", ["torque_wait", "apply_deadline", "dynamics_budget"])
@pytest.mark.parametrize("bad", [0.0, -0.001, math.inf, math.nan])
def test_a_deadline_that_is_not_a_finite_positive_time_is_refused(name, bad):
    with pytest.raises(ConfigError, match=name):
        RuntimeConfig(**{name: bad})


def test_a_role_node_resolves_its_deadlines_for_the_runs_period():
    config = TransportConfig(backend="inproc", hub="test-deadlines")
    with InProcTransport(config) as transport:
        node = RoleNode("joint1", transport, SimConfig(period=0.01), RuntimeConfig(clock="realtime"))
        assert node.deadlines == RuntimeConfig().deadlines(0.01)
        assert node.deadlines.torque_wait == pytest.approx(0.0075)
