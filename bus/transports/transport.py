"""The one transport interface of `bus/`: publishers, subscriptions, and backends chosen by name.

A role never imports a backend: it asks `open_transport(config)` for a `Transport`, declares a
`Publisher` per key it writes and a `Subscription` per key expression it reads, and closes the
transport when it stops (closing it closes everything it created)::

    with open_transport(TransportConfig(backend="inproc")) as bus:
        sub = bus.subscribe("plant/state/*", lambda key, payload: ...)
        pub = bus.publisher("plant/state/3")
        pub.put(b"...")

Keys are zenoh key expressions: chunks separated by ``/``; a subscription may use ``*`` (exactly
one chunk) and ``**`` (any number of chunks, zero included: ``a/**`` matches ``a``); wildcards
never match a chunk that starts with ``@``. A publisher's key is concrete (no wildcards).
Sub-chunk wildcards (``$*``) are not supported. `check_key_expr` enforces this for every backend.

Exceptions (one shallow tree, as python-can's)::

    Exception
     └── BusError                      anything this package raises on purpose
          ├── TransportUnavailable     a backend cannot be imported or opened (zenoh missing, an
          │                            endpoint that cannot be listened on or connected to);
          │                            the message names the backend and the endpoint
          └── ProtocolError            a message that cannot be decoded (raised by the codec)
               └── ProtocolVersionError   a message of another protocol version

Invalid arguments (an unknown backend or mode, a malformed key) raise `ValueError`, not `BusError`.

Backends are registered in `BACKENDS` by name as ``(module, class)`` strings and imported only when
opened, so a missing optional dependency (say, eclipse-zenoh) breaks only its own backend.
"""

from __future__ import annotations

import importlib
import logging
import threading
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Self, TypeVar

from bus.errors import BusError as BusError  # (the transports raise them; re-exported)
from bus.errors import ProtocolError as ProtocolError
from bus.errors import ProtocolVersionError as ProtocolVersionError

log = logging.getLogger(__name__)

Callback = Callable[[str, bytes], None]
#: (receive_one, wake) of a transport that lets a node's own loop wait for it: Transport.claim_receive
InboxClaim = tuple[Callable[[float], bool | None], Callable[[], None]]
"""``callback(key, payload)``: the concrete key of the sample and its payload."""

#: (descriptor, message size, dispatch) of a same-host inbox read by the node's own code:
#: Transport.raw_inbox
RawInbox = tuple[int, int, Callable[[bytes], None]]

_C = TypeVar("_C", bound="_Closeable")


# ---------------------------------------------------------------------------------------- errors


class TransportUnavailable(BusError):
    """A backend cannot be imported or opened; the message names the backend and the endpoint."""


# -------------------------------------------------------------------------------------- registry

BACKENDS: dict[str, tuple[str, str]] = {
    "zenoh": ("bus.transports.zenoh_transport", "ZenohTransport"),
    "inproc": ("bus.transports.inproc", "InProcTransport"),
    "can": (
        "bus.transports.can_transport",
        "CanTransport",
    ),  # one CAN link (can_link); see bus.transports.can_transport
}
"""Backend name -> (module, class), imported lazily by `open_transport`."""

MODES = ("peer", "client", "router")


# ---------------------------------------------------------------------------------------- config


