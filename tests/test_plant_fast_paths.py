"""The plant's realtime fast paths do what the general ones do, to the bit: a current-tick
COMMAND through CommandIntake.take_current (PlantNode.handle's common case) leaves the same
event, records, counters and watchdog as through `take`, and declines (doing nothing) what
`take` must judge; Plant.advance's plain path (no stop, no brake: one mj_step a stretch, Python
floats) integrates as the substep-by-substep path does."""

import math
import random

import mujoco
import numpy as np

from bus.model.config import SimConfig
from bus.wire.messages import FLAG_FALLBACK, FLAG_SATURATED
from plant_sim.commands import CommandIntake, addressee
from plant_sim.plant import Plant
from plant_sim.records import PLANT_FIELDS, PlantRecorder
from plant_sim.watchdog import AmplifierWatchdog

SIM = SimConfig()
T = SIM.period
DEADLINE = 0.9 * T


def _intake() -> tuple[CommandIntake, PlantRecorder]:
    counters = dict.fromkeys(("commands", "stale_commands", "late_commands", "bad_commands"), 0)
    intake = CommandIntake(SIM, False, Plant(SIM), AmplifierWatchdog(SIM.safety.watchdog_ticks), counters)
    return intake, PlantRecorder(20)


def _inputs(seed: int) -> list[tuple[int, int, float, int, int, int]]:
    """Ticks 0..9: each joint's command (j, k, τ, flags, send_ns, recv_ns), some late, some
    beyond the torque limit, some flagged, one not finite, one a duplicate (stale)."""
    rng = random.Random(seed)
    out = []
    for k in range(10):
        for j in rng.sample(range(6), 6):
            tau = rng.uniform(-400.0, 400.0) if rng.random() < 0.3 else rng.uniform(-5.0, 5.0)
            flags = rng.choice((0, 0, FLAG_FALLBACK, FLAG_SATURATED))
            recv = k * 2_000_000 + rng.randrange(0, 2_400_000)  # up to 1.2 T after the sample: late too
            out.append((j, k, tau, flags, recv - rng.randrange(0, 500_000), recv))
    j7, k7, _, _, _, recv7 = out[7]  # (tick 1's): its joint's first input of tick 1 not finite
    out.insert(7, (j7, k7, math.nan, 0, recv7 - 20, recv7 - 10))  # for `take` to judge; then stale
    out.insert(9, out[8])  # a duplicate: stale
    return out


def _run(fast: bool, seed: int) -> tuple[CommandIntake, PlantRecorder, list[bool]]:
    intake, rec = _intake()
    taken_fast = []
    k_now = -1
    for j, k, tau, flags, send_ns, recv_ns in _inputs(seed):
        if k != k_now:
            k_now = k
            intake.new_tick(k, rec)
            intake.events(k)  # (the period's events out, as the plant's advance takes them)
        last_publish = k * 2_000_000
        done = fast and intake.take_current(
            j, k, tau, flags, (send_ns, recv_ns, last_publish), DEADLINE, lambda r=recv_ns: r + 7
        )
        taken_fast.append(done)
        if not done:
            j2, kc, corrupt = addressee(j, j, k, k * T, k * T + 1e-4, T, 0, intake.newest_cmd_tick, k)
            times = (k * T, k * T + 1e-4, send_ns, recv_ns)
            intake.take(
                j2, kc, corrupt, tau, flags, times, k, rec, last_publish, DEADLINE, lambda r=recv_ns: r + 7
            )
    return intake, rec, taken_fast


def test_take_current_takes_a_current_command_as_take_does_and_declines_the_rest():
    for seed in range(5):
        slow, rec_slow, _ = _run(False, seed)
        fast, rec_fast, taken = _run(True, seed)
        assert sum(taken) >= 50 and not all(taken)  # the common case fast, the NaN and the duplicate not
        for name in PLANT_FIELDS:
            assert np.array_equal(rec_slow[name], rec_fast[name], equal_nan=True), name
        assert slow.counters == fast.counters and slow.counters["late_commands"] > 0
        assert slow.pending == fast.pending and slow.last_tau == fast.last_tau
        assert slow.newest_cmd_tick == fast.newest_cmd_tick and slow.got == fast.got
        assert slow.watchdog.newest_usable == fast.watchdog.newest_usable
        assert slow.fallbacks_per_joint.tolist() == fast.fallbacks_per_joint.tolist()


def test_take_current_declines_a_braked_axis_and_an_older_tick():
    intake, rec = _intake()
    intake.new_tick(3, rec)
    intake.plant.engage_brake(2)
    assert not intake.take_current(2, 3, 1.0, 0, (0, 10, 0), DEADLINE, lambda: 11)
    assert not intake.take_current(1, 2, 1.0, 0, (0, 10, 0), DEADLINE, lambda: 11)  # not the row's tick
    assert intake.counters["commands"] == 0 and intake.pending == [[] for _ in range(6)]
    assert intake.take_current(1, 3, 1.0, 0, (0, 10, 0), DEADLINE, lambda: 11)
    assert not intake.take_current(1, 3, 2.0, 0, (0, 12, 0), DEADLINE, lambda: 13)  # its second: stale


def _substep_by_substep(plant: Plant, events: list[list[tuple[int, float]]]) -> None:
    """The general path's physics, as advance() runs it when an axis is braked (none here):
    the events' held torques substep by substep, one mj_step each."""
    n = plant.config.substeps_per_tick
    held = plant.tau_held
    total = np.zeros(6)
    pending = [list(e) for e in events]
    for i in range(n):
        for j in range(6):
            while pending[j] and pending[j][0][0] <= i:
                held[j] = plant.clamp_one(j, pending[j].pop(0)[1])
        plant.data.ctrl[:] = held
        total += held
        mujoco.mj_step(plant.model, plant.data)
    plant._tau_held[:] = held
    plant._tau_applied[:] = total / n


def test_the_plain_advance_integrates_as_substep_by_substep():
    rng = random.Random(3)
    a, b = Plant(SIM), Plant(SIM)
    n = SIM.substeps_per_tick
    for _ in range(200):
        d = a.data
        events = [
            sorted(
                (rng.randrange(0, n), float(d.qfrc_bias[j] - 30 * d.qpos[j]) + rng.uniform(-500, 500))
                for _ in range(rng.randrange(0, 3))
            )
            for j in range(6)
        ]
        if rng.random() < 0.05:
            events[rng.randrange(6)] = [(1, math.inf)]  # non-finite: 0 N·m (clamp_one)
        a.advance(events)
        _substep_by_substep(b, events)
        assert np.array_equal(a.data.qpos, b.data.qpos) and np.array_equal(a.data.qvel, b.data.qvel)
        assert np.array_equal(a.tau_applied, b.tau_applied) and np.array_equal(a.tau_held, b.tau_held)
