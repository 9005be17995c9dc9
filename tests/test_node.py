"""The node lifecycle as a table, tested exhaustively, over the in-process transport."""

import threading
import time

import pytest

from bus.node import TRANSITIONS, Node, State
from bus.transports.transport import TransportConfig, open_transport
from bus.wire.messages import KeySpace, MessageType, decode, encode_command, encode_json

COMMANDS = ("configure", "activate", "deactivate", "cleanup", "shutdown")
#: what a command must carry besides its name (bus.wire.control_plane.CONTROL_NEEDS)
NEEDS = {"configure": {"label": "r", "scheme": "CT3", "n_ticks": 10, "q0": [0.0] * 6, "segments": [1] * 6}}


class Probe(Node):
    def __init__(self, transport):
        super().__init__("joint1", transport)
        self.calls = []
        self.messages = []

    def on_message(self, key, msg, recv_ns):
        self.messages.append(msg)

    def on_configure(self, body):
        self.calls.append("configure")

    def on_activate(self, body):
        self.calls.append("activate")

    def on_deactivate(self, body):
        self.calls.append("deactivate")

    def on_cleanup(self, body):
        self.calls.append("cleanup")

    def on_shutdown(self, body):
        self.calls.append("shutdown")


@pytest.fixture
def bus():
    with open_transport(TransportConfig(backend="inproc", hub=f"test-node-{time.monotonic_ns()}")) as t:
        yield t


def statuses(bus):
    got = []
    bus.subscribe("ddarm/status/*", lambda k, p: got.append(decode(p).status.to_json()))
    return got


@pytest.mark.parametrize("state", list(State))
@pytest.mark.parametrize("command", COMMANDS)
def test_every_state_and_command(bus, state, command):
    node = Probe(bus)
    seen = statuses(bus)
    node.state = state
    ctl = bus.publisher(KeySpace().control)
    ctl.put(
        encode_json(MessageType.CONTROL, {"command": command, "run_index": 3, **NEEDS.get(command, {})}, 0)
    )
    expected = TRANSITIONS.get((state, command))
    if state == State.FINALIZED:  # a finalized node handles nothing more
        assert node.state == State.FINALIZED and node.calls == [] and seen == []
    elif expected is None:
        assert node.state == state and node.calls == []
        assert seen[-1]["ack"] == command and "refused" in seen[-1]
    else:
        assert node.state == expected and node.calls == [command]
        assert seen[-1]["ack"] == command and seen[-1]["run"] == 3 and seen[-1]["state"] == expected.value


def test_control_for_other_nodes_is_ignored(bus):
    node = Probe(bus)
    bus.publisher(KeySpace().control).put(
        encode_json(MessageType.CONTROL, {"command": "configure", "nodes": ["plant"]}, 0)
    )
    assert node.state == State.UNCONFIGURED and node.calls == []


def test_a_message_of_another_protocol_version_is_dropped_and_counted_the_node_lives_on(bus):
    """A stray peer speaking another version must not stop a node (a fuzzed bus carries such
    messages too): dropped, counted in `wrong_version` (STATUS counters), state unchanged."""
    node = Probe(bus)
    payload = bytearray(encode_command(0, 1, 0.0, 0.0, 0, 1.0, 0))
    payload[0] += 1
    node.listen("x/cmd")
    before = node.state
    bus.publisher("x/cmd").put(bytes(payload))
    assert node.state == before and node.counters["wrong_version"] == 1


def test_malformed_message_is_counted_and_dropped(bus):
    node = Probe(bus)
    node.listen("x/cmd")
    bus.publisher("x/cmd").put(b"\x01garbage")
    assert node.counters["malformed"] == 1 and node.messages == [] and node.state == State.UNCONFIGURED


def test_serve_heartbeats_and_stops_on_shutdown(bus):
    node = Probe(bus)
    node.heartbeat_period = 0.01
    seen = statuses(bus)
    thread = threading.Thread(target=node.serve)
    thread.start()
    end = time.monotonic() + 10  # 3 heartbeats take 30 ms; a loaded host may take longer
    while time.monotonic() < end and len([s for s in seen if "ack" not in s]) < 3:
        time.sleep(0.01)
    assert len([s for s in seen if "ack" not in s]) >= 3  # heartbeats while serving
    bus.publisher(KeySpace().control).put(encode_json(MessageType.CONTROL, {"command": "shutdown"}, 0))
    thread.join(timeout=5)
    assert not thread.is_alive() and node.state == State.FINALIZED


