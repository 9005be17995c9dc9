"""`ddarm role ROLE`: run one role as its own process (what `ddarm run` and deploy start).

    ddarm role plant      --config C [bus options]
    ddarm role dynamics   --config C [bus options]
    ddarm role joint --joint N --config C [bus options]
    ddarm role supervisor --config C --run-dir D --trajectory T1 --schemes CT3,IJC3 [bus options]

C is the run's config.json (deploy/run_config.py: RunConfig.load reads it); D the
run directory, which only the supervisor writes: the other roles send their telemetry to it
over the bus (TELEMETRY), so their hosts need no file system in common with it. Each process
closes its bus session on exit, including on SIGTERM and Ctrl-C.
"""

from __future__ import annotations

import gc
import os
import signal
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bus.model.config import RuntimeConfig, Scheme, SimConfig
from bus.transports.can_transport import open_bus
from bus.transports.transport import Transport, TransportConfig
from deploy.exit_codes import ExitCode
from deploy.run_config import RunConfig

if TYPE_CHECKING:
    from supervisor.live import LiveView
    from supervisor.trajectory import Trajectory

#: a supervisor's exit code for each way its session ends (supervisor.session.Outcome)
OUTCOME_CODES = {"completed": ExitCode.OK, "safe_stop": ExitCode.SAFE_STOP, "run_failed": ExitCode.RUN_FAILED}


CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"
_cpu_latency_fd: int | None = None  # held open for the process's lifetime: the request stands


def hold_cpu_latency(limit_us: int, device: str = CPU_LATENCY_DEVICE) -> str:
    """Ask the kernel (PM QoS) to keep every CPU's wake-up latency ≤ limit_us until this process
    ends: write the limit as a 32-bit int to /dev/cpu_dma_latency and keep the file open (closing
    it, or exiting, withdraws the request). Returns what took effect, for the knobs line."""
    import os
    import struct

    global _cpu_latency_fd
    try:
        fd = os.open(device, os.O_WRONLY | os.O_CLOEXEC)
    except OSError as e:
        return f"not applied: {device}: {e.strerror}"
    try:
        os.write(fd, struct.pack("i", limit_us))
    except OSError as e:
        os.close(fd)
        return f"not applied: {device}: {e.strerror}"
    if _cpu_latency_fd is not None:
        os.close(_cpu_latency_fd)
    _cpu_latency_fd = fd
    return f"{limit_us} us"


def apply_knobs(knobs: Any, node: str, clock: str) -> dict[str, str]:
    """Apply CPU affinity (cpu_affinity; in realtime the pin_cpus layout), timer slack and the
    CPU latency limit to this process (before it starts threads: they inherit them); say what
    took effect. SCHED_FIFO (realtime, the tick's nodes) comes at activate, on every thread
    (bus.node: RoleNode.tick_policy): said here as "N while active"."""
    import ctypes
    import os

    applied = {}
    if knobs.cpu_latency_us is not None:
        applied["cpu_latency"] = hold_cpu_latency(knobs.cpu_latency_us)
    cpus = knobs.cpus_for(node, clock, os.sched_getaffinity(0))
    if cpus:
        try:
            os.sched_setaffinity(0, set(cpus))
            applied["cpus"] = ",".join(map(str, cpus))
        except OSError as e:
            applied["cpus"] = f"not applied: {e}"
    if knobs.sched_fifo and clock == "realtime" and node != "supervisor":
        applied["sched_fifo"] = f"{knobs.sched_fifo} while active"  # (RoleNode.tick_policy)
    if knobs.timer_slack_ns is not None:
        libc = ctypes.CDLL(None, use_errno=True)
        ok = libc.prctl(29, ctypes.c_ulong(knobs.timer_slack_ns), 0, 0, 0) == 0  # PR_SET_TIMERSLACK
        applied["timer_slack_ns"] = str(knobs.timer_slack_ns) if ok else "not applied"
    if knobs.gc_mode != "default":
        applied["gc"] = knobs.gc_mode
    return applied


def _terminate(signum: int, frame: Any) -> None:
    raise SystemExit(128 + signum)


