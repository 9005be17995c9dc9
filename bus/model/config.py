"""The run configuration every role reads, and the control-scheme names of the paper.

A scheme is a torque law and a commanded-acceleration law (Khosla & Kanade 1987, §2):

    u1 = Kp(q_d − q) − Kv v                 (eq. 2)
    u2 = Kp(q_d − q) + Kv(v_d − v)          (eq. 3)
    u3 = Kp(q_d − q) + Kv(v_d − v) + a_d    (eq. 4)

    IJC: τ = J u                            (eq. 5, J = Table 1's constant inertias)
    CT:  τ = M̃(q)u + C̃(q,v)v + g̃(q)       (eq. 6)
    RCT: τ = M̃(q)u + g̃(q)                  (eq. 7)

"CT3" is CT with u3, and so on: nine schemes in all.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

TORQUE_LAWS = ("IJC", "CT", "RCT")
ACCEL_LAWS = (1, 2, 3)
ALL_SCHEMES = tuple(f"{law}{i}" for law in ("CT", "RCT", "IJC") for i in ACCEL_LAWS)


class ConfigError(ValueError):
    """A configuration value or scheme name that cannot be used; the message says which."""


@dataclass(frozen=True)
class Scheme:
    """torque_law: "IJC" | "CT" | "RCT"; accel_law: 1 | 2 | 3 (eq. 2, 3 or 4)."""

    torque_law: str
    accel_law: int

    @property
    def name(self) -> str:
        return f"{self.torque_law}{self.accel_law}"

    @property
    def uses_dynamics_server(self) -> bool:
        return self.torque_law != "IJC"

    @classmethod
    def parse(cls, text: str) -> Scheme:
        name = text.strip().upper()
        for law in ("RCT", "IJC", "CT"):
            if name.startswith(law) and name[len(law) :] in ("1", "2", "3"):
                return cls(law, int(name[len(law) :]))
        raise ConfigError(f"unknown scheme {text!r}: expected one of {', '.join(ALL_SCHEMES)}")


@dataclass(frozen=True)
class KalmanConfig:
    """Per-joint velocity estimator (joint_controllers.kalman).

    jerk_psd: spectral density of the white-noise jerk driving the constant-acceleration
      model [q, v, a], (rad/s³)²/Hz. Larger tracks faster, smaller smooths more.
    encoder_std: encoder measurement noise, rad; None = quantization noise Δ/√12 of the
      configured encoder (or 1e-7 rad without quantization).
    min_bandwidth_factor: the joint controller raises a joint's jerk_psd, if needed, so the
      filter's bandwidth ω₀ = (jerk_psd / (encoder_std²·T))^(1/6) is at least this factor
      times the joint's velocity gain k_v (a velocity estimate slower than the loop it
      closes destabilises joints 4 and 6); 0 disables. See joint_controllers.controller.
    """

    jerk_psd: float = 10.0
    encoder_std: float | None = None
    min_bandwidth_factor: float = 3.0


def in_range(what: str, value: Any, lo: float, hi: float, integer: bool = False, unit: str = "") -> None:
    """ConfigError unless `value` is a finite number (an integer if `integer`) in [lo, hi]."""
    kind = int if integer else (int, float)
    number = isinstance(value, kind) and not isinstance(value, bool)
    if not (number and math.isfinite(value) and lo <= value <= hi):
        what_kind = "an integer" if integer else "a finite number"
        units = f" {unit}" if unit else ""
        raise ConfigError(f"{what} = {value!r}: must be {what_kind} in [{lo:g}, {hi:g}]{units}")


@dataclass(frozen=True)
class SafetyConfig:
    """The plant's own safety hardware (plant_sim): holding brakes, amplifier watchdogs, safe stop.

    brake_torque: each axis's holding-brake capacity, N·m (twice its motor's limit: a brake must
      hold joint 3 against gravity with the motor off).
    brake_bandwidth: an engaged brake locks its axis at the angle where it engaged, modelled as a
      stiff spring-damper clipped at brake_torque: τ_b = clip(−J ω_b² (q − q_lock) − 2 J ω_b v,
      ±brake_torque), J = Table 1's inertia, ω_b in rad/s.
    watchdog_ticks: an amplifier that gets no command for its axis for this many ticks (M) zeroes
      the motor torque and engages that axis's brake (a dead joint board must not leave its
      motor driving). 0 disables.
    stop_bandwidth: during a safe stop the plant applies damping τ = −J ω_s v (clamped to the
      motor limit) to every axis not yet braked, ω_s in rad/s.
    rest_velocity: an axis whose |v| falls below this during a safe stop is braked, rad/s.
    stop_timeout: an axis still moving this long after a safe stop began is braked anyway, s.
    """

    brake_torque: tuple[float, ...] = (400.0, 100.0, 40.0, 2.0, 2.0, 0.2)
    brake_bandwidth: float = 250.0
    watchdog_ticks: int = 10
    stop_bandwidth: float = 20.0
    rest_velocity: float = 0.02
    stop_timeout: float = 2.0

    def __post_init__(self) -> None:
        in_range("safety.watchdog_ticks", self.watchdog_ticks, 0, 10_000, integer=True)
        object.__setattr__(self, "brake_torque", tuple(float(x) for x in self.brake_torque))
        if len(self.brake_torque) != 6 or not all(math.isfinite(x) and x > 0 for x in self.brake_torque):
            raise ConfigError("safety.brake_torque must be six finite torques > 0 N·m")
        for name in ("brake_bandwidth", "stop_bandwidth", "rest_velocity", "stop_timeout"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"safety.{name} must be finite and > 0")
        if self.watchdog_ticks < 0:
            raise ConfigError("safety.watchdog_ticks must be ≥ 0")


@dataclass(frozen=True)
class SimConfig:
    """Everything that fixes a run's result, besides the trajectory and the scheme.

    period: control period T, s (2 ms as in the paper; 1 ms must work).
    physics_substep: MuJoCo timestep, s; must divide `period` and be ≤ 0.5 ms.
    compute_delay: simulated time from sample k until τ(k) reaches the amplifiers, s; a
      multiple of the substep, < period. Before it the amplifiers hold τ(k−1) (zero-order hold).
    settle_time: time at the trajectory's first point before t = 0, under the scheme's own
      controller, not scored, s.
    tail_time: time scored after the trajectory's last segment ends, s.
    encoder_bits: encoder resolution in bits per revolution; 0 = no quantization.
    velocity_sensor: also measure joint velocity (a tachometer) and fuse it in the filter.
    velocity_noise_std: the velocity sensor's white noise, rad/s.
    encoder_noise_std: white noise added to the true angle before quantization, rad.
    mismatch: max relative error of each link's mass and rotational inertia in the
      dynamics server's estimated model (uniform in ±mismatch); 0 = the exact model.
    mismatch_seed: seed of those errors.
    noise_seed: seed of the sensor noise streams (one stream per source and joint).
    stuck_encoders: a sensor fault: joint number ("1".."6") → the run time (s from the first
      sample, k·T) from which that joint's encoder reading freezes at its last value.
    safety: brakes, amplifier watchdogs and the safe stop (SafetyConfig).
    """

    period: float = 0.002
    physics_substep: float = 0.0005
    compute_delay: float = 0.0
    settle_time: float = 0.5
    tail_time: float = 0.25
    encoder_bits: int = 16
    velocity_sensor: bool = False
    velocity_noise_std: float = 0.01
    encoder_noise_std: float = 0.0
    mismatch: float = 0.10
    mismatch_seed: int = 0
    noise_seed: int = 0
    stuck_encoders: dict[str, float] = field(default_factory=dict)
    kalman: KalmanConfig = field(default_factory=KalmanConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)

    def __post_init__(self) -> None:
        # ranges first (a NaN or an infinity would pass the comparisons below)
        in_range("period", self.period, 1e-4, 1.0, unit="s")
        in_range("physics_substep", self.physics_substep, 1e-5, 5e-4 + 1e-12, unit="s")
        in_range("compute_delay", self.compute_delay, 0.0, 1.0, unit="s")
        in_range("settle_time", self.settle_time, 0.0, 60.0, unit="s")
        in_range("tail_time", self.tail_time, 0.0, 60.0, unit="s")
        in_range("encoder_bits", self.encoder_bits, 0, 32, integer=True)  # counts ride as int64
        in_range("velocity_noise_std", self.velocity_noise_std, 0.0, 10.0, unit="rad/s")
        in_range("encoder_noise_std", self.encoder_noise_std, 0.0, 1.0, unit="rad")
        in_range("mismatch", self.mismatch, 0.0, 0.999999)
        in_range("mismatch_seed", self.mismatch_seed, 0, 2**32 - 1, integer=True)
        in_range("noise_seed", self.noise_seed, 0, 2**32 - 1, integer=True)
        in_range("kalman.jerk_psd", self.kalman.jerk_psd, 1e-12, 1e12)
        if self.kalman.encoder_std is not None:
            in_range("kalman.encoder_std", self.kalman.encoder_std, 1e-15, 1.0, unit="rad")
        in_range("kalman.min_bandwidth_factor", self.kalman.min_bandwidth_factor, 0.0, 100.0)
        substeps = self.period / self.physics_substep
        if self.period <= 0 or self.physics_substep <= 0 or self.physics_substep > 0.0005 + 1e-12:
            raise ConfigError("period must be > 0 and physics_substep in (0, 0.5 ms]")
        if abs(substeps - round(substeps)) > 1e-9:
            raise ConfigError(f"physics_substep {self.physics_substep} s must divide period {self.period} s")
        delay_steps = self.compute_delay / self.physics_substep
        if not (0 <= self.compute_delay < self.period) or abs(delay_steps - round(delay_steps)) > 1e-9:
            raise ConfigError("compute_delay must be a multiple of physics_substep in [0, period)")
        if not (0 <= self.mismatch < 1) or not math.isfinite(self.mismatch):
            raise ConfigError("mismatch must be in [0, 1)")
        for joint, t in self.stuck_encoders.items():
            if joint not in ("1", "2", "3", "4", "5", "6") or not (math.isfinite(t) and t >= 0):
                raise ConfigError(f"stuck_encoders: {joint!r} → {t!r}: expected a joint 1..6 → a time ≥ 0 s")
        if self.encoder_bits < 0 or self.settle_time < 0 or self.tail_time < 0:
            raise ConfigError("encoder_bits, settle_time and tail_time must be ≥ 0")

    @property
    def substeps_per_tick(self) -> int:
        return round(self.period / self.physics_substep)

    @property
    def delay_substeps(self) -> int:
        return round(self.compute_delay / self.physics_substep)

    @property
    def settle_ticks(self) -> int:
        return round(self.settle_time / self.period)

    def tick_count(self, t_end: float) -> int:
        """Ticks in a run of a trajectory ending at t_end (s): the settling period, then
        t = 0 .. t_end + tail_time inclusive."""
        return self.settle_ticks + math.floor((t_end + self.tail_time) / self.period + 1e-9) + 1

    def tick_time(self, k: int) -> float:
        """Trajectory time of tick k, s: t = (k − settle_ticks)·T (negative while settling)."""
        return (k - self.settle_ticks) * self.period

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SimConfig:
        data = dict(data)
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ConfigError(f"unknown configuration keys: {', '.join(sorted(unknown))}")
        kalman = data.pop("kalman", {})
        safety = data.pop("safety", {})
        try:
            return cls(kalman=KalmanConfig(**kalman), safety=SafetyConfig(**safety), **data)
        except TypeError as e:
            raise ConfigError(f"bad configuration: {e}") from None

    @classmethod
    def from_toml(cls, path: str | Path) -> SimConfig:
        try:
            with open(path, "rb") as f:
                return cls.from_dict(tomllib.load(f))
        except (OSError, tomllib.TOMLDecodeError, ConfigError) as e:
            raise ConfigError(f"{path}: {e}") from None


HOPS = ("sample", "state", "torque", "command")

#: The deadlines' defaults, as fractions of the period T (an explicit RuntimeConfig value wins):
#: a joint waits 0.75 T for τ(k); a command must reach the plant within 0.9 T of its sample
#: (before the next one); the dynamics server has 0.5 T (the Marinco's 1 ms at 2 ms).
TORQUE_WAIT_FRACTION = 0.75
APPLY_DEADLINE_FRACTION = 0.9
DYNAMICS_BUDGET_FRACTION = 0.5


#: the runtime's two tick links, by name (keys ddarm/{link}/**, RuntimeConfig.links): the
#: fieldbus (supervisor, dynamics server, joints) and the wiring (joints ↔ plant)
FIELDBUS, WIRING = "fieldbus", "wiring"
LINKS = (FIELDBUS, WIRING)


@dataclass(frozen=True)
class Deadlines:
    """A run's deadlines, s, resolved for its period (RuntimeConfig.deadlines)."""

    torque_wait: float
    apply_deadline: float
    dynamics_budget: float


