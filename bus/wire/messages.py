"""The messages of one tick and of the control plane, their keys and their binary codecs.

Every message starts with the same 32-byte header (little-endian):

    offset  type  field
    0       u8    protocol version (PROTOCOL_VERSION); a peer with another version is refused
    1       u8    message type (MessageType)
    2       u16   joint index 0..5, or ALL_JOINTS (0xFFFF)
    4       u32   tick k
    8       f64   sample_time: the plant's simulated time of sample k, s (k·T)
    16      f64   sim_time: simulated time at which this message reaches its receiver, s
                  (= sample_time plus every simulated latency on its path; lockstep decides
                  deadlines and apply instants on it, so runs are the same on any host)
    24      i64   send_ns: the sender's CLOCK_MONOTONIC at send, ns (measured hop latency)

then the type's payload. Floats stay float64 end to end, so a lockstep run reproduces the
in-process reference bit for bit.

| type | key (prefix ddarm/) | from → to | payload |
| --- | --- | --- | --- |
| SAMPLE | wiring/sample | plant → joints | 6 counts i64, 6 q_meas f64 rad, 6 v_meas f64 rad/s (NaN: none) |
| JOINT_STATE | fieldbus/state/{j} | joint j → dynamics | q f64 rad, v_hat f64 rad/s, u f64 rad/s² |
| TORQUE | fieldbus/torque | dynamics → joints | τ 6 f64 N·m, compute_ns i64 (its inverse dynamics) |
| COMMAND | wiring/command/{j} | joint j → plant | τ f64 N·m, flags u8 (FLAG_*) |
| SEGMENT | fieldbus/segment/{j} | supervisor → joint j | index, count u16; t_start, duration, c0..c5 f64 |
| CONTROL | control | supervisor → all | UTF-8 JSON object: bus.wire.control_plane.Control |
| STATUS | status/{node} | every node → supervisor | UTF-8 JSON object: bus.wire.control_plane.Status |
| STATUS | start | plant → joints, dynamics | JSON: node, warm_start {start_tick, ...}; once (realtime) |
| HEARTBEAT | status/{node} | node → supervisor (ACTIVE) | node u8 (NODE_NAMES index), tick i64 (−1: none) |
| LOST | the lost message's key | fault layer → receiver (lockstep) | lost type u8 (bus.transports.faults) |
| TELEMETRY | telemetry/{node} | plant, dynamics, joints → supervisor | u32 n, n bytes JSON meta, a file |
| LIVE | live/{node} | plant, dynamics, joints → supervisor | source u8, then its fields (below) |

{j} in keys is the 1-based joint number, as people count joints. The plant and the dynamics
server read the six joints' keys with one wildcard subscription each (one callback thread).
The six encoder readings of a sample travel in one message: each zenoh put costs CPU here,
and six puts in a row would delay the sixth joint's sample (a CAN wiring link would send a
frame per joint). The prefix "ddarm" can be changed (KeySpace) so that several runs can share
one network.

HEARTBEAT is a node's heartbeat while it is ACTIVE (bus.node.Heartbeat.beat): the same key as its
STATUS, 41 bytes, no JSON for the node to build or for the supervisor to read (a STATUS costs
each ~100–300 µs of CPU on a cold cache here, and the eight nodes beat 20 times a second); the
full STATUS goes out instead whenever what it says (state, error, the role's status fields but
the tick) has changed since the last one, and at least once a second with the counters. The
header's k is the node's STATUS sequence number. `decode` refuses an unknown node index, a tick
below −1 and a joint index other than ALL_JOINTS.

TELEMETRY carries a node's telemetry file of one run ({node, label, file, sha256} and the bytes)
to the supervisor, which writes it into the run directory (so hosts need not share a file
system): sent once at deactivate (reliable, off the tick path). `decode` refuses a file name or
label that is not a plain name (no path) and a file whose SHA-256 does not match.

LIVE is the live view's stream (`ddarm run --live`, bus.model.config.LiveConfig; off by default, and
then never sent): every N-th tick (trajectory row k, N = LiveConfig.every(T)) the plant and the
dynamics server each put one on their own key, from their tick path, over the control plane,
and each joint every JOINT_LIVE_DECIMATION·N-th (its hops and v̂: the joints' other fields reach
the view in the plant's and the dynamics server's, and six joints' 50 puts a second cost more
CPU than the rest of the view); the supervisor serves them to Foxglove (supervisor.live). The
header's k is the row, joint the joint's index (ALL_JOINTS for
the plant and the dynamics server), sample_time the row's wire sample time. Payload by source:

    PLANT     q 6 f64 rad, v 6 f64 rad/s (true, at sample k), τ 6 f64 N·m taken for tick k
              (NaN: not in yet), command hop latency 6 i64 ns (−1: none yet, −2: not measured),
              braked u8 (bit j: axis j+1), flags u8 (LIVE_STOPPING, LIVE_DONE), late commands
              u32, watchdog trips u32 (the counts so far); then the six joints' side of tick k:
              q_meas 6 f64 rad (the encoder readings sent), saturated u8 and fallback u8 (bit
              j: joint j+1's command flags), fallback commands so far 6 u32
    DYNAMICS  state hop latency 6 i64 ns, compute i64 ns (inverse dynamics + encode), budget
              misses u32, τ computed u32; v̂ 6 f64 rad/s (the joints' estimates it computed on)
    JOINT     q, q_d, v̂, τ f64 (rad, rad, rad/s, N·m: the command sent), sample and torque hop
              latency i64 ns (−1: none, IJC has no torque hop), flags u8 (LIVE_SATURATED,
              LIVE_FALLBACK), deadline misses u32 (so far)

`decode` refuses a LIVE of another length, an unknown source, a joint index that does not fit
the source, unknown flag bits and non-finite angles, velocities or joint torques (the plant's
τ may be NaN: not applied yet).
"""

