"""The compiled tick path of a joint (joint_controllers.tick_path) against the Python path.

One joint reads its real same-host inbox (POSIX queues, as in a realtime run over mq) through
the compiled path; the same joint on an in-process bus takes the same messages through the
Python path. Over a trajectory of several pieces, with a lost sample, a duplicate, a saturated
and a corrupt τ in it, both send the same JOINT_STATEs and COMMANDs to the last bit (but their
send times) and record the same rows; the compiled path takes the steady ticks, and hands the
rest to the Python path."""

import math

import numpy as np
import posix_ipc
import pytest

from bus.model.config import RuntimeConfig, SimConfig
from bus.model.segments import Segment
from bus.transports import mq_transport
from bus.transports.can_transport import LinkRouter
from bus.transports.inproc import InProcTransport
from bus.transports.mq_transport import MqTransport, queue_name
from bus.transports.transport import TransportConfig
from bus.wire import messages as m
from joint_controllers.node import JointNode
from joint_controllers.records import JOINT_FIELDS

PERIOD = 0.002
N_TICKS = 400
JOINT = 1  # joint 2 (0-based 1)
SEND_NS = slice(24, 32)  # a message's send time, the only bytes the two paths may differ in
# a rest, a quintic rise over 0.3 s, a line, a hold: four pieces (trajectory time from -settle)
SEGMENTS = [
    Segment(JOINT, -1.0, 1.0, (0.1, 0.0, 0.0, 0.0, 0.0, 0.0)),
    Segment(JOINT, 0.0, 0.3, (0.1, 0.0, 0.0, 10 / 0.3**3 * 0.2, -15 / 0.3**4 * 0.2, 6 / 0.3**5 * 0.2)),
    Segment(JOINT, 0.3, 0.2, (0.3, 0.1, 0.0, 0.0, 0.0, 0.0)),
]


@pytest.fixture(autouse=True)
def registry(tmp_path, monkeypatch):
    monkeypatch.setattr(mq_transport, "REGISTRY_DIR", tmp_path / "registry")


def start(node):
    """Configure and activate CT3 for N_TICKS rows on SEGMENTS; the warm start's base 0."""
    control = {"label": "00-CT3", "scheme": "CT3", "n_ticks": N_TICKS, "q0": [0.1] * 6, "segments": [1] * 6}
    control["segments"][JOINT] = len(SEGMENTS)
    node.handle("c", m.encode_json(m.MessageType.CONTROL, {"command": "configure", **control}, 0), 0)
    for i, seg in enumerate(SEGMENTS):
        node.handle("s", m.encode_segment(seg, i, len(SEGMENTS), 0), 0)
    node.handle("c", m.encode_json(m.MessageType.CONTROL, {"command": "activate"}, 0), 0)
    status = {"node": "plant", "state": "active", "warm_start": {"start_tick": 0}}
    node.handle(node.keys.start, m.encode_json(m.MessageType.STATUS, status, 0), 0)


def tick_messages():
    """(key kind, payload) of the run: each tick's SAMPLE then its τ(k); tick 150's sample is
    lost (NaN angle), tick 200's comes twice, τ(250) is beyond the limit, τ(300) is NaN."""
    out = []
    for k in range(N_TICKS):
        q = 0.1 + 0.2 * (1 - math.cos(k / 90)) + 1e-5 * math.sin(k * 1.7)
        qs = [q] * 6
        if k == 150:
            qs = [math.nan] * 6
        sample = m.encode_sample(k, k * PERIOD, k * PERIOD, 0, [0] * 6, qs, [math.nan] * 6)
        out.append(("sample", sample))
        if k == 200:
            out.append(("sample", sample))
        tau = [0.3 * math.sin(k / 40)] * 6
        if k == 250:
            tau = [1e4] * 6
        if k == 300:
            tau = [math.nan] * 6
        out.append(("torque", m.encode_torque(k, k * PERIOD, k * PERIOD + 0.0003, 0, tau, 0)))
    return out


def without_send_time(payload):
    return payload[: SEND_NS.start] + payload[SEND_NS.stop :]


