"""How every process behaves on the bus: lifecycle, control commands, status and heartbeat.

The lifecycle and the hooks a role implements are bus.lifecycle's (State, TRANSITIONS,
RoleHooks; State and TRANSITIONS are importable from here too). A command not in TRANSITIONS for
the current state is refused (reported in STATUS, state unchanged). Each node beats on
`ddarm/status/{node}` every `heartbeat_period` (from a thread of its own: `Heartbeat.beat`): its
STATUS, or while ACTIVE a HEARTBEAT (a few bytes, no JSON) unless what its STATUS says has
changed or FULL_STATUS_EVERY_S passed; and it publishes STATUS at once after each transition
(with "ack": the command). A role's handlers run in the
transport's callback threads, one at a time under the node's lock (so they never need locks of
their own); `serve()`'s thread runs the role's timed work (deadlines, the realtime plant's
clock) under the same lock.
"""

from __future__ import annotations

import gc
import json
import math
import os
import queue
import socket
import struct
import sys
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any

import numpy as np

from bus.lifecycle import TRANSITIONS, RoleHooks, State
from bus.model.config import RuntimeConfig, SimConfig
from bus.transports.transport import InboxClaim, ProtocolError, ProtocolVersionError, Publisher, Transport
from bus.wire.control_plane import Control
from bus.wire.messages import (
    NODE_NAMES,
    ControlMsg,
    KeySpace,
    Message,
    MessageType,
    StatusMsg,
    decode,
    encode_heartbeat,
    encode_json,
    encode_telemetry,
    key_kind,
)

#: serve() on a claimed inbox wakes at least this often (s), to notice a shutdown
INBOX_POLL_S = 0.05
HOSTNAME = socket.gethostname()

#: a role whose supervisor has been silent this long (s: ORPHAN_FACTOR × the heartbeat watchdog,
#: at least ORPHAN_MIN_S) stops by itself
ORPHAN_FACTOR = 3.0
ORPHAN_MIN_S = 5.0
# what _deliver reads a message, as module constants (an Enum member's or a module's attribute
# lookup is one more dictionary walk on a cold cache)
_FINALIZED = State.FINALIZED
_thread_id = threading.get_ident


#: while ACTIVE a node's full STATUS rides its heartbeats at least this often (s), with its
#: counters; in between its beats are HEARTBEATs unless what the STATUS says changes (Heartbeat.beat)
FULL_STATUS_EVERY_S = 1.0


