"""The realtime warm start at the plant (plant_sim.node): the loop runs with the arm held at
q(0) until WARM_ON_TIME ticks in a row had all six commands applied on time (or WARM_MAX_S), then
names the start tick WARM_LEAD ahead in STATUS; the wire tick runs on, and wire tick s is the
trajectory's row 0. Driven through the node's handlers on an inproc bus with a fake clock:
nothing here depends on this host's timing."""

import json
import math

import fake_clock
import numpy as np
import pytest

from bus.model.config import RuntimeConfig, SimConfig
from bus.node import WARM_LEAD_S, WARM_MAX_S, State, warm_start_tick
from bus.transports.inproc import InProcTransport
from bus.transports.transport import TransportConfig
from bus.wire.control_plane import Control
from bus.wire.messages import KeySpace, MessageType, SampleMsg, decode, encode_command, encode_json
from plant_sim import node as plant_node
from plant_sim.node import PlantNode
from plant_sim.warm_start import WARM_ON_TIME, WarmStart

SIM = SimConfig()
PERIOD_NS = round(SIM.period * 1e9)
KEYS = KeySpace()
LEAD = round(WARM_LEAD_S / SIM.period)
Q0 = [0.1, -0.2, 0.3, 0.0, 0.5, -0.4]


@pytest.fixture
def plant(monkeypatch):
    clock = fake_clock.install(monkeypatch, plant_node)
    with InProcTransport(TransportConfig(backend="inproc", hub="test-plant-warm-start")) as transport:
        samples: list[SampleMsg] = []
        statuses: list[dict] = []
        starts: list = []
        transport.subscribe(KEYS.start, lambda key, payload: starts.append((key, payload)))
        transport.subscribe(KEYS.sample, lambda key, payload: samples.append(decode(payload)))
        transport.subscribe(
            KEYS.status("plant"), lambda key, payload: statuses.append(decode(payload).status.to_json())
        )
        node = PlantNode(transport, SIM, RuntimeConfig(clock="realtime"))
        node.on_configure(Control(command="configure", label="rt", n_ticks=400, q0=tuple(Q0)))
        node.on_activate(Control(command="activate"))
        node.state = State.ACTIVE
        clock.ns = node.t0_ns
        node.starts = starts
        yield node, clock, samples, statuses


