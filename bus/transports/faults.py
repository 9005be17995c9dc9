"""Fault injection on the links, seeded and recorded: what a slow, lossy or noisy bus does.

A spec per link (`--fault LINK:KEY=VALUE,...`, or RuntimeConfig.faults), LINK one of
fieldbus (joint states, torques; trajectory segments go ahead of time and are not faulted) and
wiring (encoder samples, commands):

    delay=0.3ms       fixed extra latency of every message
    jitter=0.2ms      plus a random latency, distribution `jitter_dist`:
                        uniform      U[0, jitter]                       (default)
                        exponential  Exp(mean = jitter)  (a long tail, like a loaded network)
    drop=1%           each message lost independently with this probability
    burst=4           a loss takes the next burst−1 messages on the same key with it
    dup=1%            a message delivered twice
    reorder=1%        a message held back behind its successor (lockstep: one period later)
    corrupt=1%        one random bit of the payload's values flipped (not its 32-byte header:
                      a real link's CRC turns a damaged header into a loss; what gets through
                      is wrong numbers: NaN, huge or just wrong values)

Faults act where a message is received, per receiving process (as a real link loses a frame at
one receiver): `FaultyTransport` wraps every subscription whose key is on a faulted link. Each
decision draws from its own random stream, seeded by (fault seed, link, key, tick, receiver), so
a lockstep run is the same on any host however its messages interleave.

Lockstep: a delay adds to the message's simulated arrival (header sim_time); a lost message is
replaced by a LOST notice (bus.wire.messages.Lost) arriving when its receiver's timeout would notice
(the same sim_time): the plant then holds the last torque, a joint falls back, the dynamics
server reuses that joint's last input. A corrupted message carries its wrong numbers on (what the
receivers must survive: a non-finite torque is a miss, a wild one is clamped).
Realtime: a delay holds the message in a timer thread; a loss is silence.

Other kinds of fault, not on a link: `sensor:encoder_noise=1e-4,velocity_noise=0.05,stuck=3@0.5s`
(SimConfig: the plant's sensors, so the in-process reference sees them too), `dynamics:slow=0.3ms`
(added compute time per tick in the dynamics server), `process:kill=joint3@2s`,
`process:stop=dynamics@2s[,for=0.5s]` (SIGKILL / SIGSTOP by the launcher, seconds after start).
"""

from __future__ import annotations

import heapq
import math
import random
import re
import struct
import threading
import time
import zlib
from dataclasses import dataclass, field
from typing import Any

from bus.model.config import LINKS
from bus.transports.transport import Callback, InboxClaim, ProtocolError, Publisher, Subscription, Transport
from bus.wire import messages as m

LINK_FAULTS = ("delay", "jitter", "jitter_dist", "drop", "burst", "dup", "reorder", "corrupt")
JITTER_DISTRIBUTIONS = ("uniform", "exponential")
FAULT_HELP = __doc__.split("\n\n", 1)[1].split("Faults act")[0].strip()


class FaultSpecError(ValueError):
    """A fault spec that cannot be used; the message says which part and why."""


def parse_duration(text: str) -> float:
    match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(ms|us|µs|s)?\s*", text)
    if not match:
        raise FaultSpecError(f"not a duration: {text!r} (e.g. 0.3ms, 300us, 0.0003s)")
    return float(match[1]) * {"ms": 1e-3, "us": 1e-6, "µs": 1e-6, "s": 1.0, None: 1.0}[match[2]]


def parse_probability(text: str) -> float:
    match = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(%)?\s*", text)
    if not match:
        raise FaultSpecError(f"not a probability: {text!r} (e.g. 1% or 0.01)")
    p = float(match[1]) / (100.0 if match[2] else 1.0)
    if not 0.0 <= p <= 1.0:
        raise FaultSpecError(f"probability {text!r} is outside [0, 1]")
    return p


