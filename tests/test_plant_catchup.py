"""Realtime: samples the plant publishes late to catch up after a stall of its own host do not
count toward an axis's amplifier watchdog (the joints could not answer them in time either);
on-time samples without a command still do. Driven through the node's handlers on an inproc
bus with a fake clock: nothing here depends on this host's timing."""

import fake_clock
import numpy as np
import pytest

from bus.model.config import RuntimeConfig, SimConfig
from bus.node import State
from bus.transports.inproc import InProcTransport
from bus.transports.transport import TransportConfig
from bus.wire.control_plane import Control
from bus.wire.messages import KeySpace, SampleMsg, decode, encode_command
from plant_sim import node as plant_node
from plant_sim.node import PlantNode

SIM = SimConfig()
PERIOD_NS = round(SIM.period * 1e9)
KEYS = KeySpace()
M = SIM.safety.watchdog_ticks


@pytest.fixture
def plant(monkeypatch):
    clock = fake_clock.install(monkeypatch, plant_node)
    with InProcTransport(TransportConfig(backend="inproc", hub="test-plant-catchup")) as transport:
        samples: list[SampleMsg] = []
        transport.subscribe(KEYS.sample, lambda key, payload: samples.append(decode(payload)))
        node = PlantNode(transport, SIM, RuntimeConfig(clock="realtime"))
        node.on_configure(Control(command="configure", label="rt", n_ticks=400, q0=(0.0,) * 6))
        node.on_activate(Control(command="activate"))
        node.state = State.ACTIVE
        clock.ns = node.t0_ns
        while node.warming:  # the warm start first (tests/test_plant_warm_start.py); its last
            on_time_tick(node, clock, samples)  # call publishes and answers row 0
        assert node.k == 0 and node.sample_out
        yield node, clock, samples


def answer(node, clock, sample: SampleMsg, joints=range(6)):
    k = sample.header.k
    for j in joints:
        payload = encode_command(j, k, k * SIM.period, k * SIM.period, clock.ns, 0.0, 0)  # wire tick k
        node.handle(KEYS.command(j), payload, clock.ns)


def on_time_tick(node, clock, samples, joints=range(6)):
    """The sample on time, the joints' commands 0.5 ms later, then the clock on to the next."""
    node.on_timeout()
    due = clock.ns
    clock.ns = due + PERIOD_NS // 4
    answer(node, clock, samples[-1], joints)
    clock.ns = due + PERIOD_NS


def test_catch_up_samples_after_a_host_stall_do_not_trip_the_amplifier_watchdog(plant):
    node, clock, samples = plant
    for _ in range(20):
        on_time_tick(node, clock, samples)
    clock.ns += 30 * PERIOD_NS  # the host stalls for 60 ms: 30 samples are overdue
    for _ in range(31):  # the plant catches up, one sample per call, back to back
        node.on_timeout()
    assert node.counters["overruns"] >= 30
    answer(node, clock, samples[-1])  # the joints, woken too, answer the newest sample
    clock.ns = node.t0_ns + node.k * PERIOD_NS  # (t0 of row 0, after the warm start)
    for _ in range(20):
        on_time_tick(node, clock, samples)
    assert node.counters["watchdog_trips"] == 0 and not node.plant.braked.any()


def test_on_time_samples_without_a_command_still_trip_the_watchdog(plant):
    node, clock, samples = plant
    for _ in range(20):
        on_time_tick(node, clock, samples)
    for _ in range(M + 2):  # joint 3 goes silent for M + 2 on-time samples
        on_time_tick(node, clock, samples, joints=[0, 1, 3, 4, 5])
    assert node.plant.braked.tolist() == [False, False, True, False, False, False]
    assert node.counters["watchdog_trips"] == 1 and node.counters["overruns"] == 0
    assert int(node.watchdog.trips["3"]) == 21 + M  # its newest command was of row 20


def test_a_stall_does_not_hide_a_silent_axis_for_long(plant):
    node, clock, samples = plant
    for _ in range(20):
        on_time_tick(node, clock, samples)
    clock.ns += 30 * PERIOD_NS
    for _ in range(31):
        node.on_timeout()
    clock.ns = node.t0_ns + node.k * PERIOD_NS  # (t0 of row 0, after the warm start)
    for _ in range(M + 2):  # after the stall joint 3 stays silent: its on-time samples count
        on_time_tick(node, clock, samples, joints=[0, 1, 3, 4, 5])
    assert node.plant.braked.tolist() == [False, False, True, False, False, False]
    assert np.count_nonzero(node.plant.braked) == 1


def test_a_safe_stop_in_error_engages_every_brake_at_once(plant):
    """The plant's loop failed (ERROR): a safe stop still holds the arm, with the brakes."""
    node, clock, samples = plant
    for _ in range(5):
        on_time_tick(node, clock, samples)
    node.fail("a stand-in failure")
    node.on_command("safe_stop", Control(command="safe_stop", reason="test"))
    assert node.plant.braked.all() and node.done
    assert node.stop_status["complete_tick"] == node.k and "ERROR" in node.stop_status["note"]
