"""The intake records the current tick's inputs in Python lists and writes them into the plant
record in one go when the next tick begins (or the run ends): the record holds the same values
as if each had been written at once; an older tick's input goes straight in."""

import math

import numpy as np

from bus.model.config import SimConfig
from bus.node import Recorder
from bus.wire.messages import FLAG_FALLBACK
from plant_sim.commands import COMMAND_FIELDS, CommandIntake, addressee
from plant_sim.node import PLANT_FIELDS
from plant_sim.plant import Plant
from plant_sim.watchdog import AmplifierWatchdog

SIM = SimConfig()
T = SIM.period


def _intake() -> tuple[CommandIntake, Recorder]:
    plant = Plant(SIM)
    intake = CommandIntake(SIM, False, plant, AmplifierWatchdog(SIM.safety.watchdog_ticks), {})
    intake.counters.update(dict.fromkeys(("commands", "stale_commands", "late_commands"), 0))
    return intake, Recorder(10, PLANT_FIELDS)


def _take(intake, rec, j: int, kc: int, k: int, tau: float, recv_ns: int, flags: int = 0) -> None:
    """Joint j's COMMAND of tick kc (τ, flags, sent 100 ns before recv_ns) into the intake at tick k."""
    j, kc, corrupt = addressee(j, j, kc, kc * T, kc * T, T, 0, intake.newest_cmd_tick, k)
    times = (kc * T, kc * T, recv_ns - 100, recv_ns)
    intake.take(j, kc, corrupt, tau, flags, times, k, rec, 0, 0.9 * T, lambda: recv_ns + 7)


def test_a_ticks_inputs_reach_the_record_when_the_next_tick_begins():
    intake, rec = _intake()
    intake.new_tick(0, rec)
    for j in range(6):
        _take(intake, rec, j, 0, 0, 0.01 * (j + 1), 1_000 + j, FLAG_FALLBACK if j == 2 else 0)
    assert np.isnan(rec["tau"][0]).all()  # held in the row, not yet in the record
    intake.new_tick(1, rec)
    assert rec["tau"][0].tolist() == [0.01 * (j + 1) for j in range(6)]
    assert rec["cmd_recv_ns"][0].tolist() == [1_000 + j for j in range(6)]
    assert rec["applied_ns"][0].tolist() == [1_007 + j for j in range(6)]
    assert rec["fallback"][0].tolist() == [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    assert rec["cmd_latency_ns"][0].tolist() == [100] * 6
    assert np.isnan(rec["lost"][0]).all() and np.isnan(rec["tau"][1]).all()  # untouched stay unfilled


def test_an_older_ticks_input_goes_straight_in_and_a_flush_leaves_what_was_written():
    intake, rec = _intake()
    rec["publish_ns"][:2] = 0, 2_000_000
    intake.new_tick(0, rec)
    _take(intake, rec, 0, 0, 0, 0.05, 1_000)
    intake.new_tick(1, rec)
    _take(intake, rec, 1, 0, 1, 0.025, 2_000_100)  # joint 2's command of tick 0, late: straight in
    assert rec["tau"][0, :2].tolist() == [0.05, 0.025] and rec["late"][0].tolist()[:2] == [0.0, 1.0]
    _take(intake, rec, 0, 1, 1, 0.075, 2_000_200)
    intake.flush(rec)  # the run ends (deactivate): tick 1's row in
    intake.flush(rec)  # and again: nothing is written over
    _take(intake, rec, 1, 1, 1, 0.0125, 2_000_300)  # after the flush: straight in
    assert rec["tau"][1, :2].tolist() == [0.075, 0.0125]
    assert [f for f in COMMAND_FIELDS if f not in PLANT_FIELDS] == []
    assert not math.isnan(rec["apply_substep"][1, 0])


def test_the_plants_record_is_flushed_by_the_plant_and_by_any_read_never_on_its_own():
    """The plant keeps a sample's and a tick's inputs (Recorder.keep) and flushes them itself
    after the sample's put (flush_when_full=False): kept rows reach the arrays then, or at any
    read through rec[name] first, and a write through rec[name] after them stands."""
    from bus.node import ROW_BATCH

    rec = Recorder(ROW_BATCH + 10, PLANT_FIELDS, flush_when_full=False)
    for k in range(ROW_BATCH + 5):
        rec.keep(("publish_ns", "tau"), (k, 1_000 + k, [0.5 * k] * 6))
    assert rec.full and (rec.arrays["publish_ns"] == -1).all()  # still kept: not on the tick path
    rec["tau"][3, 0] = -1.0  # a read first puts the kept rows in; then this write stands
    assert rec.arrays["publish_ns"][: ROW_BATCH + 5].tolist() == [1_000 + k for k in range(ROW_BATCH + 5)]
    assert rec["tau"][3].tolist() == [-1.0] + [1.5] * 5 and not rec.full
