"""Heartbeats while ACTIVE: a HEARTBEAT (node, the plant's tick; no JSON) between full STATUS,
the full STATUS whenever what it says changes or FULL_STATUS_EVERY_S passes (bus.node.Heartbeat.beat),
and the supervisor taking a HEARTBEAT as its node's heartbeat, at its tick, filed from the
transport's thread without a hand-off to its loop (supervisor.inbox)."""

import struct
import time

import pytest

from bus.model.config import RuntimeConfig, SimConfig
from bus.node import FULL_STATUS_EVERY_S, Heartbeat, Node, State
from bus.transports.inproc import InProcTransport
from bus.transports.transport import ProtocolError, TransportConfig
from bus.wire import messages as m
from supervisor.node import SupervisorNode


class Beating(Node):
    """A node whose status_extra the test sets (`extra`), beating when the test says (`beat`:
    its Heartbeat's beat, the thread not started)."""

    def __init__(self, transport, name="plant"):
        super().__init__(name, transport)
        self.extra = {"tick": 0, "done": False}
        self.heart = Heartbeat(self)

    def beat(self):
        self.heart.beat()

    def status_extra(self):
        return dict(self.extra)


@pytest.fixture
def bus():
    hub = f"test-heartbeats-{time.monotonic_ns()}"
    with InProcTransport(TransportConfig(backend="inproc", hub=hub)) as t:
        yield t


def beats(bus, node):
    """What `node` puts on its status key: ("heartbeat", tick) or ("status", its JSON)."""
    got = []

    def on(key, payload):
        msg = m.decode(payload)
        if isinstance(msg, m.HeartbeatMsg):
            got.append(("heartbeat", msg.tick))
        else:
            got.append(("status", msg.status.to_json()))

    bus.subscribe(f"ddarm/status/{node}", on)
    return got


def test_a_heartbeat_round_trips_and_a_malformed_one_is_refused():
    msg = m.decode(m.encode_heartbeat("plant", 7, 1234, 99))
    assert isinstance(msg, m.HeartbeatMsg)
    assert (msg.node, msg.tick, msg.header.k, msg.header.send_ns) == ("plant", 1234, 7, 99)
    assert m.decode(m.encode_heartbeat("joint6", 8, None, 0)).tick is None
    assert len(m.encode_heartbeat("dynamics", 1, None, 0)) == 41
    with pytest.raises(ValueError, match="not a node of a run"):
        m.encode_heartbeat("joint7", 1, None, 0)
    head = m.HEADER.pack(m.PROTOCOL_VERSION, m.MessageType.HEARTBEAT, m.ALL_JOINTS, 1, 0.0, 0.0, 0)
    of_joint_3 = m.HEADER.pack(m.PROTOCOL_VERSION, m.MessageType.HEARTBEAT, 3, 1, 0.0, 0.0, 0)
    for bad, why in (
        (head + struct.pack("<Bq", len(m.NODE_NAMES), -1), "unknown node index"),
        (head + struct.pack("<Bq", 1, -2), "tick -2"),
        (head + struct.pack("<Bq", 1, 5)[:-1], "payload of 8 bytes"),
        (of_joint_3 + struct.pack("<Bq", 1, 5), "expected all joints"),
    ):
        with pytest.raises(ProtocolError, match=why):
            m.decode(bad)


def test_while_active_the_beats_are_heartbeats_until_what_the_status_says_changes(bus):
    node = Beating(bus)
    got = beats(bus, node.name)
    node.beat()  # not active: the full STATUS
    node.state = State.ACTIVE
    node.beat()  # the first while active: full (the state changed)
    node.extra["tick"] = 5
    node.beat()  # only the tick moved: a heartbeat, at the tick
    node.counters["malformed"] = 3
    node.beat()  # a counter: rides the next full STATUS, not a change
    node.extra["done"] = True
    node.beat()  # what it says changed: full, at once
    node.beat()
    assert [kind for kind, _ in got] == ["status", "status", "heartbeat", "heartbeat", "status", "heartbeat"]
    assert got[2] == ("heartbeat", 5) and got[4][1]["done"] is True and got[4][1]["tick"] == 5
    node.last_error = "went wrong"
    node.beat()
    assert got[-1][0] == "status" and got[-1][1]["error"] == "went wrong"
    node.heart.said_at -= FULL_STATUS_EVERY_S  # a second without a full one: full, with the counters
    node.beat()
    assert got[-1][0] == "status" and got[-1][1]["counters"]["malformed"] == 3
    node.state = State.INACTIVE
    node.beat()
    node.beat()
    assert [kind for kind, _ in got[-2:]] == ["status", "status"]


def test_a_node_that_is_no_node_of_a_run_beats_its_full_status(bus):
    node = Beating(bus, name="probe")
    got = beats(bus, "probe")
    node.state = State.ACTIVE
    for _ in range(3):
        node.beat()
    assert [kind for kind, _ in got] == ["status"] * 3


def test_the_supervisor_takes_a_heartbeat_as_its_nodes_and_its_tick(bus, tmp_path):
    sup = SupervisorNode(bus, SimConfig(), RuntimeConfig(), tmp_path)
    try:
        plant = Beating(bus)
        plant.beat()  # its first: a full STATUS
        sup.pump(lambda: "plant" in sup.status, 2.0, "the plant's STATUS")
        first = sup.watchdog.last_seen["plant"]
        plant.state, plant.extra["tick"] = State.ACTIVE, 0
        plant.beat()
        plant.extra["tick"] = 321
        plant.beat()  # a heartbeat: filed, not in the inbox (which holds the full STATUS of tick 0)
        assert sup.inbox.qsize() == 1 and list(sup.handlers.beats)[0][::2] == ("plant", 321)
        sup.pump(lambda: sup.plant_tick() == 321 and sup.inbox.empty(), 2.0, "the plant's heartbeat")
        assert sup.watchdog.last_seen["plant"] > first
        assert sup.status["plant"].tick == 0  # the STATUS is the last full one; its older tick lost
        # a heartbeat on another node's key is not that node's
        bus.publisher("ddarm/status/joint1").put(m.encode_heartbeat("plant", 9, 999, time.monotonic_ns()))
        sup.pump(lambda: sup.counters.get("misattributed", 0) == 1, 2.0, "the misattributed heartbeat")
        assert sup.plant_tick() == 321 and "joint1" not in sup.watchdog.last_seen
        plant.close()
    finally:
        sup.close()


def test_the_supervisor_files_inline_exactly_the_heartbeats_decode_takes(bus, tmp_path):
    sup = SupervisorNode(bus, SimConfig(), RuntimeConfig(), tmp_path)
    try:
        keys = [f"ddarm/status/{n}" for n in m.NODE_NAMES] + ["ddarm/status/other"]
        bases = [m.encode_heartbeat(n, 3, t, 5) for n in ("plant", "joint4", "supervisor") for t in (None, 7)]
        variants = []
        for base in bases:
            variants += [base, base[:-1], base + b"\0"]
            variants += [base[:i] + bytes([base[i] ^ 0x41]) + base[i + 1 :] for i in range(len(base))]
        for payload in variants:
            try:
                msg = m.decode(payload)
            except ProtocolError:
                msg = None
            for key in keys:
                want = (
                    isinstance(msg, m.HeartbeatMsg) and msg.node in sup.nodes and key.endswith(f"/{msg.node}")
                )
                sup.handlers.beats.clear()
                assert sup.handlers.file_beat(key, payload, 11) == want, (key, payload.hex())
                if want:
                    assert list(sup.handlers.beats) == [(msg.node, 11, msg.tick)]
    finally:
        sup.close()
