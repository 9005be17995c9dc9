"""Realtime: a joint's misses-in-a-row stop counts only once the joint is warm (50 torques on
time in a row, or 2 s after its first sample); its misses before that are counted apart. Driven
through the node's own handlers on an inproc bus, with a fake clock: no timing of this host."""

import fake_clock
import numpy as np
import pytest

from bus.model.config import RuntimeConfig, SimConfig
from bus.model.segments import Segment
from bus.transports.inproc import InProcTransport
from bus.transports.transport import TransportConfig
from bus.wire import messages as m
from joint_controllers import loop as joint_loop
from joint_controllers.misses import WARM_MAX_S, WARM_ON_TIME
from joint_controllers.node import JointNode

SIM = SimConfig(period=0.01)
KEYS = m.KeySpace()
N_TICKS = 400


@pytest.fixture
def joint(monkeypatch):
    clock = fake_clock.install(monkeypatch, joint_loop)
    with InProcTransport(TransportConfig(backend="inproc", hub="test-joint-warmup")) as transport:
        node = JointNode(0, transport, SIM, RuntimeConfig(clock="realtime", max_consecutive_misses=5))
        control = {
            "label": "00-CT3",
            "scheme": "CT3",
            "n_ticks": N_TICKS,
            "q0": [0.0] * 6,
            "segments": [1] * 6,
        }
        node.handle("c", m.encode_json(m.MessageType.CONTROL, {"command": "configure", **control}, 0), 0)
        seg = Segment(0, 0.0, 10.0, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0))
        node.handle("s", m.encode_segment(seg, 0, 1, 0), 0)
        node.handle("c", m.encode_json(m.MessageType.CONTROL, {"command": "activate"}, 0), 0)
        assert node.state == "active"
        yield node, clock, transport


@pytest.fixture
def started(joint):
    """The joint after a warm start that named wire tick 0 (tests of the row's own warm-up)."""
    node, clock, _ = joint
    start_at(node, 0)
    return node, clock


def start_at(node, tick):
    """The plant's message naming the warm start's start tick (on `start`)."""
    body = {"node": "plant", "state": "active", "warm_start": {"start_tick": tick}}
    node.handle(KEYS.start, m.encode_json(m.MessageType.STATUS, body, 0), 0)


def sample(node, clock, k):
    node.handle(
        "x",
        m.encode_sample(k, k * SIM.period, k * SIM.period, clock.ns, [0] * 6, [0.0] * 6, [np.nan] * 6),
        clock.ns,
    )


def tick(node, clock, k, on_time: bool):
    """Sample k; then τ(k) 1 ms later (on time), or the 7.5 ms torque wait running out."""
    sample(node, clock, k)
    if on_time:
        clock.ns += 1_000_000
        node.handle("t", m.encode_torque(k, k * SIM.period, k * SIM.period, clock.ns, [0.1] * 6, 0), clock.ns)
        clock.ns += 9_000_000
    else:
        clock.ns += round(node.deadlines.torque_wait * 1e9) + 1000
        node.on_timeout()
        clock.ns += 10_000_000 - round(node.deadlines.torque_wait * 1e9) - 1000


def test_a_cold_start_misses_many_in_a_row_without_a_stop_then_the_row_counts(started):
    node, clock = started
    for k in range(20):  # cold: 20 misses in a row, 4 × the stop's N = 5
        tick(node, clock, k, on_time=False)
    assert node.counters["deadline_misses"] == node.counters["warmup_misses"] == 20
    assert node.fault is None and not node.misses.warm
    for k in range(20, 20 + WARM_ON_TIME):  # 50 on time: warm
        assert not node.misses.warm
        tick(node, clock, k, on_time=True)
    assert node.misses.warm
    k0 = 20 + WARM_ON_TIME
    for k in range(k0, k0 + 5):  # now 5 misses in a row stop the arm
        tick(node, clock, k, on_time=False)
    assert node.counters["warmup_misses"] == 20 and node.counters["deadline_misses"] == 25
    assert node.fault is not None and node.fault["kind"] == "deadline_misses"
    assert node.fault["tick"] == k0 + 4 and node.fault["consecutive"] == 5


def test_a_joint_never_on_time_is_warm_after_two_seconds_and_then_stops(started):
    node, clock = started
    ticks_cold = round(WARM_MAX_S / SIM.period)  # 200 ticks of 10 ms
    for k in range(ticks_cold):
        tick(node, clock, k, on_time=False)
        assert node.fault is None, k
    for k in range(ticks_cold, ticks_cold + 5):
        tick(node, clock, k, on_time=False)
    assert node.misses.warm and node.fault is not None and node.fault["kind"] == "deadline_misses"
    assert node.counters["warmup_misses"] >= ticks_cold - 1