from __future__ import annotations

import hashlib
import json
import math
import struct
from dataclasses import dataclass
from enum import IntEnum
from typing import Any, NamedTuple

from bus.errors import ProtocolError, ProtocolVersionError
from bus.model.config import LINKS
from bus.model.segments import Segment
from bus.wire.control_plane import PLAIN_NAME, Control, Status

PROTOCOL_VERSION = 1
ALL_JOINTS = 0xFFFF

HEADER = struct.Struct("<BBHIddq")
FLAG_FALLBACK = 1  # the joint applied its declared fallback (no dynamics torque by the deadline)
FLAG_SATURATED = 2  # the torque was clamped to the joint's limit


class MessageType(IntEnum):
    SAMPLE = 1
    JOINT_STATE = 2
    TORQUE = 3
    COMMAND = 4
    SEGMENT = 5
    CONTROL = 6
    STATUS = 7
    LOST = 8
    TELEMETRY = 9
    LIVE = 10
    HEARTBEAT = 11


#: The nodes of a run, by name: the supervisor (listed first: it is started first, as the hub
#: peer), the plant, the dynamics server and the six joint boards; a HEARTBEAT names its node by
#: its index here.
NODE_NAMES = ("supervisor", "plant", "dynamics", *(f"joint{j}" for j in range(1, 7)))


class LiveSource(IntEnum):
    """Who sent a LIVE message (its payload's first byte)."""

    PLANT = 1
    DYNAMICS = 2
    JOINT = 3


#: LIVE payloads by source (after the source byte; module docstring)
LIVE_PAYLOADS = {
    LiveSource.PLANT: struct.Struct("<6d6d6d6qBBII6dBB6I"),
    LiveSource.DYNAMICS: struct.Struct("<6qqII6d"),
    LiveSource.JOINT: struct.Struct("<ddddqqBI"),
}
LIVE_STOPPING = 1  # plant: a safe stop is under way (or complete)
LIVE_DONE = 2  # plant: the run is over (its last tick, or the safe stop complete)
LIVE_SATURATED = 1  # joint: the torque was clamped to its limit
LIVE_FALLBACK = 2  # joint: the declared fallback τ = J u (no τ(k) by the deadline)
MAX_COUNT = 2**32 - 1  # LIVE counts are u32: larger ones are sent as this
JOINT_LIVE_DECIMATION = 10  # a joint's LIVE every 10·N ticks (5 Hz at the default 50 Hz)


PAYLOADS = {
    MessageType.SAMPLE: struct.Struct("<6q6d6d"),
    MessageType.JOINT_STATE: struct.Struct("<ddd"),
    MessageType.TORQUE: struct.Struct("<6dq"),
    MessageType.COMMAND: struct.Struct("<dB"),
    MessageType.SEGMENT: struct.Struct("<HHdd6d"),
    MessageType.LOST: struct.Struct("<B"),
    MessageType.HEARTBEAT: struct.Struct("<Bq"),
}


# The tick's messages are NamedTuples, immutable like the dataclasses below and built per message
# at a fraction of a frozen dataclass's cost (its __init__ sets each field through object.__setattr__).


class Header(NamedTuple):
    type: MessageType
    joint: int
    k: int
    sample_time: float
    sim_time: float
    send_ns: int


# -- decoded messages: one class per MessageType, named <Type>Msg (`decode` returns one) --


class SampleMsg(NamedTuple):
    """All six encoder readings of sample k (v_meas NaN when the arm has no velocity sensor)."""

    header: Header
    counts: tuple[int, ...]
    q_meas: tuple[float, ...]
    v_meas: tuple[float, ...]


class JointStateMsg(NamedTuple):
    header: Header
    q: float
    v_hat: float
    u: float


class TorqueMsg(NamedTuple):
    header: Header
    tau: tuple[float, ...]
    compute_ns: int


class CommandMsg(NamedTuple):
    header: Header
    tau: float
    flags: int


@dataclass(frozen=True)
class SegmentMsg:
    header: Header
    index: int
    count: int
    segment: Segment


