"""The safe stop's state machine: which axis to brake when, and when the stop is complete.

A pure core: no clock, no transport, no physics. Fed the tick of each sample, the true
velocities and the brakes engaged (plant_sim.node reads them off Plant), it says which axes to
brake now (the caller engages them) and when the stop is complete; it keeps the stop record
(stop.npz) and the status the plant reports.

The stop began at sample k0 (`started_tick`), acting from substep `substep` of period k0 (h =
physics_substep s). An axis is braked (`brake_cause`):

    rest     |v_j| < rest_velocity: at a sample (lockstep: k0 itself too), or within a period at
             a substep, where the plant also brakes an axis whose v changed sign (it went
             through rest between two substeps: a tick can be too coarse to see it); such an
             axis is filed under the tick of that period, k − 1;
    driven   at the samples of a whole SAG_WINDOW of the stop, |v_j| was never below its |v_j|
             at k0: gravity or coupling outdoes the damping; or, at the samples of a whole
             SLOW_WINDOW, |v_j| never fell below SLOW_FRACTION of its value at the window's start
             (the damping alone takes off more: held up by gravity, it would sag until the
             time-out);
    timeout  (k−k0)·T − substep·h ≥ stop_timeout at sample k (or the stop record full);
    watchdog already braked by its amplifier watchdog before the stop (plant_sim.watchdog);
    warm_start  a stop during the warm start (plant_sim.warm_start): every brake at once.

braked_tick[j] is the tick of the sample, or of the period, in which axis j's brake engaged. When
all six axes are braked and the brakes hold (every |v| < rest_velocity; or the stop record is
full), at sample k1, the stop is complete and `status` is

    {"reason", "started_tick": k0, "braked_tick": [6 ticks], "brake_cause": [6],
     "complete_tick": k1, "duration_s": (k1−k0)·T − substep·h, "timed_out": bool,
     "q_at_brake": [6 rad, each brake's lock angle], "q_end": [6 rad, at k1],
     "stop_received_ns", "detected_ns" and "detect_to_plant_ns" (`stop_ids`)}

(while stopping it has no "complete_tick"; braked_tick is null for axes not yet braked). `status`
is replaced, never mutated (a heartbeat on another thread reads it).

The stop record, stop.npz: per stop tick k0 + i (row i): q, v, q_meas at the sample, the braked
flags as its period starts, the mean torque over the period (motor + brake, N·m; NaN at k1);
ceil(stop_timeout/T) + 10 rows; `meta` names started_tick, complete_tick, rows, reason.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from bus.model.config import SimConfig
from bus.node import Recorder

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

#: A safe stop brakes an axis that has not been slower than at the stop's start at any sample of
#: this long a window (s, from the stop's first period on): gravity or coupling outdoes the
#: damping τ = −J ω_s v there (a pitch axis falling at the stop sags at up to g/(J ω_s) until
#: the time-out). Sustained, so that the jolt of another axis's brake engaging does not count.
SAG_WINDOW = 0.01
#: ... and one whose |v| stayed above SLOW_FRACTION of its value SLOW_WINDOW (s) earlier, at every
#: sample since: the damping alone takes off ~60 % in 50 ms (exp(−ω_s J/M t), J/M ≈ 1 by
#: design; faster when clamped), so such an axis is held up by gravity.
SLOW_WINDOW = 0.05
SLOW_FRACTION = 0.9


def stop_ids(recv_ns: int, detected_ns: int | None) -> dict[str, int]:
    """The stop's timestamps (CLOCK_MONOTONIC ns): at the plant, and at the decision if known."""
    ids = {"stop_received_ns": recv_ns}
    if detected_ns is not None:
        ids["detected_ns"] = detected_ns
        ids["detect_to_plant_ns"] = recv_ns - detected_ns
    return ids


