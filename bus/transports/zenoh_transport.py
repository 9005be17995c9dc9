"""The zenoh backend (eclipse-zenoh 1.x): one zenoh session per `ZenohTransport`.

Topology on one machine, no router, multicast scouting off (checked on zenoh 1.10.2)::

          hub peer (e.g. the supervisor)
          listen tcp/127.0.0.1:PORT (fixed)
           /          |           \\
      connect      connect      connect          every other peer connects to the hub
     peer A ------- peer C ------ peer D ...     and listens on tcp/127.0.0.1:0 (ephemeral)

- Every other peer connects to the hub peer's fixed endpoint and also listens on an ephemeral
  loopback port (the default this backend gives a peer with no `listen`). Gossip scouting, on by
  default in zenoh 1.x peer mode, tells each peer the others' locators and they connect directly:
  a full mesh of TCP links forms within ~50 ms, so data never goes through the hub, and it keeps
  flowing between A and C after the hub peer closes. What A publishes before its link to C
  exists is not delivered to C: wait for the peers (e.g. their first STATUS) before the loop.
- A peer that does not listen (``listen: []``) can only be reached through links it opened
  itself: it gets the hub's data but not A's or C's, because a peer does not forward between other
  peers (zenoh's default ``routing/peer/mode: peer_to_peer``). Likewise with gossip off, A's
  publication does not reach C through the hub. If peers must not mesh, run a zenoh router instead.
- Start order does not matter in peer mode: `zenoh.open` returns (after ~0.5 s) even if no
  `connect` endpoint answers and keeps retrying in the background (1 s, doubling to 4 s); the link
  forms when the hub appears. A *client* whose connect endpoints do not answer fails at once,
  and so does any mode whose listen endpoint cannot be bound (port in use): both raise
  `TransportUnavailable` naming the endpoint. (zenoh's ``connect/exit_on_failure: true`` in peer
  mode without a ``connect/timeout_ms`` blocks `open` forever: do not set it without a timeout.)
- With ``low_latency`` (every process must use it) and zenoh's default gossip dial strategy
  (``always``: both peers of a pair dial each other at once), a pair can be left without a
  direct link for good, and then those two roles cannot talk at all; so this backend sets
  ``autoconnect_strategy`` ``to_peer: "greater-zid"`` (only the peer with the greater id dials)
  whenever ``low_latency`` is on. It needs every peer to listen, as this topology has them do.
  (The trials that showed it: docs/runtime.md.)
- Subscriber callbacks: zenoh-python runs each subscription's callback on a thread of its own
  (``pyo3-closure``), so one subscription's samples arrive in order, but the callbacks of two
  subscriptions (even on the same key, even for a local put) run concurrently, in any order.

No data is sent on any interface but loopback unless an endpoint says so: the peer default
listen endpoint here is ``tcp/127.0.0.1:0``, not zenoh's ``tcp/[::]:0``.

Publishers use ``CongestionControl.DROP`` (a put never blocks the loop), ``express`` and
``Priority.REAL_TIME`` by default. Subscriber callbacks run on zenoh's threads. Sessions are closed
explicitly (and, as a last resort, at interpreter exit): a session left open can hang the exit.
"""

from __future__ import annotations

import atexit
import json
import logging
import re
import weakref

import zenoh

from bus.transports.transport import (
    BusError,
    Callback,
    Publisher,
    Subscription,
    Transport,
    TransportConfig,
    TransportUnavailable,
)

log = logging.getLogger(__name__)

DEFAULT_PEER_LISTEN = ("tcp/127.0.0.1:0",)

LOW_LATENCY_GOSSIP_STRATEGY = {"peer": {"to_router": "always", "to_peer": "greater-zid"}}
"""With lowlatency links, only the greater zid dials: simultaneous dials left pairs unlinked."""

_SOURCE_LOCATION = re.compile(r"\s+at \S+\.rs:\d+\.?")


def _clean(err: BaseException) -> str:
    """A zenoh error message without the Rust source locations it carries."""
    return _SOURCE_LOCATION.sub("", str(err)).strip()


