"""Benchmark: CT3 in realtime on the nine-process runtime, beside the machine's own figures.

For each period (default 2 ms and 1 ms):

 1. the system's baselines, in the same run: a bare Python timer loop and a raw zenoh
    ping-pong paced at the period (bench/baseline.py), and the CPU one zenoh message costs to
    send and to deliver at that pace (bench/message_cost.py): a CT tick's 14 sends and 24
    deliveries at that cost, against the 2 cores × T the host has;
 2. CT3 on T1 repeated (default 10×, 30 s + settling) in realtime: per-hop and end-to-end
    latency percentiles, dynamics compute time, deadline misses and their rate, host overruns,
    CPU per process;
 3. the same run in lockstep, and the realtime run's tracking error against it;
 4. the targets: deadline-miss rate ≤ 2× the bare loop's late rate; p50 sample → applied ≤ 1.5×
    the sum of its hops' raw zenoh cost (4 one-way hops of CT, each half the ping-pong p50);
    dynamics decode + inverse dynamics + encode p99 ≤ 10 µs (timed in isolation, and in the run).

The run directories (with raw latency histograms) are kept under --out.

Usage: .venv/bin/python bench/distributed.py [--periods 2ms,1ms] [--repeats 10]
           [--baseline-seconds 20] [--knobs default|tuned] [--out runs/bench]
           [--fieldbus LINK] [--wiring LINK]     (CAN links: the bus load is printed too)

The safety stops and the plant's amplifier watchdog are turned off for the benchmark's runs (it
measures the runtime; on this VM realtime CT misses often enough to trip them).
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench import baseline, message_cost  # noqa: E402
from bench.dynamics_tick import tick_times  # noqa: E402
from bus.model.config import RealtimeKnobs, RuntimeConfig, SafetyConfig, Scheme, SimConfig  # noqa: E402
from bus.wire.messages import KeySpace, encode_joint_state  # noqa: E402
from deploy.cli import parse_duration  # noqa: E402
from deploy.launch import run_distributed  # noqa: E402
from supervisor.report import read_mcap  # noqa: E402

TUNED = RealtimeKnobs(gc_mode="freeze", timer_slack_ns=1000)


def repeated_t1(path: Path, repeats: int) -> Path:
    """T1 (supervisor/trajectories/t1.toml) repeated back to back, 3 s each."""
    lines = [f'name = "T1x{repeats}"', "blend = 0.5", ""]
    for i in range(repeats):
        for t, q2 in ((0.5, 0.0), (1.25, 1.5), (2.0, 1.5), (2.75, 0.0)):
            lines += ["[[waypoint]]", f"t = {t + 3.0 * i}", f"q = [0.0, {q2}, 0.0, 0.0, 0.0, 0.0]", ""]
    path.write_text("\n".join(lines))
    return path


def dynamics_microbench(n: int = 20000) -> dict[str, float]:
    """The dynamics server's tick timed alone through its own code (bench/dynamics_tick.py's
    tick_times: six JOINT_STATEs into DynamicsNode.handle, read inline, τ by RNEA, the TORQUE
    encoded and handed to its publisher), on random inputs, n ticks."""
    rng = np.random.default_rng(0)
    states = [
        [encode_joint_state(j, k, 0.0, 0.0, 0, *rng.normal(size=3)) for j in range(6)] for k in range(n)
    ]
    keys = [KeySpace().joint_state(j) for j in range(6)]
    return baseline.percentiles_us(tick_times(states, n, keys))


def cpu_table(stats: dict) -> dict[str, float]:
    wall = stats.get("active_wall_s") or float("nan")
    return {name: round(100 * cpu / wall, 1) for name, cpu in sorted(stats.get("cpu_s", {}).items())}


# The benchmark measures the runtime, not its safety responses: on this 2-core VM realtime CT misses
# often enough to trip them (tests/test_safety.py tests those). That includes the plant's amplifier
# watchdog: an axis without commands for 10 ticks brakes for good, and then nothing is "applied".
NO_SAFETY_STOPS = {"max_consecutive_misses": 10**9, "heartbeat_timeout": 2.0, "tracking_error_limit": 1e9}
NO_AMPLIFIER_WATCHDOG = {"watchdog_ticks": 0}


def bench_period(
    period: float,
    repeats: int,
    baseline_s: float,
    knobs: RealtimeKnobs,
    out: Path,
    links: dict[str, str],
    heartbeat_period: float | None = None,
) -> dict:
    print(f"\n=== period {period * 1e3:g} ms ===", file=sys.stderr, flush=True)
    base = baseline.main(period, baseline_s, "timer,zenoh")
    print("CPU per zenoh message ...", file=sys.stderr, flush=True)
    cost = message_cost.measure("zenoh", period, max(500, round(baseline_s / period / 4)))
    traj = repeated_t1(out / f"t1x{repeats}.toml", repeats)
    sim = SimConfig(
        period=period,
        physics_substep=min(0.0005, period),
        safety=dataclasses.replace(SafetyConfig(), **NO_AMPLIFIER_WATCHDOG),
    )
    ct3 = [Scheme.parse("CT3")]
    print("realtime run ...", file=sys.stderr, flush=True)
    rt_dir, rt = run_distributed(
        str(traj),
        ct3,
        sim,
        RuntimeConfig(
            clock="realtime", knobs=knobs, links=links, heartbeat_period=heartbeat_period, **NO_SAFETY_STOPS
        ),
        out_base=out,
        quiet=True,
    )
    print("lockstep run ...", file=sys.stderr, flush=True)
    ls_dir, ls = run_distributed(
        str(traj), ct3, sim, RuntimeConfig(clock="lockstep", links=links), out_base=out, quiet=True
    )
    q_rt = read_mcap(rt_dir / "timeseries.mcap")["CT3"]["q"]
    q_ls = read_mcap(ls_dir / "timeseries.mcap")["CT3"]["q"]
    rtt = base["zenoh"]["rtt_us"]["p50"]
    hop_cost = 4 * rtt / 2
    miss_rate = rt["deadline_miss_rate"]
    bare_rate = base["timer"]["late_rate"]
    micro = dynamics_microbench()
    gc.collect()
    gc.freeze()
    gc.disable()  # as `--gc freeze` runs the nodes
    try:
        micro_gc_frozen = dynamics_microbench()
    finally:
        gc.enable()
        gc.unfreeze()
    s2a = rt["latency_us"]["sample_to_applied"]["p50"]
    return {
        "period_ms": period * 1e3,
        "ticks": rt["ticks"],
        "baseline": base,
        "zenoh_message_cpu_us": cost,
        "zenoh_cpu_demand": message_cost.cpu_demand(cost, period),
        "realtime_run_dir": str(rt_dir),
        "lockstep_run_dir": str(ls_dir),
        "latency_us": rt["latency_us"],
        "dynamics_compute_only_us": rt.get("dynamics_compute_only_us"),
        "dynamics_decode_id_encode_us": micro,
        "dynamics_decode_id_encode_gc_frozen_us": micro_gc_frozen,
        "deadline_misses": rt["deadline_misses_by_kind"],
        "deadline_miss_rate": miss_rate,
        "overruns": rt["overruns"],
        "cpu_percent": cpu_table(rt),
        "max_pos_error_realtime": rt["max_pos_error"],
        "max_pos_error_lockstep": ls["max_pos_error"],
        "max_abs_q_realtime_vs_lockstep": np.abs(q_rt - q_ls).max(axis=0).tolist(),
        "links": links,
        "can_bus_load": rt.get("can_bus_load"),
        "targets": {
            "miss_rate_le_2x_bare_loop": {
                "value": miss_rate,
                "limit": 2 * bare_rate,
                "met": miss_rate <= 2 * bare_rate,
            },
            "p50_sample_to_applied_le_1.5x_hops": {
                "value_us": s2a,
                "limit_us": 1.5 * hop_cost,
                "met": s2a <= 1.5 * hop_cost,
            },
            "dynamics_p99_le_10us (gc frozen)": {
                "value_us": micro_gc_frozen["p99"],
                "limit_us": 10.0,
                "met": micro_gc_frozen["p99"] <= 10.0,
            },
        },
    }


def print_report(r: dict) -> None:
    print(f"\n## CT3 realtime, T = {r['period_ms']:g} ms, {r['ticks']} ticks, links {r['links']}\n")
    if r.get("can_bus_load"):
        from bus.can.load import format_run_load

        print(format_run_load(r["can_bus_load"], r["period_ms"] / 1e3) + "\n")
    print("| hop | p50 | p90 | p99 | p99.9 | max (µs) |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for hop, v in r["latency_us"].items():
        print(f"| {hop} | {v['p50']} | {v['p90']} | {v['p99']} | {v['p999']} | {v['max']} |")
    b = r["baseline"]
    z, t = b["zenoh"]["rtt_us"], b["timer"]
    print(
        f"| raw zenoh ping-pong RTT (baseline) | {z['p50']} | {z['p90']} | {z['p99']} "
        f"| {z['p999']} | {z['max']} |"
    )
    m = r["dynamics_decode_id_encode_us"]
    mf = r["dynamics_decode_id_encode_gc_frozen_us"]
    print(f"dynamics decode+ID+encode, alone, gc frozen: p50 {mf['p50']} µs, p99 {mf['p99']} µs")
    print(
        f"\ndynamics decode+ID+encode, alone: p50 {m['p50']} µs, p99 {m['p99']} µs; in the run "
        f"(ID+encode): {r['dynamics_compute_only_us']}"
    )
    d = r["deadline_misses"]
    print(
        f"deadline misses: {d} → rate {r['deadline_miss_rate']:.4f} per command; "
        f"bare timer loop late rate {t['late_rate']:.4f} (lateness p99 {t['lateness_us']['p99']} µs); "
        f"host overruns {r['overruns']}"
    )
    print(f"CPU per process (% of one core, while active): {r['cpu_percent']}")
    c, need = r["zenoh_message_cpu_us"], r["zenoh_cpu_demand"]
    print(
        f"raw zenoh CPU per message here: send {c['send_cpu_us']} µs, delivery {c['receive_cpu_us']} µs → "
        f"a CT tick's {need['CT']['sends']} sends + {need['CT']['deliveries']} deliveries need "
        f"{need['CT']['cpu_us']:.0f} µs of the {need['budget_us']:.0f} µs ({need['cores']} cores × T) "
        f"there are: {100 * need['CT']['fraction']:.0f} %, before any of ddarm's own work"
    )
    print(
        "max |q_realtime − q_lockstep| per joint (rad): "
        f"{np.round(r['max_abs_q_realtime_vs_lockstep'], 5).tolist()}"
    )
    print(f"max pos error realtime: {np.round(r['max_pos_error_realtime'], 5).tolist()}")
    print(f"max pos error lockstep: {np.round(r['max_pos_error_lockstep'], 5).tolist()}")
    for name, tgt in r["targets"].items():
        print(
            f"target {name}: {'MET' if tgt['met'] else 'NOT MET'} "
            f"({ {k: v for k, v in tgt.items() if k != 'met'} })"
        )


def main(
    periods: list[float],
    repeats: int,
    baseline_s: float,
    knobs: RealtimeKnobs,
    out: Path,
    links: dict[str, str] | None = None,
    heartbeat_period: float | None = None,
) -> list[dict]:
    out.mkdir(parents=True, exist_ok=True)
    results = [
        bench_period(p, repeats, baseline_s, knobs, out, links or {}, heartbeat_period) for p in periods
    ]
    for r in results:
        print_report(r)
    path = out / f"bench-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}.json"
    path.write_text(json.dumps(results, indent=2, default=float))
    print(f"\nresults: {path}")
    return results


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--periods", default="2ms,1ms", help="comma-separated control periods")
    p.add_argument("--repeats", type=int, default=10, help="T1 repetitions (3 s each)")
    p.add_argument("--baseline-seconds", type=float, default=20.0)
    p.add_argument(
        "--knobs",
        choices=("default", "tuned"),
        default="default",
        help="tuned: gc frozen and disabled while active, 1 µs timer slack",
    )
    p.add_argument("--out", default="runs/bench")
    p.add_argument("--fieldbus", help="the fieldbus link, e.g. can:udp_multicast:239.74.163.2:43113")
    p.add_argument("--wiring", help="the wiring link, e.g. can:udp_multicast:239.74.163.2:43114")
    p.add_argument(
        "--heartbeat-period",
        type=parse_duration,
        help="every node's STATUS period in the realtime run (default: the runtime's, 10 ms)",
    )
    a = p.parse_args()
    main(
        [parse_duration(x) for x in a.periods.split(",")],
        a.repeats,
        a.baseline_seconds,
        TUNED if a.knobs == "tuned" else RealtimeKnobs(),
        Path(a.out),
        {name: getattr(a, name) for name in ("fieldbus", "wiring") if getattr(a, name)},
        a.heartbeat_period,
    )
