"""The dynamics server's arm model: inverse dynamics with Pinocchio on estimated parameters.

Governing equation (paper eq. 1, Pinocchio's conventions):

    τ = M(q) a + C(q, v) v + g(q)

with q, v, a the joint angles (rad), velocities (rad/s) and accelerations (rad/s²) and τ in N·m.
Sign of g: g(q) is the torque that *holds the arm against gravity* (Pinocchio's
`computeGeneralizedGravity`; Drake's τ_g has the opposite sign), so τ = g(q) keeps the arm still.

Control torques from the commanded acceleration u (rad/s²), with estimated terms M̃, C̃, g̃:

    CT  (eq. 6):  τ = M̃(q) u + C̃(q,v) v + g̃(q)
    RCT (eq. 7):  τ = M̃(q) u + g̃(q)

Each result carries its split into inertial M̃u, velocity-dependent C̃v and gravity g̃ parts.

Estimated model: the same robot description, with each link's mass and rotational inertia
(about its centre of mass) scaled by (1 + e), e ~ U(−mismatch, +mismatch) drawn from
`mismatch_seed` (the paper's identified parameters were within ~10 %). mismatch = 0 gives the
exact model. The errors are in `mismatch_record()` for the run's outputs.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pinocchio as pin

from bus.model.arm import ROBOT_DESCRIPTION


class InverseDynamics:
    """Inverse dynamics of the estimated arm model. Construct once; `compute` is loop-safe."""

    def __init__(
        self, mismatch: float = 0.0, mismatch_seed: int = 0, model_path: str | Path = ROBOT_DESCRIPTION
    ):
        self.model = pin.buildModelFromMJCF(str(model_path))
        if self.model.nv != 6:
            raise ValueError(f"{model_path}: expected a 6-DOF arm, got nv={self.model.nv}")
        self.mismatch = mismatch
        self.mismatch_seed = mismatch_seed
        rng = np.random.default_rng(mismatch_seed)
        self._errors: list[dict[str, Any]] = []
        for i in range(1, self.model.njoints):
            inertia = self.model.inertias[i]
            e_mass, e_inertia = rng.uniform(-mismatch, mismatch, size=2) if mismatch > 0 else (0.0, 0.0)
            self.model.inertias[i] = pin.Inertia(
                inertia.mass * (1.0 + e_mass), inertia.lever.copy(), inertia.inertia * (1.0 + e_inertia)
            )
            self._errors.append(
                {
                    "body_of": self.model.names[i],
                    "mass_error": float(e_mass),
                    "inertia_error": float(e_inertia),
                }
            )
        self.data = self.model.createData()
        self._zero = np.zeros(self.model.nv)

    def mismatch_record(self) -> dict[str, Any]:
        """The estimated model's parameter errors, for the run's provenance."""
        return {"mismatch": self.mismatch, "mismatch_seed": self.mismatch_seed, "links": self._errors}

    def compute(
        self, torque_law: str, q: np.ndarray, v: np.ndarray, u: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Torque for `torque_law` "CT" or "RCT" at (q, v) with commanded acceleration u.

        Returns (τ, inertial M̃u, velocity C̃v, gravity g̃), each a new (6,) array in N·m;
        for RCT the velocity part is zero and τ = M̃u + g̃.
        """
        tau = self.torque(torque_law, q, v, u).copy()
        return (tau, *self.parts(torque_law, q, v, tau))

    def torque(self, torque_law: str, q: np.ndarray, v: np.ndarray, u: np.ndarray) -> np.ndarray:
        """τ alone ((6,), N·m), one pass of Pinocchio's RNEA: CT τ = M̃u + C̃v + g̃, RCT τ = M̃u + g̃
        (the velocity set to zero). What a tick waits for; `parts` after. The array is the
        model's own (Pinocchio's data.tau, no copy on the tick): valid until the next call here."""
        if torque_law == "CT":
            return pin.rnea(self.model, self.data, q, v, u)
        if torque_law == "RCT":
            return pin.rnea(self.model, self.data, q, self._zero, u)
        raise ValueError(f"the dynamics server computes CT or RCT torques, not {torque_law!r}")

    def torque_of(self, torque_law: str) -> Callable[[np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
        """`torque` for one law, bound: f(q, v, u) → τ, the same RNEA pass and array, without
        the law's lookup on each call (the dynamics server's tick binds it at configure)."""
        model, data, zero = self.model, self.data, self._zero
        if torque_law == "CT":
            return functools.partial(pin.rnea, model, data)
        if torque_law == "RCT":
            return lambda q, v, u: pin.rnea(model, data, q, zero, u)
        raise ValueError(f"the dynamics server computes CT or RCT torques, not {torque_law!r}")

    def parts(
        self, torque_law: str, q: np.ndarray, v: np.ndarray, tau: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The parts of `torque`'s τ at (q, v) for telemetry: (inertial M̃u = τ − C̃v − g̃, velocity
        C̃v, gravity g̃), each a new (6,) array in N·m (RCT: velocity zero, inertial τ − g̃)."""
        m, d = self.model, self.data
        gravity = pin.computeGeneralizedGravity(m, d, q).copy()
        if torque_law == "RCT":
            return tau - gravity, self._zero.copy(), gravity
        nle = pin.nonLinearEffects(m, d, q, v)  # C̃v + g̃ (pinocchio's data.nle)
        return tau - nle, nle - gravity, gravity

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M̃(q), symmetric (6, 6), kg·m²."""
        M = pin.crba(self.model, self.data, q)
        return np.triu(M) + np.triu(M, 1).T