def build_zenoh_config(config: TransportConfig) -> zenoh.Config:
    """The zenoh.Config for `config`: `config.config_file` (or zenoh's defaults) with the fields of
    `config` written over it (connect and listen only when non-empty, unless there is no file)."""
    try:
        zconf = zenoh.Config.from_file(config.config_file) if config.config_file else zenoh.Config()
    except (zenoh.ZError, OSError) as err:
        raise TransportUnavailable(
            f"zenoh: cannot read config file {config.config_file}: {_clean(err)}"
        ) from err
    listen: tuple[str, ...] | None = config.listen
    if not listen and config.config_file:
        listen = None  # keep the file's
    elif not listen:
        listen = () if config.mode == "client" else DEFAULT_PEER_LISTEN
    settings: dict[str, object] = {
        "mode": config.mode,
        "scouting/multicast/enabled": config.multicast_scouting,
    }
    if config.connect or not config.config_file:
        settings["connect/endpoints"] = list(config.connect)
    if listen is not None:
        settings["listen/endpoints"] = list(listen)
    if config.low_latency:
        settings["transport/unicast/lowlatency"] = True
        settings["transport/unicast/qos/enabled"] = False
        settings["scouting/gossip/autoconnect_strategy"] = LOW_LATENCY_GOSSIP_STRATEGY
    if config.tls_dir:
        from bus.wire.security import access_control, tls_settings

        try:
            settings["transport/link/tls"] = tls_settings(config.tls_dir, config.tls_identity)
        except FileNotFoundError as err:
            raise TransportUnavailable(str(err)) from None
        if config.access_control:
            settings["access_control"] = access_control()
    elif config.access_control:
        raise ValueError("access_control needs mutual TLS (tls_dir): identities come from certificates")
    for key, value in settings.items():
        try:
            zconf.insert_json5(key, json.dumps(value))
        except zenoh.ZError as err:
            raise ValueError(f"zenoh: invalid setting {key} = {value!r}: {_clean(err)}") from err
    return zconf


class ZenohPublisher(Publisher):
    def __init__(self, key: str, publisher: zenoh.Publisher) -> None:
        super().__init__(key)
        self._publisher = publisher
        self._put = publisher.put

    def put(self, payload: bytes) -> None:
        try:
            self._put(payload)
        except zenoh.ZError as err:
            raise BusError(f"zenoh: cannot put on {self.key!r}: {_clean(err)}") from err

    @property
    def matching(self) -> bool:
        """Whether any subscriber (anywhere on the bus) matches this publisher's key now."""
        return bool(self._publisher.matching_status)

    def _close(self) -> None:
        self._publisher.undeclare()


class ZenohSubscription(Subscription):
    def __init__(self, key_expr: str, subscriber: zenoh.Subscriber[None]) -> None:
        super().__init__(key_expr)
        self._subscriber = subscriber

    def _close(self) -> None:
        self._subscriber.undeclare()


class ZenohTransport(Transport):
    """A zenoh session opened from a `TransportConfig` (see the module docstring for topology)."""

    def __init__(self, config: TransportConfig) -> None:
        super().__init__(config)
        zconf = build_zenoh_config(config)
        try:
            self._session = zenoh.open(zconf)
        except zenoh.ZError as err:
            raise TransportUnavailable(
                f"zenoh: cannot open a {config.mode} session "
                f"(listen {list(config.listen) or zconf.get_json('listen/endpoints')}, "
                f"connect {list(config.connect)}): {_clean(err)}"
            ) from err
        self._priority = zenoh.Priority.REAL_TIME if config.realtime_priority else zenoh.Priority.DEFAULT
        _OPEN.add(self)

    @property
    def session(self) -> zenoh.Session:
        """The zenoh session, for what this interface does not cover (liveliness, queries)."""
        return self._session

    @property
    def zid(self) -> str:
        """This session's zenoh id."""
        return str(self._session.zid())

    def peer_ids(self) -> list[str]:
        """Zenoh ids of the peers this session has a direct link to now."""
        return [str(z) for z in self._session.info.peers_zid()]

    def peer_count(self) -> int | None:
        return len(self.peer_ids())

    def _publisher(self, key: str, reliable: bool) -> Publisher:
        try:
            pub = self._session.declare_publisher(
                key,
                express=self.config.express,
                priority=self._priority,
                congestion_control=zenoh.CongestionControl.BLOCK
                if reliable
                else zenoh.CongestionControl.DROP,
            )
        except zenoh.ZError as err:
            raise BusError(f"zenoh: cannot declare a publisher on {key!r}: {_clean(err)}") from err
        return ZenohPublisher(key, pub)

    def _subscribe(self, key_expr: str, callback: Callback) -> Subscription:
        put = zenoh.SampleKind.PUT

        def on_sample(sample: zenoh.Sample) -> None:
            if sample.kind != put:
                return
            try:
                callback(str(sample.key_expr), sample.payload.to_bytes())
            except Exception:
                log.exception("subscription %r: callback failed on %s", key_expr, sample.key_expr)

        try:
            sub = self._session.declare_subscriber(key_expr, on_sample)
        except zenoh.ZError as err:
            raise BusError(f"zenoh: cannot subscribe to {key_expr!r}: {_clean(err)}") from err
        return ZenohSubscription(key_expr, sub)

    def _close(self) -> None:
        _OPEN.discard(self)
        self._session.close()


_OPEN: weakref.WeakSet[ZenohTransport] = weakref.WeakSet()


@atexit.register
def _close_forgotten_sessions() -> None:
    for transport in list(_OPEN):
        log.warning("closing %r left open at exit", transport)
        transport.close()
