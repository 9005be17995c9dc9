"""The tick messages as CAN frames: the DBC files lay them out, this module only maps names.

`bus/can/ddarm.dbc` (classic CAN, 8-byte frames) and `bus/can/ddarm_fd.dbc` (CAN FD, float64
signals) are the only places a frame layout, a scaling or a unit is written; this module finds
messages and signals by name and lets cantools do every bit of packing:

    ddarm message         classic CAN frames (ddarm.dbc)           CAN FD frames (ddarm_fd.dbc)
    SAMPLE (plant)        ENCODER_A (joints 1-3), ENCODER_B (4-6)  ENCODER (+ tachometer VMeas)
    JOINT_STATE (joint j) STATE_j: Q, V, U scaled int16            STATE_j: float64
    TORQUE (dynamics)     TORQUE_A, TORQUE_B: Tau_j scaled int16   TORQUE: float64
    COMMAND (joint j)     COMMAND_j: Tau float32, flags            COMMAND_j: Tau float64
    SEGMENT (supervisor)  SEGMENT_j, multiplexed: 8 frames         SEGMENT_j: 2 frames

A message that spans several frames (ENCODER_A + ENCODER_B, TORQUE_A + TORQUE_B, a segment's
fields) is delivered once all of its frames of the same tick (segment index) are in.

Frames carry no time. The tick k rides as a 16-bit counter (`Tick`), unwrapped against the newest
tick seen on the link (a run restarting at 0 reads as a jump back, not as a wrap); a message
rebuilt from frames has sample_time = sim_time = k·T, and send_ns = 0 ("not measured": per-hop
latency needs a time field a classic frame has no room for; sample → applied is measured at the
plant on one clock). Hence CAN links refuse simulated hop latencies (`sim_latency`).

Quantization: a value is clipped to its signal's [minimum, maximum] and rounded by cantools; the
`Quantizer` applies exactly that encode → decode to the in-process reference, so a lockstep run
over classic CAN is compared with a reference that sees the same numbers. Encoder angles are
multiples of one count (2π/65536 rad), which STATE_j's Q carries without loss.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cantools
import numpy as np

from bus.errors import ProtocolError
from bus.model.config import FIELDBUS, WIRING
from bus.model.segments import Segment
from bus.wire import messages as m

DBC_DIR = Path(__file__).parent  # ddarm.dbc, ddarm_fd.dbc beside this module
DBC_CLASSIC = DBC_DIR / "ddarm.dbc"
DBC_FD = DBC_DIR / "ddarm_fd.dbc"
TICK_MODULUS = 1 << 16
ENCODER_RESOLUTION = 2 * math.pi / 65536  # rad per count of the 16 bit/rev encoders the DBC carries
SEGMENT_FIELDS = ("TStart", "Duration", "C0", "C1", "C2", "C3", "C4", "C5")


def dbc_path(fd: bool) -> Path:
    return DBC_FD if fd else DBC_CLASSIC


@dataclass
class Frame:
    """One CAN frame: 11-bit arbitration id and data bytes (fd: a CAN FD frame)."""

    frame_id: int
    data: bytes
    fd: bool = False


@dataclass
class FrameCounters:
    """What a link receiver dropped, and why (reported in summary.json under `can`)."""

    frames: int = 0
    unknown_id: int = 0
    wrong_length: int = 0
    bad_payload: int = 0  # undecodable, non-finite, or a multiplexer value the DBC does not know
    stale_tick: int = 0  # a partial message abandoned because newer ticks moved on
    future_tick: int = 0  # a tick implausibly far ahead of the link's newest
    error_frames: int = 0
    bus_off: int = 0
    send_errors: int = 0
    clipped: int = 0  # values clipped to a signal's range when encoding

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class FrameCodec:
    """Map ddarm messages to and from the frames of one DBC (classic or FD)."""

    def __init__(self, fd: bool = False, period: float = 0.002, keys: m.KeySpace | None = None):
        self.fd = fd
        self.period = period
        self.keys = keys or m.KeySpace()
        db = cantools.database.load_file(str(dbc_path(fd)), strict=True)
        assert isinstance(db, cantools.database.can.Database)
        self.db = db
        self.by_id = {msg.frame_id: msg for msg in self.db.messages}
        names = {msg.name: msg for msg in self.db.messages}
        self.encoder = [msg for name, msg in sorted(names.items()) if name.startswith("ENCODER")]
        self.torque = [msg for name, msg in sorted(names.items()) if name.startswith("TORQUE")]
        self.state = [names[f"STATE_{j + 1}"] for j in range(6)]
        self.command = [names[f"COMMAND_{j + 1}"] for j in range(6)]
        self.segment = [names[f"SEGMENT_{j + 1}"] for j in range(6)]
        self.segment_mux = self.segment[0].signals[2].name  # "Field" (classic) or "Part" (FD)
        self.key_by_id: dict[int, str] = {msg.frame_id: self.keys.sample for msg in self.encoder}
        self.key_by_id.update({msg.frame_id: self.keys.torque for msg in self.torque})
        for j in range(6):
            self.key_by_id[self.state[j].frame_id] = self.keys.joint_state(j)
            self.key_by_id[self.command[j].frame_id] = self.keys.command(j)
            self.key_by_id[self.segment[j].frame_id] = self.keys.segment(j)
        self.clipped = 0

    # ------------------------------------------------------------------------------- encode

    def _encode(self, msg: Any, values: dict[str, float | int]) -> Frame:
        """Clip every value to its signal's range (counted), then let cantools pack it."""
        for sig in msg.signals:
            if sig.name not in values:
                continue
            x = values[sig.name]
            if isinstance(x, float) and math.isnan(x):
                continue
            lo, hi = sig.minimum, sig.maximum
            if lo is not None and x < lo:
                values[sig.name], self.clipped = lo, self.clipped + 1
            elif hi is not None and x > hi:
                values[sig.name], self.clipped = hi, self.clipped + 1
        return Frame(msg.frame_id, bytes(msg.encode(values, strict=False)), self.fd)

    def frames(self, payload: bytes) -> list[Frame]:
        """The frames of one encoded ddarm message. ValueError for a message CAN does not carry."""
        msg = m.decode(payload)
        tick = msg.header.k % TICK_MODULUS
        if isinstance(msg, m.SampleMsg):
            return self._per_joint_frames(self.encoder, tick, {"Counts": msg.counts, "VMeas": msg.v_meas})
        if isinstance(msg, m.JointStateMsg):
            j = msg.header.joint
            return [self._encode(self.state[j], {"Tick": tick, "Q": msg.q, "V": msg.v_hat, "U": msg.u})]
        if isinstance(msg, m.TorqueMsg):
            return self._per_joint_frames(self.torque, tick, {"Tau": msg.tau})
        if isinstance(msg, m.CommandMsg):
            j = msg.header.joint
            values = {
                "Tick": tick,
                "Tau": msg.tau,
                "Fallback": 1 if msg.flags & m.FLAG_FALLBACK else 0,
                "Saturated": 1 if msg.flags & m.FLAG_SATURATED else 0,
            }
            return [self._encode(self.command[j], values)]
        if isinstance(msg, m.SegmentMsg):
            return self._segment_frames(msg)
        raise ValueError(f"{msg.header.type.name} does not ride CAN (the control plane stays on zenoh)")

    def _per_joint_frames(self, frame_msgs: list[Any], tick: int, series: dict[str, Any]) -> list[Frame]:
        """The frames of a message that carries a value per joint (signal PREFIXj, j = 1..6):
        `series` maps each signal prefix to the six values; each frame takes the joints the DBC
        gives it."""
        out = []
        for frame_msg in frame_msgs:
            values: dict[str, float | int] = {"Tick": tick}
            for sig in frame_msg.signals:
                prefix, joint = sig.name.rstrip("0123456789"), sig.name[len(sig.name.rstrip("0123456789")) :]
                if prefix in series and joint:
                    x = series[prefix][int(joint) - 1]
                    values[sig.name] = int(x) if prefix == "Counts" else float(x)
            out.append(self._encode(frame_msg, values))
        return out

    def _segment_frames(self, msg: m.SegmentMsg) -> list[Frame]:
        seg = msg.segment
        if not (0 <= msg.index < 256 and 0 < msg.count < 256):
            raise ValueError(
                f"segment {msg.index} of {msg.count}: CAN carries at most 255 segments per joint"
            )
        fields = dict(zip(SEGMENT_FIELDS, (seg.t_start, seg.duration, *seg.coeffs), strict=True))
        frame_msg = self.segment[seg.joint]
        out = []
        groups: dict[int, list[str]] = {}
        for sig in frame_msg.signals:
            if sig.multiplexer_ids:
                groups.setdefault(sig.multiplexer_ids[0], []).append(sig.name)
        for mux, names in sorted(groups.items()):
            values: dict[str, float | int] = {"Index": msg.index, "Count": msg.count, self.segment_mux: mux}
            values.update({name: fields[name] for name in names})
            out.append(self._encode(frame_msg, values))
        return out

    # ------------------------------------------------------------------------------- decode

    def decode(self, frame_id: int, data: bytes) -> tuple[Any, dict[str, Any]]:
        """(DBC message, signal values) of one frame. ProtocolError names what is wrong."""
        msg = self.by_id.get(frame_id)
        if msg is None:
            raise KeyError(frame_id)
        if len(data) != msg.length:
            raise ProtocolError(f"{msg.name}: {len(data)} data bytes, the DBC says {msg.length}")
        try:
            decoded = msg.decode(bytes(data), decode_choices=False, scaling=True)
        except Exception as e:  # cantools raises several types for a bad multiplexer or layout
            raise ProtocolError(f"{msg.name}: {e}") from None
        if not isinstance(decoded, dict):
            raise ProtocolError(f"{msg.name}: not a plain message")
        values: dict[str, Any] = decoded
        for name, x in values.items():
            if isinstance(x, float) and not math.isfinite(x) and not name.startswith("VMeas"):
                raise ProtocolError(f"{msg.name}.{name} is not finite")
        return msg, values

    def segment_count(self) -> int:
        return len(self.segment[0].signals) - 3


