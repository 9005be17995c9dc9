"""Benchmark: the shortest period at which realtime CT3 on T1 completes, over the same-host
queues (mq) and over zenoh on every link (--link), in one invocation.

For each period tried (default 10, 7, 5, 4, 3, 2 ms), in one run on this machine:

 0. the bare timer loop: this process alone (as the floor's plant: the same scheduler and CPU)
    sleeping to each instant t0 + kT for --floor-seconds; how late it wakes, p50 / p99 (µs), and
    its CPU: what pacing a tick costs here with nothing else running;
 1. the floor: a CT tick with no code of ours — eight Python processes on raw loopback UDP
    sockets (plant → 6 joints → dynamics, which waits for all six → 6 joints → plant), paced at
    the period for --floor-seconds; sample → all six commands back, p50 / p99 (µs), the share of
    rounds not back within 0.9 T, and the eight processes' CPU as a share of the two cores; then the same
    chain with our critical path's compute in it and nothing else of ours (each joint's
    JointController.update on its sample and the clamp on its τ, the dynamics server's
    InverseDynamics.torque once the six states are in): "floor + our compute"; what a run costs
    beyond it is the runtime's (links, codecs, nodes, records, the plant's physics, the supervisor);
    and the same with the plant's physics too (MuJoCo's mj_step of each period before each sample).
    The floors are measured right before and right after each group of runs (a trajectory over a
    link, `floors`), and a group's figures are the two's mean (`bracketed`), so its limits are of
    the host in the same minutes as its runs: this host's speed drifts by tens of percent within
    an hour (two invocations 20 min apart, 2026-12-22 08:38 and 09:02 UTC: the floor's p50 238 then
    166 µs, its CPU 9 then 6 %, while our runs' moved 354 → 367 µs and 29.5 → 29.7 %), and one
    5-second floor now and then comes out far off its neighbours (12:27 UTC: 200 µs beside a
    floor with our compute in it of 187);
 2. `--runs` (default 10) runs of `ddarm run --clock realtime --period T --trajectory T1
    --scheme CT3` with the default options (every safety stop on, deadlines as fractions of T,
    the warm start), for each --link (mq: this host's POSIX message queues, the realtime
    default on one host; zenoh: as between hosts) on both tick links: how many complete (outcome
    "completed"), and over the runs: sample → applied p50 / p99 (µs, the plant's clock), deadline
    misses per tick (joint fallbacks + commands late at the plant), the late share (ticks with at
    least one fallback or late command), the warm start's length, and
    the nine processes' CPU (plant, dynamics, six joints over their active phase, the supervisor
    while the arm is active) as a share of the two cores. The ratio ours / floor of p50 sits beside it.

With --live every run serves the live view (`ddarm run --live`, supervisor.live) and a Foxglove
WebSocket client (a process of its own, not one of the nine measured) subscribes to all of its
channels for the run, as Foxglove would: the view's cost is then in the CPU and the late share
(compare with runs without --live on the same day; the client's count of messages is reported
as live_messages). The floor is then measured twice: as above, and with the live view's own
floor beside it — bench/live_stream_floor.py, a Foxglove server streaming what the live view
streams (no code of ours), and the same client subscribed — its CPU counted with the eight (as
the supervisor's is with ours): what serving a client costs these two cores whatever the code.

The CPU latency knob (bus.model.config.RealtimeKnobs.cpu_latency_us, on by default: idle CPUs poll
instead of halting) is held by this process for the whole benchmark, so the floors run
under the same idle states as the runs (`--cpu-latency-us off`: neither holds it); and the
floor's eight processes run under the runs' scheduler (RealtimeKnobs.sched_fifo, SCHED_FIFO at
one priority by default; `--sched-fifo 0`: the normal scheduler for both) and on the runs' CPUs
(RealtimeKnobs.pin_cpus: each of the floor's processes pinned where the run's node in its place
is; `--no-pin-cpus`: neither pinned).

The targets (`targets`, printed under the table and saved in --json) are computed from the same
invocation: p50 sample → applied ≤ 1.5 × the floor's p50 + our critical path's compute measured
alone (`compute_alone`: a joint's update, the ID, a joint's clamp, back to back in this
process; the same after a sleep of T each is printed beside it), late share ≤ 2 × the floor's +
0.5 %, CPU ≤ the floor's + 20 points, ≥ 9 of 10 runs complete.

The issue's other bounds come from the same invocation, after the runs (bench/other_bounds.py):
per group the dynamics server's budget (missed on ≤ 0.1 % of its ticks) and whether the lockstep
run predicts the realtime ones (bench/lockstep_predicts.py), and once the dynamics server's tick in
process (bench/dynamics_tick.py: the median of 3 p99s ≤ 10 µs) and lockstep over this host's
queues (CT3 on the first trajectory, ≤ 1 ms of wall time a tick).

The raw histograms (log-spaced, 1 µs .. 10 s, 20 bins a decade: supervisor.telemetry.histogram)
go into --json: the timer loop's wake-up lateness, each floor's sample → all six back, and our
runs' sample → applied (each run's latency_histograms.json, summed over the runs).

A period "sustains" when ≥ 9 of the runs complete. The runs start their roles forked
(--prefork, deploy/prefork.py) to spend the benchmark's time on ticks rather than imports; the
run directories are kept under --out. Figures are of this machine on this day only (the date
is printed): compare them with the floor of the same run, not with another day's.

Usage: .venv/bin/python bench/shortest_period.py [--periods 10ms,7ms,5ms,4ms,3ms,2ms]
           [--runs 10] [--floor-seconds 5] [--out runs/bench-period] [--json FILE]
           [--link mq,zenoh] [--trajectories T1,T2] [--live]
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import select
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

import deploy  # noqa: E402, F401  (one BLAS thread per process, before numpy loads)
from bench import other_bounds  # noqa: E402
from bus.model.config import (  # noqa: E402
    ConfigError,
    LiveConfig,
    RealtimeKnobs,
    RuntimeConfig,
    Scheme,
    SimConfig,
    pinned_cpu,
)
from deploy.cli import cpu_latency_arg, parse_duration  # noqa: E402
from deploy.launch import LaunchFailed, free_port  # noqa: E402
from deploy.roles import hold_cpu_latency  # noqa: E402
from supervisor.telemetry import histogram  # noqa: E402

FRAME = struct.Struct("<Qq")  # tick, tag
STOP = 2**63


# -- the floor: raw UDP, no code of ours --------------------------------------------------------


def _socket(port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    return s


def set_fifo(priority: int) -> None:
    """This process SCHED_FIFO at `priority`, or the normal scheduler for 0, where allowed (root;
    as the runs' roles, deploy.roles.apply_knobs, which say so when it is not)."""
    policy = os.SCHED_FIFO if priority else os.SCHED_OTHER
    try:
        os.sched_setscheduler(0, policy, os.sched_param(priority))
    except PermissionError:
        pass


def pin_to_cpu(node: str, pin: bool) -> None:
    """With `pin`, this process on the CPU the runs' `node` is pinned to (RealtimeKnobs.pin_cpus:
    bus.model.config.pinned_cpu of the CPUs it may use), so the floor's processes sit where the
    runs' do; without, or on one CPU, as it is."""
    cpu = pinned_cpu(node, os.sched_getaffinity(0)) if pin else None
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})


