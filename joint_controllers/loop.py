"""A joint board's tick (joint_controllers.node describes it): the SAMPLE and τ(k) handlers,
the fallback at the deadline, the command out, the warm start's ticks.

`JointLoop` is the process shell's base (as plant_sim.loop's PlantLoop is the plant's), over
`JointOutputs` (the command out, its records, LIVE, the fault):
joint_controllers.compiled_loop.CompiledJointLoop adds the compiled tick path where it applies,
joint_controllers.node.JointNode the lifecycle's handlers and the messages off the tick
(segments, the start tick, lockstep's LOST). The tick's two messages come in through `handle`
read inline (bus.wire.messages.JointReader: one unpack, no call, nothing built), everything else
through Node.handle's decode.
"""

from __future__ import annotations

import math
import time
from typing import Any

from bus.model.config import RuntimeConfig, Scheme, SimConfig
from bus.node import RoleNode, State, latest_start_tick
from bus.transports.transport import Publisher, Transport
from bus.wire.messages import (
    ALL_JOINTS,
    FLAG_FALLBACK,
    FLAG_SATURATED,
    JOINT_LIVE_DECIMATION,
    SAMPLE_TAG,
    TORQUE_TAG,
    JointReader,
    KeySpace,
    encode_command,
    encode_joint_state,
)
from joint_controllers.controller import JointController, JointState
from joint_controllers.misses import MissRow, PlantSchedule
from joint_controllers.records import JointRecorder
from joint_controllers.trajectory import TrajectorySegments
from joint_controllers.warm_start import WarmStart

_ACTIVE = State.ACTIVE  # (a module constant: an Enum member's lookup costs ~0.1 µs a message)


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
    "compiled_samples",  # samples and τ(k) the compiled tick path took (joint_controllers.tick_path)
    "compiled_torques",
)


class JointOutputs(RoleNode):
    """A joint's outputs, below its tick (JointLoop): the COMMAND to its amplifier, the row it
    records with it, LIVE, and the fault that asks for a safe stop. The attributes are
    JointLoop's (set up in its __init__ and _new_run)."""

    joint: int
    controller: JointController | None
    rec: JointRecorder | None
    command_pub: Publisher
    command_latency: float
    joint_live_every: int
    sample_row: tuple[int, JointState, int, int] | None
    torque_row: tuple[int, int, int] | None
    fault: dict[str, Any] | None

    def _raise_fault(self, kind: str, k: int, **detail: Any) -> None:
        """Ask the supervisor for a safe stop (once per run): a STATUS with "fault" at once."""
        if self.fault is None:
            self.fault = {"kind": kind, "joint": self.joint + 1, "tick": k, **detail}
            self.publish_status(**self.status_extra())

    def _command(
        self, wire_k: int, sample_time: float, sim_time: float, tau: float, flags: int, k: int | None = None
    ) -> None:
        """COMMAND τ (clamped to the limit) for wire tick wire_k. Of row k (wire tick k + base):
        recorded, then LIVE of the row if due; k None (a warm-start tick): nothing recorded."""
        assert self.controller is not None and self.rec is not None
        limit = self.controller.tau_max
        if -limit <= tau <= limit:  # (the controller's torque_command, inline: a call less)
            saturated = False
        else:  # beyond the limit, or not finite (NaN, ±inf: 0.0, never to an amplifier)
            tau, saturated = self.controller.torque_command(tau)  # τ from here on: the one sent
            flags |= FLAG_SATURATED
        now = time.monotonic_ns()
        sim_time += self.command_latency
        self.command_pub.put(encode_command(self.joint, wire_k, sample_time, sim_time, now, tau, flags))
        self.yield_cpu()  # the other joints' τ, the plant: before the records
        if k is not None:
            self._commanded(k, sample_time, tau, flags, saturated, now)

    def _commanded(
        self, k: int, sample_time: float, tau: float, flags: int, saturated: bool, sent_ns: int
    ) -> None:
        """Row k's command τ (N·m, with its flags, sent at sent_ns) is out: recorded with the
        row's sample and τ arrival; then LIVE of the row if due."""
        assert self.rec is not None
        fallback = bool(flags & FLAG_FALLBACK)
        self._write_rows((k, tau, fallback, saturated, sent_ns))
        if self.live_pub is not None and k % self.joint_live_every == 0:  # after the command: off its path
            misses = self.counters["deadline_misses"]
            live = self.rec.live(self.joint, k, sample_time, time.monotonic_ns(), saturated, fallback, misses)
            self.live_pub.put(live)

    def _write_rows(self, command: tuple[int, float, bool, bool, int] | None = None) -> None:
        """Record the pending tick's sample and τ arrival, held while its command was due (with
        the dynamics server, a joint's records wait until its command is out: on the tick's path
        they would hold up the joints and the dynamics server queued behind this joint's CPU),
        and `command` (k, τ, fallback, saturated, sent_ns) if given (JointRecorder.rows)."""
        assert self.rec is not None
        self.rec.rows(self.sample_row, self.torque_row, command)
        self.sample_row = self.torque_row = None


