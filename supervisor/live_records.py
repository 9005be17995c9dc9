"""The live view's records (supervisor.live): what each channel says, from what came in.

Pure functions of the nodes' LIVE messages (bus.wire.messages), the trajectory's segment tables
and the supervisor's state: no server, no clock, no lock (supervisor.live.LiveView holds those and
sends what these build). The JSON records follow the schemas of supervisor.live.SCHEMAS (angles
rad, velocities rad/s, torques N·m, latencies µs, k the trajectory's tick, t its time s); the
arm's frames and shapes are foxglove messages (the SDK imported only when they are built).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from bus.model.arm import Link, hinge_rotation
from bus.model.segments import SegmentTable
from bus.wire.messages import LiveJointMsg, LivePlantMsg

#: the four hops of /latency: plant → joint, joint → dynamics, dynamics → joint, joint → plant
HOPS = ("sample", "state", "torque", "command")


def us(ns: int) -> float | None:
    """A hop latency in µs, None for none (−1: not in, −2: not measured)."""
    return ns / 1e3 if ns >= 0 else None


def finite_or_none(x: float) -> float | None:
    """x, None if it is not finite (JSON has no NaN: a torque not in yet)."""
    return x if math.isfinite(x) else None


@dataclass
class Tick:
    """What came in for one tick k of /joints, /latency and /deadline_misses."""

    sources: set[str] = field(default_factory=set)
    hops: dict[str, list[float | None]] = field(default_factory=lambda: {h: [None] * 6 for h in HOPS})
    dynamics_budget: int = 0
    plant: LivePlantMsg | None = None  # its command hops, fallbacks and late commands
    v_hat: tuple[float, ...] | None = None  # the dynamics server's inputs of k


# -- per tick ----------------------------------------------------------------------------------


def plant_record(msg: LivePlantMsg, k: int, t: float) -> dict[str, Any]:
    """/plant at sample k (t s): the true q (rad), v (rad/s), τ taken (N·m; None: not in yet),
    the brakes, the stop flags and the plant's counters."""
    return {
        "k": k,
        "t": t,
        "q": list(msg.q),
        "v": list(msg.v),
        "tau": [finite_or_none(x) for x in msg.tau],
        "braked": list(msg.braked),
        "stopping": msg.stopping,
        "done": msg.done,
        "late_commands": msg.late_commands,
        "watchdog_trips": msg.watchdog_trips,
    }


def joints_record(
    k: int, t: float, tick: Tick, tables: Sequence[SegmentTable], joint_newest: Sequence[LiveJointMsg | None]
) -> dict[str, Any]:
    """/joints at tick k (t s): the plant's side of each joint (its encoder reading q, τ taken
    and flags; tick.plant must be in), v̂ (the dynamics server's of k, else each joint's newest),
    q_d(t) of the trajectory's per-joint `tables` (None ×6 without any) and error = q_d − q."""
    plant = tick.plant
    assert plant is not None
    q_d: list[float | None] = [table.evaluate(t)[0] for table in tables] or [None] * 6
    if tick.v_hat is not None:
        v_hat: list[float | None] = list(tick.v_hat)
    else:  # no dynamics server (IJC): each joint's newest
        v_hat = [None if newest is None else newest.v_hat for newest in joint_newest]
    return {
        "k": k,
        "t": t,
        "q": list(plant.q_meas),
        "q_d": q_d,
        "error": [None if d is None else d - q for d, q in zip(q_d, plant.q_meas, strict=True)],
        "v_hat": v_hat,
        "tau": [finite_or_none(x) for x in plant.tau],
        "saturated": list(plant.saturated),
        "fallback": list(plant.fallback),
        "deadline_misses": list(plant.fallbacks),
    }


def latency_record(k: int, t: float, tick: Tick) -> dict[str, Any]:
    """/latency at tick k (t s): per hop of HOPS its six latencies, µs (None: none)."""
    return {"k": k, "t": t, **{f"{h}_us": v for h, v in tick.hops.items()}}


def misses_record(k: int, t: float, tick: Tick) -> dict[str, Any]:
    """/deadline_misses at tick k (t s), so far: the joints' fallbacks, commands late at the
    plant, the dynamics server's budget misses; total = fallbacks + late (a partial tick without
    the plant's LIVE: nothing counted yet)."""
    plant = tick.plant
    fallbacks = list(plant.fallbacks) if plant is not None else [0] * 6
    late = plant.late_commands if plant is not None else 0
    return {
        "k": k,
        "t": t,
        "joint_fallbacks": fallbacks,
        "late_at_plant": late,
        "dynamics_budget": tick.dynamics_budget,
        "total": sum(fallbacks) + late,
    }


# -- the supervisor's view ---------------------------------------------------------------------


