"""The tick messages' codecs: round trips, float64 kept, versions and malformed input refused."""

import math
import struct

import pytest

from bus.model.segments import Segment
from bus.transports.transport import ProtocolError, ProtocolVersionError
from bus.wire import messages as m


def test_every_message_round_trips_exactly():
    q = (0.1, -0.2, 1 / 3, 1e-300, -0.0, math.pi)
    s = m.decode(m.encode_sample(7, 0.014, 0.0145, 123, range(6), q, (math.nan,) * 6))
    assert isinstance(s, m.SampleMsg) and s.q_meas == q and s.counts == tuple(range(6))
    assert s.header == m.Header(m.MessageType.SAMPLE, m.ALL_JOINTS, 7, 0.014, 0.0145, 123)
    assert all(math.isnan(v) for v in s.v_meas)
    js = m.decode(m.encode_joint_state(4, 9, 0.018, 0.018, 5, 1 / 7, 2 / 7, 3 / 7))
    assert isinstance(js, m.JointStateMsg) and (js.q, js.v_hat, js.u) == (1 / 7, 2 / 7, 3 / 7)
    assert js.header.joint == 4
    t = m.decode(m.encode_torque(9, 0.018, 0.018, 5, q, 42))
    assert isinstance(t, m.TorqueMsg) and t.tau == q and t.compute_ns == 42
    c = m.decode(m.encode_command(5, 9, 0.018, 0.019, 6, -12.5, m.FLAG_FALLBACK | m.FLAG_SATURATED))
    assert isinstance(c, m.CommandMsg) and c.tau == -12.5 and c.flags == 3
    seg = Segment(2, 0.25, 0.5, (0.0, 1.0, 0.0, 8.0, -8.0, 0.0))
    sm = m.decode(m.encode_segment(seg, 3, 10, 7))
    assert isinstance(sm, m.SegmentMsg) and sm.segment == seg and (sm.index, sm.count) == (3, 10)
    j = m.decode(m.encode_json(m.MessageType.CONTROL, {"command": "activate", "nodes": ["plant"]}, 1))
    assert isinstance(j, m.ControlMsg) and j.control.nodes == ("plant",)


def test_another_protocol_version_is_refused_with_a_message_saying_so():
    payload = bytearray(m.encode_command(0, 1, 0.0, 0.0, 0, 1.0, 0))
    payload[0] = m.PROTOCOL_VERSION + 1
    with pytest.raises(ProtocolVersionError, match=f"v{m.PROTOCOL_VERSION + 1}.*v{m.PROTOCOL_VERSION}"):
        m.decode(bytes(payload))


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        bytes([m.PROTOCOL_VERSION]) + b"\x00" * 5,  # shorter than the header
        m.encode_command(0, 1, 0.0, 0.0, 0, 1.0, 0)[:-1],  # payload one byte short
        m.encode_command(0, 1, 0.0, 0.0, 0, 1.0, 0) + b"\x00",  # one byte long
        m.HEADER.pack(m.PROTOCOL_VERSION, 99, 0, 0, 0.0, 0.0, 0),  # unknown type
        m.HEADER.pack(m.PROTOCOL_VERSION, m.MessageType.COMMAND, 9, 0, 0.0, 0.0, 0)
        + struct.pack("<dB", 1.0, 0),
        m.HEADER.pack(m.PROTOCOL_VERSION, m.MessageType.STATUS, 0, 0, 0.0, 0.0, 0) + b"{not json",
        m.HEADER.pack(m.PROTOCOL_VERSION, m.MessageType.STATUS, 0, 0, 0.0, 0.0, 0) + b"[1, 2]",
        m.HEADER.pack(m.PROTOCOL_VERSION, m.MessageType.SEGMENT, 0, 0, 0.0, 0.0, 0)
        + struct.pack("<HHdd6d", 0, 1, math.nan, 1.0, 0, 0, 0, 0, 0, 0),
    ],
)
def test_malformed_messages_raise_protocol_error(payload):
    with pytest.raises(ProtocolError):
        m.decode(payload)


def test_keys_name_joints_from_one():
    k = m.KeySpace()
    assert k.command(0) == "ddarm/wiring/command/1" and k.joint_state(5) == "ddarm/fieldbus/state/6"
    assert m.KeySpace("lab2").torque == "lab2/fieldbus/torque"


