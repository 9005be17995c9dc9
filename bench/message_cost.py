"""Benchmark: the CPU one message costs on this host, over Eclipse Zenoh and over a raw UDP socket.

The distributed controller's realtime figures are bounded by how much CPU its messages take: a CT
tick moves 14 messages (1 sample, 6 joint states, 1 torque, 6 commands) into 24 deliveries (the
sample and the torque reach six joints each), all on the same host. This measures, without any of
ddarm's code, what one send and one delivery cost, paced at the control period as the runtime
sends them:

* receive: a receiver subprocess (a zenoh peer subscribed with a Python callback, or a UDP socket
  in a blocking ``recv`` loop) counts the CPU time of its whole process (all threads: zenoh's
  runtime included, from ``getrusage``) from its first to its last measured message, divided by
  the messages it got;
* send: the sender paces ``count`` periods on absolute deadlines twice, once without sending and
  once sending one message per period; the difference of its process CPU time over ``count`` is
  the cost of one put (the pacing wake-ups, which any sender pays anyway, cancel out).

Both payloads are 64 bytes (about a SAMPLE message without its six counts). From the figures,
``cpu_demand`` gives the CPU a CT tick's messages need, against the 2 cores × T there are.

Usage: .venv/bin/python bench/message_cost.py [--period 2ms] [--count 3000] [--what zenoh,udp]
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import select
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.baseline import (  # noqa: E402
    _free_port,
    _publisher_options,
    _stderr_tail,
    _stop,
    _wait_until,
    _zenoh_config,
    parse_period,
)

KEY = "ddarm/bench/cost"
RECEIVER_FLAG = "--receiver"
PAYLOAD_BYTES = 64
# message header: kind (0 = warm-up, 1 = measured), sequence number
_HEADER = struct.Struct("<BQ")
_WARMUP, _MEASURED = 0, 1

#: One CT tick of the runtime: (sends, deliveries). The plant's sample and the dynamics server's
#: τ(k) each reach six joints; six joint states reach the dynamics server; six commands the plant.
CT_TICK_MESSAGES = (1 + 6 + 1 + 6, 6 + 6 + 6 + 6)
#: One IJC tick: the sample to six joints, six commands to the plant.
IJC_TICK_MESSAGES = (1 + 6, 6 + 6)


def process_cpu_s() -> float:
    """CPU time (user + system) of this whole process, all threads, s."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _receiver_main(transport: str, port: int, count: int) -> int:
    """The receiving side: print READY, then WARM at the first warm-up message, then, after `count`
    measured messages or when stdin closes, one JSON line {"received", "cpu_s"}."""
    import threading

    got = [0]
    cpu0 = [0.0]
    cpu1 = [0.0]
    warm = threading.Event()
    done = threading.Event()

    def on_payload(payload: bytes) -> None:
        kind, _ = _HEADER.unpack_from(payload)
        if kind != _MEASURED:
            if not warm.is_set():
                warm.set()
                print("WARM", flush=True)
            return
        if got[0] == 0:
            cpu0[0] = process_cpu_s()  # from the first measured message on
        got[0] += 1
        cpu1[0] = process_cpu_s()
        if got[0] >= count:
            done.set()

    def wait_for_end() -> None:
        try:
            while not done.is_set() and os.read(0, 1):  # raw: no buffer lock at exit
                pass
        except OSError:
            pass
        done.set()

    threading.Thread(target=wait_for_end, daemon=True).start()
    if transport == "zenoh":
        import zenoh

        with zenoh.open(_zenoh_config(listen=f"tcp/127.0.0.1:{port}")) as session:
            sub = session.declare_subscriber(KEY, lambda s: on_payload(s.payload.to_bytes()))
            print("READY", flush=True)
            done.wait()
            sub.undeclare()
    else:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:
            sock.bind(("127.0.0.1", port))
            sock.settimeout(0.1)
            print("READY", flush=True)
            while not done.is_set():
                try:
                    on_payload(sock.recv(4096))
                except TimeoutError:
                    continue
    # the first message's CPU is not its own: (n - 1) intervals between n messages
    n = got[0]
    print(json.dumps({"received": n, "cpu_s": cpu1[0] - cpu0[0] if n > 1 else 0.0}), flush=True)
    return 0


