"""`ddarm run`: start the nine processes on this machine, run, gather, stop everything.

The supervisor listens on a free loopback port (the hub peer); the other eight connect to it
and listen on an ephemeral port of their own, so zenoh's gossip links them directly. Every
process gets the same config.json and the run directory. The launcher watches them: a process
that exits before the supervisor has finished fails the run at once (within ~50 ms), naming it;
Ctrl-C stops all; on every way out each child is terminated (SIGTERM, then SIGKILL) and reaped.
Logs of each process: <run dir>/logs/<name>.log.
"""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from bus.config import RuntimeConfig, Scheme, SimConfig
from bus.transport import TransportConfig
from supervisor.rundir import new_run_dir

ROLE_NAMES = ("supervisor", "plant", "dynamics", *(f"joint{j}" for j in range(1, 7)))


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


def describe_exit(rc: int) -> str:
    if rc < 0:
        try:
            return f"was killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"was killed by signal {-rc}"
    return f"exited with code {rc}"


class ProcessGroup:
    """Child processes by name; `stop()` terminates and reaps every one, always."""

    def __init__(self) -> None:
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._logs: list[Any] = []

    def start(self, name: str, argv: list[str], log: Path | None) -> None:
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
            if name not in ignore and p.poll() is not None:
                return name, int(p.returncode)
        return None

    def stop(self, grace: float = 3.0) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                try:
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

    def __enter__(self) -> ProcessGroup:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def role_argv(name: str, config_path: Path, run_dir: Path, bus: list[str]) -> list[str]:
    base = ddarm_command() + ["role"]
    if name.startswith("joint"):
        base += ["joint", "--joint", name[len("joint") :]]
    else:
        base += [name]
    return base + ["--config", str(config_path), "--run-dir", str(run_dir), *bus]


def run_distributed(
    trajectory: str,
    schemes: list[Scheme],
    sim: SimConfig,
    runtime: RuntimeConfig,
    out_base: str | Path = "runs",
    transport: TransportConfig | None = None,
    kill_after: tuple[str, float] | None = None,
    quiet: bool = False,
) -> tuple[Path, dict[str, Any]]:
    """Run the schemes as nine processes; return (run_dir, summary). Raises LaunchFailed.

    kill_after=(name, seconds) SIGKILLs that process that long after start (for tests and
    demonstrations of the fail-fast path).
    """
    transport = transport or TransportConfig()
    if transport.backend != "zenoh":
        raise LaunchFailed(
            f"ddarm run starts separate processes; transport {transport.backend!r} "
            "cannot connect them (use zenoh)"
        )
    names = "-".join(s.name for s in schemes) if len(schemes) < 9 else "all"
    run_dir = new_run_dir(out_base, f"run-{runtime.clock}-{Path(trajectory).stem}-{names}")
    (run_dir / "logs").mkdir()
    config_path = run_dir / "config.json"
    config_path.write_text(json.dumps({"sim": sim.to_dict(), "runtime": runtime.to_dict()}, indent=2))
    hub = f"tcp/127.0.0.1:{free_port()}"
    common = []
    if not transport.express:
        common.append("--no-express")
    if not transport.realtime_priority:
        common.append("--no-realtime-priority")
    if transport.low_latency:
        common.append("--low-latency")
    if runtime.clock == "lockstep" or not transport.drop_when_congested:
        common.append("--reliable")  # lockstep stalls on a lost message: never drop one
    scheme_arg = ",".join(s.name for s in schemes)
    started = time.monotonic()
    with ProcessGroup() as group:
        sup = role_argv("supervisor", config_path, run_dir, ["--listen", hub, *common])
        sup += ["--trajectory", trajectory, "--schemes", scheme_arg]
        group.start("supervisor", sup, None if not quiet else run_dir / "logs" / "supervisor.log")
        for name in ROLE_NAMES[1:]:
            bus = ["--connect", hub, "--listen", "tcp/127.0.0.1:0", *common]
            group.start(name, role_argv(name, config_path, run_dir, bus), run_dir / "logs" / f"{name}.log")
        killed = False
        finished: list[str] = []
        while True:
            time.sleep(0.02)
            if kill_after and not killed and time.monotonic() - started >= kill_after[1]:
                group.procs[kill_after[0]].kill()
                killed = True
            rc = group.procs["supervisor"].poll()
            if rc is not None:
                break
            dead = group.first_dead(ignore=("supervisor", *finished))
            if dead is not None and dead[1] == 0:  # a clean exit: it was told to SHUT DOWN
                finished.append(dead[0])
                continue
            if dead is not None:
                name, code = dead
                raise LaunchFailed(
                    f"process {name} (pid {group.procs[name].pid}) {describe_exit(code)} "
                    f"during the run; see {run_dir / 'logs' / (name + '.log')}"
                )
        if rc != 0:
            reason = ""
            log = run_dir / "logs" / "supervisor.log"
            if log.exists():
                failed = [ln for ln in log.read_text(errors="replace").splitlines() if "run failed" in ln]
                reason = f": {failed[-1]}" if failed else ""
            raise LaunchFailed(f"the supervisor {describe_exit(rc)}{reason}; run directory {run_dir}")
        end = time.monotonic() + 5.0  # the others got SHUTDOWN: let them exit cleanly
        while time.monotonic() < end and any(p.poll() is None for p in group.procs.values()):
            time.sleep(0.02)
    summary = json.loads((run_dir / "summary.json").read_text())
    summary["run_dir"] = str(run_dir)
    summary["wall_time_s"] = round(time.monotonic() - started, 2)
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return run_dir, summary