class Node(RoleHooks):
    """Base of a role's process. Subclasses implement the hooks (bus.lifecycle.RoleHooks);
    `serve()` runs it."""

    heartbeat_period = 0.05  # s
    #: Below this many seconds to a deadline, serve() polls the inbox instead of a timed lock
    #: wait (coarser by ~100 µs). Only the clock owner (the realtime plant) may spin: every
    #: spinning process takes a CPU from the others.
    spin_below = 0.0
    #: Queue messages for the node's own loop instead of handling them in callback threads.
    use_inbox = False
    #: "default", or "freeze"/"disable": gc.freeze() + gc.disable() while ACTIVE (set by deploy).
    gc_mode = "default"
    #: serve() on a claimed inbox: after a message, take up to this many more that are in
    #: already before it computes its next deadline again (the plant's six commands come in a
    #: burst; a node whose messages come one at a time would only pay a failed receive each)
    drain_inbox = 0

    def __init__(self, name: str, transport: Transport, keys: KeySpace | None = None):
        self.name = name
        self.transport = transport
        self.keys = keys or KeySpace()
        self.state = State.UNCONFIGURED
        self.inbox: queue.SimpleQueue[tuple[str, bytes, int]] = queue.SimpleQueue()
        self.counters: dict[str, int] = {"malformed": 0, "wrong_version": 0}
        self.last_error = ""
        self._status_lock = threading.Lock()
        self._status_pub = transport.publisher(self.keys.status(name), reliable=True)
        self._seq = 0
        self._heartbeat = Heartbeat(self)  # (started by serve())
        self._lock = threading.RLock()
        self._wakeup = threading.Condition(self._lock)
        self._wake_at = math.inf
        self._wake_inbox: Callable[[], None] | None = None  # serve()'s claimed inbox, if any
        self._serve_thread = -1
        self._cpu0, self._wall0 = time.process_time(), time.monotonic()
        self.listen(self.keys.control)

    # -- plumbing ------------------------------------------------------------------------------

    def listen(self, key_expr: str) -> None:
        """Deliver messages on key_expr (stamped with CLOCK_MONOTONIC at arrival).

        Direct dispatch (the default): the handler runs at once in the transport's callback
        thread, under the node's lock: no hand-off to another thread on the tick path (each
        costs a wake-up: CPU and latency per message). Nodes with `use_inbox` (the supervisor)
        get the messages queued for their own loop instead."""
        if self.use_inbox:
            inbox = self.inbox

            def to_inbox(key: str, payload: bytes) -> None:
                inbox.put((key, payload, time.monotonic_ns()))

            self.transport.subscribe(key_expr, to_inbox)
        else:
            self.transport.subscribe(key_expr, self._deliver)

    def _deliver(self, key: str, payload: bytes) -> None:
        recv_ns = time.monotonic_ns()
        with self._lock:
            if self.state is _FINALIZED:
                return
            if self._serve_thread == _thread_id():  # the serve loop's own receive:
                self.handle(key, payload, recv_ns)  # it computes its next deadline next anyway
                return
            before = self._wake_at
            self.handle(key, payload, recv_ns)
            if self.next_deadline() < before or self.state == State.FINALIZED:
                self._wakeup.notify()  # the loop sleeps too long now: wake it
                if self._wake_inbox is not None and threading.get_ident() != self._serve_thread:
                    self._wake_inbox()

    def publish_status(self, **extra: Any) -> None:
        """STATUS now: node, state, seq, pid, counters, plus `extra`."""
        with self._status_lock:
            self._seq += 1
            body = {
                "node": self.name,
                "state": self.state.value,
                "seq": self._seq,
                "pid": os.getpid(),
                "host": HOSTNAME,  # with the pid: where `ddarm deploy down` finds this process
                "counters": dict(self.counters),
                "error": self.last_error,
                **extra,
            }
            if self.state != State.ACTIVE:  # asking zenoh for its links can block for ms: not then
                body["peers"] = self.transport.peer_count()
            self._status_pub.put(encode_json(MessageType.STATUS, body, time.monotonic_ns()))

    # -- the loop ------------------------------------------------------------------------------

    def serve(self) -> None:
        """Run until FINALIZED: handlers run as messages arrive; this thread runs on_timeout at
        the times `next_timeout()` asks for (spinning the last `spin_below` seconds). A node
        whose tick messages come into one same-host inbox (Transport.claim_receive) waits on it
        itself (`own_receive`) until its next deadline and runs their handlers in this thread
        (one wake-up of one thread a message); the control plane's run in the transport's
        threads (under the lock) and wake this wait when they move the deadline earlier."""
        self._heartbeat.start()
        self.publish_status()
        claim = self.transport.claim_receive() if not self.use_inbox else None
        if claim is not None:
            try:
                self._serve_inbox(*self.own_receive(claim))
            finally:
                self._heartbeat.stop(join=True)
            return
        try:
            with self._lock:
                while self.state != State.FINALIZED:
                    deadline = self.next_deadline()
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        self.on_timeout()
                        continue
                    if remaining > self.spin_below:
                        self._wake_at = deadline
                        self._wakeup.wait(timeout=remaining - self.spin_below)
                        self._wake_at = math.inf
                        continue
                    self._lock.release()  # spin without the lock: handlers may run meanwhile
                    try:
                        while time.monotonic() < deadline:
                            time.sleep(0)  # yield the GIL to callback threads while spinning
                    finally:
                        self._lock.acquire()
                    if self.next_deadline() <= time.monotonic():
                        self.on_timeout()
        finally:
            self._heartbeat.stop(join=True)

    def _serve_inbox(self, receive_one: Callable[[float], bool | None], wake: Callable[[], None]) -> None:
        """serve() on a claimed inbox: wait in receive_one until the next deadline (at most
        INBOX_POLL_S), polling without a wait for the last `spin_below` seconds."""
        self._serve_thread = threading.get_ident()
        self._wake_inbox = wake
        try:
            while True:
                with self._lock:
                    if self.state == State.FINALIZED:
                        return
                    remaining = self.next_timeout()
                    if remaining <= 0:
                        self.on_timeout()
                        continue
                    self._wake_at = time.monotonic() + remaining
                wait = 0.0 if remaining <= self.spin_below else min(remaining - self.spin_below, INBOX_POLL_S)
                came = receive_one(wait)  # its handlers take the lock themselves
                self._wake_at = math.inf  # (a stale read elsewhere only costs a spare wake-up)
                for _ in range(self.drain_inbox if came else 0):
                    came = receive_one(0.0)  # what is in already, without waiting
                    if not came:
                        break
                if came is None:  # the transport closed under us
                    return
        finally:
            self._wake_inbox = None
            self._serve_thread = -1

    def own_receive(self, claim: InboxClaim) -> InboxClaim:
        """serve()'s (receive_one, wake) on the claimed inbox: the transport's, or the node's own."""
        return claim

    def next_deadline(self) -> float:
        """Absolute CLOCK_MONOTONIC time (s) of the next on_timeout."""
        return time.monotonic() + self.next_timeout()

    def handle(self, key: str, payload: bytes, recv_ns: int) -> None:
        """Decode one message and dispatch it: CONTROL to the lifecycle, the rest to on_message."""
        try:
            msg = decode(payload)
        except ProtocolVersionError:  # dropped and counted: a stray peer must not stop this node
            self.count_drop("wrong_version", key)
            return
        except ProtocolError:
            self.count_drop("malformed", key)
            return
        if isinstance(msg, ControlMsg):
            self._control(msg.control)
        else:
            self.on_message(key, msg, recv_ns)

    def count_drop(self, why: str, key: str) -> None:
        """Count a dropped message: `why` (malformed, wrong_version, stale_…) in all and per kind
        of key (`why.kind`, e.g. malformed.status, malformed.sample: bus.wire.messages.key_kind)."""
        per_kind = f"{why}.{key_kind(key)}"
        self.counters[why] = self.counters.get(why, 0) + 1
        self.counters[per_kind] = self.counters.get(per_kind, 0) + 1

    def _control(self, body: Control) -> None:
        command = body.command
        if not body.for_node(self.name):
            return
        if command == "resend_telemetry":  # not a transition: any state
            if body.nodes is not None:  # addressed to nodes by name, never a broadcast
                self.resend_telemetry(body)
            return
        if command == "clock":  # a clock probe, not a transition: answer with our clock at once
            self.publish_status(clock_seq=body.seq, clock_t0=body.t0, clock_node=time.monotonic_ns())
            return
        if command in self.commands:  # an action of this role (e.g. the plant's safe_stop), no transition
            try:
                self.on_command(command, body)
            except Exception as e:
                self.fail(f"{command} failed: {type(e).__name__}: {e}", detail=traceback.format_exc())
            return
        nxt = TRANSITIONS.get((self.state, command))
        if nxt is None:
            self.publish_status(ack=command, refused=f"{command} not allowed in state {self.state.value}")
            return
        if command == "activate":
            self._cpu0, self._wall0 = time.process_time(), time.monotonic()
            hold_gc(self.gc_mode)
        if command in ("activate", "deactivate"):  # (the telemetry after it: not at the tick's policy)
            self.tick_policy(command == "activate")
        try:
            getattr(self, f"on_{command}")(body)
        except Exception as e:
            self.fail(f"{command} failed: {type(e).__name__}: {e}", detail=traceback.format_exc())
            return
        self.state = nxt
        self.publish_status(ack=command, run=body.run_index, **self.status_extra(), **self.ack_extra(command))

    def tick_policy(self, active: bool) -> None: ...  # the tick's scheduling (RoleNode's: SCHED_FIFO)

    def activity_meta(self) -> dict[str, Any]:
        """CPU seconds used and wall seconds elapsed since the last activate (for telemetry)."""
        meta: dict[str, Any] = {
            "cpu_s": time.process_time() - self._cpu0,
            "active_wall_s": time.monotonic() - self._wall0,
            "counters_json": json.dumps(self.counters),  # what it counted (drops, misses, trips, ...)
            "status_json": json.dumps(self.status_extra(), default=str),
        }
        meta.update(transport_meta(self.transport))
        return meta

    def end_of_activity(self) -> None:
        """Called by roles at deactivate: re-enable the garbage collector if it was held off."""
        release_gc(self.gc_mode)

    def fail(self, reason: str, detail: str = "") -> None:
        """Enter ERROR and say why (the supervisor fails the run with this reason)."""
        self.last_error = reason
        self.state = State.ERROR
        self.publish_status(**({"detail": detail} if detail else {}))

    def close(self) -> None:
        self._heartbeat.stop(join=False)
        self.transport.close()


