"""Benchmark: what the eight nodes' heartbeats cost the supervisor, over zenoh, per message.

While the arm is active every node beats every 50 ms on its status key (160 beats a second
reach the supervisor). This starts eight publisher processes (named as the run's nodes, each
on its own key, zenoh peers on loopback, paced at --period) and measures this process's CPU
per message received, for --seconds each, four ways:

* floor: a bare zenoh subscriber whose callback does nothing: zenoh-python's delivery alone;
* loop alone: a real SupervisorNode and no publisher: its loop's own CPU (`pump`, idle: it
  looks at least every 20 ms), which the next two ways include;
* heartbeat: a real SupervisorNode fed HEARTBEATs (bus.wire.messages.encode_heartbeat), as the
  nodes beat while ACTIVE: filed from zenoh's thread (supervisor.inbox.InboxHandlers.file_beat),
  taken by its loop (`pump`) when it looks;
* status: the same SupervisorNode fed full STATUS (bus.node.Node.publish_status's JSON body of
  a joint, with its counters), as every beat was before 2026-12-22: into its inbox, a hand-off
  to its loop, decoded into a typed record there.

Per message: the way's CPU less the loop alone's, over the messages (the floor's: all of it). It
also prints each publisher's CPU per beat (the encode and the zenoh put). Figures are of this
machine on this day (the date is printed).

Usage: .venv/bin/python bench/heartbeat_cost.py [--seconds 10] [--period 50ms]
"""

from __future__ import annotations

import argparse
import datetime
import json
import math
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bus.model.config import RuntimeConfig, SimConfig  # noqa: E402
from bus.transports.faults import parse_duration  # noqa: E402
from bus.transports.transport import TransportConfig, open_transport  # noqa: E402
from bus.wire.messages import NODE_NAMES  # noqa: E402

NODES = NODE_NAMES[1:]  # the nodes that beat to the supervisor

#: one publisher (argv: NODE MODE HUB PERIOD SECONDS COUNTERS): beats on ddarm/status/NODE every
#: PERIOD s for SECONDS s (a HEARTBEAT, or a joint's STATUS with the COUNTERS named, a JSON list),
#: then prints its CPU per beat (µs) and exits
PUBLISHER = """
import json, os, sys, time
from bus.transports.transport import TransportConfig, open_transport
from bus.wire import messages as m
node, mode, hub = sys.argv[1:4]
period, seconds = float(sys.argv[4]), float(sys.argv[5])
counters = dict.fromkeys(json.loads(sys.argv[6]), 0)  # a joint's (bus.node's and its own)
with open_transport(TransportConfig(connect=(hub,), listen=("tcp/127.0.0.1:0",))) as bus:
    pub = bus.publisher(f"ddarm/status/{node}", reliable=True)
    time.sleep(1.0)  # linked
    seq, beats, cpu = 0, 0, 0
    end = time.monotonic() + seconds
    due = time.monotonic()
    while time.monotonic() < end:
        t0 = time.thread_time_ns()
        seq += 1
        if mode == "status":
            counters["samples"] += 25
            body = {"node": node, "state": "active", "seq": seq, "pid": os.getpid(), "host": "h",
                    "counters": dict(counters), "error": "", "segments": 12, "expected_segments": 12}
            pub.put(m.encode_json(m.MessageType.STATUS, body, time.monotonic_ns()))
        else:
            pub.put(m.encode_heartbeat(node, seq, seq if node == "plant" else None, time.monotonic_ns()))
        cpu += time.thread_time_ns() - t0
        beats += 1
        due = max(due + period, time.monotonic())  # (late: no catching up, as a node's heartbeat)
        time.sleep(max(0.0, due - time.monotonic()))
print(round(cpu / beats / 1e3, 1), flush=True)
"""


