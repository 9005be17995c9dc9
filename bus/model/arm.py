"""The arm both sides agree on: the robot description file and the paper's Table 1.

The MJCF at `ROBOT_DESCRIPTION` is the single description of the 6-DOF arm. This module
reads from it, without MuJoCo or Pinocchio, the joint names, joint ranges (rad) and the
amplifier torque limits (N·m, the actuators' ``ctrlrange``), so every role agrees on them.

Table 1 of Khosla & Kanade (1987): identified joint inertias J_j (kg·m²) of the transfer
functions 1/(J_j s²), and the position / velocity gains k_pj (1/s²), k_vj (1/s) designed
for critical damping (k_v ≈ 2·sqrt(k_p)).

For drawing the arm (the live view): `arm_links` reads the chain of bodies, their hinges and
their shapes from the same file, and `link_frames(q)` gives each link's frame relative to its
parent's at joint angles q (MuJoCo's forward kinematics, to 1e-12: a test).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path
from typing import Any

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


# -- kinematics and shapes, for drawing the arm (supervisor.live) ---------------------------------


@dataclass(frozen=True)
class Shape:
    """One of a link's MJCF geoms, in the link's frame: kind "cylinder", "sphere" or "box";
    pos (3, m) its centre; quat (4, w x y z) its orientation (a cylinder's axis along its local
    z); size (3, m) its full extent along its local x, y, z (a cylinder: diameter, diameter,
    length). A capsule becomes a cylinder and a sphere at each end."""

    kind: str
    pos: np.ndarray
    quat: np.ndarray
    size: np.ndarray


@dataclass(frozen=True)
class Link:
    """A body of the MJCF's chain: its name, its parent's ("world" for the first), its frame
    relative to the parent's at q = 0 (pos m, quat w x y z), the axis (unit, in its own frame)
    of the hinge that turns it, and its shapes."""

    name: str
    parent: str
    pos: np.ndarray
    quat: np.ndarray
    axis: np.ndarray
    shapes: tuple[Shape, ...]


def _vector(text: str | None, default: tuple[float, ...]) -> np.ndarray:
    return np.array([float(x) for x in text.split()] if text else default, dtype=float)


def _hamilton(a: Any, b: Any) -> tuple[float, float, float, float]:
    """Hamilton product a·b of quaternions (w, x, y, z), element by element (any sequences)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a·b of quaternions (w, x, y, z)."""
    return np.array(_hamilton(a, b))


def quat_rotate(quat: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vector v (3) rotated by the unit quaternion (w, x, y, z)."""
    w, u = quat[0], quat[1:]
    return np.asarray(v + 2.0 * np.cross(u, np.cross(u, v) + w * v), dtype=float)


def _z_to(direction: np.ndarray) -> np.ndarray:
    """The unit quaternion turning +z onto `direction` (a unit vector)."""
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, direction))
    if c < -1.0 + 1e-12:  # opposite: half a turn about x
        return np.array([0.0, 1.0, 0.0, 0.0])
    q = np.array([1.0 + c, *np.cross(z, direction)])
    return np.asarray(q / np.linalg.norm(q), dtype=float)


def _shapes(geom: ET.Element, path: str | Path) -> list[Shape]:
    kind = geom.get("type", "sphere")
    size = _vector(geom.get("size"), (0.0, 0.0, 0.0))
    if kind in ("capsule", "cylinder"):
        radius = float(size[0])
        if geom.get("fromto"):
            ends = _vector(geom.get("fromto"), ())
            a, b = ends[:3], ends[3:]
            length = float(np.linalg.norm(b - a))
            centre, quat = (a + b) / 2, _z_to((b - a) / length)
        else:
            length = 2 * float(size[1])
            centre, quat = _vector(geom.get("pos"), (0, 0, 0)), _vector(geom.get("quat"), (1, 0, 0, 0))
        out = [Shape("cylinder", centre, quat, np.array([2 * radius, 2 * radius, length]))]
        if kind == "capsule":  # a cylinder with a hemisphere at each end
            half = quat_rotate(quat, np.array([0.0, 0.0, length / 2]))
            for end in (centre - half, centre + half):
                out.append(Shape("sphere", end, np.array([1.0, 0, 0, 0]), np.full(3, 2 * radius)))
        return out
    pos, quat = _vector(geom.get("pos"), (0, 0, 0)), _vector(geom.get("quat"), (1, 0, 0, 0))
    if kind == "sphere":
        return [Shape("sphere", pos, quat, np.full(3, 2 * float(size[0])))]
    if kind == "box":
        return [Shape("box", pos, quat, 2 * size[:3])]
    raise ValueError(f"{path}: geom type {kind!r} is not drawn (sphere, capsule, cylinder, box are)")


