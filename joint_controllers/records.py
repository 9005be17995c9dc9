"""A joint's records of a run: one row per trajectory tick, written from its tick path.

Row k holds the tick's sample (q measured, the filter's q̂ and v̂, the trajectory's q_d, v_d,
a_d, the commanded acceleration u and τ_IJC = J u), its torque's arrival (when τ(k) came), and
the command that went out (τ sent, fallback and saturation flags, send time). Units: rad, rad/s,
rad/s², N·m; times are CLOCK_MONOTONIC ns, latencies ns (bus.wire.messages.hop_latency_ns).
Sent as joint{j}.npz at deactivate (bus.node.RoleNode.send_telemetry).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from bus.node import Recorder
from bus.wire.messages import LATENCY_NOT_MEASURED, encode_live_joint
from joint_controllers.controller import JointState

JOINT_FIELDS: dict[str, tuple[int, ...]] = {
    "q": (),
    "q_hat": (),
    "v_hat": (),
    "q_d": (),
    "v_d": (),
    "a_d": (),
    "u": (),
    "tau_ijc": (),
    "tau": (),
    "fallback": (),
    "saturated": (),
    "late_torque": (),
    "sample_recv_ns": (),
    "sample_latency_ns": (),
    "torque_recv_ns": (),
    "torque_latency_ns": (),
    "command_sent_ns": (),
}

#: what each kind of write fills of its row, in the order of its tuple after k
SAMPLE_COLUMNS = (
    "q",
    "q_hat",
    "v_hat",
    "q_d",
    "v_d",
    "a_d",
    "u",
    "tau_ijc",
    "sample_recv_ns",
    "sample_latency_ns",
)
TORQUE_COLUMNS = ("torque_recv_ns", "torque_latency_ns")
COMMAND_COLUMNS = ("tau", "fallback", "saturated", "command_sent_ns")

#: rows kept as tuples before they go into the arrays, one numpy write per column (`flush`)
ROW_BATCH = 64


class JointRecorder(Recorder):
    """The JOINT_FIELDS of `n_ticks` rows, allocated at configure; the writes below fill row k
    in the loop, each once per tick. A write keeps its values as one tuple and every ROW_BATCH
    rows they go into the arrays together (`flush`): a numpy write of one value costs ~2 µs on
    the cold caches a tick finds (17 a tick), a column of a batch about as much. Reading the
    record (rec[name], npz_bytes) flushes first, so it always holds every write made."""

    def __init__(self, n_ticks: int):
        super().__init__(n_ticks, JOINT_FIELDS)
        self._kept: dict[tuple[str, ...], list[tuple[Any, ...]]] = {
            SAMPLE_COLUMNS: [],
            TORQUE_COLUMNS: [],
            COMMAND_COLUMNS: [],
        }
        self._samples, self._torques, self._commands = self._kept.values()

    def __getitem__(self, name: str) -> np.ndarray:
        self.flush()
        return self.arrays[name]

    def npz_bytes(self, **meta: Any) -> bytes:
        self.flush()
        return super().npz_bytes(**meta)

    def flush(self) -> None:
        """Write the rows kept into the arrays: per kind, one numpy write per column."""
        for columns, rows in self._kept.items():
            if rows:
                ks, *values = zip(*rows, strict=True)
                at = np.asarray(ks)
                for name, column in zip(columns, values, strict=True):
                    self.arrays[name][at] = column
                rows.clear()

    def sample(self, k: int, st: JointState, recv_ns: int, send_ns: int) -> None:
        """Row k's sample: the controller's result `st`, received at recv_ns, sent at send_ns
        (its latency recv_ns − send_ns: bus.wire.messages.hop_latency_ns)."""
        latency = recv_ns - send_ns if send_ns else LATENCY_NOT_MEASURED
        rows = self._samples
        rows.append((k, st[2], st[3], st[4], st[5], st[6], st[7], st[8], st[9], recv_ns, latency))
        if len(rows) >= ROW_BATCH:
            self.flush()

    def torque(self, k: int, recv_ns: int, send_ns: int) -> None:
        """Row k's τ(k) from the dynamics server: received at recv_ns, sent at send_ns."""
        self._torques.append((k, recv_ns, recv_ns - send_ns if send_ns else LATENCY_NOT_MEASURED))

    def command(self, k: int, tau: float, fallback: bool, saturated: bool, sent_ns: int) -> None:
        """Row k's command: τ sent (N·m, clamped), its flags, its send time."""
        self._commands.append((k, tau, 1.0 if fallback else 0.0, 1.0 if saturated else 0.0, sent_ns))

    def live(
        self,
        joint: int,
        k: int,
        sample_time: float,
        send_ns: int,
        saturated: bool,
        fallback: bool,
        misses: int,
    ) -> bytes:
        """LIVE of row k (the live view, bus.wire.messages): its q, q_d, v̂, the τ sent, its
        flags, the sample and torque hops it measured, and `misses` (deadline misses so far)."""
        self.flush()
        a = self.arrays
        return encode_live_joint(
            joint,
            k,
            sample_time,
            send_ns,
            float(a["q"][k]),
            float(a["q_d"][k]),
            float(a["v_hat"][k]),
            float(a["tau"][k]),
            int(a["sample_latency_ns"][k]),
            int(a["torque_latency_ns"][k]),
            saturated,
            fallback,
            misses,
        )
