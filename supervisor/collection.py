"""The nodes' telemetry files, as they come over the bus after a deactivate.

A node puts its files (TELEMETRY, on its own key) before its deactivate ack, whose STATUS lists
them. The supervisor waits for the ack of every node and every file it lists; a file listed but
still not in TELEMETRY_REASK_S (wall) after the ack is asked for again (CONTROL
resend_telemetry to that node: a starved host's link can lapse with it in flight), and again
every TELEMETRY_REASK_S.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from bus.wire.messages import TelemetryMsg
from supervisor.failures import StepTimeout
from supervisor.telemetry import store_telemetry

if TYPE_CHECKING:
    from supervisor.node import SupervisorNode

__all__ = ["TELEMETRY_REASK_S", "TelemetryCollection"]

TELEMETRY_REASK_S = 3.0  # a node's file not in this long after its deactivate ack: ask again


class TelemetryCollection:
    """The files each node's deactivate ack listed (`expected`: node → names) and those that
    arrived (`received`: (node, label) → names, written under telemetry_dir/label)."""

    def __init__(self, telemetry_dir: str | Path):
        self.telemetry_dir = Path(telemetry_dir)
        self.expected: dict[str, list[str]] = {}
        self.received: dict[tuple[str, str], set[str]] = {}

    def store(self, msg: TelemetryMsg) -> None:
        """Write a file that arrived, and note it."""
        store_telemetry(msg, self.telemetry_dir)
        self.received.setdefault((msg.node, msg.label), set()).add(msg.file)

    def missing(self, node: str, label: str) -> list[str]:
        """The files `node`'s ack listed that have not arrived for `label`, sorted."""
        return sorted(set(self.expected[node]) - self.received.get((node, label), set()))

    def collect(
        self, sup: SupervisorNode, nodes: Sequence[str], run_index: int, label: str, timeout: float, what: str
    ) -> None:
        """Pump `sup` until every node in `nodes` acknowledged deactivate `run_index` and each
        file it lists is in (asking again as the module docstring says); StepTimeout after
        `timeout` (s, scaled by runtime.timeout_scale) in all, naming what is missing."""
        done = sup.deactivated(nodes, run_index, label)
        scale = sup.runtime.timeout_scale
        end = time.monotonic() + timeout * scale
        asked: dict[str, float] = {}  # node → when its files were last asked for again
        while True:
            left = end - time.monotonic()
            try:
                sup.pump(done, max(0.0, min(0.5, left)) / scale, what)
                return
            except StepTimeout:
                if left <= 0.5:
                    missing = self._missing_text(sup, nodes, run_index, label)
                    raise StepTimeout(
                        f"timed out after {timeout * scale:g} s waiting for {what} (missing: {missing})"
                    ) from None
            self._ask_again(sup, nodes, run_index, label, asked)

    def _ask_again(
        self, sup: SupervisorNode, nodes: Sequence[str], run_index: int, label: str, asked: dict[str, float]
    ) -> None:
        """resend_telemetry to each node that acked TELEMETRY_REASK_S ago (or was asked that
        long ago) and whose files are not all in."""
        now = time.monotonic()
        for node in nodes:
            acked = sup.acks.get(node) == ("deactivate", run_index)
            since = max(sup.ack_seen.get(node, now), asked.get(node, 0.0))
            if not acked or now - since < TELEMETRY_REASK_S:
                continue
            files = self.missing(node, label)
            if files:
                print(
                    f"supervisor: {node}'s {', '.join(files)} not in {now - sup.ack_seen[node]:.1f} s "
                    "after its ack: asked again",
                    file=sys.stderr,
                    flush=True,
                )
                sup.send("resend_telemetry", nodes=[node], label=label, files=files)
                asked[node] = now

    def _missing_text(self, sup: SupervisorNode, nodes: Sequence[str], run_index: int, label: str) -> str:
        out = []
        for node in nodes:
            if sup.acks.get(node) != ("deactivate", run_index):
                out.append(f"{node}'s ack")
            else:
                have = self.received.get((node, label), set())
                out += [f"{node}'s {f}" for f in self.expected[node] if f not in have]
        return ", ".join(out) or "nothing"
