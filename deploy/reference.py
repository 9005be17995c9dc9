"""The in-process reference: every role's code wired together in one process, no bus.

One tick k (period T), the same order as the distributed runtime:

    plant ──sample k (encoder counts, optional velocity sensor)──▶ joint j
    joint j: Kalman update → v̂_j ; u_j = eq. (2|3|4) at t_k ; IJC: τ_j = J_j u_j
    CT/RCT:  dynamics server: τ = M̃(q)u + C̃(q,v)v + g̃(q)  |  M̃(q)u + g̃(q)   (q = encoder angles)
    joint j: clamp τ_j to its limit ──▶ plant amplifier, applied `compute_delay` after sample k

This run is the oracle every distributed run is checked against; it shares every line of
control and physics code with them (joint_controllers, dynamics_server, plant_sim).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from bus.can.frames import Quantizer
from bus.model.config import Scheme, SimConfig
from bus.model.segments import SegmentTable
from dynamics_server.model import InverseDynamics
from joint_controllers.controller import JointController
from plant_sim.plant import Plant
from supervisor.evaluation import SERIES, SchemeRun
from supervisor.trajectory import Trajectory

ProgressFn = Callable[[int, int], None]


def run_scheme(
    trajectory: Trajectory,
    scheme: Scheme,
    config: SimConfig,
    dynamics: InverseDynamics | None = None,
    progress: ProgressFn | None = None,
    quantizer: Quantizer | None = None,
    fallbacks: np.ndarray | None = None,
) -> SchemeRun:
    """Simulate `scheme` on `trajectory` in one process and record every tick.

    The arm starts at rest at the trajectory's first point and settles there under the scheme's
    own controller for config.settle_time before t = 0. `dynamics` may be shared between schemes
    (it holds no state between ticks); by default it is built from the config's mismatch.
    quantizer: what CAN links do to the numbers (bus.can.frames.Quantizer, e.g. for_links of a
    run's links): segments, joint states, torques and commands pass through the DBC's encode →
    decode where a CAN run sends them, so a lockstep CAN run can be compared to this one.
    fallbacks: (n, 6), non-zero where joint j applied its declared fallback τ_j = J_j u_j at
    tick k instead of the dynamics server's τ_j(k) (a distributed run's "fallback" series): the
    deadline misses of a run with link faults, replayed, so that run can be compared too.
    """
    q0 = trajectory.q_start
    plant = Plant(config)
    plant.reset(q0)
    tables = trajectory.tables()
    if quantizer is not None:
        tables = [SegmentTable(quantizer.segments(table.segments)) for table in tables]
    joints = [JointController(j, scheme, config, tables[j], float(q0[j])) for j in range(6)]
    if scheme.uses_dynamics_server and dynamics is None:
        dynamics = InverseDynamics(config.mismatch, config.mismatch_seed)
    n = config.tick_count(trajectory.t_end)
    rec = {name: np.zeros((n, 6)) for name in SERIES}
    q_meas, v_hat, u = np.zeros(6), np.zeros(6), np.zeros(6)
    q_sent, v_sent, u_sent = np.zeros(6), np.zeros(6), np.zeros(6)
    tau_applied, tau_ijc = np.zeros(6), np.zeros(6)
    for k in range(n):
        sample = plant.sample()
        for j, joint in enumerate(joints):
            v_sensor = None if sample.v_meas is None else float(sample.v_meas[j])
            st = joint.update(k, float(sample.q_meas[j]), v_sensor)
            q_meas[j], v_hat[j], u[j] = st.q, st.v_hat, st.u
            if quantizer is not None:
                q_sent[j], v_sent[j], u_sent[j] = quantizer.state(j, k, st.q, st.v_hat, st.u)
            rec["q_d"][k, j], rec["v_d"][k, j], rec["a_d"][k, j] = st.q_d, st.v_d, st.a_d
            rec["tau_inertial"][k, j] = tau_ijc[j] = st.tau_ijc
        if scheme.uses_dynamics_server:
            assert dynamics is not None
            if quantizer is None:
                tau_cmd, inertial, velocity, gravity = dynamics.compute(scheme.torque_law, q_meas, v_hat, u)
            else:
                tau_cmd, inertial, velocity, gravity = dynamics.compute(
                    scheme.torque_law, q_sent, v_sent, u_sent
                )
                tau_cmd = quantizer.torque(k, tau_cmd)
            rec["tau_inertial"][k] = inertial
            rec["tau_velocity"][k] = velocity
            rec["tau_gravity"][k] = gravity
            if fallbacks is not None and fallbacks[k].any():
                missed = fallbacks[k] != 0
                tau_cmd = np.where(missed, tau_ijc, tau_cmd)
                rec["fallback"][k] = missed
        else:
            tau_cmd = rec["tau_inertial"][k].copy()
        for j, joint in enumerate(joints):
            tau_applied[j], saturated = joint.torque_command(float(tau_cmd[j]))
            if quantizer is not None:
                tau_applied[j] = quantizer.command(j, k, float(tau_applied[j]))
            rec["saturated"][k, j] = 1.0 if saturated else 0.0
        rec["q"][k], rec["v"][k] = sample.q, sample.v
        rec["q_meas"][k], rec["v_hat"][k], rec["u"][k] = q_meas, v_hat, u
        rec["tau"][k] = plant.step(tau_applied)
        if progress is not None:
            progress(k + 1, n)
    ks = np.arange(n)
    t = np.array([config.tick_time(int(k)) for k in ks])
    return SchemeRun(scheme.name, trajectory.name, ks, t, rec)