@dataclass(frozen=True)
class TransportConfig:
    """How a process joins the bus. Only `backend` and `hub` matter to the inproc backend.

    backend: a name in `BACKENDS` ("zenoh" or "inproc").
    mode: zenoh session mode, "peer" | "client" | "router".
    connect: endpoints to connect to, e.g. ``("tcp/127.0.0.1:7447",)``.
    listen: endpoints to listen on; zenoh backend default (if empty and no config file): a peer
        or router listens on ``tcp/127.0.0.1:0`` (loopback, ephemeral port), a client on nothing.
    multicast_scouting: zenoh UDP multicast discovery; off for deterministic runs.
    express: zenoh publishers send each message at once instead of batching.
    drop_when_congested: tick-path publishers drop a message rather than wait when the link is
      congested (realtime); False waits (lockstep, where a lost message stalls the run).
    realtime_priority: zenoh publishers use ``Priority.REAL_TIME`` (else the default priority).
    low_latency: zenoh ``transport/unicast/lowlatency: true`` with ``qos/enabled: false`` (which
        that mode requires; priorities are then not carried).
    hub: inproc backend only: transports with the same hub name in one process see each other.
    tls_dir, tls_identity: mutual TLS with the certificates in tls_dir (deploy/certs.sh), as
      identity (its CN: plant, dynamics, supervisor, joint); endpoints must then be tls/...
    access_control: apply bus.wire.security's policy to what this peer receives (needs TLS).
    can_link, can_period: can backend only: the link spec (bus.transports.can_transport.CanLink) and the
      tick period T, s (frames carry the tick; sample time is k·T).
    mq_link, mq_node: a same-host link over POSIX message queues (bus.transports.mq_transport): its spec
      "mq:NAMESPACE" and the node this transport belongs to (whose inbox it reads).
    config_file: a zenoh JSON5 configuration to start from; the fields above are written over it
        (connect and listen only when non-empty).
    """

    backend: str = "zenoh"
    mode: str = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    express: bool = True
    drop_when_congested: bool = True
    realtime_priority: bool = True
    low_latency: bool = False
    hub: str = "default"
    config_file: str | None = None
    tls_dir: str | None = None
    tls_identity: str = ""
    access_control: bool = False
    can_link: str = ""
    can_period: float = 0.002
    mq_link: str = ""
    mq_node: str = ""

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise ValueError(
                f"unknown transport backend {self.backend!r}; known backends: {', '.join(sorted(BACKENDS))}"
            )
        if self.mode not in MODES:
            raise ValueError(f"unknown transport mode {self.mode!r}; expected one of {', '.join(MODES)}")
        for name in ("connect", "listen"):
            value = getattr(self, name)
            if isinstance(value, str):
                raise ValueError(f"{name} must be a sequence of endpoints, not the string {value!r}")
            endpoints = tuple(value)
            for endpoint in endpoints:
                if not isinstance(endpoint, str) or "/" not in endpoint:
                    raise ValueError(
                        f"{name} endpoint {endpoint!r} is not of the form PROTOCOL/ADDRESS "
                        "(e.g. tcp/127.0.0.1:7447)"
                    )
            object.__setattr__(self, name, endpoints)  # accept lists (e.g. from TOML)
        if not isinstance(self.hub, str) or not self.hub:
            raise ValueError(f"hub must be a non-empty string, not {self.hub!r}")


# ------------------------------------------------------------------------------------------ keys


def check_key_expr(key_expr: str, *, wildcards: bool) -> None:
    """Raise ValueError unless `key_expr` is a canonical zenoh key expression this package supports.

    wildcards: whether ``*`` and ``**`` chunks are allowed (subscriptions: yes; publishers: no).
    """
    if not isinstance(key_expr, str) or not key_expr:
        raise ValueError(f"key expression must be a non-empty string, not {key_expr!r}")
    chunks = key_expr.split("/")
    if "" in chunks:
        raise ValueError(f"key expression {key_expr!r} has an empty chunk (leading, trailing or double '/')")
    for bad in "#?$":
        if bad in key_expr:
            raise ValueError(f"key expression {key_expr!r} contains {bad!r}, which is not supported")
    previous = ""
    for chunk in chunks:
        if "*" in chunk:
            if chunk not in ("*", "**"):
                raise ValueError(f"key expression {key_expr!r}: '*' and '**' must be whole chunks")
            if not wildcards:
                raise ValueError(f"publisher key {key_expr!r} must be concrete (no wildcards)")
            if previous == "**":
                canon = "**" if chunk == "**" else "*/**"
                raise ValueError(
                    f"key expression {key_expr!r} is not canonical: write '**/{chunk}' as '{canon}'"
                )
        previous = chunk