class _Lines:
    """The receiver's stdout, line by line, with timeouts (raw reads: no buffering to fool select)."""

    def __init__(self, proc: subprocess.Popen) -> None:
        assert proc.stdout is not None
        self.fd = proc.stdout.fileno()
        self.buf = b""

    def wait_for(self, word: str, timeout_s: float) -> str | None:
        """The first line that contains `word` within timeout_s (earlier lines are dropped), or None
        (also at end of file)."""
        deadline = time.monotonic() + timeout_s
        while True:
            while b"\n" in self.buf:
                line, self.buf = self.buf.split(b"\n", 1)
                if word.encode() in line:
                    return line.decode(errors="replace")
            remaining = deadline - time.monotonic()
            if remaining < 0:
                return None
            r, _, _ = select.select([self.fd], [], [], remaining)
            if r:
                chunk = os.read(self.fd, 4096)
                if not chunk:
                    return None
                self.buf += chunk


def measure(transport: str, period_s: float, count: int, *, ready_timeout_s: float = 15.0) -> dict:
    """CPU per send and per delivery of `transport` ("zenoh" or "udp"), paced at `period_s`.

    Returns {"transport", "period_s", "count", "received", "receive_cpu_us", "send_cpu_us",
    "receiver_pid", "receiver_returncode"}.
    Raises RuntimeError if the receiver does not come up or answer; it is always stopped and
    reaped before returning or raising."""
    if transport not in ("zenoh", "udp"):
        raise ValueError(f"transport must be zenoh or udp, not {transport!r}")
    port = _free_port()
    cmd = [sys.executable, str(Path(__file__).resolve()), RECEIVER_FLAG, transport]
    cmd += ["--port", str(port), "--count", str(count)]
    errlog = tempfile.TemporaryFile()
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=errlog)
    period_ns = round(period_s * 1e9)
    pad = bytes(PAYLOAD_BYTES - _HEADER.size)
    lines = _Lines(proc)
    try:
        if lines.wait_for("READY", ready_timeout_s) is None:
            raise RuntimeError(f"{transport} receiver did not start{_stderr_tail(errlog)}")
        session = sock = None
        if transport == "zenoh":
            import zenoh

            session = zenoh.open(_zenoh_config(connect=f"tcp/127.0.0.1:{port}"))
            pub = session.declare_publisher(KEY, **_publisher_options(True, True))
            put = pub.put
        else:
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.connect(("127.0.0.1", port))
            put = sock.send
        try:
            _warm_up(lines, put, pad, ready_timeout_s, transport, errlog)
            idle_cpu = _paced(period_ns, count, None, pad)
            send_cpu = _paced(period_ns, count, put, pad)
            time.sleep(0.2)  # the last messages' delivery
        finally:
            if session is not None:
                pub.undeclare()
                session.close()
            if sock is not None:
                sock.close()
        assert proc.stdin is not None
        proc.stdin.close()  # ends the receiver if some messages were dropped
        line = lines.wait_for("received", 10.0)
        if line is None:
            raise RuntimeError(f"{transport} receiver gave no result{_stderr_tail(errlog)}")
        result = json.loads(line)
    finally:
        _stop(proc)
        errlog.close()
    received = int(result["received"])
    return {
        "transport": transport,
        "period_s": period_s,
        "count": count,
        "received": received,
        "receive_cpu_us": round(result["cpu_s"] / max(1, received - 1) * 1e6, 1),
        "send_cpu_us": round((send_cpu - idle_cpu) / count * 1e6, 1),
        "receiver_pid": proc.pid,
        "receiver_returncode": proc.returncode,
    }


def _warm_up(lines: _Lines, put, pad: bytes, timeout_s: float, transport: str, errlog) -> None:
    """Send warm-up messages every 20 ms until the receiver says it got one (links, declarations)."""
    deadline = time.monotonic() + timeout_s
    i = 0
    while time.monotonic() < deadline:
        put(_HEADER.pack(_WARMUP, i) + pad)
        i += 1
        if lines.wait_for("WARM", 0.02) is not None:
            return
    raise RuntimeError(f"{transport} receiver got no message within {timeout_s:g} s{_stderr_tail(errlog)}")


