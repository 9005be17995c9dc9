"""Trajectories: T1 against the paper's numbers, T2 feasibility, quintics, and bad files."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bus.model.arm import MAX_JOINT_ACCELERATION, arm_limits
from supervisor.feasibility import required_torques, saturation_report
from supervisor.trajectory import TRAJECTORY_DIR as TRAJECTORY_FILES
from supervisor.trajectory import Trajectory, TrajectoryError, load_trajectory, sample

ZERO6 = [0.0] * 6


@pytest.fixture(scope="module")
def t1() -> Trajectory:
    return load_trajectory("T1")


@pytest.fixture(scope="module")
def t1_samples(t1):
    times = np.arange(0.0, 3.2 + 1e-12, 1e-4)
    return (times, *sample(t1, times))


# --- T1 ---------------------------------------------------------------------------------


def test_t1_peaks_are_the_papers(t1_samples):
    _, _, v, a = t1_samples
    assert abs(np.abs(v[:, 1]).max() - 2.0) < 1e-6
    assert abs(np.abs(a[:, 1]).max() - 6.0) < 1e-6


def test_t1_cruises_at_exactly_2_rad_s(t1_samples):
    times, _, v, a = t1_samples
    cruise = ((times >= 0.75) & (times <= 1.0)) | ((times >= 2.25) & (times <= 2.5))
    assert cruise.sum() > 4000
    assert np.all(np.abs(np.abs(v[cruise, 1]) - 2.0) < 1e-9)
    assert np.all(np.abs(a[cruise, 1]) < 1e-9)


def test_t1_other_joints_hold_zero(t1_samples):
    _, q, v, a = t1_samples
    for arr in (q, v, a):
        assert np.all(np.delete(arr, 1, axis=1) == 0.0)


def test_t1_reaches_1_5_and_returns_to_rest_at_3_s(t1, t1_samples):
    times, q, v, a = t1_samples
    assert t1.t_end == pytest.approx(3.0, abs=1e-12)
    assert abs(q[:, 1].max() - 1.5) < 1e-12
    hold = (times >= 1.5) & (times <= 1.75)
    assert np.all(np.abs(q[hold, 1] - 1.5) < 1e-12) and np.all(np.abs(v[hold, 1]) < 1e-12)
    after = times >= 3.0
    assert np.all(np.abs(q[after, 1]) < 1e-12)
    assert np.all(v[after] == 0.0) and np.all(a[after] == 0.0)
    assert np.all(q[times <= 0.25] == 0.0)


def test_t1_file_metadata(t1):
    assert t1.name == "T1" and t1.source == "T1" and t1.blend == 0.5
    assert t1.t.tolist() == [0.5, 1.25, 2.0, 2.75]
    assert t1.q.shape == (4, 6)
    assert load_trajectory("t1").t.tolist() == t1.t.tolist()


def _assert_continuous(traj: Trajectory):
    for joint_segs in traj.segments:
        first = joint_segs[0].at(0.0)
        assert first[1] == 0.0 and first[2] == 0.0, "must start at rest"
        for prev, nxt in zip(joint_segs, joint_segs[1:], strict=False):
            assert abs(prev.t_end - nxt.t_start) < 1e-9
            end, start = prev.at(prev.duration), nxt.at(0.0)
            for x, y in zip(end, start, strict=True):
                assert abs(x - y) < 1e-9, (prev, nxt)
        last = joint_segs[-1]
        _, v_end, a_end = last.at(last.duration)
        assert abs(v_end) < 1e-9 and abs(a_end) < 1e-9, "must end at rest"


def test_t1_continuous_at_every_boundary(t1):
    assert len(t1.segments) == 6
    _assert_continuous(t1)
    tables = t1.tables()
    assert len(tables) == 6 and all(tb.t_end == pytest.approx(3.0) for tb in tables)


def test_t1_is_feasible(t1):
    t, tau = required_torques(t1)
    assert t[0] == 0.0 and t[-1] == pytest.approx(3.0) and tau.shape == (len(t), 6)
    assert saturation_report(t1) == []


# --- T2 ---------------------------------------------------------------------------------


def test_t2_moves_all_joints_within_limits():
    t2 = load_trajectory("T2")
    limits = arm_limits()
    times = np.arange(0.0, t2.t_end + 0.1, 2e-3)
    q, v, a = sample(t2, times)
    assert 6.0 <= t2.t_end <= 8.5
    assert np.all(np.ptp(q, axis=0) > 0.3), "every joint moves"
    assert np.all(np.abs(q).max(axis=0) <= 0.6 * limits.q_max)
    assert np.abs(a).max() <= 0.5 * MAX_JOINT_ACCELERATION
    assert np.abs(a[:, 3:]).max() <= 3.0
    assert np.all(v[-1] == 0.0) and np.allclose(q[-1], 0.0)
    _assert_continuous(t2)
    assert saturation_report(t2) == []


def test_saturation_report_names_joint_and_limit():
    lines = saturation_report(load_trajectory("T1"), margin=0.01)
    assert lines and all("\n" not in s for s in lines)
    assert any(s.startswith("joint 1:") and "N·m" in s and "t = " in s for s in lines)


# --- files ------------------------------------------------------------------------------


def _write(tmp_path, waypoints, header="", name="traj.toml"):
    text = header + "\n"
    for w in waypoints:
        text += "[[waypoint]]\n" + "".join(f"{k} = {_toml(v)}\n" for k, v in w.items())
    path = tmp_path / name
    path.write_text(text)
    return path


def _toml(value) -> str:
    """A value as TOML text; strings are taken as raw TOML (e.g. 'nan', '"a"', 'true')."""
    if isinstance(value, list):
        return "[" + ", ".join(_toml(x) for x in value) + "]"
    return str(value)


def _wp(t, q=None):
    return {"t": t, "q": list(ZERO6 if q is None else q)}


def test_no_blend_gives_rest_to_rest_quintics(tmp_path):
    q1 = [0.5, -0.3, 0.2, 1.0, -0.4, 0.8]
    q2 = [-0.2, 0.1, 0.0, 0.0, 0.3, -0.5]
    path = _write(tmp_path, [_wp(0.5), _wp(2.0, q1), _wp(3.5, q2)], header='name = "quint"')
    traj = load_trajectory(str(path))
    assert traj.blend is None and traj.name == "quint" and traj.source == str(path)
    assert traj.t_end == pytest.approx(3.5)
    _assert_continuous(traj)
    # through the waypoints, at rest there
    q, v, a = sample(traj, np.array([0.0, 0.5, 2.0, 3.5, 4.0]))
    assert np.allclose(q[[0, 1]], 0.0) and np.allclose(q[2], q1) and np.allclose(q[[3, 4]], q2)
    assert np.allclose(v, 0.0, atol=1e-12) and np.allclose(a, 0.0, atol=1e-12)
    # the quintic profile between waypoints
    tau = np.linspace(0.0, 1.5, 31)
    q, v, a = sample(traj, 2.0 + tau[:-1])
    s = tau[:-1, None] / 1.5
    dq = np.subtract(q2, q1)
    assert np.allclose(q, q1 + dq * (10 * s**3 - 15 * s**4 + 6 * s**5), atol=1e-12)
    assert np.allclose(v, dq / 1.5 * (30 * s**2 - 60 * s**3 + 30 * s**4), atol=1e-12)
    assert np.allclose(a, dq / 1.5**2 * (60 * s - 180 * s**2 + 120 * s**3), atol=1e-12)


def test_no_blend_accepts_start_at_zero_and_one_waypoint(tmp_path):
    traj = load_trajectory(str(_write(tmp_path, [_wp(0), _wp(1.0, [0.1] * 6)])))
    assert traj.segments[0][0].t_start == 0.0 and traj.t_end == pytest.approx(1.0)
    single = load_trajectory(str(_write(tmp_path, [_wp(0.0, [0.2] * 6)], name="one.toml")))
    q, v, _ = sample(single, np.array([0.0, 1.0]))
    assert np.allclose(q, 0.2) and np.all(v == 0.0)


BLEND = "blend = 0.5"
OK2 = [_wp(0.5), _wp(1.5, [0.5] + [0.0] * 5)]

BAD_CASES = {
    # id: (header, waypoints, expected fragments, names a waypoint)
    "bad toml": ("blend = = 1", OK2, ["traj.toml"], None),
    "no waypoints": ("blend = 0.5", [], ["no waypoints"], None),
    "empty waypoint list": ("waypoint = []", [], ["no waypoints"], None),
    "waypoint not tables": ("waypoint = [1, 2]", [], ["[[waypoint]]"], None),
    "unknown top key": ("blnd = 0.5", OK2, ["unknown", "blnd"], None),
    "unknown waypoint key": ("", [{"t": 0.5, "q": ZERO6, "v": 1}], ["unknown", "v"], 1),
    "missing t": ("", [_wp(0.5), {"q": ZERO6}], ["missing 't'"], 2),
    "missing q": ("", [_wp(0.5), {"t": 1.0}], ["missing 'q'"], 2),
    "t not a number": ("", [_wp(0.5), _wp('"1.0"')], ["t must be a number"], 2),
    "t bool": ("", [_wp(0.5), _wp("true")], ["t must be a number"], 2),
    "t nan": ("", [_wp(0.5), _wp("nan")], ["finite"], 2),
    "t inf": ("", [_wp(0.5), _wp("inf")], ["finite"], 2),
    "q string": ("", [_wp(0.5), _wp(1.0, [0, '"a"', 0, 0, 0, 0])], ["joint 2", "number"], 2),
    "q bool": ("", [_wp(0.5), _wp(1.0, [0, 0, "false", 0, 0, 0])], ["joint 3", "number"], 2),
    "q inf": ("", [_wp(0.5), _wp(1.0, [0, 0, 0, "-inf", 0, 0])], ["joint 4", "finite"], 2),
    "q nan": ("", [_wp(0.5), _wp(1.0, [0, 0, 0, 0, "nan", 0])], ["joint 5", "finite"], 2),
    "q five values": ("", [_wp(0.5), _wp(1.0, [0.0] * 5)], ["6 angles"], 2),
    "q seven values": ("", [_wp(0.5), _wp(1.0, [0.0] * 7)], ["6 angles"], 2),
    "q not a list": ("", [_wp(0.5), {"t": 1.0, "q": 0.0}], ["6 angles"], 2),
    "t equal": ("", [_wp(0.5), _wp(1.0), _wp(1.0)], ["0.001 s after waypoint 2's t (1.0 s)"], 3),
    "t decreasing": ("", [_wp(0.5), _wp(2.0), _wp(1.0)], ["after waypoint 2's t"], 3),
    "t 1e-70 apart": ("", [_wp("1e-70"), _wp("2e-70")], ["0.001 s after waypoint 1"], 2),
    "t negative": ("", [_wp(-0.5), _wp(1.0)], ["in [0, 3600] s"], 1),
    "t 1e7": ("", [_wp(0.5), _wp("1e7")], ["in [0, 3600] s"], 2),
    "blend zero": ("blend = 0", OK2, ["blend must be in [0.001, 60] s"], None),
    "blend negative": ("blend = -0.5", OK2, ["blend must be in"], None),
    "blend 1e-200": ("blend = 1e-200", OK2, ["blend must be in"], None),
    "blend inf": ("blend = inf", OK2, ["blend", "finite"], None),
    "blend nan": ("blend = nan", OK2, ["blend", "finite"], None),
    "blend bool": ("blend = true", OK2, ["blend must be a number"], None),
    "first before blend/2": (BLEND, [_wp(0.2), _wp(1.5)], ["blend/2", "before t = 0"], 1),
    "segment shorter than blend": (
        BLEND,
        [_wp(0.5), _wp(1.5), _wp(1.9)],
        ["from waypoint 2", "shorter than the blend"],
        3,
    ),
    "angle outside range": ("", [_wp(0.5), _wp(2.0, [0, 0, 1.6, 0, 0, 0])], ["joint 3", "[-1.5, 1.5]"], 2),
    "angle below range": (BLEND, [_wp(0.5), _wp(3.0, [-2.9, 0, 0, 0, 0, 0])], ["joint 1", "[-2.8, 2.8]"], 2),
    "blend too hard": (
        BLEND,
        [_wp(0.5), _wp(1.0, [0, 2.0, 0, 0, 0, 0])],
        ["joint 2", "peak acceleration 12 rad/s²", "10 rad/s²"],
        1,
    ),
    "quintic too hard": (
        "",
        [_wp(0.5), _wp(1.0, [0, 0, 0, 0.5, 0, 0])],
        ["waypoint 1 to 2", "joint 4", "peak acceleration 11.55 rad/s²"],
        1,
    ),
    "name not string": ("name = 3", OK2, ["name must be letters"], None),
    "name with a path": ('name = "../../etc/x"', OK2, ["name must be letters", "no path"], None),
    "too many waypoints": ("", [_wp(0.5 + 0.01 * i) for i in range(10_001)], ["at most 10000"], None),
}


@pytest.mark.parametrize("case", list(BAD_CASES), ids=list(BAD_CASES))
def test_bad_file_raises_one_line_error(tmp_path, case):
    header, waypoints, fragments, waypoint = BAD_CASES[case]
    path = _write(tmp_path, waypoints, header)
    with pytest.raises(TrajectoryError) as err:
        load_trajectory(str(path))
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(str(path))
    for fragment in fragments:
        assert fragment in msg, msg
    if waypoint is not None:
        assert f"waypoint {waypoint}" in msg, msg


def test_unreadable_file_raises(tmp_path):
    for path in (tmp_path / "missing.toml", tmp_path):
        with pytest.raises(TrajectoryError) as err:
            load_trajectory(str(path))
        assert "\n" not in str(err.value) and str(path) in str(err.value)
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(TrajectoryError):
        load_trajectory(str(binary))


def test_errors_are_value_errors():
    assert issubclass(TrajectoryError, ValueError)
    assert math.isclose(MAX_JOINT_ACCELERATION, 10.0)


def test_a_cut_is_the_paths_window_retimed_with_every_piece_reexpanded(tmp_path):
    v1 = load_trajectory("V1")
    path = tmp_path / "path.toml"  # V1's via-points without the cut
    text = (TRAJECTORY_FILES / "v1.toml").read_text()
    path.write_text(text.replace("cut = [0.6, 1.05]", ""))
    full = load_trajectory(path)
    t = np.linspace(0.0, v1.t_end - 1e-9, 157)
    for a, b in zip(sample(v1, t), sample(full, t + 0.6), strict=True):
        np.testing.assert_allclose(a, b, atol=1e-9)
    assert v1.t_end == pytest.approx(0.45)
    np.testing.assert_allclose(v1.q_start, sample(full, np.array([0.6]))[0][0])
    for segs in v1.segments:  # a piece of a quintic (all six coefficients) and the next segment
        assert len(segs) == 2 and segs[0].t_start == 0.0 and segs[1].t_start == pytest.approx(0.4)
        assert all(c != 0 for c in segs[0].coeffs)


@pytest.mark.parametrize("cut", ["[0.5]", "[0.7, 0.6]", "[-0.1, 0.5]", "[0.1, 9.0]", "[0.1, nan]", '"a"'])
def test_a_bad_cut_is_one_clear_error(tmp_path, cut):
    path = tmp_path / "bad.toml"
    path.write_text((TRAJECTORY_FILES / "v1.toml").read_text().replace("cut = [0.6, 1.05]", f"cut = {cut}"))
    with pytest.raises(TrajectoryError, match="cut"):
        load_trajectory(path)
