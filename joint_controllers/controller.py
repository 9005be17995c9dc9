"""One TMS-320 joint board's algorithm, without transport.

Each sample k (period T = config.period) the joint:

 1. reads its encoder angle q_meas (rad) and, with a tachometer, v_meas (rad/s);
 2. evaluates its segment table at trajectory time t = (k − settle_ticks)·T for the
    desired (q_d, v_d, a_d);
 3. updates its Kalman velocity estimator (joint_controllers.kalman) → (q̂, v̂); its
    jerk_psd is raised for the stiff joints (see `JointController.effective_kalman`);
 4. computes the commanded acceleration u of the scheme's law (eq. 2/3/4) with the MEASURED
    angle q_meas in the position error — the paper's "measured joint positions" — and the
    estimate v̂ in the velocity terms, using Table 1's k_p, k_v for the joint;
 5. computes τ_IJC = J·u (eq. 5, Table 1's J).

For IJC schemes the applied torque is τ_IJC; for CT/RCT the dynamics server computes τ from
every joint's u (and q, v̂) and the joint only clamps it, via `torque_command`, to its
amplifier limit τ_max (from the robot description).

The same object runs in its own process behind the bus and in-process in the reference
simulation; it does no I/O and keeps no history.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import NamedTuple

from bus.model.arm import N_JOINTS, TABLE1_J, TABLE1_KP, TABLE1_KV, arm_limits
from bus.model.config import KalmanConfig, Scheme, SimConfig
from bus.model.segments import SegmentTable
from joint_controllers.control_law import clamp_torque, commanded_acceleration, ijc_torque
from joint_controllers.kalman import VelocityEstimator, encoder_measurement_std, jerk_psd_for_bandwidth


class JointState(NamedTuple):
    """One joint's result of sample k.

    k: tick; t: trajectory time, s (negative while settling); q: measured encoder angle, rad;
    q_hat, v_hat: Kalman estimates, rad and rad/s; q_d, v_d, a_d: desired angle, velocity,
    acceleration (rad, rad/s, rad/s²); u: commanded acceleration, rad/s²; tau_ijc: J·u, N·m
    (unclamped; the applied torque for IJC schemes, after `torque_command`).
    """

    k: int
    t: float
    q: float
    q_hat: float
    v_hat: float
    q_d: float
    v_d: float
    a_d: float
    u: float
    tau_ijc: float


new_state = tuple.__new__  # JointState from a tuple of its fields, in order, without keywords


class JointController:
    """The control algorithm of joint `joint` (0-based) under `scheme`.

    Gains k_p, k_v and inertia J are Table 1's for this joint; tau_max is the amplifier limit
    from the robot description. `segments` is this joint's SegmentTable; q0 the initial
    angle (rad, at rest).

    Lifecycle: construct once (not in the loop: parses the robot description on first use,
    builds the filter); `reset(q0)` before a run; then every tick `update(...)` and, to obtain
    the torque for the amplifier, `torque_command(tau)`. reset, update and torque_command are
    safe in the loop (no I/O, constant work). `segments` may be replaced between runs by
    assigning `controller.segments`.
    """

    def __init__(self, joint: int, scheme: Scheme, config: SimConfig, segments: SegmentTable, q0: float):
        if not (0 <= joint < N_JOINTS):
            raise ValueError(f"joint index must be in 0..{N_JOINTS - 1}, not {joint}")
        if scheme.accel_law not in (1, 2, 3):
            raise ValueError(f"scheme {scheme.name}: accel_law must be 1, 2 or 3")
        self.joint = joint
        self.scheme = scheme
        self.config = config
        self.segments = segments
        self.kp = float(TABLE1_KP[joint])
        self.kv = float(TABLE1_KV[joint])
        self.J = float(TABLE1_J[joint])
        self.tau_max = float(arm_limits().tau_max[joint])
        self.estimator = VelocityEstimator(
            period=config.period,
            kalman=self.effective_kalman(config, self.kv),
            encoder_bits=config.encoder_bits,
            velocity_sensor=config.velocity_sensor,
            velocity_noise_std=config.velocity_noise_std,
            q0=q0,
        )
        self.last: JointState | None = None
        self.q_hold = float(q0)  # the warm start's position hold, rad
        # what `update` reads each tick, kept here (config and scheme are not replaced)
        self._settle_ticks, self._period = config.settle_ticks, config.period
        self._accel_law = scheme.accel_law

    @staticmethod
    def effective_kalman(config: SimConfig, kv: float) -> KalmanConfig:
        """The KalmanConfig this joint's estimator uses: config.kalman, with jerk_psd raised
        (never lowered) so the filter bandwidth ω₀ = (jerk_psd/(σ_q²·T))^(1/6) is at least
        min_bandwidth_factor·k_v. With the defaults (jerk_psd 10, factor 3, 16 bits, 2 ms):
        joints 1–3 keep 10; joint 4 gets ≈ 1.6e3, joint 5 ≈ 1.2e2, joint 6 ≈ 2.0e3.

        Why: the velocity loop closes at about k_v rad/s; an estimator not clearly faster adds
        enough phase lag to make the wrist joints (k_v ≈ 110 1/s) oscillate (at jerk_psd 10
        the 0.1 rad u1 step of joint 6 overshoots ~90 %, joint 4 ~25 %). At ω₀ = 2·k_v the
        overshoot is ≤ 0.1 % on every joint; 3 leaves margin.
        """
        kal = config.kalman
        if kal.min_bandwidth_factor <= 0:
            return kal
        sigma = encoder_measurement_std(kal, config.encoder_bits)
        needed = jerk_psd_for_bandwidth(kal.min_bandwidth_factor * kv, sigma, config.period)
        return replace(kal, jerk_psd=needed) if needed > kal.jerk_psd else kal

    def reset(self, q0: float) -> None:
        """Restart the estimator at rest at q0 (rad) and forget the last state. Loop-safe."""
        self.estimator.reset(q0)
        self.last = None

    def update(self, k: int, q_meas: float, v_meas: float | None = None) -> JointState:
        """Process sample k with encoder angle q_meas (rad) and optional tachometer v_meas
        (rad/s; used only when config.velocity_sensor). Returns the JointState. Loop-safe.
        A non-finite q_meas (the sample was lost) runs the filter's prediction alone and
        controls on its predicted angle q̂ (reported as the state's q).

        Call once per tick, in tick order: each call advances the filter by one period.

        In the loop every call finds its caches cold (a joint's process sleeps between
        messages), and there each call it makes and each attribute it reads costs: t is
        config.tick_time(k) = (k − settle_ticks)·T on the two numbers kept at construction, τ_IJC
        = J·u (`ijc_torque`) inline, the state built as a tuple (a NamedTuple's keywords cost ~10
        µs cold).
        """
        t = (k - self._settle_ticks) * self._period  # config.tick_time(k)
        q_d, v_d, a_d = self.segments.evaluate(t)
        q_hat, v_hat = self.estimator.update(q_meas, v_meas)
        if not math.isfinite(q_meas):  # no reading this tick (lost or corrupt): the filter's prediction
            q_meas = q_hat
        u = commanded_acceleration(self._accel_law, self.kp, self.kv, q_d, v_d, a_d, q_meas, v_hat)
        # JointState(k, t, q, q_hat, v_hat, q_d, v_d, a_d, u, tau_ijc = J·u)
        state = new_state(JointState, (k, t, q_meas, q_hat, v_hat, q_d, v_d, a_d, u, self.J * u))
        self.last = state
        return state

    def hold(self, q_meas: float, v_meas: float | None = None) -> JointState:
        """A position hold at q(0) for the realtime warm start (before the trajectory's tick 0):
        the filter steps as in update, the law runs with q_d = q(0), v_d = a_d = 0,
        u = k_p (q(0) − q) − k_v v̂ for the u3 law (the scheme's own law, in general). Returns
        the JointState (k = −1, t = NaN); `last` is left as it was. Loop-safe."""
        q_hat, v_hat = self.estimator.update(q_meas, v_meas)
        if not math.isfinite(q_meas):
            q_meas = q_hat
        u = commanded_acceleration(
            self.scheme.accel_law, self.kp, self.kv, self.q_hold, 0.0, 0.0, q_meas, v_hat
        )
        return JointState(
            k=-1,
            t=math.nan,
            q=q_meas,
            q_hat=q_hat,
            v_hat=v_hat,
            q_d=self.q_hold,
            v_d=0.0,
            a_d=0.0,
            u=u,
            tau_ijc=ijc_torque(self.J, u),
        )

    def torque_command(self, tau: float) -> tuple[float, bool]:
        """Clamp a torque (N·m) to this joint's amplifier limit: (τ_clamped, saturated).
        NaN/inf → (0.0, True). For IJC pass `state.tau_ijc`; for CT/RCT the dynamics
        server's τ. Loop-safe."""
        return clamp_torque(tau, self.tau_max)