@dataclass(frozen=True)
class StatusMsg:
    """A STATUS: a node's record (bus.wire.control_plane.Status), checked on decode."""

    header: Header
    status: Status


class HeartbeatMsg(NamedTuple):
    """A node's heartbeat while ACTIVE: `node` (its name; the key's, or it is misattributed) and
    `tick`, the plant's tick k (None for the other nodes)."""

    header: Header
    node: str
    tick: int | None


@dataclass(frozen=True)
class ControlMsg:
    """A CONTROL: the supervisor's (or the operator's) command (bus.wire.control_plane.Control)."""

    header: Header
    control: Control


@dataclass(frozen=True)
class LostMsg:
    """In lockstep, the fault layer's stand-in for a message it dropped (bus.transports.faults): delivered on
    the lost message's key with its type, joint and tick, at the simulated time its receiver's
    timeout would notice the loss. A realtime receiver never gets one (a loss is just silence)."""

    header: Header
    lost_type: MessageType


@dataclass(frozen=True)
class TelemetryMsg:
    """One telemetry file of one run of a node (label: the run's subfolder, e.g. "00-CT3")."""

    header: Header
    node: str
    label: str
    file: str
    data: bytes


@dataclass(frozen=True)
class LivePlantMsg:
    """The plant's LIVE of row k (header.k): see the module docstring for the fields' units."""

    header: Header
    q: tuple[float, ...]
    v: tuple[float, ...]
    tau: tuple[float, ...]
    command_latency_ns: tuple[int, ...]
    braked: tuple[bool, ...]
    stopping: bool
    done: bool
    late_commands: int
    watchdog_trips: int
    q_meas: tuple[float, ...]
    saturated: tuple[bool, ...]
    fallback: tuple[bool, ...]
    fallbacks: tuple[int, ...]

    @property
    def node(self) -> str:
        return "plant"


@dataclass(frozen=True)
class LiveDynamicsMsg:
    """The dynamics server's LIVE of row k: each joint's state hop latency and v̂, its compute
    time."""

    header: Header
    state_latency_ns: tuple[int, ...]
    compute_ns: int
    budget_misses: int
    computed: int
    v_hat: tuple[float, ...]

    @property
    def node(self) -> str:
        return "dynamics"


@dataclass(frozen=True)
class LiveJointMsg:
    """Joint header.joint's LIVE of row k: its loop's values and the hops it measures."""

    header: Header
    q: float
    q_d: float
    v_hat: float
    tau: float
    sample_latency_ns: int
    torque_latency_ns: int
    saturated: bool
    fallback: bool
    deadline_misses: int

    @property
    def node(self) -> str:
        return f"joint{self.header.joint + 1}"


LiveMsg = LivePlantMsg | LiveDynamicsMsg | LiveJointMsg

Message = (
    SampleMsg
    | JointStateMsg
    | TorqueMsg
    | CommandMsg
    | SegmentMsg
    | StatusMsg
    | HeartbeatMsg
    | ControlMsg
    | LostMsg
    | TelemetryMsg
    | LivePlantMsg
    | LiveDynamicsMsg
    | LiveJointMsg
)


LATENCY_NOT_MEASURED = -2
"""A hop latency recorded for a message that arrived without a send time (CAN frames carry
none: send_ns = 0). Telemetry counts the message and leaves it out of the latency figures."""


def hop_latency_ns(recv_ns: int, send_ns: int) -> int:
    """recv_ns − send_ns, or LATENCY_NOT_MEASURED when the message had no send time."""
    return recv_ns - send_ns if send_ns else LATENCY_NOT_MEASURED


def _header(t: MessageType, joint: int, k: int, sample_time: float, sim_time: float, send_ns: int) -> bytes:
    return HEADER.pack(PROTOCOL_VERSION, t, joint, k, sample_time, sim_time, send_ns)


#: the tick messages' type codes as plain ints: the hot encoders and decoders compare and pack
#: these (an IntEnum member's attribute lookup costs ~0.1 µs each time, warm)
_SAMPLE, _STATE, _TORQUE, _COMMAND = (
    int(t) for t in (MessageType.SAMPLE, MessageType.JOINT_STATE, MessageType.TORQUE, MessageType.COMMAND)
)


def encode_sample(
    k: int, sample_time: float, sim_time: float, send_ns: int, counts: Any, q_meas: Any, v_meas: Any
) -> bytes:
    return _SAMPLE_MESSAGE.pack(
        PROTOCOL_VERSION,
        _SAMPLE,
        ALL_JOINTS,
        k,
        sample_time,
        sim_time,
        send_ns,
        *_ints(counts),
        *_floats(q_meas),
        *_floats(v_meas),
    )


def _floats(values: Any) -> list[float]:
    """A sequence of numbers as Python floats: an array's own tolist (one C call, the same values)."""
    return values.tolist() if hasattr(values, "tolist") else [float(x) for x in values]


