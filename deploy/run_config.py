"""RunConfig: everything a run is configured with, in one frozen value, and its two files.

    RunConfig(sim: SimConfig, runtime: RuntimeConfig, transport: TransportConfig,
              placement: node → host, figures: bool)

The links (fieldbus, wiring) and the injected faults are RuntimeConfig's (`runtime.links`,
`runtime.faults`). Two files carry it:

- a run-config TOML (`ddarm run --config FILE`, `RunConfig.from_toml`): tables [sim], [runtime]
  (with [runtime.knobs], [runtime.live], [runtime.links], ...) and [transport], each key a field
  of that dataclass, and `figures` at the top; a key left out keeps its default. The older form,
  SimConfig's fields at the top level (and [kalman], [safety]), reads as the [sim] table.
  `placement` is the launcher's (the topology's) and is refused there.
- the run's config.json, written by the launcher (`to_json`) and read by every role through
  `RunConfig.load`: its one reader. Its "transport" section records the launcher's transport;
  each role joins the bus with the transport of its own command line.

Every error is a ConfigError naming the file, the table and the key: unknown keys, wrong types
(a float field takes an int; a tuple field a list) and bad values (the dataclasses' own checks).
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bus.model.config import ConfigError, RuntimeConfig, SimConfig
from bus.transports.transport import TransportConfig

#: the tables of a run-config TOML, and the top-level keys besides them
TABLES = ("sim", "runtime", "transport")
TOML_TOP_KEYS = ("figures",)


@dataclass(frozen=True)
class RunConfig:
    """One run's configuration (see the module docstring); placement and figures are the
    launcher's: node → host name (empty: all on one host), and whether the supervisor draws the
    run's figures."""

    sim: SimConfig = field(default_factory=SimConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    transport: TransportConfig = field(default_factory=TransportConfig)
    placement: dict[str, str] = field(default_factory=dict)
    figures: bool = True

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        """config.json's text; `RunConfig.from_json(c.to_json()) == c` for every RunConfig c."""
        return json.dumps(self.to_dict(), indent=2)

    @classmethod
    def from_dict(cls, data: Any, where: str = "") -> RunConfig:
        """A RunConfig from a mapping of its fields (a section left out keeps its default);
        ConfigError naming `where` (a file), the table and the key otherwise."""
        return build(cls, data, where, "")

    @classmethod
    def from_json(cls, text: str, where: str = "config.json") -> RunConfig:
        try:
            data = json.loads(text)
        except ValueError as e:
            raise ConfigError(f"{where}: not JSON ({e})") from None
        return cls.from_dict(data, where)

    @classmethod
    def load(cls, path: str | Path) -> RunConfig:
        """The run's config.json at `path`: the one reader of that file."""
        try:
            text = Path(path).read_text()
        except OSError as e:
            raise ConfigError(f"{path}: unreadable ({e})") from None
        return cls.from_json(text, str(path))

    @classmethod
    def from_toml(cls, path: str | Path) -> RunConfig:
        """A run-config TOML (module docstring), or the older SimConfig-only form."""
        try:
            with open(path, "rb") as f:
                data = tomllib.load(f)
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise ConfigError(f"{path}: {e}") from None
        if data and not set(data) & {*TABLES, *TOML_TOP_KEYS}:  # the older form: SimConfig's fields
            return cls(sim=build(SimConfig, data, str(path), "sim"))
        unknown = set(data) - {*TABLES, *TOML_TOP_KEYS}
        if unknown:
            known = ", ".join(f"[{t}]" for t in TABLES) + ", " + ", ".join(TOML_TOP_KEYS)
            raise ConfigError(f"{path}: unknown keys {', '.join(sorted(unknown))} (known: {known})")
        return cls.from_dict(data, str(path))


def build(cls: type, data: Any, where: str, table: str) -> Any:
    """`cls(**data)`, its dataclass fields built from their own tables, each value checked
    against the field's type; ConfigError "WHERE: [TABLE] KEY ..." for an unknown key, a wrong
    type or a value the dataclass refuses."""
    prefix = f"{where}: " if where else ""
    shown = f"[{table}] " if table else ""
    if not isinstance(data, dict):
        raise ConfigError(f"{prefix}{shown or 'the file'}: expected a table, not {data!r}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = set(data) - set(names)
    if unknown:
        raise ConfigError(
            f"{prefix}{shown}unknown keys {', '.join(sorted(unknown))} (known: {', '.join(names)})"
        )
    values: dict[str, Any] = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            values[name] = build(hint, value, where, f"{table}.{name}" if table else name)  # type: ignore[arg-type]
            continue
        try:
            values[name] = _typed(hint, value)
        except TypeError as e:
            raise ConfigError(f"{prefix}{shown}{name} = {value!r}: {e}") from None
    try:
        return cls(**values)
    except (ConfigError, ValueError, TypeError) as e:
        raise ConfigError(f"{prefix}{shown}{e}") from None


def _typed(hint: Any, value: Any) -> Any:
    """`value` as a value of type `hint` (an int for a float, a list for a tuple), else TypeError
    saying what was expected. Any, and dict/list values typed Any, are taken as they are."""
    if hint is Any:
        return value
    origin, args = typing.get_origin(hint), typing.get_args(hint)
    if origin in (types.UnionType, typing.Union):
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]
        return _typed(inner, value)
    if hint is bool:
        if isinstance(value, bool):
            return value
        raise TypeError("expected true or false")
    if hint is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise TypeError("expected an integer")
    if hint is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        raise TypeError("expected a number")
    if hint is str:
        if isinstance(value, str):
            return value
        raise TypeError("expected a string")
    if origin is tuple:
        if not isinstance(value, list | tuple):
            raise TypeError("expected an array")
        return tuple(_typed(args[0], v) for v in value)
    if origin is list:
        if not isinstance(value, list | tuple):
            raise TypeError("expected an array")
        return [_typed(args[0], v) for v in value]
    if origin is dict:
        if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
            raise TypeError("expected a table")
        return {k: _typed(args[1], v) for k, v in value.items()}
    raise TypeError(f"no reader for type {hint}")  # a field type this module does not know yet