def test_misses_on_samples_the_plant_published_overdue_do_not_add_to_the_row(started):
    """A stall of the host freezes every process for 30 periods; the plant then publishes the
    overdue samples back to back and no τ makes its deadline: those misses are the host's
    (stall_misses), not a reason to stop. Misses on samples out on time still stop the arm."""
    node, clock = started
    for k in range(WARM_ON_TIME):
        tick(node, clock, k, on_time=True)
    assert node.misses.warm
    k = WARM_ON_TIME
    clock.ns += 30 * 10_000_000  # the host stalls for 30 periods
    for k in range(WARM_ON_TIME, WARM_ON_TIME + 30):  # the catch-up: 30 samples 0.1 ms apart
        sample(node, clock, k)
        clock.ns += 100_000
    assert node.fault is None
    assert node.counters["deadline_misses"] == node.counters["stall_misses"] == 29
    k0 = WARM_ON_TIME + 30  # back on schedule (t0 + k·T) with the next sample
    clock.ns = node.schedule.t0_ns + k0 * 10_000_000
    for k in range(k0, k0 + 5):
        tick(node, clock, k, on_time=False)
    assert node.fault is not None and node.fault["kind"] == "deadline_misses"
    assert node.fault["tick"] == k0 + 4 and node.counters["stall_misses"] == 30


def test_lockstep_is_warm_from_the_first_tick(monkeypatch):
    with InProcTransport(TransportConfig(backend="inproc", hub="test-joint-warmup-ls")) as transport:
        node = JointNode(0, transport, SIM, RuntimeConfig(clock="lockstep"))
        assert node.misses.warm


def test_warm_start_samples_run_a_position_hold_unrecorded_until_the_start_tick(joint):
    """Before the plant names the start tick s, samples are warm-start ticks: state and command
    go out with the sample's wire tick (τ, or the fallback at the deadline), nothing is recorded;
    from wire tick s on, wire tick K is row K − s."""
    node, clock, transport = joint
    commands, states = [], []
    transport.subscribe(KEYS.command(0), lambda key, payload: commands.append(m.decode(payload)))
    transport.subscribe(KEYS.joint_state(0), lambda key, payload: states.append(m.decode(payload)))
    for k in range(30):
        tick(node, clock, k, on_time=k % 3 != 0)  # every third τ misses its deadline
    assert [c.header.k for c in commands] == list(range(30)) == [s.header.k for s in states]
    assert node.counters["warm_start_samples"] == 30 and node.counters["warm_start_misses"] == 10
    assert node.counters["deadline_misses"] == 0 and node.counters["samples"] == 0
    assert np.isnan(node.rec["q"]).all()  # nothing recorded
    start_at(node, 40)
    for k in range(30, 45):
        tick(node, clock, k, on_time=True)
    assert node.warm_start.base == 40 and node.fault is None
    assert node.counters["warm_start_samples"] == 40 and node.counters["samples"] == 5
    assert np.isfinite(node.rec["q"][:5]).all() and np.isnan(node.rec["q"][5:]).all()
    assert [c.header.k for c in commands][-5:] == list(range(40, 45))  # wire ticks on the wire
    assert node.rec["tau"][:5].tolist() == [0.1] * 5


def test_a_start_tick_named_after_its_sample_was_handled_is_a_fault(joint):
    node, clock, _ = joint
    for k in range(12):
        tick(node, clock, k, on_time=True)
    start_at(node, 10)  # sample 10 went by as a warm-start tick: too late to start on it
    assert node.fault is not None and node.fault["kind"] == "warm_start_late"
    assert node.fault["start_tick"] == 10 and node.fault["handled_tick"] == 11


def test_a_warm_start_past_the_latest_start_tick_with_no_name_is_a_fault(joint):
    """The plant names the start by bus.node.latest_start_tick at the latest; a joint that
    samples that tick still without the name (lost, or seconds late on an overloaded link) stops
    the run instead of holding the arm through it."""
    from bus.node import latest_start_tick

    node, clock, _ = joint
    latest = latest_start_tick(SIM.period)  # 200 + 10 ticks at 10 ms
    for k in range(latest):
        tick(node, clock, k, on_time=True)
    assert node.fault is None
    tick(node, clock, latest, on_time=True)
    assert node.fault is not None and node.fault["kind"] == "warm_start_unnamed"
    assert node.fault["handled_tick"] == latest and node.counters["samples"] == 0
