"""The command-line flags of RunConfig's fields: one table, read both ways.

Each `Flag` names a field of RunConfig by its dotted path ("sim.period",
"runtime.knobs.sched_fifo", "runtime.links.fieldbus"), its option string, how argparse reads
the text and its help, whose "{default}" is the field's default as the flag writes it. From the
table `add_flags` adds the arguments and `apply_flags` writes the flags given over a RunConfig.
A flag counts as given when its value is not None (switches: True); each flag's argparse default
is None (switches: False), so a flag left out leaves the file's value, or the dataclass default.

Precedence, one for every field: a flag given on the command line > the --config file > the
dataclass's default (`PRECEDENCE`, which --config's help states).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from bus.model.config import (
    APPLY_DEADLINE_FRACTION,
    CPU_LATENCY_MAX_US,
    DYNAMICS_BUDGET_FRACTION,
    TORQUE_WAIT_FRACTION,
    ConfigError,
    RuntimeConfig,
)
from bus.transports.transport import BACKENDS, TransportConfig
from deploy.run_config import RunConfig, build

PRECEDENCE = "a flag given on the command line overrides the file, which overrides the default"

_UNSET: Any = object()


def ms(seconds: float) -> str:
    """A duration as the flags write it, e.g. 0.15 → "150ms"."""
    return f"{seconds * 1e3:g}ms"


def parse_duration(text: str) -> float:
    """'2ms', '500us', '0.002s' or '0.002' (seconds) → seconds (for argparse)."""
    from bus.transports.faults import FaultSpecError
    from bus.transports.faults import parse_duration as duration

    try:
        return duration(text)
    except FaultSpecError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def cpu_latency_arg(text: str) -> str:
    """--cpu-latency-us: "off" or a limit in µs (an int ≥ 0)."""
    if text == "off" or (text.isdigit() and int(text) <= CPU_LATENCY_MAX_US):
        return text
    raise argparse.ArgumentTypeError(f"expected off or a latency in µs (0, 10, ...), not {text!r}")


@dataclass(frozen=True)
class Flag:
    """One flag of one RunConfig field.

    path: the field, dotted from RunConfig (a last part may be a key of a dict field).
    option: the option string, e.g. "--tracking-limit"; dest: the Namespace attribute (default:
      argparse's, from the option).
    help: the help text; "{default}" becomes `shown(the field's default)`.
    type: argparse's type (text → Namespace value); value: Namespace value → field value.
    switch: for a flag without an argument (store_true), the field's value when it is given.
    group: the title of the argparse group it goes in ("" = the parser's own).
    then: run after the flag is written, with the run config's dict and the value (a flag whose
      meaning reaches a second field).
    extra: other add_argument keywords (choices, metavar).
    """

    path: str
    option: str
    help: str
    type: Callable[[str], Any] | None = None
    value: Callable[[Any], Any] = lambda v: v
    switch: Any = _UNSET
    dest: str = ""
    shown: Callable[[Any], str] = str
    group: str = ""
    then: Callable[[dict[str, Any], Any], None] | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.dest or self.option.lstrip("-").replace("-", "_")

    def default(self) -> Any:
        """The field's default, from a default RunConfig."""
        node: Any = RunConfig()
        for part in self.path.split("."):
            node = node[part] if isinstance(node, dict) else getattr(node, part)
        return node

    def help_text(self) -> str:
        return self.help.format(default=self.shown(self.default())) if "{default}" in self.help else self.help

    def add_to(self, where: argparse._ActionsContainer) -> None:
        if self.switch is not _UNSET:
            where.add_argument(self.option, dest=self.name, action="store_true", help=self.help_text())
            return
        keywords: dict[str, Any] = {"default": None, "help": self.help_text(), **self.extra}
        if self.type is not None:
            keywords["type"] = self.type
        where.add_argument(self.option, dest=self.name, **keywords)

    def write(self, data: dict[str, Any], args: argparse.Namespace) -> None:
        """Write this flag's value into `data` (RunConfig.to_dict()'s shape) if it was given."""
        given = getattr(args, self.name, None)
        if given is None or given is False:
            return
        value = self.switch if self.switch is not _UNSET else self.value(given)
        *tables, key = self.path.split(".")
        node = data
        for part in tables:
            node = node.setdefault(part, {})
        node[key] = value
        if self.then is not None:
            self.then(data, value)


def _cap_substep(data: dict[str, Any], period: float) -> None:
    """--period P also caps physics_substep at P (the substep must divide the period)."""
    sim = data["sim"]
    sim["physics_substep"] = min(sim["physics_substep"], period)


SIM_FLAGS = (
    Flag("sim.period", "--period", "control period, e.g. 1ms (default {default})", parse_duration, shown=ms,
         then=_cap_substep),
    Flag("sim.mismatch", "--mismatch", "max relative per-link mass/inertia error (default {default})", float,
         shown="{:.2f}".format),
    Flag("sim.mismatch", "--exact-model", "the dynamics server uses the true parameters (no mismatch)",
         switch=0.0),
    Flag("sim.mismatch_seed", "--mismatch-seed", "seed of the model errors (default {default})", int),
    Flag("sim.noise_seed", "--noise-seed", "seed of the sensor-noise streams (default {default})", int),
    Flag("sim.encoder_bits", "--no-quantization", "ideal encoders (no {default}-bit quantization)", switch=0),
    Flag("sim.velocity_sensor", "--velocity-sensor",
         "add a noisy velocity sensor, fused in the Kalman filter", switch=True),
)  # fmt: skip

_REALTIME, _LOCKSTEP = RuntimeConfig(clock="realtime"), RuntimeConfig(clock="lockstep")

RUNTIME_FLAGS = (
    Flag("runtime.clock", "--clock",
         "lockstep: bit-reproducible, simulated time; realtime: wall-clock period",
         extra={"choices": ("lockstep", "realtime")}),
    Flag("runtime.torque_wait", "--torque-wait", "how long a joint waits for τ(k) after its sample before "
         f"the IJC fallback (default {TORQUE_WAIT_FRACTION:g} T)", parse_duration),
    Flag("runtime.apply_deadline", "--apply-deadline", "a command later than this after the sample is a "
         f"miss at the plant (default {APPLY_DEADLINE_FRACTION:g} T)", parse_duration),
    Flag("runtime.dynamics_budget", "--dynamics-budget", "the dynamics server's budget from inputs complete "
         f"to τ published (default {DYNAMICS_BUDGET_FRACTION:g} T)", parse_duration),
    Flag("runtime.knobs.gc_mode", "--gc", "freeze: gc.freeze() + gc.disable() in every process while the "
         "arm is active", extra={"choices": ("default", "freeze")}),
    Flag("runtime.knobs.sched_fifo", "--sched-fifo", "realtime: the plant, dynamics server and joints "
         "run SCHED_FIFO at this priority while the arm is active (root only; default {default}; 0 = the "
         "normal scheduler); the supervisor and lockstep never do", int,
         extra={"metavar": "PRIO"}),
    Flag("runtime.knobs.pin_cpus", "--no-pin-cpus", "realtime: leave every process free to run on any "
         "CPU; without it each is pinned to one, the nodes spread over the CPUs (RealtimeKnobs.pin_cpus)",
         switch=False),
    Flag("runtime.knobs.yield_after_send", "--no-yield-after-send", "realtime: a node goes on with its "
         "bookkeeping after a tick message goes out; without it the node first yields its CPU to the "
         "processes the message woke (RealtimeKnobs.yield_after_send)", switch=False),
    Flag("runtime.knobs.timer_slack_ns", "--timer-slack-ns", "prctl(PR_SET_TIMERSLACK) for every process "
         "(kernel default 50000)", int),
    Flag("runtime.knobs.cpu_latency_us", "--cpu-latency-us", "every process holds this CPU wake-up latency "
         "limit (/dev/cpu_dma_latency, root), so idle CPUs poll instead of halting (default {default}; "
         "off = the kernel's default)", cpu_latency_arg, value=lambda v: None if v == "off" else int(v),
         extra={"metavar": "US|off"}),
    Flag("runtime.fault_seed", "--fault-seed", "seed of the fault decisions (default {default})", int,
         group="faults"),
    Flag("runtime.max_consecutive_misses", "--max-misses", "N deadline misses in a row at a joint → safe "
         "stop (default {default})", int, dest="max_consecutive_misses", group="faults"),
    Flag("runtime.heartbeat_period", "--heartbeat-period", "every node's heartbeat (STATUS) period "
         f"(default {ms(_REALTIME.heartbeat().period)} realtime, {ms(_LOCKSTEP.heartbeat().period)} "
         "lockstep)", parse_duration, group="faults"),
    Flag("runtime.heartbeat_timeout", "--heartbeat-timeout", "a node silent this long with the arm active "
         f"→ safe stop (default {ms(_REALTIME.heartbeat().timeout)} realtime, "
         f"{_LOCKSTEP.heartbeat().timeout:g}s lockstep)", parse_duration, group="faults"),
    Flag("runtime.tracking_error_limit", "--tracking-limit", "|q_d − q| beyond this (rad) → safe stop "
         "(default {default})", float, dest="tracking_error_limit", shown="{:g}".format, group="faults"),
    Flag("runtime.links.fieldbus", "--fieldbus", "auto (default: mq when every node is on this "
         "host, else zenoh), zenoh, mq (same-host POSIX message queues), or a CAN link, e.g. "
         "can:socketcan:vcan0", group="links", extra={"metavar": "LINK"}),
    Flag("runtime.links.wiring", "--wiring", "as --fieldbus; e.g. can:udp_multicast:239.74.163.2:43114",
         group="links", extra={"metavar": "LINK"}),
    Flag("runtime.live.enabled", "--live", "serve the live view (supervisor.live)", switch=True,
         group="live view"),
    Flag("runtime.live.host", "--live-host", "the address it listens on, on the supervisor's host "
         "(default {default})", dest="live_host", group="live view", extra={"metavar": "HOST"}),
    Flag("runtime.live.port", "--live-port", "its TCP port (default {default})", int, dest="live_port",
         group="live view", extra={"metavar": "PORT"}),
)  # fmt: skip

#: the bus flags of every process entry point (`ddarm run`, `ddarm role`, …): RunConfig.transport
TRANSPORT_FLAGS = (
    # (no "can" backend: CAN binds per link, --fieldbus and --wiring)
    Flag("transport.backend", "--transport", "backend (default {default})", dest="transport", group="bus",
         extra={"choices": sorted(b for b in BACKENDS if b != "can")}),
    Flag("transport.connect", "--connect", "endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)",
         value=tuple, group="bus", extra={"action": "append", "metavar": "ENDPOINT"}),
    Flag("transport.listen", "--listen", "endpoint to listen on (repeatable; default for a peer: "
         "tcp/127.0.0.1:0)", value=tuple, group="bus", extra={"action": "append", "metavar": "ENDPOINT"}),
    Flag("transport.config_file", "--zenoh-config", "zenoh JSON5 config to start from", dest="zenoh_config",
         group="bus", extra={"metavar": "FILE"}),
    Flag("transport.express", "--no-express", "let zenoh batch messages", switch=False, group="bus"),
    Flag("transport.realtime_priority", "--no-realtime-priority",
         "publish with zenoh's default priority instead of REAL_TIME", switch=False, group="bus"),
    Flag("transport.low_latency", "--low-latency",
         "zenoh transport/unicast/lowlatency (disables QoS; every process must agree)", switch=True,
         group="bus"),
    Flag("transport.tls_dir", "--tls-dir", "mutual TLS: folder of deploy/certs.sh", group="bus"),
    Flag("transport.tls_identity", "--tls-identity", "this peer's certificate name", group="bus"),
    Flag("transport.access_control", "--access-control", "accept puts only from the roles "
         "bus/wire/security.py allows (needs --tls-dir)", switch=True, group="bus"),
    Flag("transport.drop_when_congested", "--reliable", "tick-path publishers wait instead of dropping "
         "under congestion (lockstep runs need it)", switch=False, group="bus"),
)  # fmt: skip


def add_flags(
    parser: argparse.ArgumentParser, flags: Iterable[Flag], groups: dict[str, argparse._ArgumentGroup]
) -> None:
    """Add `flags` to `parser`, each in the group its `group` names (created by the caller)."""
    for flag in flags:
        flag.add_to(groups[flag.group] if flag.group else parser)


def add_transport_flags(parser: argparse.ArgumentParser) -> None:
    """The bus flags (TRANSPORT_FLAGS) in a group "bus" of their own."""
    add_flags(parser, TRANSPORT_FLAGS, {"bus": parser.add_argument_group("bus")})


def transport_from_flags(args: argparse.Namespace, base: TransportConfig | None = None) -> TransportConfig:
    """The TransportConfig the bus flags given in `args` describe, over `base` (default: defaults)."""
    run = RunConfig(transport=base if base is not None else TransportConfig())
    return apply_flags(run, args, TRANSPORT_FLAGS).transport


def transport_switches(transport: TransportConfig, leave: tuple[str, ...] = ()) -> list[str]:
    """The bus switches (the TRANSPORT_FLAGS without an argument, but those in `leave`) that give
    `transport` its values: each one whose field holds its switch value, not the default. The
    reverse of `transport_from_flags` for the switches, written from the same table."""
    default = TransportConfig()
    given = []
    for flag in TRANSPORT_FLAGS:
        field_name = flag.path.split(".", 1)[1]
        if flag.switch is _UNSET or flag.option in leave:
            continue
        value = getattr(transport, field_name)
        if value == flag.switch and value != getattr(default, field_name):
            given.append(flag.option)
    return given


def apply_flags(run: RunConfig, args: argparse.Namespace, flags: Iterable[Flag]) -> RunConfig:
    """`run` with every flag of `flags` given in `args` written over it (in the table's order: a
    later flag on the same field wins, e.g. --exact-model over --mismatch), and the --fault
    specs; ConfigError for a value its dataclass refuses."""
    data = run.to_dict()
    for flag in flags:
        flag.write(data, args)
    if getattr(args, "fault", None):
        _write_faults(data, args.fault)
    live = data["runtime"]["live"]
    if not live["enabled"] and any(getattr(args, n, None) is not None for n in ("live_host", "live_port")):
        raise ConfigError("--live-host and --live-port need --live")
    return build(RunConfig, data, "", "")


def _write_faults(data: dict[str, Any], specs: list[str]) -> None:
    """--fault: sensor faults are the plant's sensors' (sim); link, dynamics and process faults the
    runtime's, which they replace whole."""
    from bus.transports.faults import parse_faults

    plan = parse_faults(specs)
    data["sim"].update(plan.sensor)
    data["runtime"]["faults"] = {link: lf.to_dict() for link, lf in plan.links.items()}
    data["runtime"]["dynamics_slow"] = plan.dynamics_slow
    data["runtime"]["process_faults"] = plan.process
