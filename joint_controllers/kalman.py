"""One joint's velocity estimator: a Kalman filter on the encoder angle (filterpy).

The DD Arm II measures joint angles with 16-bit encoders; its velocity is not measured, so
each joint board estimates it. This is that estimator, for ONE joint, with no randomness.

Model (constant acceleration driven by white-noise jerk), state x = [q, v, a]:
q in rad, v in rad/s, a in rad/s², sampled every T s:

    x[k+1] = F x[k] + w[k],     F = [[1, T, T²/2],
                                     [0, 1, T   ],
                                     [0, 0, 1   ]]

    w[k] ~ N(0, Q),  Q = jerk_psd · [[T⁵/20, T⁴/8, T³/6],
                                     [T⁴/8,  T³/3, T²/2],
                                     [T³/6,  T²/2, T   ]]

Q is the *continuous* white-noise-jerk model discretised exactly over one period
(`filterpy.common.Q_continuous_white_noise(dim=3, dt=T, spectral_density=jerk_psd)`), so
`jerk_psd` is a spectral density in (rad/s³)²/Hz and its meaning does not change with T.

Measurement, the encoder angle (and, with a velocity sensor, the tachometer velocity):

    z = H x + n,   H = [[1, 0, 0]]              R = [[σ_q²]]                (encoder only)
                   H = [[1, 0, 0], [0, 1, 0]]   R = diag(σ_q², σ_v²)        (with a tachometer)

σ_q = KalmanConfig.encoder_std, or by default the quantisation noise of the encoder,
Δ/√12 with Δ = 2π/2^bits rad (9.59e-5 rad and σ_q = 2.77e-5 rad at 16 bits), or 1e-7 rad
when bits = 0 (no quantisation); σ_v = velocity_noise_std, rad/s.

Each sample k runs predict (x⁻ = F x, P⁻ = F P Fᵀ + Q) then update with z[k], and returns the
posterior (q̂, v̂): the estimate *at the instant the sample was taken*, not a one-step-ahead
prediction.

Tuning rationale (jerk_psd). The one free parameter trades lag against quantisation noise:
the filter acts like a third-order low-pass of bandwidth ω₀ ≈ (jerk_psd / (σ_q²·T))^(1/6)
(`filter_bandwidth`), with a velocity lag error ∝ jerk/ω₀² and a noise that grows with ω₀.
It was tuned open-loop on a synthetic signal like the paper's T1 blends for joint 2
(T = 2 ms, 16-bit rounding encoder): 0.25 s at rest, then v rising 0 → 2 rad/s along a
smoothstep 3s² − 2s³ over 0.5 s (peak acceleration 6 rad/s², peak jerk 48 rad/s³), then
0.5 s at 2 rad/s; q is the exact integral from q(0) = 0.1234 rad, then quantised. RMS error
against the true velocity at the sample instants, the first 50 ms excluded, over a
logarithmic sweep jerk_psd = 1 … 1e6 (4 points per decade):

    jerk_psd, (rad/s³)²/Hz       1       3.16    10      31.6    100     1e3     2e4 (old placeholder)
    Kalman RMS, rad/s            0.0038  0.0028  0.0024  0.0026  0.0032  0.0059  0.0125
    backward difference RMS      0.0185 (max 0.049)

The minimum is at jerk_psd = 10 (KF RMS 0.00238 rad/s, max 0.0090 rad/s, against
0.0185 rad/s for (q[k] − q[k−1])/T: 7.8× smaller), flat within 10 % from about 4 to 30; the
same sweep at T = 1 ms also has its minimum at 10 (0.00217 against 0.0328 rad/s). So
KalmanConfig.jerk_psd defaults to 10 (ω₀ ≈ 137 rad/s at 16 bits, 2 ms). The tests
re-measure both figures. On a constant-velocity ramp the estimate is unbiased (mean error
~1e-5 rad/s after 0.2 s); what is left, ~2e-3 rad/s RMS, is the 16-bit quantisation.

That bandwidth is ample for joint 2 (k_v = 15.2 1/s) but too slow for the stiff wrist joints
(k_v ≈ 110 1/s): the JointController therefore raises jerk_psd per joint so that
ω₀ ≥ KalmanConfig.min_bandwidth_factor · k_v (`jerk_psd_for_bandwidth`); this estimator
itself uses the jerk_psd it is given.
"""

from __future__ import annotations

import math
from array import array

import numpy as np
from filterpy.common import Q_continuous_white_noise
from filterpy.kalman import KalmanFilter

from bus.model.config import KalmanConfig

#: Measurement noise used without quantisation (encoder_bits = 0), rad.
UNQUANTIZED_ENCODER_STD = 1e-7


#: the relative change of the gain K between two samples below which it has converged
STEADY_RTOL = 1e-12


