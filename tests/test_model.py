"""The robot description against the paper, and MuJoCo (plant) against Pinocchio (dynamics server)."""

import mujoco
import numpy as np
import pytest

from bus.model.arm import ROBOT_DESCRIPTION, TABLE1_J, arm_limits
from bus.model.config import SimConfig
from dynamics_server.model import InverseDynamics
from plant_sim.plant import Plant


def mujoco_terms(q, v):
    """(M, bias = C(q,v)v + g(q)) from MuJoCo for the true model."""
    m = mujoco.MjModel.from_xml_path(str(ROBOT_DESCRIPTION))
    d = mujoco.MjData(m)
    d.qpos[:], d.qvel[:] = q, v
    mujoco.mj_forward(m, d)
    M = np.zeros((6, 6))
    mujoco.mj_fullM(m, d, M)
    return M, d.qfrc_bias.copy()


def test_mass_matrix_diagonal_at_home_within_10_percent_of_table1():
    M = InverseDynamics(mismatch=0.0).mass_matrix(np.zeros(6))
    rel = np.abs(np.diag(M) - TABLE1_J) / TABLE1_J
    assert rel.max() <= 0.10, rel


def test_mujoco_and_pinocchio_agree_at_random_states():
    dyn = InverseDynamics(mismatch=0.0)
    lim = arm_limits()
    rng = np.random.default_rng(7)
    for _ in range(20):
        q = rng.uniform(lim.q_min, lim.q_max)
        v = rng.uniform(-3, 3, 6)
        M_mj, bias_mj = mujoco_terms(q, v)
        np.testing.assert_allclose(dyn.mass_matrix(q), M_mj, atol=1e-12)
        tau, inertial, velocity, gravity = dyn.compute("CT", q, v, np.zeros(6))
        np.testing.assert_allclose(velocity + gravity, bias_mj, atol=1e-12)
        a = rng.uniform(-5, 5, 6)
        tau, inertial, _, _ = dyn.compute("CT", q, v, a)
        np.testing.assert_allclose(tau, M_mj @ a + bias_mj, atol=1e-11)


def test_only_joint2_moving_joint2_velocity_torque_zero_joint3_not():
    dyn = InverseDynamics(mismatch=0.0)
    for q2 in (0.0, 0.7, 1.5):
        q = np.array([0.0, q2, 0, 0, 0, 0])
        v = np.array([0.0, 2.0, 0, 0, 0, 0])
        _, _, velocity, gravity = dyn.compute("CT", q, v, np.zeros(6))
        assert abs(velocity[1]) < 1e-12
        assert abs(velocity[2]) > abs(gravity[2]) > 1e-2  # Figure 20: centrifugal dominates gravity
        assert abs(gravity[0]) < 1e-12 and abs(gravity[1]) < 1e-12  # joints 1, 2 vertical axes
    # joint 1 feels the inertial coupling M12 a2
    _, inertial, _, _ = dyn.compute("CT", np.zeros(6), np.zeros(6), np.array([0, 6.0, 0, 0, 0, 0]))
    assert abs(inertial[0]) > 1.0


def test_rct_drops_exactly_the_velocity_terms():
    dyn = InverseDynamics(mismatch=0.1, mismatch_seed=3)
    q, v, u = np.full(6, 0.3), np.full(6, 1.0), np.full(6, 2.0)
    ct = dyn.compute("CT", q, v, u)
    rct = dyn.compute("RCT", q, v, u)
    np.testing.assert_allclose(rct[0], ct[0] - ct[2], atol=1e-12)
    assert not rct[2].any()
    with pytest.raises(ValueError):
        dyn.compute("IJC", q, v, u)


def test_mismatch_is_seeded_bounded_and_off_switch_is_exact():
    exact = InverseDynamics(mismatch=0.0)
    a, b = InverseDynamics(0.1, 5), InverseDynamics(0.1, 5)
    c = InverseDynamics(0.1, 6)
    q = np.full(6, 0.2)
    np.testing.assert_array_equal(a.mass_matrix(q), b.mass_matrix(q))
    assert not np.allclose(a.mass_matrix(q), c.mass_matrix(q))
    errors = [e for link in a.mismatch_record()["links"] for e in (link["mass_error"], link["inertia_error"])]
    assert max(abs(e) for e in errors) <= 0.1 and max(abs(e) for e in errors) > 0.01
    M_mj, _ = mujoco_terms(q, np.zeros(6))
    np.testing.assert_allclose(exact.mass_matrix(q), M_mj, atol=1e-12)


def test_plant_quantizes_encoders_at_16_bits_and_clamps_torque():
    plant = Plant(SimConfig())
    q0 = np.array([0.1, -0.2, 0.3, 1e-5, 0.0, 2.0])
    plant.reset(q0)
    s = plant.sample()
    step = 2 * np.pi / 65536
    np.testing.assert_allclose(s.q_meas, np.rint(q0 / step) * step)
    assert np.abs(s.q_meas - q0).max() <= step / 2 + 1e-15
    applied = plant.step(np.array([1e6, -1e6, np.nan, 0, 0, np.inf]))
    lim = arm_limits().tau_max
    np.testing.assert_array_equal(applied, [lim[0], -lim[1], 0, 0, 0, 0])


def test_plant_zero_order_hold_and_compute_delay():
    """With a delay of d substeps, τ(k−1) acts for d substeps, then τ(k): compare with a manual run."""
    cfg = SimConfig(compute_delay=0.001, encoder_bits=0)
    plant = Plant(cfg)
    plant.reset(np.zeros(6))
    plant.step(np.array([10.0, 0, 0, 0, 0, 0]))
    plant.step(np.array([-10.0, 0, 0, 0, 0, 0]))
    m = mujoco.MjModel.from_xml_path(str(ROBOT_DESCRIPTION))
    m.opt.timestep = cfg.physics_substep
    d = mujoco.MjData(m)
    for torque in (0, 0, 10, 10, 10, 10, -10, -10):
        d.ctrl[:] = [torque, 0, 0, 0, 0, 0]
        mujoco.mj_step(m, d)
    np.testing.assert_array_equal(plant.data.qpos, d.qpos)


def test_plant_velocity_sensor_noise_is_seeded_per_stream():
    cfg = SimConfig(velocity_sensor=True, velocity_noise_std=0.01, noise_seed=4)
    p1, p2 = Plant(cfg), Plant(cfg)
    p1.reset(np.zeros(6))
    p2.reset(np.zeros(6))
    assert np.array_equal(p1.sample().v_meas, p2.sample().v_meas)
    other = Plant(SimConfig(velocity_sensor=True, velocity_noise_std=0.01, noise_seed=5))
    other.reset(np.zeros(6))
    assert not np.array_equal(p1.sample().v_meas, other.sample().v_meas)