def _ints(values: Any) -> list[int]:
    """A sequence of integers as Python ints: an integer array's own tolist."""
    if getattr(values, "dtype", None) is not None and values.dtype.kind in "iu":
        return values.tolist()
    return [int(x) for x in values]


def encode_joint_state(
    j: int, k: int, sample_time: float, sim_time: float, send_ns: int, q: float, v_hat: float, u: float
) -> bytes:
    return _STATE_MESSAGE.pack(PROTOCOL_VERSION, _STATE, j, k, sample_time, sim_time, send_ns, q, v_hat, u)


def _whole(t: MessageType) -> struct.Struct:
    """Message type t whole, HEADER then its payload, in one layout (one pack or unpack a message)."""
    return struct.Struct(HEADER.format + PAYLOADS[t].format.lstrip("<"))


_SAMPLE_MESSAGE = _whole(MessageType.SAMPLE)
_TORQUE_MESSAGE = _whole(MessageType.TORQUE)
_STATE_MESSAGE = _whole(MessageType.JOINT_STATE)
_COMMAND_MESSAGE = _whole(MessageType.COMMAND)


#: JOINT_STATE read inline by its hot receiver (the dynamics server, six a tick, where even a
#: call per state costs ~0.4 µs): for a payload of STATE_INLINE.size bytes,
#: STATE_INLINE.unpack(payload) → (tag, joint, k, sample_time, sim_time, send_ns, q, v_hat, u), and
#: it is a well-formed JOINT_STATE of this protocol version iff tag == STATE_TAG and joint < 6 (the
#: version and type bytes as one little-endian u16); anything else through `decode`, which says
#: why. For every payload taken, the values are `decode`'s (tests/test_messages.py).
STATE_INLINE = struct.Struct("<HHIddqddd")
STATE_TAG = PROTOCOL_VERSION | _STATE << 8
assert STATE_INLINE.size == _STATE_MESSAGE.size


#: COMMAND read inline by its hot receiver (the plant, six a tick), as STATE_INLINE: for a payload
#: of COMMAND_INLINE.size bytes, COMMAND_INLINE.unpack(payload) → (tag, joint, k, sample_time,
#: sim_time, send_ns, tau, flags); a well-formed COMMAND of this protocol version iff tag ==
#: COMMAND_TAG and joint < 6, as `decode` takes it (tests/test_messages.py).
COMMAND_INLINE = struct.Struct("<HHIddqdB")
COMMAND_TAG = PROTOCOL_VERSION | _COMMAND << 8
assert COMMAND_INLINE.size == _COMMAND_MESSAGE.size


class JointReader:
    """Joint j's two tick inputs read inline (joint_controllers.loop: JointLoop.handle): one
    struct.unpack of the header and joint j's own fields, no call, nothing else read or built.

    For a payload of sample.size bytes, sample.unpack(payload) → (tag, joint, k, sample_time,
    sim_time, send_ns, q_meas[j], v_meas[j]); for one of torque.size bytes, torque.unpack(payload)
    → (tag, joint, k, sample_time, sim_time, send_ns, tau[j]). It is that message, well formed, of
    this protocol version iff tag == SAMPLE_TAG (TORQUE_TAG) and joint < 6 or joint == ALL_JOINTS;
    anything else through `decode`, which says why. For every payload taken, the
    values are `decode`'s (tests/test_joint_inline_reads.py)."""

    __slots__ = ("sample", "torque")

    def __init__(self, j: int):
        if not 0 <= j < 6:
            raise ValueError(f"joint index must be in 0..5, not {j}")
        before, after = 8 * j, 8 * (5 - j)  # bytes of the other joints' fields around joint j's
        # header (version and type as one u16), the six counts, q_meas[j], v_meas[j] (SAMPLE:
        # <6q6d6d after the header)
        self.sample = struct.Struct(f"<HHIddq48x{before}xd{after + before}xd{after}x")
        # header, tau[j], compute_ns (TORQUE: <6dq after the header)
        self.torque = struct.Struct(f"<HHIddq{before}xd{after}x8x")


SAMPLE_TAG = PROTOCOL_VERSION | _SAMPLE << 8
TORQUE_TAG = PROTOCOL_VERSION | _TORQUE << 8


def encode_torque(
    k: int, sample_time: float, sim_time: float, send_ns: int, tau: Any, compute_ns: int
) -> bytes:
    values = tau.tolist() if hasattr(tau, "tolist") else [float(x) for x in tau]
    return _TORQUE_MESSAGE.pack(
        PROTOCOL_VERSION, _TORQUE, ALL_JOINTS, k, sample_time, sim_time, send_ns, *values, compute_ns
    )


def encode_command(
    j: int, k: int, sample_time: float, sim_time: float, send_ns: int, tau: float, flags: int
) -> bytes:
    return _COMMAND_MESSAGE.pack(PROTOCOL_VERSION, _COMMAND, j, k, sample_time, sim_time, send_ns, tau, flags)