@dataclass(frozen=True)
class LinkFaults:
    """The faults of one link (see the module docstring); all zero = a clean link."""

    delay: float = 0.0
    jitter: float = 0.0
    jitter_dist: str = "uniform"
    drop: float = 0.0
    burst: int = 1
    dup: float = 0.0
    reorder: float = 0.0
    corrupt: float = 0.0

    def __post_init__(self) -> None:
        for name in ("delay", "jitter"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise FaultSpecError(f"{name} must be a finite latency ≥ 0 s, not {value!r}")
        for name in ("drop", "dup", "reorder", "corrupt"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0 <= value <= 1):
                raise FaultSpecError(f"{name} must be a probability in [0, 1], not {value!r}")
        if self.jitter_dist not in JITTER_DISTRIBUTIONS:
            raise FaultSpecError(f"jitter_dist must be one of {', '.join(JITTER_DISTRIBUTIONS)}")
        if not (isinstance(self.burst, int) and self.burst >= 1):
            raise FaultSpecError(f"burst must be an integer ≥ 1, not {self.burst!r}")

    @property
    def active(self) -> bool:
        return any((self.delay, self.jitter, self.drop, self.dup, self.reorder, self.corrupt))

    @classmethod
    def parse(cls, text: str) -> LinkFaults:
        """`delay=0.3ms,jitter=0.2ms,drop=1%` → LinkFaults."""
        values: dict[str, Any] = {}
        for item in filter(None, (part.strip() for part in text.split(","))):
            name, sep, value = item.partition("=")
            name = name.strip()
            if not sep or name not in LINK_FAULTS:
                raise FaultSpecError(f"unknown link fault {item!r}; kinds: {', '.join(LINK_FAULTS)}")
            try:
                cls._parse_value(values, name, value)
            except FaultSpecError as e:
                raise FaultSpecError(f"{item}: {e}") from None
        return cls(**values)

    @staticmethod
    def _parse_value(values: dict[str, Any], name: str, value: str) -> None:
        if name in ("delay", "jitter"):
            values[name] = parse_duration(value)
        elif name == "jitter_dist":
            values[name] = value.strip()
        elif name == "burst":
            if not value.strip().isdigit():
                raise FaultSpecError(f"burst must be an integer ≥ 1, not {value!r}")
            values[name] = int(value)
        else:
            values[name] = parse_probability(value)

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class FaultPlan:
    """Every fault of a run, parsed: per link, sensors, the dynamics server, processes."""

    links: dict[str, LinkFaults] = field(default_factory=dict)
    sensor: dict[str, Any] = field(default_factory=dict)  # SimConfig fields
    dynamics_slow: float = 0.0
    process: list[dict[str, Any]] = field(default_factory=list)  # {"action", "node", "at", "for"}


def parse_faults(specs: list[str]) -> FaultPlan:
    """Parse --fault arguments (see the module docstring). FaultSpecError names the bad part."""
    links: dict[str, LinkFaults] = {}
    sensor: dict[str, Any] = {}
    slow = 0.0
    process: list[dict[str, Any]] = []
    for spec in specs:
        try:
            _parse_one(spec, links, sensor, process)
        except FaultSpecError as e:
            raise FaultSpecError(f"--fault {spec!r}: {e}") from None
        target, _, body = spec.partition(":")
        if target == "dynamics":
            slow = parse_duration(body.partition("=")[2])
    return FaultPlan(links, sensor, slow, process)


def _parse_one(
    spec: str, links: dict[str, LinkFaults], sensor: dict[str, Any], process: list[dict[str, Any]]
) -> None:
    target, sep, body = spec.partition(":")
    if not sep or not body.strip():
        raise FaultSpecError(
            f"fault {spec!r} is not TARGET:KIND=VALUE,... "
            "(TARGET: fieldbus, wiring, sensor, dynamics, process)"
        )
    if target in LINKS:
        links[target] = LinkFaults.parse(body)
    elif target == "sensor":
        for item in body.split(","):
            name, _, value = item.partition("=")
            if name == "encoder_noise":
                sensor["encoder_noise_std"] = _positive(value, name)
            elif name == "velocity_noise":
                sensor["velocity_noise_std"] = _positive(value, name)
                sensor["velocity_sensor"] = True
            elif name == "stuck":
                joint, at, t = value.partition("@")
                if joint not in ("1", "2", "3", "4", "5", "6") or not at:
                    raise FaultSpecError(f"stuck={value!r}: expected JOINT@TIME, e.g. stuck=3@0.5s")
                sensor.setdefault("stuck_encoders", {})[joint] = parse_duration(t)
            else:
                raise FaultSpecError(
                    f"unknown sensor fault {item!r}; kinds: encoder_noise, velocity_noise, stuck"
                )
    elif target == "dynamics":
        name, _, value = body.partition("=")
        if name != "slow":
            raise FaultSpecError(f"unknown dynamics fault {body!r}; kind: slow=DURATION")
        parse_duration(value)
    elif target == "process":
        action: dict[str, Any] = {}
        for item in body.split(","):
            name, _, value = item.partition("=")
            if name in ("kill", "stop"):
                node, at, t = value.partition("@")
                if not node or not at:
                    raise FaultSpecError(f"{name}={value!r}: expected NODE@TIME, e.g. {name}=joint3@2s")
                action.update(action=name, node=node, at=parse_duration(t))
            elif name == "for":
                action["for"] = parse_duration(value)
            else:
                raise FaultSpecError(f"unknown process fault {item!r}; kinds: kill, stop (and for=)")
        if "action" not in action:
            raise FaultSpecError(f"process fault {body!r} names no kill= or stop=")
        process.append(action)
    else:
        raise FaultSpecError(
            f"unknown fault target {target!r}; targets: fieldbus, wiring, sensor, dynamics, process"
        )


def _positive(value: str, name: str) -> float:
    try:
        x = float(value)
    except ValueError:
        raise FaultSpecError(f"{name}={value!r} is not a number") from None
    if not (math.isfinite(x) and x >= 0):
        raise FaultSpecError(f"{name} must be finite and ≥ 0")
    return x


# ------------------------------------------------------------------------------ the injector


@dataclass
class FaultCounters:
    received: int = 0
    dropped: int = 0
    duplicated: int = 0
    reordered: int = 0
    corrupted: int = 0
    delayed: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


_KINDS = {"drop": 1, "burst": 2, "dup": 3, "reorder": 4, "corrupt": 5, "jitter": 6, "bit": 7}


class LinkInjector:
    """The faults of one link at one receiver. `receive(key, payload)` returns what to deliver:
    a list of (payload, delay_s) in order (delay_s only used in realtime)."""

    def __init__(self, link: str, faults: LinkFaults, seed: int, receiver: str, clock: str, period: float):
        self.link, self.faults, self.seed, self.receiver = link, faults, seed, receiver
        self.lockstep = clock == "lockstep"
        self.period = period
        self.counters = FaultCounters()
        self._burst_left: dict[str, int] = {}
        self._held: dict[str, tuple[bytes, float]] = {}
        self._salt = zlib.crc32(f"{link}/{receiver}".encode())

    def _rng(self, key: str, k: int, kind: str) -> random.Random:
        return random.Random(hash((self.seed, self._salt, zlib.crc32(key.encode()), k, _KINDS[kind])))

    def receive(self, key: str, payload: bytes) -> list[tuple[bytes, float]]:
        f = self.faults
        self.counters.received += 1
        try:
            msg = m.decode(payload)
        except ProtocolError:
            return [(payload, 0.0)]  # the node counts it as malformed
        h = msg.header
        if h.type in (m.MessageType.CONTROL, m.MessageType.STATUS, m.MessageType.LOST, m.MessageType.SEGMENT):
            return [(payload, 0.0)]  # segments go ahead of time, acknowledged: not faulted
        k = h.k
        lost = False
        if self._burst_left.get(key, 0) > 0:
            self._burst_left[key] -= 1
            lost = True
        elif f.drop and self._rng(key, k, "drop").random() < f.drop:
            lost = True
            self._burst_left[key] = f.burst - 1
        if not lost and f.corrupt and self._rng(key, k, "corrupt").random() < f.corrupt:
            self.counters.corrupted += 1
            bit = self._rng(key, k, "bit").randrange(8 * m.HEADER.size, 8 * len(payload))
            data = bytearray(payload)
            data[bit // 8] ^= 1 << (bit % 8)
            payload = bytes(data)
            try:
                msg = m.decode(payload)
                h = msg.header
            except ProtocolError:
                lost = self.lockstep  # realtime: delivered, and the receiver drops it as malformed
        delay = f.delay
        if f.jitter:
            r = self._rng(key, k, "jitter").random()
            delay += f.jitter * (r if f.jitter_dist == "uniform" else -math.log(1.0 - r))
        if delay:
            self.counters.delayed += 1
        reorder = f.reorder and self._rng(key, k, "reorder").random() < f.reorder
        if lost:
            self.counters.dropped += 1
            if not self.lockstep:
                return []
            return [(m.encode_lost(h, h.sim_time + delay, h.send_ns), 0.0)]
        if self.lockstep:
            if reorder:
                self.counters.reordered += 1
                delay += self.period
            if delay:
                payload = _with_sim_time(payload, h.sim_time + delay)
            out = [(payload, 0.0)]
        else:
            if reorder:
                self.counters.reordered += 1
                self._held[key] = (payload, delay)
                return []
            out = [(payload, delay)]
            held = self._held.pop(key, None)
            if held is not None:
                out.append(held)
        if f.dup and self._rng(key, k, "dup").random() < f.dup:
            self.counters.duplicated += 1
            out.append(out[0])
        return out


def _with_sim_time(payload: bytes, sim_time: float) -> bytes:
    """The same message with its header's sim_time (offset 16, f64) replaced."""
    return payload[:16] + struct.pack("<d", sim_time) + payload[24:]


class FaultyTransport(Transport):
    """A transport whose subscriptions on faulted links pass through their LinkInjector.

    Realtime delays are served by one timer thread, in due order."""

    def __init__(self, inner: Transport, injectors: dict[str, LinkInjector], prefix: str = "ddarm"):
        super().__init__(inner.config)
        self.inner = inner
        self.injectors = injectors
        self.prefix = prefix
        self._heap: list[tuple[float, int, Callback, str, bytes]] = []
        self._cv = threading.Condition()
        self._seq = 0
        self._stop = False
        self._timer = threading.Thread(target=self._deliver_due, name="fault-delays", daemon=True)
        self._timer.start()

    def _injector(self, key_expr: str) -> LinkInjector | None:
        chunks = key_expr.split("/")
        if len(chunks) >= 2 and chunks[0] == self.prefix:
            return self.injectors.get(chunks[1])
        return None

    def _publisher(self, key: str, reliable: bool) -> Publisher:
        return self.inner.publisher(key, reliable)

    def _subscribe(self, key_expr: str, callback: Callback) -> Subscription:
        injector = self._injector(key_expr)
        if injector is None:
            return self.inner.subscribe(key_expr, callback)

        def faulty(key: str, payload: bytes) -> None:
            for out, delay in injector.receive(key, payload):
                if delay > 0 and not injector.lockstep:
                    self._schedule(time.monotonic() + delay, callback, key, out)
                else:
                    callback(key, out)

        return self.inner.subscribe(key_expr, faulty)

    def _schedule(self, due: float, callback: Callback, key: str, payload: bytes) -> None:
        with self._cv:
            self._seq += 1
            heapq.heappush(self._heap, (due, self._seq, callback, key, payload))
            self._cv.notify()

    def _deliver_due(self) -> None:
        while True:
            with self._cv:
                while not self._stop and (not self._heap or self._heap[0][0] > time.monotonic()):
                    timeout = self._heap[0][0] - time.monotonic() if self._heap else None
                    self._cv.wait(timeout=timeout)
                if self._stop:
                    return
                _, _, callback, key, payload = heapq.heappop(self._heap)
            try:
                callback(key, payload)
            except Exception:  # as a transport callback: logged by the caller's conventions
                pass

    def peer_count(self) -> int | None:
        return self.inner.peer_count()

    def can_stats(self) -> dict[str, Any]:
        stats = getattr(self.inner, "can_stats", None)
        return stats() if stats is not None else {}

    def mq_stats(self) -> dict[str, Any]:
        stats = getattr(self.inner, "mq_stats", None)
        return stats() if stats is not None else {}

    def claim_receive(self) -> InboxClaim | None:
        return self.inner.claim_receive()  # its callbacks are the faulty ones: faults still act

    def fault_stats(self) -> dict[str, dict[str, int]]:
        return {link: inj.counters.as_dict() for link, inj in self.injectors.items()}

    def _close(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify()
        self._timer.join(timeout=1.0)
        self.inner.close()


def with_faults(
    transport: Transport,
    faults: dict[str, dict[str, Any]],
    seed: int,
    receiver: str,
    clock: str,
    period: float,
) -> Transport:
    """`transport`, or a FaultyTransport over it when any link in `faults` has an active fault."""
    injectors = {}
    for link, spec in faults.items():
        lf = LinkFaults(**spec)
        if lf.active:
            injectors[link] = LinkInjector(link, lf, seed, receiver, clock, period)
    return FaultyTransport(transport, injectors) if injectors else transport
