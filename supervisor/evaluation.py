"""Dynamic tracking accuracy (Khosla & Kanade 1987, §5.1) and the run record it is computed on.

Dynamic tracking accuracy is the maximum position and velocity tracking error along the
trajectory, per joint:

    max_pos_error_j = max_k |q_d,j(t_k) − q_j(t_k)|      rad
    max_vel_error_j = max_k |v_d,j(t_k) − v_j(t_k)|      rad/s

over every scored sample t_k ≥ 0 (the settling period before t = 0 is not scored), against the
plant's true state q, v, and also against the joint's estimate (encoder angle, Kalman velocity).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any

import numpy as np

#: Table 2 of the paper: maximum tracking errors on T1 for joints 1-3.
#: scheme -> (max position error rad, max velocity error rad/s) per joint 1..3.
PAPER_TABLE2: dict[str, dict[str, tuple[float, float, float]]] = {
    "CT3": {"pos": (0.022, 0.023, 0.008), "vel": (0.07, 0.16, 0.005)},
    "RCT3": {"pos": (0.034, 0.04, 0.015), "vel": (0.13, 0.26, 0.019)},
    "IJC3": {"pos": (0.036, 0.032, 0.018), "vel": (0.18, 0.165, 0.09)},
}

#: The per-tick series of a run, each an (n_ticks, 6) float64 array (tick_count and time apart).
SERIES = (
    "q",
    "v",  # plant's true joint angle (rad) and velocity (rad/s) at sample k
    "q_meas",
    "v_hat",  # encoder angle (rad) and Kalman velocity estimate (rad/s)
    "q_d",
    "v_d",
    "a_d",  # desired angle, velocity, acceleration
    "u",  # commanded acceleration, rad/s²
    "tau",  # torque applied to the amplifier (after the limit), N·m
    "tau_inertial",  # M̃(q)u   (IJC: J u)
    "tau_velocity",  # C̃(q,v)v (RCT, IJC: 0)
    "tau_gravity",  # g̃(q)    (IJC: 0)
    "saturated",  # 1.0 where the commanded torque hit the limit, else 0.0
    "fallback",  # 1.0 where the joint applied its declared fallback J u (no τ(k) by its deadline)
)


@dataclass
class SchemeRun:
    """The record of one scheme on one trajectory: per-tick series, including settling.

    k: (n,) tick index; t: (n,) trajectory time s (negative while settling);
    series: name -> (n, 6) array, names as in SERIES.
    """

    scheme: str
    trajectory: str
    k: np.ndarray
    t: np.ndarray
    series: dict[str, np.ndarray]
    extra: dict[str, Any] = field(default_factory=dict)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.series[name]

    @property
    def scored(self) -> np.ndarray:
        """Boolean mask of the scored samples (t ≥ 0)."""
        return self.t >= -1e-12


def tracking_accuracy(run: SchemeRun) -> dict[str, Any]:
    """Max |errors| per joint over the scored samples, and per-joint saturation counts."""
    s = run.scored
    if not s.any():  # a run stopped before scoring began: nothing to score
        nan = [float("nan")] * 6
        return {
            "scheme": run.scheme,
            "trajectory": run.trajectory,
            "max_pos_error": nan,
            "max_vel_error": nan,
            "max_pos_error_vs_estimate": nan,
            "max_vel_error_vs_estimate": nan,
            "saturation_counts": np.nansum(run["saturated"], axis=0).astype(int).tolist(),
            "missing_estimates": 0,
            "scored_ticks": 0,
        }
    # The joints' own estimates can be missing in a realtime run (a sample lost or late), and a
    # run ended by a safe stop has no samples after it: skip those.
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN: stopped before scoring began
        pos = np.nanmax(np.abs(run["q_d"][s] - run["q"][s]), axis=0)
        vel = np.nanmax(np.abs(run["v_d"][s] - run["v"][s]), axis=0)
        pos_est = np.nanmax(np.abs(run["q_d"][s] - run["q_meas"][s]), axis=0)
        vel_est = np.nanmax(np.abs(run["v_d"][s] - run["v_hat"][s]), axis=0)
    return {
        "scheme": run.scheme,
        "trajectory": run.trajectory,
        "max_pos_error": pos.tolist(),
        "max_vel_error": vel.tolist(),
        "max_pos_error_vs_estimate": pos_est.tolist(),
        "max_vel_error_vs_estimate": vel_est.tolist(),
        "saturation_counts": np.nansum(run["saturated"], axis=0).astype(int).tolist(),
        "missing_estimates": int(np.isnan(run["v_hat"][s]).sum()),
        "scored_ticks": int(s.sum()),
    }
