"""`ddarm run`: start the nine processes on this machine, run, gather, stop everything.

The supervisor listens on a free loopback port (the hub peer); the other eight connect to it
and listen on an ephemeral port of their own, so zenoh's gossip links them directly. Every
process gets the same config.json; the supervisor alone writes the run directory (the others
send it their telemetry over the bus). On a topology's hosts with a `workdir` (no shared file
system) config.json is shipped there and the supervisor's run directory brought back through
the host's exec prefix (deploy.staging). The launcher watches the processes: a process
that exits before the supervisor has finished fails the run at once (within ~50 ms), naming it;
Ctrl-C stops all; on every way out each child is terminated (SIGTERM, then SIGKILL) and reaped.
Logs of each process: <run dir>/logs/<name>.log.

`run_distributed` in steps: `plan_run` (the links resolved, config.json written, the staging
planned), `role_commands` (each node's command line), `open_group` (the process group, the CAN
monitor, the staging entered), `watch_group` (until the supervisor exits: a role's death,
Ctrl-C / SIGTERM with its e-stop, kill_after), `check_ending` (the supervisor's exit code) and
`finish_summary` (summary.json completed with what the launcher saw).
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bus.model.config import FIELDBUS, RuntimeConfig, Scheme, SimConfig
from bus.node import NODE_NAMES
from bus.transports.transport import TransportConfig, TransportUnavailable
from bus.wire.security import identity_of
from deploy.exit_codes import ExitCode
from deploy.flags import transport_switches
from deploy.prefork import ForkedProcess, Prefork, PreforkUnsafe
from deploy.progress import RunProgress, SupervisorLog
from deploy.run_config import RunConfig
from deploy.staging import RunStaging, StagingError
from deploy.topology import Host, Topology
from supervisor.rundir import new_run_dir, write_atomic

#: the supervisor's exits that end a run normally: done, or the arm stopped safely (the run
#: directory says why)
ENDED = (ExitCode.OK, ExitCode.SAFE_STOP)


class LaunchFailed(RuntimeError):
    """A process of the run died or the run did not finish; the message names the process."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def ddarm_command() -> list[str]:
    """How to start `ddarm` so that its command line names it (ps, pgrep -f ddarm)."""
    script = Path(sys.executable).with_name("ddarm")
    if script.exists():
        return [sys.executable, str(script)]
    return [sys.executable, "-m", "deploy.cli"]


def _join_all(threads: list[threading.Thread], timeout: float) -> None:
    for t in threads:
        t.join(timeout=timeout)


def describe_exit(rc: int) -> str:
    if rc < 0:
        try:
            return f"was killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"was killed by signal {-rc}"
    return f"exited with code {rc}"


