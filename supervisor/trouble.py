"""What the supervisor does about trouble (the module docstring of supervisor.node draws the
state machine), pure: the plant's tick and the times are passed in, nothing is sent.

    trouble while        → response
    stopping             noted once in during_stop; the plant lost (heartbeat, error, died) → RunFailed
    watching             SafetyStop (the safe stop is the caller's)
    neither: a fault     ignored (the last scheme's, riding its node's heartbeats)
    neither: an e-stop   held in estop_request (no scheme starts)
    neither: the rest    RunFailed
"""

from __future__ import annotations

import sys
from typing import Any

from bus.wire.control_plane import EstopAck
from supervisor.failures import RunFailed, SafetyStop

__all__ = ["Safety"]


class Safety:
    """Whether the arm is active (`watching`) or being stopped (`stopping`), what came during a
    stop, an e-stop held while the arm was at rest; `lost` is the watchdog's set of lost nodes."""

    def __init__(self, lost: set[str]):
        self.lost = lost
        self.watching = False  # the arm is active: the strict watchdog, and trouble → safe stop
        self.stopping = False
        self.during_stop: list[dict[str, Any]] = []
        self.estop_request: SafetyStop | None = None  # an e-stop while the arm was not active

    def trouble(self, kind: str, node: str, message: str, tick: int, now_ns: int, **detail: Any) -> None:
        """Respond to trouble of `kind` at `node` (the table above); `tick` is the plant's,
        `now_ns` the detection's CLOCK_MONOTONIC ns. A heartbeat silence makes `node` lost."""
        if kind == "heartbeat":
            self.lost.add(node)
        if self.stopping:
            seen = {"kind": kind, "node": node, "reason": message}
            if seen not in self.during_stop:  # a fault rides every heartbeat of its node: note it once
                self.during_stop.append(seen)
            if node == "plant" and kind in ("heartbeat", "error", "died"):
                raise RunFailed(f"the plant was lost during the safe stop: {message}")
            return
        if kind == "fault" and not self.watching:
            return  # the last scheme's fault, riding its node's heartbeats until the next configure
        if kind == "estop" and not self.watching:
            # the arm is not moving (configuring, or between schemes): nothing to brake now, but
            # the run must not put it in motion again
            if self.estop_request is None:
                print(f"supervisor: {message} while the arm is not active: no scheme starts", file=sys.stderr)
                self.estop_request = SafetyStop(kind, node, message, tick=tick, detected_ns=now_ns)
            return
        if not self.watching:
            raise RunFailed(message)
        raise SafetyStop(kind, node, message, tick=tick, detected_ns=now_ns, **detail)

    def estop_ack(self, request: str | None, tick: int, received_ns: int) -> EstopAck:
        """The answer to e-stop `request`: what the stop does now ("safe_stop": the arm is
        active, its safe stop is commanded now; "held": not active, no scheme starts)."""
        return EstopAck(
            id=request,
            action="safe_stop" if self.watching and not self.stopping else "held",
            stopping_already=self.stopping,
            tick=tick,
            received_ns=received_ns,
        )
