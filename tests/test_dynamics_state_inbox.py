"""The dynamics server's compiled inbox and τ(k)'s direct send (dynamics_server.tick_codec:
StateInbox, TorqueEncoder.send) against its Python path.

The server reads its real same-host inbox (POSIX queues, realtime over mq) through StateInbox
and puts τ(k) into the six joints' inboxes (made here) itself; the same server on an in-process
bus takes the same states through Node.handle and its publisher. Over ticks with a duplicate
state, an incomplete tick, a stale one and a malformed payload, both send the same TORQUEs (but
their send and compute times), count the same, and record the same rows."""

import numpy as np
import posix_ipc
import pytest

from bench.dynamics_tick import HandOff
from bus.model.config import RuntimeConfig, SimConfig
from bus.transports import mq_transport
from bus.transports.can_transport import LinkRouter
from bus.transports.inproc import InProcTransport
from bus.transports.mq_transport import MqTransport, queue_name
from bus.transports.transport import TransportConfig
from bus.wire import messages as m
from dynamics_server.node import ROW_FIELDS, DynamicsNode

T = 0.002
N_TICKS = 40
KEYS = [m.KeySpace().joint_state(j) for j in range(6)]
TIMES = slice(24, 32), slice(80, 88)  # a TORQUE's send_ns and compute_ns: the only bytes that may differ


@pytest.fixture(autouse=True)
def registry(tmp_path, monkeypatch):
    monkeypatch.setattr(mq_transport, "REGISTRY_DIR", tmp_path / "registry")


def start(node):
    control = {"command": "configure", "label": "00-CT3", "scheme": "CT3", "n_ticks": N_TICKS}
    control.update(q0=[0.0] * 6, segments=[1] * 6)
    node.handle("c", m.encode_json(m.MessageType.CONTROL, control, 0), 0)
    node.handle("c", m.encode_json(m.MessageType.CONTROL, {"command": "activate"}, 0), 0)
    status = {"node": "plant", "state": "active", "warm_start": {"start_tick": 0}}
    node.handle(node.keys.start, m.encode_json(m.MessageType.STATUS, status, 0), 0)


def states():
    """(joint, payload) in order: every tick's six states, tick 7 has a duplicate of joint 2's,
    tick 12 lacks joint 4's (incomplete), tick 5's come again after tick 20 (stale), one payload
    is cut short."""
    rng = np.random.default_rng(3)
    out = []
    for k in range(N_TICKS):
        q, v, u = rng.normal(size=6), rng.normal(size=6), rng.normal(size=6)
        for j in range(6):
            if k == 12 and j == 4:
                continue
            payload = m.encode_joint_state(j, k, k * T, k * T + 1e-4 * j, 1_000 + j, q[j], v[j], u[j])
            out.append((j, payload))
            if k == 7 and j == 2:
                out.append((j, payload))
            if k == 5 and j == 0:
                out.append((j, payload[:-3]))
        if k == 20:
            whole = [(j, p) for j, p in out if len(p) == m.STATE_INLINE.size]
            out += [(j, p) for j, p in whole if m.decode(p).header.k == 5]
    return out


def without_times(payload):
    (a, b), (c, d) = (TIMES[0].start, TIMES[0].stop), (TIMES[1].start, TIMES[1].stop)
    return payload[:a] + payload[b:c] + payload[d:]


def python_path(messages):
    transport = InProcTransport(TransportConfig(backend="inproc", hub="state-inbox-python"))
    node = DynamicsNode(transport, SimConfig(), RuntimeConfig(clock="realtime"))
    sent = []
    hand_off = HandOff()
    node.torque_pub = hand_off  # type: ignore[assignment]
    try:
        start(node)
        for j, payload in messages:
            hand_off.payload = b""
            node.handle(KEYS[j], payload, 10_000)
            if hand_off.payload:
                sent.append(hand_off.payload)
        return sent, {f: np.array(node.rec[f]) for f in ROW_FIELDS}, dict(node.counters)
    finally:
        node.close()


def compiled_path(messages):
    ns = "stateinboxtest"
    size = mq_transport.MESSAGE_SIZE
    names = [queue_name(ns, f"joint{j}") for j in range(1, 7)]
    joints = [
        posix_ipc.MessageQueue(n, posix_ipc.O_CREAT, max_messages=10, max_message_size=size) for n in names
    ]
    control = InProcTransport(TransportConfig(backend="inproc", hub="state-inbox-compiled"))
    mq = MqTransport(TransportConfig(mq_link=f"mq:{ns}", mq_node="dynamics"), "fieldbus")
    transport = LinkRouter(control, {"fieldbus": mq})
    node = DynamicsNode(transport, SimConfig(), RuntimeConfig(clock="realtime"))
    sent = []
    try:
        receive, _ = node.own_receive(transport.claim_receive())
        assert node.state_inbox is not None
        start(node)
        assert node.torque_direct
        inbox = mq.queue_to("dynamics")
        for j, payload in messages:
            inbox.send(KEYS[j].encode() + b"\0" + payload)
            assert receive(1.0) is True
            if joints[0].current_messages:
                torques = [q.receive(0)[0].partition(b"\0")[2] for q in joints]
                assert all(t == torques[0] for t in torques)  # the same τ(k) to each of the six
                sent.append(torques[0])
        node.handle("c", m.encode_json(m.MessageType.CONTROL, {"command": "deactivate"}, 0), 0)
        return sent, {f: np.array(node.rec[f]) for f in ROW_FIELDS}, dict(node.counters)
    finally:
        node.close()
        for q in joints:
            q.unlink()
            q.close()


def test_the_compiled_inbox_and_send_give_what_the_python_path_does():
    messages = states()
    sent_py, rec_py, counters_py = python_path(messages)
    sent_c, rec_c, counters_c = compiled_path(messages)
    assert len(sent_c) == len(sent_py) == N_TICKS - 1  # (tick 12 never completes)
    assert [without_times(p) for p in sent_c] == [without_times(p) for p in sent_py]
    for name in ("tau", "q", "v_hat"):
        np.testing.assert_array_equal(rec_c[name], rec_py[name], err_msg=name)
    for name in ("computed", "incomplete", "stale_inputs", "stray", "malformed"):
        assert counters_c.get(name) == counters_py.get(name), name
    assert counters_py["incomplete"] == 1 and counters_py["stale_inputs"] == 6
    assert counters_py["malformed"] == 1
    # the states of open ticks were filed without Python: all but each tick's first (its slot is
    # opened ahead after the previous τ) and the refused ones
    assert counters_c["compiled_states"] >= 5 * (N_TICKS - 2)