class ProcessGroup:
    """Child processes by name; `stop()` terminates and reaps every one, always."""

    def __init__(self, prefork: Prefork | None = None) -> None:
        self.procs: dict[str, subprocess.Popen[bytes] | ForkedProcess] = {}
        self._logs: list[Any] = []
        self.prefork = prefork  # roles it holds are forked from it, not started afresh

    def start(self, name: str, argv: list[str], log: Path | None) -> None:
        if self.prefork is not None and name in self.prefork.children:
            self.procs[name] = self.prefork.start(name, argv, None if log is None else str(log))
            return
        out = open(log, "wb") if log is not None else None  # noqa: SIM115 (closed in stop)
        if out is not None:
            self._logs.append(out)
        self.procs[name] = subprocess.Popen(
            argv,
            stdout=out if out else None,
            stderr=subprocess.STDOUT if out else None,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )

    def first_dead(self, ignore: tuple[str, ...] = ()) -> tuple[str, int] | None:
        for name, p in self.procs.items():
            code = p.poll() if name not in ignore else None
            if code is not None:
                return name, int(code)
        return None

    def stop(self, grace: float = 3.0) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                try:
                    p.send_signal(signal.SIGCONT)  # a process a fault stopped (SIGSTOP) must hear SIGTERM
                    p.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
        end = time.monotonic() + grace
        for p in self.procs.values():
            try:
                p.wait(timeout=max(0.05, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        for f in self._logs:
            f.close()
        self._logs.clear()
        if self.prefork is not None:
            self.prefork.close()  # the ones never started

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def role_argv(name: str, config_path: str | Path, run_dir: str | Path, bus: list[str]) -> list[str]:
    """`ddarm role ...` for node `name`; only the supervisor is given the run directory."""
    base = ddarm_command() + ["role"]
    if name.startswith("joint"):
        base += ["joint", "--joint", name[len("joint") :]]
    else:
        base += [name]
    where = ["--run-dir", str(run_dir)] if name == "supervisor" else []
    return base + ["--config", str(config_path), *where, *bus]


def secured_links(runtime: RuntimeConfig, transport: TransportConfig) -> RuntimeConfig:
    """Under access control every link is zenoh: only zenoh's TLS carries who sent a message
    (a same-host queue or a CAN frame has no identity). "auto" becomes zenoh; another link
    asked for is refused (LaunchFailed, one line)."""
    if not transport.access_control:
        return runtime
    other = {name: spec for name, spec in runtime.links.items() if spec not in ("auto", "zenoh")}
    if other:
        asked = ", ".join(f"--{name} {spec}" for name, spec in other.items())
        raise LaunchFailed(
            f"--access-control needs every link on zenoh (only zenoh's TLS carries the sender's "
            f"identity; same-host queues and CAN frames carry none): drop {asked}"
        )
    return dataclasses.replace(runtime, links=dict.fromkeys(runtime.links, "zenoh"))


def same_host_links(runtime: RuntimeConfig, topology: Topology, run_dir: Path) -> RuntimeConfig:
    """Resolve the links: "auto" is "mq" when every node is on one host (either clock), else
    "zenoh"; "mq" gets this run's own queues (mq:NAMESPACE, from the launcher's pid and the run
    directory: two runs never cross), and the queues a killed run left are removed first
    (bus.transports.mq_transport.clean_stale). LaunchFailed for mq when the nodes are not all on one host."""
    import os

    hosts = {topology.placement[n] for n in NODE_NAMES}
    auto = "mq" if len(hosts) == 1 else "zenoh"
    runtime = dataclasses.replace(
        runtime, links={name: (auto if spec == "auto" else spec) for name, spec in runtime.links.items()}
    )
    mq = [name for name, spec in runtime.links.items() if spec == "mq" or spec.startswith("mq:")]
    if not mq:
        return runtime
    if len(hosts) > 1:
        raise LaunchFailed(
            f"links {', '.join(mq)} are mq (same-host queues), but the run spans hosts {sorted(hosts)}"
        )
    from bus.transports.mq_transport import clean_stale

    removed = clean_stale()
    if removed:
        print(f"ddarm: removed {len(removed)} message queues of runs no longer alive", file=sys.stderr)
    namespace = f"{os.getpid()}-{run_dir.name}"[:64].replace(".", "_")
    links = {name: (f"mq:{namespace}" if spec == "mq" else spec) for name, spec in runtime.links.items()}
    return dataclasses.replace(runtime, links=links)


@dataclasses.dataclass
class RunPlan:
    """A run's files and addresses, before any process starts: the run directory (config.json
    written in it), the runtime with its links resolved, the staging of the run's files to the
    hosts with a workdir (not yet entered), the supervisor's host, the trajectory file (None: a
    built-in trajectory, by name), the hub (the supervisor's zenoh endpoint), the protocol of
    the others' own endpoints ("tcp", "tls") and the bus flags every role is given."""

    run_dir: Path
    runtime: RuntimeConfig
    staging: RunStaging
    sup_host: Host
    trajectory_file: Path | None
    hub: str
    proto: str
    common: list[str]


def plan_run(
    trajectory: str,
    schemes: list[Scheme],
    sim: SimConfig,
    runtime: RuntimeConfig,
    out_base: str | Path,
    transport: TransportConfig,
    topology: Topology,
    figures: bool,
) -> RunPlan:
    """Resolve the links, make the run directory (with logs/), write its config.json, and plan
    its staging and addresses. LaunchFailed for a transport that cannot connect processes or
    links the run cannot have."""
    if topology.links:  # the topology says what the links ride (each host may name its own channel)
        runtime = dataclasses.replace(runtime, links={**runtime.links, **topology.links})
    if transport.backend != "zenoh":
        raise LaunchFailed(
            f"ddarm run starts separate processes; transport {transport.backend!r} "
            "cannot connect them (use zenoh)"
        )
    runtime = secured_links(runtime, transport)
    names = "-".join(s.name for s in schemes) if len(schemes) < 9 else "all"
    run_dir = new_run_dir(out_base, f"run-{runtime.clock}-{Path(trajectory).stem}-{names}").resolve()
    (run_dir / "logs").mkdir()
    runtime = same_host_links(runtime, topology, run_dir)
    config_path = run_dir / "config.json"
    config_path.write_text(RunConfig(sim, runtime, transport, topology.placement, figures).to_json())
    sup_host = topology.host_of("supervisor")
    used = {topology.placement[n]: topology.hosts[topology.placement[n]] for n in NODE_NAMES}
    trajectory_file = Path(trajectory).resolve() if Path(trajectory).exists() else None
    staging = RunStaging(
        used,
        sup_host.name,
        run_dir,
        {"config.json": config_path},
        {f"trajectory{trajectory_file.suffix}": trajectory_file} if trajectory_file else {},
    )
    proto = "tls" if transport.tls_dir else "tcp"
    hub = f"{proto}/{sup_host.address}:{topology.zenoh_port or free_port()}"
    common = transport_switches(transport, leave=("--access-control",))  # (role_commands: per role)
    if runtime.clock == "lockstep" and "--reliable" not in common:
        common.append("--reliable")  # lockstep stalls on a lost message: never drop one
    return RunPlan(run_dir, runtime, staging, sup_host, trajectory_file, hub, proto, common)


def role_commands(
    plan: RunPlan, trajectory: str, schemes: list[Scheme], transport: TransportConfig, topology: Topology
) -> dict[str, list[str]]:
    """Each node's full command line (its host's exec prefix, then `ddarm role ...`), in
    NODE_NAMES order: the supervisor listens on the hub, the others connect to it and listen on
    an ephemeral port of their own; under TLS each is given its own identity."""

    def security(name: str) -> list[str]:
        if not transport.tls_dir:
            return []
        args = ["--tls-dir", str(Path(transport.tls_dir).resolve()), "--tls-identity", identity_of(name)]
        return [*args, "--access-control"] if transport.access_control else args

    staging, sup_host = plan.staging, plan.sup_host
    sup = role_argv(
        "supervisor",
        staging.path_on(sup_host.name, "config.json"),
        staging.path_on(sup_host.name, ""),
        ["--listen", plan.hub, *plan.common, *security("supervisor")],
    )
    if plan.trajectory_file is None:
        where = trajectory  # a built-in trajectory, by name
    elif sup_host.name in staging.dirs:
        where = staging.path_on(sup_host.name, f"trajectory{plan.trajectory_file.suffix}")
    else:
        where = str(plan.trajectory_file)
    sup += ["--trajectory", where, "--schemes", ",".join(s.name for s in schemes)]
    commands = {"supervisor": [*sup_host.exec_prefix, *sup]}
    for name in NODE_NAMES[1:]:
        host = topology.host_of(name)
        bus = [
            "--connect",
            plan.hub,
            "--listen",
            f"{plan.proto}/{host.address}:0",
            *plan.common,
            *security(name),
        ]
        for link, spec in host.can.items():  # this host's own channel of a CAN link
            bus += [f"--{link}", spec]
        argv = role_argv(name, staging.path_on(host.name, "config.json"), plan.run_dir, bus)
        commands[name] = [*host.exec_prefix, *argv]
    return commands


def open_group(plan: RunPlan, topology: Topology, prefork: bool) -> tuple[ProcessGroup, CanMonitor]:
    """The (empty) process group, forking the local roles from a Prefork if asked; the CAN
    monitor entered (without a candump log when the bus is not reachable here); the staging
    entered (the run's files shipped). On failure what was opened is closed again; a staging
    failure is LaunchFailed."""
    local = [n for n in NODE_NAMES if not topology.host_of(n).exec_prefix]
    # forked before the CAN monitor starts its threads (deploy.prefork says why)
    warm = None
    if prefork and local:
        try:
            warm = Prefork(local, ddarm_command())
        except PreforkUnsafe as e:
            print(f"ddarm: --prefork: not forking: {e}; starting each role afresh", file=sys.stderr)
    group = ProcessGroup(warm)
    monitor = CanMonitor(plan.runtime.links, plan.run_dir / "can")
    try:
        monitor.__enter__()
    except TransportUnavailable as e:  # e.g. the bus is on other hosts only: no candump here
        print(f"ddarm: no candump log of the CAN links from this host: {e}", file=sys.stderr)
        monitor.__exit__()
        monitor.logs.clear()
    except BaseException:
        group.stop()
        raise
    try:
        plan.staging.__enter__()  # config.json (and a trajectory file) to the hosts with a workdir
    except BaseException as e:
        monitor.__exit__()
        group.stop()
        if isinstance(e, StagingError):
            raise LaunchFailed(f"cannot ship the run's files: {e}") from None
        raise
    return group, monitor


def relay_output(
    leaving: contextlib.ExitStack,
    run_dir: Path,
    schemes: list[Scheme],
    quiet: bool,
    progress: RunProgress | None,
) -> SupervisorLog:
    """The supervisor's log (its output, wherever it runs, comes to it here), read as it grows
    into the progress display; its last lines read, and a display of its own closed, on leaving
    (before the processes are stopped: leaving runs in reverse)."""
    display = progress if progress is not None else RunProgress(enabled=not quiet)
    display.expect((s.name for s in schemes), fresh=True)
    relay = SupervisorLog(run_dir / "logs" / "supervisor.log", display, echo=not quiet)

    def last_output() -> None:
        relay.poll(final=True)
        relay.close()
        if progress is None:
            display.close()

    leaving.callback(last_output)
    return relay


def record_processes(
    plan: RunPlan,
    transport: TransportConfig,
    topology: Topology,
    group: ProcessGroup,
    reported: dict[str, dict[str, Any]],
    state_file: Path | None,
) -> None:
    """Write down every process started so far: pids.json, and the deploy state file that
    `ddarm deploy down` reads should this launcher itself die. reported: each role's own pid,
    from the supervisor's roles.json (over ssh the launcher's is its ssh client's)."""
    text = json.dumps(
        {
            "run_dir": str(plan.run_dir),
            "hub": plan.hub,  # how to reach the run (`ddarm estop`), and with which TLS files
            "tls_dir": str(Path(transport.tls_dir).resolve()) if transport.tls_dir else None,
            "access_control": transport.access_control,
            "processes": {
                n: {
                    "pid": p.pid,
                    "host": topology.placement[n],
                    "exec": list(topology.host_of(n).exec_prefix),
                    **({"role_pid": reported[n]["pid"]} if reported.get(n, {}).get("pid") else {}),
                }
                for n, p in group.procs.items()
            },
            # the run's folders on hosts with a workdir (`deploy down` removes them too)
            "staged": {
                h: {"dir": d, "exec": list(topology.hosts[h].exec_prefix)}
                for h, d in plan.staging.dirs.items()
            },
        },
        indent=2,
    )
    write_atomic(plan.run_dir / "pids.json", text)  # a reader never sees half of it
    if state_file is not None:
        state_file.parent.mkdir(parents=True, exist_ok=True)
        write_atomic(state_file, text)


@dataclasses.dataclass
class Watch:
    """The launcher's watch over a started run. started: monotonic s at the launch; killed:
    kill_after done; finished: roles that exited cleanly (told to SHUT DOWN); exits: each role
    that died, in order ({"node", "pid", "exit", "after_s"}); reported: each role's own pid from
    roles.json; interrupted: Ctrl-C or SIGTERM came (terminated: it was SIGTERM); reporters: the
    threads telling the supervisor of a death, until `ended` (the watch is over); rc: the
    supervisor's exit code once it exited."""

    started: float
    killed: bool = False
    finished: list[str] = dataclasses.field(default_factory=list)
    exits: list[dict[str, Any]] = dataclasses.field(default_factory=list)
    reported: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    interrupted: bool = False
    terminated: bool = False
    reporters: list[threading.Thread] = dataclasses.field(default_factory=list)
    ended: threading.Event = dataclasses.field(default_factory=threading.Event)
    rc: int | None = None


def watch_group(
    group: ProcessGroup,
    relay: SupervisorLog,
    watch: Watch,
    record: Callable[[], None],
    plan: RunPlan,
    transport: TransportConfig,
    kill_after: tuple[str, float] | None,
    sim: SimConfig,
) -> int:
    """Watch the processes every 20 ms until the supervisor exits; its exit code. On the way:
    the supervisor's output relayed, kill_after done, the roles' own pids recorded once
    roles.json appears, each death noted and told to the supervisor. A death while the arm is
    active is the supervisor's to handle (its watchdog stops the arm safely and ends the run):
    LaunchFailed, naming the first, only if the supervisor has not ended the run `grace` s
    later. Ctrl-C (or SIGTERM, raised as KeyboardInterrupt): the e-stop first, then re-raised."""
    grace = plan.runtime.heartbeat().timeout + sim.safety.stop_timeout + 15.0
    while True:
        try:
            time.sleep(0.02)
            relay.poll()
        except KeyboardInterrupt:
            if watch.interrupted:
                raise
            watch.interrupted = True  # Ctrl-C: the same safe stop as `ddarm estop`, then stop all
            estop_on_interrupt(
                group, relay, plan, transport, "SIGTERM" if watch.terminated else "Ctrl-C", sim
            )
            raise
        if kill_after and not watch.killed and time.monotonic() - watch.started >= kill_after[1]:
            group.procs[kill_after[0]].kill()
            watch.killed = True
        if not watch.reported and (plan.run_dir / "roles.json").exists():  # (a local supervisor's run dir)
            try:
                watch.reported.update(json.loads((plan.run_dir / "roles.json").read_text()))
                record()
            except (OSError, ValueError):
                pass
        rc = group.procs["supervisor"].poll()
        if rc is not None:
            watch.rc = int(rc)
            return watch.rc
        if note_death(group, watch, plan.hub, transport):  # a clean exit: look again at once
            continue
        if watch.exits and time.monotonic() - watch.started - watch.exits[0]["after_s"] > grace:
            first = watch.exits[0]
            raise LaunchFailed(
                f"process {first['node']} (pid {first['pid']}) {first['exit']} "
                f"during the run; see {plan.run_dir / 'logs' / (first['node'] + '.log')}"
            )


def note_death(group: ProcessGroup, watch: Watch, hub: str, transport: TransportConfig) -> bool:
    """The first role not yet seen gone that has exited: a clean exit (it was told to SHUT
    DOWN) is put in watch.finished (True); a death in watch.exits, said on stderr and told to
    the supervisor at `hub` from a thread (now, not after its watchdog). False otherwise."""
    dead = group.first_dead(ignore=("supervisor", *watch.finished, *(e["node"] for e in watch.exits)))
    if dead is None:
        return False
    name, code = dead
    if code == 0:
        watch.finished.append(name)
        return True
    watch.exits.append(
        {
            "node": name,
            "pid": group.procs[name].pid,
            "exit": describe_exit(code),
            "after_s": round(time.monotonic() - watch.started, 3),
        }
    )
    print(f"ddarm: process {name} {describe_exit(code)}", file=sys.stderr, flush=True)
    reporter = threading.Thread(
        target=report_death,
        args=(hub, name, describe_exit(code), transport, time.monotonic_ns(), watch.ended),
        name=f"report death of {name}",
        daemon=True,
    )
    reporter.start()
    watch.reporters.append(reporter)
    return False


def estop_on_interrupt(
    group: ProcessGroup,
    relay: SupervisorLog,
    plan: RunPlan,
    transport: TransportConfig,
    why: str,
    sim: SimConfig,
) -> None:
    """Ctrl-C or SIGTERM (`why`): the same safe stop as `ddarm estop`, said on stderr with its
    acknowledgement, then the supervisor given the watchdog timeout + the stop timeout + 10 s to
    end the run (its output relayed meanwhile) before every process is stopped."""
    print(f"ddarm: {why}: e-stop (safe stop), then stopping every process", file=sys.stderr)
    try:
        ack = send_estop(plan.hub, why, transport)
        print(f"ddarm: e-stop {describe_estop(ack)}", file=sys.stderr, flush=True)
    except EstopFailed as e:
        print(f"ddarm: e-stop not acknowledged: {e}", file=sys.stderr, flush=True)
    grace_end = time.monotonic() + plan.runtime.heartbeat().timeout + sim.safety.stop_timeout + 10.0
    while group.procs["supervisor"].poll() is None and time.monotonic() < grace_end:
        time.sleep(0.02)
        relay.poll()


def check_ending(rc: int, exits: list[dict[str, Any]], run_dir: Path) -> None:
    """LaunchFailed unless the supervisor ended the run (ENDED), naming the first role that died
    if one did, and the supervisor's last "run failed" line."""
    if rc in ENDED:
        return
    said = supervisor_said(run_dir)
    if exits:
        first = exits[0]
        raise LaunchFailed(
            f"process {first['node']} (pid {first['pid']}) {first['exit']} during the run, "
            f"and the supervisor {describe_exit(rc)}{': ' + said if said else ''}; see {run_dir / 'logs'}"
        )
    reason = f": {said}" if said else ""
    raise LaunchFailed(f"the supervisor {describe_exit(rc)}{reason}; run directory {run_dir}")


def finish_summary(
    run_dir: Path,
    watch: Watch,
    monitor: CanMonitor,
    sim: SimConfig,
    schemes: list[Scheme],
    state_file: Path | None,
) -> dict[str, Any]:
    """After every process is stopped: the state file removed, summary.json checked against its
    files (read_records) and completed with the deaths seen, the CAN bus load, the run directory
    and the wall time, written again; LaunchFailed if the records are incomplete."""
    if state_file is not None:
        state_file.unlink(missing_ok=True)
    summary = read_records(run_dir)
    if watch.exits:
        summary["process_exits"] = watch.exits
    if monitor.logs:
        summary["can_bus_load"] = can_bus_load(monitor.logs, sim, summary, schemes)
    summary["run_dir"] = str(run_dir)
    summary["wall_time_s"] = round(time.monotonic() - watch.started, 2)
    write_atomic(run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
    if summary["outcome"] == "incomplete":
        raise LaunchFailed(
            f"the run's records are incomplete ({summary['incomplete']}); run directory {run_dir}"
        )
    return summary


def run_distributed(
    trajectory: str,
    schemes: list[Scheme],
    sim: SimConfig,
    runtime: RuntimeConfig,
    out_base: str | Path = "runs",
    transport: TransportConfig | None = None,
    kill_after: tuple[str, float] | None = None,
    quiet: bool = False,
    topology: Topology | None = None,
    state_file: Path | None = None,
    figures: bool = True,
    prefork: bool = False,
    progress: RunProgress | None = None,
) -> tuple[Path, dict[str, Any]]:
    """Run the schemes as nine processes; return (run_dir, summary). Raises LaunchFailed.

    kill_after=(name, seconds) SIGKILLs that process that long after start (for tests and
    demonstrations of the fail-fast path). topology places each role on a host (default: all
    on this machine, loopback); each process is started through its host's exec prefix.
    figures=False: the supervisor writes no figures/ (faster; everything else is the same).
    prefork=True: the roles on this host (no exec prefix) are forked from this process once it
    has imported their libraries (deploy.prefork: one import instead of nine; slow hosts).
    Output: the supervisor writes to RUN_DIR/logs/supervisor.log, wherever it runs (its exec
    prefix's stdout comes back here); this process reads that log as it grows and shows each
    scheme's progress on its own stderr (deploy.progress: a bar on a terminal, plain lines
    elsewhere), with the supervisor's other lines unless quiet. progress: the display to use (a
    campaign's, across its runs; default: one of its own, off if quiet).
    """
    topology = topology or Topology.local()
    transport = transport or TransportConfig()
    plan = plan_run(trajectory, schemes, sim, runtime, out_base, transport, topology, figures)
    watch = Watch(started=time.monotonic())
    plan.runtime.check_links(sim)
    commands = role_commands(plan, trajectory, schemes, transport, topology)
    group, monitor = open_group(plan, topology, prefork)
    # All entered already (above): on leaving, the processes are stopped and reaped, then the
    # CAN monitor closed, then the supervisor's run directory brought back, the hosts' folders removed.
    with contextlib.ExitStack() as leaving:
        leaving.push(plan.staging)  # (push: its __exit__ only)
        leaving.push(monitor)
        leaving.enter_context(group)
        relay = relay_output(leaving, plan.run_dir, schemes, quiet, progress)
        record = functools.partial(
            record_processes, plan, transport, topology, group, watch.reported, state_file
        )
        for name, argv in commands.items():
            group.start(name, argv, plan.run_dir / "logs" / f"{name}.log")
            record()
        # the death reporters' zenoh sessions must be closed before this process may exit (an
        # interpreter finalized under zenoh's native threads aborts: SIGABRT)
        leaving.callback(_join_all, watch.reporters, ESTOP_CONNECT_S + 2.0)
        leaving.callback(watch.ended.set)  # (first: the reporters stop telling, then are joined)

        def on_sigterm(signum: int, frame: Any) -> None:  # as Ctrl-C: the e-stop first
            watch.terminated = True
            raise KeyboardInterrupt

        if threading.current_thread() is threading.main_thread():
            leaving.callback(signal.signal, signal.SIGTERM, signal.signal(signal.SIGTERM, on_sigterm))
        rc = watch_group(group, relay, watch, record, plan, transport, kill_after, sim)
        check_ending(rc, watch.exits, plan.run_dir)
        end = time.monotonic() + 5.0  # the others got SHUTDOWN: let them exit cleanly
        while time.monotonic() < end and any(p.poll() is None for p in group.procs.values()):
            time.sleep(0.02)
    return plan.run_dir, finish_summary(plan.run_dir, watch, monitor, sim, schemes, state_file)


def read_records(run_dir: Path) -> dict[str, Any]:
    """summary.json, checked against the files it stands on: the time series, and each scheme's
    telemetry folder. A summary that is missing, unreadable, or says more than the files hold
    becomes outcome "incomplete", with what is missing ("incomplete"), never "completed"."""
    path = run_dir / "summary.json"
    try:
        summary = json.loads(path.read_text())
        if not isinstance(summary, dict):
            raise ValueError("not an object")
    except (OSError, ValueError) as e:
        return {"outcome": "incomplete", "incomplete": f"no readable summary.json ({type(e).__name__})"}
    missing = []
    scored = [e for e in summary.get("schemes", []) if e.get("ticks")]
    if scored and not (run_dir / "timeseries.mcap").exists():
        missing.append("timeseries.mcap")
    labels = {p.name.split("-", 1)[-1] for p in (run_dir / "telemetry").glob("*") if p.is_dir()}
    missing += [f"telemetry of {e['scheme']}" for e in scored if e["scheme"] not in labels]
    if missing:
        summary["outcome_claimed"] = summary.get("outcome")
        summary["outcome"] = "incomplete"
        summary["incomplete"] = "missing: " + ", ".join(missing)
    return summary


class CanMonitor:
    """candump of every CAN link for the length of a run: RUN_DIR/can/<link>.log (python-can's
    CanutilsLogWriter: "(time) link ID#DATA", the format cantools' decoder reads)."""

    def __init__(self, links: dict[str, str], folder: Path):
        self.links = {name: spec for name, spec in links.items() if spec.startswith(("can:", "canfd:"))}
        self.folder = folder
        self.logs: dict[str, tuple[Path, bool]] = {}
        self._open: list[tuple[Any, Any, Any]] = []

    def __enter__(self) -> CanMonitor:
        import can

        from bus.transports.can_transport import CanLink

        for name, spec in self.links.items():
            link = CanLink.parse(spec)
            self.folder.mkdir(parents=True, exist_ok=True)
            path = self.folder / f"{name}.log"
            bus = link.open_bus()
            writer = can.CanutilsLogWriter(str(path), channel=name)
            self._open.append((bus, can.Notifier(bus, [writer], timeout=0.05), writer))
            self.logs[name] = (path, link.fd)
        return self

    def __exit__(self, *exc: object) -> None:
        for bus, notifier, writer in self._open:
            notifier.stop()
            writer.stop()
            bus.shutdown()
        self._open.clear()


def link_ticks(link: str, summary: dict[str, Any]) -> int:
    entries = summary.get("schemes", [])
    if link == FIELDBUS:
        entries = [e for e in entries if Scheme.parse(e["scheme"]).uses_dynamics_server]
    return sum(int(e["ticks"]) for e in entries)


def can_bus_load(
    logs: dict[str, tuple[Path, bool]], sim: SimConfig, summary: dict[str, Any], schemes: list[Scheme]
) -> dict[str, Any]:
    """Per CAN link: the DBC's worst-case budget per scheme and the load measured from its log."""
    from bus.can.frames import FrameCodec
    from bus.can.load import budget, measured

    out: dict[str, Any] = {}
    for name, (path, fd) in logs.items():
        codec = FrameCodec(fd, sim.period)
        out[name] = {
            "frames": "CAN FD, BRS 1/5 Mbit/s" if fd else "classic CAN, 1 Mbit/s",
            "budget_per_tick": {
                s.name: budget(codec, name, s.uses_dynamics_server, sim.period) for s in schemes
            },
            # ticks of the schemes that send on this link every tick (IJC leaves the fieldbus idle)
            "measured": measured(path, codec, sim.period, link_ticks(name, summary)),
            "log": str(path),
        }
    return out


def supervisor_said(run_dir: Path) -> str:
    """The supervisor's last "run failed" line in its log ("" if none)."""
    log = run_dir / "logs" / "supervisor.log"
    if not log.exists():
        return ""
    failed = [ln for ln in log.read_text(errors="replace").splitlines() if "run failed" in ln]
    return failed[-1].strip() if failed else ""


def operator_session(hub: str, base: TransportConfig) -> TransportConfig:
    """A zenoh session to the run's hub as the operator (its certificate in a secured run: the
    identity that may put `estop` and `died`)."""
    return dataclasses.replace(
        base,
        backend="zenoh",
        connect=(hub,),
        listen=(),
        tls_identity="operator" if base.tls_dir else "",
        access_control=bool(base.tls_dir and base.access_control),
    )


class EstopFailed(Exception):
    """The e-stop was not acknowledged: no route to the supervisor, or no answer."""


ESTOP_CONNECT_S = 1.0  # to reach the supervisor
DEATH_REPORT_S = 30.0  # a death is told again until the run ends, at most this long (report_death)
DEATH_REPORT_EVERY_S = 0.1
ESTOP_ANSWER_S = 1.0  # for its acknowledgement, once reached


def send_estop(hub: str, reason: str, transport: TransportConfig | None = None) -> dict[str, Any]:
    """Publish an operator e-stop to the run whose supervisor listens on `hub` and wait for its
    acknowledgement (the supervisor's STATUS "estop_ack": whether the safe stop began, at which
    tick of the plant). A secured run (transport.tls_dir) is reached with the `operator`
    identity, the only one that may publish the e-stop. Returns the acknowledgement plus
    "seconds" (request → answer); raises EstopFailed with one line otherwise (no route in
    ESTOP_CONNECT_S, no answer in ESTOP_ANSWER_S)."""
    import queue
    import uuid

    from bus.transports.transport import ProtocolError, open_transport
    from bus.wire.messages import KeySpace, MessageType, StatusMsg, decode, encode_json

    base = transport or TransportConfig()
    config = operator_session(hub, base)
    keys = KeySpace()
    request = uuid.uuid4().hex
    answers: queue.SimpleQueue[dict[str, Any]] = queue.SimpleQueue()

    def on_status(key: str, payload: bytes) -> None:
        try:
            msg = decode(payload)
        except ProtocolError:
            return
        if isinstance(msg, StatusMsg) and msg.status.estop_ack is not None:
            if msg.status.estop_ack.id == request:
                answers.put(msg.status.estop_ack.to_json())

    try:
        bus = open_transport(config)
    except Exception as e:
        raise EstopFailed(f"cannot open a session to {hub}: {e}") from None
    with bus:
        bus.subscribe(keys.status("supervisor"), on_status)
        pub = bus.publisher(keys.estop, reliable=True)
        end = time.monotonic() + ESTOP_CONNECT_S
        while not bus.peer_count() and time.monotonic() < end:
            time.sleep(0.01)
        if not bus.peer_count():
            raise EstopFailed(f"no route to the supervisor at {hub} in {ESTOP_CONNECT_S:g} s")
        sent = time.monotonic()
        end = sent + ESTOP_ANSWER_S
        while time.monotonic() < end:  # again every 100 ms: a put may race the link's set-up
            pub.put(
                encode_json(
                    MessageType.CONTROL,
                    {"command": "estop", "reason": reason, "id": request},
                    time.monotonic_ns(),
                )
            )
            try:
                ack = answers.get(timeout=min(0.1, max(0.0, end - time.monotonic())))
            except queue.Empty:
                continue
            return {**ack, "seconds": round(time.monotonic() - sent, 3)}
    who = " (was it sent with the operator certificate?)" if base.tls_dir else ""
    raise EstopFailed(f"the supervisor at {hub} did not answer the e-stop in {ESTOP_ANSWER_S:g} s{who}")


def report_death(
    hub: str,
    node: str,
    exit_text: str,
    transport: TransportConfig | None = None,
    seen_ns: int = 0,
    until: threading.Event | None = None,
) -> bool:
    """Tell the supervisor at `hub` that `node`'s process died (key `died`, with the operator's
    certificate in a secured run): it stops the arm at once, or fails the run naming the step,
    instead of waiting for its heartbeat watchdog. Said again every DEATH_REPORT_EVERY_S until
    `until` is set (the launcher's watch is over: the supervisor has ended the run) or
    DEATH_REPORT_S have passed: a supervisor still starting may reach its peers before it
    subscribes to `died`, and would miss one word (the supervisor takes a death once). Best
    effort (a dead supervisor cannot hear it); True when a peer was reached and the word put."""

    from bus.transports.transport import open_transport
    from bus.wire.messages import KeySpace, MessageType, encode_json

    base = transport or TransportConfig()
    config = operator_session(hub, base)
    try:
        with open_transport(config) as bus:
            pub = bus.publisher(KeySpace().died, reliable=True)
            body = {"node": node, "exit": exit_text, "seen_ns": seen_ns}  # a STATUS body, of `node`
            stop = until or threading.Event()
            end = time.monotonic() + DEATH_REPORT_S
            while not bus.peer_count():  # (asked until a peer is there, not at every word)
                if stop.wait(0.01) or time.monotonic() >= end:
                    return False
            while True:
                pub.put(encode_json(MessageType.STATUS, body, time.monotonic_ns()))
                if stop.wait(DEATH_REPORT_EVERY_S) or time.monotonic() >= end:
                    return True
    except Exception:  # the run is failing already; the launcher's own grace still ends it
        return False


def describe_estop(ack: dict[str, Any]) -> str:
    """One line on what an acknowledged e-stop does."""
    if ack.get("action") == "safe_stop":
        what = f"safe stop began at the plant's tick {ack.get('tick')}"
    elif ack.get("stopping_already"):
        what = "a safe stop was already under way"
    else:
        what = "the arm was not active: it stays at rest and no scheme starts"
    return f"acknowledged by the supervisor in {ack.get('seconds')} s: {what}"


def _recorded(state_file: Path, what: str = "processes") -> dict[str, dict[str, Any]]:
    """What a launcher recorded; {} without a file. "processes": node → pid, host, exec prefix;
    "staged": host → dir, exec prefix (the run's folders on hosts with a workdir)."""
    if not state_file.exists():
        return {}
    return dict(json.loads(state_file.read_text()).get(what, {}))


def _on_host(proc: dict[str, Any], *argv: str) -> bool:
    """Run a command on the process's host (through its exec prefix); did it succeed?"""
    return subprocess.run([*proc["exec"], *argv], capture_output=True, timeout=15).returncode == 0


def stop_recorded(state_file: Path, grace: float = 3.0, topology: Topology | None = None) -> list[str]:
    """`ddarm deploy down`: stop every process a (possibly dead) launcher recorded in state_file,
    on its host (through the host's exec prefix), SIGTERM then SIGKILL. Idempotent: a missing file
    or processes already gone are fine. Also removes the run's folders on hosts with a workdir.
    A state file that cannot be read (truncated, damaged) with the topology given: every role of
    this deployment is stopped on each of its hosts by its command line (`stop_by_command_line`).
    Returns what it did, a line per process ("stopped ...") and per folder ("removed ...")."""
    try:
        _recorded(state_file)
    except (OSError, ValueError, AttributeError) as e:
        if topology is None:
            raise
        done = [
            f"{state_file}: unreadable ({type(e).__name__}): stopping this deployment's roles by command line"
        ]
        done += stop_by_command_line(topology, state_file.parent, grace)
        state_file.unlink(missing_ok=True)
        return done
    done = []
    alive = {}
    for name, proc in _recorded(state_file).items():
        # the role's own pid where it reported one (over ssh the launcher's is its ssh client's)
        proc = {**proc, "pid": proc.get("role_pid") or proc["pid"]}
        # only a process that is still ours (pids are reused): its command line names ddarm
        if not _on_host(proc, "grep", "-qa", "ddarm", f"/proc/{proc['pid']}/cmdline"):
            continue
        if _on_host(proc, "kill", "-TERM", str(proc["pid"])):
            alive[name] = proc
            done.append(f"stopped {name} (pid {proc['pid']} on {proc['host']}): SIGTERM")
    end = time.monotonic() + grace
    while alive and time.monotonic() < end:
        alive = {n: p for n, p in alive.items() if _on_host(p, "kill", "-0", str(p["pid"]))}
        time.sleep(0.1)
    for name, proc in alive.items():
        _on_host(proc, "kill", "-KILL", str(proc["pid"]))
        done.append(f"stopped {name} (pid {proc['pid']} on {proc['host']}): SIGKILL")
    for host, staged in _recorded(state_file, "staged").items():  # the run's folders on hosts with a workdir
        if _on_host(staged, "test", "-e", staged["dir"]) and _on_host(staged, "rm", "-rf", staged["dir"]):
            done.append(f"removed {staged['dir']} on {host}")
    state_file.unlink(missing_ok=True)
    return done


def stop_by_command_line(topology: Topology, out: Path, grace: float = 3.0) -> list[str]:
    """Stop, on every host of `topology`, the `ddarm role` processes of runs under `out` (or, on a
    host with a workdir, under it): their command lines name their run's config.json there."""
    done = []
    for host in {topology.host_of(n).name: topology.host_of(n) for n in NODE_NAMES}.values():
        where = host.workdir or str(out.resolve())
        pattern = f"ddarm role .*--config {re.escape(where)}/"
        proc = {"exec": list(host.exec_prefix)}
        if _on_host(proc, "pkill", "-TERM", "-f", pattern):
            done.append(f"stopped the roles on {host.name} (pkill -f '{pattern}'): SIGTERM")
            end = time.monotonic() + grace
            while time.monotonic() < end and _on_host(proc, "pgrep", "-f", pattern):
                time.sleep(0.1)
            if _on_host(proc, "pkill", "-KILL", "-f", pattern):
                done.append(f"stopped the roles left on {host.name}: SIGKILL")
    return done


def recorded_status(state_file: Path) -> list[tuple[str, str, int, bool]]:
    """(node, host, pid, alive) of every process recorded in state_file."""
    rows = []
    for name, proc in _recorded(state_file).items():
        pid = int(proc.get("role_pid") or proc["pid"])  # the role's own, where it reported it
        rows.append((name, proc["host"], pid, _on_host(proc, "kill", "-0", str(pid))))
    return rows