# -------------------------------------------------------------------------------- the interface


class _Closeable:
    """Idempotent close() around a protected _close() hook, context manager, owner notification."""

    def __init__(self) -> None:
        self._closed = False
        self._close_lock = threading.Lock()
        self._on_close: Callable[[_Closeable], None] | None = None  # set by the owning Transport

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Release the resource. Idempotent; not for the control loop (it may block briefly)."""
        with self._close_lock:
            if self._closed:
                return
            self._closed = True
        try:
            self._close()
        finally:
            if self._on_close is not None:
                self._on_close(self)

    def _close(self) -> None:
        """Backend hook: release the backend resource. Called once."""

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


class Publisher(_Closeable, ABC):
    """Publishes payloads on one concrete key. Made by `Transport.publisher`."""

    def __init__(self, key: str) -> None:
        super().__init__()
        self.key = key

    @abstractmethod
    def put(self, payload: bytes) -> None:
        """Send `payload` to every matching subscription. Safe in the loop (never blocks on a full
        queue with the zenoh backend: messages are dropped). Raises BusError once closed."""

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.key!r}{' closed' if self._closed else ''}>"


class Subscription(_Closeable, ABC):
    """A callback registered on a key expression. Made by `Transport.subscribe`."""

    def __init__(self, key_expr: str) -> None:
        super().__init__()
        self.key_expr = key_expr

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.key_expr!r}{' closed' if self._closed else ''}>"


def key_matches(pattern: tuple[str, ...], key: tuple[str, ...]) -> bool:
    """Whether the concrete `key` (chunks) is in the key expression `pattern` (chunks)."""
    # Iterative glob matching with backtracking to the last `**` (the classic wildcard algorithm).
    p = k = 0
    star_p = star_k = -1
    while k < len(key):
        if p < len(pattern) and pattern[p] == "**":
            star_p, star_k = p, k
            p += 1
        elif p < len(pattern) and (
            pattern[p] == key[k] or (pattern[p] == "*" and not key[k].startswith("@"))
        ):
            p += 1
            k += 1
        elif star_p >= 0 and not key[star_k].startswith("@"):
            star_k += 1  # let the last `**` swallow one more chunk
            p, k = star_p + 1, star_k
        else:
            return False
    while p < len(pattern) and pattern[p] == "**":
        p += 1
    return p == len(pattern)


class ListedSubscription(Subscription):
    """A subscription of a transport that dispatches its messages itself (CAN, mq): its key
    expression's chunks and callback, kept in a `Subscribers`; closing it removes it there."""

    def __init__(self, subscribers: Subscribers, key_expr: str, callback: Callback) -> None:
        super().__init__(key_expr)
        self.chunks = tuple(key_expr.split("/"))
        self.callback = callback
        self._subscribers = subscribers

    def _close(self) -> None:
        self._subscribers.remove(self)


#: concrete keys whose matching subscriptions a `Subscribers` remembers (a run has ~60)
MAX_MATCH_CACHE = 1024


