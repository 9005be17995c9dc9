"""The dynamics server's tick path (dynamics_server.node: DynamicsNode.handle, inline reads of
JOINT_STATE into a tick's slot, τ(k) once the six are in), driven on an in-process bus as
bench/dynamics_tick.py drives it; τ is read from what the node hands its publisher."""

from __future__ import annotations

import numpy as np
import pytest

from bench.dynamics_tick import active_dynamics
from bus.wire import messages as m

T = 0.002
KEYS = [m.KeySpace().joint_state(j) for j in range(6)]


def inputs(k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(k)
    return rng.normal(size=6), rng.normal(size=6), rng.normal(size=6)


def send_tick(node, k: int, joints=range(6), recv_ns: int = 5_000) -> None:
    q, v, u = inputs(k)
    for j in joints:
        payload = m.encode_joint_state(j, k, k * T, k * T + 1e-4 * j, 1_000 + j, q[j], v[j], u[j])
        node.handle(KEYS[j], payload, recv_ns)


def filed(node) -> list[int]:
    """The ticks with an input in their slot (a slot opened ahead holds none)."""
    return [k for k, slot in node.slots.items() if slot.mask]


def test_six_states_give_the_models_torque_and_the_row_records_the_inputs_and_hops():
    node, hand_off = active_dynamics(4)
    send_tick(node, 0, joints=range(5))
    assert hand_off.payload == b""  # five are not a tick
    send_tick(node, 0, joints=[5])
    sent = m.decode(hand_off.payload)
    q, v, u = inputs(0)
    assert isinstance(sent, m.TorqueMsg) and sent.header.k == 0
    np.testing.assert_array_equal(sent.tau, node.model.torque("CT", q, v, u))
    assert sent.header.sim_time == pytest.approx(5e-4)  # the latest input's sim_time (+ 0 latency)
    rec = node.rec
    np.testing.assert_array_equal(rec["q"][0], q)
    np.testing.assert_array_equal(rec["v_hat"][0], v)
    np.testing.assert_array_equal(rec["tau"][0], sent.tau)
    assert rec["state_latency_ns"][0].tolist() == [5_000 - (1_000 + j) for j in range(6)]
    assert node.counters["computed"] == 1
    node.close()


def test_an_incomplete_tick_is_dropped_counted_and_keeps_its_hops_a_stale_or_far_one_is_counted():
    node, hand_off = active_dynamics(10)
    send_tick(node, 1, joints=[0, 2])  # tick 1 never completes
    send_tick(node, 2)
    assert m.decode(hand_off.payload).header.k == 2
    assert node.counters["incomplete"] == 1
    assert node.rec["state_latency_ns"][1].tolist() == [4_000, -1, 3_998, -1, -1, -1]
    assert np.isnan(node.rec["tau"][1]).all()
    send_tick(node, 2, joints=[3])  # τ(2) went out already
    assert node.counters["stale_inputs"] == 1
    send_tick(node, 2 + 2000, joints=[0])  # no joint is that far ahead
    send_tick(node, 10, joints=[0])  # past the run's rows
    assert node.counters["stray"] == 2 and not filed(node)
    node.close()


def test_a_damaged_state_is_never_filed_and_a_lost_one_holds_the_last_ticks_input():
    node, hand_off = active_dynamics(4)
    send_tick(node, 0)
    q0, v0, u0 = inputs(0)
    good = m.encode_joint_state(4, 1, T, T, 1, 0.5, 0.5, 0.5)
    node.handle(KEYS[4], bytes([good[0], good[1] ^ 0x41]) + good[2:], 0)  # the type byte flipped
    node.handle(KEYS[4], good[:-1], 0)  # one byte short
    assert node.counters["malformed"] == 2 and not filed(node)
    header = m.Header(m.MessageType.JOINT_STATE, 4, 1, T, T, 0)
    node.handle(KEYS[4], m.encode_lost(header, T, 0), 0)  # joint 5 lost
    send_tick(node, 1, joints=[0, 1, 2, 3, 5])
    q, v, u = inputs(1)
    q[4], v[4], u[4] = q0[4], v0[4], u0[4]
    assert node.counters["lost_inputs"] == 1
    np.testing.assert_array_equal(m.decode(hand_off.payload).tau, node.model.torque("CT", q, v, u))
    node.close()


def test_the_next_ticks_slot_opened_ahead_is_neither_counted_nor_recorded_when_no_input_comes():
    node, hand_off = active_dynamics(10)
    send_tick(node, 0)
    assert 1 in node.slots and not filed(node)  # opened ahead, after τ(0)
    send_tick(node, 2)  # tick 1 never came: not an incomplete tick of anyone's
    assert m.decode(hand_off.payload).header.k == 2
    assert node.counters["incomplete"] == 0 and node.counters["computed"] == 2
    assert (node.rec["state_latency_ns"][1] == -1).all() and np.isnan(node.rec["tau"][1]).all()
    send_tick(node, 3, joints=[1])  # into the slot opened ahead: its sample time is the input's
    assert node.slots[3].sample_time == 3 * T
    send_tick(node, 9)  # the last row: nothing opened past the run
    assert 10 not in node.slots
    node.close()


def test_a_table_recorders_packed_fields_land_in_their_row_and_its_columns_are_the_table():
    """bus.node.TableRecorder (the dynamics server's record): fields consecutive in the table's
    order pack with one struct into their row; the columns are views with the fields' shapes and
    kinds, unfilled NaN / −1; fields not side by side are refused; keep still works."""
    from bus.node import TableRecorder

    rec = TableRecorder(4, {"a": (6,), "b_ns": (), "c": (2,)}, ("c", "a", "b_ns"))
    packer, offset = rec.packer(("a", "b_ns"))
    assert packer.format == "<ddddddq" and offset == 16 and rec.itemsize == 72
    packer.pack_into(rec.buffer, 2 * rec.itemsize + offset, *[0.5 * i for i in range(6)], 77)
    assert rec["a"][2].tolist() == [0.5 * i for i in range(6)] and rec["b_ns"][2] == 77
    assert np.isnan(rec["c"]).all() and np.isnan(rec["a"][[0, 1, 3]]).all() and rec["b_ns"][3] == -1
    assert rec["a"].shape == (4, 6) and rec["b_ns"].dtype == np.int64 and rec["a"].base is not None
    with pytest.raises(ValueError):
        rec.packer(("c", "b_ns"))
    rec.keep(("c",), (1, [1.0, 2.0]))
    assert rec["c"][1].tolist() == [1.0, 2.0] and rec.table["c"][1].tolist() == [1.0, 2.0]
