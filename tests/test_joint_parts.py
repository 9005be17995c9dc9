"""The joint's pure parts, without a bus: the misses-in-a-row count and its warm-up (MissRow),
the plant's schedule (PlantSchedule), the warm start's bookkeeping (WarmStart), the trajectory
as it arrives (TrajectorySegments) and the rows (JointRecorder)."""

import io
import math

import numpy as np
import pytest

from bus.model.segments import Segment
from bus.wire import messages as m
from joint_controllers.controller import JointState
from joint_controllers.misses import WARM_MAX_S, WARM_ON_TIME, MissRow, PlantSchedule
from joint_controllers.records import JOINT_FIELDS, JointRecorder
from joint_controllers.trajectory import TrajectorySegments
from joint_controllers.warm_start import WarmStart

T0 = 10**12


def test_a_cold_row_counts_its_misses_apart_until_warm_on_time():
    row = MissRow(warm=False)
    row.sampled(T0)
    for _ in range(3):
        assert row.miss(T0, host_stalled=False) == "warmup_misses"
    assert row.consecutive == 0 and not row.warm
    for i in range(WARM_ON_TIME):
        assert not row.warm, i
        row.on_time()
    assert row.warm
    assert row.miss(T0, host_stalled=False) is None and row.miss(T0, host_stalled=False) is None
    assert row.consecutive == 2 and row.on_time_in_a_row == 0
    row.on_time()
    assert row.consecutive == 0


def test_a_row_is_warm_warm_max_s_after_its_first_sample():
    row = MissRow(warm=False)
    row.sampled(T0)
    row.sampled(T0 + 10**9)  # only the first sample starts the clock
    assert row.miss(T0 + round(WARM_MAX_S * 1e9) - 1, host_stalled=False) == "warmup_misses"
    assert row.miss(T0 + round(WARM_MAX_S * 1e9), host_stalled=False) is None
    assert row.warm and row.consecutive == 1


def test_a_host_stall_never_adds_to_the_row():
    row = MissRow(warm=True)
    assert row.miss(T0, host_stalled=True) == "stall_misses"
    assert row.consecutive == 0
    assert MissRow(warm=False).miss(T0, host_stalled=True) == "stall_misses"


def test_the_plant_schedule_is_the_earliest_send_and_a_late_send_is_overdue():
    period, threshold = 0.01, 2.0
    s = PlantSchedule(threshold, period)
    assert not s.overdue(T0 + 5 * 10**7, 0.05)  # tick 5 sent at its due time: t0 = T0
    assert s.t0_ns == T0
    assert not s.overdue(T0 + 6 * 10**7 + 2 * 10**7, 0.06)  # 2 T late: not more than 2 T
    assert s.overdue(T0 + 7 * 10**7 + 2 * 10**7 + 1, 0.07)  # just over
    assert not s.overdue(T0 - 10**6 + 8 * 10**7, 0.08) and s.t0_ns == T0 - 10**6  # earlier t0


def test_a_warm_start_names_its_start_once_and_a_late_naming_says_which_tick():
    assert WarmStart(lockstep=True, latest_start=100).base == 0
    ws = WarmStart(lockstep=False, latest_start=100)
    assert ws.base is None and ws.take(3) and ws.take(4)
    assert not ws.take(4) and not ws.take(2)  # handled already: never twice
    assert ws.name_start(10) is None and ws.base == 10
    assert ws.name_start(20) is None and ws.base == 10  # only the first naming counts
    late = WarmStart(lockstep=False, latest_start=100)
    assert late.take(11)
    assert late.name_start(11) == 11 and late.base == 11


def test_a_warm_start_sample_at_the_latest_start_tick_with_no_name_is_unnamed():
    """The plant names the start by bus.node.latest_start_tick at the latest (WARM_MAX_S, then
    the lead): a joint still without a name there has lost it, or it comes too late."""
    from bus.node import WARM_LEAD_TICKS, WARM_MAX_S, latest_start_tick

    assert latest_start_tick(0.002) == round(WARM_MAX_S / 0.002) + 25  # 50 ms lead: 25 ticks
    assert latest_start_tick(0.01) == round(WARM_MAX_S / 0.01) + WARM_LEAD_TICKS  # at least 10
    ws = WarmStart(lockstep=False, latest_start=latest_start_tick(0.002))
    assert not ws.unnamed(1024) and ws.unnamed(1025) and ws.unnamed(5000)
    ws.name_start(1030)
    assert not ws.unnamed(1029)  # named (late or not: name_start says)