def _floor_joint(base: int, j: int) -> None:
    s = _socket(base + j)
    while True:
        k, tag = FRAME.unpack_from(s.recv(64))
        if k == STOP:
            os._exit(0)
        # tag 0: the sample → a state to the dynamics; tag 1: its τ → a command to the plant
        s.sendto(FRAME.pack(k, j), ("127.0.0.1", base + (7 if tag == 0 else 0)))


def _floor_dynamics(base: int) -> None:
    s = _socket(base + 7)
    got: dict[int, int] = {}
    while True:
        k, _ = FRAME.unpack_from(s.recv(64))
        if k == STOP:
            os._exit(0)
        got[k] = got.get(k, 0) + 1
        if got[k] == 6:
            del got[k]
            for j in range(1, 7):
                s.sendto(FRAME.pack(k, 1), ("127.0.0.1", base + j))


#: the compute floor's frames: (tick, tag) then q, v̂, u (a state) or τ in the first float
STATE = struct.Struct("<Qq3d")


def _compute_joint(base: int, j: int, period: float) -> None:
    """The floor's joint with our critical-path compute in it and nothing else of ours: on a
    sample, JointController.update (the Kalman filter and the CT3 law, on a hold at 0 rad with
    a small encoder signal); on τ, JointController.torque_command (the clamp)."""
    from bus.model.config import Scheme, SimConfig
    from bus.model.segments import Segment, SegmentTable
    from joint_controllers.controller import JointController

    hold = SegmentTable([Segment(0, 0.0, 1e6, (0.0,) * 6)])
    ctl = JointController(j - 1, Scheme.parse("CT3"), SimConfig(period=period), hold, 0.0)
    s = _socket(base + j)
    row = 0
    while True:
        data = s.recv(64)
        k, tag = FRAME.unpack_from(data)
        if k == STOP:
            os._exit(0)
        if tag == 0:
            st = ctl.update(row, 1e-4 * math.sin(k / 50))
            row += 1
            s.sendto(STATE.pack(k, j, st.q, st.v_hat, st.u), ("127.0.0.1", base + 7))
        else:
            tau, _ = ctl.torque_command(STATE.unpack(data)[2])
            s.sendto(STATE.pack(k, j, tau, 0.0, 0.0), ("127.0.0.1", base))


def _compute_dynamics(base: int) -> None:
    """The floor's dynamics server with our critical-path compute in it: once the six states of
    a tick are in, InverseDynamics.torque (Pinocchio's RNEA, CT), then τ_j to joint j."""
    from dynamics_server.model import InverseDynamics

    model = InverseDynamics()
    s = _socket(base + 7)
    got: dict[int, tuple[np.ndarray, int]] = {}  # tick → (rows q, v̂, u of the six joints, how many in)
    while True:
        k, j, q, v, u = STATE.unpack(s.recv(64))
        if k == STOP:
            os._exit(0)
        qvu, n = got.pop(k, None) or (np.zeros((3, 6)), 0)
        qvu[:, j - 1] = q, v, u
        if n + 1 < 6:
            got[k] = (qvu, n + 1)
        else:
            tau = model.torque("CT", qvu[0], qvu[1], qvu[2])
            for i in range(1, 7):
                s.sendto(STATE.pack(k, 1, float(tau[i - 1]), 0.0, 0.0), ("127.0.0.1", base + i))