def set_fifo(priority: int) -> str:
    """Every thread of this process to SCHED_FIFO at `priority` (0: back to the normal
    scheduler, SCHED_OTHER); threads started later inherit their creator's. What took effect:
    the priority, or "not applied: …" (without the right: not root) — the role goes on."""
    policy = os.SCHED_FIFO if priority else os.SCHED_OTHER
    param = os.sched_param(priority)
    for tid in os.listdir("/proc/self/task"):
        try:
            os.sched_setscheduler(int(tid), policy, param)
        except ProcessLookupError:
            continue  # that thread ended meanwhile
        except OSError as e:
            return f"not applied: {e}"
    return str(priority) if priority else "SCHED_OTHER"


def hold_gc(mode: str) -> None:
    """At activate, with gc_mode "freeze"/"disable": collect once, then no collector while ACTIVE."""
    if mode in ("freeze", "disable"):
        gc.collect()
        gc.freeze()  # what exists now is never scanned again
        gc.disable()  # no collection pauses while torque is enabled


def release_gc(mode: str) -> None:
    """At deactivate: the collector back on, if hold_gc held it off."""
    if mode in ("freeze", "disable"):
        gc.enable()
        gc.unfreeze()


class Heartbeat(threading.Thread):
    """`node`'s beat (`beat`: its STATUS, or a HEARTBEAT) every node.heartbeat_period s (read at
    each beat: a role may set it after construction), each followed by node.check_orphaned(),
    until `stop`. A daemon thread."""

    def __init__(self, node: Node):
        super().__init__(name=f"{node.name}-heartbeat", daemon=True)
        self.node = node
        self.stopped = threading.Event()
        self.beats = node.name in NODE_NAMES  # (a node of a run: it has a HEARTBEAT)
        self.said: tuple[Any, ...] | None = None  # what the last full STATUS of a beat said
        self.said_at = -math.inf  # when (CLOCK_MONOTONIC s)

    def run(self) -> None:
        node = self.node
        while not self.stopped.wait(node.heartbeat_period):
            try:
                self.beat()
            except Exception:  # a closed transport at shutdown ends the heartbeat
                return
            node.check_orphaned()

    def beat(self) -> None:
        """One beat. While the node is ACTIVE: a HEARTBEAT (the node, the plant's tick: 41
        bytes, no JSON to build here or to read in the supervisor, where 160 STATUS a second
        cost ~8 % of a core) — unless its state, its error or its status_extra() (but the tick)
        changed since the last full STATUS a beat sent, or FULL_STATUS_EVERY_S passed: then the
        full STATUS, with the counters. Otherwise the full STATUS every beat (before a run its
        peer count, which the start waits on, changes)."""
        node = self.node
        extra = dict(node.status_extra())
        if node.state is State.ACTIVE and self.beats:
            tick = extra.pop("tick", None)
            said, now = (node.state, node.last_error, extra), time.monotonic()
            if said == self.said and now - self.said_at < FULL_STATUS_EVERY_S:
                with node._status_lock:
                    node._seq += 1
                    payload = encode_heartbeat(node.name, node._seq, tick, time.monotonic_ns())
                node._status_pub.put(payload)
                return
            self.said, self.said_at = said, now
            if tick is not None:
                extra = {**extra, "tick": tick}
        node.publish_status(**extra)

    def stop(self, join: bool) -> None:
        """No beat after this one; with join, wait (at most 1 s) for the thread to end."""
        self.stopped.set()
        if join:
            self.join(timeout=1.0)


