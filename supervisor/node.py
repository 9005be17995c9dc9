"""The supervisor as a process: the M68000's role. Orchestrates runs over the bus.

For each scheme: CONFIGURE every node (scheme, tick count, start point), send each joint its
trajectory segments ahead of time, ACTIVATE, follow the plant's progress, DEACTIVATE (each node
writes its telemetry), then assemble the run from the telemetry and score it. At the end it
writes the run directory (the same files as `ddarm reference`, plus latency and deadline
statistics) and tells every node to SHUT DOWN.

Health: every node's STATUS (or, while ACTIVE, its HEARTBEAT) is its heartbeat. Before the arm
is active, a node in ERROR, a node silent for 2 s, or a step that does not finish in time fails
the run with a RunFailed naming the node and the reason. While the arm is active the watchdog is
strict, and every trouble is a safe stop (SafetyStop, a RunFailed), driven by this state machine:

    state      event                                                → action, next state
    WATCHING   a node silent > the heartbeat timeout (150 ms rt) → safe stop  STOPPING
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

Where it lives: SupervisorNode is the process shell (the bus, `pump`, the public steps); its
collaborators are supervisor.inbox (what each message does: a table by key and by message type),
supervisor.watchdog (the heartbeat watchdog, pure), supervisor.trouble (the state machine above,
pure), supervisor.steps (bring-up and one scheme), supervisor.safe_stop, supervisor.collection
(the telemetry files), supervisor.process_faults, supervisor.clocks; the exceptions are in
supervisor.failures.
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
from bus.node import NODE_NAMES, RoleNode
from bus.transports.transport import Transport
from bus.wire.control_plane import Status
from bus.wire.messages import (
    KeySpace,
    LiveDynamicsMsg,
    LiveJointMsg,
    LivePlantMsg,
    MessageType,
    encode_json,
)
from supervisor import safe_stop as stops
from supervisor import steps
from supervisor.clocks import ClockProbes
from supervisor.collection import TelemetryCollection
from supervisor.failures import RunFailed, SafetyStop, StepTimeout
from supervisor.inbox import InboxHandlers
from supervisor.process_faults import ProcessFaults
from supervisor.trajectory import Trajectory
from supervisor.trouble import Safety
from supervisor.watchdog import WATCH_MARGIN_S, HeartbeatWatchdog

if TYPE_CHECKING:  # (the live view is imported only by runs that serve it: deploy.roles)
    from supervisor.live import LiveView

__all__ = ["NODES", "WATCH_MARGIN_S", "RunFailed", "SafetyStop", "StepTimeout", "SupervisorNode"]

NODES = NODE_NAMES[1:]  # the nodes the supervisor drives

#: while process faults wait for their instant, the loop looks this often (s)
WATCH_POLL_S = 0.004
#: the supervisor's own heartbeat period (s): only the roles' orphan check reads it (a silence of
#: ≥ bus.node.ORPHAN_MIN_S = 5 s), so it need not beat at the roles' rate; each beat costs every
#: role a delivery
SUPERVISOR_BEAT_S = 0.5
_LIVE = (LivePlantMsg, LiveDynamicsMsg, LiveJointMsg)


class SupervisorNode(RoleNode):
    """Drives the other eight nodes through each scheme's run: `pump` is its loop (the watchdog
    and the inbox), the run's steps are its public methods."""

    idle_heartbeat_timeout = 2.0  # s without a STATUS from a node seen, the arm at rest → the run fails
    use_inbox = True  # the supervisor runs its own loop (pump), not the callback dispatch
    nodes = NODES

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
        self.heartbeat_period = max(runtime.heartbeat().period, SUPERVISOR_BEAT_S)
        self.live = live  # the live view (--live): fed from this loop (supervisor.live)
        self.progress = progress
        self.watchdog = HeartbeatWatchdog(*runtime.heartbeat())
        self.telemetry = TelemetryCollection(telemetry_dir)  # the nodes' files, over the bus
        self.faults = ProcessFaults()  # runtime.process_faults of the scheme being run
        self.clocks = ClockProbes()
        self.handlers = InboxHandlers(self)  # what each message in the inbox does
        self.wrong_version_seen = ""  # the last message of another protocol version dropped
        self.active_cpu_s = 0.0  # CPU s of this process while the last scheme's arm was active
        self.safety = Safety(self.watchdog.lost)  # watching, stopping, and what trouble does
        self.stop_record: dict[str, Any] | None = None
        self.status: dict[str, Status] = {}  # each node's newest STATUS
        self.ticks: dict[str, tuple[int, int]] = {}  # node → (recv_ns, tick) of its newest tick said
        self.acks: dict[str, tuple[str, Any]] = {}
        self.ack_seen: dict[str, float] = {}  # node → when its last ack arrived (monotonic s)
        self.step_seconds: dict[str, float] = {}  # wall time of each step waited for, s
        self.clock_offsets: dict[str, tuple[int, int]] = {}
        self._count_lock = threading.Lock()  # counters: this loop and the live callbacks
        self.control_pub = transport.publisher(self.keys.control, reliable=True)
        self.segment_pubs = [transport.publisher(self.keys.segment(j), reliable=True) for j in range(6)]
        # status/*: the nodes' HEARTBEATs filed for the loop, the rest into its inbox
        transport.subscribe(f"{self.keys.prefix}/status/*", self._on_status_key)
        for key in (self.keys.estop, self.keys.died, self.keys.telemetry_all):
            self.listen(key)
        if live is not None:
            transport.subscribe(self.keys.live_all, self.handlers.on_live)

    @property
    def watching(self) -> bool:
        """The arm is active: the strict watchdog, and trouble → safe stop."""
        return self.safety.watching

    @property
    def stopping(self) -> bool:
        """The arm's safe stop is under way (trouble is noted, not raised)."""
        return self.safety.stopping

    @property
    def estop_request(self) -> SafetyStop | None:
        """An e-stop that came while the arm was not active (no scheme starts after it)."""
        return self.safety.estop_request

    @property
    def lost(self) -> set[str]:
        """Nodes lost (silent or dead): the watchdog's."""
        return self.watchdog.lost

    @property
    def last_seen(self) -> dict[str, float]:
        """node → when its newest STATUS arrived (CLOCK_MONOTONIC s): the watchdog's."""
        return self.watchdog.last_seen

    def check_orphaned(self) -> None:
        """The supervisor is nobody's orphan (it hears its own STATUS anyway)."""

    def _on_status_key(self, key: str, payload: bytes) -> None:
        """(A transport thread.) A node's HEARTBEAT filed without waking the loop
        (InboxHandlers.file_beat); anything else on status/* into the inbox."""
        recv_ns = time.monotonic_ns()
        if not self.handlers.file_beat(key, payload, recv_ns):
            self.inbox.put((key, payload, recv_ns))

    # -- the loop ------------------------------------------------------------------------------

    def send(self, command: str, **body: Any) -> None:
        self.control_pub.put(
            encode_json(MessageType.CONTROL, {"command": command, **body}, time.monotonic_ns())
        )

    def pump(self, until: Callable[[], bool], timeout: float, what: str) -> None:
        """Handle the inbox until `until()` holds; RunFailed on error, silence or timeout
        (SafetyStop while watching; see the module docstring). `timeout` (s) is scaled by
        runtime.timeout_scale. Each step's wall time is kept in `step_seconds` (what → s)."""
        started = time.monotonic()
        try:
            self._pump(until, timeout, what)
        finally:
            self.step_seconds[what] = self.step_seconds.get(what, 0.0) + time.monotonic() - started

    def _pump(self, until: Callable[[], bool], timeout: float, what: str) -> None:
        end = time.monotonic() + timeout * self.runtime.timeout_scale
        limit = (
            self.runtime.heartbeat().timeout
            if self.watching
            else self.idle_heartbeat_timeout * self.runtime.timeout_scale
        )
        last_check = time.monotonic()
        while not until():
            self.handlers.take_beats()  # (filed by the transport's threads: before any check)
            now = time.monotonic()
            if now > end:
                raise self._timed_out(timeout, what)
            gap, last_check = now - last_check, now
            if self.live is not None:
                self.live.poll(self)
            if self.watching and self.faults.pending:
                self.faults.inject(self.plant_tick(), self.sim.period, self._pid_of)
            stalled = self.watching and self.watchdog.stalled(gap, now, limit)
            if not stalled and self.inbox.empty():  # after a stall of ours, the queue is read first
                self._check_silence(now, limit)
            try:
                key, payload, recv_ns = self.inbox.get(
                    timeout=self.watch_wait(now, limit) if self.watching else 0.02
                )
            except queue.Empty:
                continue
            self.handlers.take_beats()  # the ones that came before it first
            self.handlers.dispatch(key, payload, recv_ns, what)

    def _timed_out(self, timeout: float, what: str) -> StepTimeout:
        missing = [n for n in NODES if n not in self.status]
        hint = f" (never heard from: {', '.join(missing)})" if missing else ""
        if missing and self.wrong_version_seen:
            hint += f"; dropped messages of another protocol version, e.g. {self.wrong_version_seen}"
        return StepTimeout(
            f"timed out after {timeout * self.runtime.timeout_scale:g} s waiting for {what}{hint}"
        )

    def watch_wait(self, now: float, limit: float) -> float:
        """How long the watching loop may wait for a message (s): the watchdog's wait (the first
        instant a peer could pass `limit`, at most limit / 4), at most WATCH_POLL_S while process
        faults wait, and no later than the live view's next update."""
        wait = self.watchdog.wait(now, limit)
        if self.faults.pending:
            wait = min(wait, WATCH_POLL_S)
        if self.live is not None:
            wait = min(wait, self.live.next_due() - now)
        return max(wait, 0.0)

    def _check_silence(self, now: float, limit: float) -> None:
        for silence in self.watchdog.silent(now, limit):
            if not self.watching and not self.stopping:
                raise RunFailed(
                    f"{silence.node} stopped sending heartbeats ({silence.silence:.1f} s of silence)"
                )
            message = f"{silence.node} lost: no heartbeat for {silence.silence * 1e3:.0f} ms"
            self.trouble("heartbeat", silence.node, message, **self.watchdog.detail(silence))

    def count(self, name: str) -> None:
        """One more of counter `name` (from this loop or a live callback)."""
        with self._count_lock:
            self.counters[name] = self.counters.get(name, 0) + 1

    def count_drop(self, why: str, key: str) -> None:
        with self._count_lock:
            super().count_drop(why, key)

    def trouble(self, kind: str, node: str, message: str, **detail: Any) -> None:
        """While watching: a safe stop (raised once); while stopping: noted; otherwise RunFailed
        (supervisor.trouble)."""
        self.safety.trouble(kind, node, message, self.plant_tick(), time.monotonic_ns(), **detail)

    # -- what the run reads --------------------------------------------------------------------

    def plant_tick(self) -> int:
        """The plant's tick as its newest STATUS or HEARTBEAT gives it (0 before it has sent one)."""
        return self.ticks.get("plant", (0, 0))[1]

    def heard_tick(self, node: str, tick: int, recv_ns: int) -> None:
        """`node` said it is at `tick` in a message that arrived at recv_ns: its newest tick,
        unless a message that arrived later said one already (HEARTBEATs and the inbox's STATUS
        are taken apart)."""
        if recv_ns >= self.ticks.get(node, (0, 0))[0]:
            self.ticks[node] = (recv_ns, tick)

    def _pid_of(self, node: str) -> int:
        status = self.status.get(node)
        return (status.pid if status is not None else None) or 0

    def all_acked(self, command: str, run_index: int) -> Callable[[], bool]:
        return lambda: all(self.acks.get(n) == (command, run_index) for n in NODES)

    def deactivated(self, nodes: Sequence[str], run_index: int, label: str) -> Callable[[], bool]:
        """Every node in `nodes` acknowledged deactivate, and each telemetry file its ack lists
        has arrived (and is written under telemetry_dir/label)."""

        def done(n: str) -> bool:
            return self.acks.get(n) == ("deactivate", run_index) and not self.telemetry.missing(n, label)

        return lambda: all(done(n) for n in nodes)

    def heartbeat_report(self) -> dict[str, Any]:
        """Gaps between each node's STATUS while the arm was active (ms): the watchdog's margin."""
        return self.watchdog.report()

    # -- the run -------------------------------------------------------------------------------

    def wait_ready(self, timeout: float = 60.0) -> None:
        """Start beating; every node up with direct links to every other, then the clocks
        measured (supervisor.steps)."""
        if not self._heartbeat.is_alive():
            self._heartbeat.start()
        steps.wait_ready(self, timeout)

    def measure_clocks(self, probes: int = 8) -> None:
        """Estimate each node's CLOCK_MONOTONIC offset from ours by round trips (supervisor.clocks):
        offset = t_node − (t_sent + t_back)/2, from the probe with the smallest round trip; its
        error is at most half that round trip. Stored in `clock_offsets` (node → offset_ns, rtt_ns)."""
        self.clock_offsets = {}
        self.clocks.measure(self, probes, self.clock_offsets)

    def run_scheme(self, trajectory: Trajectory, scheme: Scheme, run_index: int) -> str:
        """One scheme, start to end (supervisor.steps); returns the telemetry label (its subfolder)."""
        return steps.run_scheme(self, trajectory, scheme, run_index)

    def collect_telemetry(
        self, nodes: Sequence[str], run_index: int, label: str, timeout: float, what: str
    ) -> None:
        """Wait for the deactivate ack of every node in `nodes` and the telemetry files it lists,
        asking again for a file late after its ack (supervisor.collection); StepTimeout after
        `timeout` (scaled) in all, naming what is missing."""
        self.telemetry.collect(self, nodes, run_index, label, timeout, what)

    def safe_stop(self, stop: SafetyStop, run_index: int, label: str) -> dict[str, Any]:
        """Stop the arm at the plant, wait for its brakes, deactivate the live nodes (they write
        their telemetry); return the record of the stop for summary.json (supervisor.safe_stop)."""
        return stops.safe_stop(self, stop, run_index, label)

    def resume_stopped(self) -> None:
        """SIGCONT every process a fault stopped (so it can be shut down and reaped)."""
        self.faults.resume_stopped()

    def shutdown(self) -> None:
        """Tell every node to finish (best effort; the launcher reaps them)."""
        try:
            self.send("shutdown")
        except Exception as e:  # the transport may already be gone
            print(f"supervisor: could not send shutdown: {e}", file=sys.stderr)