@lru_cache(maxsize=4)
def arm_links(path: str | Path = ROBOT_DESCRIPTION) -> tuple[Link, ...]:
    """The chain of bodies of the MJCF at `path`, base first, each with its hinge and shapes
    (parsed without MuJoCo; positions and quaternions as the file gives them, defaults 0 and
    identity; the hinge at the body's origin, as in this arm's file)."""
    root = ET.parse(path).getroot()
    worldbody = root.find("worldbody")
    if worldbody is None:
        raise ValueError(f"{path}: no <worldbody>")
    links: list[Link] = []

    def walk(parent: ET.Element, parent_name: str) -> None:
        for body in parent.findall("body"):
            joints = body.findall("joint")
            if len(joints) != 1 or joints[0].get("type", "hinge") != "hinge" or joints[0].get("pos"):
                raise ValueError(f"{path}: body {body.get('name')}: one hinge at its origin expected")
            axis = _vector(joints[0].get("axis"), (0, 0, 1))
            name = body.attrib["name"]
            links.append(
                Link(
                    name,
                    parent_name,
                    _vector(body.get("pos"), (0, 0, 0)),
                    _vector(body.get("quat"), (1, 0, 0, 0)),
                    axis / np.linalg.norm(axis),
                    tuple(s for g in body.findall("geom") for s in _shapes(g, path)),
                )
            )
            walk(body, name)

    walk(worldbody, "world")
    if len(links) != N_JOINTS:
        raise ValueError(f"{path}: expected a chain of {N_JOINTS} bodies, found {len(links)}")
    return tuple(links)


def hinge_rotation(link: Link, angle: float) -> tuple[float, float, float, float]:
    """The link's rotation relative to its parent at its hinge angle (rad): its body quaternion
    turned by the hinge, quat · (cos(θ/2), sin(θ/2)·axis), as (w, x, y, z) floats (plain float
    arithmetic: 50 times a second in the live view, where numpy's per-call cost would dominate)."""
    half = 0.5 * angle
    s = math.sin(half)
    turn = (math.cos(half), s * float(link.axis[0]), s * float(link.axis[1]), s * float(link.axis[2]))
    return _hamilton([float(c) for c in link.quat], turn)


def link_frames(
    q: Any, links: tuple[Link, ...] | None = None
) -> list[tuple[str, str, np.ndarray, np.ndarray]]:
    """Each link's frame relative to its parent's at joint angles q (6, rad): (parent, link,
    translation (3, m), rotation (4, w x y z)) — the body's offset, then its hinge's turn."""
    chain = arm_links() if links is None else links
    return [
        (link.parent, link.name, link.pos, np.array(hinge_rotation(link, float(q[i]))))
        for i, link in enumerate(chain)
    ]


def world_frames(q: Any, links: tuple[Link, ...] | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each link's frame in the world at joint angles q (6, rad): (position m, w x y z)."""
    out: list[tuple[np.ndarray, np.ndarray]] = []
    pos, rot = np.zeros(3), np.array([1.0, 0.0, 0.0, 0.0])
    for _, _, t, r in link_frames(q, links):  # a chain: each link's parent is the one before
        pos, rot = pos + quat_rotate(rot, t), quat_mul(rot, r)
        out.append((pos, rot))
    return out
