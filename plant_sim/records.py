"""The plant's record (plant.npz): its fields, per tick, in one table written in place.

Per tick k (a row; (6,) fields per joint, floats NaN and *_ns −1 where nothing was written):

  the sample   true q (rad), v (rad/s), q_meas (rad, the encoders'), v_meas (rad/s, with a
               tachometer only), "braked" (1 per axis braked at the sample), publish_ns (the
               sample's publish instant, CLOCK_MONOTONIC ns), wake_late_ns (how late the
               plant's wake-up for it came), overrun (1 where that was an overrun)
  the inputs   COMMAND_FIELDS per joint, of the input taken as joint j's of tick k
               (plant_sim.commands): cmd_recv_ns, cmd_latency_ns (its hop), applied_ns, "tau" (N·m
               taken into the amplifier), apply_substep, late, fallback, saturated, lost, bad

`PlantRecorder` holds them as one numpy table (a row: the sample's fields, then six command
cells, each joint's fields side by side), its `arrays` the table's columns (views: rec[name]
reads and writes the table). The tick path writes a sample (`sample`) and a usable command
(`command`) each with one struct.pack_into straight into its place: no kept tuple, no flush
(bus.node.Recorder's batches cost the plant a numpy conversion per column and batch).
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np

from bus.node import Recorder, field_code

#: a joint's input fields, of one command cell (the intake's: plant_sim.commands)
COMMAND_FIELDS = (
    "cmd_recv_ns",
    "cmd_latency_ns",
    "applied_ns",
    "tau",
    "apply_substep",
    "late",
    "fallback",
    "saturated",
    "lost",
    "bad",
)
#: the sample's fields, in a row's order (v_meas last: written only with a tachometer)
SAMPLE_FIELDS = ("q", "v", "q_meas", "braked", "publish_ns", "wake_late_ns", "overrun", "v_meas")

PLANT_FIELDS: dict[str, tuple[int, ...]] = {
    **{f: () if f in ("publish_ns", "wake_late_ns", "overrun") else (6,) for f in SAMPLE_FIELDS},
    **{f: (6,) for f in COMMAND_FIELDS},
}


#: a command cell's bytes, and a sample's (without v_meas, then v_meas alone)
COMMAND_CELL = struct.Struct("<" + "".join(field_code(f) for f in COMMAND_FIELDS))
_SAMPLE_FORMAT = "".join(field_code(f) * (PLANT_FIELDS[f] or (1,))[0] for f in SAMPLE_FIELDS[:-1])
SAMPLE_PART = struct.Struct("<" + _SAMPLE_FORMAT)
V_MEAS_PART = struct.Struct("<6d")
V_MEAS_AT = SAMPLE_PART.size  # v_meas's byte offset in a row
COMMANDS_AT = V_MEAS_AT + V_MEAS_PART.size  # the first command cell's


class PlantRecorder(Recorder):
    """PLANT_FIELDS of `n_ticks` rows in one table (module docstring), allocated at configure."""

    def __init__(self, n_ticks: int):
        super().__init__(n_ticks, {})
        cell = np.dtype([(f, "<" + field_code(f)) for f in COMMAND_FIELDS])  # int64 or float64
        sample = [(f, "<" + field_code(f), PLANT_FIELDS[f]) for f in SAMPLE_FIELDS]
        dtype = np.dtype([*sample, ("commands", cell, (6,))])
        assert dtype.itemsize == COMMANDS_AT + 6 * COMMAND_CELL.size  # (packed: the structs' layout)
        self.table = np.empty(n_ticks, dtype)
        columns: dict[str, Any] = {f: self.table[f] for f in SAMPLE_FIELDS}
        columns.update({f: self.table["commands"][f] for f in COMMAND_FIELDS})
        for name, column in columns.items():
            column[...] = -1 if field_code(name) == "q" else np.nan  # unfilled
        self.arrays = columns  # rec[name]: the table's column (a view)
        self._bytes = self.table.view(np.uint8).data  # (struct.pack_into's buffer)
        self._itemsize = dtype.itemsize

    def sample(
        self,
        k: int,
        q: np.ndarray,
        v: np.ndarray,
        q_meas: np.ndarray,
        braked: list[bool],
        publish_ns: int,
        wake_late_ns: int,
        overrun: float,
        v_meas: np.ndarray | None,
    ) -> None:
        """Row k's sample (module docstring), written in place; v_meas None: left unfilled."""
        at = k * self._itemsize
        values = (*q.tolist(), *v.tolist(), *q_meas.tolist(), *braked)
        SAMPLE_PART.pack_into(self._bytes, at, *values, publish_ns, wake_late_ns, overrun)
        if v_meas is not None:
            V_MEAS_PART.pack_into(self._bytes, at + V_MEAS_AT, *v_meas.tolist())

    def command(
        self,
        k: int,
        j: int,
        recv_ns: int,
        latency_ns: int,
        applied_ns: int,
        tau: float,
        apply_substep: int,
        late: float,
        fallback: float,
        saturated: float,
    ) -> None:
        """Joint j's usable command of tick k, its cell whole (lost, bad: unfilled), in place."""
        COMMAND_CELL.pack_into(
            self._bytes,
            k * self._itemsize + COMMANDS_AT + j * COMMAND_CELL.size,
            recv_ns,
            latency_ns,
            applied_ns,
            tau,
            apply_substep,
            late,
            fallback,
            saturated,
            np.nan,
            np.nan,
        )
