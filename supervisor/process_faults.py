"""Process faults (runtime.process_faults): SIGKILL or SIGSTOP a node's process at a plant tick,
to test the watchdog and the safe stop end to end. Processes on this host only (by the pid the
node's STATUS gives); a SIGSTOP with `for` (s) is followed by a SIGCONT that long after."""

from __future__ import annotations

import os
import signal
import sys
import time
from collections.abc import Callable, Iterable
from typing import Any

__all__ = ["ProcessFaults"]


class ProcessFaults:
    """The faults of the scheme being run: those still `pending`, those `done` (each with its pid,
    tick and CLOCK_MONOTONIC ns), the nodes killed here (`killed`: their deaths are for the
    heartbeat watchdog to find) and the SIGCONTs still due."""

    def __init__(self) -> None:
        self.pending: list[dict[str, Any]] = []
        self.done: list[dict[str, Any]] = []
        self.killed: set[str] = set()
        self._resume: list[tuple[float, int, str]] = []  # (when, pid, node) to SIGCONT

    def arm(self, faults: Iterable[dict[str, Any]], scheme: str) -> None:
        """The faults of runtime.process_faults for `scheme` (those naming no scheme: every one)."""
        self.pending = [dict(f) for f in faults if f.get("scheme", scheme) == scheme]

    def inject(self, tick: int, period: float, pid_of: Callable[[str], int]) -> None:
        """Every pending fault due at the plant's `tick` (its `at` ≤ tick · period s), sent to
        the pid `pid_of(node)` gives (≤ 0: not known, noted "no such process"); then the
        SIGCONTs that are due."""
        now = time.monotonic()
        for fault in list(self.pending):
            if tick * period < float(fault["at"]):
                continue
            self.pending.remove(fault)
            self._inject(fault, tick, now, pid_of(str(fault["node"])))
        for item in list(self._resume):
            if now >= item[0]:
                self._resume.remove(item)
                sigcont(item[1])

    def _inject(self, fault: dict[str, Any], tick: int, now: float, pid: int) -> None:
        node = str(fault["node"])
        sig = signal.SIGKILL if fault["action"] == "kill" else signal.SIGSTOP
        done = {**fault, "pid": pid, "tick": tick, "t_ns": time.monotonic_ns()}
        try:
            if pid <= 0:
                raise ProcessLookupError(pid)
            if fault["action"] == "kill":
                self.killed.add(node)  # its death is for the heartbeat watchdog to find
            os.kill(pid, sig)
        except ProcessLookupError:
            done["error"] = "no such process"
        print(
            f"supervisor: fault injected: {fault['action']} {node} (pid {pid}) at tick {tick}",
            file=sys.stderr,
        )
        self.done.append(done)
        if sig == signal.SIGSTOP and fault.get("for"):
            self._resume.append((now + float(fault["for"]), pid, node))

    def resume_stopped(self) -> None:
        """SIGCONT every process a fault stopped (so it can be shut down and reaped)."""
        for fault in self.done:
            if fault["action"] == "stop" and fault.get("pid"):
                sigcont(int(fault["pid"]))
        self._resume.clear()


def sigcont(pid: int) -> None:
    """SIGCONT `pid`; one already gone is no error."""
    try:
        os.kill(pid, signal.SIGCONT)
    except ProcessLookupError:
        pass