def _physics_period(period: float) -> Callable[[], None]:
    """One period of the plant's physics, as a call: mujoco.mj_step on plant_sim.plant.Plant's
    model (RK4, its substep, contacts off), `substeps_per_tick` steps in one call, the motors
    holding the arm against its bias forces (gravity, Coriolis: it stays near q = 0, off its
    joint limits, as a run's arm stays within them)."""
    import mujoco

    from plant_sim.plant import Plant

    plant = Plant(SimConfig(period=period))
    model, data, n = plant.model, plant.data, plant.config.substeps_per_tick

    def integrate() -> None:
        data.ctrl[:] = data.qfrc_bias
        mujoco.mj_step(model, data, n)

    return integrate


def compute_alone(period: float, calls: int = 3000, gap_calls: int = 500) -> dict[str, float]:
    """Our critical path's compute measured alone, in this process (median µs of `calls` calls
    each, back to back: warm): a joint's JointController.update on its sample (the Kalman filter
    and the CT3 law), the dynamics server's InverseDynamics.torque (CT), a joint's clamp of its τ
    (torque_command); `critical_path_us` = their sum, the compute a tick's sample → applied
    waits for once (the limit of `targets`). `critical_path_gap_us`: the same sum with a sleep of
    one period before each of `gap_calls` calls, as in the loop (a CPU back from a wait finds
    its caches cold: bench/joint_tick.py), for comparison."""
    from bus.model.segments import Segment, SegmentTable
    from dynamics_server.model import InverseDynamics
    from joint_controllers.controller import JointController

    hold = SegmentTable([Segment(0, 0.0, 1e6, (0.0,) * 6)])
    ctl = JointController(1, Scheme.parse("CT3"), SimConfig(period=period), hold, 0.0)
    model = InverseDynamics()
    q, v, u = np.full(6, 0.1), np.full(6, 0.2), np.full(6, 0.3)

    row = 0

    def update(_: int) -> None:
        nonlocal row
        ctl.update(row, 1e-4 * math.sin(row / 50))
        row += 1

    def median_us(call: Any, n: int, gap: bool) -> float:
        times = []
        for i in range(n):
            if gap:
                time.sleep(period)
            t0 = time.perf_counter_ns()
            call(i)
            times.append(time.perf_counter_ns() - t0)
        return float(np.median(times)) / 1e3

    parts = {
        "update": update,
        "inverse_dynamics": lambda i: model.torque("CT", q, v, u),
        "clamp": lambda i: ctl.torque_command(0.1 * (i % 7)),
    }
    warm = {name: median_us(call, calls, False) for name, call in parts.items()}
    cold = {name: median_us(call, gap_calls, True) for name, call in parts.items()}
    return {
        **{f"{name}_us": round(us, 2) for name, us in warm.items()},
        "critical_path_us": round(sum(warm.values()), 2),
        **{f"{name}_gap_us": round(us, 2) for name, us in cold.items()},
        "critical_path_gap_us": round(sum(cold.values()), 2),
    }


def targets(floor_: dict, ours_: dict, compute_us: float) -> dict[str, dict[str, Any]]:
    """The issue's limits from this invocation's floor and compute, each with the run's figure and
    whether it is met: p50 sample → applied ≤ 1.5 × floor p50 + the critical path's compute alone;
    late share ≤ 2 × the floor's + 0.5 %; CPU ≤ the floor's + 20 points; ≥ 9 of 10 complete."""
    limits = {
        "completes": (ours_["completed"], 0.9 * ours_["runs"], ">="),
        "p50_us": (ours_["sample_to_applied_p50_us"], 1.5 * floor_["p50_us"] + compute_us, "<="),
        "late_share": (ours_["late_share"], 2 * floor_["late_share"] + 0.005, "<="),
        "cpu_share": (ours_["cpu_share"], floor_["cpu_share"] + 0.20, "<="),
    }
    return {
        name: {
            "value": value,
            "limit": round(limit, 4),
            "met": value >= limit if op == ">=" else value <= limit,
        }
        for name, (value, limit, op) in limits.items()
    }


def format_targets(results: list[dict]) -> str:
    """The targets of each row (`targets`), a line each: value / limit, met or not."""
    lines = [
        "| link | trajectory | T (ms) | completed (≥ 9/10) | p50 sample → applied: ours / limit (µs) "
        "| late share: ours / limit | CPU: ours / limit |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: |",
    ]

    def cell(t: dict[str, dict[str, Any]], name: str, fmt: str) -> str:
        mark = "met" if t[name]["met"] else "**not met**"
        return f"{fmt.format(t[name]['value'])} / {fmt.format(t[name]['limit'])} {mark}"

    for r in results:
        t = r["targets"]
        lines.append(
            f"| {r.get('link', 'zenoh')} | {r['trajectory']} | {r['period_ms']:g} "
            f"| {r['ours']['completed']}/{r['ours']['runs']} "
            f"{'met' if t['completes']['met'] else '**not met**'} | {cell(t, 'p50_us', '{:.0f}')} "
            f"| {cell(t, 'late_share', '{:.4f}')} | {cell(t, 'cpu_share', '{:.3f}')} |"
        )
    return "\n".join(lines)