def _inverse(S: np.ndarray) -> np.ndarray:
    """S⁻¹ for the filter's update: 1/s for a 1×1 S (the encoder alone; bit-identical to
    numpy.linalg.inv there, at a tenth of its cost), numpy.linalg.inv otherwise."""
    return np.reciprocal(S) if S.shape == (1, 1) else np.linalg.inv(S)


def quantization_std(encoder_bits: int) -> float:
    """Standard deviation of an encoder's rounding error, Δ/√12 with Δ = 2π/2^bits (rad)."""
    if encoder_bits <= 0:
        return UNQUANTIZED_ENCODER_STD
    return (2.0 * math.pi / 2**encoder_bits) / math.sqrt(12.0)


def encoder_measurement_std(kalman: KalmanConfig, encoder_bits: int) -> float:
    """σ_q the filter uses, rad: kalman.encoder_std, or `quantization_std(encoder_bits)`."""
    return float(kalman.encoder_std) if kalman.encoder_std is not None else quantization_std(encoder_bits)


def filter_bandwidth(jerk_psd: float, encoder_std: float, period: float) -> float:
    """Approximate bandwidth of the estimator, rad/s: ω₀ = (jerk_psd / (σ_q²·T))^(1/6)
    (the steady-state filter of a triple integrator with measurement-noise density σ_q²·T)."""
    return (jerk_psd / (encoder_std**2 * period)) ** (1.0 / 6.0)


def jerk_psd_for_bandwidth(omega: float, encoder_std: float, period: float) -> float:
    """The jerk_psd whose `filter_bandwidth` is omega (rad/s): ω⁶·σ_q²·T, (rad/s³)²/Hz."""
    return omega**6 * encoder_std**2 * period


