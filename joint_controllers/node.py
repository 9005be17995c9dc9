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
"""

from __future__ import annotations

import math
import time
from typing import Any

from bus.model.config import RuntimeConfig, Scheme, SimConfig
from bus.model.segments import Segment, SegmentTable
from bus.node import Recorder, RoleNode, State, warm_start_tick
from bus.transports.transport import Transport
from bus.wire.control_plane import Control
from bus.wire.messages import (
    FLAG_FALLBACK,
    FLAG_SATURATED,
    JOINT_LIVE_DECIMATION,
    KeySpace,
    Lost,
    Message,
    MessageType,
    Sample,
    SegmentMsg,
    Torque,
    encode_command,
    encode_joint_state,
    encode_live_joint,
    hop_latency_ns,
)
from joint_controllers.controller import JointController

JOINT_FIELDS: dict[str, tuple[int, ...]] = {
    "q": (),
    "q_hat": (),
    "v_hat": (),
    "q_d": (),
    "v_d": (),
    "a_d": (),
    "u": (),
    "tau_ijc": (),
    "tau": (),
    "fallback": (),
    "saturated": (),
    "late_torque": (),
    "sample_recv_ns": (),
    "sample_latency_ns": (),
    "torque_recv_ns": (),
    "torque_latency_ns": (),
    "command_sent_ns": (),
}


#: Realtime: the misses-in-a-row stop counts once this many torques in a row were on time ...
WARM_ON_TIME = 50
#: ... or this long after the joint's first sample of the run, s.
WARM_MAX_S = 2.0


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
        self.listen(self.keys.sample)
        self.listen(self.keys.torque)
        self.listen(self.keys.segment(joint))
        self.listen(self.keys.start)  # the warm start's start tick (realtime)
        self.base: int | None = 0  # wire tick of row 0; None: in the warm start, not named yet
        self.last_warm_k: int | None = None  # newest warm-start sample handled (wire tick)
        # a warm-start tick waiting for τ: (wire k, sample_time, sim_time, deadline_ns, τ_ijc)
        self.warm_pending: tuple[int, float, float, int, float] | None = None
        self.segments: dict[int, Segment] = {}
        self.expected_segments = -1
        self.controller: JointController | None = None
        self.rec: Recorder | None = None
        self.pending: tuple[int, float, float, int] | None = (
            None  # k, sample_time, sample sim_time, deadline_ns
        )
        self.pending_overdue = False  # the pending tick's sample came out late (catch-up)
        self.last_k = -1  # the newest row whose sample was handled
        self.plant_t0_ns: int | None = None  # the plant's schedule: wire tick K due at t0 + K·T
        self.counters.update(
            deadline_misses=0,
            late_torques=0,
            samples=0,
            stray=0,
            lost_samples=0,
            stall_misses=0,
            stale_samples=0,
            bad_torques=0,
            warmup_misses=0,
            warm_start_samples=0,
            warm_start_misses=0,
        )
        self.consecutive_misses = 0
        self.on_time_in_a_row = 0
        self.first_sample_ns: int | None = None
        self.warm = runtime.clock == "lockstep"
        self.fault: dict[str, Any] | None = None

    def on_configure(self, body: Control) -> None:
        assert body.label and body.scheme and body.n_ticks and body.q0 and body.segments  # (CONTROL_NEEDS)
        self.run_label = body.label
        self.scheme = Scheme.parse(body.scheme)
        self.n_ticks = body.n_ticks
        self.q0 = body.q0[self.joint]
        self.expected_segments = body.segments[self.joint]
        self.segments = {}
        self.controller = None
        self.pending = None
        self.rec = Recorder(self.n_ticks, JOINT_FIELDS)
        for c in self.counters:
            self.counters[c] = 0
        self.consecutive_misses = 0
        self.on_time_in_a_row = 0
        self.first_sample_ns = None
        self.warm = self.runtime.clock == "lockstep"
        self.fault = None
        self.base = 0 if self.runtime.clock == "lockstep" else None
        self.last_warm_k = None
        self.warm_pending = None
        self.pending_overdue = False
        self.plant_t0_ns = None
        self.last_k = -1

    def on_activate(self, body: Control) -> None:
        if len(self.segments) != self.expected_segments:
            raise RuntimeError(f"has {len(self.segments)} of {self.expected_segments} trajectory segments")
        table = SegmentTable([self.segments[i] for i in sorted(self.segments)])
        self.controller = JointController(self.joint, self.scheme, self.sim, table, self.q0)

    def on_deactivate(self, body: Control) -> None:
        if self.rec is not None:
            self.send_telemetry(self.run_label, f"{self.name}.npz", self.rec, **self.activity_meta())
        self.end_of_activity()
        self.controller = None
        self.pending = None
        self.warm_pending = None  # its deadline must not fire once the controller is gone

    def status_extra(self) -> dict[str, Any]:
        extra: dict[str, Any] = {"segments": len(self.segments), "expected_segments": self.expected_segments}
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
            if self.state == State.INACTIVE and msg.segment.joint == self.joint:
                self.segments[msg.index] = msg.segment
                if len(self.segments) == self.expected_segments:
                    self.publish_status(**self.status_extra())
            return
        if self.state != State.ACTIVE or self.controller is None or self.rec is None:
            return
        start = warm_start_tick(key, msg, self.keys)
        if start is not None:
            self._start_at(start)
        elif isinstance(msg, Sample):
            self._on_sample(msg, recv_ns)
        elif isinstance(msg, Torque):
            self._on_torque(msg, recv_ns)
        elif isinstance(msg, Lost):
            self._on_lost(msg, recv_ns)

    def _on_lost(self, msg: Lost, recv_ns: int) -> None:
        """Lockstep fault injection: a lost sample is run on the filter's prediction; a lost τ(k)
        is a deadline miss (the fallback, at the deadline's simulated time)."""
        h = msg.header
        if msg.lost_type == MessageType.SAMPLE:
            self.counters["lost_samples"] += 1
            nan = (math.nan,) * 6
            self._on_sample(Sample(h, (0,) * 6, nan, nan), recv_ns)
        elif msg.lost_type == MessageType.TORQUE and self.pending is not None and self.pending[0] == h.k:
            self._fallback()

    def _start_at(self, start: int) -> None:
        """The plant named the trajectory's start tick (its STATUS): wire tick `start` is row 0."""
        if self.base is not None:
            return
        self.base = start
        if self.last_warm_k is not None and self.last_warm_k >= start:
            self._raise_fault("warm_start_late", 0, start_tick=start, handled_tick=self.last_warm_k)

    def _overdue(self, msg: Sample) -> bool:
        """Realtime: the plant published this sample late, catching up after a stall of its own
        host (sent more than overrun_threshold · T after its due time t0 + K·T, t0 being the
        earliest send − K·T seen). The ticks around such a stall miss their torques for a reason
        that is the host's, not the links' or the dynamics server's: their misses are counted
        apart (stall_misses), as the plant's amplifier watchdog does not count such ticks."""
        if self.runtime.clock != "realtime":
            return False
        t0 = msg.header.send_ns - round(msg.header.sample_time * 1e9)
        if self.plant_t0_ns is None or t0 < self.plant_t0_ns:
            self.plant_t0_ns = t0
        return t0 - self.plant_t0_ns > self.runtime.overrun_threshold * self.sim.period * 1e9

    def _on_sample(self, msg: Sample, recv_ns: int) -> None:
        overdue = self._overdue(msg)
        if self.base is None or msg.header.k < self.base:
            self._warm_sample(msg, recv_ns)
            return
        k = msg.header.k - self.base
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
        if self.first_sample_ns is None:
            self.first_sample_ns = recv_ns
        j = self.joint
        v_meas = None if math.isnan(msg.v_meas[j]) else msg.v_meas[j]
        st = self.controller.update(k, msg.q_meas[j], v_meas)
        if abs(st.q_d - st.q) > self.runtime.tracking_error_limit:
            self._raise_fault("tracking_error", k, error=round(abs(st.q_d - st.q), 6))
        rec = self.rec
        rec["q"][k], rec["q_hat"][k], rec["v_hat"][k] = st.q, st.q_hat, st.v_hat
        rec["q_d"][k], rec["v_d"][k], rec["a_d"][k], rec["u"][k] = st.q_d, st.v_d, st.a_d, st.u
        rec["tau_ijc"][k] = st.tau_ijc
        rec["sample_recv_ns"][k] = recv_ns
        rec["sample_latency_ns"][k] = hop_latency_ns(recv_ns, msg.header.send_ns)
        h = msg.header
        if not self.scheme.uses_dynamics_server:
            self._command(k, h.sample_time, h.sim_time, st.tau_ijc, 0)
            return
        sim_time = h.sim_time + self.runtime.latency("state")
        self.state_pub.put(
            encode_joint_state(
                self.joint, h.k, h.sample_time, sim_time, time.monotonic_ns(), st.q, st.v_hat, st.u
            )
        )
        self.pending = (k, h.sample_time, h.sim_time, recv_ns + round(self.deadlines.torque_wait * 1e9))

    def _on_torque(self, msg: Torque, recv_ns: int) -> None:
        wp = self.warm_pending
        if wp is not None and msg.header.k == wp[0]:  # a warm-start tick's τ
            self.warm_pending = None
            tau = msg.tau[self.joint]
            self._send_command(wp[0], wp[1], msg.header.sim_time, tau if math.isfinite(tau) else wp[4], 0)
            return
        if self.base is None or msg.header.k < self.base:
            return  # a warm-start tick's τ after its deadline
        k = msg.header.k - self.base
        if self.pending is None or self.pending[0] != k:
            self.counters["late_torques"] += 1
            if self.rec is not None and 0 <= k < self.n_ticks:
                self.rec["late_torque"][k] = 1.0
            return
        _, sample_time, _, _ = self.pending
        assert self.rec is not None
        self.rec["torque_recv_ns"][k] = recv_ns
        self.rec["torque_latency_ns"][k] = hop_latency_ns(recv_ns, msg.header.send_ns)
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
        self.consecutive_misses = 0
        self.on_time_in_a_row += 1
        if self.on_time_in_a_row >= WARM_ON_TIME:
            self.warm = True
        self._command(k, sample_time, msg.header.sim_time, tau, 0)

    def _fallback(self, host_stalled: bool = False) -> None:
        """No τ(k) by the deadline: apply the declared fallback τ = J u (IJC), counted. N misses
        in a row (max_consecutive_misses) ask for a safe stop; a miss because a host stalled
        (host_stalled: the joint woke a period or more past its deadline, or the sample of the
        tick, or the next, came out overdue: `_overdue`) is counted apart and does not add to
        the row; nor does a miss before the joint is warm (module docstring)."""
        assert self.pending is not None and self.rec is not None
        k, sample_time, sample_sim_time, _ = self.pending
        self.pending = None
        self.counters["deadline_misses"] += 1
        self.on_time_in_a_row = 0
        if not self.warm and self.first_sample_ns is not None:
            self.warm = time.monotonic_ns() - self.first_sample_ns >= WARM_MAX_S * 1e9
        if host_stalled:
            self.counters["stall_misses"] += 1
        elif not self.warm:
            self.counters["warmup_misses"] += 1
        else:
            self.consecutive_misses += 1
            if self.consecutive_misses >= self.runtime.max_consecutive_misses:
                self._raise_fault("deadline_misses", k, consecutive=self.consecutive_misses)
        self._command(
            k,
            sample_time,
            max(sample_sim_time, sample_time + self.deadlines.torque_wait),
            float(self.rec["tau_ijc"][k]),
            FLAG_FALLBACK,
        )

    def _send_command(
        self, wire_k: int, sample_time: float, sim_time: float, tau: float, flags: int
    ) -> tuple[float, bool, int]:
        """COMMAND τ (clamped to the limit) for wire tick wire_k: (τ sent, saturated, send ns)."""
        assert self.controller is not None
        tau_applied, saturated = self.controller.torque_command(tau)
        if saturated:
            flags |= FLAG_SATURATED
        now = time.monotonic_ns()
        self.command_pub.put(
            encode_command(
                self.joint,
                wire_k,
                sample_time,
                sim_time + self.runtime.latency("command"),
                now,
                tau_applied,
                flags,
            )
        )
        return tau_applied, saturated, now

    def _command(self, k: int, sample_time: float, sim_time: float, tau: float, flags: int) -> None:
        """COMMAND for row k (wire tick k + base), recorded."""
        assert self.rec is not None and self.base is not None
        tau_applied, saturated, now = self._send_command(k + self.base, sample_time, sim_time, tau, flags)
        rec = self.rec
        rec["tau"][k] = tau_applied
        rec["fallback"][k] = 1.0 if flags & FLAG_FALLBACK else 0.0
        rec["saturated"][k] = 1.0 if saturated else 0.0
        rec["command_sent_ns"][k] = now
        if self.live_pub is not None and k % self.joint_live_every == 0:  # after the command: off its path
            self._publish_live(k, sample_time, saturated, bool(flags & FLAG_FALLBACK))

    def _publish_live(self, k: int, sample_time: float, saturated: bool, fallback: bool) -> None:
        """LIVE of row k (the live view, bus.wire.messages): its q, q_d, v̂, the τ sent, its flags,
        the sample and torque hops it measured, its deadline misses so far."""
        assert self.rec is not None and self.live_pub is not None
        rec = self.rec
        self.live_pub.put(
            encode_live_joint(
                self.joint,
                k,
                sample_time,
                time.monotonic_ns(),
                float(rec["q"][k]),
                float(rec["q_d"][k]),
                float(rec["v_hat"][k]),
                float(rec["tau"][k]),
                int(rec["sample_latency_ns"][k]),
                int(rec["torque_latency_ns"][k]),
                saturated,
                fallback,
                self.counters["deadline_misses"],
            )
        )

    def _warm_sample(self, msg: Sample, recv_ns: int) -> None:
        """A warm-start sample (module docstring): the loop on a position hold at q(0), with the
        sample's wire tick; nothing recorded."""
        assert self.controller is not None
        h = msg.header
        if self.last_warm_k is not None and h.k <= self.last_warm_k:  # handled already
            self.counters["stale_samples"] += 1
            return
        if self.warm_pending is not None:  # the previous warm tick's τ never came
            self._warm_fallback()
        self.counters["warm_start_samples"] += 1
        self.last_warm_k = h.k
        j = self.joint
        st = self.controller.hold(msg.q_meas[j], None if math.isnan(msg.v_meas[j]) else msg.v_meas[j])
        if not self.scheme.uses_dynamics_server:
            self._send_command(h.k, h.sample_time, h.sim_time, st.tau_ijc, 0)
            return
        self.state_pub.put(
            encode_joint_state(j, h.k, h.sample_time, h.sim_time, time.monotonic_ns(), st.q, st.v_hat, st.u)
        )
        deadline = recv_ns + round(self.deadlines.torque_wait * 1e9)
        self.warm_pending = (h.k, h.sample_time, h.sim_time, deadline, st.tau_ijc)

    def _warm_fallback(self) -> None:
        assert self.warm_pending is not None
        k, sample_time, sim_time, _, tau_ijc = self.warm_pending
        self.warm_pending = None
        self.counters["warm_start_misses"] += 1
        self._send_command(k, sample_time, sim_time + self.deadlines.torque_wait, tau_ijc, FLAG_FALLBACK)

    def next_timeout(self) -> float:
        if self.runtime.clock != "realtime":
            return 0.05
        if self.pending is not None:
            return (self.pending[3] - time.monotonic_ns()) / 1e9
        if self.warm_pending is not None:
            return (self.warm_pending[3] - time.monotonic_ns()) / 1e9
        return 0.05

    def on_timeout(self) -> None:
        now = time.monotonic_ns()
        if self.state != State.ACTIVE or self.controller is None:
            return
        if self.warm_pending is not None and self.runtime.clock == "realtime" and now >= self.warm_pending[3]:
            self._warm_fallback()
        if self.pending is not None and self.runtime.clock == "realtime" and now >= self.pending[3]:
            stalled = now - self.pending[3] > self.sim.period * 1e9  # this host stalled us
            self._fallback(host_stalled=stalled or self.pending_overdue)
