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

The plant owns time. Two clocks, one code path into Plant.advance():

  lockstep  after publishing sample k the plant waits until the commands of tick k from all six
            joints are in, then integrates the period [kT, (k+1)T). Joint j's command takes
            effect at simulated time max(its sim_time, kT + compute_delay), rounded up to a
            physics substep; a later instant falls into a later period. Nothing depends on the
            wall clock, so the run is bit-for-bit the in-process reference's (same config).
            A braked axis's input holds the tick up too (its commands are counted, not taken):
            its joint is alive (the watchdog trips on inputs that arrived LOST or bad), and were
            it not, the heartbeat watchdog stops the arm. Not waiting for it would let sample
            k+1 overtake τ(k) at that joint, a fallback that depends on the host's timing.
  realtime  sample k is published when the wall clock reaches t0 + kT; a command is taken into
            its amplifier when it arrives ("applied"), i.e. at the substep of its arrival after
            the published sample; the period's physics is integrated just before sample k+1.
            A late command is simply late (zero-order hold), counted if past apply_deadline.
            Waking late for a sample is a host overrun, counted apart; deadlines run from the
            sample actually published.

Warm start (realtime only). Activated, the plant first runs the loop at its period with the arm
held at q(0) (no physics: as if braked): it publishes held samples, ticks 0, 1, 2, … on the wire,
and watches the six commands of each. Once WARM_ON_TIME ticks in a row had all six applied within
apply_deadline (or after WARM_MAX_S), it names the start tick s (WARM_LEAD_S ahead) in STATUS
"warm_start" {"start_tick", "seconds", "ended_by": "on_time" | "limit", "on_time_in_a_row"} and,
once, on the key `start`, where the joints and the dynamics server take s from
(bus.node.warm_start_tick; the heartbeats are not theirs to read). Wire tick s is
the trajectory's tick 0: the wire tick runs on through the warm start (CAN's 16-bit tick unwrap
and replay checks rely on that) and each node files wire tick K under row K − s of its records.
Warm-up ticks are neither recorded, nor scored, nor counted as misses (their commands only in
`warm_start_commands`), and the amplifier watchdog is not armed yet. A safe stop during the warm
start is complete at once: the arm is held already (every brake engaged, complete_tick 0).
Lockstep has no warm start (s = 0): bit for bit the reference.