class Subscribers:
    """The subscriptions of such a transport, safe across threads: add, remove, and dispatch
    a message to every one its key matches (a callback's exception is logged, delivery goes on).
    `on_change()` runs after each add or remove (e.g. CAN's acceptance filters)."""

    def __init__(self, on_change: Callable[[], None] | None = None) -> None:
        self._subs: list[ListedSubscription] = []
        self._lock = threading.Lock()
        self._on_change = on_change
        # concrete key → the subscriptions it matches; emptied on every add or remove (a tick
        # key is matched against every key expression once, not once per message)
        self._matches: dict[str, tuple[ListedSubscription, ...]] = {}
        # the same by the key's bytes off the wire (same-host inboxes): (the key, its matches)
        self._by_bytes: dict[bytes, tuple[str, tuple[ListedSubscription, ...]]] = {}

    def add(self, key_expr: str, callback: Callback) -> ListedSubscription:
        sub = ListedSubscription(self, key_expr, callback)
        with self._lock:
            self._subs.append(sub)
            self._matches, self._by_bytes = {}, {}
        if self._on_change is not None:
            self._on_change()
        return sub

    def remove(self, sub: ListedSubscription) -> None:
        with self._lock:
            if sub in self._subs:
                self._subs.remove(sub)
            self._matches, self._by_bytes = {}, {}
        if self._on_change is not None:
            self._on_change()

    def patterns(self) -> list[tuple[str, ...]]:
        """The key expressions (as chunks) subscribed now."""
        with self._lock:
            return [s.chunks for s in self._subs]

    def dispatch(self, key: str, payload: bytes) -> None:
        self._call(key, self._matching(key), payload)

    def dispatch_bytes(self, key_bytes: bytes, payload: bytes) -> None:
        """dispatch() for a key as it came off the wire (UTF-8; undecodable bytes replaced),
        without decoding again a key seen before."""
        hit = self._by_bytes.get(key_bytes)
        if hit is None:
            key = key_bytes.decode(errors="replace")
            hit = key, self._matching(key)
            if len(self._by_bytes) < MAX_MATCH_CACHE:  # keys from a hostile peer: bounded
                self._by_bytes[key_bytes] = hit
        key, subs = hit
        for sub in subs:  # (_call, inline: a frame less a message on the same-host tick path)
            try:
                sub.callback(key, payload)
            except Exception:
                log.exception("subscription %r callback failed", sub)

    def matched_bytes(self, key_bytes: bytes) -> tuple[str, tuple[ListedSubscription, ...]] | None:
        """(the key, the subscriptions it matches) as dispatch_bytes remembered them, or None."""
        return self._by_bytes.get(key_bytes)

    def _matching(self, key: str) -> tuple[ListedSubscription, ...]:
        """The subscriptions a concrete key matches (remembered, up to MAX_MATCH_CACHE keys)."""
        subs = self._matches.get(key)
        if subs is None:
            chunks = tuple(key.split("/"))
            with self._lock:
                subs = tuple(s for s in self._subs if key_matches(s.chunks, chunks))
                if len(self._matches) < MAX_MATCH_CACHE:  # keys from a hostile peer: bounded
                    self._matches[key] = subs
        return subs

    @staticmethod
    def _call(key: str, subs: tuple[ListedSubscription, ...], payload: bytes) -> None:
        for sub in subs:
            try:
                sub.callback(key, payload)
            except Exception:
                log.exception("subscription %r callback failed", sub)