class Heartbeat(NamedTuple):
    """A run's heartbeat, s, resolved for its clock (RuntimeConfig.heartbeat): every node's STATUS
    period, and the silence after which the supervisor declares a node lost (the arm active)."""

    period: float
    timeout: float


@dataclass(frozen=True)
class RuntimeConfig:
    """How the distributed runtime keeps time (the in-process reference has no use for it).

    clock: "lockstep" (the plant advances when all six commands of tick k are in; every decision
      on simulated time) or "realtime" (the plant samples every T of wall-clock time).
    torque_wait: how long after receiving sample k a joint waits for the dynamics server's τ(k)
      before it applies its declared fallback (τ = J u, the IJC torque), s. Wall time in
      realtime, simulated time in lockstep. None (default): 0.75 T.
    apply_deadline: a command reaching the plant later than this after sample k is published
      counts as a deadline miss there (it is still applied: zero-order hold until then), s.
      None (default): 0.9 T, before the next sample.
    dynamics_budget: the dynamics server must publish τ(k) within this of its six inputs being
      complete, s; a miss is counted. None (default): 0.5 T (the Marinco's 1 ms at 2 ms).
      The three as used: `deadlines(T)`.
    lockstep_timeout: wall-clock time the lockstep plant waits for a tick's commands before it
      reports which joints are missing and the run fails, s.
    overrun_threshold: the realtime plant waking this fraction of T late is a host overrun
      (counted apart: deadlines run from the sample actually published).
    sim_latency: simulated latency added on a hop in lockstep, s, by hop name (sample, state,
      torque, command). Used to show that a tick of extra delay changes the result.
    links: what each link rides, by name: "fieldbus" (supervisor, dynamics server, joints) and
      "wiring" (joints ↔ plant), each "auto" (the default: the launcher picks "mq" when every
      node is on one host, either clock, else "zenoh"), "zenoh", "mq" (same-host POSIX message
      queues, bus.transports.mq_transport; the launcher names them "mq:NAMESPACE"), or a CAN link such as
      "can:socketcan:vcan0",
      "can:udp_multicast:239.74.163.2:43114" or "canfd:..." (bus.transports.can_transport). CAN frames
      carry no time, so a CAN link refuses sim_latency; classic CAN wiring carries no
      tachometer and CAN carries 16 bit/rev encoders only (check_links).
    faults: injected link faults, by link name → bus.transports.faults.LinkFaults fields (delay, jitter,
      jitter_dist, drop, burst, dup, reorder, corrupt), applied where messages are received.
    fault_seed: seed of every fault decision (one stream per link, key, tick and receiver).
    dynamics_slow: compute time added to every tick in the dynamics server, s (a slow Marinco;
      lockstep: added to τ(k)'s simulated time).
    process_faults: process faults the supervisor injects at a run time (s, k·T) of each scheme's
      run: {"action": "kill" | "stop", "node": "joint3", "at": 1.0, "for": 0.5 (stop only,
      then SIGCONT), "scheme": "CT3" (optional: that scheme only)}; processes on its host only.
    max_consecutive_misses: a joint that misses its torque deadline this many ticks in a row (N)
      asks the supervisor for a safe stop; misses while its own host stalled do not count.
    tracking_error_limit: |q_d − q| beyond this at any joint → safe stop, rad (the worst of the
      nine schemes on T1, RCT1 on joint 2, reaches 0.505 rad).
    heartbeat_period, heartbeat_timeout: every node's STATUS period, and the silence after
      which the supervisor's watchdog declares a node lost and stops the arm safely, s (None:
      50 ms and 150 ms in realtime; 100 ms and 2 s in lockstep, whose hosts may be slow — an
      emulated VM chokes on 800 heartbeats a second: see `heartbeat()`).
      The realtime timeout is three periods so that one late heartbeat is not a loss (the gaps
      seen per node are in summary.json: schemes[].heartbeats; docs/faults-and-safety.md).
    timeout_scale: multiplies every wall-clock timeout of the supervisor (start-up, each step,
      lockstep progress, the lockstep heartbeat watchdog): for slow hosts, such as the emulated VM
      of the vcan tests (≈ 50× slower). The realtime watchdog is not scaled.
    knobs: operating-system real-time knobs (RealtimeKnobs).
    live: the live view (LiveConfig): off by default; when on, the plant, the dynamics server
      and the joints publish a decimated stream on `live/{node}` and the supervisor serves it
      to Foxglove over WebSocket.
    """

    clock: str = "lockstep"
    torque_wait: float | None = None
    apply_deadline: float | None = None
    dynamics_budget: float | None = None
    lockstep_timeout: float = 10.0
    overrun_threshold: float = 0.5
    sim_latency: dict[str, float] = field(default_factory=dict)
    links: dict[str, str] = field(default_factory=lambda: dict.fromkeys(LINKS, "auto"))
    faults: dict[str, dict[str, Any]] = field(default_factory=dict)
    fault_seed: int = 0
    dynamics_slow: float = 0.0
    process_faults: list[dict[str, Any]] = field(default_factory=list)
    max_consecutive_misses: int = 20
    tracking_error_limit: float = 1.0
    heartbeat_period: float | None = None
    heartbeat_timeout: float | None = None
    timeout_scale: float = 1.0
    knobs: RealtimeKnobs = field(default_factory=lambda: RealtimeKnobs())
    live: LiveConfig = field(default_factory=lambda: LiveConfig())

    def __post_init__(self) -> None:
        if self.clock not in ("lockstep", "realtime"):
            raise ConfigError(f"clock must be lockstep or realtime, not {self.clock!r}")
        unknown = set(self.sim_latency) - set(HOPS)
        if unknown:
            raise ConfigError(f"sim_latency: unknown hops {sorted(unknown)}; hops are {', '.join(HOPS)}")
        for name, value in self.sim_latency.items():
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"sim_latency.{name} must be a finite latency ≥ 0 s")
        if self.sim_latency and any(self.sim_latency.values()) and self.clock == "realtime":
            raise ConfigError("sim_latency applies to the lockstep clock only")
        unknown_links = set(self.links) - set(LINKS)
        if unknown_links:
            raise ConfigError(f"links: unknown links {sorted(unknown_links)}; links are fieldbus, wiring")
        object.__setattr__(self, "links", {**dict.fromkeys(LINKS, "auto"), **self.links})
        for name, spec in self.links.items():
            if spec in ("zenoh", "auto", "mq"):
                continue
            from bus.transports.can_transport import check_link_spec

            try:
                check_link_spec(spec)
            except ValueError as e:
                raise ConfigError(f"links.{name}: {e} (or auto, zenoh, mq)") from None
            if spec.startswith("mq:"):
                continue
            if any(self.sim_latency.values()):
                raise ConfigError(
                    f"links.{name} rides CAN, whose frames carry no time: sim_latency needs zenoh links"
                )
        from bus.transports.faults import FaultSpecError, LinkFaults

        for name, fault_fields in self.faults.items():
            if name not in LINKS:
                raise ConfigError(f"faults: unknown link {name!r}; links are fieldbus, wiring")
            try:
                LinkFaults(**fault_fields)
            except (FaultSpecError, TypeError) as e:
                raise ConfigError(f"faults.{name}: {e}") from None
        for pf in self.process_faults:
            if pf.get("action") not in ("kill", "stop") or not isinstance(pf.get("node"), str):
                raise ConfigError(f"process_faults: {pf!r}: needs action kill|stop and a node")
            if not (isinstance(pf.get("at"), int | float) and pf["at"] >= 0):
                raise ConfigError(f"process_faults: {pf!r}: needs at ≥ 0 s")
        in_range("max_consecutive_misses", self.max_consecutive_misses, 1, 2**31, integer=True)
        in_range("tracking_error_limit", self.tracking_error_limit, 1e-6, 1e9, unit="rad")
        in_range("timeout_scale", self.timeout_scale, 1.0, 1e4)
        in_range("overrun_threshold", self.overrun_threshold, 1e-3, 1e3)
        in_range("fault_seed", self.fault_seed, 0, 2**32 - 1, integer=True)
        for name in ("heartbeat_period", "heartbeat_timeout"):
            if getattr(self, name) is not None:
                in_range(name, getattr(self, name), 1e-3, 3600.0, unit="s")
        for name in ("torque_wait", "apply_deadline", "dynamics_budget"):
            if getattr(self, name) is not None:
                in_range(name, getattr(self, name), 1e-6, 10.0, unit="s")
        in_range("lockstep_timeout", self.lockstep_timeout, 1e-3, 86400.0, unit="s")
        if not (math.isfinite(self.dynamics_slow) and self.dynamics_slow >= 0):
            raise ConfigError("dynamics_slow must be a finite time ≥ 0 s")
        if self.max_consecutive_misses < 1:
            raise ConfigError("max_consecutive_misses must be ≥ 1")
        heartbeat = self.heartbeat()
        if not heartbeat.timeout > heartbeat.period > 0:
            raise ConfigError("heartbeat_timeout must exceed heartbeat_period > 0")
        if not (math.isfinite(self.timeout_scale) and self.timeout_scale >= 1):
            raise ConfigError("timeout_scale must be ≥ 1")
        if not self.tracking_error_limit > 0:
            raise ConfigError("tracking_error_limit must be > 0 rad")
        for name in ("torque_wait", "apply_deadline", "dynamics_budget", "lockstep_timeout"):
            value = getattr(self, name)
            if value is not None and not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a finite time > 0 s")

    def deadlines(self, period: float) -> Deadlines:
        """The deadlines for control period T = `period` (s): each explicit value, else its
        fraction of T (TORQUE_WAIT_FRACTION, APPLY_DEADLINE_FRACTION, DYNAMICS_BUDGET_FRACTION)."""

        def pick(value: float | None, fraction: float) -> float:
            return value if value is not None else fraction * period

        return Deadlines(
            torque_wait=pick(self.torque_wait, TORQUE_WAIT_FRACTION),
            apply_deadline=pick(self.apply_deadline, APPLY_DEADLINE_FRACTION),
            dynamics_budget=pick(self.dynamics_budget, DYNAMICS_BUDGET_FRACTION),
        )

    def heartbeat(self) -> Heartbeat:
        """The heartbeat's period and timeout, s: heartbeat_period and heartbeat_timeout, or
        their defaults for the clock (realtime 50 ms and 150 ms; lockstep 100 ms and
        2 s · timeout_scale)."""
        realtime = self.clock == "realtime"
        period = self.heartbeat_period if self.heartbeat_period is not None else (0.05 if realtime else 0.1)
        timeout = self.heartbeat_timeout
        if timeout is None:
            timeout = 0.15 if realtime else 2.0 * self.timeout_scale
        return Heartbeat(period, timeout)

    def check_links(self, sim: SimConfig) -> None:
        """ConfigError if the sim config needs what a CAN link cannot carry."""
        wiring = self.links.get(WIRING, "auto")
        if not wiring.startswith(("can:", "canfd:")):  # zenoh and mq carry float64 as they are
            return
        if sim.encoder_bits != 16:
            raise ConfigError(
                f"CAN wiring carries 16 bit/rev encoder counts; encoder_bits is {sim.encoder_bits}"
            )
        if wiring.startswith("can:") and sim.velocity_sensor:
            raise ConfigError(
                "classic CAN wiring carries no tachometer reading: use canfd or velocity_sensor=false"
            )

    def latency(self, hop: str) -> float:
        return float(self.sim_latency.get(hop, 0.0))

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RuntimeConfig:
        data = dict(data)
        try:
            knobs = RealtimeKnobs(**data.pop("knobs", {}))
            live = LiveConfig(**data.pop("live", {}))
            return cls(knobs=knobs, live=live, **data)
        except TypeError as e:
            raise ConfigError(f"bad runtime configuration: {e}") from None