Unusable commands. A LOST of a COMMAND (lockstep: the fault layer's stand-in for a dropped one)
or a COMMAND whose τ is NaN or ±inf is not taken: the amplifier keeps holding its last torque
(no new event). Either counts as joint j's input of tick k (the lockstep tick can advance) and
is counted: `lost_commands`, `bad_commands`. A finite τ beyond the limit is clamped, as always.
A COMMAND whose header contradicts its key or itself (a damaged message that still decodes:
joint ≠ the key's, sample_time ≠ k·T, sim_time not in [k·T, k·T + 1 s]) is bad too, counted
also in `corrupt_commands`, and filed under the key's joint and its sample's tick.

Amplifier watchdog (safety.watchdog_ticks = M > 0). An axis trips after M consecutive ticks
without a usable command: lockstep, ticks k−M..k−1 all LOST or bad; realtime, at sample k more
than M samples published on time came after the axis's newest usable command. A sample published
late, catching up after a stall of the plant's own host (an overrun), does not count: the joints,
on the same host, could not answer it in time either. A trip, at sample k, engages that axis's
brake (Plant.engage_brake: motor 0 N·m, axis locked) for the rest of the run (commands for it
are then counted in `commands_to_braked` and not taken), counts `watchdog_trips` and records
{joint: k} in status "watchdog". Only the next configure releases the brakes.

Safe stop (CONTROL safe_stop while ACTIVE and not done). From the next substep on (lockstep:
substep 0 of the period of the sample last published, k0; realtime: the substep of the
command's arrival in period k0) every joint command is ignored (`commands_ignored_in_stop`,
LOSTs included) and every axis not braked gets the stop damping τ = clip(−J ω_s v, ±τ_max)
(Plant.safe_stop_torque, recomputed each substep). An axis is braked (brake_cause):

    rest     |v_j| < rest_velocity: at a sample (lockstep: k0 itself too), or within a period at
             a substep, where the plant also brakes an axis whose v changed sign (it went
             through rest between two substeps: a tick can be too coarse to see it);
    driven   at the samples of a whole SAG_WINDOW (10 ms) of the stop, |v_j| was never below
             its |v_j| at k0: gravity or coupling outdoes the damping (with the damping alone
             a pitch axis falling at the stop sags at up to g/(J ω_s), ~0.9 rad/s for joint 3,
             until the time-out: 1.26 rad into its hard stop from T1 at t = 2.13 s); or, at
             the samples of a whole SLOW_WINDOW (50 ms), |v_j| never fell below 90 % of its
             value at the window's start (the damping alone takes off ~60 %: held up by
             gravity, it would sag until the time-out);
    timeout  (k−k0)·T − (stop substep)·h ≥ stop_timeout at sample k (or the stop record full);
    watchdog already braked by its amplifier watchdog before the stop.

braked_tick[j] is the tick of the sample, or of the period, in which axis j's brake engaged.
A safe stop in ERROR (the plant's own loop failed): every brake engages at once, the stop is
complete at the tick it reached ("note": "in ERROR: …"), as fail-safe brakes would hold a real arm.
The plant runs on its own: lockstep, a few periods per on_timeout with no wait for commands
(and a 20 µs breather between batches, so handlers can run); realtime, on the wall clock as
before; it keeps publishing samples, past n_ticks if need be. When all six axes are braked and
the brakes hold (every |v| < rest_velocity: an axis braked while moving, driven or timed out,
takes its brake some ms to stop; or the stop record is full), at sample k1, the run is done and
STATUS goes out at once with

    "safe_stop": {"reason", "started_tick": k0, "braked_tick": [6 ticks], "brake_cause": [6],
                  "complete_tick": k1, "duration_s": (k1−k0)·T − (stop substep)·h,
                  "timed_out": bool, "q_at_brake": [6 rad, each brake's lock angle],
                  "q_end": [6 rad, at k1], "stop_received_ns": CLOCK_MONOTONIC ns at the plant,
                  "detected_ns" and "detect_to_plant_ns" (when the CONTROL carried detected_ns)}

(while stopping the dict has no "complete_tick"; braked_tick is null for axes not yet braked).
A safe_stop when not ACTIVE or done only publishes {"reason", "note": "not active"}; a second
one while stopping is counted (`safe_stops_ignored`). configure resets all of this.

Telemetry (saved at deactivate), plant.npz, per tick: true q, v; q_meas; the torque of tick k
taken into the amplifier ("tau"; for a lost or bad command the torque still held, for a braked
axis 0) and its arrival, latency, apply substep and flags; "lost" and "bad" (1 where tick k's
command was LOST / non-finite), "braked" (at the sample); publish time; overruns. A safe stop
ends plant.npz's rows at k0 (later rows unfilled, meta "ticks" = rows filled) and records the
stop in stop.npz beside it: per stop tick k0 + i: q, v, q_meas at the sample, the braked flags
as its period starts, the mean torque over the period (motor + brake, N·m, Plant.tau_applied;
NaN at k1); ceil(stop_timeout/T) + 10 rows; meta started_tick, complete_tick, rows, reason.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from bus.model.config import RuntimeConfig, SimConfig
from bus.node import Recorder, RoleNode, State
from bus.transports.transport import Transport
from bus.wire.control_plane import Control
from bus.wire.messages import (
    FLAG_FALLBACK,
    FLAG_SATURATED,
    LATENCY_NOT_MEASURED,
    Command,
    KeySpace,
    Lost,
    Message,
    MessageType,
    encode_json,
    encode_live_plant,
    encode_sample,
    hop_latency_ns,
)
from plant_sim.plant import Plant

PLANT_FIELDS: dict[str, tuple[int, ...]] = {
    "q": (6,),
    "v": (6,),
    "q_meas": (6,),
    "v_meas": (6,),
    "tau": (6,),
    "fallback": (6,),
    "saturated": (6,),
    "late": (6,),
    "lost": (6,),
    "bad": (6,),
    "braked": (6,),
    "apply_substep": (6,),
    "publish_ns": (),
    "wake_late_ns": (),
    "overrun": (),
    "cmd_recv_ns": (6,),
    "cmd_latency_ns": (6,),
    "applied_ns": (6,),
}

#: stop.npz: one row per tick of a safe stop (row i = tick k0 + i).
STOP_FIELDS: dict[str, tuple[int, ...]] = {
    "tick": (),
    "q": (6,),
    "v": (6,),
    "q_meas": (6,),
    "tau": (6,),
    "braked": (6,),
    "publish_ns": (),
}

COUNTERS = (
    "commands",
    "stale_commands",
    "late_commands",
    "overruns",
    "lost_commands",
    "bad_commands",
    "corrupt_commands",
    "commands_to_braked",
    "watchdog_trips",
    "safe_stops",
    "safe_stops_ignored",
    "commands_ignored_in_stop",
    "warm_start_commands",
)

#: Lockstep, running on its own (a safe stop): periods per on_timeout, and
#: the pause between batches (s) in which the node's lock is free for the handlers.
FREE_RUN_TICKS = 8
#: A safe stop brakes an axis that has not been slower than at the stop's start at any sample of
#: this long a window (s, from the stop's first period on): gravity or coupling outdoes the
#: damping τ = −J ω_s v there (joint 3 falling at the stop would sag at up to g₃/(J₃ ω_s) ≈
#: 0.9 rad/s until the time-out: 1.26 rad, to its hard stop, on T1 at t = 2.13 s). Sustained,
#: so that the jolt of another axis's brake engaging does not count.
SAG_WINDOW = 0.01
#: ... and one whose |v| stayed above SLOW_FRACTION of its value SLOW_WINDOW (s) earlier, at every
#: sample since: the damping alone takes off ~60 % in 50 ms (exp(−ω_s J/M t), J/M ≈ 1 by
#: design; faster when clamped), so such an axis is held up by gravity (a pitch axis falling
#: at about g/(J ω_s): on T2 joint 4 sagged 0.44 rad until the 2 s time-out without this).
SLOW_WINDOW = 0.05
SLOW_FRACTION = 0.9
#: Realtime warm start: the trajectory's tick 0 waits for this many ticks in a row whose six
#: commands were all applied on time (the whole loop warm: first calls, page faults, links) ...
WARM_ON_TIME = 50
#: ... or for this long (s), whichever comes first ...
WARM_MAX_S = 2.0
#: ... and then comes this much later (s, at least WARM_LEAD_TICKS ticks): the start tick goes
#: out in the plant's STATUS (control plane), and every node must have it before that sample.
WARM_LEAD_S = 0.05
WARM_LEAD_TICKS = 10
#: A COMMAND whose sim_time is more than this after its sample (s) is damaged, not late.
MAX_COMMAND_LATENCY = 1.0
FREE_RUN_BREATHER = 20e-6


#: The plant owns the clock: its waits for a sample instant end within this of the instant
#: (prctl PR_SET_TIMERSLACK of the serving thread; the kernel's default is 50 µs). A wait, not a
#: spin: spinning the last 200 µs before each sample cost ~10 % of a core at 2 ms.
PLANT_TIMER_SLACK_NS = 1000


def set_timer_slack(ns: int) -> bool:
    """prctl(PR_SET_TIMERSLACK, ns) for the calling thread (Linux); False where it is refused."""
    import ctypes

    try:
        return ctypes.CDLL(None, use_errno=True).prctl(29, ctypes.c_ulong(ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


class PlantNode(RoleNode):
    """The MuJoCo arm behind the bus. See the module docstring for the two clocks."""

    spin_below = 0.0  # the sample instants are the kernel timer's, with PLANT_TIMER_SLACK_NS
    commands = ("safe_stop",)

    def __init__(
        self,
        transport: Transport,
        sim: SimConfig,
        runtime: RuntimeConfig,
        keys: KeySpace | None = None,
    ):
        super().__init__("plant", transport, sim, runtime, keys)
        if runtime.clock == "realtime" and runtime.knobs.timer_slack_ns is None:
            set_timer_slack(PLANT_TIMER_SLACK_NS)
        self.plant = Plant(sim)
        self.n_sub = sim.substeps_per_tick
        self.h_ns = round(sim.physics_substep * 1e9)
        self.sag_ticks = max(1, round(SAG_WINDOW / sim.period))
        self.slow_ticks = max(1, round(SLOW_WINDOW / sim.period))
        self.sample_pub = transport.publisher(self.keys.sample)
        self.start_pub = transport.publisher(self.keys.start, reliable=True)
        self.listen(self.keys.command_all)  # one subscription (one callback thread), not six
        self.lockstep = runtime.clock == "lockstep"
        self.k = 0
        self.n_ticks = 0
        self.done = False
        self.rec: Recorder | None = None
        self.stop_rec: Recorder | None = None
        self.counters.update({c: 0 for c in COUNTERS})
        self._reset_run_state()

    def _reset_run_state(self) -> None:
        self.pending: list[list[tuple[int, float]]] = [[] for _ in range(6)]  # (absolute substep, τ)
        self.got = np.zeros(6, dtype=bool)  # lockstep: joint j's input of tick k is in
        self.newest_cmd_tick = np.full(6, -1)  # newest tick with a command or LOST (dups are stale)
        self.newest_usable_tick = np.full(6, -1)  # newest tick with a usable command (watchdog)
        self.on_time_samples: list[int] = []  # realtime: samples 0..k published on time, at k
        self.tick_unusable = np.zeros(6, dtype=bool)  # lockstep: tick k's input was LOST or bad
        self.missing_run = np.zeros(6, dtype=int)  # lockstep: consecutive unusable ticks
        self.last_tau = np.zeros(6)  # the torque each amplifier last took, N·m
        self.fallbacks_per_joint = np.zeros(6, dtype=np.int64)  # fallback commands taken, by joint
        self.watchdog: dict[str, int] = {}  # "joint number" → tick its watchdog tripped
        self.sample_out = False  # sample self.k has been published
        self.last_publish_ns = 0
        # the live view's row awaiting its commands: (row, sample time s, q rad, v rad/s)
        self._live_held: tuple[int, float, np.ndarray, np.ndarray] | None = None
        # the warm start (realtime): wire tick = row + base
        self.base = 0  # wire tick of the trajectory's tick 0 (row 0)
        self.warming = False
        self.warm_k = 0  # wire tick of the warm start's held sample
        self.warm_sample_out = False
        self.warm_publish_ns = 0
        self.warm_on_time = np.zeros(6, dtype=bool)  # joint j's command of warm_k applied on time
        self.warm_in_a_row = 0
        self.warm_start_tick: int | None = None
        self.warm_status: dict[str, Any] | None = None
        self.wait_started = time.monotonic()
        self._free_due = 0.0
        # the safe stop
        self.stopping = False  # a safe stop began (stays True once complete, until configure)
        self.stop_k0 = 0
        self.stop_substep = 0  # substep of period k0 from which the stop acts
        self.stop_reason = ""
        self.stop_ids: dict[str, int] = {}  # stop_received_ns, detected_ns
        self.braked_tick: list[int | None] = [None] * 6
        self.stop_timed_out = False  # the stop's time-out braked the axes still moving
        self.brake_cause: list[str | None] = [None] * 6  # rest | driven | timeout | watchdog
        self.q_at_brake: list[float | None] = [None] * 6
        self.stop_status: dict[str, Any] | None = None  # replaced, never mutated (heartbeat reads it)
        self.stop_rec = None

    # -- lifecycle -----------------------------------------------------------------------------

    def on_configure(self, body: Control) -> None:
        assert body.label is not None and body.n_ticks is not None and body.q0 is not None  # (CONTROL_NEEDS)
        self.run_label = body.label
        self.n_ticks = body.n_ticks
        self.plant.reset(np.asarray(body.q0, dtype=float))  # also releases every brake
        self.rec = Recorder(self.n_ticks, PLANT_FIELDS)
        self._reset_run_state()
        self.k = 0
        self.done = False
        for c in COUNTERS:
            self.counters[c] = 0

    def on_activate(self, body: Control) -> None:
        if self.runtime.clock == "lockstep":
            self._publish_sample()
        else:
            self.t0_ns = time.monotonic_ns() + 20_000_000  # first sample 20 ms from now
            self.period_ns = round(self.sim.period * 1e9)
            self.warming = True  # the warm start first (module docstring)

    def on_deactivate(self, body: Control) -> None:
        label = getattr(self, "run_label", "unconfigured")
        if self.rec is not None:
            rows = self.stop_k0 + 1 if self.stopping else self.k
            self.send_telemetry(label, "plant.npz", self.rec, ticks=rows, **self.activity_meta())
        if self.stop_rec is not None:
            st = self.stop_status or {}
            complete = st.get("complete_tick")
            self.send_telemetry(
                label,
                "stop.npz",
                self.stop_rec,
                started_tick=self.stop_k0,
                started_substep=self.stop_substep,
                complete_tick=-1 if complete is None else complete,
                rows=min(self.k - self.stop_k0 + 1, self.stop_rec.n),
                reason=self.stop_reason,
            )
        self.end_of_activity()

    def status_extra(self) -> dict[str, Any]:
        extra: dict[str, Any] = {
            "tick": self.k,
            "n_ticks": self.n_ticks,
            "done": self.done,
            "braked": [j + 1 for j in range(6) if self.plant.is_braked(j)],
            "watchdog": dict(self.watchdog),
        }
        if self.stop_status is not None:
            extra["safe_stop"] = self.stop_status
        if self.warm_status is not None:
            extra["warm_start"] = self.warm_status
        return extra

    # -- the tick ------------------------------------------------------------------------------

    def _publish_sample(self) -> None:
        k = self.k
        if self.runtime.clock == "realtime" and not self.stopping:
            self._realtime_watchdog(k)
        s = self.plant.sample()
        if self.stopping:
            row = self._stop_row(k)
            if row is not None:
                sr = self.stop_rec
                assert sr is not None
                sr["tick"][row], sr["q"][row], sr["v"][row], sr["q_meas"][row] = k, s.q, s.v, s.q_meas
        else:
            rec = self.rec
            assert rec is not None
            rec["q"][k], rec["v"][k], rec["q_meas"][k] = s.q, s.v, s.q_meas
            rec["braked"][k] = self.plant.braked
            if s.v_meas is not None:
                rec["v_meas"][k] = s.v_meas
        sample_time = (k + self.base) * self.sim.period  # of the wire tick
        sim_time = sample_time + self.runtime.latency("sample")
        v_meas = s.v_meas if s.v_meas is not None else np.full(6, math.nan)
        now = time.monotonic_ns()
        # the tick's bookkeeping before the put: a transport may deliver answers within it
        self.sample_out, self.last_publish_ns = True, now
        self.wait_started = time.monotonic()
        if self.stopping:
            row = self._stop_row(k)
            if row is not None and self.stop_rec is not None:
                self.stop_rec["publish_ns"][row] = now
        else:
            assert self.rec is not None
            self.rec["publish_ns"][k] = now
            self.got[:] = False  # lockstep: every joint's input of tick k, braked axes' too
            self.tick_unusable[:] = False
        live = self._live_payload(k, sample_time, s.q, s.v) if self.live_pub is not None else None
        self.sample_pub.put(
            encode_sample(k + self.base, sample_time, sim_time, now, s.counts, s.q_meas, v_meas)
        )
        if live is not None and self.live_pub is not None:  # after the sample: off its path
            self.live_pub.put(live)
        if self.stopping:
            self._stop_check()

    def _live_payload(self, k: int, sample_time: float, q: np.ndarray, v: np.ndarray) -> bytes | None:
        """At sample k: the LIVE of row k − 1 if it is one the live view carries (the state at
        its sample, held since then, and the six commands of that tick, in by now in lockstep),
        else None; and hold row k's state if it is one."""
        payload = self._live_row_payload(k)
        if k % self.live_every == 0:
            self._live_held = (k, sample_time, q, v)
        return payload

    def _live_row_payload(self, k: int) -> bytes | None:
        """The LIVE of the held row if it is row k − 1 (its period is over: sample k is due, or
        the run ended at k), else None; the row is let go either way."""
        held, self._live_held = self._live_held, None
        if held is None or held[0] != k - 1:
            return None
        row, row_time, q_row, v_row = held
        rec = self.rec
        if rec is not None and row < rec.n and not (self.stopping and row > self.stop_k0):
            tau, latency = rec["tau"][row], rec["cmd_latency_ns"][row]
            q_meas, saturated, fallback = rec["q_meas"][row], rec["saturated"][row], rec["fallback"][row]
        else:  # past the record (a safe stop runs on past its rows): no commands are taken
            tau, latency = np.full(6, math.nan), np.full(6, -1)
            q_meas, saturated, fallback = q_row, np.zeros(6), np.zeros(6)
        return encode_live_plant(
            row,
            row_time,
            time.monotonic_ns(),
            q_row,
            v_row,
            tau,
            latency,
            self.plant.braked,
            self.stopping,
            self.done,
            self.counters["late_commands"],
            self.counters["watchdog_trips"],
            q_meas=q_meas,
            saturated=saturated == 1.0,  # (NaN: not in yet)
            fallback=fallback == 1.0,
            fallbacks=self.fallbacks_per_joint,
        )

    def _advance(self) -> None:
        """Integrate period k with the pending amplifier events; publish sample k+1 or finish."""
        start, end = self.k * self.n_sub, (self.k + 1) * self.n_sub
        events: list[list[tuple[int, float]]] = []
        for j in range(6):
            now_ev = [(max(0, s - start), tau) for s, tau in self.pending[j] if s < end]
            self.pending[j] = [(s, tau) for s, tau in self.pending[j] if s >= end]
            events.append(now_ev)
        self.plant.advance(events)
        self.k += 1
        self.sample_out = False
        if self.runtime.clock == "lockstep":
            self._lockstep_watchdog()
        if self.k >= self.n_ticks:
            self.done = True
            live = self._live_row_payload(self.k) if self.live_pub is not None else None
            if live is not None and self.live_pub is not None:  # the last row, if it is one
                self.live_pub.put(live)
            self.publish_status(**self.status_extra())
        elif self.runtime.clock == "lockstep":
            self._publish_sample()

    # -- commands ------------------------------------------------------------------------------

    def on_message(self, key: str, msg: Message, recv_ns: int) -> None:
        if not isinstance(msg, Command | Lost) or self.state != State.ACTIVE or self.rec is None:
            return
        if isinstance(msg, Lost) and msg.lost_type != MessageType.COMMAND:
            return
        if self.stopping:  # the stop's damping drives the amplifiers now
            self.counters["commands_ignored_in_stop"] += 1
            return
        if self.done:
            return
        if self.warming or msg.header.k < self.base:
            self._warm_command(key, msg, recv_ns)
            return
        j, kc, corrupt = self._addressee(key, msg)
        if j >= 6 or kc <= self.newest_cmd_tick[j] or kc > self.k:
            self.counters["stale_commands"] += 1
            return
        self.newest_cmd_tick[j] = kc
        rec = self.rec.arrays  # (the arrays themselves: this runs six times a tick)
        if isinstance(msg, Lost):
            self.counters["lost_commands"] += 1
            rec["lost"][kc, j] = 1.0
            self._hold(j, kc)
            return
        rec["cmd_recv_ns"][kc, j] = recv_ns
        latency = hop_latency_ns(recv_ns, msg.header.send_ns)
        rec["cmd_latency_ns"][kc, j] = latency if abs(latency) < 2**62 else LATENCY_NOT_MEASURED
        if corrupt or not math.isfinite(msg.tau):
            self.counters["bad_commands"] += 1
            if corrupt:
                self.counters["corrupt_commands"] += 1
            rec["bad"][kc, j] = 1.0
            self._hold(j, kc)
            return
        self.counters["commands"] += 1
        self.newest_usable_tick[j] = kc
        rec["fallback"][kc, j] = 1.0 if msg.flags & FLAG_FALLBACK else 0.0
        if msg.flags & FLAG_FALLBACK:
            self.fallbacks_per_joint[j] += 1  # the joint's deadline misses, as the live view shows them
        rec["saturated"][kc, j] = 1.0 if msg.flags & FLAG_SATURATED else 0.0
        if self.plant.is_braked(j):  # the amplifier is off for good this run
            self.counters["commands_to_braked"] += 1
            rec["tau"][kc, j] = 0.0
            self._taken(j, kc)
            return
        tau = self.plant.clamp_one(j, msg.tau)
        rec["tau"][kc, j] = tau
        if self.lockstep:
            t_apply = max(msg.header.sim_time, msg.header.sample_time + self.sim.compute_delay)
            substep = math.ceil(t_apply / self.sim.physics_substep - 1e-9)
            late = t_apply - msg.header.sample_time > self.deadlines.apply_deadline + 1e-12
        else:
            offset_ns = recv_ns - self.last_publish_ns
            substep = self.k * self.n_sub + max(0, math.ceil(offset_ns / self.h_ns))
            late = (recv_ns - int(rec["publish_ns"][kc])) > self.deadlines.apply_deadline * 1e9
        rec["apply_substep"][kc, j] = substep - kc * self.n_sub
        rec["applied_ns"][kc, j] = recv_ns if self.lockstep else time.monotonic_ns()
        rec["late"][kc, j] = 1.0 if late else 0.0
        if late:
            self.counters["late_commands"] += 1
        self.pending[j].append((substep, tau))
        self.last_tau[j] = tau
        self._taken(j, kc)

    def _addressee(self, key: str, msg: Command | Lost) -> tuple[int, int, bool]:
        """(joint, tick, corrupt) of a COMMAND or LOST that arrived on `key`.

        A damaged message can still decode (bus.transports.faults: one bit flipped). The key names the
        joint; the header must agree, carry sample_time = k·T, and (a COMMAND) a sim_time in
        [k·T, k·T + MAX_COMMAND_LATENCY]. One flipped field is then found and the message is
        "corrupt" (held like a non-finite τ): a wrong joint → the key's; a wrong k → the tick of
        its sample_time if that is a tick the joint still owes (so the lockstep tick it answers
        is not left waiting)."""
        h = msg.header
        j, k, corrupt = h.joint, h.k, False  # k: the wire tick until the end
        base = self.base
        try:
            j_key = int(key.rsplit("/", 1)[1]) - 1
        except ValueError:
            j_key = j
        if j != j_key and 0 <= j_key < 6:
            j, corrupt = j_key, True
        period = self.sim.period
        tol = 1e-6 * period
        if not abs(h.sample_time - k * period) <= tol:
            corrupt = True
            if math.isfinite(h.sample_time) and 0.0 <= h.sample_time < 2.0**32 * period:
                k_rec = round(h.sample_time / period)
                due = self.newest_cmd_tick[j] + base < k_rec <= self.k + base  # a tick it still owes
                if abs(k_rec * period - h.sample_time) <= tol and due:
                    k = k_rec  # k was the damaged field (an exponent flip of sample_time is not)
        if isinstance(msg, Command) and not (
            -tol <= h.sim_time - k * period <= MAX_COMMAND_LATENCY  # also False for NaN
        ):
            corrupt = True
        return j, k - base, corrupt

    def _hold(self, j: int, kc: int) -> None:
        """Joint j's input of tick kc is unusable (LOST or non-finite): the amplifier holds."""
        assert self.rec is not None
        self.rec["tau"][kc, j] = 0.0 if self.plant.is_braked(j) else self.last_tau[j]
        if kc == self.k:
            self.tick_unusable[j] = True
        self._taken(j, kc)

    def _taken(self, j: int, kc: int) -> None:
        if kc == self.k and not self.got[j]:
            self.got[j] = True
            if self.runtime.clock == "lockstep" and self.got.all():
                self._advance()

    # -- the amplifier watchdog ----------------------------------------------------------------

    def _lockstep_watchdog(self) -> None:
        """After period k−1 (self.k = k): trip every axis whose last M inputs were unusable."""
        m = self.sim.safety.watchdog_ticks
        for j in range(6):
            if self.plant.is_braked(j):
                continue
            self.missing_run[j] = self.missing_run[j] + 1 if self.tick_unusable[j] else 0
            if m and self.missing_run[j] >= m:
                self._trip(j, self.k)

    def _realtime_watchdog(self, k: int) -> None:
        """At sample k: trip every axis with more than M on-time samples after its newest usable
        command (catch-up samples after an overrun do not count; module docstring)."""
        m = self.sim.safety.watchdog_ticks
        if not m:
            return
        on_time = self.on_time_samples
        now = on_time[k] if k < len(on_time) else k + 1  # (unit tests may call it directly)
        for j in range(6):
            newest = int(self.newest_usable_tick[j])
            since = now - (on_time[newest] if 0 <= newest < len(on_time) else newest + 1)
            if not self.plant.is_braked(j) and since > m:
                self._trip(j, k)

    def _trip(self, j: int, k: int) -> None:
        self.plant.engage_brake(j)
        self.pending[j] = []
        self.last_tau[j] = 0.0
        self.counters["watchdog_trips"] += 1
        self.watchdog = {**self.watchdog, str(j + 1): k}
        self.braked_tick[j], self.q_at_brake[j] = k, float(self.plant.q_lock[j])
        self.brake_cause[j] = "watchdog"
        self.publish_status(**self.status_extra())

    # -- the safe stop -------------------------------------------------------------------------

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
            self.stopping = self.done = True
            for j in range(6):
                self.plant.engage_brake(j)
            note = "in ERROR: every brake engaged at once"
            self.stop_status = {
                "reason": reason,
                "note": note,
                "started_tick": self.k,
                "braked_tick": [self.k] * 6,
                "complete_tick": self.k,
                "duration_s": 0.0,
                "q_end": [float(x) for x in self.plant.data.qpos],
            }
            self.publish_status(**{**self.status_extra(), "safe_stop": self.stop_status})
            return
        if self.state != State.ACTIVE or self.done or self.rec is None:
            self.publish_status(
                **{**self.status_extra(), "safe_stop": {"reason": reason, "note": "not active"}}
            )
            return
        if self.warming:
            self._stop_in_warm_start(reason, recv_ns, body.detected_ns)
            return
        self.counters["safe_stops"] += 1
        self.stopping = True
        self.stop_reason = reason
        k0 = self.stop_k0 = self.k
        self.stop_ids = {"stop_received_ns": recv_ns}
        detected = body.detected_ns
        if detected is not None:
            self.stop_ids["detected_ns"] = detected
            self.stop_ids["detect_to_plant_ns"] = recv_ns - detected
        if self.runtime.clock == "realtime" and self.sample_out:
            offset = math.ceil((recv_ns - self.last_publish_ns) / self.h_ns)
            self.stop_substep = min(max(0, offset), self.n_sub)
        else:
            self.stop_substep = 0
        cut = k0 * self.n_sub + self.stop_substep
        self.pending = [[(s, tau) for s, tau in ev if s < cut] for ev in self.pending]
        self.stop_rec = Recorder(
            math.ceil(self.sim.safety.stop_timeout / self.sim.period - 1e-9) + 10, STOP_FIELDS
        )
        if self.sample_out:  # row 0: sample k0, already out (the plant's state is still there)
            rec, sr = self.rec, self.stop_rec
            sr["tick"][0], sr["publish_ns"][0] = k0, rec["publish_ns"][k0]
            sr["q"][0], sr["v"][0], sr["q_meas"][0] = rec["q"][k0], rec["v"][k0], rec["q_meas"][k0]
        self._update_stop_status()
        self.publish_status(**self.status_extra())
        if self.runtime.clock == "lockstep" and self.sample_out:
            self._stop_check()  # at sample k0: no physics since, the brakes act from substep 0
        self._free_due = 0.0

    def on_orphaned(self) -> None:
        """The supervisor is gone (bus.node.RoleNode.check_orphaned): every brake engages, as a
        real arm's fail-safe brakes would hold it, before this process stops."""
        for j in range(6):
            self.plant.engage_brake(j)
        self.done = True

    def _stop_in_warm_start(self, reason: str, recv_ns: int, detected: int | None) -> None:
        """A safe stop before the trajectory began: the arm is held at q(0) already; every brake
        engages and the stop is complete at once (complete_tick 0)."""
        self.counters["safe_stops"] += 1
        self.warming = False
        self.stopping = self.done = True
        self.stop_reason, self.stop_k0, self.stop_substep = reason, 0, 0
        self.stop_ids = {"stop_received_ns": recv_ns}
        if detected is not None:
            self.stop_ids["detected_ns"] = detected
            self.stop_ids["detect_to_plant_ns"] = recv_ns - detected
        for j in range(6):
            self.plant.engage_brake(j)
            self._stop_braked(j, 0, "warm_start")
        self._update_stop_status(complete_tick=0)
        self.stop_status = {
            **(self.stop_status or {}),
            "note": "during the warm start: the arm was held at q(0)",
        }
        self.publish_status(**self.status_extra())

    def _stop_row(self, k: int) -> int | None:
        row = k - self.stop_k0
        return row if self.stop_rec is not None and 0 <= row < self.stop_rec.n else None

    def _stop_check(self) -> None:
        """At sample k of a safe stop: note the brakes the plant engaged in period k−1, brake
        the axes at rest, driven or out of time; all six braked and holding (every |v| below
        rest_velocity) → done (complete_tick = k)."""
        k = self.k
        before = list(self.braked_tick)
        for j in range(6):  # engaged by the plant during the last period (rest reached)
            if self.plant.is_braked(j) and self.braked_tick[j] is None:
                self._stop_braked(j, k - 1, "rest")
        elapsed = (k - self.stop_k0) * self.sim.period - self.stop_substep * self.sim.physics_substep
        timeout = elapsed >= self.sim.safety.stop_timeout - 1e-9 or self._stop_row(k + 1) is None
        speed = np.abs(self.plant.data.qvel)
        row = self._stop_row(k)
        sr = self.stop_rec
        driven = np.zeros(6, dtype=bool)
        if row is not None and row >= self.sag_ticks and sr is not None:
            # |v| not below its value at k0 at any of the last SAG_WINDOW's samples (this one too)
            window = np.abs(sr["v"][row - self.sag_ticks + 1 : row])
            driven = np.all(window >= np.abs(sr["v"][0]), axis=0) & (speed >= np.abs(sr["v"][0]))
        if row is not None and row >= self.slow_ticks and sr is not None:
            # |v| never below SLOW_FRACTION of its value SLOW_WINDOW ago, throughout that window
            floor = SLOW_FRACTION * np.abs(sr["v"][row - self.slow_ticks])
            window = np.abs(sr["v"][row - self.slow_ticks + 1 : row])
            driven |= np.all(window >= floor, axis=0) & (speed >= floor)
        for j in range(6):
            if self.plant.is_braked(j):
                continue
            if speed[j] < self.sim.safety.rest_velocity:
                cause = "rest"
            elif driven[j]:
                cause = "driven"  # gravity or coupling outdoes the damping: it would sag
            elif timeout:
                cause = "timeout"
                self.stop_timed_out = True
            else:
                continue
            self.plant.engage_brake(j)
            self._stop_braked(j, k, cause)
        if row is not None and self.stop_rec is not None:
            self.stop_rec["braked"][row] = self.plant.braked
        held = bool(np.all(np.abs(self.plant.data.qvel) < self.sim.safety.rest_velocity))
        if all(self.plant.is_braked(j) for j in range(6)) and (held or self._stop_row(k + 1) is None):
            self.done = True
            self._update_stop_status(complete_tick=k)
            self.publish_status(**self.status_extra())
        elif self.braked_tick != before:
            self._update_stop_status()

    def _stop_braked(self, j: int, k: int, cause: str) -> None:
        self.braked_tick[j], self.q_at_brake[j] = k, float(self.plant.q_lock[j])
        self.brake_cause[j] = cause

    def _stop_period(self) -> None:
        """Integrate period k of a safe stop: the stop's damping on every axis not braked."""
        k, start = self.k, self.k * self.n_sub
        stop_from = 0
        events: list[list[tuple[int, float]]] = [[] for _ in range(6)]
        if k == self.stop_k0:  # the period the stop began in: commands up to its substep stand
            stop_from = self.stop_substep
            events = [
                [(max(0, s - start), tau) for s, tau in ev if s < start + self.n_sub] for ev in self.pending
            ]
        self.pending = [[] for _ in range(6)]
        row = self._stop_row(k)
        if row is not None and self.stop_rec is not None and k == self.stop_k0:
            self.stop_rec["braked"][row] = self.plant.braked  # realtime k0: no check at the sample
        self.plant.advance(events, stop_from=stop_from)
        if row is not None and self.stop_rec is not None:
            self.stop_rec["tau"][row] = self.plant.tau_applied
        self.k += 1
        self.sample_out = False

    def _update_stop_status(self, complete_tick: int | None = None) -> None:
        status: dict[str, Any] = {
            "reason": self.stop_reason,
            "started_tick": self.stop_k0,
            "braked_tick": list(self.braked_tick),
            "brake_cause": list(self.brake_cause),
            **self.stop_ids,
        }
        if complete_tick is not None:
            status.update(
                complete_tick=complete_tick,
                duration_s=(complete_tick - self.stop_k0) * self.sim.period
                - self.stop_substep * self.sim.physics_substep,
                q_at_brake=list(self.q_at_brake),
                timed_out=self.stop_timed_out,
                q_end=[float(x) for x in self.plant.data.qpos],
            )
        self.stop_status = status

    # -- timed work ----------------------------------------------------------------------------

    def _free_running(self) -> bool:
        """Lockstep with no joint to wait for: a safe stop (the plant ignores the joints then)."""
        return self.stopping

    def next_timeout(self) -> float:
        if self.state != State.ACTIVE or self.done:
            return 0.05
        if self.runtime.clock == "lockstep":
            if self._free_running():
                return max(0.0, self._free_due - time.monotonic())
            return max(1e-6, self.wait_started + self.runtime.lockstep_timeout - time.monotonic())
        if self.warming:
            due = self.t0_ns + (self.warm_k + 1 if self.warm_sample_out else self.warm_k) * self.period_ns
        else:
            due = self.t0_ns + (self.k + 1 if self.sample_out else self.k) * self.period_ns
        return (due - time.monotonic_ns()) / 1e9

    def on_timeout(self) -> None:
        if self.state != State.ACTIVE or self.done or self.rec is None:
            return
        if self.runtime.clock == "lockstep":
            if self._free_running():
                for _ in range(FREE_RUN_TICKS):
                    if self.done or not self._free_running():
                        break
                    if self.stopping:
                        self._stop_period()
                        self._publish_sample()
                    else:
                        self._advance()
                self._free_due = time.monotonic() + FREE_RUN_BREATHER
                return
            missing = [f"joint{j + 1}" for j in range(6) if not self.got[j]]
            self.fail(
                f"lockstep: no command of tick {self.k} from {', '.join(missing)} within "
                f"{self.runtime.lockstep_timeout:g} s"
            )
            return
        now = time.monotonic_ns()
        if self.warming and not self._warm_tick(now):
            return
        if self.sample_out:  # sample k is out: integrate period k first
            if self.stopping:
                self._stop_period()
            else:
                self._advance()
                if self.done:
                    return
        due = self.t0_ns + self.k * self.period_ns
        late_ns = now - due
        overrun = late_ns > self.runtime.overrun_threshold * self.period_ns
        if overrun:
            self.counters["overruns"] += 1
        so_far = self.on_time_samples[-1] if self.on_time_samples else 0
        self.on_time_samples.append(so_far + (0 if overrun else 1))
        if not self.stopping:
            self.rec["wake_late_ns"][self.k] = late_ns
            if overrun:
                self.rec["overrun"][self.k] = 1.0
        self._publish_sample()

    # -- the warm start (realtime) -------------------------------------------------------------

    def _warm_tick(self, now: int) -> bool:
        """A tick of the warm start: close the held sample out (were its six commands on time?),
        name the start tick once warm, publish the next held sample. True when the warm start
        has just ended: the caller publishes the trajectory's sample 0 (wire tick s) now."""
        period = self.sim.period
        if self.warm_sample_out:
            self.warm_in_a_row = self.warm_in_a_row + 1 if self.warm_on_time.all() else 0
            self.warm_k += 1
            self.warm_sample_out = False
            if self.warm_start_tick is None:
                warm = self.warm_in_a_row >= WARM_ON_TIME
                if warm or self.warm_k * period >= WARM_MAX_S - 1e-9:
                    lead = max(WARM_LEAD_TICKS, math.ceil(WARM_LEAD_S / period - 1e-9))
                    start = self.warm_start_tick = self.warm_k + lead
                    self.warm_status = {
                        "start_tick": start,
                        "seconds": round(start * period, 6),
                        "ended_by": "on_time" if warm else "limit",
                        "on_time_in_a_row": self.warm_in_a_row,
                    }
                    body = {"node": self.name, "warm_start": self.warm_status}
                    self.start_pub.put(encode_json(MessageType.STATUS, body, now))
                    self.publish_status(**self.status_extra())  # and the supervisor's record
            if self.warm_start_tick is not None and self.warm_k >= self.warm_start_tick:
                self.warming = False
                self.base = self.warm_k
                self.t0_ns += self.base * self.period_ns  # row k is due at t0 + k·T from here on
                return True
        s = self.plant.sample()  # held: no physics runs, the arm stays at q(0)
        v_meas = s.v_meas if s.v_meas is not None else np.full(6, math.nan)
        sample_time = self.warm_k * period
        self.warm_on_time[:] = False
        self.warm_sample_out, self.warm_publish_ns = True, now
        self.sample_pub.put(
            encode_sample(self.warm_k, sample_time, sample_time, now, s.counts, s.q_meas, v_meas)
        )
        return False

    def _warm_command(self, key: str, msg: Command | Lost, recv_ns: int) -> None:
        """A command of a warm-start tick: on time if it is for the held sample out now, usable,
        and in within apply_deadline of it; not taken (the arm is held)."""
        self.counters["warm_start_commands"] += 1
        if not isinstance(msg, Command) or not self.warming or not self.warm_sample_out:
            return
        h = msg.header
        try:
            j = int(key.rsplit("/", 1)[1]) - 1
        except ValueError:
            return
        on_time = recv_ns - self.warm_publish_ns <= self.deadlines.apply_deadline * 1e9
        if 0 <= j < 6 and h.joint == j and h.k == self.warm_k and math.isfinite(msg.tau) and on_time:
            self.warm_on_time[j] = True