def tick(node, clock, samples, on_time=range(6), late=(), tau=1.0):
    """Sample out on time; joints `on_time` answer 0.5 ms later, joints `late` after the apply
    deadline (0.9 T); then the clock on to the next sample."""
    node.on_timeout()
    k = samples[-1].header.k
    for when, joints in ((PERIOD_NS // 4, on_time), (PERIOD_NS * 19 // 20, late)):
        clock.ns = node.t0_ns + (node.k if not node.warming else node.warm.k) * PERIOD_NS + when
        for j in joints:
            node.handle(
                KEYS.command(j),
                encode_command(j, k, k * SIM.period, k * SIM.period, clock.ns, tau, 0),
                clock.ns,
            )
    clock.ns = node.t0_ns + (node.k + 1 if not node.warming else node.warm.k + 1) * PERIOD_NS


def test_the_warm_start_ends_on_warm_on_time_ticks_in_a_row_and_names_the_start_tick(plant):
    node, clock, samples, statuses = plant
    for _ in range(30):
        tick(node, clock, samples)
    tick(node, clock, samples, on_time=[0, 1, 3, 4, 5], late=[2])  # joint 3 late: the row restarts
    for _ in range(WARM_ON_TIME):
        tick(node, clock, samples)
    assert node.warm.status is None  # the last one's commands are judged at the next sample
    tick(node, clock, samples)
    warm = node.warm.status
    assert warm is not None and warm["ended_by"] == "on_time" and warm["on_time_in_a_row"] == WARM_ON_TIME
    start = 31 + WARM_ON_TIME + LEAD
    assert warm["start_tick"] == start and warm["seconds"] == pytest.approx(start * SIM.period)
    assert any(s.get("warm_start", {}).get("start_tick") == start for s in statuses)  # said at once
    assert [warm_start_tick(key, decode(payload), KEYS) for key, payload in node.starts] == [start]  # once
    while node.warming:  # the lead: held ticks still (its last call publishes row 0, wire s)
        tick(node, clock, samples, tau=5.0)
    # every held sample read q(0) (no physics ran, although the commands asked 5 N·m)
    held = np.array([s.q_meas for s in samples[:start]])
    assert np.abs(held - np.array(Q0)).max() < 1e-3
    assert [s.header.k for s in samples] == list(range(start + 1))  # the wire tick ran on
    assert node.k == 0 and node.base == start  # wire tick s is row 0 ...
    assert samples[-1].header.sample_time == pytest.approx(start * SIM.period)
    tick(node, clock, samples, tau=0.05)
    assert node.rec["tau"][0].tolist() == node.plant.clamp(np.full(6, 5.0)).tolist()  # ... its commands
    assert node.k == 1 and samples[-1].header.k == start + 1
    assert node.rec["tau"][1].tolist() == [0.05] * 6
    assert node.counters["late_commands"] == 0 and node.counters["warm_start_commands"] == 6 * start
    assert node.counters["watchdog_trips"] == 0


def test_without_on_time_ticks_the_warm_start_ends_at_its_limit(plant):
    node, clock, samples, _ = plant
    while node.warm.status is None:
        tick(node, clock, samples, on_time=[], late=range(6))  # every command late
    assert node.warm.status["ended_by"] == "limit" and node.warm.status["on_time_in_a_row"] == 0
    assert node.warm.status["start_tick"] == round(WARM_MAX_S / SIM.period) + LEAD
    assert node.counters["watchdog_trips"] == 0 and not node.plant.braked.any()  # not armed yet


def test_a_safe_stop_during_the_warm_start_is_complete_at_once(plant):
    node, clock, samples, statuses = plant
    for _ in range(10):
        tick(node, clock, samples)
    stop = encode_json(MessageType.CONTROL, {"command": "safe_stop", "reason": "test", "nodes": ["plant"]}, 0)
    node.handle(KEYS.control, stop, clock.ns)
    assert node.done and node.plant.braked.all() and not node.warming
    st = node.stop_status
    assert st["complete_tick"] == 0 and st["brake_cause"] == ["warm_start"] * 6 and "warm start" in st["note"]
    assert json.loads(json.dumps(statuses[-1]))["safe_stop"]["complete_tick"] == 0


def test_the_warm_start_core_names_the_start_tick_once_and_ends_there():
    """plant_sim.warm_start.WarmStart on its own: ticks and commands in, the start tick out."""
    warm, deadline = WarmStart(SIM.period), 0.9 * SIM.period
    for k in range(WARM_ON_TIME):
        warm.published(k * PERIOD_NS)
        warm.command(5, 5, k, 1.0, k * PERIOD_NS + deadline * 1e9 + 1, deadline)  # late: not on time
        for j in range(6):
            warm.command(j, j, k, math.nan if j == 0 and k == 0 else 1.0, k * PERIOD_NS + 1000, deadline)
        assert not warm.close() and warm.status is None
    warm.published(WARM_ON_TIME * PERIOD_NS)
    for j in range(6):
        warm.command(j, j, WARM_ON_TIME, 1.0, WARM_ON_TIME * PERIOD_NS + 1000, deadline)
    assert warm.close() and warm.start_tick == WARM_ON_TIME + 1 + LEAD  # tick 0's NaN: not on time
    assert warm.status == {
        "start_tick": WARM_ON_TIME + 1 + LEAD,
        "seconds": round((WARM_ON_TIME + 1 + LEAD) * SIM.period, 6),
        "ended_by": "on_time",
        "on_time_in_a_row": WARM_ON_TIME,
    }
    while not warm.over:
        warm.published(0)
        assert not warm.close()  # named once
    assert warm.k == warm.start_tick
