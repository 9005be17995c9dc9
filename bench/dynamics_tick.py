"""Benchmark: the dynamics server's work for one tick, in process: decode + inverse dynamics + encode.

Per call, what the dynamics server does for one tick k (dynamics_server.node): decode the six
JOINT_STATE messages (its fast path, `decode_joint_state`), compute τ(k) for CT3
(`InverseDynamics.torque`: one pass of Pinocchio's RNEA, τ = M̃u + C̃v + g̃) and encode the
TORQUE message; the parts of τ for telemetry (`parts`) come after the send (not timed). The
inputs are recorded ones: a lockstep reference run of CT3 on T1 (every tick's six q, v̂, u of
the joints, `deploy.reference.run_scheme`) — or of a realtime run's telemetry with --run-dir
(its joints' q, v_hat, u). Each round times --calls
calls one by one (time.perf_counter_ns, the interpreter's own loop around them excluded) and
keeps its p50 and p99; the figure is the median of the rounds' p99 (the target: ≤ 10 µs).

Usage: .venv/bin/python bench/dynamics_tick.py [--calls 10000] [--rounds 3] [--run-dir D]
"""

from __future__ import annotations

import argparse
import datetime
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import deploy  # noqa: E402, F401  (one BLAS thread per process, before numpy loads)
from bus.model.config import Scheme, SimConfig  # noqa: E402
from bus.wire import messages as m  # noqa: E402
from dynamics_server.model import InverseDynamics  # noqa: E402


def recorded_inputs(run_dir: Path | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n, 6) q, v̂, u of every tick: from a run directory's joint telemetry (the first scheme),
    else from an in-process lockstep reference of CT3 on T1."""
    if run_dir is not None:
        label = sorted(p for p in (run_dir / "telemetry").iterdir() if p.is_dir())[0]
        joints = [np.load(label / f"joint{j}.npz") for j in range(1, 7)]
        q, v, u = (np.stack([j[name] for j in joints], axis=1) for name in ("q", "v_hat", "u"))
        ok = np.isfinite(q).all(axis=1) & np.isfinite(v).all(axis=1) & np.isfinite(u).all(axis=1)
        return q[ok], v[ok], u[ok]
    from deploy.reference import run_scheme
    from supervisor.trajectory import load_trajectory

    run = run_scheme(load_trajectory("T1"), Scheme.parse("CT3"), SimConfig())
    return run.series["q_meas"], run.series["v_hat"], run.series["u"]


def one_round(model: InverseDynamics, states: list[list[bytes]], calls: int, law: str) -> tuple[float, float]:
    """p50 and p99 (µs) of `calls` ticks' decode + compute + encode."""
    times = np.empty(calls)
    n = len(states)
    for c in range(calls):
        payloads = states[c % n]
        t0 = time.perf_counter_ns()
        q, v, u = [0.0] * 6, [0.0] * 6, [0.0] * 6  # as the server's slot of tick k
        for payload in payloads:
            decoded = m.decode_joint_state(payload)
            assert decoded is not None
            j, k, sample_time, sim_time, _, qj, vj, uj = decoded
            q[j], v[j], u[j] = qj, vj, uj
        q_a, v_a = np.array(q), np.array(v)
        tau = model.torque(law, q_a, v_a, np.array(u))
        m.encode_torque(k, sample_time, sim_time, 0, tau, 0)
        times[c] = time.perf_counter_ns() - t0
        model.parts(law, q_a, v_a, tau)  # after the send, as the server does: not timed
    return float(np.percentile(times, 50)) / 1e3, float(np.percentile(times, 99)) / 1e3


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--calls", type=int, default=10_000, help="ticks per round (default %(default)s)")
    p.add_argument("--rounds", type=int, default=3, help="rounds; the median p99 (default %(default)s)")
    p.add_argument("--run-dir", type=Path, help="take the inputs from this run's joint telemetry")
    args = p.parse_args(argv)
    q, v, u = recorded_inputs(args.run_dir)
    period = SimConfig().period
    states = [
        [m.encode_joint_state(j, k, k * period, k * period, 0, q[k, j], v[k, j], u[k, j]) for j in range(6)]
        for k in range(len(q))
    ]
    model = InverseDynamics()
    law = Scheme.parse("CT3").torque_law
    one_round(model, states, 1000, law)  # warm-up
    rounds = [one_round(model, states, args.calls, law) for _ in range(args.rounds)]
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    source = args.run_dir or "a lockstep reference of CT3 on T1"
    print(f"dynamics server, one tick in process (decode 6 + CT inverse dynamics + encode); {when}")
    print(f"inputs: {len(states)} recorded ticks from {source}; {args.calls} calls a round")
    print("| round | p50 (µs) | p99 (µs) |\n| ---: | ---: | ---: |")
    for i, (p50, p99) in enumerate(rounds, 1):
        print(f"| {i} | {p50:.1f} | {p99:.1f} |")
    print(f"median of the p99s: {statistics.median(p99 for _, p99 in rounds):.1f} µs (target ≤ 10 µs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