class VelocityEstimator:
    """Kalman velocity estimator of one joint (see the module docstring for the model).

    period: sampling period T, s. kalman: jerk_psd and encoder_std. encoder_bits: resolution
    used for the default encoder noise. velocity_sensor: also fuse a measured velocity with
    noise velocity_noise_std (rad/s). q0: initial angle, rad (at rest).

    `reset` and `update` are safe to call in the control loop (no I/O, constant work).
    """

    def __init__(
        self,
        period: float,
        kalman: KalmanConfig,
        encoder_bits: int,
        velocity_sensor: bool,
        velocity_noise_std: float,
        q0: float,
    ):
        if period <= 0:
            raise ValueError("period must be > 0")
        if not (kalman.jerk_psd > 0 and math.isfinite(kalman.jerk_psd)):
            raise ValueError("jerk_psd must be a finite value > 0")
        self.period = float(period)
        self.velocity_sensor = bool(velocity_sensor)
        self.jerk_psd = float(kalman.jerk_psd)
        self.encoder_std = encoder_measurement_std(kalman, encoder_bits)
        if not self.encoder_std > 0:
            raise ValueError("encoder_std must be > 0")
        self.velocity_noise_std = float(velocity_noise_std)
        if self.velocity_sensor and not self.velocity_noise_std > 0:
            raise ValueError("velocity_noise_std must be > 0 with a velocity sensor")

        T = self.period
        dim_z = 2 if self.velocity_sensor else 1
        kf = KalmanFilter(dim_x=3, dim_z=dim_z)
        kf.F = np.array([[1.0, T, 0.5 * T * T], [0.0, 1.0, T], [0.0, 0.0, 1.0]])
        kf.Q = Q_continuous_white_noise(dim=3, dt=T, spectral_density=kalman.jerk_psd)
        # Position-only measurement, used always without a tachometer and, with one, for a
        # sample whose velocity reading is missing.
        self._H_q = np.array([[1.0, 0.0, 0.0]])
        self._R_q = np.array([[self.encoder_std**2]])
        if self.velocity_sensor:
            kf.H = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
            kf.R = np.diag([self.encoder_std**2, self.velocity_noise_std**2])
        else:
            kf.H = self._H_q.copy()
            kf.R = self._R_q.copy()
        kf.inv = _inverse  # filterpy's hook for S⁻¹
        self._F01, self._F02 = float(kf.F[0, 1]), float(kf.F[0, 2])  # F's T and T²/2 (the steady step)
        self._kf = kf
        self._z1 = np.zeros((1, 1))
        self._z2 = np.zeros((2, 1))
        # Initial covariance: the joint starts at rest at a known angle. Small but not zero,
        # so the filter still accepts a start that is moving a little.
        self._P0 = np.diag([self.encoder_std**2, 1e-4, 1e-2])
        self.reset(q0)

    @property
    def filter(self) -> KalmanFilter:
        """The underlying filterpy KalmanFilter (read-only use: x, P, K; while `steady` its x is
        the one the steady state began from: the estimate is `state`)."""
        return self._kf

    def reset(self, q0: float) -> None:
        """Restart at rest at angle q0 (rad): x = [q0, 0, 0], P = small. Safe in the loop."""
        self._kf.x = np.array([[float(q0)], [0.0], [0.0]])
        self._kf.P = self._P0.copy()
        self._K_prev: np.ndarray | None = None
        self._x: array[float] | None = None  # x = [q, v, a] (doubles) while steady, else None
        self._gain: tuple[float, float, float] = (0.0, 0.0, 0.0)  # the converged K, while steady

    @property
    def steady(self) -> bool:
        """The gain has converged (encoder only): updates take filterpy's steady-state path."""
        return self._x is not None

    def steady_step(self) -> tuple[array[float], tuple[float, float, float], float, float] | None:
        """While `steady`: (x, K, T, T²/2) of the steady step (`update`), x = [q̂, v̂, â] the
        estimator's own array (a compiled step updates it in place: joint_controllers.tick_path);
        None otherwise."""
        if self._x is None:
            return None
        return self._x, self._gain, self._F01, self._F02

    @property
    def state(self) -> tuple[float, float, float]:
        """Current estimate (q̂ rad, v̂ rad/s, â rad/s²)."""
        if self._x is not None:
            q, v, a = self._x
            return q, v, a
        x = self._kf.x
        return float(x[0, 0]), float(x[1, 0]), float(x[2, 0])

    def update(self, q_meas: float, v_meas: float | None = None) -> tuple[float, float]:
        """Take sample k: predict one period, then fuse q_meas (rad) and, with a velocity
        sensor, v_meas (rad/s; None = no reading this sample). Returns (q̂, v̂) at sample k.

        A non-finite measurement is skipped (predict only) so a bad reading cannot poison
        the state. Safe in the loop.

        The model is time-invariant, so without a velocity sensor the gain K converges (in ~100
        samples at 2 ms): once it changes by less than STEADY_RTOL (relative) from one sample
        to the next, the filter keeps K and P and takes the steady-state predict and update of
        filterpy's `predict_steadystate` / `update_steadystate` (x⁻ = F x, x = x⁻ + K (z − H x⁻),
        H = [1 0 0]) on the three state floats, in place: q⁻ = q + T v + T²/2 a, v⁻ = v + T a,
        y = z − q⁻, x = x⁻ + K y — the same products and sums as filterpy's on the 3×1 x, to the
        last bits (a test holds them within 1e-12 rad, rad/s), without numpy and without a call:
        in the loop each wake-up of a joint finds its caches cold, and numpy's calls cost ~5×
        their warm time there (bench/joint_tick.py). A skipped measurement (P grows) returns it
        to filterpy's full update until K has converged again.
        """
        x = self._x
        if x is not None:
            if math.isfinite(q_meas):
                q, v, a = x
                T, half_T2 = self._F01, self._F02
                q_prior = q + T * v + half_T2 * a
                v_prior = v + T * a
                y = q_meas - q_prior
                K0, K1, K2 = self._gain
                x[0] = q_hat = q_prior + K0 * y
                x[1] = v_hat = v_prior + K1 * y
                x[2] = a + K2 * y
                return q_hat, v_hat
            self._leave_steady()
        kf = self._kf
        kf.predict()
        if not math.isfinite(q_meas):
            kf.update(None)
            self._K_prev = None
        elif self.velocity_sensor and v_meas is not None and math.isfinite(v_meas):
            self._z2[0, 0] = q_meas
            self._z2[1, 0] = v_meas
            kf.update(self._z2)
        else:
            self._z1[0, 0] = q_meas
            kf.update(self._z1, R=self._R_q, H=self._H_q)
            if not self.velocity_sensor:
                self._check_steady(kf.K)
        x = kf.x
        return float(x[0, 0]), float(x[1, 0])

    def _enter_steady(self) -> None:
        """K has converged: keep x and K as floats and take the steady step (`update`) from now on."""
        kf = self._kf
        self._gain = (float(kf.K[0, 0]), float(kf.K[1, 0]), float(kf.K[2, 0]))
        self._x = array("d", (float(kf.x[0, 0]), float(kf.x[1, 0]), float(kf.x[2, 0])))

    def _leave_steady(self) -> None:
        """Back to filterpy's full filter (a skipped measurement): x as it stands; P is the
        converged P that the steady state kept."""
        assert self._x is not None
        self._kf.x = np.array([[self._x[0]], [self._x[1]], [self._x[2]]])
        self._x, self._K_prev = None, None

    def _check_steady(self, K: np.ndarray) -> None:
        prev = self._K_prev
        if prev is not None and np.max(np.abs(K - prev)) <= STEADY_RTOL * np.max(np.abs(K)):
            self._enter_steady()
        self._K_prev = K.copy()
