"""A joint's deadline misses, counted for its misses-in-a-row stop (joint_controllers.node).

`MissRow`: the row of misses that asks for a safe stop at max_consecutive_misses, with its
warm-up (realtime): a cold start (first calls, page faults, links warming) can miss many torques
in a row although nothing is wrong, so the row counts only once the joint is warm, WARM_ON_TIME
torques in a row on time or WARM_MAX_S after its first sample, whichever comes first. Misses
before that are `warmup_misses`; misses of a host stall are `stall_misses`; neither adds to the
row. Lockstep is warm from tick 0.

`PlantSchedule`: whether the plant published a sample overdue (catching up after a stall of its
own host), from the sample's send time and its tick's due time.

Both are pure (the caller gives the clock) and do no allocation: each call is one per tick.
"""

from __future__ import annotations

#: Realtime: the misses-in-a-row stop counts once this many torques in a row were on time ...
WARM_ON_TIME = 50
#: ... or this long after the joint's first sample of the run, s.
WARM_MAX_S = 2.0


class MissRow:
    """The misses in a row of one run, and whether the joint is warm (module docstring).

    Per tick: `sampled` at its sample, then `on_time` (τ(k) came by its deadline) or `miss`.
    `consecutive` is the row: the caller stops the arm when it reaches max_consecutive_misses.
    """

    __slots__ = ("warm", "on_time_in_a_row", "consecutive", "first_sample_ns")

    def __init__(self, warm: bool):
        self.warm = warm  # lockstep: warm from tick 0
        self.on_time_in_a_row = 0
        self.consecutive = 0
        self.first_sample_ns: int | None = None  # CLOCK_MONOTONIC ns of the run's first sample

    def sampled(self, recv_ns: int) -> None:
        """A sample of the run, received at recv_ns (the first starts the WARM_MAX_S clock)."""
        if self.first_sample_ns is None:
            self.first_sample_ns = recv_ns

    def on_time(self) -> None:
        """τ(k) came on time: the row ends; WARM_ON_TIME of them in a row make the joint warm."""
        self.consecutive = 0
        self.on_time_in_a_row += 1
        if self.on_time_in_a_row >= WARM_ON_TIME:
            self.warm = True

    def miss(self, now_ns: int, host_stalled: bool) -> str | None:
        """A deadline miss at CLOCK_MONOTONIC now_ns. Returns the counter it is counted in
        apart, "stall_misses" (host_stalled) or "warmup_misses" (not warm yet), or None: it
        added one to the row (`consecutive`)."""
        self.on_time_in_a_row = 0
        if not self.warm and self.first_sample_ns is not None:
            self.warm = now_ns - self.first_sample_ns >= WARM_MAX_S * 1e9
        if host_stalled:
            return "stall_misses"
        if not self.warm:
            return "warmup_misses"
        self.consecutive += 1
        return None


class PlantSchedule:
    """Realtime: the plant's sample schedule as a joint sees it, wire tick K due at t0 + K·T.

    t0 (`t0_ns`, CLOCK_MONOTONIC ns) is the earliest send − K·T seen; a sample sent more than
    overrun_threshold · T (`late_ns`) after its due time came out overdue: the plant caught up
    after a stall of its own host. The ticks around such a stall miss their torques for a reason
    that is the host's, not the links' or the dynamics server's: their misses are counted apart
    (stall_misses), as the plant's amplifier watchdog does not count such ticks.
    """

    __slots__ = ("late_ns", "t0_ns")

    def __init__(self, overrun_threshold: float, period: float):
        self.late_ns = overrun_threshold * period * 1e9
        self.t0_ns: int | None = None

    def overdue(self, send_ns: int, sample_time: float) -> bool:
        """The sample of trajectory time sample_time (s, = K·T), sent at send_ns, is overdue."""
        t0 = send_ns - round(sample_time * 1e9)
        if self.t0_ns is None or t0 < self.t0_ns:
            self.t0_ns = t0
        return t0 - self.t0_ns > self.late_ns
