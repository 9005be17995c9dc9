"""The same-host link over POSIX message queues (bus.transports.mq_transport): routing by the key table,
wildcard subscriptions, a full inbox counted as a drop (never a blocked send), namespaces that
never cross, and the queues of a dead run removed before the next."""

import contextlib
import os
import signal
import subprocess
import sys
import time

import posix_ipc
import pytest

from bus.transports import mq_transport
from bus.transports.mq_transport import MqTransport, clean_stale, queue_name, receivers
from bus.transports.transport import TransportConfig
from bus.wire.messages import KeySpace

KEYS = KeySpace()


@pytest.fixture(autouse=True)
def registry(tmp_path, monkeypatch):
    monkeypatch.setattr(mq_transport, "REGISTRY_DIR", tmp_path / "registry")


def link(namespace, node, name="fieldbus"):
    return MqTransport(TransportConfig(mq_link=f"mq:{namespace}", mq_node=node), name)


@contextlib.contextmanager
def joint1_and_an_unread_dynamics_inbox(ns, depth):
    """Joint 1's link and the dynamics server's inbox, `depth` messages deep, made here and never
    read (as a dead or stuck server leaves it); both closed, the inbox unlinked, after."""
    sender = link(ns, "joint1")
    inbox = posix_ipc.MessageQueue(
        queue_name(ns, "dynamics"),
        posix_ipc.O_CREAT,
        max_messages=depth,
        max_message_size=mq_transport.MESSAGE_SIZE,
    )
    try:
        yield sender, inbox
    finally:
        sender.close()
        inbox.unlink()
        inbox.close()


