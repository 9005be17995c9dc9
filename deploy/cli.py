"""`ddarm`: the command line of the testbed.

    ddarm reference --trajectory T1 --scheme all     the paper's experiment, in one process
    ddarm run --trajectory T1 --scheme CT3,RCT3,IJC3 --clock lockstep|realtime
                                                     the same, as nine processes (the tick
                                                     over same-host queues on one host, else
                                                     zenoh; the control plane over zenoh)
    ddarm role plant|dynamics|supervisor|joint       one role as its own process

Run `ddarm COMMAND --help` for each command's options.
"""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from bus.model.config import ALL_SCHEMES, LINKS, ConfigError, RuntimeConfig, Scheme, SimConfig
from deploy.exit_codes import ExitCode
from deploy.flags import (
    PRECEDENCE,
    RUNTIME_FLAGS,
    SIM_FLAGS,
    TRANSPORT_FLAGS,
    add_flags,
    add_transport_flags,
    apply_flags,
    cpu_latency_arg,
    parse_duration,
    transport_from_flags,
)
from deploy.run_config import RunConfig, build

__all__ = ["cpu_latency_arg", "parse_duration"]  # the benches' and tests' imports from here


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
        "--config",
        metavar="FILE",
        help="run-config TOML: tables [sim], [runtime], [transport] of those dataclasses' fields "
        "(bus/model/config.py, bus/transports/transport.py; deploy/run_config.py), or SimConfig's "
        f"fields alone; {PRECEDENCE}",
    )
    add_flags(p, SIM_FLAGS, {})
    p.add_argument(
        "--allow-saturation",
        action="store_true",
        help="run even if the trajectory needs more torque than the limits (warns)",
    )


def run_config_from_args(args: argparse.Namespace, base: RunConfig | None = None) -> RunConfig:
    """The RunConfig of a command line: `base` (default: --config's file, else the defaults), then
    every flag given over it (deploy/flags.py: SIM_FLAGS, RUNTIME_FLAGS, TRANSPORT_FLAGS)."""
    if base is None:
        base = RunConfig.from_toml(args.config) if getattr(args, "config", None) else RunConfig()
    return apply_flags(base, args, SIM_FLAGS + RUNTIME_FLAGS + TRANSPORT_FLAGS)


def config_from_args(args: argparse.Namespace) -> SimConfig:
    """SimConfig from --config, then the flags on top (run_config_from_args(args).sim)."""
    return run_config_from_args(args).sim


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


def runtime_from_args(args: argparse.Namespace, base: dict[str, Any] | None = None) -> RuntimeConfig:
    """RuntimeConfig from --config (or `base`, RuntimeConfig fields), then the flags on top."""
    start = None if base is None else RunConfig(runtime=build(RuntimeConfig, base, "", "runtime"))
    return run_config_from_args(args, start).runtime


def cmd_run(args: argparse.Namespace) -> int:
    from deploy.launch import LaunchFailed, run_distributed
    from supervisor.report import format_table2
    from supervisor.trajectory import load_trajectory

    run = run_config_from_args(args)
    config, runtime = run.sim, run.runtime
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
            transport=run.transport,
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
        f"\nTrajectory {trajectory.name}, {len(schemes)} scheme(s), nine processes "
        f"({', '.join(f'{name} over {kind}' for name, kind in summary.get('links', {}).items())}), "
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

    run = run_config_from_args(args)
    config, runtime = run.sim, run.runtime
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
            transport=run.transport,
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

    run = run_config_from_args(args)
    config, runtime = run.sim, run.runtime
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

    from deploy.roles import main as role_main

    rc = role_main(
        args.role,
        args.joint,
        args.config,
        args.run_dir,
        transport_from_flags(args),
        trajectory=args.trajectory,
        schemes=args.schemes,
        links={name: getattr(args, name) for name in LINKS if getattr(args, name)},
    )
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


def add_distributed_arguments(p: argparse.ArgumentParser) -> None:
    """Options of every command that runs the nine processes (ddarm run, ddarm deploy up)."""
    from bus.transports.faults import FAULT_HELP

    groups = {
        "links": p.add_argument_group(
            "links",
            "what the fieldbus (supervisor, dynamics server, joints) and the wiring (joints <-> plant) "
            "ride: auto (default: mq, this host's POSIX message queues, when every node is "
            "on one host, else zenoh), zenoh, mq, or a CAN link can|canfd:INTERFACE:CHANNEL[:PORT], "
            "INTERFACE one of socketcan (vcan0, can0), udp_multicast (a group such as 239.74.163.2; "
            "for kernels without SocketCAN), virtual. Frames: bus/can/ddarm.dbc (classic) or "
            "ddarm_fd.dbc (canfd). Every CAN link's traffic is logged in candump format to "
            "RUN_DIR/can/LINK.log.",
        ),
        "faults": p.add_argument_group(
            "faults",
            "inject faults, seeded and recorded in summary.json (repeat --fault; bus/transports/faults.py):\n"
            "  --fault LINK:KIND=VALUE,...   LINK fieldbus or wiring; KIND:\n"
            + "\n".join("    " + line for line in FAULT_HELP.splitlines()[3:] if line.strip())
            + "\n  --fault sensor:encoder_noise=1e-4,velocity_noise=0.05,stuck=3@0.5s"
            "\n  --fault dynamics:slow=0.3ms      added compute time per tick in the dynamics server"
            "\n  --fault process:kill=joint3@1s   SIGKILL at run time 1 s (stop=NODE@T[,for=0.5s]: SIGSTOP)",
        ),
        "live view": p.add_argument_group(
            "live view",
            "watch the run in Foxglove while it runs (off by default: then no node sends anything for it):\n"
            "the supervisor serves the joints' q, q_d, error, v̂, τ, the hops' latencies, the deadline\n"
            "misses, each node's health, the safe stop and the arm in 3-D over a Foxglove WebSocket;\n"
            "in Foxglove: Open connection → Foxglove WebSocket → ws://HOST:PORT (docs/live-view.md)",
        ),
    }
    groups["faults"].add_argument(
        "--fault", action="append", default=[], metavar="SPEC", help="a fault, see above"
    )
    add_flags(p, RUNTIME_FLAGS, groups)
    add_transport_flags(p)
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
        help="run the experiment as nine processes on this machine (the mission)",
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
    add_transport_flags(p)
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
