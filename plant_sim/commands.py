"""The amplifiers' command intake: which COMMAND or LOST is joint j's input of tick k, and how
it is taken (plant_sim.node feeds it the messages; no transport here).

Unusable commands. A LOST of a COMMAND (lockstep: the fault layer's stand-in for a dropped one)
or a COMMAND whose τ is NaN or ±inf is not taken: the amplifier keeps holding its last torque
(no new event). Either counts as joint j's input of tick k (the lockstep tick can advance) and
is counted: `lost_commands`, `bad_commands`. A finite τ beyond the limit is clamped, as always.
A COMMAND whose header contradicts its key or itself (a damaged message that still decodes:
joint ≠ the key's, sample_time ≠ k·T, sim_time not in [k·T, k·T + MAX_COMMAND_LATENCY]) is bad
too, counted also in `corrupt_commands`, and filed under the key's joint and its sample's tick
(`addressee`). A command for an axis its watchdog braked is counted in `commands_to_braked`
and not taken (0 N·m recorded).

When a usable command takes effect (an event (absolute substep, τ) in `pending`):

  lockstep  at simulated time max(its sim_time, kT + compute_delay), rounded up to a physics
            substep; a later instant falls into a later period. Late if that is more than
            apply_deadline after its sample.
  realtime  at the substep of its arrival after the published sample; late if it arrived more
            than apply_deadline after its sample was published.

What is taken is recorded in the plant record's COMMAND_FIELDS (plant_sim.records): a usable
command's cell whole, in place (PlantRecorder.command: one struct.pack_into); the rare inputs
(LOST, bad, for a braked axis) field by field through the record's columns.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from bus.model.config import SimConfig
from bus.wire.messages import (
    FLAG_FALLBACK,
    FLAG_SATURATED,
    LATENCY_NOT_MEASURED,
)
from plant_sim.plant import Plant
from plant_sim.records import COMMAND_FIELDS, PlantRecorder
from plant_sim.watchdog import AmplifierWatchdog

Stamps = tuple[int, int, int]  # (send_ns, recv_ns, publish_ns of the sample answered)
Clock = Callable[[], int]  # CLOCK_MONOTONIC ns now

#: A COMMAND whose sim_time is more than this after its sample (s) is damaged, not late.
MAX_COMMAND_LATENCY = 1.0


def cmd_latency_ns(recv_ns: int, send_ns: int) -> int:
    """A command's hop, recv_ns − send_ns; LATENCY_NOT_MEASURED without a send time or for one
    past int64's range (a damaged send_ns)."""
    latency = recv_ns - send_ns if send_ns else LATENCY_NOT_MEASURED
    return latency if abs(latency) < 2**62 else LATENCY_NOT_MEASURED


@functools.lru_cache(maxsize=64)  # (six keys a run; a bound against keys a hostile peer makes up)
def key_joint(key: str) -> int | None:
    """The 0-based joint a command key names (…/command/{j}, 1-based), None if it names none."""
    try:
        return int(key.rsplit("/", 1)[1]) - 1
    except ValueError:
        return None


def addressee(
    j_key: int | None,
    j: int,
    k: int,
    sample_time: float,
    sim_time: float | None,
    period: float,
    base: int,
    newest_cmd_tick: list[int],
    k_now: int,
) -> tuple[int, int, bool]:
    """(joint, row tick, corrupt) of a COMMAND or LOST that arrived on the key of joint j_key
    (0-based; None: a key naming no joint) with header joint j, wire tick k, sample_time and
    (a COMMAND; None for a LOST) sim_time, for a plant at row k_now whose row 0 is wire tick
    `base`; newest_cmd_tick: each joint's newest row with an input.

    A damaged message can still decode (bus.transports.faults: one bit flipped). The key names the
    joint; the header must agree, carry sample_time = k·T, and (a COMMAND) a sim_time in
    [k·T, k·T + MAX_COMMAND_LATENCY]. One flipped field is then found and the message is
    "corrupt" (held like a non-finite τ): a wrong joint → the key's; a wrong k → the tick of
    its sample_time if that is a tick the joint still owes (so the lockstep tick it answers
    is not left waiting)."""
    corrupt = False  # k: the wire tick until the end
    if j_key is not None and j != j_key and 0 <= j_key < 6:
        j, corrupt = j_key, True
    tol = 1e-6 * period
    if not abs(sample_time - k * period) <= tol:
        corrupt = True
        if math.isfinite(sample_time) and 0.0 <= sample_time < 2.0**32 * period:
            k_rec = round(sample_time / period)
            due = newest_cmd_tick[j] + base < k_rec <= k_now + base  # a tick it still owes
            if abs(k_rec * period - sample_time) <= tol and due:
                k = k_rec  # k was the damaged field (an exponent flip of sample_time is not)
    if sim_time is not None and not (
        -tol <= sim_time - k * period <= MAX_COMMAND_LATENCY  # also False for NaN
    ):
        corrupt = True
    return j, k - base, corrupt


