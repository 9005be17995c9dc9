"""The realtime warm start: when the loop is warm, and which wire tick is the trajectory's tick 0.

A pure core: no clock, no transport. plant_sim.node publishes the held samples and tells it when
(`published`), passes on each command of a warm-start tick (`command`) and closes each held
sample at the next sample instant (`close`).

Activated (realtime only), the plant first runs the loop at its period with the arm held at q(0)
(no physics: as if braked): it publishes held samples, ticks 0, 1, 2, … on the wire, and watches
the six commands of each. Once WARM_ON_TIME ticks in a row had all six applied within
apply_deadline (or after WARM_MAX_S), it names the start tick s (WARM_LEAD_S ahead) in STATUS
"warm_start" {"start_tick", "seconds", "ended_by": "on_time" | "limit", "on_time_in_a_row"}
(`status`) and, once, on the key `start`, where the joints and the dynamics server take s from
(bus.node.warm_start_tick; the heartbeats are not theirs to read). Wire tick s is the
trajectory's tick 0: the wire tick runs on through the warm start (CAN's 16-bit tick unwrap and
replay checks rely on that) and each node files wire tick K under row K − s of its records.
Warm-up ticks are neither recorded, nor scored, nor counted as misses (their commands only in
`warm_start_commands`), and the amplifier watchdog is not armed yet. A safe stop during the warm
start is complete at once (plant_sim.safe_stop.SafeStop.in_warm_start). Lockstep has no warm
start (s = 0): bit for bit the reference.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from bus.node import WARM_MAX_S, warm_start_lead

#: The trajectory's tick 0 waits for this many ticks in a row whose six commands were all
#: applied on time (the whole loop warm: first calls, page faults, links), or for WARM_MAX_S,
#: whichever comes first, and then comes warm_start_lead ticks later (bus.node: WARM_LEAD_S, at
#: least WARM_LEAD_TICKS ticks): the start tick goes out in the plant's STATUS, and every node
#: must have it before that sample (a joint past bus.node.latest_start_tick without it stops).
WARM_ON_TIME = 50


class WarmStart:
    """One warm start: the held sample's wire tick `k`, the on-time run, the start tick once named."""

    def __init__(self, period: float):
        self.period = period  # s
        self.k = 0  # wire tick of the held sample
        self.sample_out = False  # held sample k has been published
        self.publish_ns = 0  # when it was (CLOCK_MONOTONIC ns)
        self.on_time = np.zeros(6, dtype=bool)  # joint j's command of k applied on time
        self.in_a_row = 0  # ticks in a row with all six on time
        self.start_tick: int | None = None  # s, once named
        self.status: dict[str, Any] | None = None  # STATUS "warm_start", once named

    def published(self, now_ns: int) -> None:
        """Held sample k went out at now_ns; none of its commands is in yet."""
        self.on_time[:] = False
        self.sample_out, self.publish_ns = True, now_ns

    def command(
        self, key_joint: int | None, joint: int, k: int, tau: float, recv_ns: int, apply_deadline: float
    ) -> None:
        """A COMMAND (joint `joint`, tick k, τ N·m) that arrived at recv_ns on joint key_joint's
        key: on time if it is for the held sample out now, usable, and in within apply_deadline
        (s) of it; never taken (the arm is held)."""
        if not self.sample_out or key_joint is None:
            return
        on_time = recv_ns - self.publish_ns <= apply_deadline * 1e9
        if 0 <= key_joint < 6 and joint == key_joint and k == self.k and math.isfinite(tau) and on_time:
            self.on_time[key_joint] = True

    def close(self) -> bool:
        """The held sample's period is over: count its tick, move on to the next. True when this
        names the start tick (`start_tick`, `status`): say it now."""
        self.in_a_row = self.in_a_row + 1 if self.on_time.all() else 0
        self.k += 1
        self.sample_out = False
        if self.start_tick is not None:
            return False
        warm = self.in_a_row >= WARM_ON_TIME
        if not (warm or self.k * self.period >= WARM_MAX_S - 1e-9):
            return False
        start = self.start_tick = self.k + warm_start_lead(self.period)
        self.status = {
            "start_tick": start,
            "seconds": round(start * self.period, 6),
            "ended_by": "on_time" if warm else "limit",
            "on_time_in_a_row": self.in_a_row,
        }
        return True

    @property
    def over(self) -> bool:
        """The next sample is wire tick s: the trajectory's row 0."""
        return self.start_tick is not None and self.k >= self.start_tick
