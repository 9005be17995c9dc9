"""How every process behaves on the bus: lifecycle, control commands, status and heartbeat.

Lifecycle (ros2_control's, with physical meaning), driven by the supervisor's CONTROL messages:

    UNCONFIGURED --configure--> INACTIVE --activate--> ACTIVE (torque enabled)
    ACTIVE --deactivate--> INACTIVE --cleanup--> UNCONFIGURED
    any --shutdown--> FINALIZED          any --(error)--> ERROR

`TRANSITIONS` is that table; a command not in it for the current state is refused (reported
in STATUS, state unchanged). Each node publishes STATUS on `ddarm/status/{node}` every
`heartbeat_period` (the heartbeat, from a thread of its own) and at once after each transition
(with "ack": the command). Everything else runs in one thread: `serve()` takes messages from a
single inbox filled by the transport's callbacks, stamped with CLOCK_MONOTONIC at arrival, so a
role's handlers never need a lock.
"""

from __future__ import annotations

import os
import queue
import threading
import time
import traceback
from enum import StrEnum
from typing import Any

import numpy as np

from bus.messages import Json, KeySpace, Message, MessageType, decode, encode_json
from bus.transport import ProtocolError, ProtocolVersionError, Transport

#: Below this many seconds to a deadline, serve() polls the inbox instead of a timed lock wait.
SPIN_BELOW = 0.0003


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


class Node:
    """Base of a role's process. Subclasses implement the on_* hooks; `serve()` runs it."""

    heartbeat_period = 0.05  # s

    def __init__(self, name: str, transport: Transport, keys: KeySpace | None = None):
        self.name = name
        self.transport = transport
        self.keys = keys or KeySpace()
        self.state = State.UNCONFIGURED
        self.inbox: queue.SimpleQueue[tuple[str, bytes, int]] = queue.SimpleQueue()
        self.counters: dict[str, int] = {"malformed": 0, "wrong_version": 0}
        self.last_error = ""
        self._status_lock = threading.Lock()
        self._status_pub = transport.publisher(self.keys.status(name))
        self._seq = 0
        self._stop = threading.Event()
        self._heartbeat = threading.Thread(target=self._beat, name=f"{name}-heartbeat", daemon=True)
        self.listen(self.keys.control)

    # -- plumbing ------------------------------------------------------------------------------

    def listen(self, key_expr: str) -> None:
        """Deliver messages on key_expr to the inbox (stamped at arrival)."""
        inbox = self.inbox

        def on_message(key: str, payload: bytes) -> None:
            inbox.put((key, payload, time.monotonic_ns()))

        self.transport.subscribe(key_expr, on_message)

    def publish_status(self, **extra: Any) -> None:
        """STATUS now: node, state, seq, pid, counters, plus `extra`."""
        with self._status_lock:
            self._seq += 1
            body = {
                "node": self.name,
                "state": self.state.value,
                "seq": self._seq,
                "pid": os.getpid(),
                "counters": dict(self.counters),
                "error": self.last_error,
                "peers": self.transport.peer_count(),
                **extra,
            }
            self._status_pub.put(encode_json(MessageType.STATUS, body, time.monotonic_ns()))

    def _beat(self) -> None:
        while not self._stop.wait(self.heartbeat_period):
            try:
                self.publish_status(**self.status_extra())
            except Exception:  # a closed transport at shutdown ends the heartbeat
                return

    # -- the loop ------------------------------------------------------------------------------

    def serve(self) -> None:
        """Run until FINALIZED: messages to handlers, timeouts to on_timeout."""
        self._heartbeat.start()
        self.publish_status()
        try:
            while self.state != State.FINALIZED:
                timeout = self.next_timeout()
                if timeout <= 0:
                    self.on_timeout()
                    continue
                try:
                    if timeout < SPIN_BELOW:  # a lock wait is too coarse this close: spin
                        item = self._spin(timeout)
                        if item is None:
                            self.on_timeout()
                            continue
                        key, payload, recv_ns = item
                    else:
                        key, payload, recv_ns = self.inbox.get(timeout=timeout)
                except queue.Empty:
                    self.on_timeout()
                    continue
                try:
                    msg = decode(payload)
                except ProtocolVersionError as e:
                    self.counters["wrong_version"] += 1
                    self.fail(f"refusing peer on {key}: {e}")
                    continue
                except ProtocolError:
                    self.counters["malformed"] += 1
                    continue
                if isinstance(msg, Json) and msg.header.type == MessageType.CONTROL:
                    self._control(msg.body)
                else:
                    self.on_message(key, msg, recv_ns)
        finally:
            self._stop.set()
            self._heartbeat.join(timeout=1.0)

    def _spin(self, timeout: float) -> tuple[str, bytes, int] | None:
        end = time.perf_counter() + timeout
        while True:
            try:
                return self.inbox.get_nowait()
            except queue.Empty:
                if time.perf_counter() >= end:
                    return None

    def _control(self, body: dict[str, Any]) -> None:
        command = str(body.get("command", ""))
        target = body.get("nodes")
        if target is not None and self.name not in target:
            return
        nxt = TRANSITIONS.get((self.state, command))
        if nxt is None:
            self.publish_status(ack=command, refused=f"{command} not allowed in state {self.state.value}")
            return
        try:
            getattr(self, f"on_{command}")(body)
        except Exception as e:
            self.fail(f"{command} failed: {type(e).__name__}: {e}", detail=traceback.format_exc())
            return
        self.state = nxt
        self.publish_status(ack=command, run=body.get("run_index"), **self.status_extra())

    def fail(self, reason: str, detail: str = "") -> None:
        """Enter ERROR and say why (the supervisor fails the run with this reason)."""
        self.last_error = reason
        self.state = State.ERROR
        self.publish_status(**({"detail": detail} if detail else {}))

    def close(self) -> None:
        self._stop.set()
        self.transport.close()

    # -- hooks for the roles -------------------------------------------------------------------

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

    def on_configure(self, body: dict[str, Any]) -> None:
        pass

    def on_activate(self, body: dict[str, Any]) -> None:
        pass

    def on_deactivate(self, body: dict[str, Any]) -> None:
        pass

    def on_cleanup(self, body: dict[str, Any]) -> None:
        pass

    def on_shutdown(self, body: dict[str, Any]) -> None:
        pass


class Recorder:
    """Per-tick telemetry, allocated in configure, filled in the loop, saved at deactivate.

    fields: name -> trailing shape (() for a scalar per tick, (6,) per joint); dtype float64
    unless the name ends with "_ns" (int64). Unfilled entries stay NaN (floats) or -1 (ints).
    """

    def __init__(self, n_ticks: int, fields: dict[str, tuple[int, ...]]):
        self.n = n_ticks
        self.arrays = {
            name: np.full(
                (n_ticks, *shape),
                -1 if name.endswith("_ns") else np.nan,
                dtype=np.int64 if name.endswith("_ns") else np.float64,
            )
            for name, shape in fields.items()
        }

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]

    def save(self, path: str | os.PathLike[str], **meta: Any) -> None:
        os.makedirs(os.path.dirname(os.fspath(path)), exist_ok=True)
        arrays: dict[str, Any] = {**self.arrays, **{f"meta_{k}": np.asarray(v) for k, v in meta.items()}}
        np.savez(os.fspath(path), **arrays)
