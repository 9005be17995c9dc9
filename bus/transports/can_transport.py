"""CAN backend (python-can) and the link router that binds each link to its own transport.

A CAN link is written ``can:INTERFACE:CHANNEL[:PORT]`` (classic frames, bus/can/ddarm.dbc) or
``canfd:INTERFACE:CHANNEL[:PORT]`` (CAN FD, bus/can/ddarm_fd.dbc):

    can:socketcan:vcan0                 SocketCAN: a vcan, or a real can0 (Linux with CONFIG_CAN)
    can:udp_multicast:239.74.163.2      python-can over UDP multicast, for kernels without
    can:udp_multicast:239.74.163.2:43114  SocketCAN; PORT (default 43113) keeps links apart
    can:virtual:NAME                    python-can's in-process bus (unit tests)

Each process opens one python-can bus per CAN link; a receive thread turns frames into ddarm
messages (bus.can.frames.FrameAssembler) and calls the subscriptions whose key expression
matches. On SocketCAN the bus only hands the process the frames it subscribes to: the ids its
subscriptions want are set as the socket's acceptance filters (CAN_RAW_FILTER, as a CAN
controller's acceptance masks), so the kernel drops the rest without waking the process (a CT
tick's 16 frames reached every node of a link before: 120 deliveries across the nine, 36 now,
counted from the subscriptions).
Error frames still reach every node (python-can's error mask). Elsewhere (udp_multicast,
virtual) every frame is received and the unwanted ones are skipped before decoding.

Every message a node puts is cut into frames by the DBC (bus.can.frames.FrameCodec). Nothing it
receives can raise into the node: bad frames (unknown id, wrong length, a payload that does not
decode, a wild tick, error frames) are dropped and counted (`stats()`); a bus-off error frame
makes the transport reopen its bus (recovery), counted too. (On SocketCAN an unknown id never
gets past the acceptance filters, so it is dropped there, uncounted, as on a real controller.)

A run binds its links by name (RuntimeConfig.links): "fieldbus" (supervisor, dynamics server,
joints: keys ddarm/fieldbus/**), "wiring" (joints ↔ plant: ddarm/wiring/**), each "zenoh" or a
CAN link. The control plane (CONTROL, STATUS: JSON lifecycle and heartbeats) always stays on
the zenoh session, like a CANopen device's configuration network: no heartbeat frame loads the
fieldbus; a node's frames of every tick show it alive there.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from dataclasses import dataclass
from typing import Any

from bus.can.frames import FrameAssembler, FrameCodec
from bus.transports.transport import (
    BusError,
    Callback,
    InboxClaim,
    Publisher,
    RawInbox,
    Subscribers,
    Subscription,
    Transport,
    TransportConfig,
    TransportUnavailable,
    key_matches,
)

log = logging.getLogger(__name__)

CAN_INTERFACES = ("socketcan", "udp_multicast", "virtual")
DEFAULT_UDP_PORT = 43113
CAN_ERR_BUSOFF = 0x40  # SocketCAN error class bit in an error frame's id (linux/can/error.h)
#: An acceptance filter that passes no frame we send (only an extended id 0x1FFFFFFF): python-can
#: reads an empty filter list as "pass everything", so a node that wants nothing gets this one.
ACCEPT_NOTHING = ({"can_id": 0x1FFFFFFF, "can_mask": 0x1FFFFFFF, "extended": True},)


def acceptance_filters(wanted_ids: list[int]) -> list[dict[str, Any]]:
    """python-can filters that pass exactly these standard (11-bit) ids, data frames only."""
    if not wanted_ids:
        return list(ACCEPT_NOTHING)
    return [{"can_id": i, "can_mask": 0x7FF, "extended": False} for i in sorted(wanted_ids)]


@dataclass(frozen=True)
class CanLink:
    """A parsed CAN link spec (see the module docstring)."""

    fd: bool
    interface: str
    channel: str
    port: int | None = None

    @classmethod
    def parse(cls, spec: str) -> CanLink:
        parts = spec.split(":")
        if len(parts) not in (3, 4) or parts[0] not in ("can", "canfd"):
            raise ValueError(
                f"CAN link {spec!r} is not can|canfd:INTERFACE:CHANNEL[:PORT] "
                "(e.g. can:socketcan:vcan0, can:udp_multicast:239.74.163.2)"
            )
        kind, interface, channel = parts[:3]
        if interface not in CAN_INTERFACES:
            raise ValueError(f"CAN link {spec!r}: interface must be one of {', '.join(CAN_INTERFACES)}")
        if not channel:
            raise ValueError(f"CAN link {spec!r}: empty channel")
        port = None
        if len(parts) == 4:
            if interface != "udp_multicast" or not parts[3].isdigit() or not 0 < int(parts[3]) < 65536:
                raise ValueError(f"CAN link {spec!r}: a PORT (1..65535) is for udp_multicast only")
            port = int(parts[3])
        return cls(kind == "canfd", interface, channel, port)

    def __str__(self) -> str:
        tail = f":{self.port}" if self.port is not None else ""
        return f"{'canfd' if self.fd else 'can'}:{self.interface}:{self.channel}{tail}"

    def open_bus(self) -> Any:
        """A python-can bus on this link (receives every frame but its own)."""
        import can

        kwargs: dict[str, Any] = {"interface": self.interface, "channel": self.channel, "fd": self.fd}
        if self.interface == "udp_multicast":
            kwargs["port"] = self.port or DEFAULT_UDP_PORT
        else:
            kwargs["receive_own_messages"] = False
        try:
            return can.Bus(**kwargs)
        except (can.CanError, OSError, ValueError) as e:
            raise TransportUnavailable(f"CAN link {self}: cannot open: {e}") from e


def check_link_spec(spec: str) -> None:
    """ValueError unless `spec` is "auto", "zenoh", "mq" (the launcher names its queues),
    mq:NAMESPACE or a CAN link."""
    if spec.startswith("mq:"):
        from bus.transports.mq_transport import parse_link

        parse_link(spec)
    elif spec not in ("zenoh", "mq", "auto"):
        CanLink.parse(spec)


class CanPublisher(Publisher):
    def __init__(self, transport: CanTransport, key: str) -> None:
        super().__init__(key)
        self.transport = transport
        self.paced = "/segment/" in key  # trajectory segments: spread over ticks, not a burst

    def put(self, payload: bytes) -> None:
        if self._closed:
            raise BusError(f"{self!r} is closed")
        self.transport.send(payload, paced=self.paced)


class CanTransport(Transport):
    """One CAN link (config.can_link) as a Transport; see the module docstring."""

    def __init__(self, config: TransportConfig) -> None:
        super().__init__(config)
        self.link = CanLink.parse(config.can_link)
        self.codec = FrameCodec(self.link.fd, config.can_period)
        self.assembler = FrameAssembler(self.codec)
        self.counters = self.assembler.counters
        self.frames_sent = 0
        self.pace_s = config.can_period / 4  # segment frames: at most 4 per period
        self._ignored: frozenset[int] = frozenset(self.codec.key_by_id)
        self._send_lock = threading.Lock()
        self._bus = self.link.open_bus()
        self._subs = Subscribers(on_change=self._update_ignored)
        self._apply_acceptance_filters()
        self._stop = threading.Event()
        self._rx = threading.Thread(target=self._receive, name=f"can-rx {self.link}", daemon=True)
        self._rx.start()

    def _publisher(self, key: str, reliable: bool) -> Publisher:
        return CanPublisher(self, key)

    def _subscribe(self, key_expr: str, callback: Callback) -> Subscription:
        return self._subs.add(key_expr, callback)

    def _update_ignored(self) -> None:
        """Ids of the DBC that no subscription here wants: skipped before any decoding (a bus
        node sees every frame; decoding them all would cost each process the whole bus)."""
        patterns = self._subs.patterns()
        self._ignored = frozenset(
            frame_id
            for frame_id, key in self.codec.key_by_id.items()
            if not any(key_matches(p, tuple(key.split("/"))) for p in patterns)
        )
        self._apply_acceptance_filters()

    def wanted_ids(self) -> list[int]:
        """The DBC ids some subscription here wants (the socket's acceptance filters on SocketCAN)."""
        return sorted(set(self.codec.key_by_id) - self._ignored)

    def _apply_acceptance_filters(self) -> None:
        """On SocketCAN, let the kernel pass only the wanted ids (the rest never wake this process)."""
        if self.link.interface == "socketcan":
            self._bus.set_filters(acceptance_filters(self.wanted_ids()))

    def send(self, payload: bytes, paced: bool = False) -> None:
        """Cut one ddarm message into its DBC frames and send them (a failed send is counted)."""
        import can

        frames = self.codec.frames(payload)
        self.counters.clipped = self.codec.clipped
        with self._send_lock:
            for frame in frames:
                msg = can.Message(
                    arbitration_id=frame.frame_id,
                    data=frame.data,
                    is_extended_id=False,
                    is_fd=frame.fd,
                    bitrate_switch=frame.fd,
                )
                try:
                    self._bus.send(msg)
                    self.frames_sent += 1
                except (can.CanError, OSError) as e:
                    self.counters.send_errors += 1
                    log.warning("CAN link %s: send failed: %s", self.link, e)
                if paced:
                    time.sleep(self.pace_s)

    def _receive(self) -> None:
        import can

        while not self._stop.is_set():
            try:
                msg = self._bus.recv(timeout=0.05)
            except (can.CanError, OSError, ValueError) as e:
                self.counters.bad_payload += 1
                log.debug("CAN link %s: receive error: %s", self.link, e)
                continue
            if msg is None or msg.arbitration_id in self._ignored and not msg.is_error_frame:
                continue
            if msg.is_error_frame:
                self.counters.error_frames += 1
                if msg.arbitration_id & CAN_ERR_BUSOFF:
                    self.counters.bus_off += 1
                    self._recover()
                continue
            if msg.is_remote_frame or msg.is_extended_id:
                self.counters.frames += 1
                self.counters.unknown_id += 1
                continue
            for key, payload in self.assembler.feed(msg.arbitration_id, bytes(msg.data)):
                self._subs.dispatch(key, payload)

    def _recover(self) -> None:
        """Bus-off: close and reopen the python-can bus (as a controller's restart does)."""
        log.warning("CAN link %s: bus-off; reopening the bus", self.link)
        with self._send_lock:
            try:
                self._bus.shutdown()
            except Exception:
                log.debug("shutdown after bus-off failed", exc_info=True)
            for attempt in range(50):
                if self._stop.is_set():
                    return
                try:
                    self._bus = self.link.open_bus()
                    self._apply_acceptance_filters()
                    return
                except TransportUnavailable:
                    time.sleep(0.01 * (attempt + 1))
        log.error("CAN link %s: could not reopen after bus-off", self.link)

    def stats(self) -> dict[str, Any]:
        return {"link": str(self.link), "frames_sent": self.frames_sent, **self.counters.as_dict()}

    def _close(self) -> None:
        self._stop.set()
        self._rx.join(timeout=1.0)
        try:
            self._bus.shutdown()
        except Exception:
            log.debug("CAN bus shutdown failed", exc_info=True)


class LinkRouter(Transport):
    """One Transport to the node, several underneath: each key goes to its link's transport.

    ddarm/fieldbus/** → links["fieldbus"], ddarm/wiring/** → links["wiring"], anything else →
    the control transport (zenoh). A subscription is declared on every transport its key
    expression can match.
    """

    def __init__(self, control: Transport, links: dict[str, Transport], prefix: str = "ddarm") -> None:
        super().__init__(control.config)
        self.control = control
        self.links = links
        self.prefix = prefix

    def _route(self, key_expr: str) -> list[Transport]:
        chunks = key_expr.split("/")
        if len(chunks) >= 2 and chunks[0] == self.prefix and chunks[1] in self.links:
            return [self.links[chunks[1]]]
        if len(chunks) >= 2 and chunks[0] == self.prefix and chunks[1] in ("*", "**"):
            return [self.control, *self.links.values()]
        return [self.control]

    def _publisher(self, key: str, reliable: bool) -> Publisher:
        return self._route(key)[0].publisher(key, reliable)

    def _subscribe(self, key_expr: str, callback: Callback) -> Subscription:
        subs = [t.subscribe(key_expr, callback) for t in self._route(key_expr)]
        return subs[0] if len(subs) == 1 else _Subscriptions(key_expr, subs)

    def peer_count(self) -> int | None:
        return self.control.peer_count()

    def can_stats(self) -> dict[str, Any]:
        return {name: t.stats() for name, t in self.links.items() if isinstance(t, CanTransport)}

    def mq_stats(self) -> dict[str, Any]:
        from bus.transports.mq_transport import MqTransport

        return {name: t.stats(name) for name, t in self.links.items() if isinstance(t, MqTransport)}

    def claim_receive(self) -> InboxClaim | None:
        """The inbox of the node's one same-host transport, if it has one and nothing else on
        its links needs a thread of its own (CAN links keep their receive threads anyway)."""
        claims = [c for t in dict.fromkeys(self.links.values()) if (c := t.claim_receive()) is not None]
        return claims[0] if len(claims) == 1 else None

    def raw_inbox(self) -> RawInbox | None:
        inboxes = [r for t in dict.fromkeys(self.links.values()) if (r := t.raw_inbox()) is not None]
        return inboxes[0] if len(inboxes) == 1 else None

    def _close(self) -> None:
        for t in dict.fromkeys(self.links.values()):  # links of one namespace share a transport
            t.close()
        self.control.close()


class _Subscriptions(Subscription):
    def __init__(self, key_expr: str, subs: list[Subscription]) -> None:
        super().__init__(key_expr)
        self.subs = subs

    def _close(self) -> None:
        for s in self.subs:
            s.close()


def open_bus(
    config: TransportConfig, links: dict[str, str] | None = None, period: float = 0.002, node: str = ""
) -> Transport:
    """The transport a role uses: `config`'s own backend, with every link in `links` that is not
    "zenoh" bound to its CAN link or its same-host message queues (mq:NAMESPACE; `node` names
    the inbox this process reads) instead. Closing it closes them all."""
    from bus.transports.mq_transport import MqTransport
    from bus.transports.transport import open_transport

    control = open_transport(config)
    # "auto" the launcher resolves; a role started by hand with it rides zenoh
    own_links = {name: spec for name, spec in (links or {}).items() if spec not in ("zenoh", "auto")}
    if not own_links:
        return control
    opened: dict[str, Transport] = {}
    try:
        for name, spec in own_links.items():
            if spec.startswith("mq"):  # one transport (one inbox) for the links of a namespace
                same = [n for n, sp in own_links.items() if sp == spec]
                if same[0] != name:
                    opened[name] = opened[same[0]]
                    continue
                opened[name] = MqTransport(
                    dataclasses.replace(config, mq_link=spec, mq_node=node), tuple(same)
                )
                continue
            opened[name] = CanTransport(
                dataclasses.replace(config, backend="can", can_link=spec, can_period=period)
            )
    except BaseException:
        for t in dict.fromkeys(opened.values()):
            t.close()
        control.close()
        raise
    return LinkRouter(control, opened)