class JointLoop(JointOutputs):
    """Joint `joint` (0-based): its tick on the bus. The run's scheme, n_ticks and label are
    set by the lifecycle (JointNode.on_configure)."""

    scheme: Scheme
    with_dynamics: bool  # the scheme's τ comes from the dynamics server (CT, RCT)
    n_ticks: int
    run_label: str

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
        reader = JointReader(joint)  # the tick's SAMPLE and TORQUE, read inline (handle)
        self.sample_key, self.torque_key = self.keys.sample, self.keys.torque
        self._sample_size, self._read_sample = reader.sample.size, reader.sample.unpack
        self._torque_size, self._read_torque = reader.torque.size, reader.torque.unpack
        self.realtime = runtime.clock == "realtime"
        self.torque_wait_ns = round(self.deadlines.torque_wait * 1e9)
        # the simulated latency of the state's and the command's hops (lockstep; s)
        self.state_latency, self.command_latency = runtime.latency("state"), runtime.latency("command")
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
        self.warm_start = WarmStart(not self.realtime, latest_start_tick(self.sim.period))  # row 0's tick
        self.misses = MissRow(warm=not self.realtime)  # the misses-in-a-row stop's count and warm-up
        self.schedule = PlantSchedule(self.runtime.overrun_threshold, self.sim.period)  # realtime
        self.pending: tuple[int, float, float, int] | None = None  # k, sample_time, sim_time, deadline_ns
        self.pending_overdue = False  # the pending tick's sample came out late (catch-up)
        self.last_k = -1  # the newest row whose sample was handled
        # the pending tick's sample and τ arrival, recorded with its command (`_command`)
        self.sample_row: tuple[int, JointState, int, int] | None = None
        self.torque_row: tuple[int, int, int] | None = None
        self.fault: dict[str, Any] | None = None

    # -- the tick ------------------------------------------------------------------------------

    def ticking(self) -> bool:
        """ACTIVE with a controller and records: the tick's messages are handled (else ignored)."""
        return self.state is _ACTIVE and self.controller is not None and self.rec is not None

    def handle(self, key: str, payload: bytes, recv_ns: int) -> None:
        """The tick's SAMPLE and τ(k) read inline (JointReader: decode's values) to their handlers
        while ticking() (tested inline); anything else through Node.handle (decode, on_message)."""
        if key == self.sample_key:
            if len(payload) == self._sample_size:
                tag, joint, k, sample_time, sim_time, send_ns, q, v = self._read_sample(payload)
                if tag == SAMPLE_TAG and (joint < 6 or joint == ALL_JOINTS):
                    if self.state is _ACTIVE and self.controller is not None and self.rec is not None:
                        self._on_sample(k, sample_time, sim_time, send_ns, q, v, recv_ns)
                    return
        elif key == self.torque_key and len(payload) == self._torque_size:
            tag, joint, k, _, sim_time, send_ns, tau = self._read_torque(payload)
            if tag == TORQUE_TAG and (joint < 6 or joint == ALL_JOINTS):
                if self.state is _ACTIVE and self.controller is not None and self.rec is not None:
                    self._on_torque(k, sim_time, send_ns, tau, recv_ns)
                return
        super().handle(key, payload, recv_ns)

    def _on_sample(
        self, wire_k: int, sample_time: float, sim_time: float, send_ns: int, q: float, v: float, recv_ns: int
    ) -> None:
        """Sample wire_k: joint j's encoder angle q (rad) and tachometer v (rad/s, NaN: none),
        the header's times (s; send_ns CLOCK_MONOTONIC), received at recv_ns."""
        overdue = self.realtime and self.schedule.overdue(send_ns, sample_time)
        base = self.warm_start.base
        if base is None or wire_k < base:
            self._warm_sample(wire_k, sample_time, sim_time, q, v, recv_ns)
            return
        k = wire_k - base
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
        st = self.controller.update(k, q, None if math.isnan(v) else v)
        if self.with_dynamics:  # the state out first: the counts and records are off its path
            state_sim_time, now = sim_time + self.state_latency, time.monotonic_ns()
            self.state_pub.put(
                encode_joint_state(self.joint, wire_k, sample_time, state_sim_time, now, st.q, st.v_hat, st.u)
            )
            self.pending = (k, sample_time, sim_time, recv_ns + self.torque_wait_ns)
            self.yield_cpu()  # the other joints' samples, the dynamics server: before the rest
            self.sample_row = (k, st, recv_ns, send_ns)  # recorded with the command (_command)
        else:
            self.rec.sample(k, st, recv_ns, send_ns)
        self._sampled(k, st, recv_ns)
        if not self.with_dynamics:
            self._command(wire_k, sample_time, sim_time, st.tau_ijc, 0, k)

    def _sampled(self, k: int, st: JointState, recv_ns: int) -> None:
        """Row k's sample, received at recv_ns, is handled: counted; a tracking error beyond
        the limit asks for a safe stop."""
        self.counters["samples"] += 1
        self.misses.sampled(recv_ns)
        if abs(st.q_d - st.q) > self.runtime.tracking_error_limit:
            self._raise_fault("tracking_error", k, error=round(abs(st.q_d - st.q), 6))

    def _on_torque(self, wire_k: int, sim_time: float, send_ns: int, tau: float, recv_ns: int) -> None:
        """τ(wire_k) for this joint, N·m, with the header's sim_time (s) and send_ns, received at
        recv_ns (its sample's time is the pending tick's)."""
        ws, wp = self.warm_start, self.warm_start.pending
        if wp is not None and wire_k == wp[0]:  # a warm-start tick's τ
            ws.pending = None
            self._command(wp[0], wp[1], sim_time, tau if math.isfinite(tau) else wp[4], 0)
            return
        if ws.base is None or wire_k < ws.base:
            return  # a warm-start tick's τ after its deadline
        k = wire_k - ws.base
        if self.pending is None or self.pending[0] != k:
            self.counters["late_torques"] += 1
            if self.rec is not None and 0 <= k < self.n_ticks:
                self.rec["late_torque"][k] = 1.0
            return
        _, sample_time, _, _ = self.pending
        assert self.rec is not None
        self.torque_row = (k, recv_ns, send_ns)  # recorded with the command (_command)
        deadline_sim = sample_time + self.deadlines.torque_wait
        if not self.realtime and sim_time > deadline_sim + 1e-12:
            self.rec["late_torque"][k] = 1.0
            self._fallback()
            return
        if not math.isfinite(tau):  # a corrupt τ: never to the amplifier; the fallback instead
            self.counters["bad_torques"] += 1
            self._fallback()
            return
        self.pending = None
        self.misses.on_time()
        self._command(wire_k, sample_time, sim_time, tau, 0, k)

    def _fallback(self, host_stalled: bool = False) -> None:
        """No τ(k) by the deadline: apply the declared fallback τ = J u (IJC), counted. A row of
        max_consecutive_misses asks for a safe stop; a miss while cold, or because a host stalled
        (host_stalled: the joint woke a period past its deadline, or the sample of the tick or
        the next came out overdue: PlantSchedule), is counted apart, not in the row (MissRow)."""
        base = self.warm_start.base
        assert self.pending is not None and self.rec is not None and base is not None
        self._write_rows()  # (the fallback τ = J u is the sample's row's)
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

    def _warm_sample(
        self, wire_k: int, sample_time: float, sim_time: float, q: float, v: float, recv_ns: int
    ) -> None:
        """A warm-start sample (module docstring): the loop on a position hold at q(0), with the
        sample's wire tick; nothing recorded."""
        assert self.controller is not None
        if not self.warm_start.take(wire_k):  # handled already
            self.counters["stale_samples"] += 1
            return
        if self.warm_start.unnamed(wire_k):  # the latest start tick came, and no name for it
            self._raise_fault("warm_start_unnamed", 0, handled_tick=wire_k)
        if self.warm_start.pending is not None:  # the previous warm tick's τ never came
            self._warm_fallback()
        self.counters["warm_start_samples"] += 1
        st = self.controller.hold(q, None if math.isnan(v) else v)
        if not self.scheme.uses_dynamics_server:
            self._command(wire_k, sample_time, sim_time, st.tau_ijc, 0)
            return
        now, j = time.monotonic_ns(), self.joint
        self.state_pub.put(encode_joint_state(j, wire_k, sample_time, sim_time, now, st.q, st.v_hat, st.u))
        self.warm_start.pending = (wire_k, sample_time, sim_time, recv_ns + self.torque_wait_ns, st.tau_ijc)

    def _warm_fallback(self) -> None:
        assert self.warm_start.pending is not None
        k, sample_time, sim_time, _, tau_ijc = self.warm_start.pending
        self.warm_start.pending = None
        self.counters["warm_start_misses"] += 1
        self._command(k, sample_time, sim_time + self.deadlines.torque_wait, tau_ijc, FLAG_FALLBACK)

    def next_timeout(self) -> float:
        if not self.realtime:
            return 0.05
        pending = self.pending or self.warm_start.pending  # (the row's tick first)
        return 0.05 if pending is None else (pending[3] - time.monotonic_ns()) / 1e9

    def on_timeout(self) -> None:
        now = time.monotonic_ns()
        if self.state != State.ACTIVE or self.controller is None or not self.realtime:
            return
        if self.warm_start.pending is not None and now >= self.warm_start.pending[3]:
            self._warm_fallback()
        if self.pending is not None and now >= self.pending[3]:
            stalled = now - self.pending[3] > self.sim.period * 1e9  # this host stalled us
            self._fallback(host_stalled=stalled or self.pending_overdue)
