"""Start this host's roles by forking one process that has imported their libraries already.

`ddarm run --prefork`: nine interpreters each importing numpy, scipy (filterpy), mujoco,
pinocchio, zenoh and python-can cost ~1.5 s of CPU each on this machine — and ~60 s each under
the vcan VM's software emulation, where start-up was most of the lane. Here the launcher imports
them once (`WARM_MODULES`), then forks one child per role *before* it starts any thread of its
own (the CAN monitor's notifier, a zenoh session): fork() copies only the calling thread, so a
child forked later could inherit a lock some other thread held. Each child waits on a pipe for
its command line (`ddarm role …`, known only once the run's files are staged), sets it as its
process title (setproctitle: `ps`/`pgrep -f` see the role, as without --prefork), points
stdout/stderr at its log and runs `deploy.cli.main`; it exits with os._exit (its role has closed
its sessions). The launcher stays the parent: it reaps them like any child (ForkedProcess).

Only roles started on this host without an exec prefix can be forked; the others start as
before, and so do all of them when this process has threads already (PreforkUnsafe: a test
runner that used zenoh in-process keeps its runtime's threads). A child that is never given a
command line (the launch failed first) sees its pipe close and exits 0 at once.
"""

from __future__ import annotations

import importlib
import json
import os
import signal
import subprocess
import sys
import time
import traceback

WARM_MODULES = (
    "numpy",
    "zenoh",
    "can",
    "cantools",
    "mujoco",
    "pinocchio",
    "filterpy.kalman",
    "bus.transports.can_transport",
    "deploy.cli",
    "deploy.roles",
    "plant_sim.node",
    "dynamics_server.node",
    "joint_controllers.node",
    "supervisor.node",
    "supervisor.telemetry",
    "supervisor.rundir",
    "supervisor.report",
)


class ForkedProcess:
    """A forked child, with the part of subprocess.Popen's interface the launcher uses."""

    def __init__(self, pid: int) -> None:
        self.pid = pid
        self.returncode: int | None = None

    def poll(self) -> int | None:
        if self.returncode is None:
            pid, status = os.waitpid(self.pid, os.WNOHANG)
            if pid:
                self.returncode = os.waitstatus_to_exitcode(status)
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        end = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            if end is not None and time.monotonic() >= end:
                raise subprocess.TimeoutExpired(f"pid {self.pid}", timeout or 0.0)
            time.sleep(0.01)
        assert self.returncode is not None
        return self.returncode

    def send_signal(self, sig: int) -> None:
        if self.poll() is None:
            os.kill(self.pid, sig)

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


class PreforkUnsafe(RuntimeError):
    """This process cannot fork its roles safely (it has threads); start them afresh instead."""


class Prefork:
    """One waiting child per name, forked now; `start(name, argv, log)` gives it its command.
    Raises PreforkUnsafe if this process has a thread besides the calling one."""

    def __init__(self, names: list[str], command_prefix: list[str]) -> None:
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # no BLAS thread pool to fork across
        for module in WARM_MODULES:
            importlib.import_module(module)
        threads = len(os.listdir("/proc/self/task"))
        if threads > 1:
            raise PreforkUnsafe(
                f"this process runs {threads} threads already (a zenoh runtime, a BLAS pool: set "
                "OPENBLAS_NUM_THREADS=1 before numpy loads), and a fork copies only the calling one"
            )
        self.command_prefix = list(command_prefix)
        self._pipes: dict[str, int] = {}  # name → write end of its command pipe
        self.children: dict[str, ForkedProcess] = {}
        sys.stdout.flush()
        sys.stderr.flush()
        for name in names:
            read_end, write_end = os.pipe()
            pid = os.fork()
            if pid == 0:
                os.close(write_end)
                for fd in self._pipes.values():  # the others' pipes: theirs to close, not ours
                    os.close(fd)
                _serve(read_end, self.command_prefix)  # never returns
            os.close(read_end)
            self._pipes[name] = write_end
            self.children[name] = ForkedProcess(pid)

    def start(self, name: str, argv: list[str], log: str | None) -> ForkedProcess:
        """Hand the waiting child `name` its command line (ddarm_command() + role arguments)."""
        if argv[: len(self.command_prefix)] != self.command_prefix:
            raise ValueError(f"{name}: not a ddarm command line: {argv}")
        fd = self._pipes.pop(name)
        with os.fdopen(fd, "wb") as pipe:
            pipe.write(json.dumps({"argv": argv, "log": log}).encode())
        return self.children[name]

    def close(self) -> None:
        """The children never started: close their pipes (they exit 0) and reap them."""
        for name, fd in list(self._pipes.items()):
            os.close(fd)
            del self._pipes[name]
            try:
                self.children[name].wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.children[name].kill()
                self.children[name].wait(timeout=5)


def _serve(read_end: int, command_prefix: list[str]) -> None:
    """In the child: wait for the command line, become that role, exit with its code."""
    rc = 1
    try:
        os.setsid()  # its own session, as start_new_session=True gives the unforked roles
        chunks = []
        while chunk := os.read(read_end, 65536):
            chunks.append(chunk)
        os.close(read_end)
        if not chunks:
            os._exit(0)
        request = json.loads(b"".join(chunks))
        argv, log = list(request["argv"]), request["log"]
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.close(null)
        if log is not None:
            out = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
            os.dup2(out, 1)
            os.dup2(out, 2)
            os.close(out)
        # fresh text streams on fds 1 and 2 (the parent's may be a test runner's capture objects)
        sys.stdin = open(0, closefd=False)  # noqa: SIM115 (the process's own stdio)
        sys.stdout = open(1, "w", buffering=1, closefd=False)  # noqa: SIM115
        sys.stderr = open(2, "w", buffering=1, closefd=False)  # noqa: SIM115
        for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGALRM):
            signal.signal(sig, signal.SIG_DFL if sig != signal.SIGINT else signal.default_int_handler)
        import setproctitle

        setproctitle.setproctitle(" ".join(argv))
        sys.argv = argv
        from deploy.cli import main

        try:
            rc = int(main(argv[len(command_prefix) :]) or 0)
        except SystemExit as e:
            rc = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:
        traceback.print_exc()
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(rc)