@dataclass
class _Partial:
    values: dict[str, Any] = field(default_factory=dict)
    frames: set[int] = field(default_factory=set)


class FrameAssembler:
    """Receiver side of one link: frames in, whole ddarm messages (key, payload) out.

    Counts every frame it drops in `counters` and never raises for bad input.
    future_window: ticks ahead of the newest tick seen that are still believed (a stray frame
    with a wild tick must not drag the link's notion of "now" forward).
    """

    def __init__(self, codec: FrameCodec, future_window: int = 1000):
        self.codec = codec
        self.counters = FrameCounters()
        self.newest: int | None = None
        self.future_window = future_window
        self.partial: dict[tuple[str, int], _Partial] = {}

    def _unwrap(self, raw: int) -> int | None:
        if self.newest is None:
            self.newest = raw
            return raw
        diff = (raw - self.newest) % TICK_MODULUS
        if diff >= TICK_MODULUS // 2:
            return self.newest - (TICK_MODULUS - diff)  # backwards: stale, or a new run from 0
        if diff > self.future_window:
            self.counters.future_tick += 1
            return None
        self.newest += diff
        return self.newest

    def feed(self, frame_id: int, data: bytes) -> list[tuple[str, bytes]]:
        """Take one frame; return the messages it completes (usually zero or one)."""
        self.counters.frames += 1
        try:
            msg, values = self.codec.decode(frame_id, data)
        except KeyError:
            self.counters.unknown_id += 1
            return []
        except ProtocolError as e:
            if "data bytes" in str(e):
                self.counters.wrong_length += 1
            else:
                self.counters.bad_payload += 1
            return []
        name: str = msg.name
        if name.startswith("SEGMENT"):
            return self._segment(int(name.split("_")[1]) - 1, msg, values)
        raw = int(values["Tick"])
        k = self._unwrap(raw)
        if k is None:
            return []
        if k < 0:
            self.counters.stale_tick += 1
            return []
        c, keys, period = self.codec, self.codec.keys, self.codec.period
        t = k * period
        if name.startswith("STATE"):
            j = int(name.split("_")[1]) - 1
            return [
                (
                    keys.joint_state(j),
                    m.encode_joint_state(j, k, t, t, 0, values["Q"], values["V"], values["U"]),
                )
            ]
        if name.startswith("COMMAND"):
            j = int(name.split("_")[1]) - 1
            flags = (m.FLAG_FALLBACK if values["Fallback"] else 0) | (
                m.FLAG_SATURATED if values["Saturated"] else 0
            )
            return [(keys.command(j), m.encode_command(j, k, t, t, 0, float(values["Tau"]), flags))]
        group = c.encoder if name.startswith("ENCODER") else c.torque
        kind = "encoder" if name.startswith("ENCODER") else "torque"
        part = self._collect((kind, k), frame_id, values, len(group))
        if part is None:
            return []
        v = part.values
        if kind == "torque":
            tau = [float(v[f"Tau{j + 1}"]) for j in range(6)]
            return [(keys.torque, m.encode_torque(k, t, t, 0, tau, 0))]
        counts = [int(v[f"Counts{j + 1}"]) for j in range(6)]
        q_meas = [cnt * ENCODER_RESOLUTION for cnt in counts]
        v_meas = [float(v.get(f"VMeas{j + 1}", math.nan)) for j in range(6)]
        return [(keys.sample, m.encode_sample(k, t, t, 0, counts, q_meas, v_meas))]

    def _collect(
        self, slot: tuple[str, int], frame_id: int, values: dict[str, Any], n: int
    ) -> _Partial | None:
        part = self.partial.setdefault(slot, _Partial())
        part.values.update(values)
        part.frames.add(frame_id)
        if len(part.frames) < n:
            if len(self.partial) > 16:  # abandon partial messages that newer ticks left behind
                newest = self.newest or 0
                for key in [s for s in self.partial if s[1] < newest - 4 and s[0] != "segment"]:
                    del self.partial[key]
                    self.counters.stale_tick += 1
            return None
        del self.partial[slot]
        return part

    def _segment(self, j: int, msg: Any, values: dict[str, Any]) -> list[tuple[str, bytes]]:
        index, count = int(values["Index"]), int(values["Count"])
        mux = int(values[self.codec.segment_mux])
        n_parts = len({sig.multiplexer_ids[0] for sig in msg.signals if sig.multiplexer_ids})
        part = self._collect(("segment", j * 256 + index), 0x1000 + mux, values, n_parts)
        if part is None:
            return []
        v = part.values
        seg = Segment(j, float(v["TStart"]), float(v["Duration"]), tuple(float(v[f"C{i}"]) for i in range(6)))  # type: ignore[arg-type]
        if not (math.isfinite(seg.t_start) and math.isfinite(seg.duration) and seg.duration >= 0):
            self.counters.bad_payload += 1
            return []
        return [(self.codec.keys.segment(j), m.encode_segment(seg, index, count, 0))]