def transport_meta(transport: Transport) -> dict[str, Any]:
    """What the transport counted, for telemetry: a FaultyTransport's injections per link
    (fault_{link}_{stat}), a LinkRouter's CAN frame counters (can_{link}_{stat}) and its sends
    dropped on a full same-host inbox (mq_{link}_drops); {} for a plain transport."""
    meta: dict[str, Any] = {}
    fault_stats = getattr(transport, "fault_stats", None)
    if fault_stats is not None:
        for link, stats in fault_stats().items():
            meta.update({f"fault_{link}_{k}": v for k, v in stats.items()})
    can_stats = getattr(transport, "can_stats", None)
    if can_stats is not None:
        for link, stats in can_stats().items():
            meta.update({f"can_{link}_{k}": v for k, v in stats.items() if isinstance(v, int)})
    mq_stats = getattr(transport, "mq_stats", None)
    if mq_stats is not None:
        for link, stats in mq_stats().items():
            meta[f"mq_{link}_drops"] = int(sum(stats["drops"].values()))
    return meta


class RoleNode(Node):
    """A node of the run: it has the run's configuration, and sends its telemetry over the bus.

    Live view (runtime.live.enabled, `ddarm run --live`): the plant, the dynamics server and the
    joints have `live_pub` on `live/{node}` (unreliable: a live sample dropped under congestion
    is nothing lost, and the put never blocks the tick) and put one LIVE every `live_every`
    rows from their tick path; without --live `live_pub` is None and nothing is sent.

    Telemetry: at deactivate a role sends each of its files of the run (`send_telemetry`: the
    Recorder's arrays as .npz, TELEMETRY on `telemetry/{node}`, reliable) and its acknowledgement
    lists them ("telemetry": [file, ...]); the supervisor writes them into the run directory and
    waits for every file listed. No node writes to a file system: hosts need not share one.
    """

    def __init__(
        self,
        name: str,
        transport: Transport,
        sim: SimConfig,
        runtime: RuntimeConfig,
        keys: KeySpace | None = None,
    ):
        super().__init__(name, transport, keys)
        self.sim, self.runtime = sim, runtime
        self.deadlines = runtime.deadlines(sim.period)  # torque wait, apply deadline, budget (s)
        self.heartbeat_period = runtime.heartbeat().period
        self.telemetry_sent: list[str] = []
        self.telemetry_kept: dict[tuple[str, str], bytes] = {}  # (label, file) → TELEMETRY sent
        self._telemetry_pub = transport.publisher(self.keys.telemetry(name), reliable=True)
        # An orphan (its supervisor silent for ORPHAN_TIMEOUT) stops by itself: no host keeps
        # roles running when the launcher and the supervisor die.
        self.orphan_timeout = max(ORPHAN_MIN_S, ORPHAN_FACTOR * runtime.heartbeat().timeout)
        # CLOCK_MONOTONIC s of the supervisor's newest STATUS, or of this role's start: a role that
        # never heard its supervisor (killed before its first beat reached it) is an orphan too
        self.supervisor_seen = time.monotonic()
        transport.subscribe(self.keys.status("supervisor"), self._supervisor_alive)
        # realtime: after a message of the tick's critical path goes out, the CPU to the process
        # it (or an earlier one) woke, before this one's bookkeeping (RealtimeKnobs.yield_after_send)
        yields = runtime.clock == "realtime" and runtime.knobs.yield_after_send
        self.yield_cpu: Callable[[], None] = os.sched_yield if yields else _stay
        self.fifo_said = ""  # what the last tick_policy took effect as
        # The live view (--live): every live_every-th row goes out on live/{node}; off, nothing
        # is declared and the tick path pays one test of live_pub (bus.model.config.LiveConfig).
        self.live_every = runtime.live.every(sim.period)
        self.live_pub: Publisher | None = None
        if runtime.live.enabled and name != "supervisor":
            self.live_pub = transport.publisher(self.keys.live(name), reliable=False)

    #: SCHED_FIFO priority of this process's threads while ACTIVE, 0: none. The process shell
    #: sets it for the tick's nodes in realtime (deploy.roles: RealtimeKnobs.sched_fifo; never the
    #: supervisor, which does not tick); a node built inside another process (a test, a bench)
    #: keeps 0 and never changes that process's scheduling.
    fifo_priority = 0

    def tick_policy(self, active: bool) -> None:
        """SCHED_FIFO at fifo_priority for every thread of this process from activate, the normal
        scheduler again from deactivate (set_fifo). Not before: a role's start (imports, its
        model, the bus) and its telemetry would hold its pinned CPU for seconds at that priority
        and starve every thread there, heartbeats included (a trace of a run's start: 0.7 s)."""
        if self.fifo_priority:
            said = set_fifo(self.fifo_priority if active else 0)
            if said.startswith("not applied") and said != self.fifo_said:
                print(f"{self.name}: SCHED_FIFO {said}", file=sys.stderr, flush=True)
            self.fifo_said = said

    def _supervisor_alive(self, key: str, payload: bytes) -> None:
        self.supervisor_seen = time.monotonic()  # (no decode: any STATUS on its key will do)

    def check_orphaned(self) -> None:
        """From the heartbeat thread: the supervisor silent for orphan_timeout (since its last
        STATUS, or since this role started if none came) → on_orphaned() (the plant brakes the
        arm), then FINALIZED: the process ends."""
        if self.state == State.FINALIZED:
            return
        silence = time.monotonic() - self.supervisor_seen
        if silence <= self.orphan_timeout:
            return
        with self._lock:
            print(
                f"{self.name}: the supervisor has been silent for {silence:.1f} s: stopping (orphaned)",
                file=sys.stderr,
                flush=True,
            )
            self.counters["orphaned"] = 1
            try:
                self.on_orphaned()
            finally:
                self.state = State.FINALIZED
                self._wakeup.notify()
                if self._wake_inbox is not None:
                    self._wake_inbox()

    def on_orphaned(self) -> None:
        """What the role does before it stops on its own (default: nothing)."""

    def send_telemetry(self, label: str, file: str, rec: Recorder, **meta: Any) -> None:
        """Send `rec` (its arrays, plus `meta` as meta_* arrays) as .npz file `file` of run `label`."""
        data = rec.npz_bytes(**meta)
        payload = encode_telemetry(self.name, label, file, data, time.monotonic_ns())
        self.telemetry_kept = {k: v for k, v in self.telemetry_kept.items() if k[0] == label}
        self.telemetry_kept[(label, file)] = payload  # this run's, for resend_telemetry
        self._telemetry_pub.put(payload)
        self.telemetry_sent.append(file)

    def resend_telemetry(self, body: Control) -> None:
        """CONTROL resend_telemetry {"label", "files": [...]}: put those files again (the
        supervisor asks when an acknowledged file has not arrived: a starved host's link can
        lapse with a message in flight). Files not kept are ignored."""
        for file in body.files or ():
            payload = self.telemetry_kept.get((body.label or "", file))
            if payload is not None:
                self._telemetry_pub.put(payload)

    def ack_extra(self, command: str) -> dict[str, Any]:
        if command != "deactivate":
            return {}
        sent, self.telemetry_sent = self.telemetry_sent, []
        return {"telemetry": sent}


