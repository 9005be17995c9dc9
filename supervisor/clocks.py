"""Each node's CLOCK_MONOTONIC offset from the supervisor's, by round trips (NTP's way):

    offset = t_node − (t_sent + t_back) / 2    (ns)

from the probe with the smallest round trip rtt = t_back − t_sent; its error is at most rtt / 2.
A probe is CONTROL clock (seq, t0); each node answers on its STATUS (clock_seq, clock_node).
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from bus.wire.control_plane import Status
from supervisor.failures import StepTimeout

if TYPE_CHECKING:
    from supervisor.node import SupervisorNode

__all__ = ["ClockProbes"]


class ClockProbes:
    """The probe in flight (`seq`) and its replies (node → (t_node, t_back) ns)."""

    def __init__(self) -> None:
        self.seq: int | None = None
        self.replies: dict[str, tuple[int, int]] = {}

    def on_status(self, node: str, body: Status, now_ns: int) -> None:
        """A STATUS that arrived at `now_ns`: a reply if it answers the probe in flight."""
        if body.clock_seq is not None and body.clock_seq == self.seq and body.clock_node is not None:
            self.replies[node] = (body.clock_node, now_ns)

    def measure(self, sup: SupervisorNode, probes: int, offsets: dict[str, tuple[int, int]]) -> None:
        """`probes` rounds answered by every node, each node's best kept in `offsets`
        (node → (offset_ns, rtt_ns)) as they come.
        A probe sent while peers' subscriptions are still propagating (a slow host just after
        the mesh formed) can miss a node: it is sent again, as a new probe, up to 10 times."""
        seq, rounds, attempts = 0, 0, 0
        while rounds < probes:
            seq, attempts = seq + 1, attempts + 1
            t0 = time.monotonic_ns()
            self.replies = {}
            self.seq = seq
            sup.send("clock", seq=seq, t0=t0)
            try:
                sup.pump(lambda: len(self.replies) == len(sup.nodes), 2.0, "clock probe replies")
            except StepTimeout:
                if attempts >= probes + 10:
                    raise
                continue
            rounds += 1
            for node, (t_node, t_back) in self.replies.items():
                rtt, offset = t_back - t0, t_node - (t0 + t_back) // 2
                if node not in offsets or rtt < offsets[node][1]:
                    offsets[node] = (offset, rtt)
