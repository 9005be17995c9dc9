"""One joint board's algorithm: control laws, Kalman velocity estimator, JointController."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from bus.model.arm import TABLE1_J, TABLE1_KP, TABLE1_KV, arm_limits
from bus.model.config import KalmanConfig, Scheme, SimConfig
from bus.model.segments import Segment, SegmentTable
from joint_controllers.control_law import clamp_torque, commanded_acceleration, ijc_torque
from joint_controllers.controller import JointController, JointState
from joint_controllers.kalman import VelocityEstimator, filter_bandwidth, quantization_std

T = 0.002
BITS = 16
DELTA = 2 * math.pi / 2**BITS


def quantize(q, bits=BITS):
    if bits == 0:
        return q
    d = 2 * math.pi / 2**bits
    return np.round(np.asarray(q) / d) * d


def smooth_step_signal(period=T, q0=0.1234, vmax=2.0, rest=0.25, blend=0.5, hold=0.5):
    """t, true q, true v, quantised q: rest, v 0 → vmax along 3s² − 2s³ over `blend`, hold."""
    n = int(round((rest + blend + hold) / period)) + 1
    t = np.arange(n) * period
    x = np.clip((t - rest) / blend, 0.0, 1.0)
    v = vmax * (3 * x**2 - 2 * x**3)
    q = q0 + vmax * blend * (x**3 - 0.5 * x**4) + vmax * np.maximum(t - rest - blend, 0.0)
    return t, q, v, quantize(q)


def run_estimator(qm, period=T, kalman=None, bits=BITS):
    est = VelocityEstimator(period, kalman or KalmanConfig(), bits, False, 0.01, float(qm[0]))
    return np.array([est.update(float(z))[1] for z in qm])


def rms(x):
    return float(np.sqrt(np.mean(np.square(x))))


def quintic(q0, q1, duration):
    d = q1 - q0
    return (q0, 0.0, 0.0, 10 * d / duration**3, -15 * d / duration**4, 6 * d / duration**5)


# ---------------------------------------------------------------- control laws


def test_laws_match_equations():
    kp, kv, q_d, v_d, a_d, q, v = 58.0, 15.2, 0.5, 1.2, -3.0, 0.45, 0.9
    u1 = kp * (q_d - q) - kv * v
    u2 = kp * (q_d - q) + kv * (v_d - v)
    assert commanded_acceleration(1, kp, kv, q_d, v_d, a_d, q, v) == pytest.approx(58 * 0.05 - 15.2 * 0.9)
    assert commanded_acceleration(1, kp, kv, q_d, v_d, a_d, q, v) == pytest.approx(u1)
    assert commanded_acceleration(2, kp, kv, q_d, v_d, a_d, q, v) == pytest.approx(u2)
    assert commanded_acceleration(2, kp, kv, q_d, v_d, a_d, q, v) == pytest.approx(58 * 0.05 + 15.2 * 0.3)
    assert commanded_acceleration(3, kp, kv, q_d, v_d, a_d, q, v) == pytest.approx(u2 - 3.0)


def test_u1_ignores_feedforward_and_u2_ignores_acceleration():
    args = (40.0, 12.6, 0.1, 0.0, 0.0, -0.2, 0.3)
    base1 = commanded_acceleration(1, *args)
    base2 = commanded_acceleration(2, *args)
    for v_d, a_d in ((5.0, 0.0), (0.0, 7.0), (-2.0, -9.0)):
        changed = (40.0, 12.6, 0.1, v_d, a_d, -0.2, 0.3)
        assert commanded_acceleration(1, *changed) == base1
        if v_d == 0.0:
            assert commanded_acceleration(2, *changed) == base2


def test_bad_accel_law_raises():
    with pytest.raises(ValueError):
        commanded_acceleration(4, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def test_ijc_torque_is_J_u():
    assert ijc_torque(2.0, 3.5) == 7.0
    assert ijc_torque(TABLE1_J[5], -100.0) == pytest.approx(-0.03)


def test_clamp_torque_limits_and_non_finite():
    assert clamp_torque(5.0, 10.0) == (5.0, False)
    assert clamp_torque(-10.0, 10.0) == (-10.0, False)
    assert clamp_torque(10.0, 10.0) == (10.0, False)
    assert clamp_torque(12.0, 10.0) == (10.0, True)
    assert clamp_torque(-12.0, 10.0) == (-10.0, True)
    for bad in (math.nan, math.inf, -math.inf):
        tau, saturated = clamp_torque(bad, 10.0)
        assert tau == 0.0 and saturated
        assert math.isfinite(tau)


# ---------------------------------------------------------------- Kalman estimator


@pytest.mark.parametrize("v_true", [1.0, -1.3, 0.5])
def test_kf_ramp_converges_16bit(v_true):
    t = np.arange(int(0.5 / T) + 1) * T
    q = 0.3 + v_true * t
    v_hat = run_estimator(quantize(q))
    err = v_hat[t >= 0.2] - v_true
    # Converged and unbiased: the mean error is far below 1e-3 rad/s ...
    assert abs(err.mean()) < 1e-3
    # ... and what is left is the 16-bit quantisation (backward differencing: ~0.02 rad/s RMS).
    assert rms(err) < 3e-3
    assert np.abs(err).max() < 1e-2


def test_kf_steady_state_path_matches_the_full_update_and_a_skipped_sample_leaves_it():
    """Once the gain has converged the estimator takes filterpy's steady-state predict/update:
    the same estimates as the full filter (to 1e-12 relative of the gain, i.e. ≪ 1e-9 rad/s),
    until a non-finite reading (P grows) sends it back to the full update."""
    rng = np.random.default_rng(3)
    q = quantize(0.3 + np.cumsum(rng.normal(0.0, 1e-3, 2000)))
    kalman = KalmanConfig()
    fast = VelocityEstimator(T, kalman, 16, False, 0.0, q[0])
    full = VelocityEstimator(T, kalman, 16, False, 0.0, q[0])
    full._check_steady = lambda K: None  # the reference: the full update on every sample
    steady_from = None
    for k, qk in enumerate(q):
        if k == 1000:
            qk = math.nan
        a, b = fast.update(qk), full.update(qk)
        assert abs(a[0] - b[0]) < 1e-12 and abs(a[1] - b[1]) < 1e-9, k
        if fast.steady and steady_from is None:
            steady_from = k
        if k == 1000:
            assert not fast.steady  # skipped: back to the full update
    assert steady_from is not None and steady_from < 500 and fast.steady


def test_kf_steady_step_on_floats_is_filterpys_steady_state_predict_and_update():
    """The steady state's float step (VelocityEstimator.update once steady) against filterpy's own
    predict_steadystate / update_steadystate on the same converged filter: the same estimates
    to 1e-12 rad and rad/s over 5000 samples (the last bits of a sum may differ)."""
    import copy

    rng = np.random.default_rng(5)
    q = quantize(0.3 + np.cumsum(rng.normal(0.0, 1e-3, 5500)))
    est = VelocityEstimator(T, KalmanConfig(), 16, False, 0.0, q[0])
    k = 0
    while not est.steady:
        est.update(q[k])
        k += 1
    kf = copy.deepcopy(est.filter)  # filterpy's filter at the instant the steady state began
    for qk in q[k : k + 5000]:
        q_hat, v_hat = est.update(qk)
        kf.predict_steadystate()
        kf.update_steadystate(np.array([[qk]]))
        assert abs(q_hat - kf.x[0, 0]) <= 1e-12 and abs(v_hat - kf.x[1, 0]) <= 1e-12
    assert est.state == pytest.approx((kf.x[0, 0], kf.x[1, 0], kf.x[2, 0]), abs=1e-9)


def test_kf_ramp_converges_unquantized():
    t = np.arange(int(0.5 / T) + 1) * T
    q = 0.3 + 1.0 * t
    v_hat = run_estimator(q, bits=0)
    assert np.abs(v_hat[t >= 0.2] - 1.0).max() < 1e-3


@pytest.mark.parametrize("period", [0.002, 0.001])
def test_kf_beats_backward_difference_on_smooth_step(period):
    t, _, v, qm = smooth_step_signal(period)
    v_hat = run_estimator(qm, period=period)
    v_bd = np.diff(qm) / period
    keep = t >= 0.05
    kf_rms = rms((v_hat - v)[keep])
    bd_rms = rms((v_bd - v[1:])[keep[1:]])
    # Measured (documented in joint_controllers/kalman.py): 0.0024 vs 0.0185 rad/s at 2 ms.
    assert kf_rms < 3e-3
    assert kf_rms < 0.25 * bd_rms


def test_default_jerk_psd_is_the_tuned_optimum():
    _, _, v, qm = smooth_step_signal()
    psd = KalmanConfig().jerk_psd
    errs = {
        scale: rms((run_estimator(qm, kalman=KalmanConfig(jerk_psd=psd * scale)) - v)[25:])
        for scale in (0.1, 1.0, 10.0)
    }
    assert errs[1.0] < errs[0.1] and errs[1.0] < errs[10.0]


def test_kf_is_deterministic_and_reset_restarts():
    _, _, _, qm = smooth_step_signal()
    a = run_estimator(qm[:300])
    b = run_estimator(qm[:300])
    assert np.array_equal(a, b)
    est = VelocityEstimator(T, KalmanConfig(), BITS, False, 0.01, float(qm[0]))
    first = [est.update(float(z)) for z in qm[:300]]
    est.reset(float(qm[0]))
    assert est.state == (float(qm[0]), 0.0, 0.0)
    again = [est.update(float(z)) for z in qm[:300]]
    assert first == again


def test_kf_default_measurement_noise():
    assert quantization_std(16) == pytest.approx(DELTA / math.sqrt(12))
    assert quantization_std(0) == 1e-7
    est = VelocityEstimator(T, KalmanConfig(encoder_std=1e-4), BITS, False, 0.01, 0.0)
    assert est.encoder_std == 1e-4
    assert filter_bandwidth(10.0, quantization_std(16), T) == pytest.approx(137, rel=0.02)


def test_kf_holds_still_and_skips_non_finite():
    est = VelocityEstimator(T, KalmanConfig(), BITS, False, 0.01, 0.5)
    for _ in range(100):
        q_hat, v_hat = est.update(0.5)
    assert q_hat == pytest.approx(0.5, abs=1e-12) and abs(v_hat) < 1e-12
    q_hat, v_hat = est.update(math.nan)
    assert math.isfinite(q_hat) and math.isfinite(v_hat)
    assert q_hat == pytest.approx(0.5, abs=1e-12)


def test_kf_fuses_velocity_sensor():
    t, q, v, qm = smooth_step_signal()
    est = VelocityEstimator(T, KalmanConfig(), BITS, True, 1e-3, float(qm[0]))
    assert est.filter.dim_z == 2
    v_hat = np.array([est.update(float(z), float(vt))[1] for z, vt in zip(qm, v, strict=True)])
    keep = t >= 0.05
    # An accurate tachometer (1e-3 rad/s) makes the estimate better than encoder-only.
    assert rms((v_hat - v)[keep]) < 0.5 * rms((run_estimator(qm) - v)[keep])
    # A missing reading falls back to the encoder-only update.
    q_hat, v_hat1 = est.update(float(qm[-1]) + 2.0 * T, None)
    assert math.isfinite(q_hat) and abs(v_hat1 - 2.0) < 0.05


# ---------------------------------------------------------------- JointController


def hold_table(joint, q):
    return SegmentTable([Segment(joint, 0.0, 1.0, (q, 0.0, 0.0, 0.0, 0.0, 0.0))])


def test_controller_uses_table1_and_limits():
    cfg = SimConfig()
    for j in range(6):
        jc = JointController(j, Scheme.parse("IJC2"), cfg, hold_table(j, 0.0), 0.0)
        assert (jc.kp, jc.kv, jc.J) == (TABLE1_KP[j], TABLE1_KV[j], TABLE1_J[j])
        lim = arm_limits().tau_max[j]
        assert jc.torque_command(2 * lim) == (lim, True)
        assert jc.torque_command(-0.5 * lim) == (-0.5 * lim, False)
        assert jc.torque_command(math.nan) == (0.0, True)
    with pytest.raises(ValueError):
        JointController(6, Scheme.parse("IJC2"), cfg, hold_table(0, 0.0), 0.0)


def test_controller_raises_jerk_psd_only_for_stiff_joints():
    cfg = SimConfig()
    base = cfg.kalman.jerk_psd
    for j in range(6):
        jc = JointController(j, Scheme.parse("CT3"), cfg, hold_table(j, 0.0), 0.0)
        est = jc.estimator
        assert est.jerk_psd >= base
        assert filter_bandwidth(est.jerk_psd, est.encoder_std, T) >= 3.0 * TABLE1_KV[j] * (1 - 1e-9)
        if j < 3:
            assert est.jerk_psd == base
    off = dataclasses.replace(cfg, kalman=KalmanConfig(min_bandwidth_factor=0.0))
    jc = JointController(5, Scheme.parse("CT3"), off, hold_table(5, 0.0), 0.0)
    assert jc.estimator.jerk_psd == base


def test_controller_evaluates_segments_at_tick_times():
    cfg = SimConfig(settle_time=0.5)
    seg = SegmentTable([Segment(1, 0.0, 1.0, quintic(0.2, 0.7, 1.0))])
    jc = JointController(1, Scheme.parse("IJC3"), cfg, seg, 0.2)
    ks = [0, 1, 249, 250, 251, 400, 500, 749, 750, 900]
    for k in range(max(ks) + 1):
        q_meas = 0.2 + 1e-3 * math.sin(0.01 * k)
        state = jc.update(k, q_meas)
        assert isinstance(state, JointState)
        if k in ks:
            t = (k - cfg.settle_ticks) * cfg.period
            assert state.k == k
            assert state.t == pytest.approx(t, abs=1e-12)
            assert (state.q_d, state.v_d, state.a_d) == seg.evaluate(state.t)
            # The MEASURED angle in the position error, the estimate in the velocity terms.
            assert state.q == q_meas
            u = TABLE1_KP[1] * (state.q_d - q_meas) + TABLE1_KV[1] * (state.v_d - state.v_hat) + state.a_d
            assert state.u == pytest.approx(u, rel=1e-12, abs=1e-12)
            assert state.tau_ijc == pytest.approx(TABLE1_J[1] * state.u, rel=1e-12)
    assert jc.last is state
    jc.reset(0.2)
    assert jc.last is None and jc.estimator.state == (0.2, 0.0, 0.0)


def test_controller_position_error_uses_measurement_not_estimate():
    cfg = SimConfig(settle_time=0.0)
    jc = JointController(1, Scheme.parse("IJC1"), cfg, hold_table(1, 0.0), 0.0)
    state = jc.update(0, 0.01)  # a jump the filter only partly believes
    assert state.q_hat != state.q
    assert state.u == pytest.approx(TABLE1_KP[1] * (0.0 - 0.01) - TABLE1_KV[1] * state.v_hat)


def simulate(joint, scheme, segments, q0, ticks, config, bits=BITS):
    """Joint j alone as its identified plant 1/(J s²): torque held over each period (ZOH),
    integrated exactly; the encoder rounds to `bits`. Returns states and true angles."""
    jc = JointController(joint, Scheme.parse(scheme), config, segments, q0)
    J = float(TABLE1_J[joint])
    T_ = config.period
    q, v = q0, 0.0
    states, qs = [], []
    for k in range(ticks):
        state = jc.update(k, float(quantize(q, bits)))
        tau, _ = jc.torque_command(state.tau_ijc)
        a = tau / J
        q += v * T_ + 0.5 * a * T_ * T_
        v += a * T_
        states.append(state)
        qs.append(q)
    return states, np.array(qs)


def test_closed_loop_ijc3_tracks_smooth_move():
    cfg = SimConfig()
    assert TABLE1_J[1] == 2.0
    seg = SegmentTable([Segment(1, 0.0, 1.0, quintic(0.2, 0.7, 1.0))])
    ticks = cfg.settle_ticks + int(1.5 / cfg.period)
    errors = {}
    for scheme in ("IJC1", "IJC2", "IJC3"):
        states, _ = simulate(1, scheme, seg, 0.2, ticks, cfg)
        t = np.array([s.t for s in states])
        e = np.array([s.q_d - s.q for s in states])
        errors[scheme] = np.abs(e[(t >= 0) & (t < 1.0)]).max()
        if scheme == "IJC3":
            assert np.abs(e[t >= 1.25]).max() < 1e-3
            assert errors[scheme] < 1e-3
    # Feedforward helps (the paper's point about u2 and u3).
    assert errors["IJC3"] < errors["IJC2"] < errors["IJC1"]


@pytest.mark.parametrize("period", [0.002, 0.001])
@pytest.mark.parametrize("joint", range(6))
def test_closed_loop_u1_step_is_critically_damped(joint, period):
    """The paper's §4.1 test: a 0.1 rad step, u1, Table 1 gains, other joints locked."""
    cfg = SimConfig(period=period, settle_time=0.0)
    seg = hold_table(joint, 0.1)
    states, q = simulate(joint, "IJC1", seg, 0.0, int(2.5 / period), cfg)
    assert q.max() < 0.1 * 1.02  # no overshoot beyond 2 %
    assert abs(q[-1] - 0.1) < 1e-3
    # Critically damped with ω = √kp: 90 % in about 3.9/ω.
    k90 = int(np.argmax(q >= 0.09))
    assert q[k90] >= 0.09 and k90 * period < 1.5 * 3.9 / math.sqrt(TABLE1_KP[joint])
    assert all(math.isfinite(s.u) for s in states)


