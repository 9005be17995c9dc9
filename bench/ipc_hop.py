"""Benchmark: one same-host hop of tick data, per IPC primitive, with no code of ddarm's.

A ping-pong between two Python processes, paced at the control period (a round every T, both
sides asleep between rounds, as a joint and the plant are in a tick): the initiator sends a
64-byte message, the echo process wakes on it and sends it back. For each primitive, the round
trip's p50 / p99 (µs) and the CPU of both processes per round trip (µs, from /proc), under the
runs' knobs (SCHED_FIFO at --sched-fifo, the CPU latency limit held: bus.model.config.RealtimeKnobs):

* mq        POSIX message queues (posix-ipc, the runtime's same-host transport): a blocking
            receive on one's own inbox, a non-blocking send into the other's;
* udp       loopback UDP sockets, blocking recv (the floor chain's primitive);
* iceoryx2  (if installed: `pip install iceoryx2`, not a dependency) publish-subscribe with a
            ctypes payload plus an event service per direction: the receiver waits on its
            listener, then takes the sample; the sender publishes, then notifies.

What a primitive costs per hop bounds what the runtime could gain by moving to it: a CT tick is
14 messages into 24 deliveries. Figures are of this machine on this day (the date is printed).

Usage: .venv/bin/python bench/ipc_hop.py [--period 2ms] [--rounds 3000] [--what mq,udp,iceoryx2]
"""

from __future__ import annotations

import argparse
import datetime
import os
import socket
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

from bench.shortest_period import cpu_of, set_fifo  # noqa: E402
from bus.model.config import RealtimeKnobs  # noqa: E402
from deploy.cli import parse_duration  # noqa: E402
from deploy.roles import hold_cpu_latency  # noqa: E402

PAYLOAD = bytes(64)
STOP = b"\xff" * 64


# -- each primitive: (open for side 0 or 1) → (send, receive) ------------------------------------


def _mq(tag: str, side: int):
    import posix_ipc

    mine = posix_ipc.MessageQueue(
        f"/ipchop.{tag}.{side}", posix_ipc.O_CREAT, max_messages=8, max_message_size=128
    )
    while True:
        try:
            theirs = posix_ipc.MessageQueue(f"/ipchop.{tag}.{1 - side}")
            break
        except posix_ipc.ExistentialError:
            time.sleep(0.01)

    def close() -> None:
        mine.close()
        theirs.close()
        try:
            mine.unlink()
        except posix_ipc.ExistentialError:
            pass

    return (lambda b: theirs.send(b, timeout=0)), (lambda: mine.receive()[0]), close


def _udp(tag: str, side: int):
    base = 40000 + int(tag) % 20000
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", base + side))
    peer = ("127.0.0.1", base + 1 - side)
    if side == 0:  # the echo side may not be bound yet: ping until it answers
        s.settimeout(0.05)
        while True:
            s.sendto(PAYLOAD, peer)
            try:
                s.recv(128)
                break
            except TimeoutError:
                continue
        s.settimeout(None)
    return (lambda b: s.sendto(b, peer)), (lambda: s.recv(128)), s.close


def _iceoryx2(tag: str, side: int):
    import ctypes

    import iceoryx2 as iox2

    class Message(ctypes.Structure):
        _fields_ = [("data", ctypes.c_uint8 * 64)]

    node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)

    def service(direction: int):
        name = iox2.ServiceName.new(f"ipchop/{tag}/{direction}")
        data = node.service_builder(name).publish_subscribe(Message).open_or_create()
        event = (
            node.service_builder(iox2.ServiceName.new(f"ipchop/{tag}/{direction}/ev"))
            .event()
            .open_or_create()
        )
        return data, event

    out_data, out_event = service(side)
    in_data, in_event = service(1 - side)
    publisher, notifier = out_data.publisher_builder().create(), out_event.notifier_builder().create()
    subscriber, listener = in_data.subscriber_builder().create(), in_event.listener_builder().create()
    time.sleep(0.5)  # both sides' ports connected

    def send(b: bytes) -> None:
        sample = publisher.loan_uninit()
        message = Message()
        ctypes.memmove(message.data, b, len(b))
        sample.write_payload(message).send()
        notifier.notify()

    def receive() -> bytes:
        while True:
            sample = subscriber.receive()
            if sample is not None:
                return bytes(sample.payload().contents.data)
            listener.blocking_wait()

    return send, receive, (lambda: None)


PRIMITIVES = {"mq": _mq, "udp": _udp, "iceoryx2": _iceoryx2}


def measure(what: str, period: float, rounds: int, sched_fifo: int) -> dict[str, float]:
    """Round trips of `what` paced at `period`: p50/p99 (µs), CPU of both sides per round (µs)."""
    tag = str(os.getpid())
    pid = os.fork()
    if pid == 0:  # the echo side
        try:
            set_fifo(sched_fifo)
            send, receive, close = PRIMITIVES[what](tag, 1)
            while True:
                b = receive()
                if b == STOP:
                    break
                send(b)
            close()
        finally:
            os._exit(0)
    set_fifo(sched_fifo)
    send, receive, close = PRIMITIVES[what](tag, 0)
    try:
        for _ in range(100):  # both sides up, the code loaded
            send(PAYLOAD)
            receive()
        rtt = np.empty(rounds)
        cpu0 = cpu_of([pid]) + time.process_time()
        due = time.perf_counter_ns()
        for i in range(rounds):
            due += round(period * 1e9)
            time.sleep(max(0.0, (due - time.perf_counter_ns()) / 1e9))
            t0 = time.perf_counter_ns()
            send(PAYLOAD)
            receive()
            rtt[i] = (time.perf_counter_ns() - t0) / 1e3
        cpu = cpu_of([pid]) + time.process_time() - cpu0
        send(STOP)
    finally:
        os.waitpid(pid, 0)
        close()
    return {
        "p50_us": round(float(np.percentile(rtt, 50)), 1),
        "p99_us": round(float(np.percentile(rtt, 99)), 1),
        "cpu_us_per_round": round(cpu / rounds * 1e6, 1),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--period", default="2ms", help="the pace of the rounds (default %(default)s)")
    p.add_argument("--rounds", type=int, default=3000, help="round trips per primitive (default %(default)s)")
    p.add_argument(
        "--what", default="mq,udp,iceoryx2", help="primitives, comma-separated (default %(default)s)"
    )
    p.add_argument(
        "--sched-fifo",
        type=int,
        default=RealtimeKnobs.sched_fifo,
        help="SCHED_FIFO priority, 0: off (default %(default)s)",
    )
    args = p.parse_args(argv)
    period = parse_duration(args.period)
    knob = RealtimeKnobs.cpu_latency_us
    held = hold_cpu_latency(knob) if knob is not None else "off"
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(
        f"one same-host hop, a ping-pong paced at {args.period}; {when}; "
        f"SCHED_FIFO {args.sched_fifo or 'off'}; CPU latency limit {held}"
    )
    print(
        "| primitive | round trip p50 / p99 (µs) | CPU of both sides per round trip (µs) |\n"
        "| --- | ---: | ---: |"
    )
    for what in args.what.split(","):
        if what == "iceoryx2":
            try:
                import iceoryx2  # noqa: F401
            except ImportError:
                print("| iceoryx2 | not installed (`pip install iceoryx2`) | |")
                continue
        r = measure(what, period, args.rounds, args.sched_fifo)
        print(f"| {what} | {r['p50_us']:.0f} / {r['p99_us']:.0f} | {r['cpu_us_per_round']:.1f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
