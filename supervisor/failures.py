"""Why a distributed run ends early: the supervisor's exception tree.

RunFailed          the run cannot go on (a node in ERROR, silent or dead before the arm moved)
├── StepTimeout    a step did not finish in time
└── SafetyStop     the arm was stopped safely (kind: heartbeat, fault, error, died, estop)
"""

from __future__ import annotations

from typing import Any

__all__ = ["RunFailed", "SafetyStop", "StepTimeout"]


class RunFailed(RuntimeError):
    """The distributed run cannot go on; the message names the node and the reason."""


class StepTimeout(RunFailed):
    """A step did not finish in time (the message says which and who was never heard from)."""


class SafetyStop(RunFailed):
    """Why the arm was stopped safely: kind (heartbeat, fault, error, estop), node, details."""

    def __init__(self, kind: str, node: str, message: str, **detail: Any):
        super().__init__(message)
        self.kind, self.node, self.detail = kind, node, detail

    def record(self) -> dict[str, Any]:
        return {"kind": self.kind, "node": self.node, "reason": str(self), **self.detail}