def test_telemetry_carries_a_file_and_refuses_paths_and_damaged_bytes():
    data = bytes(range(256)) * 40
    t = m.decode(m.encode_telemetry("joint3", "00-CT3", "joint3.npz", data, 5))
    assert isinstance(t, m.TelemetryMsg) and (t.node, t.label, t.file, t.data) == (
        "joint3",
        "00-CT3",
        "joint3.npz",
        data,
    )
    with pytest.raises(ValueError, match="plain name"):
        m.encode_telemetry("plant", "../../etc", "plant.npz", data, 5)
    good = m.encode_telemetry("plant", "00-CT3", "plant.npz", data, 5)
    damaged = good[:-1] + bytes([good[-1] ^ 1])
    with pytest.raises(ProtocolError, match="SHA-256"):
        m.decode(damaged)
    meta = b'{"node": "plant", "label": "..", "file": "/etc/passwd", "sha256": ""}'
    forged = good[: m.HEADER.size] + struct.pack("<I", len(meta)) + meta
    with pytest.raises(ProtocolError, match="plain name"):
        m.decode(forged)
    with pytest.raises(ProtocolError):
        m.decode(good[: m.HEADER.size + 2])


def _inline_reads(
    base: bytes, others: list[bytes], layout, tag: int
) -> list[tuple[m.Message | None, tuple | None]]:
    """(decode's message or None, what the inline read of `layout`/`tag` takes or None) for `base`,
    it a byte short and long, `others`, and `base` with each byte flipped in turn."""
    variants = [base, base[:-1], base + b"\0", *others]
    variants += [base[:i] + bytes([base[i] ^ 0x41]) + base[i + 1 :] for i in range(len(base))]
    out = []
    for payload in variants:
        try:
            msg = m.decode(payload)
        except (ProtocolError, ProtocolVersionError):
            msg = None
        taken = None
        if len(payload) == layout.size:
            fields = layout.unpack(payload)
            if fields[0] == tag and fields[1] < 6:
                taken = fields[1:]
        out.append((payload, msg, taken))
    return out


def test_the_inline_command_layout_takes_what_decode_takes_with_the_same_values():
    """COMMAND_INLINE + COMMAND_TAG (the plant's read) against decode, every byte of a COMMAND flipped."""
    command = m.encode_command(3, 9, 0.018, 0.0191, 6, -12.5, m.FLAG_FALLBACK)
    others = [m.encode_torque(9, 0.0, 0.0, 5, [0.0] * 6, 1)]
    others += [m.encode_joint_state(3, 9, 0.018, 0.0191, 6, 1.0, 2.0, 3.0)[: m.COMMAND_INLINE.size]]
    for _, msg, taken in _inline_reads(command, others, m.COMMAND_INLINE, m.COMMAND_TAG):
        if isinstance(msg, m.CommandMsg):
            h = msg.header
            want = (h.joint, h.k, h.sample_time, h.sim_time, h.send_ns, msg.tau, msg.flags)
            assert repr(taken) == repr(want)
        else:
            assert taken is None


def test_the_inline_state_layout_takes_what_decode_takes_with_the_same_values():
    """STATE_INLINE + STATE_TAG (the dynamics server's read) against decode, every byte of a
    JOINT_STATE flipped."""
    state = m.encode_joint_state(4, 9, 0.018, 0.0191, 6, 1 / 7, -2.5, 1e-300)
    others = [m.encode_command(3, 9, 0.0, 0.0, 5, 1.0, 0)]
    for _, msg, taken in _inline_reads(state, others, m.STATE_INLINE, m.STATE_TAG):
        if isinstance(msg, m.JointStateMsg):
            h = msg.header
            want = (h.joint, h.k, h.sample_time, h.sim_time, h.send_ns, msg.q, msg.v_hat, msg.u)
            assert repr(taken) == repr(want)
        else:
            assert taken is None


def test_the_whole_message_layouts_are_the_header_and_the_payload():
    """The one-pack layouts of the tick messages (encode and the fast readers) are byte for byte
    HEADER followed by the type's payload layout."""
    for whole, mtype in (
        (m._SAMPLE_MESSAGE, m.MessageType.SAMPLE),
        (m._STATE_MESSAGE, m.MessageType.JOINT_STATE),
        (m._TORQUE_MESSAGE, m.MessageType.TORQUE),
        (m._COMMAND_MESSAGE, m.MessageType.COMMAND),
    ):
        assert whole.format == m.HEADER.format + m.PAYLOADS[mtype].format[1:]
    payload = m.encode_command(2, 9, 0.018, 0.0191, 6, -1.5, 3)
    assert payload == m.HEADER.pack(1, m.MessageType.COMMAND, 2, 9, 0.018, 0.0191, 6) + m.PAYLOADS[
        m.MessageType.COMMAND
    ].pack(-1.5, 3)
