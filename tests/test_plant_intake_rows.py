"""The plant's record is one table (plant_sim.records.PlantRecorder): a sample and a usable
command are each written straight into their row (one struct.pack_into), and the record holds
the same values as writes field by field through its columns would; the columns are the
table's views, with the fields' shapes and kinds; an older tick's input goes into its own row."""

import io
import math

import numpy as np

from bus.model.config import SimConfig
from bus.node import ROW_BATCH, Recorder
from bus.wire.messages import FLAG_FALLBACK, FLAG_SATURATED
from plant_sim.commands import CommandIntake, addressee
from plant_sim.plant import Plant
from plant_sim.records import COMMAND_FIELDS, PLANT_FIELDS, SAMPLE_FIELDS, PlantRecorder
from plant_sim.watchdog import AmplifierWatchdog

SIM = SimConfig()
T = SIM.period


def _intake() -> tuple[CommandIntake, PlantRecorder]:
    plant = Plant(SIM)
    intake = CommandIntake(SIM, False, plant, AmplifierWatchdog(SIM.safety.watchdog_ticks), {})
    intake.counters.update(dict.fromkeys(("commands", "stale_commands", "late_commands", "bad_commands"), 0))
    return intake, PlantRecorder(10)


def _take(intake, rec, j: int, kc: int, k: int, tau: float, recv_ns: int, flags: int = 0) -> None:
    """Joint j's COMMAND of tick kc (τ, flags, sent 100 ns before recv_ns) into the intake at tick k."""
    j, kc, corrupt = addressee(j, j, kc, kc * T, kc * T, T, 0, intake.newest_cmd_tick, k)
    times = (kc * T, kc * T, recv_ns - 100, recv_ns)
    intake.take(j, kc, corrupt, tau, flags, times, k, rec, 0, 0.9 * T, lambda: recv_ns + 7)


