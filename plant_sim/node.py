"""The plant as a process: publishes encoder samples, takes amplifier commands, keeps the clock.

Inputs:  COMMAND on ddarm/wiring/command/{j} (joint j's torque for tick k, N·m)
         LOST on the same keys (lockstep fault injection: joint j's command of tick k was lost)
         CONTROL safe_stop (a role action, bus.node: {"command": "safe_stop", "reason": str,
                 "nodes": ["plant"], "detected_ns": CLOCK_MONOTONIC ns of the decision, optional})
Outputs: SAMPLE on ddarm/wiring/sample (six encoder counts, q_meas rad, v_meas rad/s; tick k)
         LIVE on ddarm/live/plant, with --live only: every N-th row k, at sample k + 1 (right
                 after it): true q, v at sample k, the six commands of tick k (τ taken, hop
                 latency), the brakes, the stop, the late commands and watchdog trips so far
         STATUS: tick, done, "braked" (1-based joints), "watchdog" ({joint: tick tripped}) and,
                 once a safe stop began, "safe_stop" (see below)

The plant owns time: its tick under the two clocks, lockstep and realtime, is PlantLoop's
(plant_sim.loop), which PlantNode extends with the handlers (lifecycle, commands, safe_stop).

The pure cores this shell wires to the bus, each stating its own contract:
  plant_sim.commands    which message is joint j's input of tick k; unusable and corrupt
                        commands; when a command takes effect (addressee, CommandIntake);
  plant_sim.watchdog    the amplifier watchdog: which axis trips at which tick (AmplifierWatchdog).
                        A trip engages that axis's brake (Plant.engage_brake: motor 0 N·m, axis
                        locked) for the rest of the run, counts `watchdog_trips` and records
                        {joint: k} in status "watchdog"; only the next configure releases it;
  plant_sim.safe_stop   the safe stop's brake causes, its completion, status and stop.npz (SafeStop);
  plant_sim.warm_start  the realtime warm start and its start tick (WarmStart);
  plant_sim.live        the LIVE payloads (LiveRows).

Safe stop (CONTROL safe_stop while ACTIVE and not done). From the next substep on (lockstep:
substep 0 of the period of the sample last published, k0; realtime: the substep of the
command's arrival in period k0) every joint command is ignored (`commands_ignored_in_stop`,
LOSTs included) and every axis not braked gets the stop damping τ = clip(−J ω_s v, ±τ_max)
(Plant.safe_stop_torque, recomputed each substep) until SafeStop brakes it. A safe stop in
ERROR (the plant's own loop failed): every brake engages at once, the stop is complete at the
tick it reached ("note": "in ERROR: …"), as fail-safe brakes would hold a real arm.
The plant runs on its own meanwhile (plant_sim.loop). When the stop is complete, at sample k1,
the run is done and STATUS goes out at once with "safe_stop" (SafeStop.status).
A safe_stop when not ACTIVE or done only publishes {"reason", "note": "not active"}; a second
one while stopping is counted (`safe_stops_ignored`). configure resets all of this.

Telemetry (saved at deactivate), plant.npz, per tick: true q, v; q_meas; the torque of tick k
taken into the amplifier ("tau"; for a lost or bad command the torque still held, for a braked
axis 0) and its arrival, latency, apply substep and flags; "lost" and "bad" (1 where tick k's
command was LOST / non-finite), "braked" (at the sample); publish time; overruns. A safe stop
ends plant.npz's rows at k0 (later rows unfilled, meta "ticks" = rows filled) and records the
stop in stop.npz beside it (plant_sim.safe_stop).
"""

from __future__ import annotations

import math
import time

import numpy as np

from bus.node import State
from bus.wire.control_plane import Control
from bus.wire.messages import (
    COMMAND_INLINE,
    COMMAND_TAG,
    CommandMsg,
    LostMsg,
    Message,
    MessageType,
)
from plant_sim.commands import MAX_COMMAND_LATENCY, addressee, key_joint
from plant_sim.loop import COUNTERS, PlantLoop
from plant_sim.records import PlantRecorder
from plant_sim.safe_stop import SafeStop, stop_ids

