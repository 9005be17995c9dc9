"""A joint's inline reads of its two tick inputs (joint_controllers.loop: JointLoop.handle with
bus.wire.messages.JointReader's layouts) against `decode`: every byte of a SAMPLE and a TORQUE
flipped in turn, for each joint. What the inline test takes reaches the handler with decode's
values, without a decode; what it refuses goes through decode, which hands the handler the same
values if it takes the message as that type at all."""

from __future__ import annotations

import math

import pytest

import bus.node
from bench.joint_tick import active_joint
from bus.transports.transport import ProtocolError, ProtocolVersionError
from bus.wire import messages as m


def variants(j: int) -> list[bytes]:
    q, v = (0.1, -0.2, 1 / 3, 1e-300, -0.0, math.pi), (1.5, math.nan, -2.0, 0.0, 7.0, -1e9)
    sample = m.encode_sample(7, 0.014, 0.0145, 123, range(6), q, v)
    torque = m.encode_torque(9, 0.018, 0.0185, 5, q, 42)
    out = [sample, torque, sample[:-1], torque + b"\0", b"", m.encode_command(j, 7, 0.0, 0.0, 1, 0.5, 0)]
    for base in (sample, torque):
        out += [base[:i] + bytes([base[i] ^ 0x41]) + base[i + 1 :] for i in range(len(base))]
    return out


def decoded(payload: bytes) -> m.Message | None:
    try:
        return m.decode(payload)
    except (ProtocolError, ProtocolVersionError):
        return None


@pytest.mark.parametrize("j", range(6))
def test_each_joint_reads_inline_what_decode_takes_with_decodes_values(j, monkeypatch):
    node = active_joint(0.002, 10, hub=f"test-inline-reads-{j}", joint=j)
    calls: list[tuple] = []
    node._on_sample = lambda *a: calls.append(("sample", *a[:6]))  # type: ignore[method-assign]
    node._on_torque = lambda *a: calls.append(("torque", *a[:4]))  # type: ignore[method-assign]
    decodes: list[bytes] = []

    def counted_decode(payload: bytes) -> m.Message:
        decodes.append(payload)
        return m.decode(payload)

    monkeypatch.setattr(bus.node, "decode", counted_decode)
    for payload in variants(j):
        msg = decoded(payload)
        want = []  # the handler call decode's values make (on either key: on_message routes by type)
        if isinstance(msg, m.SampleMsg):
            h = msg.header
            want = [("sample", h.k, h.sample_time, h.sim_time, h.send_ns, msg.q_meas[j], msg.v_meas[j])]
        elif isinstance(msg, m.TorqueMsg):
            want = [("torque", msg.header.k, msg.header.sim_time, msg.header.send_ns, msg.tau[j])]
        for key, kind in ((node.keys.sample, m.SampleMsg), (node.keys.torque, m.TorqueMsg)):
            calls.clear(), decodes.clear()
            node.handle(key, payload, 77)
            assert repr(calls) == repr(want)
            inline = isinstance(msg, kind)  # the message its key carries: read inline, no decode
            assert decodes == ([] if inline else [payload])
    node.close()


def test_a_joint_index_out_of_range_is_refused():
    with pytest.raises(ValueError):
        m.JointReader(6)
