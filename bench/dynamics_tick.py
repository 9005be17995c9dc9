"""Benchmark: the dynamics server's work for one tick, in process: decode + inverse dynamics + encode.

Per call, what the dynamics server does for one tick k, through its own code: the six
JOINT_STATE messages into `DynamicsNode.handle` one after the other (each read and filed in tick
k's slot by the compiled tick path, dynamics_server.tick_codec; the sixth completes it), then τ(k)
for CT3 (one pass of Pinocchio's RNEA, τ = M̃u + C̃v + g̃) encoded into the TORQUE message and
handed to the link.
A call is timed (time.perf_counter_ns) from before the first state's `handle` to the hand-off:
the node's publisher here stamps the instant it is given the payload (the link's own send is
not the server's work, and is not timed); the records after the send are not timed either.
The node is a real DynamicsNode (realtime clock, default options) on an in-process bus, active
for CT3; the inputs are recorded ones: a lockstep reference run of CT3 on T1 (every tick's six
q, v̂, u of the joints, `deploy.reference.run_scheme`) — or a realtime run's telemetry with
--run-dir (its joints' q, v_hat, u). Each round times --calls ticks and keeps its p50 and p99;
the figure is the median of the rounds' p99 (the target: ≤ 10 µs).

Two floors, measured in the same invocation:
* the same work with no code of the node's (`bare_round`): the six states unpacked and filed in
  one float64 array, Pinocchio's RNEA, the TORQUE encoded, in one loop: what decode + ID + encode
  cost in Python and Pinocchio alone;
* the machine's stops: this machine stops a running process now and then (on this VM ~10 µs
  about once a millisecond, whatever runs), and a call that such a stop hits takes that much
  longer. So each round is followed by the same number of calls of a loop with no code of ours
  that spins for the round's p50 (`stall_floor`): its p99 is what the machine alone makes of a
  call that long, and the share of its calls that took ≥ 2 µs more is printed too.

And, as a realtime tick finds its caches (the process slept a period in between, other
processes ran), --cold-calls ticks each after a sleep of T, through the node and bare (p50).

Usage: .venv/bin/python bench/dynamics_tick.py [--calls 10000] [--rounds 3] [--cold-calls 500]
       [--run-dir D]
"""

from __future__ import annotations

import argparse
import datetime
import math
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import pinocchio as pin

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import deploy  # noqa: E402, F401  (one BLAS thread per process, before numpy loads)
from bus.model.config import RuntimeConfig, SimConfig  # noqa: E402
from bus.transports.inproc import InProcTransport  # noqa: E402
from bus.transports.transport import TransportConfig  # noqa: E402
from bus.wire import messages as m  # noqa: E402
from dynamics_server.model import InverseDynamics  # noqa: E402
from dynamics_server.node import DynamicsNode  # noqa: E402


class HandOff:
    """The node's TORQUE publisher: keeps the instant (perf_counter_ns) and payload it was given."""

    def __init__(self) -> None:
        self.at_ns = 0
        self.payload = b""

    def put(self, payload: bytes) -> None:
        self.at_ns = time.perf_counter_ns()
        self.payload = payload