class SafeStop:
    """One safe stop of a run, from its start at sample k0 to its completion."""

    def __init__(
        self,
        sim: SimConfig,
        reason: str,
        k0: int,
        substep: int,
        ids: dict[str, int],
        tripped: dict[int, tuple[int, float]],
        record: bool = True,
    ):
        """`tripped`: the axes braked by their watchdog before the stop, {j: (tick, q_lock rad)};
        `record`: keep the stop record (not for a stop that is complete at once)."""
        self.period, self.h = sim.period, sim.physics_substep
        self.timeout_s, self.rest_velocity = sim.safety.stop_timeout, sim.safety.rest_velocity
        self.sag_ticks = max(1, round(SAG_WINDOW / sim.period))
        self.slow_ticks = max(1, round(SLOW_WINDOW / sim.period))
        self.reason, self.k0, self.substep, self.ids = reason, k0, substep, ids
        self.braked_tick: list[int | None] = [None] * 6
        self.brake_cause: list[str | None] = [None] * 6
        self.q_at_brake: list[float | None] = [None] * 6
        for j, (k, q_lock) in tripped.items():
            self._braked(j, k, "watchdog", q_lock)
        self.timed_out = False  # the stop's time-out braked the axes still moving
        rows = math.ceil(sim.safety.stop_timeout / sim.period - 1e-9) + 10
        self.rec = Recorder(rows, STOP_FIELDS) if record else None
        self.complete = False
        self.status: dict[str, Any] = {}
        self._update_status()

    @classmethod
    def in_warm_start(cls, sim: SimConfig, reason: str, ids: dict[str, int], q_lock: np.ndarray) -> SafeStop:
        """A stop before the trajectory began: the arm is held at q(0) already; every brake
        engages (at `q_lock`, rad) and the stop is complete at once (complete_tick 0)."""
        stop = cls(sim, reason, 0, 0, ids, {}, record=False)
        for j in range(6):
            stop._braked(j, 0, "warm_start", float(q_lock[j]))
        stop.complete = True
        stop._update_status(complete_tick=0, q_end=q_lock)
        stop.status = {**stop.status, "note": "during the warm start: the arm was held at q(0)"}
        return stop

    @staticmethod
    def in_error_status(reason: str, k: int, q_end: np.ndarray) -> dict[str, Any]:
        """The status of a stop in ERROR (no loop to damp the axes with): every brake engaged at
        once at tick k, complete there, as fail-safe brakes would hold a real arm."""
        return {
            "reason": reason,
            "note": "in ERROR: every brake engaged at once",
            "started_tick": k,
            "braked_tick": [k] * 6,
            "complete_tick": k,
            "duration_s": 0.0,
            "q_end": [float(x) for x in q_end],
        }

    # -- the stop record -----------------------------------------------------------------------

    def row(self, k: int) -> int | None:
        """The stop record's row of tick k, None outside it (or without a record)."""
        row = k - self.k0
        return row if self.rec is not None and 0 <= row < self.rec.n else None

    def record_sample(self, k: int, q: np.ndarray, v: np.ndarray, q_meas: np.ndarray) -> None:
        row = self.row(k)
        if row is not None and self.rec is not None:
            self.rec["tick"][row], self.rec["q"][row], self.rec["v"][row] = k, q, v
            self.rec["q_meas"][row] = q_meas

    def record_publish(self, k: int, ns: int) -> None:
        row = self.row(k)
        if row is not None and self.rec is not None:
            self.rec["publish_ns"][row] = ns

    def record_period(self, k: int, braked: np.ndarray | None = None, tau: np.ndarray | None = None) -> None:
        """Period k's brakes as it starts and its mean torque (N·m), whichever is given."""
        row = self.row(k)
        if row is not None and self.rec is not None:
            if braked is not None:
                self.rec["braked"][row] = braked
            if tau is not None:
                self.rec["tau"][row] = tau

    def meta(self, k: int) -> dict[str, Any]:
        """stop.npz's meta at tick k (the plant's tick at deactivate)."""
        complete = self.status.get("complete_tick")
        return {
            "started_tick": self.k0,
            "started_substep": self.substep,
            "complete_tick": -1 if complete is None else complete,
            "rows": min(k - self.k0 + 1, self.rec.n if self.rec is not None else 0),
            "reason": self.reason,
        }

    # -- the check at a sample -----------------------------------------------------------------

    def check(
        self, k: int, v: np.ndarray, braked: np.ndarray, q_lock: np.ndarray, q: np.ndarray
    ) -> list[int]:
        """At sample k, with true velocities v (rad/s), angles q (rad), the brakes engaged and
        their lock angles: note the brakes the plant engaged in period k−1 (rest), and return
        the axes to brake now (rest, driven or out of time; the caller engages them). Sets
        `complete` when all six are braked and hold."""
        before = list(self.braked_tick)
        for j in range(6):  # engaged by the plant during the last period (rest reached)
            if braked[j] and self.braked_tick[j] is None:
                self._braked(j, k - 1, "rest", float(q_lock[j]))
        elapsed = (k - self.k0) * self.period - self.substep * self.h
        timeout = elapsed >= self.timeout_s - 1e-9 or self.row(k + 1) is None
        speed = np.abs(v)
        driven = self._driven(k, speed)
        brake = []
        for j in range(6):
            if braked[j]:
                continue
            if speed[j] < self.rest_velocity:
                cause = "rest"
            elif driven[j]:
                cause = "driven"  # gravity or coupling outdoes the damping: it would sag
            elif timeout:
                cause = "timeout"
                self.timed_out = True
            else:
                continue
            brake.append(j)
            self._braked(j, k, cause, float(q[j]))  # = its lock angle once the caller engages it
        now_braked = braked.copy()
        now_braked[brake] = True
        self.record_period(k, braked=now_braked)
        held = bool(np.all(speed < self.rest_velocity))
        if now_braked.all() and (held or self.row(k + 1) is None):
            self.complete = True
            self._update_status(complete_tick=k, q_end=q)
        elif self.braked_tick != before:
            self._update_status()
        return brake

    def _driven(self, k: int, speed: np.ndarray) -> np.ndarray:
        """The axes gravity or coupling drives at sample k (SAG_WINDOW, SLOW_WINDOW)."""
        row, sr = self.row(k), self.rec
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
        return driven

    def _braked(self, j: int, k: int, cause: str, q_lock: float) -> None:
        self.braked_tick[j], self.q_at_brake[j], self.brake_cause[j] = k, q_lock, cause

    def _update_status(self, complete_tick: int | None = None, q_end: np.ndarray | None = None) -> None:
        status: dict[str, Any] = {
            "reason": self.reason,
            "started_tick": self.k0,
            "braked_tick": list(self.braked_tick),
            "brake_cause": list(self.brake_cause),
            **self.ids,
        }
        if complete_tick is not None:
            assert q_end is not None
            status.update(
                complete_tick=complete_tick,
                duration_s=(complete_tick - self.k0) * self.period - self.substep * self.h,
                q_at_brake=list(self.q_at_brake),
                timed_out=self.timed_out,
                q_end=[float(x) for x in q_end],
            )
        self.status = status