def python_path(messages):
    """The joint on an in-process bus, through Node.handle: what it sends, and its records."""
    hub = "tick-path-python"
    transport = InProcTransport(TransportConfig(backend="inproc", hub=hub))
    peer = InProcTransport(TransportConfig(backend="inproc", hub=hub))
    sent = []
    peer.subscribe(m.KeySpace().joint_state(JOINT), lambda key, payload: sent.append(payload))
    peer.subscribe(m.KeySpace().command(JOINT), lambda key, payload: sent.append(payload))
    node = JointNode(JOINT, transport, SimConfig(period=PERIOD), RuntimeConfig(clock="realtime"))
    try:
        start(node)
        keys = {"sample": node.keys.sample, "torque": node.keys.torque}
        for kind, payload in messages:
            node.handle(keys[kind], payload, 0)
        return sent, {name: np.array(node.rec[name]) for name in JOINT_FIELDS}, dict(node.counters)
    finally:
        node.close()
        peer.close()


def compiled_path(messages):
    """The joint reading its inbox over mq:NS through the compiled path (own_receive), the
    dynamics server's and the plant's inboxes made here: what it sends, and its records."""
    ns = "tickpathtest"
    size = mq_transport.MESSAGE_SIZE
    inboxes = {
        who: posix_ipc.MessageQueue(
            queue_name(ns, who), posix_ipc.O_CREAT, max_messages=10, max_message_size=size
        )
        for who in ("dynamics", "plant")
    }
    control = InProcTransport(TransportConfig(backend="inproc", hub="tick-path-compiled"))
    mq = MqTransport(TransportConfig(mq_link=f"mq:{ns}", mq_node=f"joint{JOINT + 1}"), ("fieldbus", "wiring"))
    transport = LinkRouter(control, {"fieldbus": mq, "wiring": mq})
    node = JointNode(JOINT, transport, SimConfig(period=PERIOD), RuntimeConfig(clock="realtime"))
    sent = []
    try:
        receive, _ = node.own_receive(transport.claim_receive())
        assert node.tick_path is not None
        start(node)
        inbox = mq.queue_to(f"joint{JOINT + 1}")
        keys = {"sample": node.keys.sample, "torque": node.keys.torque}
        for kind, payload in messages:
            inbox.send(keys[kind].encode() + b"\0" + payload)
            assert receive(1.0) is True
            for queue in inboxes.values():
                while queue.current_messages:
                    sent.append(queue.receive(0)[0].partition(b"\0")[2])
        return sent, {name: np.array(node.rec[name]) for name in JOINT_FIELDS}, dict(node.counters)
    finally:
        node.close()
        for queue in inboxes.values():
            queue.unlink()
            queue.close()


def test_the_compiled_path_sends_and_records_what_the_python_path_does():
    messages = tick_messages()
    sent_py, rec_py, counters_py = python_path(messages)
    sent_c, rec_c, counters_c = compiled_path(messages)
    assert len(sent_c) == len(sent_py) == 2 * N_TICKS
    assert [without_send_time(p) for p in sent_c] == [without_send_time(p) for p in sent_py]
    for name, column in rec_py.items():
        if not name.endswith("_ns"):  # (arrival and send times differ)
            np.testing.assert_array_equal(rec_c[name], column, err_msg=name)
    # the compiled path took the steady ticks (the filter converges in ~100 samples, at the start
    # and after the lost sample) and handed the rest on, counted as the Python path counts
    assert counters_c["compiled_samples"] > N_TICKS // 2 and counters_c["compiled_torques"] > N_TICKS // 2
    assert counters_py["compiled_samples"] == counters_py["compiled_torques"] == 0
    for name in ("samples", "stale_samples", "bad_torques", "deadline_misses", "late_torques"):
        assert counters_c[name] == counters_py[name], name
    assert counters_c["stale_samples"] == 1 and counters_c["bad_torques"] == 1


def test_faults_on_a_link_keep_the_python_path_so_they_act():
    """A faulted link's messages must pass the injector's callbacks: no raw inbox under faults."""
    from bus.transports.faults import with_faults

    ns = "tickpathfaults"
    mq = MqTransport(TransportConfig(mq_link=f"mq:{ns}", mq_node="joint1"), ("fieldbus", "wiring"))
    try:
        assert mq.claim_receive() is not None and mq.raw_inbox() is not None
        faulty = with_faults(mq, {"wiring": {"drop": 0.5}}, 0, "joint1", "realtime", PERIOD)
        assert faulty is not mq and faulty.raw_inbox() is None
    finally:
        mq.close()
