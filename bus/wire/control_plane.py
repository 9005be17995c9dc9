"""The control plane's messages as typed records: what a STATUS, a CONTROL, an e-stop and a
death report carry, checked field by field when they are decoded.

On the wire each is a JSON object after the 32-byte header (bus.wire.messages: CONTROL, STATUS; the
operator's e-stop is a CONTROL `estop` on its own key, the death report a STATUS on its own). `from_json(obj)`
builds the record or raises ProtocolError naming the first bad field ("fault.tick: outside
[0, 4294967296]"); a node receiving one drops it and counts it (bus.node: `malformed.<kind>`),
so no handler ever reads a field of the wrong type. `to_json()` is the inverse (fields left at
None are not written). Every field is optional on the wire unless listed in `required` (a
peer sends only what it has to say); fields this version does not know are kept, as JSON, in
`extra` (a newer peer may add some; the dynamics server's model mismatch rides there).

    Status      node, state, seq, pid, host, counters, error, detail; the lifecycle's ack / run /
                refused / telemetry; a clock probe's answer (clock_seq, clock_t0, clock_node);
                the plant's tick, n_ticks, done, braked, watchdog, safe_stop, warm_start; a
                joint's segments, expected_segments, fault; the supervisor's estop_ack
    Control     command plus what that command needs (CONTROL_NEEDS), e.g. configure: label,
                scheme, n_ticks, q0 (rad, 6), segments (per joint)
    Death       the launcher's word that a role died: node, exit, seen_ns

Ranges: ticks in [0, 2³²], pids in [0, 2³¹], nanosecond stamps any int64, numbers finite,
strings ≤ 64 KiB, names plain (letters, digits, `_`, `.`, `-`; no path separators).
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, TypeVar

from bus.errors import ProtocolError
from bus.model.config import ALL_SCHEMES

MAX_INT = 2**63 - 1
MAX_TICK = 2**32
MAX_STRING = 65536
MAX_ITEMS = 4096
PLAIN_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,127}")
NODE_STATES = ("unconfigured", "inactive", "active", "finalized", "error")  # bus.node.State


def _range(lo: int, hi: int, **more: Any) -> Any:
    return field(default=None, metadata={"range": (lo, hi), **more})


def _tick() -> Any:
    return _range(0, MAX_TICK)


def _ns() -> Any:
    return _range(-MAX_INT, MAX_INT)


def _name() -> Any:
    return field(default=None, metadata={"name": True})


def _items(max_len: int = MAX_ITEMS, length: int | None = None, **more: Any) -> Any:
    return field(default=None, metadata={"max_len": max_len, "length": length, **more})


T = TypeVar("T", bound="Record")


Converter = Callable[[Any, str], Any]  # (decoded JSON value, its path) -> the field's value


class Record:
    """A control-plane record: a frozen dataclass with `from_json` / `to_json` (see the module
    docstring). Subclasses declare `required` field names."""

    required: ClassVar[tuple[str, ...]] = ()
    extra: dict[str, Any]

    @classmethod
    def from_json(cls: type[T], obj: Any, where: str = "") -> T:
        """The record in JSON object `obj`, or ProtocolError naming the first bad field."""
        if not isinstance(obj, dict):
            raise ProtocolError(f"{where or cls.__name__}: not an object")
        missing = [f for f in cls.required if obj.get(f) is None]
        if missing:
            raise ProtocolError(f"{where or cls.__name__}: missing {', '.join(missing)}")
        converters = _converters(cls)
        values: dict[str, Any] = {}
        extra: dict[str, Any] = {}
        for name, v in obj.items():
            convert = converters.get(name)
            if convert is None:
                extra[name] = v
            elif v is not None:
                values[name] = convert(v, f"{where}.{name}" if where else name)
        return cls(**values, extra=extra)  # type: ignore[call-arg]

    def to_json(self) -> dict[str, Any]:
        """The JSON object of this record (None fields left out, `extra` merged in)."""
        out: dict[str, Any] = {}
        for f in dataclasses.fields(self):  # type: ignore[arg-type]
            value = getattr(self, f.name)
            if f.name != "extra" and value is not None:
                out[f.name] = _to_json(value)
        return {**self.extra, **out}


def _to_json(value: Any) -> Any:
    if isinstance(value, Record):
        return value.to_json()
    if isinstance(value, tuple):
        return [_to_json(v) for v in value]
    if isinstance(value, dict):
        return {k: _to_json(v) for k, v in value.items()}
    return value


_CONVERTERS: dict[type, dict[str, Converter]] = {}


def _converters(cls: type) -> dict[str, Converter]:
    """Each field's converter (built once per class from its type hint and metadata)."""
    table = _CONVERTERS.get(cls)
    if table is None:
        hints = typing.get_type_hints(cls)
        table = _CONVERTERS[cls] = {
            f.name: _converter(hints[f.name], f.metadata)
            for f in dataclasses.fields(cls)  # type: ignore[arg-type]
            if f.name != "extra"
        }
    return table


