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

import os
import signal
import socket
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


def load_run_config(path: str | Path) -> tuple[SimConfig, RuntimeConfig]:
    run = RunConfig.load(path)
    return run.sim, run.runtime


def load_placement(path: str | Path) -> dict[str, str]:
    """node → host name, as the launcher wrote it into config.json (empty: all on one host)."""
    return RunConfig.load(path).placement


def load_figures(path: str | Path) -> bool:
    """Whether the supervisor writes the run's figures (config.json "figures", default true)."""
    return RunConfig.load(path).figures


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
    """Apply CPU affinity, SCHED_FIFO (realtime only), timer slack and the CPU latency limit to
    this process (before it starts threads: they inherit the policy); say what took effect."""
    import ctypes
    import os

    applied = {}
    if knobs.cpu_latency_us is not None:
        applied["cpu_latency"] = hold_cpu_latency(knobs.cpu_latency_us)
    cpus = knobs.cpus_for(node)
    if cpus:
        try:
            os.sched_setaffinity(0, set(cpus))
            applied["cpus"] = ",".join(map(str, cpus))
        except OSError as e:
            applied["cpus"] = f"not applied: {e}"
    if knobs.sched_fifo and clock == "realtime":
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(knobs.sched_fifo))
            applied["sched_fifo"] = str(knobs.sched_fifo)
        except (OSError, PermissionError) as e:
            applied["sched_fifo"] = f"not applied: {e}"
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
    sim, runtime = load_run_config(config_path)
    if links:  # this host's own channels for the CAN links (topology [hosts.H.can])
        import dataclasses

        runtime = dataclasses.replace(runtime, links={**runtime.links, **links})
    node_name = f"joint{joint}" if role == "joint" else role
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
                load_placement(config_path),
                figures=load_figures(config_path),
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
        _serve_profiled(node, node_name)
    return ExitCode.OK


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
    trajectory: Any,
    schemes: list[Scheme],
    placement: dict[str, str] | None,
    figures: bool,
    live: LiveView | None,
) -> int:
    """run_supervisor's run, with its live view (None: none)."""
    from supervisor.evaluation import tracking_accuracy
    from supervisor.node import RunFailed, SafetyStop, SupervisorNode
    from supervisor.rundir import provenance, write_json, write_run_directory
    from supervisor.telemetry import assemble, histogram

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
    stop_record: dict[str, Any] | None = None
    stops: list[dict[str, Any]] = []  # each scheme's safe stop, in order
    not_run: list[dict[str, str]] = []  # the schemes a stop left out, with the reason
    left_out: str | None = None
    runs, entries, histograms = [], [], {}
    all_hops: dict[str, list[Any]] = {}

    def report_steps() -> None:  # where the time went (slow hosts: the emulated vcan VM)
        steps = ", ".join(f"{what} {s:.1f} s" for what, s in node.step_seconds.items())
        print(f"  steps so far: {steps}", file=sys.stderr, flush=True)
        node.step_seconds.clear()

    try:
        node.wait_ready()
        report_steps()
        # each role's own pid and host, as it reports them (over ssh the launcher knows only its
        # ssh client's pid): what `ddarm deploy down` stops
        write_json(
            run_dir / "roles.json",
            {
                "supervisor": {"pid": os.getpid(), "host": socket.gethostname()},
                **{n: {"pid": st.pid, "host": st.host} for n, st in sorted(node.status.items())},
            },
        )
        # Clock offsets correct the hop latencies only between nodes on different hosts: on one
        # host CLOCK_MONOTONIC is shared, and an estimate (± half a round trip) would add noise.
        here = (placement or {}).get("supervisor")
        offsets = {
            n: off for n, (off, _) in node.clock_offsets.items() if (placement or {}).get(n, here) != here
        }
        for i, scheme in enumerate(schemes):
            if left_out is not None:  # a stop that ends the run: the rest are not run, and say why
                not_run.append({"scheme": scheme.name, "reason": left_out})
                print(f"  {scheme.name}: not run ({left_out})", file=sys.stderr, flush=True)
                continue
            stop_record = None
            try:
                label = node.run_scheme(trajectory, scheme, i)
            except SafetyStop:
                stop_record = node.stop_record
                assert stop_record is not None
                stop_record["scheme"] = scheme.name
                stops.append(stop_record)
                node.stop_record = None
                label = stop_record["label"]
                if stop_record.get("plant_lost"):  # no record of the arm: nothing to score
                    entries.append(
                        {
                            "scheme": scheme.name,
                            "ticks": 0,
                            "deadline_misses": {"total": 0},
                            "outcome": "safe_stop",
                            "safe_stop": stop_record,
                            "not_scored": stop_record["plant"]["note"],
                        }
                    )
                    print(f"  {scheme.name}: SAFE STOP: {stop_record['reason']}", file=sys.stderr, flush=True)
                    print(f"safe stop: {stop_record['plant']['note']}", file=sys.stderr, flush=True)
                    left_out = f"the plant is gone: {stop_record['reason']}"
                    continue
                if "phase" in stop_record:  # e-stopped before the arm moved: nothing to score
                    entries.append(
                        {
                            "scheme": scheme.name,
                            "ticks": 0,
                            "deadline_misses": {"total": 0},
                            "outcome": "safe_stop",
                        }
                    )
                    print(f"  {scheme.name}: SAFE STOP before the arm moved", file=sys.stderr, flush=True)
                    print(f"safe stop: {stop_record['reason']}", file=sys.stderr, flush=True)
                    left_out = f"the run was e-stopped: {stop_record['reason']}"
                    continue
            run, stats, hops = assemble(
                run_dir / "telemetry" / label,
                scheme,
                trajectory,
                sim,
                runtime,
                offsets,
                allow_missing=stop_record is not None,
                until_tick=None if stop_record is None else stop_record["plant"].get("started_tick"),
            )
            stats["outcome"] = "safe_stop" if stop_record is not None else "completed"
            stats["cpu_s"]["supervisor"] = round(node.active_cpu_s, 4)  # the ninth process
            stats["counters"]["supervisor"] = {k: v for k, v in node.counters.items() if v}
            plant_status = node.status.get("plant")
            warm = plant_status.warm_start if plant_status is not None else None
            if warm is not None:  # realtime: how long the loop ran, arm held, before the trajectory's t = 0
                stats["warm_start"] = warm.to_json()
            stats["heartbeats"] = node.heartbeat_report()
            if stop_record is not None:
                stats["safe_stop"] = stop_record
            runs.append(run)
            entries.append({**tracking_accuracy(run), **stats})
            histograms[scheme.name] = {h: histogram(v) for h, v in hops.items()}
            for h, v in hops.items():
                all_hops.setdefault(h, []).append(v.ravel())
            warmed = f" after a {warm.seconds:g} s warm start ({warm.ended_by})" if warm is not None else ""
            print(
                f"  {scheme.name}: {'SAFE STOP' if stop_record else 'done'}, {stats['ticks']} ticks, "
                f"{stats['deadline_misses']['total']} deadline misses{warmed}",
                file=sys.stderr,
                flush=True,
            )
            report_steps()
            if stop_record is not None:
                print(f"safe stop: {stop_record['reason']}", file=sys.stderr, flush=True)
                left_out = ends_the_run(stop_record, node.lost)
                if left_out is None and i + 1 < len(schemes):
                    print("  the next scheme starts from rest", file=sys.stderr, flush=True)
    except RunFailed as e:
        print(f"ddarm run failed: {e}", file=sys.stderr, flush=True)
        node.shutdown()
        node.close()
        return ExitCode.RUN_FAILED
    node.shutdown()
    import numpy as np

    from supervisor.telemetry import percentiles_us

    merged = {h: percentiles_us(np.concatenate(v)) for h, v in all_hops.items()}
    summary = distributed_summary(trajectory.name, entries, runtime, type(transport).__name__, merged)
    summary["time_base"] = {
        "clock": "CLOCK_MONOTONIC of the supervisor's host; other hosts' offsets by round trip "
        "(smallest of 8), applied only between nodes on different hosts",
        "offsets_us": {
            n: {"offset": round(o / 1e3, 1), "rtt": round(r / 1e3, 1), "applied": n in offsets}
            for n, (o, r) in sorted(node.clock_offsets.items())
        },
    }
    summary["outcome"] = "safe_stop" if stops else "completed"
    if stops:
        summary["safe_stop"] = stops[0]
        if len(stops) > 1:
            summary["safe_stops"] = stops
    if not_run:
        summary["not_run"] = not_run
    elif node.estop_request is not None:  # came as the last scheme ended: the arm was at rest
        summary["estop_after_completion"] = node.estop_request.record()
    faults = {n: f for n, f in stats_faults(run_dir / "telemetry").items()}
    if runtime.faults or runtime.dynamics_slow or faults:
        summary["faults"] = {"config": runtime.faults, "seed": runtime.fault_seed, "injected": faults}
    write_json(run_dir / "latency_histograms.json", histograms)
    write_run_directory(
        run_dir,
        summary,
        provenance(
            {"sim": sim.to_dict(), "runtime": runtime.to_dict()},
            {
                "trajectory": {"name": trajectory.name, "source": trajectory.source},
                "schemes": [s.name for s in schemes],
                "seeds": {"mismatch_seed": sim.mismatch_seed, "noise_seed": sim.noise_seed},
            },
        ),
        runs,
        {"kind": "distributed"},
        figures=figures,
    )
    node.close()
    return ExitCode.SAFE_STOP if stops else ExitCode.OK


