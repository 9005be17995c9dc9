"""The plant's tick: when a sample goes out and a period is integrated, under either clock.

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
            sample actually published. A warm start comes first (plant_sim.warm_start).

During a safe stop (plant_sim.safe_stop) the plant runs on its own: lockstep, FREE_RUN_TICKS
periods per on_timeout with no wait for commands (and a FREE_RUN_BREATHER between batches, so
handlers can run); realtime, on the wall clock as before; it keeps publishing samples, past
n_ticks if need be.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from bus.model.config import RuntimeConfig, SimConfig
from bus.node import RoleNode, State
from bus.transports.transport import Transport
from bus.wire.messages import (
    KeySpace,
    MessageType,
    encode_json,
    encode_sample,
)
from plant_sim.commands import CommandIntake
from plant_sim.live import LiveRows
from plant_sim.plant import Plant
from plant_sim.records import PlantRecorder
from plant_sim.safe_stop import SafeStop
from plant_sim.warm_start import WarmStart
from plant_sim.watchdog import AmplifierWatchdog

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


#: v_meas of a sample without a velocity sensor (read-only: encode_sample only reads it)
NO_VELOCITY = np.full(6, math.nan)
NO_VELOCITY.flags.writeable = False


class PlantLoop(RoleNode):
    """The plant's run state and its tick under either clock (module docstring); the handlers
    that feed it are PlantNode's (plant_sim.node)."""

    spin_below = 0.0  # the sample instants are the kernel timer's, with PLANT_TIMER_SLACK_NS
    drain_inbox = 5  # the tick's six commands: the other five taken as they are in (Node.serve)

    def __init__(
        self, transport: Transport, sim: SimConfig, runtime: RuntimeConfig, keys: KeySpace | None = None
    ):
        super().__init__("plant", transport, sim, runtime, keys)
        if runtime.clock == "realtime" and runtime.knobs.timer_slack_ns is None:
            set_timer_slack(PLANT_TIMER_SLACK_NS)
        self.plant = Plant(sim)
        self.n_sub = sim.substeps_per_tick
        self.h_ns = round(sim.physics_substep * 1e9)
        self.period_ns = round(sim.period * 1e9)
        self.command_tol = 1e-6 * sim.period  # s: a COMMAND's sample_time off k·T by more is damaged
        self.t0_ns = 0  # realtime: CLOCK_MONOTONIC ns of row 0's sample instant (set at activate)
        self.sample_pub = transport.publisher(self.keys.sample)
        # a stop's samples never wait: the plant and the joints would wait on each other's inbox (mq)
        self.stop_sample_pub = transport.publisher(self.keys.sample, reliable=False)
        self.start_pub = transport.publisher(self.keys.start, reliable=True)
        self.command_joint = {self.keys.command(j): j for j in range(6)}  # key → joint (PlantNode.handle)
        self.listen(self.keys.command_all)  # one subscription (one callback thread), not six
        self.lockstep = runtime.clock == "lockstep"
        self.k, self.n_ticks, self.done = 0, 0, False
        self.rec: PlantRecorder | None = None
        self.counters.update({c: 0 for c in COUNTERS})
        self._reset_run_state()

    def _reset_run_state(self) -> None:
        self.watchdog = AmplifierWatchdog(self.sim.safety.watchdog_ticks)
        self.intake = CommandIntake(self.sim, self.lockstep, self.plant, self.watchdog, self.counters)
        self.live = LiveRows(self.live_every, self.counters, self.intake.fallbacks_per_joint)
        self.sample_out = False  # sample self.k has been published
        self.last_publish_ns = 0
        self.wake_late_ns, self.overrun = -1, math.nan  # realtime: the wake-up's lateness (ns), overrun 1.0
        self.base = 0  # wire tick of the trajectory's tick 0 (row 0): the warm start's s
        self.warming, self.warm = False, WarmStart(self.sim.period)
        self.wait_started = time.monotonic()
        self._free_due = 0.0
        self.stop: SafeStop | None = None  # a safe stop began (kept once complete, until configure)

    @property
    def stopping(self) -> bool:
        return self.stop is not None

    @property
    def stop_status(self) -> dict[str, Any] | None:
        return self.stop.status if self.stop is not None else None

    def status_extra(self) -> dict[str, Any]:
        extra: dict[str, Any] = {
            "tick": self.k,
            "n_ticks": self.n_ticks,
            "done": self.done,
            "braked": [j + 1 for j in range(6) if self.plant.is_braked(j)],
            "watchdog": dict(self.watchdog.trips),
        }
        if self.stop_status is not None:
            extra["safe_stop"] = self.stop_status
        if self.warm.status is not None:
            extra["warm_start"] = self.warm.status
        return extra

    # -- the tick ------------------------------------------------------------------------------

    def _publish_sample(self) -> None:
        k, stop, rec = self.k, self.stop, self.rec
        assert rec is not None  # (configured: every caller's state)
        if not self.lockstep and stop is None:
            self._realtime_watchdog(k)
        s = self.plant.sample()
        if stop is not None:
            stop.record_sample(k, s.q, s.v, s.q_meas)
        else:
            self.intake.new_tick(k, rec)  # lockstep: every input of tick k, braked axes' too
            self.watchdog.new_tick()
        sample_time = (k + self.base) * self.sim.period  # of the wire tick
        sim_time = sample_time + self.runtime.latency("sample")
        v_meas = s.v_meas if s.v_meas is not None else NO_VELOCITY
        # the tick's bookkeeping before the put (a transport may deliver answers within it), and
        # the publish instant (the sample's send_ns, where sample → applied starts) last
        live = self._live(k, (sample_time, s.q, s.v))
        self.wait_started = time.monotonic()
        now = time.monotonic_ns()
        self.sample_out, self.last_publish_ns = True, now
        if stop is not None:
            stop.record_publish(k, now)
        else:  # the sample's record, in its row (PlantRecorder.sample: one write)
            braked = self.plant.braked_axes
            rec.sample(k, s.q, s.v, s.q_meas, braked, now, self.wake_late_ns, self.overrun, s.v_meas)
        (self.sample_pub if stop is None else self.stop_sample_pub).put(
            encode_sample(k + self.base, sample_time, sim_time, now, s.counts, s.q_meas, v_meas)
        )
        self.yield_cpu()  # the joints' sample handlers on this CPU: before the rest
        if live is not None and self.live_pub is not None:  # after the sample: off its path
            self.live_pub.put(live)
        if stop is not None:
            self._stop_check()

    def _live(self, k: int, sample: tuple[float, np.ndarray, np.ndarray] | None = None) -> bytes | None:
        """The LIVE due at sample k (`sample` = its time, q, v), or at the run's end at k."""
        if self.live_pub is None:
            return None
        args = (self.rec, self.stop.k0 if self.stop is not None else None, self.plant.braked, self.done)
        if sample is None:
            return self.live.row(k, *args, time.monotonic_ns)
        return self.live.at_sample(k, sample, *args, time.monotonic_ns)

    def _advance(self) -> None:
        """Integrate period k with the pending amplifier events; publish sample k+1 or finish."""
        self.plant.advance(self.intake.events(self.k))
        self.k += 1
        self.sample_out = False
        if self.lockstep:
            for j in self.watchdog.lockstep(self.k, self.plant.braked):
                self._trip(j, self.k)
        if self.k >= self.n_ticks:
            self.done = True
            live = self._live(self.k)
            if live is not None and self.live_pub is not None:  # the last row, if it is one
                self.live_pub.put(live)
            self.publish_status(**self.status_extra())
        elif self.lockstep:
            self._publish_sample()

    # -- the amplifier watchdog (plant_sim.watchdog) -------------------------------------------

    def _realtime_watchdog(self, k: int) -> None:
        """At sample k: trip every axis with more than M on-time samples after its newest usable
        command."""
        for j in self.watchdog.realtime(k, self.plant.braked_axes):
            self._trip(j, k)

    def _trip(self, j: int, k: int) -> None:
        self.plant.engage_brake(j)
        self.intake.trip(j)
        self.counters["watchdog_trips"] += 1
        self.watchdog.trip(j, k)
        self.publish_status(**self.status_extra())

    # -- the safe stop (plant_sim.safe_stop) ---------------------------------------------------

    def _stop_check(self) -> None:
        """At sample k of a safe stop: brake what SafeStop says; complete → done, STATUS now."""
        stop, p = self.stop, self.plant
        assert stop is not None
        for j in stop.check(self.k, p.data.qvel, p.braked, p.q_lock, p.data.qpos):
            p.engage_brake(j)
        if stop.complete:
            self.done = True
            self.publish_status(**self.status_extra())

    def _stop_period(self) -> None:
        """Integrate period k of a safe stop: the stop's damping on every axis not braked."""
        stop, k = self.stop, self.k
        assert stop is not None
        first = k == stop.k0  # the period the stop began in: commands up to its substep stand
        events = self.intake.stop_events(k, first)
        if first:
            stop.record_period(k, braked=self.plant.braked)  # realtime k0: no check at the sample
        self.plant.advance(events, stop_from=stop.substep if first else 0)
        stop.record_period(k, tau=self.plant.tau_applied)
        self.k += 1
        self.sample_out = False

    # -- timed work ----------------------------------------------------------------------------

    def next_timeout(self) -> float:
        if self.state != State.ACTIVE or self.done:
            return 0.05
        if self.lockstep:
            if self.stopping:  # running on its own: the plant ignores the joints then
                return max(0.0, self._free_due - time.monotonic())
            return max(1e-6, self.wait_started + self.runtime.lockstep_timeout - time.monotonic())
        w = self.warm
        if self.warming:
            due = self.t0_ns + (w.k + 1 if w.sample_out else w.k) * self.period_ns
        else:
            due = self.t0_ns + (self.k + 1 if self.sample_out else self.k) * self.period_ns
        return (due - time.monotonic_ns()) / 1e9

    def on_timeout(self) -> None:
        if self.state != State.ACTIVE or self.done or self.rec is None:
            return
        if self.lockstep:
            if self.stopping:
                for _ in range(FREE_RUN_TICKS):
                    if self.done:
                        break
                    self._stop_period()
                    self._publish_sample()
                self._free_due = time.monotonic() + FREE_RUN_BREATHER
                return
            missing = [f"joint{j + 1}" for j in range(6) if not self.intake.got[j]]
            limit = self.runtime.lockstep_timeout
            self.fail(f"lockstep: no command of tick {self.k} from {', '.join(missing)} within {limit:g} s")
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
        late_ns = now - (self.t0_ns + self.k * self.period_ns)
        overrun = late_ns > self.runtime.overrun_threshold * self.period_ns
        if overrun:
            self.counters["overruns"] += 1
        self.watchdog.sample(on_time=not overrun)
        if not self.stopping:
            self.wake_late_ns = late_ns  # (this and the next kept with the sample's record)
            self.overrun = 1.0 if overrun else math.nan
        self._publish_sample()

    def _warm_tick(self, now: int) -> bool:
        """A tick of the warm start (plant_sim.warm_start): close the held sample out, say the
        start tick once named, publish the next held sample. True when the warm start has just
        ended: the caller publishes the trajectory's sample 0 (wire tick s) now."""
        w = self.warm
        if w.sample_out:
            if w.close():
                self.start_pub.put(
                    encode_json(MessageType.STATUS, {"node": self.name, "warm_start": w.status}, now)
                )
                self.publish_status(**self.status_extra())  # and the supervisor's record
            if w.over:
                self.warming = False
                self.base = w.k
                self.t0_ns += self.base * self.period_ns  # row k is due at t0 + k·T from here on
                return True
        s = self.plant.sample()  # held: no physics runs, the arm stays at q(0)
        v_meas = s.v_meas if s.v_meas is not None else NO_VELOCITY
        sample_time = w.k * self.sim.period
        w.published(now)
        self.sample_pub.put(encode_sample(w.k, sample_time, sample_time, now, s.counts, s.q_meas, v_meas))
        return False
