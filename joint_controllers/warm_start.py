"""Where a joint's trajectory starts on the wire: the realtime warm start (joint_controllers.node).

Until the plant names the start tick s (its STATUS on `start`, plant_sim.node), and for wire
ticks below s, a sample is a warm-start tick: the joint runs its loop on a position hold at q(0)
and records nothing. Wire tick K ≥ s is row K − s of the records. A start tick named after the
joint has handled its sample (too late to start on it) is a fault, and so is a warm-start sample
of the latest start tick the plant names (bus.node.latest_start_tick) or later with no name
yet: the name came too late, or never will (a link that delivers seconds late). Lockstep has no
warm start: row k is wire tick k.
"""

from __future__ import annotations

#: A warm-start tick waiting for its τ: (wire k, sample_time s, sim_time s, deadline in
#: CLOCK_MONOTONIC ns, τ_IJC N·m: the fallback at the deadline)
WarmTick = tuple[int, float, float, int, float]


class WarmStart:
    """The start tick of one run and the warm-start ticks before it. Pure: the node sends."""

    __slots__ = ("base", "last_k", "pending", "latest_start")

    def __init__(self, lockstep: bool, latest_start: int):
        self.base: int | None = 0 if lockstep else None  # wire tick of row 0; None: not named yet
        self.last_k: int | None = None  # newest warm-start sample handled (wire tick)
        self.pending: WarmTick | None = None  # the warm-start tick waiting for τ, if any
        self.latest_start = latest_start  # the latest start tick the plant names (wire tick)

    def unnamed(self, k: int) -> bool:
        """A warm-start sample of wire tick k, the latest start tick or later, and no start named:
        the name is lost or late (a fault: the joint would hold the arm for the whole run)."""
        return self.base is None and k >= self.latest_start

    def name_start(self, start: int) -> int | None:
        """The plant named `start` (only the first naming counts): wire tick `start` is row 0.
        Returns the warm-start tick handled at or past it (too late to start on: a fault), or None."""
        if self.base is not None:
            return None
        self.base = start
        if self.last_k is not None and self.last_k >= start:
            return self.last_k
        return None

    def take(self, k: int) -> bool:
        """A warm-start sample of wire tick k: True if new (now the newest handled), False if a
        tick at or before the newest handled (replayed or duplicated: never twice)."""
        if self.last_k is not None and k <= self.last_k:
            return False
        self.last_k = k
        return True
