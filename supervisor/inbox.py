"""The supervisor's inbox: the handlers its loop dispatches each message to (InboxHandlers),
and pure readers (no transport, no state) of the operator's e-stop, the launcher's death
reports and a joint's fault as one line."""

from __future__ import annotations

import sys
import time
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

from bus.transports.transport import ProtocolError, ProtocolVersionError
from bus.wire.control_plane import Death, Fault
from bus.wire.messages import (
    ALL_JOINTS,
    HEARTBEAT_INLINE,
    HEARTBEAT_SIZE,
    HEARTBEAT_TAG,
    NODE_NAMES,
    ControlMsg,
    HeartbeatMsg,
    LiveDynamicsMsg,
    LiveJointMsg,
    LivePlantMsg,
    Message,
    StatusMsg,
    TelemetryMsg,
    decode,
)

if TYPE_CHECKING:
    from supervisor.node import SupervisorNode

_LIVE = (LivePlantMsg, LiveDynamicsMsg, LiveJointMsg)

__all__ = ["InboxHandlers", "death_detail", "fault_message", "read_death", "read_estop"]


def read_estop(payload: bytes) -> tuple[str | None, str]:
    """(the request's id, its reason or "") of a message on ddarm/estop; a damaged one, or
    one that is no CONTROL, reads (None, ""): any message there stops the arm."""
    try:
        msg = decode(payload)
    except ProtocolError:
        return None, ""
    if not isinstance(msg, ControlMsg):
        return None, ""
    return msg.control.id, msg.control.reason or ""


def read_death(payload: bytes) -> Death:
    """The launcher's death report; ProtocolError if it is malformed or not a STATUS."""
    msg = decode(payload)
    if not isinstance(msg, StatusMsg):
        raise ProtocolError(f"a {msg.header.type.name}, not a death report")
    return Death.from_json(msg.status.to_json())


def death_detail(death: Death, now_ns: int) -> dict[str, Any]:
    """When the launcher saw the death (its CLOCK_MONOTONIC: this host's, if it runs here) and
    how long until this decision at `now_ns` (ms); empty if the report gives no time."""
    seen = death.seen_ns
    if seen is None or seen <= 0:
        return {}
    return {"death_seen_ns": seen, "death_to_decision_ms": round((now_ns - seen) / 1e6, 1)}


def fault_message(node: str, fault: Fault) -> str:
    """A joint's fault in one line: its kind, tick, misses in a row and |q_d − q| (rad)."""
    return (
        f"{node}: {fault.kind} at tick {fault.tick}"
        + (f" ({fault.consecutive} deadline misses in a row)" if fault.consecutive is not None else "")
        + (f" (|q_d − q| = {fault.error} rad)" if fault.error is not None else "")
    )


