"""The supervisor's heartbeat watchdog, pure: every time is passed in (CLOCK_MONOTONIC s), no
transport, no clock read, no raise.

Each node's STATUS or HEARTBEAT (bus.node.Heartbeat.beat) is its heartbeat. A peer is silent when, at
a check at `now`,

    counted = now − max(last_seen, stall_end) > limit

where `limit` is the caller's timeout (the runtime's heartbeat timeout while the arm is active,
the supervisor's lenient idle_heartbeat_timeout otherwise) and `stall_end` the end of this
process's own latest stall:
a gap between two checks of more than limit / 2 means this process stalled (a virtual machine can
pause whole), not its peers, so their silence is counted from the end of the stall. `wait` tells
the loop how long it may block: until the first instant a peer not yet lost could pass the limit
(+ WATCH_MARGIN_S), at most limit / 4 (so a longer gap between two checks is a stall of its own).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

__all__ = ["WATCH_MARGIN_S", "HeartbeatWatchdog", "Silence"]

#: the watchdog's wait past a peer's deadline (s): it then finds the peer past the timeout
WATCH_MARGIN_S = 0.0002


@dataclass(frozen=True)
class Silence:
    """A peer found silent: `silence` since its last heartbeat, `counted` of it past this
    process's own stall (s), against `limit` (s)."""

    node: str
    silence: float
    counted: float
    limit: float


class HeartbeatWatchdog:
    """Which peers are watched (every node heard from, `last_seen`), which are lost, this
    process's own stalls, and the gaps between each peer's heartbeats while the arm is active."""

    def __init__(self, heartbeat_period: float, heartbeat_timeout: float):
        self.heartbeat_period = heartbeat_period  # s between a node's heartbeats
        self.heartbeat_timeout = heartbeat_timeout  # s: the strict limit while the arm is active
        self.last_seen: dict[str, float] = {}  # node → when its newest heartbeat arrived (s)
        self.lost: set[str] = set()  # nodes declared lost (silent or dead): no longer watched
        self.own_stalls = 0
        self.longest_own_stall = 0.0  # s
        self.stall_end = 0.0  # s: when this process's latest stall ended
        self.gaps: dict[str, list[float]] = {}  # node → gaps between its heartbeats while watching (s)

    def arm(self) -> None:
        """The arm becomes active: the stall count and the heartbeat gaps start afresh."""
        self.own_stalls, self.longest_own_stall, self.gaps = 0, 0.0, {}

    def heard(self, node: str, arrived: float, watching: bool) -> None:
        """A heartbeat of `node` that arrived at `arrived` (s); its gap kept while `watching`. One
        that arrived before the newest heard (the loop takes HEARTBEATs and the inbox's STATUS
        apart) says nothing new: ignored."""
        seen = self.last_seen.get(node)
        if seen is not None and arrived < seen:
            return
        if watching and seen is not None:
            self.gaps.setdefault(node, []).append(arrived - seen)
        self.last_seen[node] = arrived

    def stalled(self, gap: float, now: float, limit: float) -> bool:
        """Whether `gap` (s since the previous check) was this process's own stall (> limit / 2):
        if so it is counted and every peer's silence counts from `now`."""
        if gap <= limit / 2:
            return False
        self.own_stalls += 1
        self.longest_own_stall = max(self.longest_own_stall, gap)
        self.stall_end = now
        return True

    def wait(self, now: float, limit: float) -> float:
        """How long the loop may block (s, ≥ 0): until the first instant a peer not yet lost
        passes `limit` without a heartbeat (+ WATCH_MARGIN_S), at most limit / 4."""
        wait = limit / 4
        for node, seen in self.last_seen.items():
            if node not in self.lost:
                wait = min(wait, max(seen, self.stall_end) + limit + WATCH_MARGIN_S - now)
        return max(wait, 0.0)

    def silent(self, now: float, limit: float) -> list[Silence]:
        """Every peer not yet lost whose counted silence at `now` exceeds `limit`, in the order
        first heard; declaring them lost is the caller's decision."""
        out = []
        for node, seen in self.last_seen.items():
            counted = now - max(seen, self.stall_end)  # a pause of this host is not their silence
            if counted > limit and node not in self.lost:
                out.append(Silence(node, now - seen, counted, limit))
        return out

    def detail(self, silence: Silence) -> dict[str, Any]:
        """A detection's record (ms): the silence, the detection latency (silence − beat
        period: past the heartbeat that did not come), the limit, and this watchdog's stalls."""
        return {
            "silence_ms": round(silence.silence * 1e3, 1),
            "detection_latency_ms": round((silence.silence - self.heartbeat_period) * 1e3, 1),
            "heartbeat_timeout_ms": round(silence.limit * 1e3, 1),
            "watchdog_own_longest_stall_ms": round(self.longest_own_stall * 1e3, 1),
            "watchdog_own_stalls": self.own_stalls,
            "silence_counted_ms": round(silence.counted * 1e3, 1),
        }

    def report(self) -> dict[str, Any]:
        """Gaps between each node's heartbeats while the arm was active (ms: n, p50, p99, max):
        the watchdog's margin, beside its period, its timeout and its own stalls."""
        import numpy as np

        out: dict[str, Any] = {}
        for node, gaps in sorted(self.gaps.items()):
            g = np.asarray(gaps) * 1e3
            if g.size:
                out[node] = {
                    "n": int(g.size),
                    "p50": round(float(np.median(g)), 1),
                    "p99": round(float(np.percentile(g, 99)), 1),
                    "max": round(float(g.max()), 1),
                }
        return {
            "period_ms": self.heartbeat_period * 1e3,
            "heartbeat_timeout_ms": self.heartbeat_timeout * 1e3,
            "own_stalls": self.own_stalls,
            "own_longest_stall_ms": round(self.longest_own_stall * 1e3, 1),
            "gaps_ms": out,
        }