def _converter(hint: Any, meta: Any) -> Converter:
    """The function checking and converting a decoded JSON value to type `hint` (with the
    field's metadata: range, name, one_of, max_len, length, item); ProtocolError when it is not."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):  # X | None: a None is handled by the caller
        (inner,) = [a for a in typing.get_args(hint) if a is not type(None)]
        return _converter(inner, meta)
    if hint is bool:

        def to_bool(v: Any, path: str) -> bool:
            if not isinstance(v, bool):
                raise ProtocolError(f"{path}: not true/false")
            return v

        return to_bool
    if hint is int:
        lo, hi = meta.get("range", (-MAX_INT, MAX_INT))

        def to_int(v: Any, path: str) -> int:
            if v.__class__ is not int:  # (bool is an int subclass: refused too)
                raise ProtocolError(f"{path}: not an integer")
            if not lo <= v <= hi:
                raise ProtocolError(f"{path}: {v} outside [{lo}, {hi}]")
            return v

        return to_int
    if hint is float:

        def to_float(v: Any, path: str) -> float:
            if v.__class__ is not float and v.__class__ is not int:
                raise ProtocolError(f"{path}: not a number")
            if not math.isfinite(v):
                raise ProtocolError(f"{path}: not finite")
            return float(v)

        return to_float
    if hint is str:
        plain, one_of = meta.get("name"), meta.get("one_of")

        def to_str(v: Any, path: str) -> str:
            if v.__class__ is not str or len(v) > MAX_STRING:
                raise ProtocolError(f"{path}: not a string (≤ 64 KiB)")
            if plain and not PLAIN_NAME.fullmatch(v):
                raise ProtocolError(f"{path}: {v[:40]!r} is not a plain name")
            if one_of and v not in one_of:
                raise ProtocolError(f"{path}: {v[:40]!r} not one of {', '.join(one_of)}")
            return v

        return to_str
    if origin is tuple:
        item_hint = typing.get_args(hint)[0]
        item = _converter(item_hint, meta.get("item", {}))
        nullable = typing.get_origin(item_hint) in (typing.Union, types.UnionType)
        max_len, length = meta.get("max_len", MAX_ITEMS), meta.get("length")
        count = length if length is not None else f"≤ {max_len}"

        def to_tuple(v: Any, path: str) -> tuple[Any, ...]:
            if v.__class__ is not list or len(v) > max_len or (length is not None and len(v) != length):
                raise ProtocolError(f"{path}: not a list of {count} items")
            return tuple(None if x is None and nullable else item(x, f"{path}[{i}]") for i, x in enumerate(v))

        return to_tuple
    if origin is dict:
        value_hint = typing.get_args(hint)[1]
        value = None if value_hint is Any else _converter(value_hint, meta.get("item", {}))

        def to_dict(v: Any, path: str) -> dict[str, Any]:
            if v.__class__ is not dict or len(v) > MAX_ITEMS:
                raise ProtocolError(f"{path}: not an object (≤ {MAX_ITEMS} fields)")
            if value is None:
                return v
            return {k: value(x, f"{path}.{k}") for k, x in v.items()}

        return to_dict
    if isinstance(hint, type) and issubclass(hint, Record):
        return hint.from_json
    raise TypeError(f"no conversion for {hint!r}")  # a declaration error of ours


# -- the records ---------------------------------------------------------------------------------


@dataclass(frozen=True)
class Fault(Record):
    """A joint's request for a safe stop: `kind` (deadline_misses, tracking_error,
    warm_start_late, warm_start_unnamed, …) at trajectory tick `tick`; `consecutive` misses in a
    row, the tracking `error` |q_d − q| (rad), the 1-based `joint`."""

    required: ClassVar[tuple[str, ...]] = ("kind", "tick")
    kind: str = _name()
    tick: int = _tick()
    consecutive: int | None = _range(0, MAX_TICK)
    error: float | None = None
    joint: int | None = _range(0, 6)
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class SafeStopReport(Record):
    """The plant's safe stop: why, the tick it began and completed at, each axis's brake tick
    (None: not braked), its duration (s, simulated) and when the fault was detected (ns,
    CLOCK_MONOTONIC of the detecting host)."""

    reason: str | None = None
    started_tick: int | None = _tick()
    complete_tick: int | None = _tick()
    braked_tick: tuple[int | None, ...] | None = _items(6, item={"range": (0, MAX_TICK)})
    duration_s: float | None = None
    detected_ns: int | None = _ns()
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class WarmStartReport(Record):
    """The plant's realtime warm start: the wire tick the trajectory starts at, its length (s),
    the on-time ticks in a row that ended it, and how it ended."""

    start_tick: int | None = _tick()
    seconds: float | None = None
    on_time_in_a_row: int | None = _range(0, MAX_TICK)
    ended_by: str | None = _name()
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class EstopAck(Record):
    """The supervisor's answer to an e-stop: the request's id, what it did (`action`:
    safe_stop, or held when the arm is not active), whether a safe stop was under way already,
    the plant's tick then, when the e-stop arrived (ns, CLOCK_MONOTONIC)."""

    id: str | None = None
    action: str | None = _name()
    stopping_already: bool | None = None
    tick: int | None = _tick()
    received_ns: int | None = _ns()
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Status(Record):
    """A node's STATUS (heartbeat, lifecycle ack, clock-probe answer, fault): see the module
    docstring for the fields; `counters` are the node's event counts."""

    required: ClassVar[tuple[str, ...]] = ("node",)
    node: str = _name()
    state: str | None = field(default=None, metadata={"one_of": NODE_STATES})
    seq: int | None = _range(0, MAX_INT)
    pid: int | None = _range(0, 2**31)
    host: str | None = None
    counters: dict[str, int] | None = None
    error: str | None = None
    detail: str | None = None
    ack: str | None = _name()
    run: int | None = _range(0, 65535)
    refused: str | None = None
    telemetry: tuple[str, ...] | None = _items(64, item={"name": True})
    peers: int | None = _range(0, 4096)
    clock_seq: int | None = None
    clock_t0: int | None = _ns()
    clock_node: int | None = _ns()
    tick: int | None = _tick()
    n_ticks: int | None = _tick()
    done: bool | None = None
    braked: tuple[int, ...] | None = _items(6, item={"range": (1, 6)})
    watchdog: dict[str, int] | None = field(default=None, metadata={"item": {"range": (0, MAX_TICK)}})
    segments: int | None = _range(0, 65535)
    expected_segments: int | None = _range(-1, 65535)
    fault: Fault | None = None
    safe_stop: SafeStopReport | None = None
    warm_start: WarmStartReport | None = None
    estop_ack: EstopAck | None = None
    extra: dict[str, Any] = field(default_factory=dict)