def recorded_inputs(run_dir: Path | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n, 6) q, v̂, u of every tick: from a run directory's joint telemetry (the first scheme),
    else from an in-process lockstep reference of CT3 on T1."""
    if run_dir is not None:
        label = sorted(p for p in (run_dir / "telemetry").iterdir() if p.is_dir())[0]
        joints = [np.load(label / f"joint{j}.npz") for j in range(1, 7)]
        q, v, u = (np.stack([j[name] for j in joints], axis=1) for name in ("q", "v_hat", "u"))
        ok = np.isfinite(q).all(axis=1) & np.isfinite(v).all(axis=1) & np.isfinite(u).all(axis=1)
        return q[ok], v[ok], u[ok]
    from bus.model.config import Scheme
    from deploy.reference import run_scheme
    from supervisor.trajectory import load_trajectory

    run = run_scheme(load_trajectory("T1"), Scheme.parse("CT3"), SimConfig())
    return run.series["q_meas"], run.series["v_hat"], run.series["u"]


def active_dynamics(n_ticks: int) -> tuple[DynamicsNode, HandOff]:
    """A DynamicsNode on an inproc bus, configured and active for CT3 for n_ticks rows, its warm
    start over at tick 0, its TORQUE publisher a HandOff."""
    transport = InProcTransport(TransportConfig(backend="inproc", hub="bench-dynamics-tick"))
    node = DynamicsNode(transport, SimConfig(), RuntimeConfig(clock="realtime"))
    hand_off = HandOff()
    node.torque_pub = hand_off  # type: ignore[assignment]
    control = {"command": "configure", "label": "00-CT3", "scheme": "CT3", "n_ticks": n_ticks}
    control.update(q0=[0.0] * 6, segments=[1] * 6)  # (the plant's and joints' part of the message)
    node.handle("c", m.encode_json(m.MessageType.CONTROL, control, 0), 0)
    node.handle("c", m.encode_json(m.MessageType.CONTROL, {"command": "activate"}, 0), 0)
    start = {"node": "plant", "state": "active", "warm_start": {"start_tick": 0}}
    node.handle(node.keys.start, m.encode_json(m.MessageType.STATUS, start, 0), 0)
    return node, hand_off


def p50_p99_us(times_ns: np.ndarray) -> tuple[float, float]:
    """p50 and p99 (µs) of call times in ns."""
    return float(np.percentile(times_ns, 50)) / 1e3, float(np.percentile(times_ns, 99)) / 1e3


def one_round(
    states: list[list[bytes]], calls: int, keys: list[str], sleep_s: float = 0.0
) -> tuple[float, float]:
    """p50 and p99 (µs) of `tick_times`."""
    times = tick_times(states, calls, keys, sleep_s)
    return p50_p99_us(times)


def tick_times(states: list[list[bytes]], calls: int, keys: list[str], sleep_s: float = 0.0) -> np.ndarray:
    """The time (ns) of each of the first `calls` ticks of `states` (tick k's at k) through a
    fresh active node: six states in, τ handed off; each after a sleep of sleep_s if > 0."""
    node, hand_off = active_dynamics(calls)
    times = np.empty(calls, dtype=np.int64)
    handle = node.handle
    for k in range(calls):
        if sleep_s:
            time.sleep(sleep_s)
        payloads = states[k]
        t0 = time.perf_counter_ns()
        for key, payload in zip(keys, payloads, strict=True):
            handle(key, payload, 0)
        times[k] = hand_off.at_ns - t0
    assert node.counters["computed"] == calls, node.counters  # every tick computed and sent
    assert m.decode(hand_off.payload).header.k == calls - 1
    node.close()
    return times


def bare_round(states: list[list[bytes]], calls: int, sleep_s: float = 0.0) -> tuple[float, float]:
    """p50 and p99 (µs) of the same work with no code of the node's: per tick the six states
    unpacked (STATE_INLINE) and filed in one float64 array, τ = RNEA(q, v̂, u) on the same
    estimated model, the TORQUE encoded; each after a sleep of sleep_s if > 0."""
    sim = SimConfig()
    model = InverseDynamics(sim.mismatch, sim.mismatch_seed)  # the node's model
    arm, data = model.model, model.data
    inputs = np.zeros(18)
    put = memoryview(inputs)  # type: ignore[arg-type]
    q, v, u = inputs[:6], inputs[6:12], inputs[12:]
    unpack, rnea, encode, clock = m.STATE_INLINE.unpack, pin.rnea, m.encode_torque, time.perf_counter_ns
    times = np.empty(calls, dtype=np.int64)
    for c in range(calls):
        if sleep_s:
            time.sleep(sleep_s)
        t0 = clock()
        for payload in states[c]:
            _, j, k, sample_time, sim_time, _, q_j, v_j, u_j = unpack(payload)
            put[j], put[6 + j], put[12 + j] = q_j, v_j, u_j
        encode(k, sample_time, sim_time, 0, rnea(arm, data, q, v, u), 0)
        times[c] = clock() - t0
    return p50_p99_us(times)


def stall_floor(length_us: float, calls: int) -> tuple[float, float]:
    """p99 (µs) of `calls` timed spins of `length_us` each (no code of ours: the machine's own
    stops alone), and the share of them that took ≥ 2 µs longer."""
    length_ns = round(length_us * 1e3)
    times = np.empty(calls, dtype=np.int64)
    clock = time.perf_counter_ns
    for c in range(calls):
        t0 = clock()
        end = t0 + length_ns
        while clock() < end:
            pass
        times[c] = clock() - t0
        clock()  # (the call's own gap, as the round's loop has one)
    return float(np.percentile(times, 99)) / 1e3, float(np.mean(times > length_ns + 2000))


def measure(calls: int = 10_000, rounds: int = 3, cold_calls: int = 500, run_dir: Path | None = None) -> dict:
    """The figures this script prints (module docstring): {inputs: recorded ticks, rounds: [(p50,
    p99)], bares: [(p50, p99)], floors: [(p99, share)], median_p99_us, bare_p99_us, floor_p99_us,
    cold: (p50, p99) through the node, cold_bare}, in µs; bench/shortest_period.py shows them
    beside its runs."""
    q, v, u = recorded_inputs(run_dir)
    period = SimConfig().period
    states = [  # tick k's six JOINT_STATEs: wire tick k, the inputs of recorded tick k mod n
        [
            m.encode_joint_state(j, k, k * period, k * period, 0, *(x[k % len(q), j] for x in (q, v, u)))
            for j in range(6)
        ]
        for k in range(calls)
    ]
    keys = [m.KeySpace().joint_state(j) for j in range(6)]
    one_round(states, min(1000, calls), keys)  # warm-up
    times, bares, floors = [], [], []
    for _ in range(rounds):
        times.append(one_round(states, calls, keys))
        bares.append(bare_round(states, calls))
        floors.append(stall_floor(times[-1][0], calls))
    cold_calls = min(cold_calls, calls)
    cold = one_round(states, cold_calls, keys, sleep_s=period) if cold_calls else (math.nan,) * 2
    cold_bare = bare_round(states, cold_calls, sleep_s=period) if cold_calls else (math.nan,) * 2
    return {
        "inputs": len(q),
        "calls": calls,
        "rounds": times,
        "bares": bares,
        "floors": floors,
        "median_p99_us": statistics.median(p99 for _, p99 in times),
        "bare_p99_us": statistics.median(b for _, b in bares),
        "floor_p99_us": statistics.median(f for f, _ in floors),
        "cold_calls": cold_calls,
        "cold": cold,
        "cold_bare": cold_bare,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--calls", type=int, default=10_000, help="ticks per round (default %(default)s)")
    p.add_argument("--rounds", type=int, default=3, help="rounds; the median p99 (default %(default)s)")
    p.add_argument(
        "--cold-calls", type=int, default=500, help="ticks after a sleep of T each (default %(default)s)"
    )
    p.add_argument("--run-dir", type=Path, help="take the inputs from this run's joint telemetry")
    args = p.parse_args(argv)
    fig = measure(args.calls, args.rounds, args.cold_calls, args.run_dir)
    period = SimConfig().period
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    source = args.run_dir or "a lockstep reference of CT3 on T1"
    print(
        f"dynamics server, one tick in process (6 states through DynamicsNode.handle → τ handed off); {when}"
    )
    print(f"inputs: {fig['inputs']} recorded ticks from {source}; {args.calls} calls a round")
    print(
        "| round | p50 (µs) | p99 (µs) | the same work bare: p50 / p99 (µs) "
        "| floor: a spin of the p50, p99 (µs) | floor: share ≥ 2 µs over |"
    )
    print("| ---: | ---: | ---: | ---: | ---: | ---: |")
    rows = zip(fig["rounds"], fig["bares"], fig["floors"], strict=True)
    for i, ((p50, p99), (b50, b99), (f99, share)) in enumerate(rows, 1):
        print(f"| {i} | {p50:.1f} | {p99:.1f} | {b50:.1f} / {b99:.1f} | {f99:.1f} | {share:.4f} |")
    print(
        f"median of the p99s: {fig['median_p99_us']:.1f} µs (target ≤ 10 µs); "
        f"the same work bare: {fig['bare_p99_us']:.1f} µs; a spin of the p50: {fig['floor_p99_us']:.1f} µs"
    )
    print(
        f"after a sleep of T = {period * 1e3:g} ms before each of {fig['cold_calls']} ticks: p50 "
        f"{fig['cold'][0]:.1f} µs through the node, {fig['cold_bare'][0]:.1f} µs bare"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
