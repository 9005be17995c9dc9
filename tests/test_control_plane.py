"""The control plane's typed records (bus.wire.control_plane): built field by field on decode, every
bad field named, a drop counted per kind of key."""

import pytest

from bus.node import Node
from bus.transports.transport import ProtocolError, TransportConfig, open_transport
from bus.wire import messages as m
from bus.wire.control_plane import Control, Death, EstopAck, Fault, SafeStopReport, Status, WarmStartReport
from bus.wire.messages import MessageType, decode, encode_json

PLANT_STATUS = {
    "node": "plant",
    "state": "active",
    "seq": 12,
    "pid": 4242,
    "host": "arm-host",
    "counters": {"commands": 600, "late_commands": 2},
    "error": None,
    "tick": 300,
    "n_ticks": 1876,
    "done": False,
    "braked": [4],
    "watchdog": {"4": 299},
    "safe_stop": {
        "reason": "joint1: deadline_misses",
        "started_tick": 290,
        "complete_tick": 300,
        "braked_tick": [300, None, None, 296, None, None],
        "duration_s": 0.02,
        "detected_ns": 123456789,
        "q_end": [0.0] * 6,  # a field this version does not type: kept as it came
    },
    "warm_start": {"start_tick": 113, "seconds": 0.226, "ended_by": "on_time", "on_time_in_a_row": 50},
}


def test_a_status_round_trips_through_the_wire_with_every_field_typed():
    msg = decode(encode_json(MessageType.STATUS, PLANT_STATUS, 7))
    assert isinstance(msg, m.StatusMsg)
    st = msg.status
    assert st.tick == 300 and st.braked == (4,) and st.watchdog == {"4": 299}
    assert isinstance(st.safe_stop, SafeStopReport) and st.safe_stop.braked_tick == (
        300,
        None,
        None,
        296,
        None,
        None,
    )
    assert st.safe_stop.extra == {"q_end": [0.0] * 6}
    assert isinstance(st.warm_start, WarmStartReport) and st.warm_start.start_tick == 113
    wire = {k: v for k, v in PLANT_STATUS.items() if v is not None}
    assert st.to_json() == wire
    assert Status.from_json(st.to_json()) == st


def test_records_of_every_kind_round_trip():
    records = [
        Fault(kind="deadline_misses", tick=5, consecutive=20, joint=1),
        EstopAck(id="abc", action="safe_stop", stopping_already=False, tick=9, received_ns=-5),
        Death(node="joint3", exit="killed by SIGKILL", seen_ns=99),
        Status(node="joint2", fault=Fault(kind="tracking_error", tick=3, error=1.25)),
        Control(
            command="configure", label="00-CT3", scheme="CT3", n_ticks=10, q0=(0.0,) * 6, segments=(1,) * 6
        ),
        Control(command="safe_stop", nodes=("plant",), reason="estop", detected_ns=17),
    ]
    for r in records:
        assert type(r).from_json(r.to_json()) == r


@pytest.mark.parametrize(
    "body, error",
    [
        ({"node": "joint1", "fault": "x"}, "fault: not an object"),  # the crash
        ({"node": "joint1", "fault": {"kind": "k"}}, "fault: missing tick"),
        ({"node": "joint1", "fault": {"kind": "k", "tick": -1}}, "fault.tick: -1 outside"),
        ({"node": "joint1", "fault": {"kind": "../x", "tick": 1}}, "fault.kind: '../x' is not a plain name"),
        ({"node": "../../etc"}, "node: '../../etc' is not a plain name"),
        ({"state": "active"}, "missing node"),
        ({"node": "plant", "state": "flying"}, "state: 'flying' not one of"),
        ({"node": "plant", "tick": 1.5}, "tick: not an integer"),
        ({"node": "plant", "tick": True}, "tick: not an integer"),
        ({"node": "plant", "tick": 10**40}, "tick: 1" + "0" * 40 + " outside"),
        ({"node": "plant", "braked": [7]}, "braked[0]: 7 outside [1, 6]"),
        ({"node": "plant", "braked": list(range(1, 8))}, "braked: not a list of ≤ 6 items"),
        ({"node": "plant", "counters": {"x": "1"}}, "counters.x: not an integer"),
        ({"node": "plant", "counters": []}, "counters: not an object"),
        ({"node": "plant", "safe_stop": {"duration_s": "long"}}, "safe_stop.duration_s: not a number"),
        ({"node": "plant", "done": 1}, "done: not true/false"),
        ({"node": "plant", "estop_ack": {"tick": "now"}}, "estop_ack.tick: not an integer"),
        ([1, 2], "not an object"),
        ("status", "not an object"),
    ],
)
def test_a_bad_status_is_refused_naming_the_field(body, error):
    with pytest.raises(ProtocolError, match="^STATUS: ") as e:
        decode(encode_json(MessageType.STATUS, body, 0))
    assert error in str(e.value)