#: what each CONTROL command must carry besides `command`
CONTROL_NEEDS: dict[str, tuple[str, ...]] = {
    "configure": ("label", "scheme", "n_ticks", "q0", "segments"),
    "resend_telemetry": ("label", "files"),
    "clock": ("seq",),
}


@dataclass(frozen=True)
class Control(Record):
    """A CONTROL from the supervisor: `command` for `nodes` (None: every node), with what that
    command needs (CONTROL_NEEDS): the run's label, scheme, n_ticks, q0 (rad), segments per
    joint (configure); run_index (the lifecycle); reason, detected_ns (safe_stop); seq, t0 (a
    clock probe); label, files (resend_telemetry); reason, id (the operator's estop, which the
    supervisor's estop_ack answers)."""

    required: ClassVar[tuple[str, ...]] = ("command",)
    command: str = _name()
    nodes: tuple[str, ...] | None = _items(16, item={"name": True})
    run_index: int | None = _range(0, 65535)
    label: str | None = _name()
    scheme: str | None = field(default=None, metadata={"one_of": tuple(ALL_SCHEMES)})
    n_ticks: int | None = _range(1, MAX_TICK)
    q0: tuple[float, ...] | None = _items(length=6)
    segments: tuple[int, ...] | None = _items(length=6, item={"range": (0, 65535)})
    clock: str | None = _name()
    reason: str | None = None
    detected_ns: int | None = _ns()
    seq: int | None = None
    t0: int | None = _ns()
    files: tuple[str, ...] | None = _items(64, item={"name": True})
    id: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_json(cls, obj: Any, where: str = "") -> Control:
        control = super().from_json(obj, where)
        missing = [f for f in CONTROL_NEEDS.get(control.command, ()) if getattr(control, f) is None]
        if missing:
            raise ProtocolError(f"CONTROL {control.command}: missing {', '.join(missing)}")
        return control

    def for_node(self, name: str) -> bool:
        """Whether this command is addressed to node `name`."""
        return self.nodes is None or name in self.nodes


@dataclass(frozen=True)
class Death(Record):
    """The launcher's word that a role's process died: the node, how it exited ("exit 1",
    "killed by SIGKILL"), when the launcher saw it (ns, CLOCK_MONOTONIC of the launcher's host)."""

    required: ClassVar[tuple[str, ...]] = ("node",)
    node: str = _name()
    exit: str | None = None
    seen_ns: int | None = _ns()
    extra: dict[str, Any] = field(default_factory=dict)