@dataclass(frozen=True)
class LiveConfig:
    """The live view (`ddarm run --live`): a Foxglove WebSocket server in the supervisor's process.

    enabled: off by default, and then no node publishes anything for it (a default run pays
      nothing). On: the plant, the dynamics server and the six joints each put one small message
      on `live/{node}` every N ticks (N = `every(T)`), from their tick path, over the control
      plane (zenoh); the supervisor serves them, with its own health and safe-stop state and
      the arm as a 3-D scene, to Foxglove (supervisor.live).
    host: the address the WebSocket server listens on (loopback unless told otherwise).
    port: its TCP port (Foxglove's default 8765; 0 = any free port, printed in the log).
    rate: the stream's rate, Hz (~50: a tick every 20 ms at any period).
    """

    enabled: bool = False
    host: str = "127.0.0.1"
    port: int = 8765
    rate: float = 50.0

    def __post_init__(self) -> None:
        if not isinstance(self.enabled, bool):
            raise ConfigError(f"live.enabled = {self.enabled!r}: must be true or false")
        if not (isinstance(self.host, str) and self.host.strip()):
            raise ConfigError(f"live.host = {self.host!r}: must be an address to listen on")
        in_range("live.port", self.port, 0, 65535, integer=True)
        in_range("live.rate", self.rate, 0.01, 10_000.0, unit="Hz")

    def every(self, period: float) -> int:
        """N: the live stream carries every N-th tick, N = round(1 / (rate · T)) ≥ 1 (T in s)."""
        return max(1, round(1.0 / (self.rate * period)))


