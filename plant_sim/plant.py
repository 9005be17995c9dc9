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

Physics: MuJoCo with timestep = physics_substep (≤ 0.5 ms, RK4), `substeps_per_tick` steps per
tick. Not safe to construct in the loop; `sample` and `step` are (they allocate small arrays).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from bus.arm import ROBOT_DESCRIPTION, arm_limits
from bus.config import SimConfig

# Noise source ids: each (source, joint) pair has its own random stream.
NOISE_ENCODER = 1
NOISE_VELOCITY = 2


def noise_stream(seed: int, source: int, joint: int) -> np.random.Generator:
    """The independent, seeded random stream of one noise source on one joint."""
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([seed, source, joint])))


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
    """MuJoCo simulation of the arm with encoders and current-controlled amplifiers."""

    def __init__(self, config: SimConfig, model_path: str | Path = ROBOT_DESCRIPTION):
        self.config = config
        self.model = mujoco.MjModel.from_xml_path(str(model_path))
        self.model.opt.timestep = config.physics_substep
        self.data = mujoco.MjData(self.model)
        self.tau_max = arm_limits(model_path).tau_max
        self.resolution = 2 * math.pi / (1 << config.encoder_bits) if config.encoder_bits else 0.0
        self.k = 0
        self._tau_held = np.zeros(6)
        self.reset(np.zeros(6))

    def reset(self, q0: np.ndarray) -> None:
        """Put the arm at rest at q0 (rad), amplifiers at zero torque, noise streams restarted."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = q0
        self.data.qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.data)
        self.k = 0
        self._tau_held[:] = 0.0
        seed = self.config.noise_seed
        self._enc_rng = [noise_stream(seed, NOISE_ENCODER, j) for j in range(6)]
        self._vel_rng = [noise_stream(seed, NOISE_VELOCITY, j) for j in range(6)]

    def sample(self) -> PlantSample:
        """Read the sensors at the current tick (does not advance time)."""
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
        lim = float(self.tau_max[joint])
        return min(max(tau, -lim), lim) if math.isfinite(tau) else 0.0

    def step(self, tau_cmd: np.ndarray) -> np.ndarray:
        """Apply τ(k) after the compute delay, integrate one period, advance to tick k+1.

        The reference's path: every joint's command takes effect `delay_substeps` into the
        period. Returns the torque the amplifiers took (after the limit), N·m.
        """
        tau = self.clamp(np.asarray(tau_cmd, dtype=float))
        delay = self.config.delay_substeps
        self.advance([[(delay, float(tau[j]))] for j in range(6)])
        return tau

    def advance(self, events: list[list[tuple[int, float]]]) -> None:
        """Integrate one period with per-joint amplifier switching events, advance to tick k+1.

        events[j]: (substep index i, τ) pairs in time order: from substep i of this period on,
        joint j's amplifier holds τ (N·m, clamped here); before its first event a joint holds
        the torque it had at the end of the last period (zero-order hold). i ≥ substeps_per_tick
        is not allowed here (a later period's event belongs to that period's call).
        """
        n = self.config.substeps_per_tick
        ctrl = self.data.ctrl
        held = self._tau_held
        pending = [list(e) for e in events]
        for i in range(n):
            for j in range(6):
                ev = pending[j]
                while ev and ev[0][0] <= i:
                    tau = ev.pop(0)[1]
                    held[j] = self.clamp_one(j, tau)
            ctrl[:] = held
            mujoco.mj_step(self.model, self.data)
        self.k += 1

    @property
    def tau_held(self) -> np.ndarray:
        """The torque each amplifier holds now, N·m (a copy)."""
        return self._tau_held.copy()