def _stay() -> None:
    """RoleNode.yield_cpu without yielding (lockstep, or the knob off)."""


#: The realtime warm start's bounds (plant_sim.warm_start names the start tick; the joints and
#: the dynamics server take it): named once WARM_ON_TIME ticks in a row were on time or
#: WARM_MAX_S after its first held sample, whichever comes first, for the tick WARM_LEAD_S (at
#: least WARM_LEAD_TICKS ticks) after the one that named it.
WARM_MAX_S = 2.0
WARM_LEAD_S = 0.05
WARM_LEAD_TICKS = 10


def warm_start_lead(period: float) -> int:
    """Ticks between the tick that names the start and the start tick, at `period` (s)."""
    return max(WARM_LEAD_TICKS, math.ceil(WARM_LEAD_S / period - 1e-9))


def latest_start_tick(period: float) -> int:
    """The latest wire tick the plant names as the start at `period` (s): named at the latest
    by tick ⌈WARM_MAX_S / T⌉, the lead after it. A node handling a warm-start sample of this
    tick or later without the name has missed it (joint_controllers.node: warm_start_unnamed)."""
    return math.ceil(WARM_MAX_S / period - 1e-9) + warm_start_lead(period)


def warm_start_tick(key: str, msg: Message, keys: KeySpace) -> int | None:
    """The trajectory's start tick s if `msg` is the plant's message on `keys.start` naming it
    (the realtime warm start, plant_sim.node: wire tick s is row 0 of every record), else None."""
    if not isinstance(msg, StatusMsg) or key != keys.start:
        return None  # (the type first: this runs on every tick message of a joint)
    warm = msg.status.warm_start
    return None if warm is None else warm.start_tick