def encode_segment(seg: Segment, index: int, count: int, send_ns: int) -> bytes:
    return _header(MessageType.SEGMENT, seg.joint, 0, 0.0, 0.0, send_ns) + PAYLOADS[MessageType.SEGMENT].pack(
        index, count, seg.t_start, seg.duration, *seg.coeffs
    )


def encode_lost(lost: Header, sim_time: float, send_ns: int) -> bytes:
    return _header(MessageType.LOST, lost.joint, lost.k, lost.sample_time, sim_time, send_ns) + PAYLOADS[
        MessageType.LOST
    ].pack(lost.type)


_HEARTBEAT_MESSAGE = _whole(MessageType.HEARTBEAT)
_NODE_INDEX = {name: i for i, name in enumerate(NODE_NAMES)}
HEARTBEAT_SIZE = _HEARTBEAT_MESSAGE.size  # bytes of a HEARTBEAT, whole
#: HEARTBEAT read inline by its receiver (the supervisor, from zenoh's thread), as STATE_INLINE:
#: for a payload of HEARTBEAT_SIZE bytes, HEARTBEAT_INLINE.unpack(payload) → (tag, joint, k,
#: sample_time, sim_time, send_ns, node index, tick); a well-formed HEARTBEAT of this protocol
#: version iff tag == HEARTBEAT_TAG, joint == ALL_JOINTS, index < len(NODE_NAMES) and tick ≥ −1,
#: as `decode` takes it (tests/test_heartbeats.py).
HEARTBEAT_INLINE = struct.Struct("<HHIddqBq")
HEARTBEAT_TAG = PROTOCOL_VERSION | MessageType.HEARTBEAT << 8
assert HEARTBEAT_INLINE.size == HEARTBEAT_SIZE


def encode_heartbeat(node: str, seq: int, tick: int | None, send_ns: int) -> bytes:
    """HEARTBEAT of `node` (a name in NODE_NAMES, else ValueError), STATUS sequence number `seq`,
    the plant's tick (None: none)."""
    index = _NODE_INDEX.get(node)
    if index is None:
        raise ValueError(f"{node!r} is not a node of a run (NODE_NAMES): it has no HEARTBEAT")
    tick = -1 if tick is None else tick
    return _HEARTBEAT_MESSAGE.pack(
        PROTOCOL_VERSION, MessageType.HEARTBEAT, ALL_JOINTS, seq, 0.0, 0.0, send_ns, index, tick
    )


def encode_json(t: MessageType, body: dict[str, Any], send_ns: int, k: int = 0) -> bytes:
    if t not in (MessageType.CONTROL, MessageType.STATUS):
        raise ValueError(f"{t.name} is not a JSON message")
    return _header(t, ALL_JOINTS, k, 0.0, 0.0, send_ns) + json.dumps(body).encode()


def encode_telemetry(node: str, label: str, file: str, data: bytes, send_ns: int) -> bytes:
    """TELEMETRY: `data` (a file's bytes) as the file `file` of run `label` of `node`."""
    for what, name in (("label", label), ("file", file)):
        if not PLAIN_NAME.fullmatch(name):
            raise ValueError(f"telemetry {what} {name!r} is not a plain name")
    meta = json.dumps(
        {"node": node, "label": label, "file": file, "sha256": hashlib.sha256(data).hexdigest()}
    ).encode()
    return (
        _header(MessageType.TELEMETRY, ALL_JOINTS, 0, 0.0, 0.0, send_ns)
        + struct.pack("<I", len(meta))
        + meta
        + data
    )


def _decode_telemetry(head: Header, body: bytes) -> TelemetryMsg:
    if len(body) < 4:
        raise ProtocolError("TELEMETRY: no metadata length")
    (n,) = struct.unpack_from("<I", body)
    if len(body) < 4 + n:
        raise ProtocolError(f"TELEMETRY: metadata of {n} bytes in a payload of {len(body)}")
    try:
        meta = json.loads(body[4 : 4 + n])
        node, label, file, digest = (str(meta[k]) for k in ("node", "label", "file", "sha256"))
    except (UnicodeDecodeError, json.JSONDecodeError, KeyError, TypeError) as e:
        raise ProtocolError(f"TELEMETRY: bad metadata: {e}") from None
    for what, name in (("node", node), ("label", label), ("file", file)):
        if not PLAIN_NAME.fullmatch(name):
            raise ProtocolError(f"TELEMETRY: {what} {name!r} is not a plain name")
    data = bytes(body[4 + n :])
    if hashlib.sha256(data).hexdigest() != digest:
        raise ProtocolError(f"TELEMETRY: {node}/{label}/{file}: SHA-256 mismatch (damaged in transit)")
    return TelemetryMsg(head, node, label, file, data)


def _count(n: int) -> int:
    return min(max(int(n), 0), MAX_COUNT)


def _live_header(joint: int, k: int, sample_time: float, send_ns: int, source: LiveSource) -> bytes:
    return _header(MessageType.LIVE, joint, k, sample_time, sample_time, send_ns) + bytes((source,))


