"""The supervisor as a process: the M68000's role. Orchestrates runs over the bus.

For each scheme: CONFIGURE every node (scheme, tick count, start point), send each joint its
trajectory segments ahead of time, ACTIVATE, follow the plant's progress, DEACTIVATE (each node
writes its telemetry), then assemble the run from the telemetry and score it. At the end it
writes the run directory (the same files as `ddarm reference`, plus latency and deadline
statistics) and tells every node to SHUT DOWN.

Health: every node's STATUS is its heartbeat. A node in ERROR, a node silent for longer than
`heartbeat_timeout`, or a step that does not finish in time fails the run with a RunFailed
naming the node and the reason.
"""

from __future__ import annotations

import queue
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bus.config import RuntimeConfig, Scheme, SimConfig
from bus.messages import Json, KeySpace, MessageType, decode, encode_json, encode_segment
from bus.node import NODE_NAMES, RoleNode
from bus.transport import ProtocolError, ProtocolVersionError, Transport
from supervisor.trajectory import Trajectory

NODES = NODE_NAMES[1:]  # the nodes the supervisor drives


class RunFailed(RuntimeError):
    """The distributed run cannot go on; the message names the node and the reason."""


class SupervisorNode(RoleNode):
    """Drives the other eight nodes through each scheme's run."""

    heartbeat_timeout = 2.0  # s without a STATUS from a node that was seen → the run fails
    use_inbox = True  # the supervisor runs its own loop (pump), not the callback dispatch

    def __init__(
        self,
        transport: Transport,
        sim: SimConfig,
        runtime: RuntimeConfig,
        telemetry_dir: str | Path,
        keys: KeySpace | None = None,
        progress: Callable[[str, int, int], None] | None = None,
    ):
        super().__init__("supervisor", transport, sim, runtime, telemetry_dir, keys)
        self.control_pub = transport.publisher(self.keys.control, reliable=True)
        self.segment_pubs = [transport.publisher(self.keys.segment(j), reliable=True) for j in range(6)]
        self.listen(f"{self.keys.prefix}/status/*")
        self.status: dict[str, dict[str, Any]] = {}
        self.last_seen: dict[str, float] = {}
        self.acks: dict[str, tuple[str, Any]] = {}
        self.progress = progress
        self.clock_offsets: dict[str, tuple[int, int]] = {}
        self._clock_replies: dict[str, tuple[int, int]] = {}
        self._clock_seq: int | None = None

    # -- bus plumbing --------------------------------------------------------------------------

    def send(self, command: str, **body: Any) -> None:
        self.control_pub.put(
            encode_json(MessageType.CONTROL, {"command": command, **body}, time.monotonic_ns())
        )

    def pump(self, until: Callable[[], bool], timeout: float, what: str) -> None:
        """Handle STATUS messages until `until()` holds; RunFailed on error, silence or timeout."""
        end = time.monotonic() + timeout
        while not until():
            now = time.monotonic()
            if now > end:
                missing = [n for n in NODES if n not in self.status]
                hint = f" (never heard from: {', '.join(missing)})" if missing else ""
                raise RunFailed(f"timed out after {timeout:g} s waiting for {what}{hint}")
            for node, seen in self.last_seen.items():
                if now - seen > self.heartbeat_timeout:
                    raise RunFailed(f"{node} stopped sending heartbeats ({now - seen:.1f} s of silence)")
            try:
                key, payload, _ = self.inbox.get(timeout=0.02)
            except queue.Empty:
                continue
            try:
                msg = decode(payload)
            except ProtocolVersionError as e:
                self.counters["wrong_version"] += 1
                raise RunFailed(f"refusing peer on {key}: {e}") from None
            except ProtocolError:
                self.counters["malformed"] += 1
                continue
            if not isinstance(msg, Json) or msg.header.type != MessageType.STATUS:
                continue
            body = msg.body
            node = str(body.get("node"))
            if node not in NODES:
                continue
            self.status[node] = body
            self.last_seen[node] = time.monotonic()
            if "ack" in body:
                self.acks[node] = (body["ack"], body.get("run"))
            if body.get("clock_seq") is not None and body["clock_seq"] == getattr(self, "_clock_seq", None):
                self._clock_replies[node] = (int(body["clock_node"]), time.monotonic_ns())
            if body.get("state") == "error":
                raise RunFailed(f"{node}: {body.get('error') or 'entered ERROR'}")

    def all_acked(self, command: str, run_index: int) -> Callable[[], bool]:
        return lambda: all(self.acks.get(n) == (command, run_index) for n in NODES)

    # -- the run -------------------------------------------------------------------------------

    def wait_ready(self, timeout: float = 60.0) -> None:
        if not self._heartbeat.is_alive():
            self._heartbeat.start()
        n_peers = len(NODES)  # every other node and this one: a full mesh of direct links

        def meshed() -> bool:
            if not all(n in self.status for n in NODES):
                return False
            counts = [self.status[n].get("peers") for n in NODES] + [self.transport.peer_count()]
            return all(c is None or c >= n_peers for c in counts)

        self.pump(meshed, timeout, "all nodes to come up with direct links to each other")
        self.measure_clocks()

    def measure_clocks(self, probes: int = 8) -> None:
        """Estimate each node's CLOCK_MONOTONIC offset from ours by round trips (NTP's way):
        offset = t_node − (t_sent + t_back)/2, from the probe with the smallest round trip; its
        error is at most half that round trip. Stored in `clock_offsets` (node → offset_ns, rtt_ns)."""
        self.clock_offsets = {}
        for seq in range(probes):
            t0 = time.monotonic_ns()
            self._clock_replies = {}
            self._clock_seq = seq
            self.send("clock", seq=seq, t0=t0)
            self.pump(lambda: len(self._clock_replies) == len(NODES), 10.0, "clock probe replies")
            for node, (t_node, t_back) in self._clock_replies.items():
                rtt, offset = t_back - t0, t_node - (t0 + t_back) // 2
                if node not in self.clock_offsets or rtt < self.clock_offsets[node][1]:
                    self.clock_offsets[node] = (offset, rtt)

    def run_scheme(self, trajectory: Trajectory, scheme: Scheme, run_index: int) -> str:
        """One scheme, start to end; returns the telemetry label (its subfolder)."""
        label = f"{run_index:02d}-{scheme.name}"
        n_ticks = self.sim.tick_count(trajectory.t_end)
        counts = [len(segs) for segs in trajectory.segments]
        self.send(
            "configure",
            run_index=run_index,
            label=label,
            scheme=scheme.name,
            n_ticks=n_ticks,
            q0=[float(x) for x in trajectory.q[0]],
            segments=counts,
            clock=self.runtime.clock,
        )
        self.pump(self.all_acked("configure", run_index), 30.0, f"{scheme.name}: configure")
        for j, segs in enumerate(trajectory.segments):
            for i, seg in enumerate(segs):
                self.segment_pubs[j].put(encode_segment(seg, i, len(segs), time.monotonic_ns()))
        self.pump(
            lambda: all(self.status[f"joint{j + 1}"].get("segments") == counts[j] for j in range(6)),
            10.0,
            f"{scheme.name}: trajectory segments to reach the joints",
        )
        # Activate the plant last: its first sample must find every joint already ACTIVE.
        others = [n for n in NODES if n != "plant"]
        self.send("activate", run_index=run_index, nodes=others)
        self.pump(
            lambda: all(self.acks.get(n) == ("activate", run_index) for n in others),
            30.0,
            f"{scheme.name}: activate",
        )
        self.send("activate", run_index=run_index, nodes=["plant"])
        self.pump(self.all_acked("activate", run_index), 30.0, f"{scheme.name}: activate the plant")
        budget = 60.0 + n_ticks * self.sim.period * (30.0 if self.runtime.clock == "lockstep" else 3.0)

        def plant_done() -> bool:
            st = self.status.get("plant", {})
            if self.progress is not None:
                self.progress(scheme.name, int(st.get("tick", 0)), n_ticks)
            return bool(st.get("done"))

        self.pump(plant_done, budget, f"{scheme.name}: the plant to finish {n_ticks} ticks")
        self.send("deactivate", run_index=run_index)
        self.pump(self.all_acked("deactivate", run_index), 30.0, f"{scheme.name}: deactivate")
        return label

    def shutdown(self) -> None:
        """Tell every node to finish (best effort; the launcher reaps them)."""
        try:
            self.send("shutdown")
        except Exception as e:  # the transport may already be gone
            print(f"supervisor: could not send shutdown: {e}", file=sys.stderr)