def test_segment_table_evaluates_each_segment_as_segment_at_whatever_the_order_of_the_times():
    """The kept piece (SegmentTable.evaluate) never changes a value: at any t, in any order, it is
    the segment's own Segment.at(t − t_start) to the bit, and at rest outside the segments."""
    segs = [
        Segment(2, 0.0, 0.4, quintic(0.1, 0.5, 0.4)),
        Segment(2, 0.4, 0.3, (0.5, 0.0, 0.0, 0.0, 0.0, 0.0)),
        Segment(2, 0.7, 0.5, quintic(0.5, -0.2, 0.5)),
    ]
    table = SegmentTable(segs)
    rng = np.random.default_rng(3)
    times = np.concatenate([np.arange(-0.1, 1.4, 0.002), rng.uniform(-0.2, 1.5, 500), [0.4, 0.7, 1.2, 0.0]])
    for t in times.tolist() + times[::-1].tolist():
        if t < 0.0:
            want = (0.1, 0.0, 0.0)
        elif t >= 1.2:
            want = (segs[-1].at(0.5)[0], 0.0, 0.0)
        else:
            seg = segs[0] if t < 0.4 else segs[1] if t < 0.7 else segs[2]
            want = seg.at(t - seg.t_start)
        assert table.evaluate(t) == want, t