def ends_the_run(stop: dict[str, Any], lost: set[str]) -> str | None:
    """Why a scheme's safe stop leaves the schemes after it out, or None when the next can start
    from rest: a fault a node reported (a tracking error, misses in a row) leaves every node
    alive and the next configure releases the brakes; an operator's e-stop, a lost node or one
    in ERROR ends the run."""
    if stop.get("kind") == "fault" and not lost:
        return None
    if stop.get("kind") == "estop":
        return f"the run was e-stopped: {stop['reason']}"
    return f"{stop.get('scheme', 'a scheme')} stopped and its cause stays: {stop['reason']}"


def stats_faults(telemetry: Path) -> dict[str, dict[str, int]]:
    """What each node's fault layer injected (meta_fault_<link>_<counter>), summed over the run."""
    import numpy as np

    out: dict[str, dict[str, int]] = {}
    for path in sorted(telemetry.glob("*/*.npz")):
        with np.load(path) as f:
            for key in f.files:
                if key.startswith("meta_fault_"):
                    link, counter = key[len("meta_fault_") :].split("_", 1)
                    slot = out.setdefault(f"{path.stem}.{link}", {})
                    slot[counter] = int(f[key])  # cumulative per process: the last run's value
    return out


def distributed_summary(
    trajectory: str,
    entries: list[dict[str, Any]],
    runtime: RuntimeConfig,
    transport_name: str,
    latency_us: dict[str, Any],
) -> dict[str, Any]:
    """summary.json of a distributed run: per scheme, plus run-wide ticks, misses and latency."""
    summary: dict[str, Any] = {
        "kind": "distributed",
        "clock": runtime.clock,
        "transport": transport_name,
        "trajectory": trajectory,
        "schemes": entries,
        "ticks": sum(e["ticks"] for e in entries),
        "deadline_misses": sum(e["deadline_misses"]["total"] for e in entries),
        "latency_us": latency_us,
    }
    if len(entries) == 1:
        summary.update({k: v for k, v in entries[0].items() if k not in ("trajectory", "deadline_misses")})
        summary["deadline_misses_by_kind"] = entries[0]["deadline_misses"]
    return summary
