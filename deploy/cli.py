"""`ddarm`: the command line of the testbed.

    ddarm reference --trajectory T1 --scheme all     the paper's experiment, in one process
    ddarm run --trajectory T1 --scheme CT3,RCT3,IJC3 --clock lockstep|realtime
                                                     the same, as nine processes over zenoh
    ddarm role plant|dynamics|supervisor|joint       one role as its own process

Run `ddarm COMMAND --help` for each command's options.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from bus.model.config import (
    ALL_SCHEMES,
    APPLY_DEADLINE_FRACTION,
    CPU_LATENCY_MAX_US,
    DEFAULT_SCHED_FIFO,
    DYNAMICS_BUDGET_FRACTION,
    TORQUE_WAIT_FRACTION,
    ConfigError,
    LiveConfig,
    RealtimeKnobs,
    RuntimeConfig,
    Scheme,
    SimConfig,
)
from deploy.exit_codes import ExitCode


def _ms(seconds: float) -> str:
    """A duration as the flags write it, e.g. 0.15 → "150ms"."""
    return f"{seconds * 1e3:g}ms"


def parse_duration(text: str) -> float:
    """'2ms', '500us', '0.002s' or '0.002' (seconds) → seconds (for argparse)."""
    from bus.transports.faults import FaultSpecError
    from bus.transports.faults import parse_duration as duration

    try:
        return duration(text)
    except FaultSpecError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def cpu_latency_arg(text: str) -> str:
    """--cpu-latency-us: "off" or a limit in µs (an int ≥ 0)."""
    if text == "off" or (text.isdigit() and int(text) <= CPU_LATENCY_MAX_US):
        return text
    raise argparse.ArgumentTypeError(f"expected off or a latency in µs (0, 10, ...), not {text!r}")


def parse_schemes(text: str) -> list[Scheme]:
    """The schemes of --scheme; ConfigError for an unknown one or one named twice (each scheme's
    records are filed under its name: a second run would overwrite the first's)."""
    names = (
        ALL_SCHEMES if text.strip().lower() == "all" else [s.strip() for s in text.split(",") if s.strip()]
    )
    schemes = [Scheme.parse(s) for s in names]
    twice = sorted({s.name for s in schemes if [t.name for t in schemes].count(s.name) > 1})
    if twice:
        raise ConfigError(f"--scheme {text}: {', '.join(twice)} named twice; each scheme runs once")
    return schemes


def add_sim_arguments(p: argparse.ArgumentParser, schemes: str = "all") -> None:
    """Options that fix the simulation's result, shared by every command that runs the arm;
    `schemes`: this command's default --scheme."""
    p.add_argument(
        "--trajectory",
        default="T1",
        help="T1 (the paper's §5.1), T2 (all six joints), or a TOML file of [[waypoint]] tables",
    )
    p.add_argument(
        "--scheme",
        default=schemes,
        help=f"comma-separated schemes or 'all' ({', '.join(ALL_SCHEMES)}); default {schemes}",
    )
    p.add_argument(
        "--config", help="TOML file of SimConfig fields (see bus/model/config.py); flags override it"
    )
    p.add_argument(
        "--period", type=parse_duration, help=f"control period, e.g. 1ms (default {_ms(SimConfig.period)})"
    )
    p.add_argument(
        "--exact-model",
        action="store_true",
        help="the dynamics server uses the true parameters (no mismatch)",
    )
    p.add_argument(
        "--mismatch",
        type=float,
        help=f"max relative per-link mass/inertia error (default {SimConfig.mismatch:.2f})",
    )
    p.add_argument(
        "--mismatch-seed", type=int, help=f"seed of the model errors (default {SimConfig.mismatch_seed})"
    )
    p.add_argument(
        "--noise-seed", type=int, help=f"seed of the sensor-noise streams (default {SimConfig.noise_seed})"
    )
    p.add_argument(
        "--no-quantization",
        action="store_true",
        help=f"ideal encoders (no {SimConfig.encoder_bits}-bit quantization)",
    )
    p.add_argument(
        "--velocity-sensor",
        action="store_true",
        help="add a noisy velocity sensor, fused in the Kalman filter",
    )
    p.add_argument(
        "--allow-saturation",
        action="store_true",
        help="run even if the trajectory needs more torque than the limits (warns)",
    )


def config_from_args(args: argparse.Namespace) -> SimConfig:
    """SimConfig from --config, then the flags on top."""
    data: dict[str, Any] = SimConfig.from_toml(args.config).to_dict() if args.config else {}
    if args.period is not None:
        data["period"] = args.period
        data.setdefault("physics_substep", min(0.0005, args.period))
    if args.mismatch is not None:
        data["mismatch"] = args.mismatch
    if args.exact_model:
        data["mismatch"] = 0.0
    if args.mismatch_seed is not None:
        data["mismatch_seed"] = args.mismatch_seed
    if args.noise_seed is not None:
        data["noise_seed"] = args.noise_seed
    if args.no_quantization:
        data["encoder_bits"] = 0
    if args.velocity_sensor:
        data["velocity_sensor"] = True
    if getattr(args, "fault", None):  # sensor faults belong to the plant's sensors: SimConfig
        from bus.transports.faults import parse_faults

        data.update(parse_faults(args.fault).sensor)
    return SimConfig.from_dict(data)


def cmd_reference(args: argparse.Namespace) -> int:
    from deploy.experiment import SaturationError, run_reference_experiment
    from deploy.progress import RunProgress
    from supervisor.report import format_table2
    from supervisor.trajectory import load_trajectory

    config = config_from_args(args)
    schemes = parse_schemes(args.scheme)
    trajectory = load_trajectory(args.trajectory)
    display = RunProgress(enabled=not args.quiet and not args.json)  # (no deadlines here: no misses)
    try:
        with display:
            display.expect(s.name for s in schemes)
            run_dir, summary = run_reference_experiment(
                trajectory,
                schemes,
                config,
                out_base=args.out,
                figures=not args.no_figures,
                allow_saturation=args.allow_saturation,
                progress=lambda scheme, i, n_schemes, k, n: display.update(scheme, k, n),
            )
    except SaturationError as e:
        print(f"ddarm reference: {e}", file=sys.stderr)
        return ExitCode.NEEDS_SATURATION
    for w in summary["saturation_warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        model = (
            "exact model"
            if config.mismatch == 0
            else (f"estimated model ±{config.mismatch:.0%} (seed {config.mismatch_seed})")
        )
        print(
            f"\nTrajectory {trajectory.name}, T = {config.period * 1e3:g} ms, {model}, "
            f"encoder {config.encoder_bits or 'ideal'} bits\n"
        )
        print(format_table2(summary["schemes"]))
        print(f"\nrun directory: {run_dir}")
    return ExitCode.OK


def runtime_from_args(args: argparse.Namespace, base: dict[str, Any] | None = None) -> Any:
    from bus.model.config import RuntimeConfig

    data = dict(base or {})
    data["clock"] = args.clock
    knobs = dict(data.get("knobs", {}))
    if getattr(args, "gc", None):
        knobs["gc_mode"] = args.gc
    if getattr(args, "sched_fifo", None) is not None:
        knobs["sched_fifo"] = args.sched_fifo
    if getattr(args, "timer_slack_ns", None) is not None:
        knobs["timer_slack_ns"] = args.timer_slack_ns
    if getattr(args, "cpu_latency_us", None) is not None:
        knobs["cpu_latency_us"] = None if args.cpu_latency_us == "off" else int(args.cpu_latency_us)
    data["knobs"] = knobs
    links = dict(data.get("links", {}))
    for name in ("fieldbus", "wiring"):
        if getattr(args, name, None):
            links[name] = getattr(args, name)
    if links:
        data["links"] = links
    if getattr(args, "fault", None):
        from bus.transports.faults import parse_faults

        plan = parse_faults(args.fault)
        data["faults"] = {link: lf.to_dict() for link, lf in plan.links.items()}
        data["dynamics_slow"] = plan.dynamics_slow
        data["process_faults"] = plan.process
    if getattr(args, "fault_seed", None) is not None:
        data["fault_seed"] = args.fault_seed
    live_where = {"host": getattr(args, "live_host", None), "port": getattr(args, "live_port", None)}
    if getattr(args, "live", False):
        data["live"] = {**data.get("live", {}), "enabled": True}
        data["live"].update({k: v for k, v in live_where.items() if v is not None})
    elif any(v is not None for v in live_where.values()):
        raise ConfigError("--live-host and --live-port need --live")
    for name in (
        "torque_wait",
        "apply_deadline",
        "dynamics_budget",
        "max_consecutive_misses",
        "tracking_error_limit",
        "heartbeat_timeout",
    ):
        value = getattr(args, name, None)
        if value is not None:
            data[name] = value
    return RuntimeConfig.from_dict(data)


def cmd_run(args: argparse.Namespace) -> int:
    from bus.transports.transport import transport_config_from_args
    from deploy.launch import LaunchFailed, run_distributed
    from supervisor.report import format_table2
    from supervisor.trajectory import load_trajectory

    config = config_from_args(args)
    runtime = runtime_from_args(args)
    schemes = parse_schemes(args.scheme)
    trajectory = load_trajectory(args.trajectory)  # validate here: a clear error before any process
    from deploy.experiment import SaturationError, check_feasible

    try:
        check_feasible(trajectory, config, args.allow_saturation)
    except SaturationError as e:
        print(f"ddarm run: {e}", file=sys.stderr)
        return ExitCode.NEEDS_SATURATION
    try:
        run_dir, summary = run_distributed(
            args.trajectory,
            schemes,
            config,
            runtime,
            out_base=args.out,
            transport=transport_config_from_args(args),
            quiet=args.json,
            figures=not args.no_figures,
            prefork=args.prefork,
        )
    except LaunchFailed as e:
        print(f"ddarm run: {e}", file=sys.stderr)
        return ExitCode.RUN_FAILED
    if args.json:
        print(json.dumps(summary, indent=2))
        return ExitCode.OK
    print(
        f"\nTrajectory {trajectory.name}, {len(schemes)} scheme(s), nine processes over zenoh, "
        f"clock {runtime.clock}, T = {config.period * 1e3:g} ms\n"
    )
    print(format_table2(summary["schemes"]))
    print("\nPer scheme: ticks, deadline misses (joint fallbacks + late at plant), latency p50/p99 (µs)")
    for entry in summary["schemes"]:
        lat = entry.get("latency_us", {})
        hops = ", ".join(f"{h} {v['p50']:.0f}/{v['p99']:.0f}" for h, v in lat.items() if v["n"])
        misses = entry["deadline_misses"]["total"]
        print(f"  {entry['scheme']:5s} {entry['ticks']} ticks, {misses} misses; {hops}")
    if summary.get("outcome") == "safe_stop":
        for stop in summary.get("safe_stops", [summary["safe_stop"]]):
            print(f"\nSAFE STOP ({stop.get('scheme', '')}) at tick {stop.get('tick')}: {stop['reason']}")
            plant = stop.get("plant", {})
            if plant.get("duration_s") is not None:
                print(f"  the arm was at rest and braked after {plant['duration_s']:.3f} s (simulated)")
    for skipped in summary.get("not_run", []):
        print(f"  not run: {skipped['scheme']} ({skipped['reason']})")
    for gone in summary.get("process_exits", []):
        print(
            f"  process {gone['node']} (pid {gone['pid']}) {gone['exit']} {gone['after_s']:.1f} s after start"
        )
    if "can_bus_load" in summary:
        from bus.can.load import format_run_load

        print("\n" + format_run_load(summary["can_bus_load"], config.period))
    print(f"\nrun directory: {run_dir}")
    return ExitCode.of_run(summary)


def cmd_deploy(args: argparse.Namespace) -> int:
    from pathlib import Path

    from bus.transports.transport import transport_config_from_args
    from deploy.launch import LaunchFailed, recorded_status, run_distributed, stop_recorded
    from deploy.topology import load_topology

    topology = load_topology(args.topology)
    state = Path(args.out) / f"deploy-{topology.name}.json"
    if args.action == "down":
        for line in stop_recorded(state, topology=topology):
            print(line)
        print(f"ddarm deploy down: nothing of {topology.name} is running")
        return ExitCode.OK
    if args.action == "status":
        rows = recorded_status(state)
        if not rows:
            print(f"{topology.name}: not running (no {state})")
        for node, host, pid, alive in rows:
            print(f"{node:10s} {host:12s} pid {pid:7d} {'running' if alive else 'gone'}")
        return ExitCode.OK
    if state.exists() and any(alive for *_, alive in recorded_status(state)):
        print(
            f"ddarm deploy up: {topology.name} is already running (ddarm deploy down first)", file=sys.stderr
        )
        return ExitCode.RUN_FAILED
    from supervisor.trajectory import load_trajectory

    config, runtime = config_from_args(args), runtime_from_args(args)
    load_trajectory(args.trajectory)
    try:
        run_dir, summary = run_distributed(
            args.trajectory,
            parse_schemes(args.scheme),
            config,
            runtime,
            out_base=args.out,
            quiet=args.json,
            topology=topology,
            state_file=state,
            transport=transport_config_from_args(args),
            figures=not args.no_figures,
            prefork=args.prefork,
        )
    except LaunchFailed as e:
        stop_recorded(state)
        print(f"ddarm deploy up: {e}", file=sys.stderr)
        return ExitCode.RUN_FAILED
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        from supervisor.report import format_table2

        print(format_table2(summary["schemes"]))
        print(f"\nrun directory: {run_dir}")
    return ExitCode.of_run(summary)


def cmd_faults(args: argparse.Namespace) -> int:
    from bus.transports.faults import FaultSpecError, parse_probability
    from bus.transports.faults import parse_duration as fault_duration
    from deploy.campaign import format_campaign, run_campaign
    from supervisor.trajectory import load_trajectory

    config, runtime = config_from_args(args), runtime_from_args(args)
    load_trajectory(args.trajectory)
    schemes = parse_schemes(args.scheme)
    latencies = [fault_duration(x) for x in args.latency.split(",")]
    losses = [parse_probability(x) for x in args.loss.split(",")]
    try:
        noises = [float(x) for x in args.noise.split(",")]
    except ValueError:
        raise FaultSpecError(f"--noise {args.noise!r}: expected comma-separated numbers (rad)") from None
    out, points = run_campaign(
        args.trajectory,
        schemes,
        config,
        runtime,
        latencies,
        losses,
        noises,
        out_base=args.out,
        quiet=args.json,
        prefork=args.prefork,
    )
    if args.json:
        print(json.dumps(points, indent=2))
    else:
        print(format_campaign(points, [s.name for s in schemes]))
        print(f"\ncampaign: {out} (campaign.md, campaign.json, campaign.png)")
    return ExitCode.OK


def cmd_estop(args: argparse.Namespace) -> int:
    from pathlib import Path

    from bus.transports.transport import TransportConfig
    from deploy.launch import EstopFailed, describe_estop, send_estop

    pids = Path(args.run_dir) / "pids.json"
    if not pids.exists():
        print(f"ddarm estop: {pids} not found: is {args.run_dir} a running run's directory?", file=sys.stderr)
        return ExitCode.BAD_INPUT
    try:
        record = json.loads(pids.read_text())
    except (OSError, ValueError) as e:
        print(f"ddarm estop: {pids}: unreadable ({e})", file=sys.stderr)
        return ExitCode.BAD_INPUT
    hub = record.get("hub")
    if not hub:
        print(f"ddarm estop: {pids} names no supervisor endpoint", file=sys.stderr)
        return ExitCode.BAD_INPUT
    tls_dir = args.tls_dir or record.get("tls_dir")
    transport = TransportConfig(tls_dir=tls_dir, access_control=bool(record.get("access_control")))
    try:
        ack = send_estop(hub, args.reason, transport)
    except EstopFailed as e:
        print(f"ddarm estop: {e}", file=sys.stderr)
        return ExitCode.RUN_FAILED
    except FileNotFoundError as e:  # the operator certificate is missing
        print(f"ddarm estop: {e}", file=sys.stderr)
        return ExitCode.BAD_INPUT
    print(f"ddarm estop: {describe_estop(ack)}")
    return ExitCode.OK


def cmd_bus_load(args: argparse.Namespace) -> int:
    from bus.can.load import budget_table

    try:
        periods = tuple(parse_duration(p) for p in args.periods.split(","))
    except argparse.ArgumentTypeError as e:
        print(f"ddarm bus-load: {e}", file=sys.stderr)
        return ExitCode.BAD_INPUT
    print(budget_table(periods))
    return ExitCode.OK


def cmd_role(args: argparse.Namespace) -> int:
    """Run one role; when it returns (its files written, its sessions closed), end the process at
    once with os._exit: interpreter finalization tearing down zenoh's native threads (or a daemon
    thread inside a native call) can abort the process ("FATAL: exception not rethrown", SIGABRT;
    CI saw it once in a supervisor after an e-stop), which the launcher reads as a crash."""
    import os

    from bus.transports.transport import transport_config_from_args
    from deploy.roles import main as role_main

    rc = role_main(
        args.role,
        args.joint,
        args.config,
        args.run_dir,
        transport_config_from_args(args),
        trajectory=args.trajectory,
        schemes=args.schemes,
        links={name: getattr(args, name) for name in ("fieldbus", "wiring") if getattr(args, name)},
    )
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def add_distributed_arguments(p: argparse.ArgumentParser) -> None:
    """Options of every command that runs the nine processes (ddarm run, ddarm deploy up)."""
    from bus.transports.transport import add_bus_arguments

    p.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        default="lockstep",
        help="lockstep: bit-reproducible, simulated time; realtime: wall-clock period",
    )
    p.add_argument(
        "--torque-wait",
        dest="torque_wait",
        type=parse_duration,
        help="how long a joint waits for τ(k) after its sample before the IJC fallback "
        f"(default {TORQUE_WAIT_FRACTION:g} T)",
    )
    p.add_argument(
        "--apply-deadline",
        dest="apply_deadline",
        type=parse_duration,
        help="a command later than this after the sample is a miss at the plant "
        f"(default {APPLY_DEADLINE_FRACTION:g} T)",
    )
    p.add_argument(
        "--dynamics-budget",
        dest="dynamics_budget",
        type=parse_duration,
        help="the dynamics server's budget from inputs complete to τ published "
        f"(default {DYNAMICS_BUDGET_FRACTION:g} T)",
    )
    p.add_argument(
        "--gc",
        choices=("default", "freeze"),
        help="freeze: gc.freeze() + gc.disable() in every process while the arm is active",
    )
    p.add_argument(
        "--sched-fifo",
        dest="sched_fifo",
        type=int,
        metavar="PRIO",
        help="realtime: every process runs SCHED_FIFO at this priority (root only; default "
        f"{DEFAULT_SCHED_FIFO}; 0 = the normal scheduler); lockstep never does",
    )
    p.add_argument(
        "--timer-slack-ns",
        dest="timer_slack_ns",
        type=int,
        help="prctl(PR_SET_TIMERSLACK) for every process (kernel default 50000)",
    )
    p.add_argument(
        "--cpu-latency-us",
        dest="cpu_latency_us",
        type=cpu_latency_arg,
        metavar="US|off",
        help="every process holds this CPU wake-up latency limit (/dev/cpu_dma_latency, root), so "
        f"idle CPUs poll instead of halting (default {RealtimeKnobs.cpu_latency_us}; off = the "
        "kernel's default)",
    )
    links = p.add_argument_group(
        "links",
        "what the fieldbus (supervisor, dynamics server, joints) and the wiring (joints <-> plant) "
        "ride: zenoh (default) or a CAN link can|canfd:INTERFACE:CHANNEL[:PORT], INTERFACE one of "
        "socketcan (vcan0, can0), udp_multicast (a group such as 239.74.163.2; for kernels without "
        "SocketCAN), virtual. Frames: bus/can/ddarm.dbc (classic) or ddarm_fd.dbc (canfd). Every "
        "CAN link's traffic is logged in candump format to RUN_DIR/can/LINK.log.",
    )
    from bus.transports.faults import FAULT_HELP

    faults = p.add_argument_group(
        "faults",
        "inject faults, seeded and recorded in summary.json (repeat --fault; bus/transports/faults.py):\n"
        "  --fault LINK:KIND=VALUE,...   LINK fieldbus or wiring; KIND:\n"
        + "\n".join("    " + line for line in FAULT_HELP.splitlines()[3:] if line.strip())
        + "\n  --fault sensor:encoder_noise=1e-4,velocity_noise=0.05,stuck=3@0.5s"
        "\n  --fault dynamics:slow=0.3ms      added compute time per tick in the dynamics server"
        "\n  --fault process:kill=joint3@1s   SIGKILL at run time 1 s (stop=NODE@T[,for=0.5s]: SIGSTOP)",
    )
    faults.add_argument("--fault", action="append", default=[], metavar="SPEC", help="a fault, see above")
    faults.add_argument(
        "--fault-seed",
        type=int,
        default=None,
        help=f"seed of the fault decisions (default {RuntimeConfig.fault_seed})",
    )
    faults.add_argument(
        "--max-misses",
        dest="max_consecutive_misses",
        type=int,
        help="N deadline misses in a row at a joint → safe stop "
        f"(default {RuntimeConfig.max_consecutive_misses})",
    )
    faults.add_argument(
        "--heartbeat-timeout",
        dest="heartbeat_timeout",
        type=parse_duration,
        help="a node silent this long with the arm active → safe stop (default "
        f"{_ms(RuntimeConfig(clock='realtime').watchdog_timeout)} realtime, "
        f"{RuntimeConfig(clock='lockstep').watchdog_timeout:g}s lockstep)",
    )
    faults.add_argument(
        "--tracking-limit",
        dest="tracking_error_limit",
        type=float,
        help=f"|q_d − q| beyond this (rad) → safe stop (default {RuntimeConfig.tracking_error_limit:g})",
    )
    links.add_argument(
        "--fieldbus",
        metavar="LINK",
        help="auto (default: mq in realtime when every node is on this host, else zenoh), zenoh, "
        "mq (same-host POSIX message queues), or a CAN link, e.g. can:socketcan:vcan0",
    )
    links.add_argument(
        "--wiring", metavar="LINK", help="as --fieldbus; e.g. can:udp_multicast:239.74.163.2:43114"
    )
    live = p.add_argument_group(
        "live view",
        "watch the run in Foxglove while it runs (off by default: then no node sends anything for it):\n"
        "the supervisor serves the joints' q, q_d, error, v̂, τ, the hops' latencies, the deadline\n"
        "misses, each node's health, the safe stop and the arm in 3-D over a Foxglove WebSocket;\n"
        "in Foxglove: Open connection → Foxglove WebSocket → ws://HOST:PORT (docs/live-view.md)",
    )
    live.add_argument("--live", action="store_true", help="serve the live view (supervisor.live)")
    live.add_argument(
        "--live-host",
        dest="live_host",
        metavar="HOST",
        help=f"the address it listens on, on the supervisor's host (default {LiveConfig.host})",
    )
    live.add_argument(
        "--live-port",
        dest="live_port",
        type=int,
        metavar="PORT",
        help=f"its TCP port (default {LiveConfig.port})",
    )
    add_bus_arguments(p)
    p.add_argument("--out", default="runs", help="base folder of run directories (default ./runs)")
    p.add_argument("--json", action="store_true", help="print summary.json to stdout instead of the table")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures (faster)")
    p.add_argument(
        "--prefork",
        action="store_true",
        help="fork this host's roles from one process that has imported their libraries "
        "(one import instead of nine: a faster start on slow hosts such as the vcan VM)",
    )