def encode_live_plant(
    k: int,
    sample_time: float,
    send_ns: int,
    q: Any,
    v: Any,
    tau: Any,
    command_latency_ns: Any,
    braked: Any,
    stopping: bool,
    done: bool,
    late_commands: int,
    watchdog_trips: int,
    q_meas: Any = None,
    saturated: Any = (False,) * 6,
    fallback: Any = (False,) * 6,
    fallbacks: Any = (0,) * 6,
) -> bytes:
    """LIVE of the plant for row k (module docstring; arrays of six; q_meas: q unless given)."""
    mask = sum(1 << j for j in range(6) if braked[j])
    flags = (LIVE_STOPPING if stopping else 0) | (LIVE_DONE if done else 0)
    sat_mask = sum(1 << j for j in range(6) if saturated[j])
    fallback_mask = sum(1 << j for j in range(6) if fallback[j])
    return _live_header(ALL_JOINTS, k, sample_time, send_ns, LiveSource.PLANT) + LIVE_PAYLOADS[
        LiveSource.PLANT
    ].pack(
        *(float(x) for x in q),
        *(float(x) for x in v),
        *(float(x) for x in tau),
        *(int(x) for x in command_latency_ns),
        mask,
        flags,
        _count(late_commands),
        _count(watchdog_trips),
        *(float(x) for x in (q if q_meas is None else q_meas)),
        sat_mask,
        fallback_mask,
        *(_count(x) for x in fallbacks),
    )


def encode_live_dynamics(
    k: int,
    sample_time: float,
    send_ns: int,
    state_latency_ns: Any,
    compute_ns: int,
    budget_misses: int,
    computed: int,
    v_hat: Any = (0.0,) * 6,
) -> bytes:
    """LIVE of the dynamics server for row k (module docstring)."""
    return _live_header(ALL_JOINTS, k, sample_time, send_ns, LiveSource.DYNAMICS) + LIVE_PAYLOADS[
        LiveSource.DYNAMICS
    ].pack(
        *(int(x) for x in state_latency_ns),
        int(compute_ns),
        _count(budget_misses),
        _count(computed),
        *(float(x) for x in v_hat),
    )


def encode_live_joint(
    j: int,
    k: int,
    sample_time: float,
    send_ns: int,
    q: float,
    q_d: float,
    v_hat: float,
    tau: float,
    sample_latency_ns: int,
    torque_latency_ns: int,
    saturated: bool,
    fallback: bool,
    deadline_misses: int,
) -> bytes:
    """LIVE of joint j (0-based) for row k (module docstring)."""
    flags = (LIVE_SATURATED if saturated else 0) | (LIVE_FALLBACK if fallback else 0)
    return _live_header(j, k, sample_time, send_ns, LiveSource.JOINT) + LIVE_PAYLOADS[LiveSource.JOINT].pack(
        float(q),
        float(q_d),
        float(v_hat),
        float(tau),
        int(sample_latency_ns),
        int(torque_latency_ns),
        flags,
        _count(deadline_misses),
    )


def _decode_live(head: Header, body: bytes) -> LiveMsg:
    if len(body) < 1:
        raise ProtocolError("LIVE: no source")
    try:
        source = LiveSource(body[0])
    except ValueError:
        raise ProtocolError(f"LIVE: unknown source {body[0]}") from None
    layout = LIVE_PAYLOADS[source]
    if len(body) != 1 + layout.size:
        raise ProtocolError(f"LIVE {source.name}: payload of {len(body) - 1} bytes, expected {layout.size}")
    v = layout.unpack_from(body, 1)
    if source == LiveSource.JOINT:
        if head.joint >= 6:
            raise ProtocolError(f"LIVE JOINT: joint index {head.joint} out of range")
        q, q_d, v_hat, tau, sample_ns, torque_ns, flags, misses = v
        if not all(math.isfinite(x) for x in (q, q_d, v_hat, tau)):
            raise ProtocolError("LIVE JOINT: a non-finite angle, velocity or torque")
        if flags & ~(LIVE_SATURATED | LIVE_FALLBACK):
            raise ProtocolError(f"LIVE JOINT: unknown flags {flags:#x}")
        return LiveJointMsg(
            head,
            q,
            q_d,
            v_hat,
            tau,
            sample_ns,
            torque_ns,
            bool(flags & LIVE_SATURATED),
            bool(flags & LIVE_FALLBACK),
            misses,
        )
    if head.joint != ALL_JOINTS:
        raise ProtocolError(f"LIVE {source.name}: joint index {head.joint}, expected all joints")
    if source == LiveSource.DYNAMICS:
        v_hat = tuple(v[9:15])
        if not all(math.isfinite(x) for x in v_hat):
            raise ProtocolError("LIVE DYNAMICS: a non-finite velocity estimate")
        return LiveDynamicsMsg(head, tuple(v[0:6]), v[6], v[7], v[8], v_hat)
    q, vel, tau, q_meas = tuple(v[0:6]), tuple(v[6:12]), tuple(v[12:18]), tuple(v[28:34])
    mask, flags, late, trips = v[24:28]
    sat_mask, fallback_mask = v[34:36]
    if not all(math.isfinite(x) for x in q + vel + q_meas) or any(math.isinf(x) for x in tau):
        raise ProtocolError("LIVE PLANT: a non-finite angle or velocity, or an infinite torque")
    if (
        mask >= 1 << 6
        or sat_mask >= 1 << 6
        or fallback_mask >= 1 << 6
        or flags & ~(LIVE_STOPPING | LIVE_DONE)
    ):
        raise ProtocolError(f"LIVE PLANT: unknown bits in braked {mask:#x}, the joints' flags or {flags:#x}")
    return LivePlantMsg(
        head,
        q,
        vel,
        tau,
        tuple(v[18:24]),
        tuple(bool(mask & (1 << j)) for j in range(6)),
        bool(flags & LIVE_STOPPING),
        bool(flags & LIVE_DONE),
        late,
        trips,
        q_meas,
        tuple(bool(sat_mask & (1 << j)) for j in range(6)),
        tuple(bool(fallback_mask & (1 << j)) for j in range(6)),
        tuple(v[36:42]),
    )


