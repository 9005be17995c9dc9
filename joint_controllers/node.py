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
("warm_start_late") and stops the arm safely; so is a warm-start sample of the latest start tick
the plant names (bus.node.latest_start_tick) or later with none named ("warm_start_unnamed": the
name lost, or seconds late on an overloaded link — the joint would hold the arm all the run).

Warm-up of the misses-in-a-row stop (realtime only): a cold start (first calls, page faults,
links warming) can miss many torques in a row although nothing is wrong. So the row counts only
once the joint is warm: WARM_ON_TIME torques in a row on time, or WARM_MAX_S after its first
sample, whichever comes first. Misses before that are deadline misses as always (fallback,
counted) and also `warmup_misses`; they do not add to the row. Lockstep is warm from tick 0.
Nor do the misses of a host stall add to it (`stall_misses`): the joint woke a period past its
deadline, or the plant published the tick's sample (or the next) overdue, catching up after its
own host stalled (every process of the host frozen for tens of ms, then a burst of samples).

This module (the lifecycle, the messages off the tick) and joint_controllers.loop (the tick) are
the process shell; its pure parts, each without transport: the algorithm
(joint_controllers.controller), the rows it records (.records), the trajectory as it arrives
(.trajectory), the warm start's bookkeeping (.warm_start) and the misses' (.misses).
"""

from __future__ import annotations

import math
from typing import Any

from bus.model.config import Scheme
from bus.node import State, warm_start_tick
from bus.wire.control_plane import Control
from bus.wire.messages import LostMsg, Message, MessageType, SampleMsg, SegmentMsg, TorqueMsg
from joint_controllers.compiled_loop import CompiledJointLoop
from joint_controllers.controller import JointController
from joint_controllers.records import JointRecorder
from joint_controllers.trajectory import TrajectorySegments


class JointNode(CompiledJointLoop):
    """Joint `joint` (0-based) as a bus node: the lifecycle and the messages off the tick (the
    tick itself: joint_controllers.loop.JointLoop)."""

    def on_configure(self, body: Control) -> None:
        assert body.label and body.scheme and body.n_ticks and body.q0 and body.segments  # (CONTROL_NEEDS)
        self.run_label = body.label
        self.scheme = Scheme.parse(body.scheme)
        self.with_dynamics = self.scheme.uses_dynamics_server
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
            self._write_rows()  # a last tick whose command never went out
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

    def on_message(self, key: str, msg: Message, recv_ns: int) -> None:
        if isinstance(msg, SegmentMsg):
            if self.state == State.INACTIVE and self.trajectory.add(msg):  # complete: say so at once
                self.publish_status(**self.status_extra())
            return
        if not self.ticking():
            return
        start = warm_start_tick(key, msg, self.keys)
        if start is not None:
            late = self.warm_start.name_start(start)
            if late is not None:
                self._raise_fault("warm_start_late", 0, start_tick=start, handled_tick=late)
        elif isinstance(msg, SampleMsg):
            h, j = msg.header, self.joint
            self._on_sample(h.k, h.sample_time, h.sim_time, h.send_ns, msg.q_meas[j], msg.v_meas[j], recv_ns)
        elif isinstance(msg, TorqueMsg):
            h = msg.header
            self._on_torque(h.k, h.sim_time, h.send_ns, msg.tau[self.joint], recv_ns)
        elif isinstance(msg, LostMsg):
            self._on_lost(msg, recv_ns)

    def _on_lost(self, msg: LostMsg, recv_ns: int) -> None:
        """Lockstep fault injection: a lost sample is run on the filter's prediction; a lost τ(k)
        is a deadline miss (the fallback, at the deadline's simulated time)."""
        h = msg.header
        if msg.lost_type == MessageType.SAMPLE:
            self.counters["lost_samples"] += 1
            self._on_sample(h.k, h.sample_time, h.sim_time, h.send_ns, math.nan, math.nan, recv_ns)
        elif msg.lost_type == MessageType.TORQUE and self.pending is not None and self.pending[0] == h.k:
            self._fallback()
