"""The supervisor as a process: the M68000's role. Orchestrates runs over the bus.

For each scheme: CONFIGURE every node (scheme, tick count, start point), send each joint its
trajectory segments ahead of time, ACTIVATE, follow the plant's progress, DEACTIVATE (each node
writes its telemetry), then assemble the run from the telemetry and score it. At the end it
writes the run directory (the same files as `ddarm reference`, plus latency and deadline
statistics) and tells every node to SHUT DOWN.

Health: every node's STATUS is its heartbeat. Before the arm is active, a node in ERROR, a node
silent for 2 s, or a step that does not finish in time fails the run with a RunFailed naming the
node and the reason. While the arm is active the watchdog is strict, and every trouble is a
safe stop (SafetyStop, a RunFailed), driven by this state machine:

    state      event                                                → action, next state
    WATCHING   a node silent > runtime.watchdog_timeout (150 ms rt) → safe stop  STOPPING
    WATCHING   a joint's STATUS "fault": N deadline misses in a row,
               or tracking error > tracking_error_limit              → safe stop  STOPPING
    WATCHING   a node in ERROR                                       → safe stop  STOPPING
    WATCHING   operator e-stop (a message on ddarm/estop; Ctrl-C)    → safe stop  STOPPING
    WATCHING   the plant reports done                                → deactivate IDLE
    STOPPING   the plant reports its safe stop complete              → deactivate the live nodes,
                                                                       end the run  STOPPED
    STOPPING   no completion within stop_timeout + 5 s, or the plant
               itself lost                                           → RunFailed

Live view (`--live`, supervisor.live): the nodes' LIVE messages are handled where they arrive,
in the transport's callback thread (no hand-off to this loop: at 400 a second each would cost
a wake-up of this thread too), checked like every message (a malformed one dropped and
counted, one on another node's key counted misattributed) and handed to the LiveView; the loop
polls the view for its health and safe-stop channels.

Safe stop = CONTROL safe_stop to the plant, which then ignores the joints, damps every axis and
engages the holding brakes (plant_sim.node). The watchdog tells its own stall from a peer's
silence: it waits on its inbox until the first instant a peer could pass the timeout (the oldest
heartbeat + the timeout), at most a quarter of the timeout (`watch_wait`); a check that comes
more than half the timeout after the previous one means this process stalled (a virtual
machine can pause whole), so that round
declares nobody lost, the stall is counted and reported, and every peer's silence is counted
from the end of the stall (their heartbeats were held up by the same pause). A detection
reports the silence, the detection latency (silence − heartbeat_period: past the heartbeat that
did not come) and the watchdog's own longest stall while watching.
"""

from __future__ import annotations

import queue
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bus.model.config import RuntimeConfig, Scheme, SimConfig
from bus.wire.control_plane import Death, EstopAck, Status
from bus.wire.messages import (
    ControlMsg,
    KeySpace,
    LiveDynamics,
    LiveJoint,
    LivePlant,
    Message,
    MessageType,
    StatusMsg,
    Telemetry,
    decode,
    encode_json,
    encode_segment,
)

__all__ = ["NODES", "RunFailed", "SafetyStop", "StepTimeout", "SupervisorNode"]
from bus.node import NODE_NAMES, RoleNode
from bus.transports.transport import ProtocolError, ProtocolVersionError, Transport
from supervisor.telemetry import store_telemetry
from supervisor.trajectory import Trajectory

if TYPE_CHECKING:  # (the live view is imported only by runs that serve it: deploy.roles)
    from supervisor.live import LiveView

NODES = NODE_NAMES[1:]  # the nodes the supervisor drives


#: while process faults wait for their instant, the loop looks this often (s)
WATCH_POLL_S = 0.004
#: the watchdog's wait past a peer's deadline (s): it then finds the peer past the timeout
WATCH_MARGIN_S = 0.0002
#: the supervisor's own heartbeat period (s): only the roles' orphan check reads it (a silence of
#: ≥ bus.node.ORPHAN_MIN_S = 5 s), so it need not beat at the roles' rate; each beat costs every
#: role a delivery
SUPERVISOR_BEAT_S = 0.5
TELEMETRY_REASK_S = 3.0  # a node's file not in this long after its deactivate ack: ask again


class RunFailed(RuntimeError):
    """The distributed run cannot go on; the message names the node and the reason."""