# -- the control plane's bodies: typed records (bus.wire.control_plane), checked on decode -----------

MAX_JSON_BYTES = 1 << 20  # a control-plane body larger than this is refused unparsed


_TYPES = {m.value: m for m in MessageType}  # (a dict lookup: the enum's constructor is ~10× slower)


def decode(payload: bytes) -> Message:
    """Decode any message. Raises ProtocolVersionError for another protocol version and
    ProtocolError for anything malformed (short, unknown type, wrong length, bad JSON)."""
    if len(payload) < 1:
        raise ProtocolError("empty message")
    if payload[0] != PROTOCOL_VERSION:
        raise ProtocolVersionError(
            f"peer speaks ddarm protocol v{payload[0]}, this process speaks v{PROTOCOL_VERSION}"
        )
    if len(payload) < HEADER.size:
        raise ProtocolError(f"message of {len(payload)} bytes is shorter than the {HEADER.size}-byte header")
    _, t, joint, k, sample_time, sim_time, send_ns = HEADER.unpack_from(payload)
    mtype = _TYPES.get(t)
    if mtype is None:
        raise ProtocolError(f"unknown message type {t}")
    head = Header(mtype, joint, k, sample_time, sim_time, send_ns)
    body = payload[HEADER.size :]
    if mtype in (MessageType.CONTROL, MessageType.STATUS):
        if len(body) > MAX_JSON_BYTES:
            raise ProtocolError(f"{mtype.name}: body of {len(body)} bytes, more than {MAX_JSON_BYTES}")
        try:
            obj = json.loads(body)
        except (ValueError, RecursionError) as e:  # bad UTF-8 or JSON, 5000-digit ints, deep nests
            raise ProtocolError(f"{mtype.name}: bad JSON: {str(e)[:200]}") from None
        try:
            if mtype == MessageType.STATUS:
                return StatusMsg(head, Status.from_json(obj))
            return ControlMsg(head, Control.from_json(obj))
        except ProtocolError as e:
            raise ProtocolError(f"{mtype.name}: {e}") from None
    if mtype == MessageType.TELEMETRY:
        return _decode_telemetry(head, body)
    if mtype == MessageType.LIVE:
        return _decode_live(head, body)
    layout = PAYLOADS[mtype]
    if len(body) != layout.size:
        raise ProtocolError(f"{mtype.name}: payload of {len(body)} bytes, expected {layout.size}")
    if joint >= 6 and not (
        mtype in (MessageType.TORQUE, MessageType.SAMPLE, MessageType.LOST, MessageType.HEARTBEAT)
        and joint == ALL_JOINTS
    ):
        raise ProtocolError(f"{mtype.name}: joint index {joint} out of range")
    v = layout.unpack(body)
    if mtype == MessageType.HEARTBEAT:
        return _heartbeat(head, *v)
    if mtype == MessageType.LOST:
        try:
            return LostMsg(head, MessageType(v[0]))
        except ValueError:
            raise ProtocolError(f"LOST: unknown lost type {v[0]}") from None
    if mtype == MessageType.SAMPLE:
        return SampleMsg(head, tuple(v[0:6]), tuple(v[6:12]), tuple(v[12:18]))
    if mtype == MessageType.JOINT_STATE:
        return JointStateMsg(head, v[0], v[1], v[2])
    if mtype == MessageType.TORQUE:
        return TorqueMsg(head, tuple(v[:6]), v[6])
    if mtype == MessageType.COMMAND:
        return CommandMsg(head, v[0], v[1])
    seg = Segment(joint, v[2], v[3], tuple(v[4:10]))  # type: ignore[arg-type]
    if not (
        math.isfinite(seg.t_start)
        and math.isfinite(seg.duration)
        and seg.duration >= 0
        and all(math.isfinite(c) for c in seg.coeffs)
    ):
        raise ProtocolError(f"SEGMENT for joint {joint + 1}: non-finite or negative field")
    return SegmentMsg(head, v[0], v[1], seg)