def build_parser() -> argparse.ArgumentParser:
    from bus.transports.transport import add_bus_arguments

    parser = argparse.ArgumentParser(
        prog="ddarm", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p = sub.add_parser(
        "reference",
        help="run the paper's experiment in one process (the oracle)",
        description="Simulate the arm, its joint controllers and the dynamics server in "
        "one process; print a Table-2-style comparison; write a run directory "
        "(summary.json, provenance.json, timeseries.mcap, figures/).",
    )
    add_sim_arguments(p)
    p.add_argument("--out", default="runs", help="base folder of run directories (default ./runs)")
    p.add_argument("--json", action="store_true", help="print summary.json to stdout instead of the table")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures (faster)")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    p.set_defaults(func=cmd_reference)

    p = sub.add_parser(
        "run",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        help="run the experiment as nine processes over zenoh (the mission)",
        description="Start the supervisor, the dynamics server, six joint controllers and "
        "the plant as processes on this machine, run each scheme, gather "
        "telemetry into a run directory (as `ddarm reference`, plus per-hop "
        "latency and deadline statistics), and stop everything.",
    )
    add_sim_arguments(p, schemes="CT3,RCT3,IJC3")
    add_distributed_arguments(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser(
        "deploy",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        help="run on several hosts from a topology file (up, down, status)",
        description="up: start the roles on their hosts (deploy/topology.py documents the file), run, "
        "bring the run directory together, stop everything; down: stop whatever a run of this "
        "topology left (idempotent); status: what is running.",
    )
    p.add_argument("action", choices=("up", "down", "status"))
    p.add_argument("--topology", required=True, help="topology TOML: hosts, how to reach them, roles → hosts")
    add_sim_arguments(p, schemes="CT3")
    add_distributed_arguments(p)
    p.set_defaults(func=cmd_deploy)

    p = sub.add_parser(
        "faults",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        help="fault campaign: sweep fieldbus latency × loss × encoder noise (lockstep)",
        description="Run the schemes (default CT3, RCT3, IJC3) as nine processes in lockstep at every "
        "point of fieldbus latency × fieldbus loss × encoder noise, and write campaign.json, "
        "campaign.md (a table of tracking error, deadline misses and safety outcome) and "
        "campaign.png under a new folder of --out. Every point is reproducible (seeded faults).",
    )
    add_sim_arguments(p, schemes="CT3,RCT3,IJC3")
    add_distributed_arguments(p)
    p.add_argument(
        "--latency", default="0,0.2ms,0.4ms,0.6ms,0.8ms", help="fieldbus latencies (comma-separated)"
    )
    p.add_argument(
        "--loss", default="0,5%", help="fieldbus loss probabilities (comma-separated, %% or fraction)"
    )
    p.add_argument("--noise", default="0,0.0002", help="encoder noise std devs, rad (comma-separated)")
    p.set_defaults(func=cmd_faults)

    p = sub.add_parser(
        "estop",
        help="operator e-stop: stop the arm of a running run safely",
        description="Tell the supervisor of a running `ddarm run` or `ddarm deploy up` to stop the arm "
        "safely (the plant damps every axis, then engages the holding brakes) and end the run, "
        "exactly as a lost heartbeat would. The run directory's pids.json says where its supervisor is "
        "and, for a secured run, which TLS files it uses: the e-stop goes with the `operator` "
        "certificate there (deploy/certs.sh makes it), the only identity that may send it. Exits 0 once "
        "the supervisor has acknowledged (and says whether the safe stop began, at which tick), 1 "
        "with one line if there is no route to it in 1 s or no answer in 1 s more, 2 on a bad run "
        "directory or missing certificate.",
    )
    p.add_argument("--run-dir", required=True, help="the run directory of the running run")
    p.add_argument("--reason", default="ddarm estop", help="recorded in summary.json")
    p.add_argument("--tls-dir", default=None, help="the certificates' folder, if not the run's own")
    p.set_defaults(func=cmd_estop)

    p = sub.add_parser(
        "bus-load",
        help="print the CAN bus-load budget per tick, from the DBC files",
        description="Frames, bits (worst-case bit stuffing) and bus time per tick on each link, "
        "classic CAN at 1 Mbit/s and CAN FD with bit-rate switching (1/5 Mbit/s), and the load "
        "at each period. A run with CAN links also measures it (summary.json: can_bus_load).",
    )
    p.add_argument("--periods", default="2ms,1ms", help="comma-separated periods (default 2ms,1ms)")
    p.set_defaults(func=cmd_bus_load)

    p = sub.add_parser(
        "role",
        help="run one role as a process (started by `ddarm run` and deploy)",
        description="Run one role of the distributed controller until the supervisor "
        "shuts it down. The command line names the role (and joint).",
    )
    p.add_argument("role", choices=("plant", "dynamics", "supervisor", "joint"))
    p.add_argument("--joint", type=int, help="joint number 1..6 (role joint)")
    p.add_argument("--config", required=True, help="the run's config.json (sim and runtime sections)")
    p.add_argument(
        "--run-dir",
        help="supervisor: the run directory (it writes the run there; the other roles send their "
        "telemetry to it over the bus and write no files)",
    )
    p.add_argument("--trajectory", help="supervisor: T1, T2 or a TOML file")
    p.add_argument("--schemes", help="supervisor: comma-separated schemes")
    p.add_argument("--fieldbus", metavar="LINK", help="this process's fieldbus channel (over config.json's)")
    p.add_argument("--wiring", metavar="LINK", help="this process's wiring channel (over config.json's)")
    add_bus_arguments(p)
    p.set_defaults(func=cmd_role)
    return parser


def main(argv: list[str] | None = None) -> int:
    from bus.transports.faults import FaultSpecError
    from supervisor.trajectory import TrajectoryError

    args = build_parser().parse_args(argv)
    if args.command != "role":  # SIGTERM unwinds like Ctrl-C: every child is stopped and reaped
        import signal

        def terminate(signum: int, frame: Any) -> None:
            raise SystemExit(128 + signum)

        signal.signal(signal.SIGTERM, terminate)
    try:
        return int(args.func(args))
    except (TrajectoryError, ConfigError, FaultSpecError) as e:
        print(f"ddarm {args.command}: {e}", file=sys.stderr)
        return ExitCode.BAD_INPUT
    except KeyboardInterrupt:
        print(f"ddarm {args.command}: interrupted", file=sys.stderr)
        return ExitCode.INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
