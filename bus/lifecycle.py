"""The lifecycle a role lives by, and the hooks it implements (bus.node.Node runs them).

Lifecycle (ros2_control's, with physical meaning), driven by the supervisor's CONTROL messages:

    UNCONFIGURED --configure--> INACTIVE --activate--> ACTIVE (torque enabled)
    ACTIVE --deactivate--> INACTIVE --cleanup--> UNCONFIGURED
    any --shutdown--> FINALIZED          any --(error)--> ERROR

`TRANSITIONS` is that table; a command not in it for the current state is refused. `RoleHooks`
is what a role may override, each with its default: the lifecycle callbacks (on_configure …
on_shutdown, run before the transition they name: an exception refuses it and enters ERROR),
its own commands, its message and timeout handlers, and the extra fields of its STATUS. The
handlers (on_*, next_timeout) run under the node's lock, one at a time, so a role needs no locks
of its own; status_extra and check_orphaned are called from the heartbeat thread too, without it.
"""

from __future__ import annotations

from enum import StrEnum
from typing import Any

from bus.wire.control_plane import Control
from bus.wire.messages import Message


class State(StrEnum):
    UNCONFIGURED = "unconfigured"
    INACTIVE = "inactive"
    ACTIVE = "active"
    FINALIZED = "finalized"
    ERROR = "error"


#: (state, command) -> next state. "shutdown" is allowed from every state.
TRANSITIONS: dict[tuple[State, str], State] = {
    (State.UNCONFIGURED, "configure"): State.INACTIVE,
    (State.INACTIVE, "configure"): State.INACTIVE,
    (State.INACTIVE, "activate"): State.ACTIVE,
    (State.ACTIVE, "deactivate"): State.INACTIVE,
    (State.INACTIVE, "deactivate"): State.INACTIVE,
    (State.INACTIVE, "cleanup"): State.UNCONFIGURED,
    **{(s, "shutdown"): State.FINALIZED for s in State},
}


class RoleHooks:
    """The hooks of a role's node, with their defaults (bus.node.Node calls them)."""

    def next_timeout(self) -> float:
        """Seconds until the role wants on_timeout without a message (default 50 ms)."""
        return 0.05

    def on_timeout(self) -> None:
        pass

    def on_message(self, key: str, msg: Message, recv_ns: int) -> None:
        pass

    def status_extra(self) -> dict[str, Any]:
        """Extra fields for STATUS (e.g. progress)."""
        return {}

    def ack_extra(self, command: str) -> dict[str, Any]:
        """Extra fields for the STATUS that acknowledges `command` (after its transition)."""
        return {}

    def check_orphaned(self) -> None:
        """Called after each heartbeat (RoleNode: stop when the supervisor is gone)."""

    def resend_telemetry(self, body: Control) -> None:
        """CONTROL resend_telemetry: nodes that send telemetry (RoleNode) put it again."""

    commands: tuple[str, ...] = ()
    """CONTROL commands this role handles itself in any state (not lifecycle transitions)."""

    def on_command(self, command: str, body: Control) -> None:
        """Handle one of `commands` (runs under the node's lock, like every handler)."""

    def on_configure(self, body: Control) -> None:
        pass

    def on_activate(self, body: Control) -> None:
        pass

    def on_deactivate(self, body: Control) -> None:
        pass

    def on_cleanup(self, body: Control) -> None:
        pass

    def on_shutdown(self, body: Control) -> None:
        pass