def _heartbeat(head: Header, index: int, tick: int) -> HeartbeatMsg:
    if head.joint != ALL_JOINTS:
        raise ProtocolError(f"HEARTBEAT: joint index {head.joint}, expected all joints")
    if index >= len(NODE_NAMES):
        raise ProtocolError(f"HEARTBEAT: unknown node index {index}")
    if tick < -1:
        raise ProtocolError(f"HEARTBEAT: tick {tick}")
    return HeartbeatMsg(head, NODE_NAMES[index], None if tick == -1 else tick)


@dataclass(frozen=True)
class KeySpace:
    """The key expressions of one run; see the table in the module docstring."""

    prefix: str = "ddarm"

    @property
    def sample(self) -> str:
        return f"{self.prefix}/wiring/sample"

    def command(self, j: int) -> str:
        return f"{self.prefix}/wiring/command/{j + 1}"

    def joint_state(self, j: int) -> str:
        return f"{self.prefix}/fieldbus/state/{j + 1}"

    @property
    def joint_state_all(self) -> str:
        return f"{self.prefix}/fieldbus/state/*"

    @property
    def command_all(self) -> str:
        return f"{self.prefix}/wiring/command/*"

    @property
    def torque(self) -> str:
        return f"{self.prefix}/fieldbus/torque"

    def segment(self, j: int) -> str:
        return f"{self.prefix}/fieldbus/segment/{j + 1}"

    @property
    def control(self) -> str:
        return f"{self.prefix}/control"

    @property
    def estop(self) -> str:
        """Operator e-stop (`ddarm estop`, Ctrl-C): any message here → the supervisor's safe stop."""
        return f"{self.prefix}/estop"

    @property
    def died(self) -> str:
        """The launcher's word that a role's process died (JSON {"node", "exit"}): the
        supervisor acts at once (a safe stop if the arm is active, else the run fails naming
        the role and the step), without waiting for its heartbeat watchdog."""
        return f"{self.prefix}/died"

    @property
    def start(self) -> str:
        """The realtime warm start's end: the plant names the trajectory's start tick here, once
        (plant_sim.node); the joints and the dynamics server take their row 0 from it."""
        return f"{self.prefix}/start"

    def status(self, node: str) -> str:
        return f"{self.prefix}/status/{node}"

    def telemetry(self, node: str) -> str:
        return f"{self.prefix}/telemetry/{node}"

    @property
    def telemetry_all(self) -> str:
        return f"{self.prefix}/telemetry/*"

    def live(self, node: str) -> str:
        """The live view's stream of `node` (LIVE; only with --live, bus.model.config.LiveConfig)."""
        return f"{self.prefix}/live/{node}"

    @property
    def live_all(self) -> str:
        return f"{self.prefix}/live/*"


def key_kind(key: str) -> str:
    """What a key carries, for counting drops per kind: ddarm/wiring/sample → "sample",
    ddarm/fieldbus/state/3 → "state", ddarm/status/joint1 → "status", ddarm/control → "control"."""
    chunks = key.split("/")
    if len(chunks) > 2 and chunks[1] in LINKS:
        return chunks[2]
    return chunks[1] if len(chunks) > 1 else "other"


#: The one table of keys: each key (below the prefix) and the identities that may publish it.
#: The access-control rules of a secured run are generated from it (bus.wire.security), and the
#: same-host link's routing reads the tick keys' receivers from bus.transports.mq_transport.receivers.
def key_publishers() -> dict[str, tuple[str, ...]]:
    """{key below the prefix: identities that may put it} (identities: bus.wire.security.IDENTITIES).

    Joint j (1-based) publishes only its own state, command, status, telemetry and live stream; the
    supervisor the lifecycle, the trajectory's segments and its own status (no command rights);
    the operator (`ddarm estop`, the launcher's Ctrl-C) only the e-stop."""
    joints = [f"joint{j}" for j in range(1, 7)]
    table: dict[str, tuple[str, ...]] = {
        "wiring/sample": ("plant",),
        "fieldbus/torque": ("dynamics",),
        **{f"fieldbus/state/{j}": (f"joint{j}",) for j in range(1, 7)},
        **{f"wiring/command/{j}": (f"joint{j}",) for j in range(1, 7)},
        **{f"fieldbus/segment/{j}": ("supervisor",) for j in range(1, 7)},
        "control": ("supervisor",),
        "start": ("plant",),
        "estop": ("operator",),
        "died": ("operator",),  # the launcher, with the operator's certificate
        **{f"status/{n}": (n,) for n in ("supervisor", "plant", "dynamics", *joints)},
        **{f"telemetry/{n}": (n,) for n in ("plant", "dynamics", *joints)},
        **{f"live/{n}": (n,) for n in ("plant", "dynamics", *joints)},
    }
    return table
