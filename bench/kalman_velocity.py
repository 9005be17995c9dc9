"""Benchmark: the joints' Kalman velocity estimate against plain backward differencing on T1.

Runs a scheme (default CT3) on T1 in the in-process reference with the default realistic
configuration (16-bit encoders, ±10 % model mismatch, 2 ms), then compares, per joint and over the
scored samples, the RMS and max error against the plant's true velocity of

    v̂_KF      the Kalman estimate the joints used in the loop
    v̂_BD[k]   (q_meas[k] − q_meas[k−1]) / T, on the same encoder readings

Usage: .venv/bin/python bench/kalman_velocity.py [--scheme CT3] [--period 2ms] [--velocity-sensor]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bus.model.config import Scheme, SimConfig  # noqa: E402
from deploy.cli import parse_duration  # noqa: E402
from deploy.reference import run_scheme  # noqa: E402
from supervisor.trajectory import load_trajectory  # noqa: E402


def main(scheme: str, period: float, velocity_sensor: bool, trajectory: str) -> dict:
    config = SimConfig(period=period, physics_substep=min(0.0005, period), velocity_sensor=velocity_sensor)
    run = run_scheme(load_trajectory(trajectory), Scheme.parse(scheme), config)
    s = run.scored
    v_true = run["v"][s]
    v_kf = run["v_hat"][s]
    v_bd = (np.diff(run["q_meas"], axis=0, prepend=run["q_meas"][:1]) / config.period)[s]
    rms = lambda e: np.sqrt(np.mean(e**2, axis=0))  # noqa: E731
    kf_rms, bd_rms = rms(v_kf - v_true), rms(v_bd - v_true)
    kf_max, bd_max = np.abs(v_kf - v_true).max(axis=0), np.abs(v_bd - v_true).max(axis=0)
    print(
        f"Velocity estimate on {trajectory}, {scheme}, T = {period * 1e3:g} ms, 16-bit encoders"
        f"{', velocity sensor fused' if velocity_sensor else ''}; "
        "error vs the plant's true velocity (rad/s)\n"
    )
    print("| joint | Kalman RMS | backward-diff RMS | ratio | Kalman max | backward-diff max |")
    print("| ----: | ---------: | ----------------: | ----: | ---------: | ----------------: |")
    for j in range(6):
        print(
            f"| {j + 1} | {kf_rms[j]:.3g} | {bd_rms[j]:.3g} | {bd_rms[j] / kf_rms[j]:.1f}x "
            f"| {kf_max[j]:.3g} | {bd_max[j]:.3g} |"
        )
    return {"kalman_rms": kf_rms.tolist(), "backward_difference_rms": bd_rms.tolist()}


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scheme", default="CT3")
    p.add_argument("--trajectory", default="T1")
    p.add_argument("--period", type=parse_duration, default=0.002)
    p.add_argument("--velocity-sensor", action="store_true")
    a = p.parse_args()
    main(a.scheme, a.period, a.velocity_sensor, a.trajectory)
