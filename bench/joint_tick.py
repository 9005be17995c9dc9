"""Benchmark: the CPU of one joint's tick in its own code, back to back and as in the loop.

A joint board's tick is two handlers: the SAMPLE (Kalman update, the law, JOINT_STATE out) and
τ(k) (clamp, COMMAND out), each behind a decode. This drives a real JointNode (CT3, realtime
clock, the default options) through `Node.handle` on an in-process bus — no other process, no
syscall of a link — and measures the thread CPU (time.thread_time_ns) of the two handlers:

* back to back: tick after tick, caches warm;
* as in the loop: a sleep of one period T before the sample and of 0.3 ms before τ(k), as the
  process waits on its inbox in a realtime run: on this VM a CPU that has halted comes back to
  cold caches, and the same code costs several times its warm CPU;
* as in the loop, with the CPU latency limit held (bus.model.config.RealtimeKnobs.cpu_latency_us = 0,
  /dev/cpu_dma_latency: idle CPUs poll instead of halting; root only).

Each figure is the median of --rounds rounds of --ticks ticks. Figures are of this machine on
this day (the date is printed).

Usage: .venv/bin/python bench/joint_tick.py [--period 2ms] [--ticks 1000] [--rounds 3]
"""

from __future__ import annotations

import argparse
import datetime
import math
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import deploy  # noqa: E402, F401  (one BLAS thread per process, before numpy loads)
from bus.model.config import RuntimeConfig, SimConfig  # noqa: E402
from bus.model.segments import Segment  # noqa: E402
from bus.transports.inproc import InProcTransport  # noqa: E402
from bus.transports.transport import TransportConfig  # noqa: E402
from bus.wire import messages as m  # noqa: E402
from deploy.cli import parse_duration  # noqa: E402
from deploy.roles import hold_cpu_latency  # noqa: E402
from joint_controllers.node import JointNode  # noqa: E402

TORQUE_AFTER_S = 0.0003  # the wait for τ(k) after the sample in the loop (a CT tick's p50 or so)


def active_joint(
    period: float,
    n_ticks: int,
    runtime: RuntimeConfig | None = None,
    hub: str = "bench-joint-tick",
    joint: int = 0,
) -> JointNode:
    """Joint `joint` (0-based; default joint 1) on an inproc bus (`hub`), configured and active
    for CT3 on a hold at 0 rad for n_ticks rows, its warm start over at tick 0; `runtime`
    defaults to the realtime clock's (tests/test_yield_after_send.py and
    tests/test_joint_inline_reads.py drive it too)."""
    transport = InProcTransport(TransportConfig(backend="inproc", hub=hub))
    node = JointNode(joint, transport, SimConfig(period=period), runtime or RuntimeConfig(clock="realtime"))
    control = {"label": "00-CT3", "scheme": "CT3", "n_ticks": n_ticks, "q0": [0.0] * 6, "segments": [1] * 6}
    node.handle("c", m.encode_json(m.MessageType.CONTROL, {"command": "configure", **control}, 0), 0)
    node.handle("s", m.encode_segment(Segment(joint, 0.0, 1e6, (0.0,) * 6), 0, 1, 0), 0)
    node.handle("c", m.encode_json(m.MessageType.CONTROL, {"command": "activate"}, 0), 0)
    start = {"node": "plant", "state": "active", "warm_start": {"start_tick": 0}}
    node.handle(node.keys.start, m.encode_json(m.MessageType.STATUS, start, 0), 0)
    return node


def measure(period: float, ticks: int, rounds: int, gap: bool) -> float:
    """Median over `rounds` of the mean thread CPU (µs) of one tick's two handlers."""
    n_ticks = (rounds + 1) * ticks
    node = active_joint(period, n_ticks)
    keys = node.keys
    samples = [
        m.encode_sample(k, k * period, k * period, 0, [0] * 6, [1e-4 * math.sin(k / 50)] * 6, [math.nan] * 6)
        for k in range(n_ticks)
    ]
    torques = [m.encode_torque(k, k * period, k * period, 0, [0.1] * 6, 0) for k in range(n_ticks)]
    for k in range(ticks):  # the filter converges, the code is loaded: not measured
        node.handle(keys.sample, samples[k], time.monotonic_ns())
        node.handle(keys.torque, torques[k], time.monotonic_ns())
    means = []
    for r in range(1, rounds + 1):
        total = 0
        for k in range(r * ticks, (r + 1) * ticks):
            if gap:
                time.sleep(period)
            t0 = time.thread_time_ns()
            node.handle(keys.sample, samples[k], time.monotonic_ns())
            t1 = time.thread_time_ns()
            if gap:
                time.sleep(TORQUE_AFTER_S)
            t2 = time.thread_time_ns()
            node.handle(keys.torque, torques[k], time.monotonic_ns())
            total += t1 - t0 + time.thread_time_ns() - t2
        means.append(total / ticks / 1e3)
    assert node.counters["deadline_misses"] == 0 and node.counters["samples"] == n_ticks
    node.close()
    return statistics.median(means)


def tick_bench_cli(doc: str, argv: list[str] | None) -> tuple[argparse.Namespace, float, str]:
    """The command line of a role's tick benchmark (this one, bench/plant_tick.py): --period,
    --ticks, --rounds parsed from argv; returns (the arguments, T in s, the UTC date and time)."""
    p = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--period", default="2ms", help="the control period T (default %(default)s)")
    p.add_argument("--ticks", type=int, default=1000, help="ticks per round (default %(default)s)")
    p.add_argument("--rounds", type=int, default=3, help="rounds; the median is shown (default %(default)s)")
    args = p.parse_args(argv)
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    return args, parse_duration(args.period), when


def main(argv: list[str] | None = None) -> int:
    args, period, when = tick_bench_cli(__doc__ or "", argv)
    print(f"a joint's tick (CT3: SAMPLE + τ(k) handlers), thread CPU per tick; {when}; T = {args.period}")
    warm = measure(period, args.ticks, args.rounds, gap=False)
    loop = measure(period, args.ticks, args.rounds, gap=True)
    held = hold_cpu_latency(0)
    loop_held = measure(period, args.ticks, args.rounds, gap=True) if held == "0 us" else math.nan
    print("| how | CPU per tick (µs) |\n| --- | ---: |")
    print(f"| back to back (warm) | {warm:.1f} |")
    print(
        f"| as in the loop (a sleep of T before the sample, {TORQUE_AFTER_S * 1e3:g} ms before τ)"
        f" | {loop:.1f} |"
    )
    print(f"| as in the loop, CPU latency limit 0 µs held ({held}) | {loop_held:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