#: writes a Recorder keeps (`Recorder.keep`) before they go into its arrays at once
ROW_BATCH = 128


class Recorder:
    """Per-tick telemetry, allocated in configure, filled in the loop, saved at deactivate.

    fields: name -> trailing shape (() for a scalar per tick, (6,) per joint); dtype float64
    unless the name ends with "_ns" (int64). Unfilled entries stay NaN (floats) or -1 (ints).

    The tick path keeps its writes (`keep`: one tuple a row) and every ROW_BATCH of them go into
    the arrays together (`flush`, one numpy write per column): a numpy write of one value costs
    ~2 µs on the cold caches a tick finds, a column of a batch about as much. Reading the record
    (rec[name], npz_bytes) flushes first: it holds every write made (a write through rec[name]
    after those kept wins; a row's field is kept once a batch). A role whose rows are whole can
    write them straight into one table instead (joint_controllers.records, plant_sim.records).
    """

    def __init__(self, n_ticks: int, fields: dict[str, tuple[int, ...]]):
        self.n = n_ticks
        self.arrays = {
            name: np.full(
                (n_ticks, *shape),
                -1 if name.endswith("_ns") else np.nan,
                dtype=np.int64 if name.endswith("_ns") else np.float64,
            )
            for name, shape in fields.items()
        }
        self._kept: dict[tuple[str, ...], list[tuple[Any, ...]]] = {}
        self._n_kept = 0

    def keep(self, columns: tuple[str, ...], row: tuple[Any, ...]) -> None:
        """Row row[0]'s values row[1:] of `columns` (field names, in that order; a (6,) field's
        value a sequence of 6), kept until the next flush (each row once per batch)."""
        rows = self._kept.get(columns)
        if rows is None:
            rows = self._kept[columns] = []
        rows.append(row)
        self._n_kept += 1
        if self._n_kept >= ROW_BATCH:
            self.flush()

    def flush(self) -> None:
        """The kept writes into the arrays: per set of columns, one numpy write per column."""
        for columns, rows in self._kept.items():
            if rows:
                ks, *values = zip(*rows, strict=True)
                at = np.asarray(ks)
                for name, column in zip(columns, values, strict=True):
                    self.arrays[name][at] = column
                rows.clear()
        self._n_kept = 0

    def __getitem__(self, name: str) -> np.ndarray:
        if self._n_kept:
            self.flush()
        return self.arrays[name]

    def npz_bytes(self, **meta: Any) -> bytes:
        """The arrays and `meta` (as meta_<name> arrays) as the bytes of an .npz file."""
        import io

        self.flush()
        arrays: dict[str, Any] = {**self.arrays, **{f"meta_{k}": np.asarray(v) for k, v in meta.items()}}
        out = io.BytesIO()
        np.savez(out, **arrays)
        return out.getvalue()


