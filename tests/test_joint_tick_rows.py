"""A joint's tick writes its row whole (JointRecorder.row: the sample, the τ's arrival and the
command in one kept write) and clamps τ inline: the same record as the three writes it stands
for, the same command as JointController.torque_command, whatever comes (τ in range, beyond the
limit, NaN, ±inf, no τ at all, a τ after the deadline)."""

from __future__ import annotations

import math
import random

import numpy as np
import pytest

from bench.joint_tick import active_joint
from bus.wire import messages as m
from joint_controllers.controller import JointState
from joint_controllers.records import JOINT_FIELDS, JointRecorder


def test_a_row_whole_is_the_three_writes_it_stands_for():
    rng = random.Random(7)
    whole, apart = JointRecorder(40), JointRecorder(40)
    for k in range(0, 40, 2):  # (odd rows never written: NaN and -1 in both)
        st = JointState(k, k * 0.002, *(rng.uniform(-1, 1) for _ in range(8)))
        sample = (k, st, 1_000_000 + k, rng.choice([0, 999_000 + k]))
        torque = rng.choice([None, (k, 1_200_000 + k, rng.choice([0, 1_100_000 + k]))])
        command = (rng.uniform(-5, 5), rng.random() < 0.3, rng.random() < 0.3, 1_300_000 + k)
        whole.row(sample, torque, *command)
        apart.sample(*sample)
        if torque is not None:
            apart.torque(*torque)
        apart.command(k, *command)
    for name in JOINT_FIELDS:
        np.testing.assert_array_equal(whole[name], apart[name], err_msg=name)


def drive(node, taus: list[float | None]) -> list[m.CommandMsg]:
    """Tick k's sample, then (unless taus[k] is None) τ(k) = taus[k] for every joint; τ(k) of a
    None row comes one tick late. The joint's commands, decoded."""
    sent: list[m.CommandMsg] = []
    put = node.command_pub.put
    node.command_pub.put = lambda payload: (sent.append(m.decode(payload)), put(payload))
    late = None
    for k, tau in enumerate(taus):
        t = k * node.sim.period
        node.handle(
            node.keys.sample, m.encode_sample(k, t, t, 5, [0] * 6, [1e-4 * k] * 6, [math.nan] * 6), 10
        )
        if late is not None:
            node.handle(node.keys.torque, m.encode_torque(late, t, t, 6, [0.5] * 6, 0), 20)
            late = None
        if tau is None:
            late = k
        else:
            node.handle(node.keys.torque, m.encode_torque(k, t, t, 6, [tau] * 6, 0), 30)
    return sent


@pytest.mark.parametrize("joint", [0, 5])
def test_the_tick_records_and_commands_what_the_three_writes_and_the_clamp_did(joint, monkeypatch):
    limit = None
    taus: list[float | None] = []
    rng = random.Random(joint)
    runs = {}
    for way in ("whole", "apart"):
        node = active_joint(0.002, 60, hub=f"test-joint-rows-{joint}-{way}", joint=joint)
        limit = node.controller.tau_max
        if not taus:
            special = [limit, -limit, 1.5 * limit, -3 * limit, math.nan, math.inf, -math.inf, None, 0.0]
            taus = [rng.choice([*special, rng.uniform(-limit, limit)]) for _ in range(59)]
        if way == "apart":  # the row as the three writes it stands for
            rec = node.rec

            def apart(sample, torque, tau, fallback, saturated, sent_ns, rec=rec):
                rec.sample(*sample)
                if torque is not None:
                    rec.torque(*torque)
                rec.command(sample[0], tau, fallback, saturated, sent_ns)

            monkeypatch.setattr(rec, "row", apart)
        sent = drive(node, taus)
        runs[way] = (sent, {name: node.rec[name].copy() for name in JOINT_FIELDS}, node)
    (sent, rows, node), (_, rows_apart, _) = runs["whole"], runs["apart"]
    for name in JOINT_FIELDS:  # (the send time is the clock's: that it is there, in both)
        a, b = rows[name], rows_apart[name]
        if name == "command_sent_ns":
            a, b = a > 0, b > 0
        np.testing.assert_array_equal(a, b, err_msg=name)
    by_tick = {c.header.k: c for c in sent}
    for k, tau in enumerate(taus[:-1]):
        c = by_tick[k]
        if tau is None or not math.isfinite(tau):  # the fallback J u, clamped
            assert c.flags & m.FLAG_FALLBACK
            want = node.controller.torque_command(float(rows["tau_ijc"][k]))
        else:
            assert not c.flags & m.FLAG_FALLBACK
            want = node.controller.torque_command(tau)
        assert (c.tau, bool(c.flags & m.FLAG_SATURATED)) == want, (k, tau)
    missing = [k for k, tau in enumerate(taus[:-1]) if tau is None]
    assert missing and rows["late_torque"][missing].tolist() == [1.0] * len(missing)
    for _, _, n in runs.values():
        n.close()