class StepTimeout(RunFailed):
    """A step did not finish in time (the message says which and who was never heard from)."""


class SafetyStop(RunFailed):
    """Why the arm was stopped safely: kind (heartbeat, fault, error, estop), node, details."""

    def __init__(self, kind: str, node: str, message: str, **detail: Any):
        super().__init__(message)
        self.kind, self.node, self.detail = kind, node, detail

    def record(self) -> dict[str, Any]:
        return {"kind": self.kind, "node": self.node, "reason": str(self), **self.detail}


class SupervisorNode(RoleNode):
    """Drives the other eight nodes through each scheme's run."""

    heartbeat_timeout = 2.0  # s without a STATUS from a node that was seen → the run fails

    def check_orphaned(self) -> None:
        """The supervisor is nobody's orphan (it hears its own STATUS anyway)."""

    use_inbox = True  # the supervisor runs its own loop (pump), not the callback dispatch

    def __init__(
        self,
        transport: Transport,
        sim: SimConfig,
        runtime: RuntimeConfig,
        telemetry_dir: str | Path,
        keys: KeySpace | None = None,
        progress: Callable[[str, int, int], None] | None = None,
        live: LiveView | None = None,
    ):
        super().__init__("supervisor", transport, sim, runtime, keys)
        self.heartbeat_period = max(runtime.beat_period, SUPERVISOR_BEAT_S)
        self.live = live  # the live view (--live): fed from this loop (supervisor.live)
        self.telemetry_dir = Path(telemetry_dir)  # the nodes' files arrive over the bus (TELEMETRY)
        self.telemetry_received: dict[tuple[str, str], set[str]] = {}  # (node, label) → files
        self.killed_here: set[str] = set()  # nodes this supervisor killed (process_faults)
        self.wrong_version_seen = ""  # the last message of another protocol version dropped
        self.active_cpu_s = 0.0  # CPU s of this process while the last scheme's arm was active
        self.telemetry_expected: dict[str, list[str]] = {}  # node → files its deactivate ack lists
        self.control_pub = transport.publisher(self.keys.control, reliable=True)
        self.segment_pubs = [transport.publisher(self.keys.segment(j), reliable=True) for j in range(6)]
        self.listen(f"{self.keys.prefix}/status/*")
        self.listen(self.keys.estop)
        self.listen(self.keys.died)
        self.listen(self.keys.telemetry_all)
        self._count_lock = threading.Lock()  # counters: this loop and the live callbacks
        if live is not None:
            transport.subscribe(self.keys.live_all, self._on_live)
        self.watching = False  # the arm is active: the strict watchdog, and trouble → safe stop
        self.stopping = False
        self.lost: set[str] = set()
        self.own_stalls = 0
        self.longest_own_stall = 0.0
        self._stall_end = 0.0
        self.heartbeat_gaps: dict[str, list[float]] = {}  # node → gaps between its STATUS while watching
        self.during_stop: list[dict[str, Any]] = []
        self.pending_process_faults: list[dict[str, Any]] = []
        self.process_faults_done: list[dict[str, Any]] = []
        self._resume: list[tuple[float, int, str]] = []  # (when, pid, node) to SIGCONT
        self.stop_record: dict[str, Any] | None = None
        self.ack_seen: dict[str, float] = {}  # node → when its last ack arrived (monotonic s)
        self.estop_request: SafetyStop | None = None  # an e-stop while the arm was not active
        self.status: dict[str, Status] = {}  # each node's newest STATUS
        self.last_seen: dict[str, float] = {}
        self.acks: dict[str, tuple[str, Any]] = {}
        self.progress = progress
        self.step_seconds: dict[str, float] = {}  # wall time of each step waited for, s
        self.clock_offsets: dict[str, tuple[int, int]] = {}
        self._clock_replies: dict[str, tuple[int, int]] = {}
        self._clock_seq: int | None = None

    # -- bus plumbing --------------------------------------------------------------------------

    def send(self, command: str, **body: Any) -> None:
        self.control_pub.put(
            encode_json(MessageType.CONTROL, {"command": command, **body}, time.monotonic_ns())
        )

    def pump(self, until: Callable[[], bool], timeout: float, what: str) -> None:
        """Handle STATUS messages until `until()` holds; RunFailed on error, silence or timeout
        (SafetyStop while watching; see the module docstring). `timeout` (s) is scaled by
        runtime.timeout_scale. Each step's wall time is kept in `step_seconds` (what → s)."""
        started = time.monotonic()
        try:
            self._pump(until, timeout, what)
        finally:
            self.step_seconds[what] = self.step_seconds.get(what, 0.0) + time.monotonic() - started

    def _pump(self, until: Callable[[], bool], timeout: float, what: str) -> None:
        end = time.monotonic() + timeout * self.runtime.timeout_scale
        silence_limit = (
            self.runtime.watchdog_timeout
            if self.watching
            else self.heartbeat_timeout * self.runtime.timeout_scale
        )
        last_check = time.monotonic()
        while not until():
            now = time.monotonic()
            if now > end:
                missing = [n for n in NODES if n not in self.status]
                hint = f" (never heard from: {', '.join(missing)})" if missing else ""
                if missing and self.wrong_version_seen:
                    hint += f"; dropped messages of another protocol version, e.g. {self.wrong_version_seen}"
                raise StepTimeout(
                    f"timed out after {timeout * self.runtime.timeout_scale:g} s waiting for {what}{hint}"
                )
            gap, last_check = now - last_check, now
            if self.live is not None:
                self.live.poll(self)
            if self.watching and self.pending_process_faults:
                self._inject_process_faults()
            if self.watching and gap > silence_limit / 2:
                self.own_stalls += 1  # we stalled, not (necessarily) the others: read the queue first
                self.longest_own_stall = max(self.longest_own_stall, gap)
                self._stall_end = now  # and give every peer a fresh timeout from here
            elif self.inbox.empty():
                self._check_silence(now, silence_limit)
            try:
                key, payload, recv_ns = self.inbox.get(
                    timeout=self.watch_wait(now, silence_limit) if self.watching else 0.02
                )
            except queue.Empty:
                continue
            if key == self.keys.died:
                self._on_death(payload, what)
                continue
            if key == self.keys.estop:
                try:  # any message here stops the arm, even a damaged one
                    estop = decode(payload)
                    control = estop.control if isinstance(estop, ControlMsg) else None
                except ProtocolError:
                    control = None
                why = (control.reason if control is not None else None) or ""
                self._acknowledge_estop(control.id if control is not None else None, recv_ns)
                self._trouble("estop", "operator", f"operator e-stop{': ' + why if why else ''}")
                continue
            msg = self._decode_counted(key, payload)
            if msg is None:
                continue
            if isinstance(msg, LivePlant | LiveDynamics | LiveJoint):  # not on its live key (_on_live)
                self.count("misattributed")
                continue
            if isinstance(msg, Telemetry):
                if key != self.keys.telemetry(msg.node):  # a node's file comes on its own key
                    self.count("misattributed")
                    continue
                store_telemetry(msg, self.telemetry_dir)
                self.telemetry_received.setdefault((msg.node, msg.label), set()).add(msg.file)
                continue
            if not isinstance(msg, StatusMsg):
                continue
            body = msg.status
            node = body.node
            if node == self.name and key == self.keys.status(self.name):
                continue  # its own heartbeat (status/* matches it): nobody else's, not misattributed
            if node not in NODES or key != self.keys.status(node):  # a STATUS speaks for its key's node
                self.count("misattributed")
                continue
            self.status[node] = body
            arrived = recv_ns / 1e9  # when it arrived, not when we got round to it
            if self.watching and node in self.last_seen:
                gaps = self.heartbeat_gaps.setdefault(node, [])
                gaps.append(arrived - self.last_seen[node])
            self.last_seen[node] = arrived
            if body.ack is not None:
                self.acks[node] = (body.ack, body.run)
                self.ack_seen[node] = arrived
                if body.ack == "deactivate":
                    self.telemetry_expected[node] = list(body.telemetry or ())
            if (
                body.clock_seq is not None
                and body.clock_seq == self._clock_seq
                and body.clock_node is not None
            ):
                self._clock_replies[node] = (body.clock_node, time.monotonic_ns())
            if body.state == "error":
                self._trouble("error", node, f"{node}: {body.error or 'entered ERROR'}")
            fault = body.fault
            if fault is not None:
                self._trouble(
                    "fault",
                    node,
                    f"{node}: {fault.kind} at tick {fault.tick}"
                    + (
                        f" ({fault.consecutive} deadline misses in a row)"
                        if fault.consecutive is not None
                        else ""
                    )
                    + (f" (|q_d − q| = {fault.error} rad)" if fault.error is not None else ""),
                    fault=fault.to_json(),
                )

    def heartbeat_report(self) -> dict[str, Any]:
        """Gaps between each node's STATUS while the arm was active (ms): the watchdog's margin."""
        import numpy as np

        out: dict[str, Any] = {}
        for node, gaps in sorted(self.heartbeat_gaps.items()):
            g = np.asarray(gaps) * 1e3
            if g.size:
                out[node] = {
                    "n": int(g.size),
                    "p50": round(float(np.median(g)), 1),
                    "p99": round(float(np.percentile(g, 99)), 1),
                    "max": round(float(g.max()), 1),
                }
        return {
            "period_ms": self.runtime.beat_period * 1e3,
            "watchdog_timeout_ms": self.runtime.watchdog_timeout * 1e3,
            "own_stalls": self.own_stalls,
            "own_longest_stall_ms": round(self.longest_own_stall * 1e3, 1),
            "gaps_ms": out,
        }

    def _inject_process_faults(self) -> None:
        """runtime.process_faults due at the plant's tick: SIGKILL or SIGSTOP (for=: SIGCONT after)
        a node's process, by the pid its STATUS gives (processes on this host only)."""
        import os
        import signal

        tick = self.plant_tick()
        now = time.monotonic()
        for fault in list(self.pending_process_faults):
            if tick * self.sim.period < float(fault["at"]):
                continue
            self.pending_process_faults.remove(fault)
            node = str(fault["node"])
            status = self.status.get(node)
            pid = (status.pid if status is not None else None) or 0
            sig = signal.SIGKILL if fault["action"] == "kill" else signal.SIGSTOP
            done = {**fault, "pid": pid, "tick": tick, "t_ns": time.monotonic_ns()}
            try:
                if pid <= 0:
                    raise ProcessLookupError(pid)
                if fault["action"] == "kill":
                    self.killed_here.add(node)  # its death is for the heartbeat watchdog to find
                os.kill(pid, sig)
            except ProcessLookupError:
                done["error"] = "no such process"
            print(
                f"supervisor: fault injected: {fault['action']} {node} (pid {pid}) at tick {tick}",
                file=sys.stderr,
            )
            self.process_faults_done.append(done)
            if sig == signal.SIGSTOP and fault.get("for"):
                self._resume.append((now + float(fault["for"]), pid, node))
        for item in list(self._resume):
            if now >= item[0]:
                self._resume.remove(item)
                self._sigcont(item[1])

    def resume_stopped(self) -> None:
        """SIGCONT every process a fault stopped (so it can be shut down and reaped)."""
        for fault in self.process_faults_done:
            if fault["action"] == "stop" and fault.get("pid"):
                self._sigcont(int(fault["pid"]))
        self._resume.clear()

    @staticmethod
    def _sigcont(pid: int) -> None:
        import os
        import signal

        try:
            os.kill(pid, signal.SIGCONT)
        except ProcessLookupError:
            pass

    def count(self, name: str) -> None:
        """One more of counter `name` (from this loop or a live callback)."""
        with self._count_lock:
            self.counters[name] = self.counters.get(name, 0) + 1

    def count_drop(self, why: str, key: str) -> None:
        with self._count_lock:
            super().count_drop(why, key)

    def _decode_counted(self, key: str, payload: bytes) -> Message | None:
        """The message, or None for one dropped and counted: of another protocol version (named
        too, if a node stays silent), or malformed (a lost telemetry file is worth a line)."""
        try:
            return decode(payload)
        except ProtocolVersionError as e:
            self.count_drop("wrong_version", key)
            self.wrong_version_seen = f"{key}: {e}"
        except ProtocolError as e:
            self.count_drop("malformed", key)
            if key.startswith(f"{self.keys.prefix}/telemetry/"):
                print(f"supervisor: dropped telemetry on {key}: {e}", file=sys.stderr, flush=True)
        return None

    def _on_live(self, key: str, payload: bytes) -> None:
        """A LIVE (transport callback thread): checked, and handed to the live view; anything
        else on a live key is misattributed, a malformed one dropped: both counted."""
        msg = self._decode_counted(key, payload)
        if msg is None:
            return
        if not isinstance(msg, LivePlant | LiveDynamics | LiveJoint) or key != self.keys.live(msg.node):
            self.count("misattributed")  # a node's stream comes on its own key, and is LIVE
        elif self.live is not None:
            self.live.on_live(msg)

    def watch_wait(self, now: float, limit: float) -> float:
        """How long the watching loop may wait for a message (s): until the first instant a
        peer not yet lost passes `limit` without a heartbeat (plus WATCH_MARGIN_S), at most
        limit / 4 (so a longer gap between two checks is this process's own stall), at most
        WATCH_POLL_S while process faults wait, and no later than the live view's next update."""
        wait = limit / 4
        for node, seen in self.last_seen.items():
            if node not in self.lost:
                wait = min(wait, max(seen, self._stall_end) + limit + WATCH_MARGIN_S - now)
        if self.pending_process_faults:
            wait = min(wait, WATCH_POLL_S)
        if self.live is not None:
            wait = min(wait, self.live.next_due() - now)
        return max(wait, 0.0)

    def _check_silence(self, now: float, limit: float) -> None:
        for node, seen in self.last_seen.items():
            silence = now - seen
            counted = now - max(seen, self._stall_end)  # a pause of this host is not their silence
            if counted > limit and node not in self.lost:
                if not self.watching and not self.stopping:
                    raise RunFailed(f"{node} stopped sending heartbeats ({silence:.1f} s of silence)")
                self._trouble(
                    "heartbeat",
                    node,
                    f"{node} lost: no heartbeat for {silence * 1e3:.0f} ms",
                    silence_ms=round(silence * 1e3, 1),
                    detection_latency_ms=round((silence - self.runtime.beat_period) * 1e3, 1),
                    watchdog_timeout_ms=round(limit * 1e3, 1),
                    watchdog_own_longest_stall_ms=round(self.longest_own_stall * 1e3, 1),
                    watchdog_own_stalls=self.own_stalls,
                    silence_counted_ms=round(counted * 1e3, 1),
                )

    def _on_death(self, payload: bytes, step: str) -> None:
        """The launcher saw a role's process die: a safe stop now if the arm is active (the node
        counts as lost), else the run fails naming the role and the step it died in. A death the
        supervisor injected itself (process_faults) is left to the heartbeat watchdog it tests."""
        try:
            msg = decode(payload)
            if not isinstance(msg, StatusMsg):
                raise ProtocolError(f"a {msg.header.type.name}, not a death report")
            death = Death.from_json(msg.status.to_json())
        except ProtocolError:
            self.count_drop("malformed", self.keys.died)
            return
        node, exit_text = death.node, death.exit or "died"
        if node not in NODES or node in self.lost or node in self.killed_here:
            return
        self.lost.add(node)
        phase = "while the arm was active" if self.watching else f"while waiting for {step}"
        seen = death.seen_ns
        detail = {}
        if seen is not None and seen > 0:  # the launcher's clock: this host's, if it runs here
            detail = {
                "death_seen_ns": seen,
                "death_to_decision_ms": round((time.monotonic_ns() - seen) / 1e6, 1),
            }
        self._trouble("died", node, f"{node} {exit_text} {phase}", **detail)

    def _acknowledge_estop(self, request: str | None, recv_ns: int) -> None:
        """Answer an e-stop at once, on this node's STATUS (`ddarm estop` waits for it): what the
        stop does now ("safe_stop": the arm is active, its safe stop is commanded now; "held":
        not active, no scheme starts), the plant's tick, and when it arrived here."""
        self.publish_status(
            estop_ack=EstopAck(
                id=request,
                action="safe_stop" if self.watching and not self.stopping else "held",
                stopping_already=self.stopping,
                tick=self.plant_tick(),
                received_ns=recv_ns,
            ).to_json()
        )

    def plant_tick(self) -> int:
        """The plant's tick as its newest STATUS gives it (0 before it has sent one)."""
        plant = self.status.get("plant")
        return (plant.tick if plant is not None else None) or 0

    def _trouble(self, kind: str, node: str, message: str, **detail: Any) -> None:
        """While watching: a safe stop (raised once); while stopping: noted; otherwise RunFailed."""
        if kind == "heartbeat":
            self.lost.add(node)
        if self.stopping:
            seen = {"kind": kind, "node": node, "reason": message}
            if seen not in self.during_stop:  # a fault rides every heartbeat of its node: note it once
                self.during_stop.append(seen)
            if node == "plant" and kind in ("heartbeat", "error", "died"):
                raise RunFailed(f"the plant was lost during the safe stop: {message}")
            return
        if kind == "fault" and not self.watching:
            return  # the last scheme's fault, riding its node's heartbeats until the next configure
        if kind == "estop" and not self.watching:
            # the arm is not moving (configuring, or between schemes): nothing to brake now, but
            # the run must not put it in motion again
            if self.estop_request is None:
                print(f"supervisor: {message} while the arm is not active: no scheme starts", file=sys.stderr)
                self.estop_request = SafetyStop(
                    kind, node, message, tick=self.plant_tick(), detected_ns=time.monotonic_ns()
                )
            return
        if not self.watching:
            raise RunFailed(message)
        raise SafetyStop(
            kind, node, message, tick=self.plant_tick(), detected_ns=time.monotonic_ns(), **detail
        )

    def all_acked(self, command: str, run_index: int) -> Callable[[], bool]:
        return lambda: all(self.acks.get(n) == (command, run_index) for n in NODES)

    def deactivated(self, nodes: Sequence[str], run_index: int, label: str) -> Callable[[], bool]:
        """Every node in `nodes` acknowledged deactivate, and each telemetry file its ack lists
        has arrived (and is written under telemetry_dir/label)."""

        def done(n: str) -> bool:
            have = self.telemetry_received.get((n, label), set())
            return self.acks.get(n) == ("deactivate", run_index) and set(self.telemetry_expected[n]) <= have

        return lambda: all(done(n) for n in nodes)

    # -- the run -------------------------------------------------------------------------------

    def wait_ready(self, timeout: float = 60.0) -> None:
        if not self._heartbeat.is_alive():
            self._heartbeat.start()
        n_peers = len(NODES)  # every other node and this one: a full mesh of direct links

        def meshed() -> bool:
            if not all(n in self.status for n in NODES):
                return False
            counts = [self.status[n].peers for n in NODES] + [self.transport.peer_count()]
            return all(c is None or c >= n_peers for c in counts)

        self.pump(meshed, timeout, "all nodes to come up with direct links to each other")
        self.measure_clocks()

    def measure_clocks(self, probes: int = 8) -> None:
        """Estimate each node's CLOCK_MONOTONIC offset from ours by round trips (NTP's way):
        offset = t_node − (t_sent + t_back)/2, from the probe with the smallest round trip; its
        error is at most half that round trip. Stored in `clock_offsets` (node → offset_ns, rtt_ns)."""
        self.clock_offsets = {}
        seq, rounds, attempts = 0, 0, 0
        while rounds < probes:
            # A probe sent while peers' subscriptions are still propagating (a slow host just
            # after the mesh formed) can miss a node: send it again, as a new probe, up to 10 times.
            seq, attempts = seq + 1, attempts + 1
            t0 = time.monotonic_ns()
            self._clock_replies = {}
            self._clock_seq = seq
            self.send("clock", seq=seq, t0=t0)
            try:
                self.pump(lambda: len(self._clock_replies) == len(NODES), 2.0, "clock probe replies")
            except StepTimeout:
                if attempts >= probes + 10:
                    raise
                continue
            rounds += 1
            for node, (t_node, t_back) in self._clock_replies.items():
                rtt, offset = t_back - t0, t_node - (t0 + t_back) // 2
                if node not in self.clock_offsets or rtt < self.clock_offsets[node][1]:
                    self.clock_offsets[node] = (offset, rtt)

    def run_scheme(self, trajectory: Trajectory, scheme: Scheme, run_index: int) -> str:
        """One scheme, start to end; returns the telemetry label (its subfolder)."""
        label = f"{run_index:02d}-{scheme.name}"
        n_ticks = self.sim.tick_count(trajectory.t_end)
        self._stop_if_estopped(label, "before configure")
        print(f"  {scheme.name}: configuring", file=sys.stderr, flush=True)
        if self.live is not None:
            self.live.start_scheme(
                scheme.name, label, n_ticks, scheme.uses_dynamics_server, trajectory.tables()
            )
        counts = [len(segs) for segs in trajectory.segments]
        self.send(
            "configure",
            run_index=run_index,
            label=label,
            scheme=scheme.name,
            n_ticks=n_ticks,
            q0=[float(x) for x in trajectory.q_start],
            segments=counts,
            clock=self.runtime.clock,
        )
        self.pump(self.all_acked("configure", run_index), 30.0, f"{scheme.name}: configure")
        for j, segs in enumerate(trajectory.segments):
            for i, seg in enumerate(segs):
                self.segment_pubs[j].put(encode_segment(seg, i, len(segs), time.monotonic_ns()))
        self.pump(
            lambda: all(self.status[f"joint{j + 1}"].segments == counts[j] for j in range(6)),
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
        self._stop_if_estopped(label, "configure")
        budget = 60.0 + n_ticks * self.sim.period * (30.0 if self.runtime.clock == "lockstep" else 3.0)

        def plant_done() -> bool:
            st = self.status.get("plant")
            if self.progress is not None:
                self.progress(scheme.name, self.plant_tick(), n_ticks)
            return st is not None and bool(st.done)

        self.watching, self.own_stalls, self.longest_own_stall = True, 0, 0.0
        self.heartbeat_gaps = {}
        self.pending_process_faults = [
            dict(f) for f in self.runtime.process_faults if f.get("scheme", scheme.name) == scheme.name
        ]
        cpu0 = time.process_time()
        try:
            self.send("activate", run_index=run_index, nodes=["plant"])
            self.pump(self.all_acked("activate", run_index), 30.0, f"{scheme.name}: activate the plant")
            self.pump(plant_done, budget, f"{scheme.name}: the plant to finish {n_ticks} ticks")
        except SafetyStop as stop:
            self.watching = False
            self.active_cpu_s = time.process_time() - cpu0
            self.stop_record = self.safe_stop(stop, run_index, label)
            raise
        self.watching = False
        self.active_cpu_s = time.process_time() - cpu0  # this process, while the arm was active
        self.send("deactivate", run_index=run_index)
        self.collect_telemetry(NODES, run_index, label, 30.0, f"{scheme.name}: deactivate and telemetry")
        return label

    def _stop_if_estopped(self, label: str, phase: str) -> None:
        """An e-stop that came while the arm was not active: the scheme does not start (the plant
        is never activated, the arm never moved); raise it as this scheme's SafetyStop."""
        stop = self.estop_request
        if stop is None:
            return
        self.stop_record = {
            **stop.record(),
            "label": label,
            "phase": phase,
            "plant": {"note": "never activated: the arm did not move"},
            "during_stop": [],
            "process_faults": self.process_faults_done,
        }
        raise stop

    def collect_telemetry(
        self, nodes: Sequence[str], run_index: int, label: str, timeout: float, what: str
    ) -> None:
        """Wait for the deactivate ack of every node in `nodes` and the telemetry files it lists.
        A node puts its files before its ack, so a file listed but still not in TELEMETRY_REASK_S
        (wall) after the ack came is asked for again (CONTROL resend_telemetry to that node: a
        starved host's link can lapse with it in flight), and again every TELEMETRY_REASK_S;
        StepTimeout after `timeout` (scaled) in all, naming what is missing."""
        done = self.deactivated(nodes, run_index, label)
        scale = self.runtime.timeout_scale
        end = time.monotonic() + timeout * scale
        asked: dict[str, float] = {}
        while True:
            left = end - time.monotonic()
            try:
                self.pump(done, max(0.0, min(0.5, left)) / scale, what)
                return
            except StepTimeout:
                if left <= 0.5:
                    missing = self._missing_telemetry(nodes, run_index, label)
                    raise StepTimeout(
                        f"timed out after {timeout * scale:g} s waiting for {what} (missing: {missing})"
                    ) from None
            now = time.monotonic()
            for node in nodes:
                acked = self.acks.get(node) == ("deactivate", run_index)
                since = max(self.ack_seen.get(node, now), asked.get(node, 0.0))
                if not acked or now - since < TELEMETRY_REASK_S:
                    continue
                files = sorted(
                    set(self.telemetry_expected[node]) - self.telemetry_received.get((node, label), set())
                )
                if files:
                    print(
                        f"supervisor: {node}'s {', '.join(files)} not in {now - self.ack_seen[node]:.1f} s "
                        "after its ack: asked again",
                        file=sys.stderr,
                        flush=True,
                    )
                    self.send("resend_telemetry", nodes=[node], label=label, files=files)
                    asked[node] = now

    def _missing_telemetry(self, nodes: Sequence[str], run_index: int, label: str) -> str:
        out = []
        for node in nodes:
            if self.acks.get(node) != ("deactivate", run_index):
                out.append(f"{node}'s ack")
            else:
                have = self.telemetry_received.get((node, label), set())
                out += [f"{node}'s {f}" for f in self.telemetry_expected[node] if f not in have]
        return ", ".join(out) or "nothing"

    def safe_stop(self, stop: SafetyStop, run_index: int, label: str) -> dict[str, Any]:
        """Stop the arm at the plant, wait for its brakes, deactivate the live nodes (they write
        their telemetry); return the record of the stop for summary.json."""
        self.stopping, self.during_stop = True, []
        self.pending_process_faults = []
        detected_ns = int(stop.detail.get("detected_ns", time.monotonic_ns()))
        print(f"supervisor: safe stop: {stop}", file=sys.stderr, flush=True)
        if "plant" in self.lost:  # nothing left to command: a real arm's fail-safe brakes hold it
            return self._without_the_plant(stop, run_index, label)
        self.send("safe_stop", nodes=["plant"], reason=str(stop), detected_ns=detected_ns)

        def complete() -> bool:
            plant = self.status.get("plant")
            return (
                plant is not None
                and plant.safe_stop is not None
                and plant.safe_stop.complete_tick is not None
            )

        try:
            # lockstep: the plant free-runs the stop as fast as this host lets it (can be slower than
            # real time); realtime: on the wall clock
            pace = 30.0 if self.runtime.clock == "lockstep" else 1.5
            self.pump(
                complete, 5.0 + self.sim.safety.stop_timeout * pace, "the plant to complete its safe stop"
            )
            report = self.status["plant"].safe_stop
            assert report is not None
            plant_stop = report.to_json()
            alive = [n for n in NODES if n not in self.lost]
            self.send("deactivate", run_index=run_index, nodes=alive)
            try:
                self.collect_telemetry(
                    alive,
                    run_index,
                    label,
                    5.0,
                    "the live nodes to deactivate (and send their telemetry) after the safe stop",
                )
            except RunFailed:  # a node that cannot answer (hung): its telemetry is missing
                silent = [n for n in alive if not self.deactivated([n], run_index, label)()]
                self.during_stop.append({"kind": "no_deactivate", "nodes": silent})
        finally:
            self.stopping = False
        self.resume_stopped()
        record = {
            **stop.record(),
            "label": label,
            "plant": plant_stop,
            "during_stop": self.during_stop,
            "process_faults": self.process_faults_done,
        }
        received = plant_stop.get("stop_received_ns")
        if received is not None:
            record["stop_delivery_ms"] = round((int(received) - detected_ns) / 1e6, 2)
        return record

    def _without_the_plant(self, stop: SafetyStop, run_index: int, label: str) -> dict[str, Any]:
        """The plant itself is gone (dead or silent): no stop to command, no record of the arm.
        The live nodes are deactivated (their telemetry comes in); the record says so."""
        try:
            alive = [n for n in NODES if n not in self.lost]
            self.send("deactivate", run_index=run_index, nodes=alive)
            try:
                self.collect_telemetry(alive, run_index, label, 5.0, "the live nodes to deactivate")
            except RunFailed:
                silent = [n for n in alive if not self.deactivated([n], run_index, label)()]
                self.during_stop.append({"kind": "no_deactivate", "nodes": silent})
        finally:
            self.stopping = False
        self.resume_stopped()
        note = "the plant is gone: nothing left to command (a real arm's fail-safe brakes would hold it)"
        return {
            **stop.record(),
            "label": label,
            "plant": {"note": note},
            "plant_lost": True,
            "during_stop": self.during_stop,
            "process_faults": self.process_faults_done,
        }

    def shutdown(self) -> None:
        """Tell every node to finish (best effort; the launcher reaps them)."""
        try:
            self.send("shutdown")
        except Exception as e:  # the transport may already be gone
            print(f"supervisor: could not send shutdown: {e}", file=sys.stderr)