def cpu_of(pids: list[int]) -> float:
    """CPU so far (user + system, s) of processes `pids`, from /proc."""
    tick = os.sysconf("SC_CLK_TCK")
    total = 0.0
    for pid in pids:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        total += (int(fields[11]) + int(fields[12])) / tick
    return total


ROOT = Path(__file__).resolve().parent.parent
#: a live-view client in a process of its own: LiveClient until its stdin closes, then its count
CLIENT_CODE = (
    "import sys; from bench.shortest_period import LiveClient; c = LiveClient(int(sys.argv[1])); "
    "c.start(); sys.stdin.read(); c.stop.set(); c.join(5); print(c.messages)"
)


def start_client(port: int) -> subprocess.Popen:
    """A LiveClient of the live view (or of its floor) on 127.0.0.1:`port`, in its own process."""
    return subprocess.Popen(
        [sys.executable, "-c", CLIENT_CODE, str(port)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        cwd=ROOT,
    )


def stop_client(client: subprocess.Popen) -> int:
    """Stop a start_client process; the messages it got."""
    try:
        out, _ = client.communicate("", timeout=15)
    except subprocess.TimeoutExpired:
        client.kill()
        out, _ = client.communicate()
    try:
        return int(out.strip().splitlines()[-1])
    except (ValueError, IndexError):
        return 0


def paced(n: int, period_ns: int) -> Iterator[tuple[int, int]]:
    """Ticks k = 0 … n−1 with each instant due = t0 + (k+1)·T (perf_counter ns): sleeps until
    it, yields (k, due). The pacing of the floor's plant and of the bare timer loop, one loop."""
    due = time.perf_counter_ns()
    for k in range(n):
        due += period_ns
        wait = due - time.perf_counter_ns()
        if wait > 0:
            time.sleep(wait / 1e9)
        yield k, due


def timer_floor(period: float, seconds: float, sched_fifo: int = 0, pin: bool = False) -> dict[str, Any]:
    """The bare timer loop (module docstring, 0): this process, at SCHED_FIFO `sched_fifo` and
    with `pin` on the plant's CPU as the floor's plant, sleeping to t0 + kT as that loop does for
    `seconds`; wake-up lateness p50 / p99 (µs) and its histogram, and the CPU share (of 2 cores)."""
    cpus = os.sched_getaffinity(0)
    period_ns = round(period * 1e9)
    n = max(1, int(seconds / period))
    late_ns = np.empty(n, dtype=np.int64)
    try:
        set_fifo(sched_fifo)
        pin_to_cpu("plant", pin)
        cpu0, wall0 = time.process_time(), time.perf_counter()
        for k, due in paced(n, period_ns):
            late_ns[k] = time.perf_counter_ns() - due
        cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    finally:
        set_fifo(0)
        os.sched_setaffinity(0, cpus)
    return {
        "late_p50_us": round(float(np.percentile(late_ns, 50)) / 1e3, 1),
        "late_p99_us": round(float(np.percentile(late_ns, 99)) / 1e3, 1),
        "cpu_share": round(cpu / wall / 2, 4),
        "histogram": histogram(np.maximum(late_ns, 0)),
    }


def summed_histograms(hists: list[dict[str, list[float]]]) -> dict[str, list[float]] | None:
    """The sum of histograms on the same edges (supervisor.telemetry.histogram); None for none."""
    if not hists:
        return None
    edges = hists[0]["edges_us"]
    if any(h["edges_us"] != edges for h in hists):
        raise ValueError("histograms on different edges cannot be summed")
    counts = np.sum([h["counts"] for h in hists], axis=0).astype(int).tolist()
    return {"edges_us": edges, "counts": counts}


def floor(
    period: float,
    seconds: float,
    sched_fifo: int = 0,
    stream: bool = False,
    compute: bool = False,
    pin: bool = False,
    physics: bool = False,
) -> dict[str, Any]:
    """The CT tick's floor at `period` (module docstring, 1): p50/p99 µs, late share, CPU share;
    its eight processes SCHED_FIFO at `sched_fifo` (0: the normal scheduler) and, with `pin`,
    each on the CPU of the runs' node in its place (`pin_to_cpu`). With `compute`, the
    joints and the dynamics server do our critical path's compute and only that (`_compute_joint`,
    `_compute_dynamics`): what is left between it and a run is the runtime's. With `physics`
    too, the floor's plant integrates each period before its sample goes out, as the plant does
    (`_physics_period`: MuJoCo's mj_step on the plant's model, its substeps): the tick's whole
    compute, no bookkeeping, codec or link of ours. With `stream`, the
    live view's floor runs beside it (bench/live_stream_floor.py and a client subscribed to it);
    its server's CPU is then counted with the eight, and `live_messages` is the client's count."""
    base = 30000 + os.getpid() % 20000
    kids = []
    server = client = None
    if stream:
        port = free_port()
        server = subprocess.Popen(
            [sys.executable, str(ROOT / "bench" / "live_stream_floor.py"), "--port", str(port)]
            + ["--sched-fifo", str(sched_fifo)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert server.stdout is not None
        server.stdout.readline()  # "listening"
        client = start_client(port)
        time.sleep(1.0)  # connected and subscribed
    if compute:  # loaded once, before the forks
        import dynamics_server.model  # noqa: F401
        import joint_controllers.controller  # noqa: F401
    for role in [("joint", j) for j in range(1, 7)] + [("dynamics", 0)]:
        pid = os.fork()
        if pid == 0:
            try:
                set_fifo(sched_fifo)
                pin_to_cpu(f"joint{role[1]}" if role[0] == "joint" else "dynamics", pin)
                if compute:
                    _compute_joint(base, role[1], period) if role[0] == "joint" else _compute_dynamics(base)
                else:
                    _floor_joint(base, role[1]) if role[0] == "joint" else _floor_dynamics(base)
            finally:
                os._exit(1)
        kids.append(pid)
    s = _socket(base)
    s.setblocking(False)
    cpus = os.sched_getaffinity(0)
    try:
        set_fifo(sched_fifo)  # the floor's plant: this process, for the floor only
        pin_to_cpu("plant", pin)
        integrate = _physics_period(period) if physics else None
        time.sleep(1.0 if compute else 0.3)  # (the compute floor's models built)
        n = int(seconds / period)
        period_ns = round(period * 1e9)
        latencies, late = [], 0
        measured = kids + ([server.pid] if server is not None else [])
        cpu0, wall0 = cpu_of(measured) + time.process_time(), time.perf_counter()
        for k, _ in paced(n, period_ns):
            if integrate is not None:  # the period just ended, before the sample (as the plant)
                integrate()
            t0 = time.perf_counter_ns()
            for j in range(1, 7):
                s.sendto(FRAME.pack(k, 0), ("127.0.0.1", base + j))
            got, deadline = 0, t0 + round(0.9 * period_ns)
            while got < 6:
                left = (deadline - time.perf_counter_ns()) / 1e9
                if left <= 0 or not select.select([s], [], [], left)[0]:
                    break
                while True:
                    try:
                        kk, _ = FRAME.unpack_from(s.recv(64))
                    except BlockingIOError:
                        break
                    got += kk == k
            if got < 6:
                late += 1
            else:
                latencies.append((time.perf_counter_ns() - t0) / 1e3)
        wall = time.perf_counter() - wall0
        cpu = cpu_of(measured) + time.process_time() - cpu0
    finally:
        set_fifo(0)
        os.sched_setaffinity(0, cpus)
        for p in range(1, 8):
            s.sendto(STATE.pack(STOP, 0, 0.0, 0.0, 0.0), ("127.0.0.1", base + p))
        s.close()
        for pid in kids:
            os.waitpid(pid, 0)
        live_messages = stop_client(client) if client is not None else 0
        if server is not None:
            server.communicate("", timeout=15)
    lat = np.asarray(latencies) if latencies else np.full(1, np.nan)
    result = {
        "p50_us": round(float(np.percentile(lat, 50)), 1),
        "p99_us": round(float(np.percentile(lat, 99)), 1),
        "late_share": round(late / max(n, 1), 4),
        "cpu_share": round(cpu / wall / 2, 3),
        "histogram": histogram(np.asarray(latencies) * 1e3),
    }
    if stream:
        result["live_messages"] = live_messages
    return result


# -- ours ---------------------------------------------------------------------------------------


class LiveClient(threading.Thread):
    """A Foxglove WebSocket client of a --live run (the `websockets` package): connects once the
    live view listens on 127.0.0.1:`port`, subscribes to every channel it advertises, and counts
    the messages it gets (`messages`) until the server goes away or `stop` is set."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True, name="live-client")
        self.port = port
        self.messages = 0
        self.stop = threading.Event()

    def run(self) -> None:
        from websockets.exceptions import ConnectionClosed, InvalidHandshake
        from websockets.sync.client import connect

        from supervisor.live import SUBPROTOCOLS

        while not self.stop.is_set():  # the run's supervisor starts the server in a few seconds
            try:
                ws = connect(f"ws://127.0.0.1:{self.port}", subprotocols=[SUBPROTOCOLS[0]], open_timeout=1)
                break
            except (OSError, TimeoutError, InvalidHandshake):
                self.stop.wait(0.1)
        else:
            return
        with ws:
            while not self.stop.is_set():
                try:
                    frame = ws.recv(timeout=0.2)
                except TimeoutError:
                    continue
                except ConnectionClosed:
                    return
                if isinstance(frame, str):
                    op = json.loads(frame)
                    if op.get("op") == "advertise":
                        subs = [{"id": ch["id"], "channelId": ch["id"]} for ch in op["channels"]]
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                else:
                    self.messages += 1


def ours(
    period: float,
    runs: int,
    out: Path,
    link: str = "zenoh",
    trajectory: str = "T1",
    live: bool = False,
    cpu_latency_us: int | None = RealtimeKnobs.cpu_latency_us,
    sched_fifo: int = RealtimeKnobs.sched_fifo,
    pin_cpus: bool = RealtimeKnobs.pin_cpus,
) -> dict:
    """`runs` realtime CT3 runs on `trajectory` at `period`, default options but both links on
    `link` (module docstring, 2); with `live`, each with the live view on and a client watching;
    cpu_latency_us, sched_fifo, pin_cpus: the knobs (bus.model.config.RealtimeKnobs), the defaults
    unless told."""
    sim = SimConfig(period=period)
    runtime = RuntimeConfig(
        clock="realtime",
        links={"fieldbus": link, "wiring": link},
        knobs=RealtimeKnobs(cpu_latency_us=cpu_latency_us, sched_fifo=sched_fifo, pin_cpus=pin_cpus),
    )
    completed, outcomes = 0, []
    to_applied, misses, ticks, warm_s, cpu, wall, late_ticks = [], 0, 0, [], 0.0, 0.0, 0.0
    live_messages = 0
    hists: list[dict[str, list[float]]] = []  # each run's sample → applied (latency_histograms.json)
    run_dirs: list[str] = []  # (bench/other_bounds.py: lockstep's prediction of them)
    dynamics_counters: list[dict[str, int]] = []  # each run's (other_bounds: the server's budget)
    for i in range(runs):
        client = None
        if live:
            port = free_port()
            runtime = dataclasses.replace(runtime, live=LiveConfig(enabled=True, port=port))
            client = start_client(port)
        try:
            run_dir, summary = other_bounds.ct3_run(trajectory, sim, runtime, out)
        except LaunchFailed as e:
            outcomes.append(f"failed: {e}")
            print(f"    run {i + 1}/{runs}: failed: {e}", file=sys.stderr, flush=True)
            continue
        finally:
            if client is not None:
                live_messages += stop_client(client)
        outcome = summary["outcome"]
        completed += outcome == "completed"
        run_dirs.append(str(run_dir))
        dynamics_counters.append(summary.get("counters", {}).get("dynamics", {}))
        reason = summary.get("safe_stop", {}).get("reason", "")
        outcomes.append(outcome if not reason else f"{outcome}: {reason}")
        hop = summary["latency_us"].get("sample_to_applied", {})
        if hop.get("n"):
            to_applied.append((hop["p50"], hop["p99"], hop["n"]))
            saved = json.loads((run_dir / "latency_histograms.json").read_text())
            hists.append(saved["CT3"]["sample_to_applied"])
        misses += int(summary["deadline_misses"])
        ticks += int(summary["ticks"])
        late_ticks += float(summary.get("late_share", 0.0)) * int(summary["ticks"])
        if summary.get("warm_start"):
            warm_s.append(float(summary["warm_start"]["seconds"]))
        cpu += sum(summary.get("cpu_s", {}).values())
        wall += float(summary.get("active_wall_s") or 0.0)
        warm = summary.get("warm_start", {})
        print(
            f"    run {i + 1}/{runs}: {outcomes[-1]}, {summary['ticks']} ticks, "
            f"{summary['deadline_misses']} misses, warm start {warm.get('seconds')} s "
            f"({warm.get('ended_by')})",
            file=sys.stderr,
            flush=True,
        )
    weights = np.array([n for _, _, n in to_applied], dtype=float)
    p50 = float(np.average([p for p, _, _ in to_applied], weights=weights)) if to_applied else float("nan")
    p99 = float(np.average([p for _, p, _ in to_applied], weights=weights)) if to_applied else float("nan")
    return {
        "completed": completed,
        "runs": runs,
        "outcomes": outcomes,
        "sample_to_applied_p50_us": round(p50, 1),  # mean over runs of each run's p50, by samples
        "sample_to_applied_p99_us": round(p99, 1),
        "misses_per_tick": round(misses / ticks, 4) if ticks else float("nan"),
        "late_share": round(late_ticks / ticks, 4) if ticks else float("nan"),
        "warm_start_s": round(float(np.mean(warm_s)), 3) if warm_s else float("nan"),
        "cpu_share": round(cpu / wall / 2, 3) if wall else float("nan"),
        "live": live,
        **({"live_messages": live_messages} if live else {}),
        "sample_to_applied_histogram": summed_histograms(hists),
        "run_dirs": run_dirs,
        "dynamics_counters": dynamics_counters,
    }


def format_table(results: list[dict]) -> str:
    lines = [
        "| link | trajectory | T (ms) | completed | sample → applied p50 / p99 (µs) | floor p50 / p99 (µs) "
        "| floor + our compute p50 / p99 (µs) | p50 ours / floor | misses per tick "
        "| late share: ours / floor | warm start (s) "
        "| CPU of 2 cores: ours / floor / floor + our compute / the same + the plant's physics |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for r in results:
        o, f, c = r["ours"], r["floor"], r["floor"]["with_compute"]
        cp = r["floor"].get("with_compute_physics")  # (not in --json files from before 2026-12-22 06:20)
        physics_cpu = f" / {100 * cp['cpu_share']:.0f} %" if cp else ""
        ratio = o["sample_to_applied_p50_us"] / f["p50_us"] if f["p50_us"] else float("nan")
        lines.append(
            f"| {r.get('link', 'zenoh')} | {r.get('trajectory', 'T1')} | {r['period_ms']:g} "
            f"| {o['completed']}/{o['runs']} "
            f"| {o['sample_to_applied_p50_us']:.0f} / "
            f"{o['sample_to_applied_p99_us']:.0f} | {f['p50_us']:.0f} / {f['p99_us']:.0f} "
            f"| {c['p50_us']:.0f} / {c['p99_us']:.0f} | {ratio:.1f}× "
            f"| {o['misses_per_tick']:.3f} | {o['late_share']:.3f} / {f['late_share']:.3f} "
            f"| {o['warm_start_s']:.2f} "
            f"| {100 * o['cpu_share']:.0f} % / {100 * f['cpu_share']:.0f} % "
            f"/ {100 * c['cpu_share']:.0f} %{physics_cpu} |"
        )
    return "\n".join(lines)


def floors(period: float, args: argparse.Namespace, group: str) -> dict[str, Any]:
    """The floor chain at `period` (--floor-seconds each): bare, with our critical path's compute,
    with that and the plant's physics (and with --live the live view's floor beside it), measured
    right before and again right after a group of runs (`group`: its trajectory and link, and
    which), so each group's limits come from the host as it was in the same minutes (`bracketed`):
    its speed drifts by tens of percent within an hour, more than the runs' figures move between
    two groups."""
    t, fifo, pin = f"{period * 1e3:g} ms", args.sched_fifo, args.pin_cpus
    print(f"  T = {t}, {group}: the floor ({args.floor_seconds:g} s) …", file=sys.stderr, flush=True)
    fl: dict[str, Any] = dict(floor(period, args.floor_seconds, fifo, pin=pin))
    print(
        f"  T = {t}, {group}: the floor with our critical path's compute in it …", file=sys.stderr, flush=True
    )
    fl["with_compute"] = floor(period, args.floor_seconds, fifo, compute=True, pin=pin)
    print(f"  T = {t}, {group}: the same with the plant's physics …", file=sys.stderr, flush=True)
    fl["with_compute_physics"] = floor(period, args.floor_seconds, fifo, compute=True, pin=pin, physics=True)
    if args.live:
        print(f"  T = {t}, {group}: the floor with the live view's floor beside it …", file=sys.stderr)
        fl["with_stream"] = floor(period, args.floor_seconds, fifo, stream=True, pin=pin)
    return fl


FLOOR_FIGURES = ("p50_us", "p99_us", "late_share", "cpu_share")


def bracketed(before: dict[str, Any], after: dict[str, Any]) -> dict[str, Any]:
    """A group's floors from those measured right before and right after its runs (`floors`):
    each figure the mean of the two, each histogram their sum, for the bare chain and each variant
    (with_compute, with_compute_physics, with_stream); the two kept as `before` and `after`. The
    runs sit between the two, so a drift of the host during them moves both ends alike."""

    def mean_of(b: dict[str, Any], a: dict[str, Any]) -> dict[str, Any]:
        out: dict[str, Any] = {k: round((b[k] + a[k]) / 2, 4) for k in FLOOR_FIGURES}
        out["histogram"] = summed_histograms([b["histogram"], a["histogram"]])
        if "live_messages" in b:
            out["live_messages"] = b["live_messages"] + a["live_messages"]
        return out

    fl = mean_of(before, after)
    for variant in ("with_compute", "with_compute_physics", "with_stream"):
        if variant in before:
            fl[variant] = mean_of(before[variant], after[variant])
    fl["before"], fl["after"] = before, after
    return fl


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--periods", default="10ms,7ms,5ms,4ms,3ms,2ms", help="comma-separated (default %(default)s)"
    )
    p.add_argument("--runs", type=int, default=10, help="realtime runs per period (default 10)")
    p.add_argument("--floor-seconds", type=float, default=5.0, help="the floor's length per period, s")
    p.add_argument("--out", default="runs/bench-period", help="run directories (default %(default)s)")
    p.add_argument("--json", help="also write the results to this file")
    p.add_argument(
        "--link",
        default="mq,zenoh",
        help="what both tick links ride, comma-separated, each measured: mq (this host's message "
        "queues), zenoh (default %(default)s)",
    )
    p.add_argument(
        "--trajectories", default="T1", help="comma-separated, each run at every period (default %(default)s)"
    )
    p.add_argument(
        "--live",
        action="store_true",
        help="every run with the live view on and a Foxglove client subscribed to all of it",
    )
    p.add_argument(
        "--cpu-latency-us",
        type=cpu_latency_arg,
        default=str(RealtimeKnobs.cpu_latency_us),
        help="the knob cpu_latency_us for the runs, and held by this process for the "
        "floors too (both under the same idle states); off: neither (default %(default)s, the "
        "runtime's default)",
    )
    p.add_argument(
        "--sched-fifo",
        type=int,
        default=RealtimeKnobs.sched_fifo,
        metavar="PRIO",
        help="the knob sched_fifo for the runs, and the floor's processes' SCHED_FIFO priority "
        "(0: the normal scheduler for both; default %(default)s, the runtime's default)",
    )
    p.add_argument(
        "--no-pin-cpus",
        dest="pin_cpus",
        action="store_false",
        help="the knob pin_cpus off for the runs, and the floor's processes unpinned too (default: "
        "both pinned, each process to its node's CPU, the runtime's default)",
    )
    args = p.parse_args(argv)
    links = args.link.split(",")
    if not links or any(link not in ("mq", "zenoh") for link in links):
        p.error(f"--link {args.link}: each of mq, zenoh")
    try:
        RealtimeKnobs(sched_fifo=args.sched_fifo)
    except ConfigError as e:
        p.error(f"--sched-fifo {args.sched_fifo}: {e}")
    cpu_latency = None if args.cpu_latency_us == "off" else int(args.cpu_latency_us)
    held = hold_cpu_latency(cpu_latency) if cpu_latency is not None else "off"
    periods = [parse_duration(x) for x in args.periods.split(",")]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    when = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    print(
        f"shortest period, realtime CT3 on {args.trajectories}, over {' and over '.join(links)} on every link"
        f"{', live view on, a client watching' if args.live else ''}; {when}; {os.cpu_count()} cores; "
        f"CPU latency limit (floor and runs): {held}; SCHED_FIFO (floor and runs): "
        f"{args.sched_fifo or 'off'}; processes pinned to CPUs (floor and runs): "
        f"{'yes' if args.pin_cpus else 'no'}",
        flush=True,
    )
    results, timers = [], {}
    for period in periods:
        compute = compute_alone(period)
        print(f"  T = {period * 1e3:g} ms: the timer loop …", file=sys.stderr, flush=True)
        timers[period] = timer_floor(period, args.floor_seconds, args.sched_fifo, pin=args.pin_cpus)
        for trajectory in args.trajectories.split(","):
            for link in links:
                group = f"{trajectory}, {link}"
                before = floors(period, args, f"{group}, before its runs")
                print(
                    f"  T = {period * 1e3:g} ms, {trajectory}, {link}: {args.runs} runs …",
                    file=sys.stderr,
                    flush=True,
                )
                ran = ours(
                    period,
                    args.runs,
                    out,
                    link,
                    trajectory,
                    live=args.live,
                    cpu_latency_us=cpu_latency,
                    sched_fifo=args.sched_fifo,
                    pin_cpus=args.pin_cpus,
                )
                fl = bracketed(before, floors(period, args, f"{group}, after its runs"))
                results.append(
                    {
                        "link": link,
                        "trajectory": trajectory,
                        "period_ms": period * 1e3,
                        "timer": timers[period],
                        "floor": fl,
                        "compute_alone": compute,
                        "ours": ran,
                        "targets": targets(fl, ran, compute["critical_path_us"]),
                    }
                )
    once = other_bounds.measure(results, args.trajectories.split(",")[0], out)
    print(
        "the bare timer loop (this process alone, paced at T): wake-up late p50 / p99, CPU of 2 cores: "
        + "; ".join(
            f"{period * 1e3:g} ms {t['late_p50_us']:.0f} / {t['late_p99_us']:.0f} µs, "
            f"{100 * t['cpu_share']:.1f} %"
            for period, t in timers.items()
        )
    )
    print(format_table(results))
    print(
        "the floor's p50 right before / right after each group's runs (µs; the table's is their mean): "
        + "; ".join(
            f"{r['link']} {r['trajectory']} {r['period_ms']:g} ms {r['floor']['before']['p50_us']:.0f} / "
            f"{r['floor']['after']['p50_us']:.0f}"
            for r in results
        )
    )
    print(
        "\nthe targets (limits from this invocation's floor and our critical path's compute alone: "
        + ", ".join(
            f"{r['period_ms']:g} ms {r['compute_alone']['critical_path_us']:.1f} µs = update "
            f"{r['compute_alone']['update_us']:.1f} + ID {r['compute_alone']['inverse_dynamics_us']:.1f} + "
            f"clamp {r['compute_alone']['clamp_us']:.1f} back to back; "
            f"{r['compute_alone']['critical_path_gap_us']:.1f} µs after a sleep of T each"
            for r in results[:: len(args.trajectories.split(",")) * len(links)]
        )
        + "):"
    )
    print(format_targets(results))
    print("\nthe other bounds, from the same invocation (bench/other_bounds.py):")
    print(other_bounds.format_bounds(results, once))
    if args.live:
        print(
            "\nthe floor alone → with the live view's floor beside it (a Foxglove server, no code "
            "of ours, and a client):"
        )
        print("| T (ms) | floor p50 (µs) | floor late share | floor CPU of 2 cores | client's messages |")
        print("| ---: | ---: | ---: | ---: | ---: |")
        for r in results[:: len(args.trajectories.split(",")) * len(links)]:
            f, w = r["floor"], r["floor"]["with_stream"]
            print(
                f"| {r['period_ms']:g} | {f['p50_us']:.0f} → {w['p50_us']:.0f} | {f['late_share']:.3f} → "
                f"{w['late_share']:.3f} | {100 * f['cpu_share']:.0f} % → {100 * w['cpu_share']:.0f} % "
                f"| {w['live_messages']} |"
            )
    for trajectory in args.trajectories.split(","):
        for link in links:
            sustained = [
                r["period_ms"]
                for r in results
                if r["trajectory"] == trajectory
                and r["link"] == link
                and r["ours"]["completed"] >= 0.9 * r["ours"]["runs"]
            ]
            print(
                f"\n{trajectory} over {link}: shortest period sustained (≥ 9 of 10 complete): "
                f"{min(sustained):g} ms"
                if sustained
                else f"\n{trajectory} over {link}: no period tried is sustained (≥ 9 of 10 complete)"
            )
    if args.json:
        Path(args.json).write_text(
            json.dumps(
                {
                    "date": when,
                    "live": args.live,
                    "cpu_latency": held,
                    "sched_fifo": args.sched_fifo,
                    "pin_cpus": args.pin_cpus,
                    "links": links,
                    "results": results,
                    "other_bounds": once,
                },
                indent=2,
            )
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
