"""A joint controller board as a process (one of six): the TMS-320's role behind the bus.

Inputs:  SAMPLE on ddarm/wiring/sample            encoder readings of tick k (all six)
         TORQUE on ddarm/fieldbus/torque         the dynamics server's τ(k), all joints (CT, RCT)
         SEGMENT on ddarm/fieldbus/segment/{j}   this joint's trajectory, sent ahead of time
Outputs: JOINT_STATE on ddarm/fieldbus/state/{j} (q, v̂, u of tick k; CT and RCT only)
         COMMAND on ddarm/wiring/command/{j}     the torque for its amplifier, N·m
         LIVE on ddarm/live/joint{j}             with --live only: every 10·N-th row, after its
                                                 command (q, q_d, v̂, τ, flags, hops, misses)

Per sample k: Kalman update and u (JointController.update). IJC: command τ = J u at once.
CT/RCT: send (q, v̂, u) to the dynamics server and wait for τ(k) until `torque_wait` after the
sample (wall time in realtime; simulated time, on the messages' sim_time, in lockstep). If τ(k)
is not there by then the joint applies its declared fallback, the IJC torque J u, flags the
command FLAG_FALLBACK and counts a deadline miss; a τ(k) arriving later is counted late and
dropped. Every torque is clamped to the joint's limit before it leaves.

The warm start (realtime, plant_sim.node): until the plant names the start tick s (on `start`),
and for wire ticks below s, a sample is a warm-start tick: the arm is held at q(0) and the joint
runs the same loop on a position hold there (JointController.hold: the filter steps, q_d = q(0),
v_d = a_d = 0), sends its state and command with the sample's wire tick, falls back at the
deadline as always, and records and counts nothing but `warm_start_samples` and
`warm_start_misses`. Wire tick K ≥ s is row K − s of the records (the trajectory's tick). A start
tick named after the joint has handled its sample (too late to start on it) is a fault
("warm_start_late") and stops the arm safely.

Warm-up of the misses-in-a-row stop (realtime only): a cold start (first calls, page faults,
links warming) can miss many torques in a row although nothing is wrong. So the row counts only
once the joint is warm: WARM_ON_TIME torques in a row on time, or WARM_MAX_S after its first
sample, whichever comes first. Misses before that are deadline misses as always (fallback,
counted) and also `warmup_misses`; they do not add to the row. Lockstep is warm from tick 0.
Nor do the misses of a host stall add to it (`stall_misses`): the joint woke a period past its
deadline, or the plant published the tick's sample (or the next) overdue, catching up after its
own host stalled (every process of the host frozen for tens of ms, then a burst of samples).

This module is the process shell; its pure parts, each without transport: the algorithm
(joint_controllers.controller), the rows it records (.records), the trajectory as it arrives
(.trajectory), the warm start's bookkeeping (.warm_start) and the misses' (.misses).
"""

from __future__ import annotations

import math
import time
from typing import Any

from bus.model.config import RuntimeConfig, Scheme, SimConfig
from bus.node import RoleNode, State, warm_start_tick
from bus.transports.transport import Transport
from bus.wire.control_plane import Control
from bus.wire.messages import (
    FLAG_FALLBACK,
    FLAG_SATURATED,
    JOINT_LIVE_DECIMATION,
    KeySpace,
    LostMsg,
    Message,
    MessageType,
    SampleMsg,
    SegmentMsg,
    TorqueMsg,
    encode_command,
    encode_joint_state,
)
from joint_controllers.controller import JointController
from joint_controllers.misses import MissRow, PlantSchedule
from joint_controllers.records import JointRecorder
from joint_controllers.trajectory import TrajectorySegments
from joint_controllers.warm_start import WarmStart

#: what a joint counts (besides bus.node's drops), zeroed at each configure
JOINT_COUNTERS = (
    "deadline_misses",
    "late_torques",
    "samples",
    "stray",
    "lost_samples",
    "stall_misses",
    "stale_samples",
    "bad_torques",
    "warmup_misses",
    "warm_start_samples",
    "warm_start_misses",
)


