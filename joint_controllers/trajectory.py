"""A joint's trajectory as it arrives: SEGMENT messages on ddarm/fieldbus/segment/{j}, sent by
the supervisor ahead of time (while the joint is INACTIVE), `expected` of them by index, the
count named at configure. Complete, they are the joint's SegmentTable (bus.model.segments)."""

from __future__ import annotations

from typing import Any

from bus.model.segments import Segment, SegmentTable
from bus.wire.messages import SegmentMsg


class TrajectorySegments:
    """The segments of joint `joint` (0-based) received so far for one run. Not on the tick path."""

    def __init__(self, joint: int, expected: int = -1):
        self.joint = joint
        self.expected = expected  # how many the run has (CONTROL configure); -1: not configured
        self.by_index: dict[int, Segment] = {}

    def add(self, msg: SegmentMsg) -> bool:
        """Keep msg's segment if it is this joint's (a resent index replaces it). True if this
        joint's segment and the trajectory is complete with it."""
        if msg.segment.joint != self.joint:
            return False
        self.by_index[msg.index] = msg.segment
        return len(self.by_index) == self.expected

    def table(self) -> SegmentTable:
        """The trajectory in index order; RuntimeError if a segment is missing."""
        if len(self.by_index) != self.expected:
            raise RuntimeError(f"has {len(self.by_index)} of {self.expected} trajectory segments")
        return SegmentTable([self.by_index[i] for i in sorted(self.by_index)])

    def status(self) -> dict[str, Any]:
        """For STATUS: {"segments": received, "expected_segments": expected}."""
        return {"segments": len(self.by_index), "expected_segments": self.expected}