def measure(mode: str, seconds: float, period: float) -> dict[str, float]:
    """This process's CPU per message received (µs) and the publishers' per beat, for `mode`."""
    received = [0]
    from deploy.launch import free_port
    from joint_controllers.loop import JOINT_COUNTERS

    counters = json.dumps(["malformed", "wrong_version", *JOINT_COUNTERS])  # a joint's STATUS counters

    hub = f"tcp/127.0.0.1:{free_port()}"
    with open_transport(TransportConfig(listen=(hub,))) as bus:
        sup = None
        if mode == "floor":
            bus.subscribe("ddarm/status/*", lambda key, payload: received.__setitem__(0, received[0] + 1))
        else:
            from supervisor.node import SupervisorNode

            sup = SupervisorNode(bus, SimConfig(), RuntimeConfig(clock="realtime"), tempfile.mkdtemp())
            heard = sup.watchdog.heard

            def counted(node: str, arrived: float, watching: bool) -> None:  # each message heard
                received[0] += 1
                heard(node, arrived, watching)

            sup.watchdog.heard = counted  # type: ignore[method-assign]
        wire = "status" if mode == "status" else "heartbeat"
        pubs = [
            subprocess.Popen(
                [sys.executable, "-c", PUBLISHER, node, wire, hub, str(period), str(seconds + 2.0), counters],
                stdout=subprocess.PIPE,
                text=True,
                cwd=ROOT,
            )
            for node in (NODES if mode != "loop alone" else ())
        ]
        stop, warm = threading.Event(), threading.Event()
        try:
            if sup is None:
                time.sleep(2.0)  # linked, beating
            else:  # the loop running meanwhile: what came during the warm-up is taken before
                threading.Timer(2.0, warm.set).start()
                sup.pump(warm.is_set, 10.0, "the publishers to beat")
            count0 = received[0]
            cpu0, wall0 = time.process_time(), time.monotonic()
            if sup is None:
                time.sleep(seconds)
            else:
                threading.Timer(seconds, stop.set).start()
                sup.pump(stop.is_set, seconds + 5.0, "the benchmark's seconds")
            cpu, wall = time.process_time() - cpu0, time.monotonic() - wall0
            n = received[0] - count0
            beat_cpu = [float(p.communicate(timeout=seconds + 30)[0].split()[-1]) for p in pubs] or [math.nan]
        finally:
            for p in pubs:
                if p.poll() is None:
                    p.kill()
                    p.wait(timeout=10)
            if sup is not None:
                sup.close()
    return {
        "messages_per_s": round(n / wall, 1),
        "cpu_per_message_us": round(cpu / max(n, 1) * 1e6, 1),
        "cpu_share_of_a_core": round(cpu / wall, 4),
        "publisher_cpu_per_beat_us": None if not pubs else round(sorted(beat_cpu)[len(beat_cpu) // 2], 1),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=10.0, help="measured seconds per way (default 10)")
    ap.add_argument("--period", default="50ms", help="each publisher's beat period (default 50ms)")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args(argv)
    period = parse_duration(args.period)
    now = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(f"heartbeats of {len(NODES)} nodes every {args.period} to the supervisor over zenoh; {now}")
    results = {}
    for mode in ("floor", "loop alone", "heartbeat", "status"):
        print(f"  {mode} …", flush=True)
        results[mode] = measure(mode, args.seconds, period)
    idle = results["loop alone"]["cpu_share_of_a_core"]
    for mode in ("heartbeat", "status"):  # less the loop's own
        r = results[mode]
        if not r["messages_per_s"]:
            print(f"{mode}: no message arrived in {args.seconds:g} s (the publishers never linked)")
            return 1
        r["cpu_per_message_less_loop_us"] = round(
            (r["cpu_share_of_a_core"] - idle) / r["messages_per_s"] * 1e6, 1
        )
    print(
        "| way | messages/s | CPU (% of a core) | CPU per message (µs; less the loop alone's) "
        "| publisher CPU per beat (µs) |"
    )
    print("| --- | ---: | ---: | ---: | ---: |")
    for mode, r in results.items():
        per = r.get("cpu_per_message_less_loop_us", r["cpu_per_message_us"] if mode == "floor" else None)
        beat = r["publisher_cpu_per_beat_us"]
        cells = [f"{r['messages_per_s']:.0f}", f"{100 * r['cpu_share_of_a_core']:.1f}"]
        cells += ["—" if per is None else f"{per:.0f}", "—" if beat is None else f"{beat:.0f}"]
        print(f"| {mode} | " + " | ".join(cells) + " |")
    if args.json:
        args.json.write_text(json.dumps({"date": now, "period": args.period, "results": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