class Transport(ABC):
    """A session on the bus. Template (as python-can's BusABC): the public methods check keys,
    track what was created and guard close(); a backend implements `_publisher`, `_subscribe` and
    `_close`. Thread-safe. Backends are constructed with one argument, a `TransportConfig`.
    """

    def __init__(self, config: TransportConfig) -> None:
        self.config = config
        self._lock = threading.Lock()
        self._closed = False
        self._children: dict[int, _Closeable] = {}

    @property
    def closed(self) -> bool:
        return self._closed

    def publisher(self, key: str, reliable: bool | None = None) -> Publisher:
        """Declare a publisher on the concrete `key`. Not for the loop: declare in configure.

        reliable: True = never drop a message under congestion (wait instead: the control plane,
        and lockstep runs, which stall on a lost message); False = drop it (realtime tick data:
        a late sample is worth less than none); None = the config's `drop_when_congested`.
        """
        check_key_expr(key, wildcards=False)
        self._check_open()
        if reliable is None:
            reliable = not self.config.drop_when_congested
        return self._adopt(self._publisher(key, reliable))

    def subscribe(self, key_expr: str, callback: Callback) -> Subscription:
        """Call ``callback(key, payload)`` for every sample whose key matches `key_expr`.

        The callback may run on a backend thread (zenoh: one thread per subscription, so two
        subscriptions' callbacks may run at the same time) or in the publisher's thread (inproc);
        it must be quick, must not block, and must be thread-safe (hand the message to a queue).
        One subscription's samples from one publisher arrive in order. An exception it raises is
        logged and does not stop delivery. Not for the loop: subscribe in configure.
        """
        check_key_expr(key_expr, wildcards=True)
        if not callable(callback):
            raise ValueError(f"callback must be callable, not {callback!r}")
        self._check_open()
        return self._adopt(self._subscribe(key_expr, callback))

    def close(self) -> None:
        """Close every publisher and subscription made here, then the session. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            children = list(self._children.values())
            self._children.clear()
        try:
            for child in reversed(children):
                try:
                    child.close()
                except Exception:
                    log.exception("closing %r failed", child)
        finally:
            self._close()

    def peer_count(self) -> int | None:
        """How many peers this transport has a direct link to now; None if it cannot tell."""
        return None

    def claim_receive(self) -> InboxClaim | None:
        """(receive_one, wake) when this transport lets the caller's own loop wait for its tick
        messages (bus.transports.mq_transport: a node's single same-host inbox): receive_one(timeout) waits
        up to timeout s for one message and runs its callbacks in the calling thread (True: one
        came, False: none, None: closed); wake() makes a waiting receive_one return, from any
        thread. None (the default): callbacks run in the transport's own threads."""
        return None

    def raw_inbox(self) -> RawInbox | None:
        """(descriptor, message size, dispatch) of the claimed same-host inbox (claim_receive),
        for a node that reads it itself and hands dispatch(message) what it does not handle
        (bus.transports.mq_transport). None (the default): no such inbox, or its messages must
        pass through this transport's own callbacks (faults)."""
        return None

    @abstractmethod
    def _publisher(self, key: str, reliable: bool) -> Publisher:
        """Backend hook: declare a publisher on a checked, concrete key."""

    @abstractmethod
    def _subscribe(self, key_expr: str, callback: Callback) -> Subscription:
        """Backend hook: declare a subscription on a checked key expression."""

    @abstractmethod
    def _close(self) -> None:
        """Backend hook: close the session. Called once, after every child is closed."""

    def _check_open(self) -> None:
        if self._closed:
            raise BusError(f"{type(self).__name__} is closed")

    def _adopt(self, child: _C) -> _C:
        with self._lock:
            if not self._closed:
                self._children[id(child)] = child
                child._on_close = self._forget
                return child
        child.close()
        raise BusError(f"{type(self).__name__} was closed while {child!r} was being declared")

    def _forget(self, child: _Closeable) -> None:
        with self._lock:
            self._children.pop(id(child), None)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"<{type(self).__name__} backend={self.config.backend!r}{' closed' if self._closed else ''}>"


# ---------------------------------------------------------------------------------- open by name


def open_transport(config: TransportConfig) -> Transport:
    """Import the backend named by `config.backend` and open it.

    Raises ValueError for an unknown backend, TransportUnavailable if the backend cannot be imported
    or opened.
    """
    try:
        module_name, class_name = BACKENDS[config.backend]
    except KeyError:
        raise ValueError(
            f"unknown transport backend {config.backend!r}; known backends: {', '.join(sorted(BACKENDS))}"
        ) from None
    try:
        module = importlib.import_module(module_name)
    except ImportError as err:
        raise TransportUnavailable(
            f"transport backend {config.backend!r} cannot be imported (module {module_name}): {err}"
        ) from err
    try:
        cls = getattr(module, class_name)
    except AttributeError:
        raise TransportUnavailable(
            f"transport backend {config.backend!r}: module {module_name} has no class {class_name}"
        ) from None
    transport: Transport = cls(config)
    return transport