_ACTIVE = State.ACTIVE  # (module constants: a lookup costs ~0.1 µs a command otherwise)
_COMMAND_SIZE, _unpack_command = COMMAND_INLINE.size, COMMAND_INLINE.unpack
_now_ns = time.monotonic_ns


class PlantNode(PlantLoop):
    """The MuJoCo arm behind the bus: the handlers of the process shell (module docstring)."""

    commands = ("safe_stop",)

    # -- lifecycle -----------------------------------------------------------------------------

    def on_configure(self, body: Control) -> None:
        assert body.label is not None and body.n_ticks is not None and body.q0 is not None  # (CONTROL_NEEDS)
        self.run_label = body.label
        self.n_ticks = body.n_ticks
        self.plant.reset(np.asarray(body.q0, dtype=float))  # also releases every brake
        self.rec = PlantRecorder(self.n_ticks)  # (PLANT_FIELDS: plant_sim.records)
        self._reset_run_state()
        self.k, self.done = 0, False
        for c in COUNTERS:
            self.counters[c] = 0

    def on_activate(self, body: Control) -> None:
        if self.lockstep:
            self._publish_sample()
        else:
            self.t0_ns = time.monotonic_ns() + 20_000_000  # first sample 20 ms from now
            self.warming = True  # the warm start first (plant_sim.warm_start)

    def on_deactivate(self, body: Control) -> None:
        label = getattr(self, "run_label", "unconfigured")
        if self.rec is not None:
            rows = self.stop.k0 + 1 if self.stop is not None else self.k
            self.send_telemetry(label, "plant.npz", self.rec, ticks=rows, **self.activity_meta())
        if self.stop is not None and self.stop.rec is not None:
            self.send_telemetry(label, "stop.npz", self.stop.rec, **self.stop.meta(self.k))
        self.end_of_activity()

    # -- commands ------------------------------------------------------------------------------

    def handle(self, key: str, payload: bytes, recv_ns: int) -> None:
        """A COMMAND (six a tick) on its fast path: read inline (bus.wire.messages.COMMAND_INLINE:
        no call, no object) on a command key; anything else through Node.handle."""
        j_key = self.command_joint.get(key)
        if j_key is not None and len(payload) == _COMMAND_SIZE:
            tag, j, k, sample_time, sim_time, send_ns, tau, flags = _unpack_command(payload)
            if tag == COMMAND_TAG and j < 6:
                # realtime's common case in one more frame: the current tick's, its header sound
                # (addressee's checks: the key's joint, sample_time = k·T, sim_time in its window)
                t_k, tol = k * self.sim.period, self.command_tol
                stamps, deadline = (send_ns, recv_ns, self.last_publish_ns), self.deadlines.apply_deadline
                if (
                    j == j_key
                    and self.state is _ACTIVE
                    and self.stop is None
                    and not (self.warming or self.done)
                    and abs(sample_time - t_k) <= tol
                    and -tol <= sim_time - t_k <= MAX_COMMAND_LATENCY
                    and self.intake.take_current(j, k - self.base, tau, flags, stamps, deadline, _now_ns)
                ):
                    return
                self._on_command(j_key, j, k, (sample_time, sim_time, send_ns, recv_ns), tau, flags)
                return
        super().handle(key, payload, recv_ns)

    def on_message(self, key: str, msg: Message, recv_ns: int) -> None:
        """A COMMAND that came the general way (decode: on a key that names no command, say) or
        a LOST of one (lockstep fault injection): as the fast path's."""
        if isinstance(msg, CommandMsg):
            h = msg.header
            times = (h.sample_time, h.sim_time, h.send_ns, recv_ns)
            self._on_command(key_joint(key), h.joint, h.k, times, msg.tau, msg.flags)
        elif isinstance(msg, LostMsg) and msg.lost_type == MessageType.COMMAND:
            h = msg.header
            self._on_command(key_joint(key), h.joint, h.k, (h.sample_time, None, 0, recv_ns), None, 0)

    def _on_command(
        self,
        j_key: int | None,
        j: int,
        k: int,
        times: tuple[float, float | None, int, int],
        tau: float | None,
        flags: int,
    ) -> None:
        """Joint j's COMMAND of wire tick k (τ N·m, flags; times = (sample_time, sim_time (s),
        send_ns, recv_ns)), or with tau None a LOST of it (sim_time None), on the key of joint
        j_key: into the intake (plant_sim.commands), unless no command is taken now."""
        if self.state is not _ACTIVE or self.rec is None:
            return
        if self.stop is not None:  # the stop's damping drives the amplifiers now
            self.counters["commands_ignored_in_stop"] += 1
            return
        if self.done:
            return
        if self.warming or k < self.base:
            self.counters["warm_start_commands"] += 1
            if tau is not None and self.warming:  # on time? (never taken: the arm is held)
                self.warm.command(j_key, j, k, tau, times[3], self.deadlines.apply_deadline)
            return
        intake, k_now, rec = self.intake, self.k, self.rec  # (no lookups twice)
        j, kc, corrupt = addressee(
            j_key, j, k, times[0], times[1], self.sim.period, self.base, intake.newest_cmd_tick, k_now
        )
        if tau is None:
            complete = intake.take_lost(j, kc, k_now, rec)
        else:
            deadline, last_ns = self.deadlines.apply_deadline, self.last_publish_ns
            complete = intake.take(
                j, kc, corrupt, tau, flags, times, k_now, rec, last_ns, deadline, time.monotonic_ns
            )
        if complete and self.lockstep:
            self._advance()

    # -- the safe stop (plant_sim.safe_stop) ---------------------------------------------------

    def on_command(self, command: str, body: Control) -> None:
        if command != "safe_stop":
            return
        recv_ns = time.monotonic_ns()
        reason = body.reason or ""
        if self.stopping and not self.done:
            self.counters["safe_stops_ignored"] += 1
            return
        if self.state == State.ERROR:  # no loop to damp the axes with: the fail-safe brakes
            self.counters["safe_stops"] += 1
            self.done = True
            self._brake_all()
            self.stop = self.stop or SafeStop(self.sim, "", 0, 0, {}, {}, record=False)  # (k0 0)
            self.stop.status = SafeStop.in_error_status(reason, self.k, self.plant.data.qpos)
        elif self.state != State.ACTIVE or self.done or self.rec is None:
            self.publish_status(
                **{**self.status_extra(), "safe_stop": {"reason": reason, "note": "not active"}}
            )
            return
        elif self.warming:  # the arm is held at q(0) already: complete at once
            self.counters["safe_stops"] += 1
            self.warming = False
            self.done = True
            self._brake_all()
            ids = stop_ids(recv_ns, body.detected_ns)
            self.stop = SafeStop.in_warm_start(self.sim, reason, ids, self.plant.q_lock)
        else:
            self._begin_stop(reason, stop_ids(recv_ns, body.detected_ns), recv_ns)
            return
        self.publish_status(**self.status_extra())

    def _begin_stop(self, reason: str, ids: dict[str, int], recv_ns: int) -> None:
        """A safe stop from the next substep of period k0 = k on (module docstring)."""
        self.counters["safe_stops"] += 1
        k0, substep = self.k, 0
        if not self.lockstep and self.sample_out:
            substep = min(max(0, math.ceil((recv_ns - self.last_publish_ns) / self.h_ns)), self.n_sub)
        tripped = {
            int(j) - 1: (k, float(self.plant.q_lock[int(j) - 1])) for j, k in self.watchdog.trips.items()
        }
        stop = self.stop = SafeStop(self.sim, reason, k0, substep, ids, tripped)
        self.intake.cut(k0 * self.n_sub + substep)
        if self.sample_out:  # row 0: sample k0, already out (the plant's state is still there)
            rec = self.rec
            assert rec is not None
            stop.record_sample(k0, rec["q"][k0], rec["v"][k0], rec["q_meas"][k0])
            stop.record_publish(k0, int(rec["publish_ns"][k0]))
        self.publish_status(**self.status_extra())
        if self.lockstep and self.sample_out:
            self._stop_check()  # at sample k0: no physics since, the brakes act from substep 0
        self._free_due = 0.0

    def _brake_all(self) -> None:
        for j in range(6):
            self.plant.engage_brake(j)

    def on_orphaned(self) -> None:
        """The supervisor is gone (bus.node.RoleNode.check_orphaned): every brake engages, as a
        real arm's fail-safe brakes would hold it, before this process stops."""
        self._brake_all()
        self.done = True
