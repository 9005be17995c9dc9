"""One joint's control law (Khosla & Kanade 1987, §2): pure functions on scalars.

Commanded acceleration u (rad/s²) from the gains kp (1/s²), kv (1/s), the desired angle,
velocity and acceleration q_d (rad), v_d (rad/s), a_d (rad/s²), and the measured angle q (rad)
and (estimated) velocity v (rad/s):

    u1 = kp(q_d − q) − kv·v                    (eq. 2: PD, no feedforward)
    u2 = kp(q_d − q) + kv(v_d − v)             (eq. 3: + velocity feedforward)
    u3 = kp(q_d − q) + kv(v_d − v) + a_d       (eq. 4: + acceleration feedforward)

Independent joint control torque (eq. 5), with J the joint's constant inertia of Table 1
(kg·m²):

    τ = J·u                                    N·m

and the amplifier limit |τ| ≤ τ_max. All functions allocate nothing and are safe in the loop.
"""

from __future__ import annotations

import math


def commanded_acceleration(
    accel_law: int, kp: float, kv: float, q_d: float, v_d: float, a_d: float, q: float, v: float
) -> float:
    """u (rad/s²) by eq. 2, 3 or 4 (accel_law = 1, 2 or 3); see the module docstring.

    u1 uses neither v_d nor a_d; u2 does not use a_d.
    """
    e = q_d - q
    if accel_law == 1:
        return kp * e - kv * v
    if accel_law == 2:
        return kp * e + kv * (v_d - v)
    if accel_law == 3:
        return kp * e + kv * (v_d - v) + a_d
    raise ValueError(f"accel_law must be 1, 2 or 3, not {accel_law!r}")


def ijc_torque(J: float, u: float) -> float:
    """Independent-joint-control torque τ = J·u (eq. 5), N·m."""
    return J * u


def clamp_torque(tau: float, tau_max: float) -> tuple[float, bool]:
    """Clamp τ to [−tau_max, tau_max] N·m. Returns (τ_clamped, saturated).

    saturated is True when τ was outside the limit. A non-finite τ (NaN, ±inf) becomes 0.0
    with saturated = True: never send NaN to an amplifier.
    """
    if not math.isfinite(tau):
        return 0.0, True
    if tau > tau_max:
        return float(tau_max), True
    if tau < -tau_max:
        return -float(tau_max), True
    return float(tau), False