class Quantizer:
    """What a CAN link does to the numbers, for the in-process reference: encode → decode.

    Built for the links that ride CAN (fieldbus: states, torques, segments; wiring: encoder
    samples, commands), each with its DBC; a link on zenoh changes nothing (None).
    """

    def __init__(self, fieldbus: FrameCodec | None, wiring: FrameCodec | None):
        self.fieldbus, self.wiring = fieldbus, wiring

    @classmethod
    def for_links(cls, links: dict[str, str], period: float) -> Quantizer | None:
        """The quantizer of a run's links (RuntimeConfig.links); None when none rides CAN."""

        def codec(name: str) -> FrameCodec | None:
            spec = links.get(name, "auto")
            can = spec.startswith(("can:", "canfd:"))
            return FrameCodec(spec.startswith("canfd:"), period) if can else None

        fieldbus, wiring = codec(FIELDBUS), codec(WIRING)
        return None if fieldbus is None and wiring is None else cls(fieldbus, wiring)

    def _roundtrip(self, codec: FrameCodec, payload: bytes) -> bytes:
        assembler = FrameAssembler(codec)
        out: list[tuple[str, bytes]] = []
        for frame in codec.frames(payload):
            out.extend(assembler.feed(frame.frame_id, frame.data))
        if len(out) != 1:
            raise RuntimeError(f"round trip through {dbc_path(codec.fd).name} gave {len(out)} messages")
        return out[0][1]

    def state(self, j: int, k: int, q: float, v: float, u: float) -> tuple[float, float, float]:
        if self.fieldbus is None:
            return q, v, u
        back = m.decode(self._roundtrip(self.fieldbus, m.encode_joint_state(j, k, 0, 0, 0, q, v, u)))
        assert isinstance(back, m.JointStateMsg)
        return back.q, back.v_hat, back.u

    def torque(self, k: int, tau: np.ndarray) -> np.ndarray:
        if self.fieldbus is None:
            return tau
        back = m.decode(self._roundtrip(self.fieldbus, m.encode_torque(k, 0, 0, 0, tau, 0)))
        assert isinstance(back, m.TorqueMsg)
        return np.array(back.tau)

    def command(self, j: int, k: int, tau: float) -> float:
        if self.wiring is None:
            return tau
        back = m.decode(self._roundtrip(self.wiring, m.encode_command(j, k, 0, 0, 0, tau, 0)))
        assert isinstance(back, m.CommandMsg)
        return back.tau

    def segments(self, segs: Iterable[Segment]) -> list[Segment]:
        segs = list(segs)
        if self.fieldbus is None:
            return segs
        out = []
        for i, seg in enumerate(segs):
            back = m.decode(self._roundtrip(self.fieldbus, m.encode_segment(seg, i, len(segs), 0)))
            assert isinstance(back, m.SegmentMsg)
            out.append(back.segment)
        return out
