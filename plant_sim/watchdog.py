"""The amplifier watchdog: which axes trip, at which tick, for want of a usable command.

A pure core: no clock, no transport. Its inputs are tick numbers and events (a usable command of
axis j for tick k; an unusable input, LOST or bad, of the current lockstep tick; a realtime sample
published on time or late); its output is the axes due to trip at a tick. The caller engages their
brakes and reports each trip back (`trip`), in turn (plant_sim.node).

Rule (safety.watchdog_ticks = M > 0; M = 0 disarms it). An axis trips after M consecutive ticks
without a usable command:

  lockstep  ticks k−M..k−1 all LOST or bad: checked after period k−1 (`lockstep(k, braked)`).
  realtime  at sample k, more than M samples published on time came after the axis's newest
            usable command (`realtime(k, braked)`). A sample published late, catching up after a
            stall of the plant's own host (an overrun), does not count: the joints, on the same
            host, could not answer it in time either.

An axis already braked is never tripped (again). `trips` ({"joint number": tick tripped}) is
replaced, never mutated, so a reader on another thread sees a whole dict.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


class AmplifierWatchdog:
    """The six amplifiers' watchdogs over one run (reset by making a new one)."""

    def __init__(self, watchdog_ticks: int):
        self.m = watchdog_ticks
        # per axis, as Python lists (written from the tick path: a numpy scalar costs more)
        self.newest_usable = [-1] * 6  # newest tick with a usable command, per axis
        self.on_time_samples: list[int] = []  # realtime: samples 0..k published on time, at k
        self.tick_unusable = [False] * 6  # lockstep: tick k's input was LOST or bad
        self.missing_run = [0] * 6  # lockstep: consecutive unusable ticks
        self.trips: dict[str, int] = {}  # "joint number" → tick its watchdog tripped

    def usable(self, j: int, k: int) -> None:
        """Axis j (0-based) took a usable command of tick k."""
        self.newest_usable[j] = k

    def unusable(self, j: int) -> None:
        """Lockstep: axis j's input of the current tick arrived LOST or bad."""
        self.tick_unusable[j] = True

    def new_tick(self) -> None:
        """Lockstep: the current tick's sample is out; no input of it has arrived yet."""
        self.tick_unusable[:] = (False,) * 6

    def sample(self, on_time: bool) -> None:
        """Realtime: the next sample (k = the number of samples so far) was published, on time or
        late (an overrun)."""
        so_far = self.on_time_samples[-1] if self.on_time_samples else 0
        self.on_time_samples.append(so_far + (1 if on_time else 0))

    def lockstep(self, k: int, braked: np.ndarray) -> list[int]:
        """After period k−1: the axes (0-based, not `braked`) whose last M inputs were unusable:
        due to trip at tick k (the caller then calls `trip`)."""
        out = []
        for j in range(6):
            if braked[j]:
                continue
            self.missing_run[j] = self.missing_run[j] + 1 if self.tick_unusable[j] else 0
            if self.m and self.missing_run[j] >= self.m:
                out.append(j)
        return out

    def realtime(self, k: int, braked: Sequence[bool]) -> list[int]:
        """At sample k: the axes (0-based, not `braked`) with more than M on-time samples after
        their newest usable command: due to trip at tick k. Samples not yet reported by `sample`
        count as on time."""
        if not self.m:
            return []
        on_time = self.on_time_samples
        now = on_time[k] if k < len(on_time) else k + 1
        out = []
        for j in range(6):
            newest = self.newest_usable[j]
            since = now - (on_time[newest] if 0 <= newest < len(on_time) else newest + 1)
            if not braked[j] and since > self.m:
                out.append(j)
        return out

    def trip(self, j: int, k: int) -> None:
        """Axis j tripped at tick k (the caller braked it): `trips` says so."""
        self.trips = {**self.trips, str(j + 1): k}
