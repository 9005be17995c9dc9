"""A joint's records of a run: one row per trajectory tick, written from its tick path.

Row k holds the tick's sample (q measured, the filter's q̂ and v̂, the trajectory's q_d, v_d,
a_d, the commanded acceleration u and τ_IJC = J u), its torque's arrival (when τ(k) came), and
the command that went out (τ sent, fallback and saturation flags, send time). Units: rad, rad/s,
rad/s², N·m; times are CLOCK_MONOTONIC ns, latencies ns (bus.wire.messages.hop_latency_ns).
Sent as joint{j}.npz at deactivate (bus.node.RoleNode.send_telemetry).
"""

from __future__ import annotations

from bus.node import Recorder
from bus.wire.messages import encode_live_joint, hop_latency_ns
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


class JointRecorder(Recorder):
    """The JOINT_FIELDS of `n_ticks` rows, allocated at configure; the writes below fill row k
    in the loop (each once per tick, no allocation: safe on the tick path)."""

    def __init__(self, n_ticks: int):
        super().__init__(n_ticks, JOINT_FIELDS)

    def sample(self, k: int, st: JointState, recv_ns: int, send_ns: int) -> None:
        """Row k's sample: the controller's result `st`, received at recv_ns, sent at send_ns."""
        a = self.arrays
        a["q"][k], a["q_hat"][k], a["v_hat"][k] = st.q, st.q_hat, st.v_hat
        a["q_d"][k], a["v_d"][k], a["a_d"][k], a["u"][k] = st.q_d, st.v_d, st.a_d, st.u
        a["tau_ijc"][k] = st.tau_ijc
        a["sample_recv_ns"][k] = recv_ns
        a["sample_latency_ns"][k] = hop_latency_ns(recv_ns, send_ns)

    def torque(self, k: int, recv_ns: int, send_ns: int) -> None:
        """Row k's τ(k) from the dynamics server: received at recv_ns, sent at send_ns."""
        a = self.arrays
        a["torque_recv_ns"][k] = recv_ns
        a["torque_latency_ns"][k] = hop_latency_ns(recv_ns, send_ns)

    def command(self, k: int, tau: float, fallback: bool, saturated: bool, sent_ns: int) -> None:
        """Row k's command: τ sent (N·m, clamped), its flags, its send time."""
        a = self.arrays
        a["tau"][k] = tau
        a["fallback"][k] = 1.0 if fallback else 0.0
        a["saturated"][k] = 1.0 if saturated else 0.0
        a["command_sent_ns"][k] = sent_ns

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