def wait_for(predicate, timeout=5.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end and not predicate():
        time.sleep(0.005)
    return predicate()


def test_receivers_follow_the_key_table():
    assert receivers(KEYS.sample) == tuple(f"joint{j}" for j in range(1, 7))
    assert receivers(KEYS.torque) == receivers(KEYS.sample)
    assert receivers(KEYS.command(2)) == ("plant",) and receivers(KEYS.joint_state(5)) == ("dynamics",)
    assert receivers(KEYS.segment(3)) == ("joint4",)
    with pytest.raises(ValueError):
        receivers(KEYS.control)


def test_a_message_reaches_every_reader_of_its_key_and_wildcards_match(tmp_path):
    ns = f"t{os.getpid()}a"
    dyn, j1, j2 = link(ns, "dynamics"), link(ns, "joint1"), link(ns, "joint2")
    got = {"dynamics": [], "joint1": [], "joint2": []}
    try:
        dyn.subscribe(KEYS.joint_state_all, lambda k, p: got["dynamics"].append((k, p)))
        j1.subscribe(KEYS.torque, lambda k, p: got["joint1"].append((k, p)))
        j2.subscribe(KEYS.torque, lambda k, p: got["joint2"].append((k, p)))
        j1.publisher(KEYS.joint_state(0)).put(b"state of joint 1")
        j2.publisher(KEYS.joint_state(1)).put(b"state of joint 2")
        dyn.publisher(KEYS.torque).put(b"tau")
        assert wait_for(lambda: len(got["dynamics"]) == 2 and got["joint1"] and got["joint2"])
        assert sorted(got["dynamics"]) == [
            (KEYS.joint_state(0), b"state of joint 1"),
            (KEYS.joint_state(1), b"state of joint 2"),
        ]
        assert got["joint1"] == got["joint2"] == [(KEYS.torque, b"tau")]
    finally:
        for t in (dyn, j1, j2):
            t.close()
    with pytest.raises(posix_ipc.ExistentialError):  # each node unlinked its inbox
        posix_ipc.MessageQueue(queue_name(ns, "dynamics"))
    with pytest.raises(posix_ipc.ExistentialError):  # and a sender never creates another's:
        posix_ipc.MessageQueue(queue_name(ns, "joint3"))  # τ to absent joints 3-6 was a drop


def test_a_full_inbox_is_a_counted_drop_not_a_blocked_send():
    with joint1_and_an_unread_dynamics_inbox(f"t{os.getpid()}b", 4) as (sender, inbox):
        pub = sender.publisher(KEYS.joint_state(0), reliable=False)
        started = time.monotonic()
        for _ in range(10):  # nobody reads the dynamics' inbox (4 deep here)
            pub.put(b"x")
        assert time.monotonic() - started < 0.5
        assert inbox.current_messages == 4 and sender.drops == {"fieldbus": {"dynamics": 6}}
        assert sender.stats()["drops"] == {"dynamics": 6}


def test_a_reliable_put_waits_once_on_an_inbox_nobody_reads_then_tries_it_without_a_wait(monkeypatch):
    """Lockstep's reliable sends: a full inbox is waited on up to RELIABLE_WAIT_S; one that made
    the sender wait that long in vain (its reader dead) is then tried without a wait, each put a
    counted drop, until it takes a message again: then the sender waits on it as before."""
    monkeypatch.setattr(mq_transport, "RELIABLE_WAIT_S", 0.05)
    sends = []
    with joint1_and_an_unread_dynamics_inbox(f"t{os.getpid()}r", 2) as (sender, inbox):
        pub = sender.publisher(KEYS.joint_state(0), reliable=True)
        real_send = pub.targets[0].send
        pub.targets[0] = type("Spy", (), {"send": lambda _, m, t: (sends.append(t), real_send(m, t))})()
        for _ in range(2):
            pub.put(b"in")
        assert inbox.current_messages == 2 and not sender.stalled
        pub.put(b"waited on")  # full: waits RELIABLE_WAIT_S, then a drop
        assert sender.stalled == {"dynamics"} and sender.drops == {"fieldbus": {"dynamics": 1}}
        for _ in range(3):
            pub.put(b"not waited on")
        assert sends == [0.05, 0.05, 0.05, 0, 0, 0]  # (seconds: the wait each send was given)
        assert sender.drops == {"fieldbus": {"dynamics": 4}} and inbox.current_messages == 2
        inbox.receive(0)  # read again: room for one
        pub.put(b"taken")
        assert not sender.stalled and inbox.current_messages == 2
        pub.put(b"waited on again")
        assert sends[-2:] == [0, 0.05] and sender.stalled == {"dynamics"}


def test_a_signal_during_a_reliable_put_is_a_counted_drop_and_its_handler_runs(monkeypatch):
    monkeypatch.setattr(mq_transport, "RELIABLE_WAIT_S", 2.0)
    handled = []
    previous = signal.signal(signal.SIGALRM, lambda signum, frame: handled.append(signum))
    try:
        with joint1_and_an_unread_dynamics_inbox(f"t{os.getpid()}i", 1) as (sender, _):
            pub = sender.publisher(KEYS.joint_state(0), reliable=True)
            pub.put(b"in")
            signal.setitimer(signal.ITIMER_REAL, 0.05)
            pub.put(b"interrupted")  # posix_ipc's SignalError: not raised to the node
            assert handled == [signal.SIGALRM] and sender.drops == {"fieldbus": {"dynamics": 1}}
            assert not sender.stalled  # (not waited on in vain: its reader may be alive)
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def test_a_signal_during_the_inbox_wait_is_a_wake_up_with_nothing_and_its_handler_runs():
    ns = f"t{os.getpid()}s"
    dyn = link(ns, "dynamics")
    handled = []
    previous = signal.signal(signal.SIGALRM, lambda signum, frame: handled.append(signum))
    try:
        receive_one, _ = dyn.claim_receive()
        signal.setitimer(signal.ITIMER_REAL, 0.05)
        started = time.monotonic()
        assert receive_one(2.0) is False  # posix_ipc's SignalError: not raised to the node's loop
        assert time.monotonic() - started < 1.0 and handled == [signal.SIGALRM]
        dyn.publisher(KEYS.joint_state(0)).put(b"state")  # (to itself: the inbox still works)
        assert receive_one(2.0) is True
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
        dyn.close()


def test_the_short_path_of_a_key_with_one_subscription_follows_every_subscribe_and_unsubscribe():
    ns = f"t{os.getpid()}c"
    dyn = link(ns, "dynamics")
    got = []
    try:
        receive_one, _ = dyn.claim_receive()
        pub = dyn.publisher(KEYS.joint_state(2))  # (to its own inbox)
        first = dyn.subscribe(KEYS.joint_state_all, lambda k, p: got.append(("all", k, p)))
        for payload in (b"1", b"2"):  # the second by the short path
            pub.put(payload)
            assert receive_one(2.0) is True
        second = dyn.subscribe(KEYS.joint_state(2), lambda k, p: got.append(("three", k, p)))
        pub.put(b"3")
        assert receive_one(2.0) is True
        first.close()
        pub.put(b"4")
        assert receive_one(2.0) is True
        second.close()
        pub.put(b"5")
        assert receive_one(2.0) is True
        key = KEYS.joint_state(2)
        assert got == [("all", key, b"1"), ("all", key, b"2"), ("all", key, b"3"), ("three", key, b"3")] + [
            ("three", key, b"4")
        ]
    finally:
        dyn.close()


def test_two_namespaces_never_cross():
    a, b = link(f"t{os.getpid()}c", "dynamics"), link(f"t{os.getpid()}d", "dynamics")
    got_a, got_b = [], []
    try:
        a.subscribe(KEYS.joint_state_all, lambda k, p: got_a.append(p))
        b.subscribe(KEYS.joint_state_all, lambda k, p: got_b.append(p))
        sender = link(f"t{os.getpid()}c", "joint3")
        sender.publisher(KEYS.joint_state(2)).put(b"for run c")
        assert wait_for(lambda: got_a == [b"for run c"])
        time.sleep(0.1)
        assert got_b == []
        sender.close()
    finally:
        a.close()
        b.close()


def test_the_queues_of_a_killed_process_are_removed_before_the_next_run(tmp_path):
    """A process with an inbox is killed (-9): its queue survives it, until clean_stale()."""
    ns = f"t{os.getpid()}e"
    code = (
        "import sys, time; from pathlib import Path; from bus.transports import mq_transport as mq; "
        f"mq.REGISTRY_DIR = Path({str(mq_transport.REGISTRY_DIR)!r}); "
        "from bus.transports.transport import TransportConfig; "
        f"t = mq.MqTransport(TransportConfig(mq_link='mq:{ns}', mq_node='plant'), 'wiring'); "
        "print('up', flush=True); time.sleep(60)"
    )
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "up"
        assert clean_stale() == []  # alive: kept
        proc.kill()
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    name = queue_name(ns, "plant")
    posix_ipc.MessageQueue(name).close()  # it survived the kill -9
    assert name in clean_stale()
    with pytest.raises(posix_ipc.ExistentialError):
        posix_ipc.MessageQueue(name)