def test_a_ticks_inputs_are_in_the_record_as_each_is_taken():
    intake, rec = _intake()
    intake.new_tick(0, rec)
    for j in range(6):
        _take(intake, rec, j, 0, 0, 0.01 * (j + 1), 1_000 + j, FLAG_FALLBACK if j == 2 else 0)
        assert rec["tau"][0, j] == 0.01 * (j + 1) and np.isnan(rec["tau"][0, j + 1 :]).all()
    assert rec["cmd_recv_ns"][0].tolist() == [1_000 + j for j in range(6)]
    assert rec["applied_ns"][0].tolist() == [1_007 + j for j in range(6)]
    assert rec["fallback"][0].tolist() == [0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    assert rec["saturated"][0].tolist() == [0.0] * 6 and rec["late"][0].tolist() == [0.0] * 6
    assert rec["cmd_latency_ns"][0].tolist() == [100] * 6
    assert rec["apply_substep"][0].tolist() == [1.0] * 6  # (the substep after its arrival)
    assert np.isnan(rec["lost"][0]).all() and np.isnan(rec["bad"][0]).all()  # untouched stay unfilled
    assert np.isnan(rec["tau"][1]).all() and (rec["cmd_recv_ns"][1] == -1).all()


def test_an_older_ticks_input_goes_into_its_own_row_and_a_rare_one_field_by_field():
    intake, rec = _intake()
    rec["publish_ns"][:2] = 0, 2_000_000
    intake.new_tick(0, rec)
    _take(intake, rec, 0, 0, 0, 0.05, 1_000)
    intake.new_tick(1, rec)
    _take(intake, rec, 1, 0, 1, 0.025, 2_000_100)  # joint 2's command of tick 0, late
    assert rec["tau"][0, :2].tolist() == [0.05, 0.025] and rec["late"][0].tolist()[:2] == [0.0, 1.0]
    assert math.isnan(rec["tau"][1, 1])
    _take(intake, rec, 3, 1, 1, math.nan, 2_000_200)  # not finite: held (0 N·m so far), bad
    assert rec["bad"][1, 3] == 1.0 and rec["tau"][1, 3] == 0.0 and rec["cmd_recv_ns"][1, 3] == 2_000_200
    assert math.isnan(rec["late"][1, 3]) and rec["applied_ns"][1, 3] == -1


def test_a_sample_and_a_command_written_in_place_are_what_field_by_field_writes_make():
    rng = np.random.default_rng(0)
    packed, by_field = PlantRecorder(4), PlantRecorder(4)
    q, v, q_meas, v_meas = (rng.normal(size=6) for _ in range(4))
    braked = [False, True, False, False, True, False]
    packed.sample(2, q, v, q_meas, braked, 123_456, 78, math.nan, v_meas)
    packed.sample(3, q, v, q_meas, braked, 9, -1, 1.0, None)  # no tachometer: v_meas unfilled
    for k, late_ns, overrun, vm in ((2, 78, math.nan, v_meas), (3, -1, 1.0, None)):
        a = by_field.arrays
        a["q"][k], a["v"][k], a["q_meas"][k], a["braked"][k] = q, v, q_meas, braked
        a["publish_ns"][k] = 123_456 if k == 2 else 9
        a["wake_late_ns"][k], a["overrun"][k] = late_ns, overrun
        if vm is not None:
            a["v_meas"][k] = vm
    cell = (1_000, 55, 1_009, -2.5, 3, 1.0, 0.0, 1.0)
    packed.command(2, 4, *cell)
    for name, value in zip(COMMAND_FIELDS, cell, strict=False):  # (lost, bad: unfilled)
        by_field.arrays[name][2, 4] = value
    for name in PLANT_FIELDS:
        assert np.array_equal(packed[name], by_field[name], equal_nan=True), name


def test_the_columns_are_the_tables_views_with_the_fields_shapes_and_kinds_and_save_as_such():
    rec = PlantRecorder(7)
    assert set(rec.arrays) == set(PLANT_FIELDS) == {*SAMPLE_FIELDS, *COMMAND_FIELDS}
    for name, shape in PLANT_FIELDS.items():
        column = rec[name]
        assert column.shape == (7, *shape) and column.base is not None, name  # a view of the table
        assert column.dtype == (np.int64 if name.endswith("_ns") else np.float64), name
        assert (column == -1).all() if name.endswith("_ns") else np.isnan(column).all(), name
    rec["tau"][5, 1] = 4.0  # a write through a column is the table's
    assert rec.table["commands"]["tau"][5, 1] == 4.0
    saved = np.load(io.BytesIO(rec.npz_bytes(ticks=7)))
    assert saved["tau"][5, 1] == 4.0 and saved["q"].shape == (7, 6) and int(saved["meta_ticks"]) == 7


def test_a_recorders_kept_rows_reach_the_arrays_by_the_batch_or_at_any_read_first():
    """bus.node.Recorder (the dynamics server's, a joint's partial rows): rows kept as tuples go
    into the arrays every ROW_BATCH, or at a read through rec[name] first; a write through
    rec[name] after them stands."""
    rec = Recorder(ROW_BATCH + 10, PLANT_FIELDS)
    for k in range(ROW_BATCH - 1):
        rec.keep(("publish_ns", "tau"), (k, 1_000 + k, [0.5 * k] * 6))
    assert (rec.arrays["publish_ns"] == -1).all()  # kept, not yet written
    rec.keep(("publish_ns", "tau"), (ROW_BATCH - 1, 1_000 + ROW_BATCH - 1, [0.5] * 6))
    assert rec.arrays["publish_ns"][:ROW_BATCH].tolist() == [1_000 + k for k in range(ROW_BATCH)]
    rec.keep(("publish_ns", "tau"), (ROW_BATCH, 7, [1.5] * 6))
    rec["tau"][ROW_BATCH, 0] = -1.0  # the read first puts the kept row in; then this write stands
    assert rec["tau"][ROW_BATCH].tolist() == [-1.0] + [1.5] * 5 and rec["publish_ns"][ROW_BATCH] == 7


def test_take_marks_saturated_and_counts_fallbacks_per_joint():
    intake, rec = _intake()
    intake.new_tick(0, rec)
    _take(intake, rec, 5, 0, 0, 0.5, 1_000, FLAG_SATURATED | FLAG_FALLBACK)
    assert rec["saturated"][0, 5] == 1.0 and rec["fallback"][0, 5] == 1.0
    assert intake.fallbacks_per_joint.tolist() == [0, 0, 0, 0, 0, 1]