class JointNode(RoleNode):
    """Joint `joint` (0-based) as a bus node."""

    def __init__(
        self,
        joint: int,
        transport: Transport,
        sim: SimConfig,
        runtime: RuntimeConfig,
        keys: KeySpace | None = None,
    ):
        super().__init__(f"joint{joint + 1}", transport, sim, runtime, keys)
        self.joint = joint
        self.joint_live_every = JOINT_LIVE_DECIMATION * self.live_every  # (bus.wire.messages: LIVE)
        self.state_pub = transport.publisher(self.keys.joint_state(joint))
        self.command_pub = transport.publisher(self.keys.command(joint))
        for key in (self.keys.sample, self.keys.torque, self.keys.segment(joint), self.keys.start):
            self.listen(key)  # (start: the warm start's start tick, realtime)
        self.trajectory = TrajectorySegments(joint)  # this joint's segments, before activate
        self.controller: JointController | None = None
        self.rec: JointRecorder | None = None
        self.counters.update(dict.fromkeys(JOINT_COUNTERS, 0))
        self._new_run()

    def _new_run(self) -> None:
        """The per-run state of the tick, as before a run's first sample."""
        lockstep = self.runtime.clock == "lockstep"
        self.warm_start = WarmStart(lockstep)  # where row 0 is on the wire; warm-start ticks
        self.misses = MissRow(warm=lockstep)  # the misses-in-a-row stop's count and warm-up
        self.schedule = PlantSchedule(self.runtime.overrun_threshold, self.sim.period)  # realtime
        self.pending: tuple[int, float, float, int] | None = None  # k, sample_time, sim_time, deadline_ns
        self.pending_overdue = False  # the pending tick's sample came out late (catch-up)
        self.last_k = -1  # the newest row whose sample was handled
        self.fault: dict[str, Any] | None = None

    def on_configure(self, body: Control) -> None:
        assert body.label and body.scheme and body.n_ticks and body.q0 and body.segments  # (CONTROL_NEEDS)
        self.run_label = body.label
        self.scheme = Scheme.parse(body.scheme)
        self.n_ticks = body.n_ticks
        self.q0 = body.q0[self.joint]
        self.trajectory = TrajectorySegments(self.joint, body.segments[self.joint])
        self.controller = None
        self.rec = JointRecorder(self.n_ticks)
        self.counters.update(dict.fromkeys(self.counters, 0))  # all of them, bus.node's too
        self._new_run()

    def on_activate(self, body: Control) -> None:
        table = self.trajectory.table()  # (a missing segment refuses activate)
        self.controller = JointController(self.joint, self.scheme, self.sim, table, self.q0)

    def on_deactivate(self, body: Control) -> None:
        if self.rec is not None:
            self.send_telemetry(self.run_label, f"{self.name}.npz", self.rec, **self.activity_meta())
        self.end_of_activity()
        self.controller = None
        self.pending = None
        self.warm_start.pending = None  # its deadline must not fire once the controller is gone

    def status_extra(self) -> dict[str, Any]:
        extra = self.trajectory.status()
        if self.fault is not None:
            extra["fault"] = self.fault
        return extra

    def _raise_fault(self, kind: str, k: int, **detail: Any) -> None:
        """Ask the supervisor for a safe stop (once per run): a STATUS with "fault" at once."""
        if self.fault is None:
            self.fault = {"kind": kind, "joint": self.joint + 1, "tick": k, **detail}
            self.publish_status(**self.status_extra())

    # -- the tick ------------------------------------------------------------------------------

    def on_message(self, key: str, msg: Message, recv_ns: int) -> None:
        if isinstance(msg, SegmentMsg):
            if self.state == State.INACTIVE and self.trajectory.add(msg):  # complete: say so at once
                self.publish_status(**self.status_extra())
            return
        if self.state != State.ACTIVE or self.controller is None or self.rec is None:
            return
        start = warm_start_tick(key, msg, self.keys)
        if start is not None:
            late = self.warm_start.name_start(start)
            if late is not None:
                self._raise_fault("warm_start_late", 0, start_tick=start, handled_tick=late)
        elif isinstance(msg, SampleMsg):
            self._on_sample(msg, recv_ns)
        elif isinstance(msg, TorqueMsg):
            self._on_torque(msg, recv_ns)
        elif isinstance(msg, LostMsg):
            self._on_lost(msg, recv_ns)

    def _on_lost(self, msg: LostMsg, recv_ns: int) -> None:
        """Lockstep fault injection: a lost sample is run on the filter's prediction; a lost τ(k)
        is a deadline miss (the fallback, at the deadline's simulated time)."""
        h = msg.header
        if msg.lost_type == MessageType.SAMPLE:
            self.counters["lost_samples"] += 1
            nan = (math.nan,) * 6
            self._on_sample(SampleMsg(h, (0,) * 6, nan, nan), recv_ns)
        elif msg.lost_type == MessageType.TORQUE and self.pending is not None and self.pending[0] == h.k:
            self._fallback()

    def _on_sample(self, msg: SampleMsg, recv_ns: int) -> None:
        h = msg.header
        overdue = self.runtime.clock == "realtime" and self.schedule.overdue(h.send_ns, h.sample_time)
        base = self.warm_start.base
        if base is None or h.k < base:
            self._warm_sample(msg, recv_ns)
            return
        k = h.k - base
        if not 0 <= k < self.n_ticks or self.controller is None or self.rec is None:
            self.counters["stray"] += 1
            return
        if k <= self.last_k:  # a tick handled already (replayed or duplicated): never twice
            self.counters["stale_samples"] += 1
            return
        self.last_k = k
        if self.pending is not None:  # the previous tick never got its torque: fall back now
            self._fallback(host_stalled=self.pending_overdue or overdue)
        self.pending_overdue = overdue
        self.counters["samples"] += 1
        self.misses.sampled(recv_ns)
        j = self.joint
        v_meas = None if math.isnan(msg.v_meas[j]) else msg.v_meas[j]
        st = self.controller.update(k, msg.q_meas[j], v_meas)
        if abs(st.q_d - st.q) > self.runtime.tracking_error_limit:
            self._raise_fault("tracking_error", k, error=round(abs(st.q_d - st.q), 6))
        self.rec.sample(k, st, recv_ns, h.send_ns)
        if not self.scheme.uses_dynamics_server:
            self._command(h.k, h.sample_time, h.sim_time, st.tau_ijc, 0, k)
            return
        sim_time, now = h.sim_time + self.runtime.latency("state"), time.monotonic_ns()
        self.state_pub.put(encode_joint_state(j, h.k, h.sample_time, sim_time, now, st.q, st.v_hat, st.u))
        self.pending = (k, h.sample_time, h.sim_time, recv_ns + round(self.deadlines.torque_wait * 1e9))

    def _on_torque(self, msg: TorqueMsg, recv_ns: int) -> None:
        ws, wp = self.warm_start, self.warm_start.pending
        if wp is not None and msg.header.k == wp[0]:  # a warm-start tick's τ
            ws.pending = None
            tau = msg.tau[self.joint]
            self._command(wp[0], wp[1], msg.header.sim_time, tau if math.isfinite(tau) else wp[4], 0)
            return
        if ws.base is None or msg.header.k < ws.base:
            return  # a warm-start tick's τ after its deadline
        k = msg.header.k - ws.base
        if self.pending is None or self.pending[0] != k:
            self.counters["late_torques"] += 1
            if self.rec is not None and 0 <= k < self.n_ticks:
                self.rec["late_torque"][k] = 1.0
            return
        _, sample_time, _, _ = self.pending
        assert self.rec is not None
        self.rec.torque(k, recv_ns, msg.header.send_ns)
        deadline_sim = sample_time + self.deadlines.torque_wait
        if self.runtime.clock == "lockstep" and msg.header.sim_time > deadline_sim + 1e-12:
            self.rec["late_torque"][k] = 1.0
            self._fallback()
            return
        tau = msg.tau[self.joint]
        if not math.isfinite(tau):  # a corrupt τ: never to the amplifier; the fallback instead
            self.counters["bad_torques"] += 1
            self._fallback()
            return
        self.pending = None
        self.misses.on_time()
        self._command(msg.header.k, sample_time, msg.header.sim_time, tau, 0, k)

    def _fallback(self, host_stalled: bool = False) -> None:
        """No τ(k) by the deadline: apply the declared fallback τ = J u (IJC), counted. A row of
        max_consecutive_misses asks for a safe stop; a miss while cold, or because a host stalled
        (host_stalled: the joint woke a period past its deadline, or the sample of the tick or
        the next came out overdue: PlantSchedule), is counted apart, not in the row (MissRow)."""
        base = self.warm_start.base
        assert self.pending is not None and self.rec is not None and base is not None
        k, sample_time, sample_sim_time, _ = self.pending
        self.pending = None
        self.counters["deadline_misses"] += 1
        apart = self.misses.miss(time.monotonic_ns(), host_stalled)
        if apart is not None:
            self.counters[apart] += 1
        elif self.misses.consecutive >= self.runtime.max_consecutive_misses:
            self._raise_fault("deadline_misses", k, consecutive=self.misses.consecutive)
        at = max(sample_sim_time, sample_time + self.deadlines.torque_wait)  # the deadline's sim time
        self._command(k + base, sample_time, at, float(self.rec["tau_ijc"][k]), FLAG_FALLBACK, k)

    def _command(
        self, wire_k: int, sample_time: float, sim_time: float, tau: float, flags: int, k: int | None = None
    ) -> None:
        """COMMAND τ (clamped to the limit) for wire tick wire_k. Of row k (wire tick k + base):
        recorded, then LIVE of the row if due; k None (a warm-start tick): nothing recorded."""
        assert self.controller is not None and self.rec is not None
        tau, saturated = self.controller.torque_command(tau)  # τ from here on: the one sent
        if saturated:
            flags |= FLAG_SATURATED
        now = time.monotonic_ns()
        sim_time += self.runtime.latency("command")
        self.command_pub.put(encode_command(self.joint, wire_k, sample_time, sim_time, now, tau, flags))
        if k is None:
            return
        fallback = bool(flags & FLAG_FALLBACK)
        self.rec.command(k, tau, fallback, saturated, now)
        if self.live_pub is not None and k % self.joint_live_every == 0:  # after the command: off its path
            misses = self.counters["deadline_misses"]
            live = self.rec.live(self.joint, k, sample_time, time.monotonic_ns(), saturated, fallback, misses)
            self.live_pub.put(live)

    def _warm_sample(self, msg: SampleMsg, recv_ns: int) -> None:
        """A warm-start sample (module docstring): the loop on a position hold at q(0), with the
        sample's wire tick; nothing recorded."""
        assert self.controller is not None
        h = msg.header
        if not self.warm_start.take(h.k):  # handled already
            self.counters["stale_samples"] += 1
            return
        if self.warm_start.pending is not None:  # the previous warm tick's τ never came
            self._warm_fallback()
        self.counters["warm_start_samples"] += 1
        j = self.joint
        st = self.controller.hold(msg.q_meas[j], None if math.isnan(msg.v_meas[j]) else msg.v_meas[j])
        if not self.scheme.uses_dynamics_server:
            self._command(h.k, h.sample_time, h.sim_time, st.tau_ijc, 0)
            return
        now = time.monotonic_ns()
        self.state_pub.put(encode_joint_state(j, h.k, h.sample_time, h.sim_time, now, st.q, st.v_hat, st.u))
        deadline = recv_ns + round(self.deadlines.torque_wait * 1e9)
        self.warm_start.pending = (h.k, h.sample_time, h.sim_time, deadline, st.tau_ijc)

    def _warm_fallback(self) -> None:
        assert self.warm_start.pending is not None
        k, sample_time, sim_time, _, tau_ijc = self.warm_start.pending
        self.warm_start.pending = None
        self.counters["warm_start_misses"] += 1
        self._command(k, sample_time, sim_time + self.deadlines.torque_wait, tau_ijc, FLAG_FALLBACK)

    def next_timeout(self) -> float:
        if self.runtime.clock != "realtime":
            return 0.05
        pending = self.pending or self.warm_start.pending  # (the row's tick first)
        return 0.05 if pending is None else (pending[3] - time.monotonic_ns()) / 1e9

    def on_timeout(self) -> None:
        now = time.monotonic_ns()
        if self.state != State.ACTIVE or self.controller is None or self.runtime.clock != "realtime":
            return
        if self.warm_start.pending is not None and now >= self.warm_start.pending[3]:
            self._warm_fallback()
        if self.pending is not None and now >= self.pending[3]:
            stalled = now - self.pending[3] > self.sim.period * 1e9  # this host stalled us
            self._fallback(host_stalled=stalled or self.pending_overdue)
