"""The in-process reference against the paper's claims (issue: the reference experiment)."""

import numpy as np
import pytest

from bus.model.arm import TABLE1_KP, TABLE1_KV
from bus.model.config import Scheme, SimConfig
from deploy.reference import run_scheme
from dynamics_server.model import InverseDynamics
from supervisor.evaluation import tracking_accuracy
from supervisor.trajectory import load_trajectory

T1 = load_trajectory("T1")


def accuracy(scheme: str, config: SimConfig, dynamics=None) -> dict:
    return tracking_accuracy(run_scheme(T1, Scheme.parse(scheme), config, dynamics))


def test_ct3_exact_model_ideal_sensors_tracks_within_1e_3_rad():
    """Exact model, no noise, no quantization, Kalman estimate in the loop: only sampling is left."""
    acc = accuracy("CT3", SimConfig(mismatch=0.0, encoder_bits=0))
    assert max(acc["max_pos_error"]) < 1e-3, acc["max_pos_error"]
    assert acc["saturation_counts"] == [0] * 6


@pytest.mark.parametrize("seed", range(10))
def test_ct3_beats_rct3_and_ijc3_on_joints_1_and_3(seed):
    """Default realistic configuration (±10 % mismatch, 16-bit encoders, 2 ms sampling)."""
    config = SimConfig(mismatch_seed=seed)
    dynamics = InverseDynamics(config.mismatch, config.mismatch_seed)
    ct3 = accuracy("CT3", config, dynamics)
    for other in ("RCT3", "IJC3"):
        acc = accuracy(other, config, dynamics)
        for j in (0, 2):
            assert ct3["max_pos_error"][j] < acc["max_pos_error"][j], (other, j)
            assert ct3["max_vel_error"][j] < acc["max_vel_error"][j], (other, j)


def test_u1_schemes_lag_the_most_with_a_ramp_lag_near_kv_v_over_kp():
    config = SimConfig()
    dynamics = InverseDynamics(config.mismatch, config.mismatch_seed)
    pos2 = {
        s: accuracy(s, config, dynamics)["max_pos_error"][1]
        for s in ("IJC1", "IJC2", "IJC3", "CT1", "CT3", "RCT1", "RCT3")
    }
    assert pos2["IJC1"] > pos2["IJC2"] > pos2["IJC3"]
    for law in ("CT", "RCT", "IJC"):
        assert pos2[f"{law}1"] > pos2[f"{law}3"]
    ramp_lag = TABLE1_KV[1] * 2.0 / TABLE1_KP[1]  # u1 at cruise 2 rad/s: Kp e = Kv v
    for s in ("IJC1", "CT1", "RCT1"):
        assert 0.8 * ramp_lag < pos2[s] < 1.2 * ramp_lag, (s, pos2[s], ramp_lag)


def test_settling_period_is_not_scored_and_starts_at_rest():
    run = run_scheme(T1, Scheme.parse("IJC3"), SimConfig())
    assert run.t[0] == pytest.approx(-SimConfig().settle_time)
    assert not run["v"][0].any()
    assert run.scored.sum() == len(run.t) - SimConfig().settle_ticks


def test_reference_is_deterministic():
    a = run_scheme(T1, Scheme.parse("CT3"), SimConfig(velocity_sensor=True))
    b = run_scheme(T1, Scheme.parse("CT3"), SimConfig(velocity_sensor=True))
    for name in a.series:
        np.testing.assert_array_equal(a[name], b[name])


def test_runs_at_1ms_period():
    acc = accuracy("CT3", SimConfig(period=0.001))
    assert max(acc["max_pos_error"]) < 5e-3
