"""A joint's records of a run: one row per trajectory tick, written from its tick path.

Row k holds the tick's sample (q measured, the filter's q̂ and v̂, the trajectory's q_d, v_d,
a_d, the commanded acceleration u and τ_IJC = J u), its torque's arrival (when τ(k) came), and
the command that went out (τ sent, fallback and saturation flags, send time). Units: rad, rad/s,
rad/s², N·m; times are CLOCK_MONOTONIC ns, latencies ns (bus.wire.messages.hop_latency_ns).
Sent as joint{j}.npz at deactivate (bus.node.RoleNode.send_telemetry).
"""

from __future__ import annotations

from bus.node import TableRecorder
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
#: a tick's row whole (JointRecorder.row): its sample, its τ's arrival (or not) and its command
ROW_COLUMNS = SAMPLE_COLUMNS + TORQUE_COLUMNS + COMMAND_COLUMNS
#: the record's storage, one row a tick: ROW_COLUMNS first, in their order (`row` writes them with
#: one struct.pack_into), then what no row write fills
STORAGE = ROW_COLUMNS + tuple(f for f in JOINT_FIELDS if f not in ROW_COLUMNS)


class JointRecorder(TableRecorder):
    """The JOINT_FIELDS of `n_ticks` rows, allocated at configure as one table (bus.node.
    TableRecorder in STORAGE's order: `arrays` are its columns); the writes below fill row k in the loop,
    each once per tick: a whole row straight into its place (`row`), a part kept as one tuple
    until the parts go into the columns together (bus.node.Recorder.keep: a numpy write per
    value would be 17 a tick)."""

    def __init__(self, n_ticks: int):
        super().__init__(n_ticks, JOINT_FIELDS, STORAGE)
        self._row, _ = self.packer(ROW_COLUMNS)  # (at 0: STORAGE begins with them)
        self._sample_part, _ = self.packer(SAMPLE_COLUMNS)
        self._command_part, self._command_at = self.packer(COMMAND_COLUMNS)

    def sample(self, k: int, st: JointState, recv_ns: int, send_ns: int) -> None:
        """Row k's sample: the controller's result `st`, received at recv_ns, sent at send_ns
        (its latency recv_ns − send_ns: bus.wire.messages.hop_latency_ns)."""
        latency = recv_ns - send_ns if send_ns else LATENCY_NOT_MEASURED
        _, _, q, q_hat, v_hat, q_d, v_d, a_d, u, tau_ijc = st
        self.keep(SAMPLE_COLUMNS, (k, q, q_hat, v_hat, q_d, v_d, a_d, u, tau_ijc, recv_ns, latency))

    def torque(self, k: int, recv_ns: int, send_ns: int) -> None:
        """Row k's τ(k) from the dynamics server: received at recv_ns, sent at send_ns."""
        self.keep(TORQUE_COLUMNS, (k, recv_ns, recv_ns - send_ns if send_ns else LATENCY_NOT_MEASURED))

    def command(self, k: int, tau: float, fallback: bool, saturated: bool, sent_ns: int) -> None:
        """Row k's command: τ sent (N·m, clamped), its flags, its send time."""
        self.keep(COMMAND_COLUMNS, (k, tau, 1.0 if fallback else 0.0, 1.0 if saturated else 0.0, sent_ns))

    def rows(
        self,
        sample: tuple[int, JointState, int, int] | None,
        torque: tuple[int, int, int] | None,
        command: tuple[int, float, bool, bool, int] | None,
    ) -> None:
        """What a tick leaves to record, each part if there (`sample`'s, `torque`'s and
        `command`'s arguments): the three of one row k in one write (`row`), else each apart."""
        if command is not None and sample is not None and sample[0] == command[0]:
            if torque is None or torque[0] == command[0]:
                self.row(sample, torque, *command[1:])
                return
        if sample is not None:
            self.sample(*sample)
        if torque is not None:
            self.torque(*torque)
        if command is not None:
            self.command(*command)

    def row(
        self,
        sample: tuple[int, JointState, int, int],
        torque: tuple[int, int, int] | None,
        tau: float,
        fallback: bool,
        saturated: bool,
        sent_ns: int,
    ) -> None:
        """Row k whole, written at once into its place in the table (struct.pack_into: no kept
        tuple, no flush): what `sample(*sample)`, `torque(*torque)` (None: no τ(k) came) and
        `command(k, tau, fallback, saturated, sent_ns)` write, of the same k."""
        k, st, recv_ns, send_ns = sample
        _, _, q, q_hat, v_hat, q_d, v_d, a_d, u, tau_ijc = st
        latency = recv_ns - send_ns if send_ns else LATENCY_NOT_MEASURED
        at, buffer = k * self.itemsize, self.buffer
        fb, sat = 1.0 if fallback else 0.0, 1.0 if saturated else 0.0
        if torque is None:
            sample_values = (q, q_hat, v_hat, q_d, v_d, a_d, u, tau_ijc, recv_ns, latency)
            self._sample_part.pack_into(buffer, at, *sample_values)
            self._command_part.pack_into(buffer, at + self._command_at, tau, fb, sat, sent_ns)
            return
        _, t_recv, t_send = torque
        t_latency = t_recv - t_send if t_send else LATENCY_NOT_MEASURED
        self._row.pack_into(
            buffer,
            at,
            q,
            q_hat,
            v_hat,
            q_d,
            v_d,
            a_d,
            u,
            tau_ijc,
            recv_ns,
            latency,
            t_recv,
            t_latency,
            tau,
            fb,
            sat,
            sent_ns,
        )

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
