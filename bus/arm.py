"""The arm both sides agree on: the robot description file and the paper's Table 1.

The MJCF at `ROBOT_DESCRIPTION` is the single description of the 6-DOF arm. This module
reads from it, without MuJoCo or Pinocchio, the joint names, joint ranges (rad) and the
amplifier torque limits (N·m, the actuators' ``ctrlrange``), so every role agrees on them.

Table 1 of Khosla & Kanade (1987): identified joint inertias J_j (kg·m²) of the transfer
functions 1/(J_j s²), and the position / velocity gains k_pj (1/s²), k_vj (1/s) designed
for critical damping (k_v ≈ 2·sqrt(k_p)).
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

ROBOT_DESCRIPTION = Path(__file__).resolve().parent / "robot" / "dd_arm2.xml"
N_JOINTS = 6

#: Table 1: identified inertias J_j of each joint's 1/(J_j s²) model, kg·m².
TABLE1_J = np.array([12.3, 2.0, 0.25, 0.007, 0.006, 0.0003])
#: Table 1: position gains k_pj, 1/s².
TABLE1_KP = np.array([40.0, 58.0, 400.0, 2800.0, 1200.0, 3000.0])
#: Table 1: velocity gains k_vj, 1/s.
TABLE1_KV = np.array([12.6, 15.2, 40.0, 106.0, 69.3, 110.0])
#: The arm's design limit on joint acceleration (Appendix I), rad/s².
MAX_JOINT_ACCELERATION = 10.0
#: Encoder resolution of the DD Arm II (Appendix I): 16 bits per revolution.
ENCODER_BITS = 16


@dataclass(frozen=True)
class ArmLimits:
    """Per-joint limits read from the robot description.

    joint_names: the MJCF joint names, in order 1..6.
    q_min, q_max: joint range, rad (hard stops in the plant).
    tau_max: amplifier torque limit, N·m (symmetric: |τ_j| ≤ tau_max[j]).
    """

    joint_names: tuple[str, ...]
    q_min: np.ndarray
    q_max: np.ndarray
    tau_max: np.ndarray


@lru_cache(maxsize=4)
def arm_limits(path: str | Path = ROBOT_DESCRIPTION) -> ArmLimits:
    """Parse joint ranges and actuator torque limits from the MJCF at `path`."""
    root = ET.parse(path).getroot()
    worldbody = root.find("worldbody")
    if worldbody is None:
        raise ValueError(f"{path}: no <worldbody>")
    joints = [j for j in worldbody.iter("joint") if j.get("type", "hinge") == "hinge"]
    names = tuple(j.attrib["name"] for j in joints)
    ranges = np.array([[float(x) for x in j.attrib["range"].split()] for j in joints])
    limit_by_joint = {}
    for motor in root.iter("motor"):
        lo, hi = (float(x) for x in motor.attrib["ctrlrange"].split())
        limit_by_joint[motor.attrib["joint"]] = min(-lo, hi)
    tau_max = np.array([limit_by_joint[n] for n in names])
    if len(names) != N_JOINTS:
        raise ValueError(f"{path}: expected {N_JOINTS} hinge joints, found {len(names)}")
    return ArmLimits(names, ranges[:, 0].copy(), ranges[:, 1].copy(), tau_max)
