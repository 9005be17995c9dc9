"""Can the arm's amplifiers produce the torque a trajectory needs? Inverse dynamics along it.

With the nominal model (the robot description `bus.model.arm.ROBOT_DESCRIPTION`, loaded by
Pinocchio's MJCF parser), the torque that makes the arm follow (q_d, v_d, a_d) exactly is

    τ = M(q) a + C(q, v) v + g(q)        N·m

(Pinocchio's `rnea`), where M is the joint-space inertia matrix (kg·m²), C(q, v) v the
Coriolis and centrifugal torques and g(q) the gravity torque (the torque that holds the arm
still against gravity). Compared with the amplifier limits |τ_j| ≤ tau_max_j of
`bus.model.arm.arm_limits()`.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from bus.model.arm import ROBOT_DESCRIPTION, arm_limits
from supervisor.trajectory import Trajectory, sample


@lru_cache(maxsize=1)
def _model():
    import pinocchio

    model = pinocchio.buildModelFromMJCF(str(ROBOT_DESCRIPTION))
    return pinocchio, model, model.createData()


def required_torques(traj: Trajectory, period: float = 0.002) -> tuple[np.ndarray, np.ndarray]:
    """Inverse-dynamics torques along `traj`, sampled every `period` s.

    Returns (t, tau): t (k,) = 0, period, 2·period, … up to traj.t_end (s); tau (k, 6) in N·m,
    tau = M(q_d) a_d + C(q_d, v_d) v_d + g(q_d) with the nominal model.
    """
    if not period > 0:
        raise ValueError(f"period must be > 0 s, got {period}")
    n = int(np.floor(traj.t_end / period + 1e-9)) + 1
    t = np.arange(n) * period
    q, v, a = sample(traj, t)
    pin, model, data = _model()
    tau = np.empty_like(q)
    for k in range(n):
        tau[k] = pin.rnea(model, data, q[k], v[k], a[k])
    return t, tau


def saturation_report(traj: Trajectory, period: float = 0.002, margin: float = 1.0) -> list[str]:
    """One line per joint whose peak |τ| (N·m) along `traj` exceeds margin · tau_max.

    Each line names the joint (1..6), the peak torque and its time, and the limit. An empty
    list means the trajectory is feasible within that margin (margin < 1 demands headroom).
    """
    t, tau = required_torques(traj, period)
    tau_max = arm_limits().tau_max
    lines = []
    for j in range(tau.shape[1]):
        k = int(np.argmax(np.abs(tau[:, j])))
        peak = tau[k, j]
        limit = margin * tau_max[j]
        if abs(peak) > limit:
            lines.append(
                f"joint {j + 1}: peak torque {peak:+.3f} N·m at t = {t[k]:.3f} s exceeds "
                f"{limit:.3f} N·m ({margin:g} × limit {tau_max[j]:g} N·m)"
            )
    return lines