class InboxHandlers:
    """What each message in a SupervisorNode's inbox does: a table from key (the launcher's
    death reports, the operator's e-stops: raw payloads) and else from message type (STATUS,
    TELEMETRY, a LIVE off its key) to a short handler that updates the node and reports trouble
    to it (`sup.trouble`). Handlers run in the node's loop; `on_live` and `file_beat` in a
    transport thread: a node's HEARTBEAT is filed in `beats` without waking the loop (the eight
    nodes' 160 a second would each wake it), and the loop takes them (`take_beats`) each time it
    looks, before a message of its inbox and before its watchdog's check."""

    def __init__(self, sup: SupervisorNode):
        self.sup = sup
        self.beats: deque[tuple[str, int, int | None]] = deque()  # (node, recv_ns, tick), filed
        self._beat_keys = {n: sup.keys.status(n) for n in sup.nodes}  # each node's own key
        # the inbox's dispatch: raw payloads by key, decoded messages by type
        self._by_key: dict[str, Callable[[bytes, int, str], None]] = {
            self.sup.keys.died: self._on_death,
            self.sup.keys.estop: self._on_estop,
        }
        self._by_type: dict[type, Callable[[str, Any, int], None]] = {
            StatusMsg: self._on_status,
            HeartbeatMsg: self._on_heartbeat,
            TelemetryMsg: self._on_telemetry,
            **{t: self._on_misplaced_live for t in _LIVE},
        }

    def dispatch(self, key: str, payload: bytes, recv_ns: int, what: str) -> None:
        """One inbox message to its handler: by key (deaths, e-stops), else decoded, by type."""
        on_key = self._by_key.get(key)
        if on_key is not None:
            return on_key(payload, recv_ns, what)
        msg = self.decode_counted(key, payload)
        handler = self._by_type.get(type(msg)) if msg is not None else None
        if handler is not None:
            handler(key, msg, recv_ns)

    def _on_status(self, key: str, msg: StatusMsg, recv_ns: int) -> None:
        """A node's heartbeat, acks, clock reply, ERROR and fault (a STATUS speaks for its key's
        node; its own, which status/* matches too, is nobody else's, not misattributed)."""
        body, node = msg.status, msg.status.node
        if not self._attributed(key, node):
            return
        self.sup.status[node] = body
        arrived = recv_ns / 1e9  # when it arrived, not when we got round to it
        self._heard(node, recv_ns, body.tick)
        if body.ack is not None:
            self.sup.acks[node], self.sup.ack_seen[node] = (body.ack, body.run), arrived
            if body.ack == "deactivate":
                self.sup.telemetry.expected[node] = list(body.telemetry or ())
        self.sup.clocks.on_status(node, body, time.monotonic_ns())
        if body.state == "error":
            self.sup.trouble("error", node, f"{node}: {body.error or 'entered ERROR'}")
        if body.fault is not None:
            self.sup.trouble("fault", node, fault_message(node, body.fault), fault=body.fault.to_json())

    def file_beat(self, key: str, payload: bytes, recv_ns: int) -> bool:
        """(A transport thread.) A well-formed HEARTBEAT of a node of the run on its own key, read
        inline (bus.wire.messages.HEARTBEAT_INLINE: what `decode` takes, without it), filed for
        `take_beats`: True. Anything else is not filed (False: the inbox's, where it is decoded,
        handled and counted)."""
        if len(payload) != HEARTBEAT_SIZE:
            return False
        tag, joint, _, _, _, _, index, tick = HEARTBEAT_INLINE.unpack(payload)
        if tag != HEARTBEAT_TAG or joint != ALL_JOINTS or index >= len(NODE_NAMES) or tick < -1:
            return False
        node = NODE_NAMES[index]
        if key != self._beat_keys.get(node):  # (a node of the run, on its own key)
            return False
        self.beats.append((node, recv_ns, None if tick == -1 else tick))
        return True

    def take_beats(self) -> None:
        """The HEARTBEATs filed since the last look, in arrival order: each its node's heartbeat
        (the watchdog's), at its tick."""
        beats = self.beats
        while beats:
            self._heard(*beats.popleft())

    def _on_heartbeat(self, key: str, msg: HeartbeatMsg, recv_ns: int) -> None:
        """A HEARTBEAT that came through the inbox (not filed: `file_beat`): its node's
        heartbeat, if it is its node's."""
        if self._attributed(key, msg.node):
            self._heard(msg.node, recv_ns, msg.tick)

    def _attributed(self, key: str, node: str) -> bool:
        """A STATUS or HEARTBEAT naming `node` came on `key`: is it that node's, a node of the run
        on its own key? The supervisor's own (status/* matches it too) is nobody else's: False,
        not counted; any other mismatch is counted misattributed."""
        if node == self.sup.name and key == self.sup.keys.status(self.sup.name):
            return False
        if node not in self.sup.nodes or key != self.sup.keys.status(node):
            self.sup.count("misattributed")
            return False
        return True

    def _heard(self, node: str, recv_ns: int, tick: int | None) -> None:
        """`node`'s heartbeat (a STATUS or HEARTBEAT) arrived at recv_ns: the watchdog's, and its
        tick if it says one."""
        self.sup.watchdog.heard(node, recv_ns / 1e9, self.sup.watching)
        if tick is not None:
            self.sup.heard_tick(node, tick, recv_ns)

    def _on_telemetry(self, key: str, msg: TelemetryMsg, recv_ns: int) -> None:
        if key != self.sup.keys.telemetry(msg.node):  # a node's file comes on its own key
            return self.sup.count("misattributed")
        self.sup.telemetry.store(msg)

    def _on_misplaced_live(self, key: str, msg: Message, recv_ns: int) -> None:
        self.sup.count("misattributed")  # a LIVE not on its live key (those go to _on_live)

    def _on_estop(self, payload: bytes, recv_ns: int, step: str) -> None:
        """Any message on the e-stop key stops the arm, even a damaged one; acknowledged at once,
        on this node's STATUS (`ddarm estop` waits for it): what the stop does now ("safe_stop":
        the arm is active; "held": not active, no scheme starts), the plant's tick, its arrival."""
        request, why = read_estop(payload)
        self.sup.publish_status(
            estop_ack=self.sup.safety.estop_ack(request, self.sup.plant_tick(), recv_ns).to_json()
        )
        self.sup.trouble("estop", "operator", f"operator e-stop{': ' + why if why else ''}")

    def _on_death(self, payload: bytes, recv_ns: int, step: str) -> None:
        """The launcher saw a role's process die: a safe stop now if the arm is active (the node
        counts as lost), else the run fails naming the role and the step it died in. A death the
        supervisor injected itself (process_faults) is left to the heartbeat watchdog it tests."""
        try:
            death = read_death(payload)
        except ProtocolError:
            return self.sup.count_drop("malformed", self.sup.keys.died)
        node = death.node
        if node not in self.sup.nodes or node in self.sup.lost or node in self.sup.faults.killed:
            return
        self.sup.lost.add(node)
        phase = "while the arm was active" if self.sup.watching else f"while waiting for {step}"
        detail = death_detail(death, time.monotonic_ns())
        self.sup.trouble("died", node, f"{node} {death.exit or 'died'} {phase}", **detail)

    def on_live(self, key: str, payload: bytes) -> None:
        """A LIVE (transport callback thread): checked, and handed to the live view; anything
        else on a live key is misattributed, a malformed one dropped: both counted."""
        msg = self.decode_counted(key, payload)
        if msg is None:
            return
        if not isinstance(msg, _LIVE) or key != self.sup.keys.live(msg.node):
            self.sup.count("misattributed")  # a node's stream comes on its own key, and is LIVE
        elif self.sup.live is not None:
            self.sup.live.on_live(msg)

    def decode_counted(self, key: str, payload: bytes) -> Message | None:
        """The message, or None for one dropped and counted: of another protocol version (named
        too, if a node stays silent), or malformed (a lost telemetry file is worth a line)."""
        try:
            return decode(payload)
        except ProtocolVersionError as e:
            self.sup.count_drop("wrong_version", key)
            self.sup.wrong_version_seen = f"{key}: {e}"
        except ProtocolError as e:
            self.sup.count_drop("malformed", key)
            if key.startswith(f"{self.sup.keys.prefix}/telemetry/"):
                print(f"supervisor: dropped telemetry on {key}: {e}", file=sys.stderr, flush=True)
        return None