class CommandIntake:
    """The six amplifiers' inputs over one run: what each took, when, and which are in for the
    current tick. Writes the plant record's command fields (plant_sim.records.PLANT_FIELDS)."""

    def __init__(
        self,
        sim: SimConfig,
        lockstep: bool,
        plant: Plant,
        watchdog: AmplifierWatchdog,
        counters: dict[str, int],
    ):
        self.sim, self.lockstep, self.plant, self.watchdog = sim, lockstep, plant, watchdog
        self.counters = counters
        self.n_sub = sim.substeps_per_tick
        self.h_ns = round(sim.physics_substep * 1e9)
        self.pending: list[list[tuple[int, float]]] = [[] for _ in range(6)]  # (absolute substep, τ)
        # per joint, as Python lists (read and written six times a tick: a numpy scalar costs more)
        self.got = [False] * 6  # joint j's input of the current tick is in
        self.newest_cmd_tick = [-1] * 6  # newest tick with a command or LOST (dups are stale)
        self.last_tau = [0.0] * 6  # the torque each amplifier last took, N·m
        self.fallbacks_per_joint = np.zeros(6, dtype=np.int64)  # fallback commands taken, by joint
        self.row_k = -1  # the current tick (new_tick), recorded in `rec`
        self.rec: PlantRecorder | None = None

    @staticmethod
    def row_of(kc: int, rec: PlantRecorder) -> dict[str, Any]:
        """Tick kc's COMMAND_FIELDS in `rec`, each its (6,) row of the column (a numpy view:
        written through), for the inputs recorded field by field."""
        return {f: rec.arrays[f][kc] for f in COMMAND_FIELDS}

    def owes(self, j: int, kc: int, k: int) -> bool:
        """Whether an input of tick kc is joint j's next (else it is stale: counted, not taken);
        it is marked in (newest_cmd_tick) when it is."""
        if j >= 6 or kc <= self.newest_cmd_tick[j] or kc > k:
            self.counters["stale_commands"] += 1
            return False
        self.newest_cmd_tick[j] = kc
        return True

    def take_lost(self, j: int, kc: int, k: int, rec: PlantRecorder) -> bool:
        """A LOST of joint j's command of tick kc (`addressee`), the plant at tick k: held.
        True when this completes the inputs of tick k (lockstep: the period can be integrated)."""
        if not self.owes(j, kc, k):
            return False
        self.counters["lost_commands"] += 1
        row = self.row_of(kc, rec)
        row["lost"][j] = 1.0
        return self._hold(j, kc, k, row)

    def take(
        self,
        j: int,
        kc: int,
        corrupt: bool,
        tau_cmd: float,
        flags: int,
        times: tuple[float, float | None, int, int],
        k: int,
        rec: PlantRecorder,
        last_publish_ns: int,
        apply_deadline: float,
        now_ns: Callable[[], int],
    ) -> bool:
        """A COMMAND τ_cmd (N·m) with `flags` for joint j's tick kc, corrupt or not (`addressee`),
        times = (its sample_time, sim_time (s), send_ns, recv_ns: its arrival, CLOCK_MONOTONIC
        ns), with the plant at tick k, its last sample out at last_publish_ns; now_ns reads the
        clock for the realtime apply instant. A usable one is in the amplifier (`pending`) and
        stamped applied before anything of it is recorded. True when this completes the inputs
        of tick k (lockstep: the period can be integrated)."""
        if not self.owes(j, kc, k):
            return False
        sample_time, sim_time, send_ns, recv_ns = times
        if corrupt or not math.isfinite(tau_cmd) or self.plant.is_braked(j):
            return self._not_applied(j, kc, k, corrupt, tau_cmd, flags, recv_ns, send_ns, rec)
        lockstep = self.lockstep
        tau = self.plant.clamp_one(j, tau_cmd)
        if lockstep:
            assert sim_time is not None  # (a COMMAND's; only a LOST has none)
            t_apply = max(sim_time, sample_time + self.sim.compute_delay)
            substep = math.ceil(t_apply / self.sim.physics_substep - 1e-9)
            late = t_apply - sample_time > apply_deadline + 1e-12
        else:
            substep = k * self.n_sub + max(0, math.ceil((recv_ns - last_publish_ns) / self.h_ns))
            published_ns = last_publish_ns if kc == k else int(rec["publish_ns"][kc])
            late = (recv_ns - published_ns) > apply_deadline * 1e9
        self.pending[j].append((substep, tau))  # taken: the amplifier holds τ from `substep` on
        applied_ns = recv_ns if lockstep else now_ns()  # (its records after)
        self.last_tau[j] = tau
        self.counters["commands"] += 1
        self.watchdog.usable(j, kc)
        if late:
            self.counters["late_commands"] += 1
        fallback = flags & FLAG_FALLBACK
        if fallback:
            self.fallbacks_per_joint[j] += 1
        latency, at = cmd_latency_ns(recv_ns, send_ns), substep - kc * self.n_sub
        marks = (1.0 if late else 0.0, 1.0 if fallback else 0.0, 1.0 if flags & FLAG_SATURATED else 0.0)
        rec.command(kc, j, recv_ns, latency, applied_ns, tau, at, *marks)  # (late, fallback, saturated)
        return self._taken(j, kc, k)

    def take_current(
        self, j: int, k: int, tau_cmd: float, flags: int, ns: Stamps, apply_deadline: float, now_ns: Clock
    ) -> bool:
        """Realtime's common input in one frame: a COMMAND τ_cmd (N·m, `flags`) of joint j for
        the current tick k whose header `addressee` found sound, ns = (its send_ns, its recv_ns,
        the sample's publish instant; CLOCK_MONOTONIC ns). Taken as `take` takes it, to the bit
        (the same event, records, counters), and True, if it is j's next input, τ_cmd finite
        and the axis not braked; else nothing is done and False (then `take` judges it)."""
        newest, plant, rec = self.newest_cmd_tick, self.plant, self.rec
        if self.lockstep or k != self.row_k or k <= newest[j] or not math.isfinite(tau_cmd) or rec is None:
            return False
        if plant.is_braked(j):
            return False
        newest[j] = k
        lim = plant.tau_max_floats[j]
        tau = min(max(tau_cmd, -lim), lim)  # (Plant.clamp_one of a finite τ)
        send_ns, recv_ns, publish_ns = ns
        apply_substep = max(0, math.ceil((recv_ns - publish_ns) / self.h_ns))
        self.pending[j].append((k * self.n_sub + apply_substep, tau))  # in the amplifier from then
        applied_ns = now_ns()  # (its records after)
        self.last_tau[j] = tau
        self.counters["commands"] += 1
        self.watchdog.newest_usable[j] = k  # (AmplifierWatchdog.usable)
        late = (recv_ns - publish_ns) > apply_deadline * 1e9
        self.counters["late_commands"] += late
        fallback = flags & FLAG_FALLBACK
        if fallback:
            self.fallbacks_per_joint[j] += 1
        latency = recv_ns - send_ns if send_ns else LATENCY_NOT_MEASURED  # (cmd_latency_ns, inline)
        rec.command(
            k,
            j,
            recv_ns,
            latency if abs(latency) < 2**62 else LATENCY_NOT_MEASURED,
            applied_ns,
            tau,
            apply_substep,
            1.0 if late else 0.0,
            1.0 if fallback else 0.0,
            1.0 if flags & FLAG_SATURATED else 0.0,
        )
        self.got[j] = True
        return True

    def _not_applied(
        self,
        j: int,
        kc: int,
        k: int,
        corrupt: bool,
        tau_cmd: float,
        flags: int,
        recv_ns: int,
        send_ns: int,
        rec: PlantRecorder,
    ) -> bool:
        """Joint j's command of tick kc that no amplifier takes: a bad one (corrupt or a
        non-finite τ: held) or one for a braked axis (0 N·m recorded)."""
        row = self.row_of(kc, rec)
        self._record_arrival(j, row, recv_ns, send_ns)
        if corrupt or not math.isfinite(tau_cmd):
            self.counters["bad_commands"] += 1
            if corrupt:
                self.counters["corrupt_commands"] += 1
            row["bad"][j] = 1.0
            return self._hold(j, kc, k, row)
        self.counters["commands"] += 1
        self.watchdog.usable(j, kc)
        self.counters["commands_to_braked"] += 1  # the amplifier is off for good this run
        row["tau"][j] = 0.0
        self._record_flags(j, row, flags)
        return self._taken(j, kc, k)

    @staticmethod
    def _record_arrival(j: int, row: dict[str, Any], recv_ns: int, send_ns: int) -> None:
        row["cmd_recv_ns"][j] = recv_ns
        row["cmd_latency_ns"][j] = cmd_latency_ns(recv_ns, send_ns)

    def _record_flags(self, j: int, row: dict[str, Any], flags: int) -> None:
        """The flags of joint j's usable command in its tick's `row`: fallback (counted per
        joint, as the live view shows them), saturated."""
        fallback = flags & FLAG_FALLBACK
        row["fallback"][j] = 1.0 if fallback else 0.0
        if fallback:
            self.fallbacks_per_joint[j] += 1
        row["saturated"][j] = 1.0 if flags & FLAG_SATURATED else 0.0

    def _hold(self, j: int, kc: int, k: int, row: dict[str, Any]) -> bool:
        """Joint j's input of tick kc is unusable (LOST or non-finite): the amplifier holds."""
        row["tau"][j] = 0.0 if self.plant.is_braked(j) else self.last_tau[j]
        if kc == k:
            self.watchdog.unusable(j)
        return self._taken(j, kc, k)

    def _taken(self, j: int, kc: int, k: int) -> bool:
        if kc == k and not self.got[j]:
            self.got[j] = True
            return all(self.got)
        return False

    def new_tick(self, k: int, rec: PlantRecorder) -> None:
        """Tick k's sample goes out (its inputs into `rec`); no input of tick k is in (braked
        axes' neither)."""
        self.row_k, self.rec = k, rec
        self.got[:] = (False,) * 6

    def events(self, k: int) -> list[list[tuple[int, float]]]:
        """Period k's amplifier events, (substep within the period, τ) per joint, taken out of
        `pending` (an event due before the period takes effect at its substep 0)."""
        start, end = k * self.n_sub, (k + 1) * self.n_sub
        events: list[list[tuple[int, float]]] = []
        pending = self.pending
        for j in range(6):
            ev = pending[j]
            if len(ev) == 1 and ev[0][0] < end:  # the common case: the tick's one command, due
                s, tau = ev[0]
                events.append([(s - start if s > start else 0, tau)])
                pending[j] = []
                continue
            events.append([(max(0, s - start), tau) for s, tau in ev if s < end])
            pending[j] = [(s, tau) for s, tau in ev if s >= end]
        return events

    def stop_events(self, k: int, first: bool) -> list[list[tuple[int, float]]]:
        """Period k of a safe stop: in its first period the events before the stop's substep
        stand (`cut` dropped the rest), later none; `pending` is emptied."""
        start = k * self.n_sub
        events: list[list[tuple[int, float]]] = [[] for _ in range(6)]
        if first:
            events = [
                [(max(0, s - start), tau) for s, tau in ev if s < start + self.n_sub] for ev in self.pending
            ]
        self.pending = [[] for _ in range(6)]
        return events

    def cut(self, substep: int) -> None:
        """A safe stop from absolute substep `substep` on: drop the events due from then."""
        self.pending = [[(s, tau) for s, tau in ev if s < substep] for ev in self.pending]

    def trip(self, j: int) -> None:
        """Axis j's watchdog braked it: its amplifier is off (no events, 0 N·m held)."""
        self.pending[j] = []
        self.last_tau[j] = 0.0
