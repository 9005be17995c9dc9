"""The arm itself: MuJoCo physics of the 6-DOF arm, its encoders and its amplifiers.

Plant:  M(q) q̈ + C(q,v) v + g(q) = τ_amp        (true parameters, from the robot description)

Inputs (per control tick k, period T):
    τ_cmd(k)  commanded torque per joint, N·m. The amplifiers clamp it to ±tau_max and hold it
              (zero-order hold) until the next command. τ(k) takes effect `compute_delay` after
              sample k (a multiple of the physics substep); before that τ(k−1) is still held.
Outputs (at sample k, taken at t_k = k·T before τ(k) is applied):
    q, v       true joint angle (rad) and velocity (rad/s), for scoring only
    counts     encoder reading, 16 bits/rev absolute: counts = round((q + n_q)/Δ), Δ = 2π/2^bits
               (round, not floor: the reading is unbiased, with a ±Δ/2 dead band around it);
               q_meas = counts·Δ. encoder_bits = 0 turns quantization off (q_meas = q + n_q).
    v_meas     optional velocity sensor (tachometer): v + n_v, n_v ~ N(0, velocity_noise_std²)
Each noise source (encoder noise, velocity noise) has its own seeded stream per joint, so
turning one on never changes another's draws.

Faults and safety hardware (SimConfig.stuck_encoders, SimConfig.safety):
    stuck encoder  joint j (config key "j", 1-based) → t_s, s: from the first sample k with
               k·T ≥ t_s on, that joint's counts and q_meas repeat the reading of the last sample
               before it (the reading of sample 0 itself if t_s = 0). v_meas (a separate sensor)
               and the other joints are unaffected; every noise stream keeps drawing as before.
    brakes     `engage_brake(j)` locks axis j at its angle q_lock of that instant. While engaged its
               amplifier is disabled (motor torque 0, commands ignored) and the brake applies,
               recomputed from the state at the start of every physics substep,
                   τ_b = clip(−J ω_b² (q − q_lock) − 2 J ω_b v, ±brake_torque_j)   N·m
               (J = Table 1's inertia of the joint, ω_b = brake_bandwidth rad/s: a critically
               damped spring-damper whose capacity is the brake's holding torque). It enters
               MuJoCo as a generalized force (qfrc_applied), not through the motor, whose
               ctrlrange would clip it. `release_brakes()` releases all (also done by `reset`).
    safe stop  `advance(events, stop_from=i)`: from substep i of the period on, every axis not
               braked ignores its commands and its amplifier holds the stop damping, recomputed
               every substep: τ_s = clip(−J ω_s v, ±tau_max) (`safe_stop_torque`, ω_s =
               stop_bandwidth rad/s); and at the start of each such substep an axis at rest,
               |v| < rest_velocity, or whose v changed sign since the previous substep (it went
               through rest within it), is braked. The stop's time-out is the caller's.
With no brake engaged and no stop, a period is integrated by exactly the same operations as
without these features (bit-identical results).

Physics: MuJoCo with timestep = physics_substep (≤ 0.5 ms, RK4), `substeps_per_tick` steps per
tick. Not safe to construct in the loop; `sample` and `step` are (they allocate small arrays).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from bus.model.arm import ROBOT_DESCRIPTION, TABLE1_J, arm_limits
from bus.model.config import SimConfig

# Noise source ids: each (source, joint) pair has its own random stream.
NOISE_ENCODER = 1
NOISE_VELOCITY = 2


def noise_stream(seed: int, source: int, joint: int) -> np.random.Generator:
    """The independent, seeded random stream of one noise source on one joint."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, source, joint])))


def mean_over_substeps(stretches: list[tuple[tuple[float, ...], int]], n: int) -> list[float]:
    """Each joint's torque averaged over a period's n substeps, N·m, from its stretches (the torques
    held, how many substeps each): Σ over the substeps in their order / n, float by float as a
    substep-by-substep sum makes it (Plant._advance_plain keeps them; tau_applied sums them)."""
    total = [0.0] * 6
    for held, length in stretches:
        for _ in range(length):
            total = [t + h for t, h in zip(total, held, strict=True)]
    return [t / n for t in total]