def _paced(period_ns: int, count: int, put, pad: bytes) -> float:
    """Process CPU seconds of `count` periods on absolute deadlines, sending one message per period
    with `put` (or nothing when put is None). Sleeps to ~100 µs before each deadline, then spins."""
    t0 = time.perf_counter_ns() + period_ns
    cpu0 = process_cpu_s()
    for k in range(count):
        _wait_until(t0 + k * period_ns, 100_000)
        if put is not None:
            put(_HEADER.pack(_MEASURED, k) + pad)
    return process_cpu_s() - cpu0


def cpu_demand(cost: dict, period_s: float, cores: int | None = None) -> dict:
    """The CPU a CT and an IJC tick's messages need on this host at `cost`'s per-message figures
    (sends × send_cpu + deliveries × receive_cpu), in µs, against the `cores` × T of CPU a period
    has (cores: os.cpu_count() by default), and that as a fraction."""
    cores = cores or os.cpu_count() or 1
    budget_us = cores * period_s * 1e6
    out: dict = {"cores": cores, "budget_us": round(budget_us, 1)}
    for name, (sends, deliveries) in (("CT", CT_TICK_MESSAGES), ("IJC", IJC_TICK_MESSAGES)):
        need = sends * cost["send_cpu_us"] + deliveries * cost["receive_cpu_us"]
        out[name] = {
            "sends": sends,
            "deliveries": deliveries,
            "cpu_us": round(need, 1),
            "fraction": round(need / budget_us, 3),
        }
    return out


def format_table(results: list[dict], period_s: float) -> str:
    lines = [
        f"CPU per message on this host ({os.cpu_count()} cores), paced at T = {period_s * 1e3:g} ms, "
        f"{PAYLOAD_BYTES}-byte payloads",
        "",
        "| transport | send (µs CPU) | delivery (µs CPU) | received | CT tick's messages (µs CPU) "
        "| of 2 cores × T | IJC tick's | of 2 cores × T |",
        "| :-- | --: | --: | --: | --: | --: | --: | --: |",
    ]
    for r in results:
        d = cpu_demand(r, period_s)
        lines.append(
            f"| {r['transport']} | {r['send_cpu_us']} | {r['receive_cpu_us']} | {r['received']}/{r['count']} "
            f"| {d['CT']['cpu_us']} | {100 * d['CT']['fraction']:.0f} % "
            f"| {d['IJC']['cpu_us']} | {100 * d['IJC']['fraction']:.0f} % |"
        )
    lines += [
        "",
        f"a CT tick: {CT_TICK_MESSAGES[0]} sends, {CT_TICK_MESSAGES[1]} deliveries; "
        f"an IJC tick: {IJC_TICK_MESSAGES[0]} sends, {IJC_TICK_MESSAGES[1]} deliveries",
    ]
    return "\n".join(lines)


def main(period_s: float, count: int, what: list[str], progress: bool = True) -> list[dict]:
    results = []
    for transport in what:
        if progress:
            print(
                f"[message_cost] {transport}: 2 × {count} periods of {period_s * 1e3:g} ms …", file=sys.stderr
            )
        results.append(measure(transport, period_s, count))
    return results


def _cli(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="bench/message_cost.py",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--period", type=parse_period, default=0.002, help="pacing period (default 2ms)")
    p.add_argument("--count", type=int, default=3000, help="messages per measurement (default 3000)")
    p.add_argument("--what", default="zenoh,udp", help="zenoh, udp, or zenoh,udp (default)")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.add_argument(RECEIVER_FLAG, choices=("zenoh", "udp"), help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.count < 2:
        p.error("--count must be at least 2")
    if a.receiver:
        return _receiver_main(a.receiver, a.port, a.count)
    what = [w.strip() for w in a.what.split(",") if w.strip()]
    bad = [w for w in what if w not in ("zenoh", "udp")]
    if bad or not what:
        p.error(f"--what takes zenoh and/or udp, not {a.what!r}")
    results = main(a.period, a.count, what)
    print(json.dumps(results, indent=2) if a.json else format_table(results, a.period))
    return 0


if __name__ == "__main__":
    sys.exit(_cli())