def test_the_trajectory_is_complete_with_its_expected_segments_of_this_joint():
    first, second = Segment(1, 0.0, 1.0, (0.0,) * 6), Segment(1, 1.0, 1.0, (0.0,) * 6)
    traj = TrajectorySegments(1, expected=2)
    assert not traj.add(m.decode(m.encode_segment(Segment(0, 0.0, 1.0, (0.0,) * 6), 0, 2, 0)))  # joint 0's
    with pytest.raises(RuntimeError, match="has 0 of 2 trajectory segments"):
        traj.table()
    assert not traj.add(m.decode(m.encode_segment(second, 1, 2, 0)))
    assert traj.status() == {"segments": 1, "expected_segments": 2}
    assert traj.add(m.decode(m.encode_segment(first, 0, 2, 0)))
    assert len(traj.table().segments) == 2


def test_a_row_holds_its_sample_torque_and_command():
    rec = JointRecorder(3)
    assert set(rec.arrays) == set(JOINT_FIELDS)
    st = JointState(1, 0.01, 0.1, 0.11, 0.2, 0.12, 0.3, 0.4, 0.5, 0.6)
    rec.sample(1, st, recv_ns=1500, send_ns=1000)
    rec.torque(1, recv_ns=2500, send_ns=2000)
    rec.command(1, 0.7, fallback=True, saturated=False, sent_ns=3000)
    row = {name: rec[name][1] for name in JOINT_FIELDS}
    assert row["q"] == 0.1 and row["q_hat"] == 0.11 and row["v_hat"] == 0.2 and row["q_d"] == 0.12
    assert row["v_d"] == 0.3 and row["a_d"] == 0.4 and row["u"] == 0.5 and row["tau_ijc"] == 0.6
    assert row["sample_recv_ns"] == 1500 and row["sample_latency_ns"] == 500
    assert row["torque_recv_ns"] == 2500 and row["torque_latency_ns"] == 500
    assert row["tau"] == 0.7 and row["fallback"] == 1.0 and row["saturated"] == 0.0
    assert row["command_sent_ns"] == 3000 and math.isnan(row["late_torque"])
    assert np.isnan(rec["q"][[0, 2]]).all() and (rec["sample_recv_ns"][[0, 2]] == -1).all()
    live = m.decode(rec.live(0, 1, 0.01, 4000, saturated=False, fallback=True, misses=3))
    assert isinstance(live, m.LiveJointMsg) and live.header.k == 1 and live.tau == 0.7 and live.q == 0.1
    assert live.fallback and not live.saturated and live.deadline_misses == 3
    assert live.sample_latency_ns == 500 and live.torque_latency_ns == 500


def test_rows_kept_in_batches_are_in_the_record_whenever_it_is_read():
    """Writes are kept and go into the arrays ROW_BATCH rows at a time; a read (rec[name], the
    .npz) sees every write made, in a batch or not; rows never written stay unfilled."""
    from bus.node import ROW_BATCH

    n = 2 * ROW_BATCH + 10
    rec = JointRecorder(n + 1)
    for k in range(n):
        st = JointState(k, k * 0.002, 0.1 * k, 0.0, 0.2 * k, 0.0, 0.0, 0.0, 0.5, -0.5 * k)
        rec.sample(k, st, recv_ns=10_000 + k, send_ns=0 if k == 7 else 9_000 + k)
        if k % 3:
            rec.torque(k, recv_ns=20_000 + k, send_ns=19_000 + k)
        rec.command(k, 0.01 * k, fallback=k % 3 == 0, saturated=k == 5, sent_ns=30_000 + k)
    assert rec["q"][:n].tolist() == [0.1 * k for k in range(n)] and np.isnan(rec["q"][n])
    assert rec["tau_ijc"][:n].tolist() == [-0.5 * k for k in range(n)]
    assert rec["sample_latency_ns"][7] == m.LATENCY_NOT_MEASURED and rec["sample_latency_ns"][8] == 1_000
    assert [rec["torque_recv_ns"][k] == -1 for k in range(n)] == [k % 3 == 0 for k in range(n)]
    assert rec["fallback"][:n].tolist() == [float(k % 3 == 0) for k in range(n)]
    assert rec["saturated"][5] == 1.0 and rec["saturated"][:5].sum() == 0.0
    rec.sample(n, JointState(n, 0.0, 9.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0), recv_ns=1, send_ns=1)
    saved = np.load(io.BytesIO(rec.npz_bytes()))
    assert saved["q"][n] == 9.0 and saved["command_sent_ns"][n - 1] == 30_000 + n - 1