@dataclass
class PlantSample:
    """What the plant publishes at sample k (arrays of 6). v_meas is None without a sensor."""

    k: int
    time: float  # plant (simulation) time of the sample, s
    q: np.ndarray  # true angle, rad
    v: np.ndarray  # true velocity, rad/s
    counts: np.ndarray  # encoder counts (int64); zeros when quantization is off
    q_meas: np.ndarray  # encoder angle, rad
    v_meas: np.ndarray | None


class Plant:
    """MuJoCo simulation of the arm with encoders, current-controlled amplifiers and brakes."""

    def __init__(self, config: SimConfig, model_path: str | Path = ROBOT_DESCRIPTION):
        self.config = config
        self.model = mujoco.MjModel.from_xml_path(str(model_path))
        self.model.opt.timestep = config.physics_substep
        # no geom collides (contype 0): skip the collision pass (10 % of mj_step, bit for bit the same)
        self.model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
        self.data = mujoco.MjData(self.model)
        self.tau_max = arm_limits(model_path).tau_max
        self.tau_max_floats = self.tau_max.tolist()  # (clamp_one: a float, not a numpy scalar)
        self.resolution = 2 * math.pi / (1 << config.encoder_bits) if config.encoder_bits else 0.0
        self._tau_held = np.zeros(6)
        self._tau_applied = np.zeros(6)
        self._stretches: list[tuple[tuple[float, ...], int]] = []  # the plain path's, unsummed
        safety = config.safety
        self.J = TABLE1_J.copy()
        self.brake_capacity = np.asarray(safety.brake_torque, dtype=float)
        self._brake_k = self.J * safety.brake_bandwidth**2  # N·m/rad
        self._brake_c = 2.0 * self.J * safety.brake_bandwidth  # N·m·s/rad
        self._stop_c = self.J * safety.stop_bandwidth  # N·m·s/rad
        self._braked = np.zeros(6, dtype=bool)
        self.braked_axes = [False] * 6  # the same as Python bools (read on the tick path)
        self._q_lock = np.zeros(6)
        # joint index → first stuck sample k_s = ⌈t_s/T⌉ (the first k with k·T ≥ t_s)
        self._stuck_from = {
            int(j) - 1: math.ceil(t / config.period - 1e-9) for j, t in config.stuck_encoders.items()
        }
        self._v_stop: np.ndarray | None = None  # v at the last substep of a stop (sign changes)
        self._last_counts: np.ndarray | None = None
        self._last_q_meas: np.ndarray | None = None
        self.reset(np.zeros(6))

    def reset(self, q0: np.ndarray) -> None:
        """Put the arm at rest at q0 (rad), amplifiers at zero torque, brakes released, noise
        streams and stuck encoders restarted."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = q0
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        self.k = 0
        self._tau_held[:] = 0.0
        self._tau_applied[:] = 0.0
        self._stretches = []
        self._braked[:] = False
        self.braked_axes[:] = [False] * 6
        self._q_lock[:] = 0.0
        self.data.qfrc_applied[:] = 0.0
        self._last_counts = self._last_q_meas = None
        self._v_stop = None
        seed = self.config.noise_seed
        self._enc_rng = [noise_stream(seed, NOISE_ENCODER, j) for j in range(6)]
        self._vel_rng = [noise_stream(seed, NOISE_VELOCITY, j) for j in range(6)]

    def sample(self) -> PlantSample:
        """Read the sensors at the current tick (does not advance time).

        Call once per tick: the noise streams draw, and a stuck encoder repeats the reading of
        the previous call from its first stuck sample k_s on (SimConfig.stuck_encoders)."""
        q = self.data.qpos.copy()
        v = self.data.qvel.copy()
        c = self.config
        q_noisy = q
        if c.encoder_noise_std > 0:
            q_noisy = q + np.array([r.normal(0.0, c.encoder_noise_std) for r in self._enc_rng])
        if self.resolution:
            counts = np.rint(q_noisy / self.resolution).astype(np.int64)
            q_meas = counts * self.resolution
        else:
            counts = np.zeros(6, dtype=np.int64)
            q_meas = q_noisy.copy()
        if self._stuck_from:
            if self._last_counts is not None and self._last_q_meas is not None:
                for j, k_s in self._stuck_from.items():
                    if self.k >= k_s:
                        counts[j], q_meas[j] = self._last_counts[j], self._last_q_meas[j]
            self._last_counts, self._last_q_meas = counts.copy(), q_meas.copy()
        v_meas = None
        if c.velocity_sensor:
            v_meas = v + np.array([r.normal(0.0, c.velocity_noise_std) for r in self._vel_rng])
        return PlantSample(self.k, self.data.time, q, v, counts, q_meas, v_meas)

    def clamp(self, tau_cmd: np.ndarray) -> np.ndarray:
        """The amplifiers' limit: τ_amp = clip(τ_cmd, −tau_max, tau_max); non-finite → 0 N·m."""
        tau = np.where(np.isfinite(tau_cmd), tau_cmd, 0.0)
        return np.clip(tau, -self.tau_max, self.tau_max)

    def clamp_one(self, joint: int, tau: float) -> float:
        """One amplifier's limit: clip(τ, −tau_max[j], tau_max[j]); non-finite → 0 N·m."""
        lim = self.tau_max_floats[joint]
        return min(max(tau, -lim), lim) if math.isfinite(tau) else 0.0

    # -- brakes and the stop damping -------------------------------------------------------------

    def engage_brake(self, joint: int) -> None:
        """Engage axis `joint`'s (0-based) holding brake, locking it at its angle now (rad).

        From now on its amplifier is disabled (holds 0 N·m, ignores events) and every substep
        applies τ_b = clip(−J ω_b² (q − q_lock) − 2 J ω_b v, ±brake_torque_j). Engaging an
        engaged brake changes nothing (q_lock stays where it first locked)."""
        if self._braked[joint]:
            return
        self._braked[joint] = self.braked_axes[joint] = True
        self._q_lock[joint] = float(self.data.qpos[joint])
        self._tau_held[joint] = 0.0

    def release_brakes(self) -> None:
        """Release every brake; the amplifiers then hold 0 N·m until their next command."""
        self._braked[:] = False
        self.braked_axes[:] = [False] * 6
        self.data.qfrc_applied[:] = 0.0

    @property
    def braked(self) -> np.ndarray:
        """Which axes' brakes are engaged (bool array of 6, a copy)."""
        return self._braked.copy()

    def is_braked(self, joint: int) -> bool:
        """Whether axis `joint`'s (0-based) brake is engaged."""
        return self.braked_axes[joint]

    @property
    def q_lock(self) -> np.ndarray:
        """Each engaged brake's lock angle, rad (a copy; meaningless where not braked)."""
        return self._q_lock.copy()

    def brake_torque(self) -> np.ndarray:
        """The brakes' torque for the current state, N·m (0 where not braked):
        τ_b = clip(−J ω_b² (q − q_lock) − 2 J ω_b v, ±brake_torque)."""
        tau = -self._brake_k * (self.data.qpos - self._q_lock) - self._brake_c * self.data.qvel
        np.clip(tau, -self.brake_capacity, self.brake_capacity, out=tau)
        tau[~self._braked] = 0.0
        return tau

    def safe_stop_torque(self) -> np.ndarray:
        """The stop damping for the current velocity, N·m: τ_j = clip(−J_j ω_s v_j, ±tau_max_j)
        (J = Table 1, ω_s = safety.stop_bandwidth); for every axis, braked or not."""
        return np.clip(-self._stop_c * self.data.qvel, -self.tau_max, self.tau_max)

    # -- time ------------------------------------------------------------------------------------

    def step(self, tau_cmd: np.ndarray) -> np.ndarray:
        """Apply τ(k) after the compute delay, integrate one period, advance to tick k+1.

        The reference's path: every joint's command takes effect `delay_substeps` into the
        period. Returns the torque the amplifiers took (after the limit), N·m.
        """
        tau = self.clamp(np.asarray(tau_cmd, dtype=float))
        delay = self.config.delay_substeps
        self.advance([[(delay, float(tau[j]))] for j in range(6)])
        return tau

    def advance(self, events: list[list[tuple[int, float]]], stop_from: int | None = None) -> None:
        """Integrate one period with per-joint amplifier switching events, advance to tick k+1.

        events[j]: (substep index i, τ) pairs in time order: from substep i of this period on,
        joint j's amplifier holds τ (N·m, clamped here); before its first event a joint holds
        the torque it had at the end of the last period (zero-order hold). i ≥ substeps_per_tick
        is not allowed here (a later period's event belongs to that period's call).
        Braked axes ignore their events (motor 0 N·m) and get the brake torque every substep.
        stop_from: None, or the substep index from which the safe stop's damping replaces the
        events of every axis not braked: τ = clip(−J ω_s v, ±tau_max), recomputed each substep;
        from then on an axis is braked (engage_brake) at the start of the first substep where
        |v| < safety.rest_velocity or v has changed sign since the previous substep.
        """
        n = self.config.substeps_per_tick
        ctrl = self.data.ctrl
        held = self._tau_held
        if stop_from is None and True not in self.braked_axes:
            self._advance_plain(events, n)
            return
        pending = [list(e) for e in events]
        total = np.zeros(6)  # Σ over the period's substeps of motor + brake torque
        # a safe stop, or a braked axis: substep by substep
        braked = self._braked
        first_stop = n if stop_from is None else stop_from
        rest = self.config.safety.rest_velocity
        v = self.data.qvel
        for i in range(n):
            stopping = i >= first_stop
            if stopping:  # brake what is at rest or went through rest in the last substep
                v_before = v.copy() if self._v_stop is None else self._v_stop
                for axis in np.flatnonzero(~braked).tolist():
                    if abs(v[axis]) < rest or v[axis] * v_before[axis] < 0.0:
                        self.engage_brake(axis)
                self._v_stop = v.copy()
            for j in range(6):
                ev = pending[j]
                while ev and ev[0][0] <= i:
                    tau = ev.pop(0)[1]
                    if not (braked[j] or stopping):
                        held[j] = self.clamp_one(j, tau)
            if stopping:
                free = ~braked
                held[free] = self.safe_stop_torque()[free]
            held[braked] = 0.0
            ctrl[:] = held
            brake = self.brake_torque()
            self.data.qfrc_applied[:] = brake
            total += held
            total += brake
            mujoco.mj_step(self.model, self.data)
        self._tau_applied[:] = total / n
        self._stretches = []
        if stop_from is None:
            self._v_stop = None
        self.k += 1

    def _advance_plain(self, events: list[list[tuple[int, float]]], n: int) -> None:
        """advance() with no stop and no brake, in Python floats (nothing here may change the
        physics: bit-identical runs). The held torques change only at an event's substep, so
        each stretch between two of those is one mj_step call of that many substeps (nstep: the
        same steps, one call); τ_applied: its stretches kept, summed if read (mean_over_substeps)."""
        lims, isfinite = self.tau_max_floats, math.isfinite
        changes: dict[int, list[tuple[int, float]]] = {}  # substep → (joint, τ) in time order
        for j, ev in enumerate(events):
            for s, tau in ev:
                changes.setdefault(s, []).append((j, tau))
        held = self._tau_held.tolist()
        stretches = []
        ctrl, model, data, step = self.data.ctrl, self.model, self.data, mujoco.mj_step
        a = 0
        for b in [*sorted(s for s in changes if s < n), n] if changes else (n,):
            if b > a:  # the stretch [a, b) at the held torques
                ctrl[:] = held
                stretches.append((tuple(held), b - a))
                step(model, data, b - a)
                a = b
            if b < n:
                for j, tau in changes[b]:
                    lim = lims[j]
                    held[j] = min(max(tau, -lim), lim) if isfinite(tau) else 0.0  # (clamp_one)
        self._tau_held[:] = held
        self._stretches = stretches
        self._v_stop = None
        self.k += 1

    @property
    def tau_held(self) -> np.ndarray:
        """The torque each amplifier holds now, N·m (a copy)."""
        return self._tau_held.copy()

    @property
    def tau_applied(self) -> np.ndarray:
        """The mean over the last integrated period of each axis's motor + brake torque, N·m."""
        if self._stretches:  # the plain path's, summed now
            self._tau_applied[:] = mean_over_substeps(self._stretches, self.config.substeps_per_tick)
            self._stretches = []
        return self._tau_applied.copy()