def test_a_role_that_never_heard_its_supervisor_is_an_orphan_after_the_orphan_timeout(bus):
    """The supervisor killed before its first heartbeat reached a role: its silence counts from
    the role's start, so the role stops by itself (FINALIZED, counted); a role that heard a
    STATUS of the supervisor meanwhile counts from that STATUS."""
    from bus.model.config import RuntimeConfig, SimConfig
    from bus.node import RoleNode

    keys = KeySpace()
    alone = TransportConfig(backend="inproc", hub=f"test-node-alone-{time.monotonic_ns()}")
    with open_transport(alone) as other_bus:  # where no supervisor speaks
        never = RoleNode("joint1", other_bus, SimConfig(), RuntimeConfig())
        heard = RoleNode("joint2", bus, SimConfig(), RuntimeConfig())
        never.orphan_timeout = heard.orphan_timeout = 0.2
        never.check_orphaned()
        assert never.state == State.UNCONFIGURED  # not silent long enough yet
        time.sleep(0.15)
        bus.publisher(keys.status("supervisor")).put(
            encode_json(MessageType.STATUS, {"node": "supervisor"}, 0)
        )
        time.sleep(0.1)
        never.check_orphaned()
        heard.check_orphaned()
        assert never.state == State.FINALIZED and never.counters["orphaned"] == 1
        assert heard.state == State.UNCONFIGURED and "orphaned" not in heard.counters


def test_the_transports_counters_go_into_telemetry_by_link():
    """transport_meta: a plain transport adds nothing; fault, CAN and same-host counters are
    named by link (CAN: its integer counters only)."""
    from bus.node import transport_meta

    class Counting:
        def fault_stats(self):
            return {"fieldbus": {"dropped": 3}}

        def can_stats(self):
            return {"wiring": {"frames": 7, "bus_state": "active"}}

        def mq_stats(self):
            return {"wiring": {"drops": {"plant": 2, "joint1": 1}}}

    assert transport_meta(object()) == {}
    assert transport_meta(Counting()) == {
        "fault_fieldbus_dropped": 3,
        "can_wiring_frames": 7,
        "mq_wiring_drops": 3,
    }


@pytest.mark.parametrize("mode", ["default", "freeze", "disable"])
def test_the_collector_is_held_off_only_in_the_modes_that_ask_for_it(mode):
    import gc

    from bus.node import hold_gc, release_gc

    assert gc.isenabled()
    try:
        hold_gc(mode)
        assert gc.isenabled() == (mode == "default")
    finally:
        release_gc(mode)
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_the_heartbeat_beats_at_the_period_set_after_construction_until_stopped(bus):
    node = Probe(bus)
    seen = statuses(bus)
    node.heartbeat_period = 0.01  # as a role sets it, after Node's construction
    node._heartbeat.start()
    end = time.monotonic() + 10  # 2 beats take 20 ms; a loaded host may take longer
    while time.monotonic() < end and len(seen) < 2:
        time.sleep(0.01)
    node._heartbeat.stop(join=True)
    assert len(seen) >= 2 and not node._heartbeat.is_alive()
    beats = len(seen)
    time.sleep(0.05)
    assert len(seen) == beats  # none after stop


class DrainingProbe(Probe):
    """A Probe whose serve loop takes up to 5 more messages after one (the plant's setting)."""

    drain_inbox = 5

    def __init__(self, transport):
        super().__init__(transport)
        self.deadlines = 0

    def next_timeout(self):
        self.deadlines += 1
        return 0.01


@pytest.mark.parametrize("drain", [5, 0])
def test_a_burst_in_the_inbox_is_taken_whole_before_the_deadline_is_computed_again(bus, drain):
    node = DrainingProbe(bus)
    node.drain_inbox = drain
    node.state = State.ACTIVE
    inbox = [encode_command(j % 6, 1, 0.002, 0.002, 0, 0.1, 0) for j in range(7)]
    waits = []

    def receive_one(timeout):  # an inbox as the mq transport's: one message a call, in this thread
        waits.append(timeout)
        if inbox:
            node._deliver("ddarm/wiring/command/1", inbox.pop(0))
            return True
        if timeout > 0:  # the burst is in and handled: end the loop
            node.state = State.FINALIZED
        return False

    node._serve_inbox(receive_one, lambda: None)
    assert len(node.messages) == 7  # every message handled, in order, either way
    if drain:  # a wait, the five others of the burst without one, a wait for the seventh, a look
        assert waits == [0.01, 0.0, 0.0, 0.0, 0.0, 0.0, 0.01, 0.0, 0.01]
        assert node.deadlines == 3
    else:
        assert waits == [0.01] * 8 and node.deadlines == 8
