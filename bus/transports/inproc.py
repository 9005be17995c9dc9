"""In-process transport: the bus inside one Python process, for unit tests of the roles' loops.

Every `InProcTransport` opened with the same `TransportConfig.hub` name in one process shares a
hub (the hub goes away when its last transport closes). `Publisher.put` delivers synchronously, in
the caller's thread, to every matching subscription of the hub, in the order the subscriptions
were made, a transport's own subscriptions included (as zenoh delivers to local subscribers).
Matching follows zenoh's key expressions: ``*`` is one chunk, ``**`` any number of chunks (zero
included), and neither matches a chunk that starts with ``@``.

Thread-safe: the hub's subscription list is guarded by a lock that is never held while a
callback runs, so a callback may publish, subscribe or close. A subscription closed while a `put`
is delivering in another thread may still receive that one sample. A callback's exception is
logged and delivery goes on to the next subscription, as with zenoh.
"""

from __future__ import annotations

import logging
import threading

from bus.transports.transport import (
    BusError,
    Callback,
    Publisher,
    Subscription,
    Transport,
    TransportConfig,
    key_matches,
)

log = logging.getLogger(__name__)


class _Hub:
    def __init__(self, name: str) -> None:
        self.name = name
        self.users = 0  # transports attached, guarded by _HUBS_LOCK
        self._lock = threading.Lock()
        self._subscriptions: list[InProcSubscription] = []
        self._targets: dict[str, tuple[InProcSubscription, ...]] = {}  # key -> matches, a cache

    def add(self, sub: InProcSubscription) -> None:
        with self._lock:
            self._subscriptions.append(sub)
            self._targets.clear()

    def remove(self, sub: InProcSubscription) -> None:
        with self._lock:
            if sub in self._subscriptions:
                self._subscriptions.remove(sub)
                self._targets.clear()

    def deliver(self, key: str, chunks: tuple[str, ...], payload: bytes) -> None:
        with self._lock:
            targets = self._targets.get(key)
            if targets is None:
                targets = tuple(s for s in self._subscriptions if key_matches(s.chunks, chunks))
                self._targets[key] = targets
        for sub in targets:  # outside the lock: callbacks may (un)subscribe or publish
            sub.deliver(key, payload)


_HUBS: dict[str, _Hub] = {}
_HUBS_LOCK = threading.Lock()


def _attach(name: str) -> _Hub:
    with _HUBS_LOCK:
        hub = _HUBS.get(name)
        if hub is None:
            hub = _HUBS[name] = _Hub(name)
        hub.users += 1
        return hub


def _detach(hub: _Hub) -> None:
    with _HUBS_LOCK:
        hub.users -= 1
        if hub.users == 0 and _HUBS.get(hub.name) is hub:
            del _HUBS[hub.name]


class InProcPublisher(Publisher):
    def __init__(self, hub: _Hub, key: str) -> None:
        super().__init__(key)
        self._hub = hub
        self._chunks = tuple(key.split("/"))

    def put(self, payload: bytes) -> None:
        if self._closed:
            raise BusError(f"publisher {self.key!r} is closed")
        if type(payload) is not bytes:
            payload = bytes(payload)  # subscribers must not see a caller's buffer change later
        self._hub.deliver(self.key, self._chunks, payload)


class InProcSubscription(Subscription):
    def __init__(self, hub: _Hub, key_expr: str, callback: Callback) -> None:
        super().__init__(key_expr)
        self._hub = hub
        self.chunks = tuple(key_expr.split("/"))
        self._callback = callback

    def deliver(self, key: str, payload: bytes) -> None:
        if self._closed:
            return
        try:
            self._callback(key, payload)
        except Exception:
            log.exception("subscription %r: callback failed on %r", self.key_expr, key)

    def _close(self) -> None:
        self._hub.remove(self)


class InProcTransport(Transport):
    """Transports with the same `config.hub` name in one process see each other's messages."""

    def __init__(self, config: TransportConfig) -> None:
        super().__init__(config)
        self._hub = _attach(config.hub)

    def _publisher(self, key: str, reliable: bool) -> Publisher:
        return InProcPublisher(self._hub, key)

    def _subscribe(self, key_expr: str, callback: Callback) -> Subscription:
        sub = InProcSubscription(self._hub, key_expr, callback)
        self._hub.add(sub)
        return sub

    def _close(self) -> None:
        _detach(self._hub)