def field_code(name: str) -> str:
    """A record field's struct code: "q" (int64) for a *_ns field, else "d" (float64), as the
    Recorder allocates them."""
    return "q" if name.endswith("_ns") else "d"


class TableRecorder(Recorder):
    """A Recorder whose fields are one numpy table, a row's fields side by side in `order`
    (default: the fields'), its `arrays` the table's columns (views: rec[name] reads and writes
    the table). A role writes fields that sit together in a row with one struct.pack_into
    (`packer`), straight into their place: no kept tuple, no flush (keep still works)."""

    def __init__(self, n_ticks: int, fields: dict[str, tuple[int, ...]], order: tuple[str, ...] = ()):
        super().__init__(n_ticks, {})
        self.order = order or tuple(fields)
        kinds = {f: np.int64 if f.endswith("_ns") else np.float64 for f in self.order}
        self.table = np.empty(n_ticks, np.dtype([(f, kinds[f], fields[f]) for f in self.order]))
        for f in self.order:
            self.table[f] = -1 if f.endswith("_ns") else np.nan  # unfilled
        self.arrays = {f: self.table[f] for f in self.order}
        self.buffer = self.table.view(np.uint8).data  # (struct.pack_into's: the rows' bytes)
        self.itemsize = self.table.dtype.itemsize

    def packer(self, names: tuple[str, ...]) -> tuple[struct.Struct, int]:
        """The struct of the fields `names`, consecutive in a row, and their byte offset in it."""
        at = self.order.index(names[0])
        if self.order[at : at + len(names)] != names:
            raise ValueError(f"{names} are not consecutive in the table's order {self.order}")
        offset = sum(self.table.dtype[f].itemsize for f in self.order[:at])  # (packed: no padding)
        dtype = self.table.dtype
        kinds = "".join(field_code(f) * int(np.prod(dtype[f].shape)) for f in names)
        return struct.Struct("<" + kinds), offset