def health_record(supervisor: Any, mono: float) -> dict[str, Any]:
    """/health: per node its state, ms since its last STATUS at CLOCK_MONOTONIC `mono` s (None:
    never seen), lost, error; whether the arm is watched. `supervisor`: the SupervisorNode."""
    from supervisor.node import NODES

    nodes = {}
    for name in NODES:
        status = supervisor.status.get(name)
        seen = supervisor.last_seen.get(name)
        nodes[name] = {
            "state": (status.state if status is not None else None) or "unknown",
            "age_ms": round((mono - seen) * 1e3, 1) if seen is not None else None,
            "lost": name in supervisor.lost,
            "error": (status.error if status is not None else None) or "",
        }
    return {"watching": bool(supervisor.watching), "nodes": nodes}


def safe_stop_record(supervisor: Any, braked: Sequence[bool]) -> dict[str, Any]:
    """/safe_stop: state (stopped: the plant's report has its complete tick; stopping: a stop
    asked or reported; active: the arm watched; else idle), the report's reason, ticks and
    duration, the brakes (the plant's heartbeat's, else `braked`: its newest LIVE's)."""
    plant = supervisor.status.get("plant")
    report = plant.safe_stop if plant is not None else None
    if report is not None and report.complete_tick is not None:
        state = "stopped"
    elif supervisor.stopping or report is not None:
        state = "stopping"
    elif supervisor.watching:
        state = "active"
    else:
        state = "idle"
    braked = list(braked)
    if plant is not None and plant.braked is not None:  # the plant's heartbeat: 1-based axes
        braked = [j + 1 in plant.braked for j in range(6)]
    return {
        "state": state,
        "reason": report.reason if report is not None else None,
        "started_tick": report.started_tick if report is not None else None,
        "complete_tick": report.complete_tick if report is not None else None,
        "braked": braked,
        "duration_s": report.duration_s if report is not None else None,
    }


# -- the arm in 3-D ----------------------------------------------------------------------------


def link_offsets(links: Sequence[Link]) -> list[Any]:
    """Each link's fixed offset from its parent (the MJCF's pos, m), as a foxglove Vector3."""
    from foxglove.messages import Vector3

    return [Vector3(x=float(lk.pos[0]), y=float(lk.pos[1]), z=float(lk.pos[2])) for lk in links]


def frame_transforms(links: Sequence[Link], offsets: Sequence[Any], q: Sequence[float], now: int) -> Any:
    """/arm/transforms at joint angles q (rad): parent → link for each link, translated by its
    offset and rotated by its hinge (bus.model.arm.hinge_rotation), stamped `now` (ns)."""
    from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Timestamp

    stamp = Timestamp(now // 1_000_000_000, now % 1_000_000_000)
    transforms = []
    for link, offset, angle in zip(links, offsets, q, strict=True):
        w, x, y, z = hinge_rotation(link, angle)
        transforms.append(
            FrameTransform(
                timestamp=stamp,
                parent_frame_id=link.parent,
                child_frame_id=link.name,
                translation=offset,
                rotation=Quaternion(x=x, y=y, z=z, w=w),
            )
        )
    return FrameTransforms(transforms=transforms)


def scene_update(links: Sequence[Link], braked: Sequence[bool]) -> Any:
    """/arm/scene: each link's shapes (bus.model.arm: from the MJCF; pose and size m) as a
    frame-locked entity in its own frame, grey (alternating shades), a braked link red."""
    from foxglove.messages import Color, SceneEntity, SceneUpdate

    entities = []
    for j, link in enumerate(links):
        if braked[j]:
            color = Color(r=0.85, g=0.15, b=0.1, a=1.0)
        else:
            shade = 0.55 + 0.07 * (j % 2)
            color = Color(r=shade, g=shade, b=shade + 0.1, a=1.0)
        cylinders, spheres, cubes = _primitives(link, color)
        entities.append(
            SceneEntity(
                frame_id=link.name,
                id=link.name,
                frame_locked=True,
                cylinders=cylinders,
                spheres=spheres,
                cubes=cubes,
            )
        )
    return SceneUpdate(entities=entities)


def _primitives(link: Link, color: Any) -> tuple[list[Any], list[Any], list[Any]]:
    """(cylinders, spheres, cubes): the link's shapes as foxglove primitives in `color`."""
    from foxglove.messages import CubePrimitive, CylinderPrimitive, Pose, Quaternion, SpherePrimitive, Vector3

    cylinders, spheres, cubes = [], [], []
    for shape in link.shapes:
        pose = Pose(
            position=Vector3(x=float(shape.pos[0]), y=float(shape.pos[1]), z=float(shape.pos[2])),
            orientation=Quaternion(
                x=float(shape.quat[1]),
                y=float(shape.quat[2]),
                z=float(shape.quat[3]),
                w=float(shape.quat[0]),
            ),
        )
        size = Vector3(x=float(shape.size[0]), y=float(shape.size[1]), z=float(shape.size[2]))
        if shape.kind == "cylinder":
            cylinders.append(
                CylinderPrimitive(pose=pose, size=size, bottom_scale=1.0, top_scale=1.0, color=color)
            )
        elif shape.kind == "sphere":
            spheres.append(SpherePrimitive(pose=pose, size=size, color=color))
        else:
            cubes.append(CubePrimitive(pose=pose, size=size, color=color))
    return cylinders, spheres, cubes