@pytest.mark.parametrize(
    "body, error",
    [
        ({"command": "configure", "label": "x"}, "configure: missing scheme, n_ticks, q0, segments"),
        (
            {
                "command": "configure",
                "label": "x",
                "scheme": "CT9",
                "n_ticks": 1,
                "q0": [0] * 6,
                "segments": [1] * 6,
            },
            "scheme: 'CT9' not one of",
        ),
        (
            {"command": "configure", "label": "x", "scheme": "CT3", "n_ticks": 1, "q0": [0] * 5},
            "q0: not a list of 6",
        ),
        ({"command": "clock"}, "clock: missing seq"),
        (
            {"command": "resend_telemetry", "label": "x", "files": ["../a.npz"]},
            "files[0]: '../a.npz' is not a plain",
        ),
        ({"command": "activate", "run_index": -1}, "run_index: -1 outside"),
        ({"command": "safe_stop", "detected_ns": 1e300}, "detected_ns: not an integer"),
        ({"nodes": ["plant"]}, "missing command"),
    ],
)
def test_a_bad_control_is_refused_naming_the_field(body, error):
    with pytest.raises(ProtocolError, match="^CONTROL: ") as e:
        decode(encode_json(MessageType.CONTROL, body, 0))
    assert error in str(e.value)


def test_fields_of_a_newer_peer_are_kept_apart_and_addressing_is_typed():
    c = Control.from_json({"command": "activate", "run_index": 2, "nodes": ["joint1"], "priority": 3})
    assert c.extra == {"priority": 3} and c.for_node("joint1") and not c.for_node("plant")
    assert Control.from_json({"command": "activate"}).for_node("plant")  # no nodes: everyone


class _Quiet(Node):
    pass


def test_a_node_counts_each_drop_under_the_kind_of_key_it_came_on():
    with open_transport(TransportConfig(backend="inproc", hub="test-control-plane-drops")) as bus:
        node = _Quiet("joint1", bus)
        bad_status = encode_json(MessageType.STATUS, {"node": "joint1", "fault": "x"}, 0)
        other_version = bytes([m.PROTOCOL_VERSION + 1]) + m.encode_command(0, 1, 0.0, 0.0, 0, 1.0, 0)[1:]
        node.handle("ddarm/wiring/sample", b"\x01\x02", 0)
        node.handle("ddarm/wiring/sample", b"", 0)
        node.handle("ddarm/fieldbus/torque", b"\x01" * 40, 0)
        node.handle("ddarm/control", encode_json(MessageType.CONTROL, {"command": "configure"}, 0), 0)
        node.handle("ddarm/start", bad_status, 0)
        node.handle("ddarm/fieldbus/state/3", other_version, 0)
        c = node.counters
        assert c["malformed"] == 5 and c["wrong_version"] == 1
        assert (
            c["malformed.sample"],
            c["malformed.torque"],
            c["malformed.control"],
            c["malformed.start"],
        ) == (
            2,
            1,
            1,
            1,
        )
        assert c["wrong_version.state"] == 1
        node.close()
