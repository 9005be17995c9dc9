"""The dynamics server's compiled tick path (dynamics_server.tick_codec) against the contract it
reads and writes, bus.wire.messages: the same fields out of a JOINT_STATE, the same TORQUE bytes,
and what it refuses (left to the general decode, which counts it)."""

from __future__ import annotations

import numpy as np
import pytest

from bus.wire import messages as m
from dynamics_server.tick_codec import (
    COMPLETE,
    FILED,
    NO_SLOT,
    NOT_STATE,
    StateFiler,
    TickSlot,
    TorqueEncoder,
)


def filer_with(*ticks: int) -> tuple[StateFiler, dict[int, TickSlot]]:
    slots = {k: TickSlot() for k in ticks}
    return StateFiler(slots, m.STATE_TAG, m.LATENCY_NOT_MEASURED), slots


def test_each_state_is_filed_as_the_python_decode_reads_it_and_the_sixth_completes_the_tick():
    rng = np.random.default_rng(7)
    filer, slots = filer_with(70_000)  # (a tick past 2^16: the u32 field whole)
    q, v, u = rng.normal(size=(3, 6))
    sim_times = rng.uniform(0.1, 0.2, size=6)
    for j in (3, 0, 5, 1, 4, 2):  # in any order
        send_ns = 0 if j == 4 else 1_000 + j  # joint 4's with no send time
        payload = m.encode_joint_state(j, 70_000, 0.14, sim_times[j], send_ns, q[j], v[j], u[j])
        state = m.decode(payload)
        assert (state.q, state.v_hat, state.u) == (q[j], v[j], u[j])
        assert filer.file(payload, 9_000) == (COMPLETE if j == 2 else FILED)
    slot = slots[70_000]
    assert filer.tick == 70_000 and slot.mask == 0x3F
    np.testing.assert_array_equal(slot.inputs, np.concatenate([q, v, u]))  # bit for bit
    np.testing.assert_array_equal(slot.q, q)
    assert slot.latency_ns == [9_000 - 1_000 - j if j != 4 else m.LATENCY_NOT_MEASURED for j in range(6)]
    assert slot.sim_time == sim_times.max() and slot.sample_time == 0.14


def test_a_tick_without_a_slot_is_named_for_the_node_to_open_and_the_rest_is_not_a_state():
    filer, slots = filer_with(3)
    assert filer.file(m.encode_joint_state(2, 4, 0.008, 0.008, 1, 0.1, 0.2, 0.3), 5) == NO_SLOT
    assert (filer.tick, filer.sample_time) == (4, 0.008) and slots[3].mask == 0
    good = m.encode_joint_state(2, 3, 0.006, 0.006, 1, 0.1, 0.2, 0.3)
    other_version = bytes([m.PROTOCOL_VERSION + 1]) + good[1:]
    joint_six = good[:2] + (6).to_bytes(2, "little") + good[4:]
    torque = m.encode_torque(3, 0.006, 0.006, 1, [0.0] * 6, 0)
    for payload in (good[:-1], good + b"\0", other_version, joint_six, torque, b""):
        assert filer.file(payload, 5) == NOT_STATE
    assert slots[3].mask == 0  # nothing filed


def test_a_reset_slot_takes_its_sample_time_from_its_first_input_and_forgets_the_mask():
    filer, slots = filer_with(1)
    filer.file(m.encode_joint_state(0, 1, 0.002, 0.002, 1, 1.0, 2.0, 3.0), 5)
    slots[1].reset(0.0)
    assert slots[1].mask == 0 and slots[1].latency_ns == [-1] * 6 and slots[1].sim_time == 0.0
    filer.file(m.encode_joint_state(1, 1, 0.004, 0.003, 1, 1.0, 2.0, 3.0), 5)
    assert slots[1].sample_time == 0.004 and slots[1].mask == 0b10


def test_the_torque_is_the_bytes_of_the_python_encoder():
    rng = np.random.default_rng(3)
    encoder = TorqueEncoder(m.PROTOCOL_VERSION, m.MessageType.TORQUE, m.ALL_JOINTS)
    for k in (0, 1, 70_000, 2**32 - 1):
        tau = rng.normal(scale=100.0, size=6)
        times = rng.uniform(0, 100, size=2)
        sent = encoder.encode(k, times[0], times[1], 123_456_789, tau, 4_321)
        assert sent == m.encode_torque(k, times[0], times[1], 123_456_789, tau, 4_321)
        decoded = m.decode(sent)
        assert decoded.header.k == k and list(decoded.tau) == tau.tolist()
    with pytest.raises(ValueError, match="6 torques"):
        encoder.encode(0, 0.0, 0.0, 0, np.zeros(5), 0)
