"""Joint trajectories: waypoint files, their polynomial segments, and sampling.

A trajectory file (TOML) lists waypoints, each a time t (s) and six joint angles q (rad):

    name = "my-move"          # optional: letters, digits, -, _, . (it names files)
    blend = 0.5               # optional, s
    [[waypoint]]
    t = 0.5
    q = [0, 0, 0, 0, 0, 0]

With `blend` (via-point trajectory): straight lines through the waypoints, at velocity
v_i = (q_{i+1} − q_i)/(t_{i+1} − t_i), at rest before the first waypoint and after the last.
Every waypoint i (the first and last too) gets a corner blend of length b = `blend` centred on
it, from v_in to v_out (v_in = 0 at the first, v_out = 0 at the last). In local time
τ ∈ [0, b] from the blend start, with s = τ/b and dv = v_out − v_in, the blend is the unique
quintic with continuous position, velocity and acceleration (zero acceleration at both ends):

    v(τ) = v_in + dv (3s² − 2s³)
    q(τ) = p0 + v_in τ + dv (τ³/b² − τ⁴/(2b³)),   p0 = q_i − v_in b/2
    a(τ) = (6 dv/b) (s − s²),                      peak |a| = 1.5 |dv|/b at the waypoint

It starts on the incoming line and ends on the outgoing one (q(b) = q_i + v_out b/2). So the
path is hold, blend, line, blend, line, …, blend and is at rest from t_n + b/2 on.
Rules: t_1 ≥ b/2, and t_{i+1} − t_i ≥ b.

Without `blend`: rest-to-rest quintics between consecutive waypoints (zero velocity and
acceleration at each), with T = t_{i+1} − t_i, s = τ/T, dq = q_{i+1} − q_i:

    q(τ) = q_i + dq (10s³ − 15s⁴ + 6s⁵),   peak |a| = (10/√3) |dq|/T²

and a hold at q_1 from t = 0 until t_1. At rest from t_n on.

With `cut = [t_from, t_to]` (s, on the waypoint path's time): the trajectory is that window of
the path, re-timed so that t = 0 at t_from. Each segment piece is re-expanded about its new start
(c'_i = Σ_{k≥i} C(k, i) c_k δ^(k−i) for a start moved δ into the segment), so a cut that begins
inside a quintic has all six coefficients non-zero. A cut starts and ends in motion: the arm is
at rest at q_d(0) before t = 0 and q_d holds its value at rest after t_to (steps in v_d and a_d
at both ends, which the feedback takes up). Its use: a short test trajectory that sends every
field of the segment frames (the vcan lane's `V1`). Rule: 0 ≤ t_from < t_to ≤ the path's end.

Every trajectory is checked against the arm: waypoint angles inside the joint ranges of
`bus.model.arm.arm_limits()` (these paths never overshoot their waypoints) and peak |acceleration|
≤ `bus.model.arm.MAX_JOINT_ACCELERATION` (10 rad/s²). Problems raise `TrajectoryError`, whose
message is one line naming the file and, where relevant, the waypoint (numbered from 1) and
the joint (numbered from 1).
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bus.model.arm import MAX_JOINT_ACCELERATION, N_JOINTS, arm_limits
from bus.model.segments import Segment, SegmentTable

#: The shipped trajectories, by name ("T1", "T2").
TRAJECTORY_DIR = Path(__file__).resolve().parent / "trajectories"
SHIPPED = {"T1": "t1.toml", "T2": "t2.toml", "V1": "v1.toml"}

_TOP_KEYS = {"name", "blend", "cut", "waypoint"}
_WAYPOINT_KEYS = {"t", "q"}
#: Tolerance on the time rules (s) and on the acceleration limit (rad/s²).
_T_TOL = 1e-9
_A_TOL = 1e-9
#: what a trajectory file may ask for: waypoint times in [0, MAX_T] s at least MIN_SPACING s
#: apart, a blend in [MIN_BLEND, MAX_BLEND] s, at most MAX_WAYPOINTS (each joint's segments must
#: fit the SEGMENT message's 16-bit count), a name of letters, digits, -, _ and .
MAX_T = 3600.0
MIN_SPACING = 1e-3
MIN_BLEND, MAX_BLEND = 1e-3, 60.0
MAX_WAYPOINTS = 10_000
NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


class TrajectoryError(ValueError):
    """A trajectory that cannot be used; the one-line message names the file and waypoint."""


@dataclass(frozen=True, eq=False)
class Trajectory:
    """A validated joint trajectory and its per-joint polynomial segments.

    name: a label (the file's `name`, or the shipped name / the file stem).
    source: "T1", "T2", or the path the trajectory was read from.
    t: (n,) waypoint times, s.
    q: (n, 6) waypoint angles, rad.
    blend: corner-blend length, s, or None for rest-to-rest quintics.
    segments: 6 tuples (one per joint) of contiguous `Segment`s covering [0, t_end].
    """

    name: str
    source: str
    t: np.ndarray
    q: np.ndarray
    blend: float | None
    segments: tuple[tuple[Segment, ...], ...]

    @property
    def q_start(self) -> np.ndarray:
        """(6,) desired angles at t = 0, rad: where the arm starts, at rest."""
        return np.array([segs[0].at(0.0)[0] for segs in self.segments])

    @property
    def t_end(self) -> float:
        """Time (s) from which every joint is at rest at its final position."""
        return max(segs[-1].t_end for segs in self.segments)

    def tables(self) -> list[SegmentTable]:
        """One `SegmentTable` per joint (index 0..5), for evaluation at any time."""
        return [SegmentTable(segs) for segs in self.segments]


def load_trajectory(spec: str | Path) -> Trajectory:
    """Read and validate a trajectory.

    spec: "T1", "T2" or "V1" (any case) for the shipped files in supervisor/trajectories/, or the
    path of a TOML trajectory file. Returns a `Trajectory`; raises `TrajectoryError`.
    """
    key = str(spec).strip().upper()
    if key in SHIPPED:
        path, source, default_name = TRAJECTORY_DIR / SHIPPED[key], key, key
    else:
        path = Path(spec)
        source, default_name = str(spec), path.stem
    label = str(path) if key not in SHIPPED else f"{key} ({path})"
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as e:
        raise _error(label, f"cannot read trajectory: {e}") from None
    return _build(data, label, source, default_name)


def sample(traj: Trajectory, times: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Desired (q_d rad, v_d rad/s, a_d rad/s²), each (len(times), 6), at the given times (s).

    Evaluated by `SegmentTable.evaluate`, exactly as the joints do.
    """
    times = np.asarray(times, dtype=float).reshape(-1)
    out = np.zeros((3, len(times), N_JOINTS))
    for j, table in enumerate(traj.tables()):
        for k, tk in enumerate(times):
            out[:, k, j] = table.evaluate(float(tk))
    return out[0], out[1], out[2]


# --- parsing and validation ---------------------------------------------------------------


def _error(label: str, message: str) -> TrajectoryError:
    return TrajectoryError(" ".join(f"{label}: {message}".split()))


def _number(value: Any, what: str, label: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise _error(label, f"{what} must be a number, got {value!r}")
    x = float(value)
    if not math.isfinite(x):
        raise _error(label, f"{what} must be finite, got {value!r}")
    return x


def _build(data: dict[str, Any], label: str, source: str, default_name: str) -> Trajectory:
    """The `Trajectory` of a parsed trajectory file (module docstring: its keys, the segment
    equations and the rules); raises `TrajectoryError` naming `label`, the waypoint and joint."""
    name, blend = _header(data, label, default_name)
    t, q = _waypoints(data.get("waypoint"), label)
    _check_times(t, blend, label)
    _check_ranges(q, label)
    if blend is None:
        segments, peak = _quintic_segments(t, q)
    else:
        segments, peak = _blend_segments(t, q, blend)
    a_peak, joint, where = peak
    if a_peak > MAX_JOINT_ACCELERATION + _A_TOL:
        raise _error(
            label,
            f"{where}: joint {joint + 1} peak acceleration {a_peak:.4g} rad/s² exceeds the "
            f"arm's limit {MAX_JOINT_ACCELERATION:g} rad/s²",
        )

    if "cut" in data:
        segments = _cut(segments, _window(data["cut"], segments, label))

    t.setflags(write=False)
    q.setflags(write=False)
    return Trajectory(name, source, t, q, blend, segments)


def _header(data: dict[str, Any], label: str, default_name: str) -> tuple[str, float | None]:
    """(name, blend s or None) of the file's top level, whose keys are all known ones."""
    unknown = set(data) - _TOP_KEYS
    if unknown:
        raise _error(
            label,
            f"unknown top-level key(s) {', '.join(sorted(unknown))}; expected {', '.join(sorted(_TOP_KEYS))}",
        )
    name = data.get("name", default_name)
    if not isinstance(name, str) or not NAME.fullmatch(name):
        raise _error(label, f"name must be letters, digits, -, _ or . (up to 64; no path), got {name!r}")
    blend = None if data.get("blend") is None else _number(data["blend"], "blend", label)
    if blend is not None and not MIN_BLEND <= blend <= MAX_BLEND:
        raise _error(label, f"blend must be in [{MIN_BLEND:g}, {MAX_BLEND:g}] s, got {blend} s")
    return name, blend


def _waypoints(wps: Any, label: str) -> tuple[np.ndarray, np.ndarray]:
    """(t (n,) s, q (n, 6) rad) of the [[waypoint]] tables, each with a number t and six q."""
    if wps is None or (isinstance(wps, list) and not wps):
        raise _error(label, "no waypoints: expected a list of [[waypoint]] tables with t and q")
    if not isinstance(wps, list) or not all(isinstance(w, dict) for w in wps):
        raise _error(label, "waypoint must be a list of [[waypoint]] tables")
    if len(wps) > MAX_WAYPOINTS:
        raise _error(label, f"{len(wps)} waypoints: at most {MAX_WAYPOINTS}")

    times, angles = [], []
    for i, w in enumerate(wps, start=1):
        where = f"waypoint {i}"
        extra = set(w) - _WAYPOINT_KEYS
        if extra:
            raise _error(label, f"{where}: unknown key(s) {', '.join(sorted(extra))}; expected t and q")
        for k in ("t", "q"):
            if k not in w:
                raise _error(label, f"{where}: missing {k!r}")
        ti = _number(w["t"], f"{where}: t", label)
        qi = w["q"]
        if not isinstance(qi, list) or len(qi) != N_JOINTS:
            raise _error(label, f"{where}: q must be a list of {N_JOINTS} angles (rad), got {qi!r}")
        angles.append([_number(x, f"{where}: joint {j + 1} angle", label) for j, x in enumerate(qi)])
        times.append(ti)
    return np.array(times), np.array(angles)


def _check_times(t: np.ndarray, blend: float | None, label: str) -> None:
    """The time rules: each t in [0, MAX_T] s, MIN_SPACING s after the one before; with a blend
    b, t_1 ≥ b/2 and t_{i+1} − t_i ≥ b (to _T_TOL)."""
    for i in range(len(t)):
        if not 0 <= t[i] <= MAX_T:
            raise _error(label, f"waypoint {i + 1}: t must be in [0, {MAX_T:g}] s, got {t[i]} s")
        if i and t[i] - t[i - 1] < MIN_SPACING:
            raise _error(
                label,
                f"waypoint {i + 1}: t must be at least {MIN_SPACING:g} s after waypoint {i}'s t "
                f"({t[i - 1]} s), got {t[i]} s",
            )
    if blend is not None:
        if t[0] < blend / 2 - _T_TOL:
            raise _error(
                label,
                f"waypoint 1: t = {t[0]} s is less than blend/2 = {blend / 2} s, "
                f"so its blend would start before t = 0",
            )
        for i in range(1, len(t)):
            if t[i] - t[i - 1] < blend - _T_TOL:
                raise _error(
                    label,
                    f"waypoint {i + 1}: the segment from waypoint {i} lasts "
                    f"{t[i] - t[i - 1]:.6g} s, shorter than the blend {blend} s",
                )


def _check_ranges(q: np.ndarray, label: str) -> None:
    """Every waypoint angle q[i, j] (rad) inside joint j's range of `arm_limits()`."""
    limits = arm_limits()
    for i in range(len(q)):
        for j in range(N_JOINTS):
            lo, hi = limits.q_min[j], limits.q_max[j]
            if not lo <= q[i, j] <= hi:
                raise _error(
                    label,
                    f"waypoint {i + 1}: joint {j + 1} angle {q[i, j]} rad is outside its "
                    f"range [{lo}, {hi}] rad",
                )


def _window(value: Any, segments, label: str) -> tuple[float, float]:
    if not isinstance(value, list) or len(value) != 2:
        raise _error(label, f"cut must be [t_from, t_to] (s), got {value!r}")
    t_from, t_to = (_number(x, "cut", label) for x in value)
    path_end = max(segs[-1].t_end for segs in segments)
    if not 0 <= t_from < t_to <= path_end + _T_TOL:
        raise _error(
            label, f"cut {value!r} must satisfy 0 <= t_from < t_to <= the path's end ({path_end:.6g} s)"
        )
    return t_from, min(t_to, path_end)


def _shifted(coeffs: tuple[float, ...], delta: float) -> tuple[float, float, float, float, float, float]:
    """Coefficients of the same polynomial in τ' = τ − delta: c'_i = Σ_{k≥i} C(k, i) c_k δ^(k−i)."""
    out = [sum(math.comb(k, i) * coeffs[k] * delta ** (k - i) for k in range(i, 6)) for i in range(6)]
    return (out[0], out[1], out[2], out[3], out[4], out[5])


def _cut(segments, window: tuple[float, float]):
    """The pieces of every joint's segments inside [t_from, t_to], re-timed to start at t = 0."""
    t_from, t_to = window
    per_joint = []
    for segs in segments:
        pieces = []
        for seg in segs:
            start, end = max(seg.t_start, t_from), min(seg.t_end, t_to)
            if end - start <= _T_TOL:
                continue
            coeffs = _shifted(seg.coeffs, start - seg.t_start) if start > seg.t_start else seg.coeffs
            pieces.append(Segment(seg.joint, start - t_from, end - start, coeffs))
        per_joint.append(tuple(pieces))
    return tuple(per_joint)


def _blend_segments(t: np.ndarray, q: np.ndarray, b: float):
    """Hold, blend, line, …, blend per joint; and (peak |a|, joint, where) over all of them."""
    n = len(t)
    vel = np.zeros((n + 1, N_JOINTS))
    vel[1:n] = np.diff(q, axis=0) / np.diff(t)[:, None]
    starts = t - b / 2
    per_joint = []
    peak = (-1.0, 0, "")
    for j in range(N_JOINTS):
        segs = []
        if starts[0] > _T_TOL:
            segs.append(Segment(j, 0.0, float(starts[0]), (float(q[0, j]), 0.0, 0.0, 0.0, 0.0, 0.0)))
        for i in range(n):
            v_in, v_out = float(vel[i, j]), float(vel[i + 1, j])
            dv = v_out - v_in
            p0 = float(q[i, j]) - v_in * b / 2
            segs.append(Segment(j, float(starts[i]), b, (p0, v_in, 0.0, dv / b**2, -dv / (2 * b**3), 0.0)))
            a_i = 1.5 * abs(dv) / b
            if a_i > peak[0]:
                peak = (a_i, j, f"waypoint {i + 1} (blend centred on t = {t[i]} s)")
            if i + 1 < n:
                line_start = float(starts[i]) + b
                line_len = float(starts[i + 1]) - line_start
                if line_len > _T_TOL:
                    c0 = float(q[i, j]) + v_out * b / 2
                    segs.append(Segment(j, line_start, line_len, (c0, v_out, 0.0, 0.0, 0.0, 0.0)))
        per_joint.append(tuple(segs))
    return tuple(per_joint), peak


def _quintic_segments(t: np.ndarray, q: np.ndarray):
    """Hold, then rest-to-rest quintics per joint; and (peak |a|, joint, where) over all of them."""
    n = len(t)
    s_peak = (3 - math.sqrt(3)) / 6  # where |a| of 10s³ − 15s⁴ + 6s⁵ peaks (and at 1 − s_peak)
    per_joint = []
    peak = (-1.0, 0, "")
    for j in range(N_JOINTS):
        segs = []
        if t[0] > _T_TOL or n == 1:
            segs.append(Segment(j, 0.0, float(t[0]), (float(q[0, j]), 0.0, 0.0, 0.0, 0.0, 0.0)))
        for i in range(n - 1):
            T = float(t[i + 1] - t[i])
            dq = float(q[i + 1, j] - q[i, j])
            segs.append(
                Segment(
                    j,
                    float(t[i]),
                    T,
                    (float(q[i, j]), 0.0, 0.0, 10 * dq / T**3, -15 * dq / T**4, 6 * dq / T**5),
                )
            )
            a_i = 10 / math.sqrt(3) * abs(dq) / T**2
            if a_i > peak[0]:
                peak = (a_i, j, f"waypoint {i + 1} to {i + 2} (peak at t = {t[i] + s_peak * T:.4g} s)")
        per_joint.append(tuple(segs))
    return tuple(per_joint), peak