def main(
    role: str,
    joint: int | None,
    config_path: str,
    run_dir: str | None,
    transport_config: TransportConfig,
    trajectory: str | None = None,
    schemes: str | None = None,
    links: dict[str, str] | None = None,
) -> int:
    """Run one role until it is told to shut down (or, for the supervisor, until the run ends)."""
    signal.signal(signal.SIGTERM, _terminate)
    # A thread holding the GIL keeps a transport callback waiting up to the switch interval
    # (5 ms by default): far too long for a 2 ms tick.
    sys.setswitchinterval(0.0002)
    run = RunConfig.load(config_path)  # config.json, read once
    sim, runtime = run.sim, run.runtime
    if links:  # this host's own channels for the CAN links (topology [hosts.H.can])
        import dataclasses

        runtime = dataclasses.replace(runtime, links={**runtime.links, **links})
    node_name = f"joint{joint}" if role == "joint" else role
    freeze_startup_heap()
    applied = apply_knobs(runtime.knobs, node_name, runtime.clock)
    if applied:
        print(f"{node_name}: real-time knobs: {applied}", file=sys.stderr, flush=True)
    from bus.node import Node

    Node.gc_mode = runtime.knobs.gc_mode
    runtime.check_links(sim)
    from bus.transports.faults import with_faults

    bus = open_bus(transport_config, runtime.links, sim.period, node=node_name)
    faulty = with_faults(bus, runtime.faults, runtime.fault_seed, node_name, runtime.clock, sim.period)
    with faulty as transport:
        if role == "supervisor":
            if run_dir is None:
                print("ddarm role supervisor: --run-dir D is required", file=sys.stderr)
                return ExitCode.BAD_INPUT
            return run_supervisor(
                transport,
                sim,
                runtime,
                Path(run_dir),
                trajectory or "T1",
                schemes or "CT3",
                run.placement,
                figures=run.figures,
            )
        node: Any
        if role == "plant":
            from plant_sim.node import PlantNode

            node = PlantNode(transport, sim, runtime)
        elif role == "dynamics":
            from dynamics_server.node import DynamicsNode

            node = DynamicsNode(transport, sim, runtime)
        elif role == "joint":
            from joint_controllers.node import JointNode

            if joint is None or not 1 <= joint <= 6:
                print("ddarm role joint: --joint N with N in 1..6 is required", file=sys.stderr)
                return ExitCode.BAD_INPUT
            node = JointNode(joint - 1, transport, sim, runtime)
        else:
            print(f"ddarm role: unknown role {role!r}", file=sys.stderr)
            return ExitCode.BAD_INPUT
        if runtime.clock == "realtime":  # SCHED_FIFO while ACTIVE (RoleNode.tick_policy)
            node.fifo_priority = runtime.knobs.sched_fifo
        _serve_profiled(node, node_name)
    return ExitCode.OK


def freeze_startup_heap() -> int:
    """Move every object this process holds now into the collector's permanent generation
    (gc.freeze) and return how many: its imports' ~100 000 objects and, in a forked role, the
    launcher's whole heap. A full collection then never walks them, nor writes to their pages:
    in a forked child the first one would copy the inherited heap page by page (copy-on-write)
    and stall the role for tens of ms, heartbeat thread included, at a moment the collector
    picks (bench/gc_fork.py measures both). Objects made later are collected as always."""
    gc.freeze()
    return gc.get_freeze_count()


PROFILE_ENV = "DDARM_PROFILE"


def _serve_profiled(node: Any, node_name: str) -> None:
    """node.serve(); with DDARM_PROFILE=DIR set, under cProfile on this thread's CPU clock
    (time.thread_time: a blocking wait costs nothing), the stats written to DIR/NODE.prof
    (read them with `python -m pstats`): where a role's own CPU per tick goes."""
    out = os.environ.get(PROFILE_ENV)
    if not out:
        node.serve()
        return
    import cProfile

    profiler = cProfile.Profile(time.thread_time)
    try:
        profiler.runcall(node.serve)
    finally:
        Path(out).mkdir(parents=True, exist_ok=True)
        profiler.dump_stats(str(Path(out) / f"{node_name}.prof"))


def run_supervisor(
    transport: Transport,
    sim: SimConfig,
    runtime: RuntimeConfig,
    run_dir: Path,
    trajectory_spec: str,
    scheme_list: str,
    placement: dict[str, str] | None = None,
    figures: bool = True,
) -> int:
    """Orchestrate every scheme, assemble and score the runs, write the run directory (with its
    figures/ unless figures=False). With runtime.live on, the live view's server runs in this
    process for the whole run (supervisor.live) and is stopped on every way out."""
    from supervisor.trajectory import load_trajectory

    trajectory = load_trajectory(trajectory_spec)
    schemes = [Scheme.parse(s) for s in scheme_list.split(",") if s.strip()]
    live = None
    if runtime.live.enabled:  # the live view (supervisor.live): its server in this process
        from supervisor.live import start_live_view

        live = start_live_view(runtime.live, sim, runtime.clock)
    try:
        return _supervise(transport, sim, runtime, run_dir, trajectory, schemes, placement, figures, live)
    finally:
        if live is not None:
            live.close()


def _supervise(
    transport: Transport,
    sim: SimConfig,
    runtime: RuntimeConfig,
    run_dir: Path,
    trajectory: Trajectory,
    schemes: list[Scheme],
    placement: dict[str, str] | None,
    figures: bool,
    live: LiveView | None,
) -> int:
    """run_supervisor's run, with its live view (None: none): a SupervisorNode on `transport`
    that prints its progress lines, driven by supervisor.session; the session's outcome as the
    exit code."""
    from supervisor.node import SupervisorNode
    from supervisor.session import SupervisorSession

    last = [0.0]

    def progress(scheme: str, tick: int, n: int) -> None:
        """Every PROGRESS_PERIOD_S and at the last tick: "  CT3: tick 471/1876, 3 misses" (the
        misses so far from the nodes' newest heartbeats); the launcher draws its progress bar
        from these lines (deploy/progress.py)."""
        from deploy.progress import PROGRESS_PERIOD_S, misses_so_far, progress_line

        now = time.monotonic()
        if now - last[0] > PROGRESS_PERIOD_S or tick >= n:
            last[0] = now
            print(progress_line(scheme, tick, n, misses_so_far(node.status)), file=sys.stderr, flush=True)

    node = SupervisorNode(transport, sim, runtime, run_dir / "telemetry", progress=progress, live=live)
    session = SupervisorSession(
        node, sim, runtime, run_dir, trajectory, schemes, placement, figures, type(transport).__name__
    )
    return OUTCOME_CODES[session.run()]