#: the SCHED_FIFO priority of a realtime run's processes (RealtimeKnobs.sched_fifo): low among
#: real-time priorities (the kernel's own threaded IRQs run at 50)
DEFAULT_SCHED_FIFO = 10

#: realtime, RealtimeKnobs.pin_cpus: the nodes pinned one to a CPU in this order, round-robin
#: over the CPUs a process may use (the supervisor beside the dynamics server): on 2 CPUs the
#: plant and joints 1, 3, 5 on the first, the dynamics server, the supervisor and joints 2, 4, 6
#: on the second, so each of the tick's two fan-outs splits evenly over the CPUs, no process
#: leaves its CPU's caches, and the supervisor's heartbeats do not delay the plant's clock
PIN_ORDER = ("plant", "dynamics", *(f"joint{j}" for j in range(1, 7)))

#: the largest CPU latency limit PM QoS takes (its "no limit", /dev/cpu_dma_latency reads it back), µs
CPU_LATENCY_MAX_US = 2_000_000_000


@dataclass(frozen=True)
class RealtimeKnobs:
    """Operating-system knobs for the realtime clock, applied by each process at start.

    cpu_affinity: node name (plant, dynamics, supervisor, joint1..joint6) or "joints" → CPUs it
      may run on; it wins over pin_cpus for the nodes it names.
    pin_cpus: realtime: each node pinned to one CPU of those it may use, in PIN_ORDER round-robin
      (`pinned_cpu`). Unpinned, the scheduler moves a node between ticks to whichever CPU is
      free, where its code and data are not in the caches (its tick then costs ~1.5× its CPU),
      and may queue a fan-out's handlers on one CPU; pinned, CT3 at 2 ms measured p50 sample →
      applied ~305 µs instead of ~390 and 22–24 % CPU instead of 25–29 % (2026-12-17,
      docs/realtime.md). Lockstep never pins (its processes run one after another).
    yield_after_send: realtime: a node that has put a message of the tick's critical path (a
      joint's state and command, the dynamics server's τ, the plant's sample) yields its CPU
      (sched_yield) before its bookkeeping (records, its next deadline), so the processes that
      message or an earlier one woke on that CPU run their critical part first: a fan-out's
      handlers then follow one another by the time to their send, not by their whole tick
      (`RoleNode.yield_cpu`). Lockstep never yields.
    gc_mode: "default", or "freeze": gc.freeze() + gc.disable() while ACTIVE (a full collection
      here takes 4-150 ms), collected and re-enabled at deactivate.
    sched_fifo: SCHED_FIFO priority (1-99) in realtime (root only), 0 = the normal scheduler: of
      the plant, the dynamics server and the joints, every thread, while ACTIVE (bus.node:
      RoleNode.tick_policy; their start and telemetry, and the supervisor, at the normal
      scheduler, which shares a CPU among its threads: at FIFO a role's start held its pinned
      CPU for up to 0.7 s and its threads waited 2.4 s). At one priority a process woken by a
      message waits for a free CPU instead of preempting its sender, so a fan-out (the plant's
      six samples, the dynamics server's six torques) goes out whole and each process runs its
      handler to the end: on 2 CPUs the handlers run two at a time instead of interleaved. The
      kernel keeps 5 % of each CPU for other tasks (kernel.sched_rt_runtime_us). Lockstep never
      uses it: its processes run flat out one after another, and nine FIFO processes would then
      leave little to everything else.
    timer_slack_ns: prctl(PR_SET_TIMERSLACK) for every node; None = the kernel's 50 µs.
    cpu_latency_us: every node holds this CPU wake-up latency limit (µs) for its lifetime
      (PM QoS: /dev/cpu_dma_latency, as cyclictest does; root only), so an idle CPU waits for the
      next wake-up in a polling idle state instead of halting: a halted vCPU comes back to cold
      caches, and a Python tick then costs several times its CPU (bench/joint_tick.py measures
      it; docs/realtime.md has the figures). The kernel takes the lowest
      limit of all holders and drops a holder's when its process ends. The price: the CPUs spin
      while idle (the processes' CPU time does not show it). None = the kernel's default.
    """

    cpu_affinity: dict[str, list[int]] = field(default_factory=dict)
    gc_mode: str = "default"
    sched_fifo: int = DEFAULT_SCHED_FIFO
    pin_cpus: bool = True
    yield_after_send: bool = True
    timer_slack_ns: int | None = None
    cpu_latency_us: int | None = 0

    def __post_init__(self) -> None:
        if self.gc_mode not in ("default", "freeze"):
            raise ConfigError(f"gc_mode must be default or freeze, not {self.gc_mode!r}")
        if not 0 <= self.sched_fifo <= 99:
            raise ConfigError("sched_fifo must be 0 (off) or a priority 1..99")
        if self.cpu_latency_us is not None and not 0 <= self.cpu_latency_us <= CPU_LATENCY_MAX_US:
            raise ConfigError(
                f"cpu_latency_us must be None (the kernel's default) or 0..{CPU_LATENCY_MAX_US} µs"
            )

    def cpus_for(
        self, node: str, clock: str = "lockstep", available: set[int] | None = None
    ) -> list[int] | None:
        """The CPUs `node` is to run on: cpu_affinity's for it, else in realtime with pin_cpus
        the one `pinned_cpu` picks from `available` (the CPUs the process may use), else None
        (the process keeps what it has)."""
        if node in self.cpu_affinity:
            return self.cpu_affinity[node]
        if node.startswith("joint") and "joints" in self.cpu_affinity:
            return self.cpu_affinity["joints"]
        if self.pin_cpus and clock == "realtime" and available:
            cpu = pinned_cpu(node, available)
            return None if cpu is None else [cpu]
        return None


def pinned_cpu(node: str, available: set[int]) -> int | None:
    """The CPU of `available` that `node` is pinned to (RealtimeKnobs.pin_cpus): PIN_ORDER's
    slot of the node (the supervisor takes the dynamics server's) modulo how many there are, counted in
    ascending CPU number; None for one CPU (nothing to spread) or a node not in PIN_ORDER."""
    slot = (
        PIN_ORDER.index("dynamics" if node == "supervisor" else node)
        if node in (*PIN_ORDER, "supervisor")
        else -1
    )
    if slot < 0 or len(available) < 2:
        return None
    cpus = sorted(available)
    return cpus[slot % len(cpus)]
