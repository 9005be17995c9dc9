"""The dynamics server as a process: the Marinco's role behind the bus.

Inputs:  JOINT_STATE on ddarm/fieldbus/state/{j}: (q_j, v̂_j, u_j) of tick k from each joint
Outputs: TORQUE on ddarm/fieldbus/torque: τ(k) for all six joints (CT or RCT, see
         dynamics_server.model), published as soon as the six inputs of tick k are complete.
         LIVE on ddarm/live/dynamics, with --live only: every N-th row, after τ(k) (the state
         hops' latencies, the compute time, the budget misses so far).

Budget: τ(k) must be published within `dynamics_budget` (1 ms, the Marinco's) of the inputs
being complete; the time from completion to publication (decode of the last input excluded,
inverse dynamics and encode included) is measured every tick and a miss is counted. Ticks whose
inputs never complete are dropped when a newer tick completes (counted as incomplete). The torque
split (inertial, velocity, gravity) is logged here, where it is computed, not sent: the tick
records τ(k) and its inputs q, v̂, and the parts are computed from them at deactivate
(`_fill_parts`: the same model, the same values, off the tick).
In lockstep the output's sim_time is the latest input's sim_time plus the torque hop's latency.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from bus.model.config import RuntimeConfig, Scheme, SimConfig
from bus.node import Recorder, RoleNode, State, warm_start_tick
from bus.transports.transport import Transport
from bus.wire.control_plane import Control
from bus.wire.messages import (
    KeySpace,
    LostMsg,
    Message,
    MessageType,
    decode_joint_state,
    encode_live_dynamics,
    encode_torque,
    hop_latency_ns,
)
from bus.wire.records import DYNAMICS_FIELDS
from dynamics_server.model import InverseDynamics

#: an input this many ticks past the newest τ sent is no joint's (counted stray, never held)
MAX_TICKS_AHEAD = 1000


class _Slot:
    __slots__ = ("q", "v", "u", "have", "sim_time", "sample_time")

    def __init__(self) -> None:  # (lists: six element writes a tick cost less than numpy's)
        self.q, self.v, self.u = [0.0] * 6, [0.0] * 6, [0.0] * 6
        self.have = [False] * 6
        self.sim_time = 0.0
        self.sample_time = 0.0


class DynamicsNode(RoleNode):
    """Inverse dynamics for CT and RCT on the estimated model, per tick, on the bus."""

    def __init__(
        self,
        transport: Transport,
        sim: SimConfig,
        runtime: RuntimeConfig,
        keys: KeySpace | None = None,
    ):
        super().__init__("dynamics", transport, sim, runtime, keys)
        self.model = InverseDynamics(sim.mismatch, sim.mismatch_seed)
        self.torque_pub = transport.publisher(self.keys.torque)
        self.listen(self.keys.joint_state_all)  # one subscription (one callback thread), not six
        self.listen(self.keys.start)  # the warm start's start tick (realtime)
        self.base: int | None = 0  # wire tick of row 0; None: in the warm start, not named yet
        self.slots: dict[int, _Slot] = {}
        self.newest_computed = -1  # wire tick of the newest τ sent
        self.rec: Recorder | None = None
        self.counters.update(
            computed=0, budget_misses=0, incomplete=0, stray=0, lost_inputs=0, stale_inputs=0
        )
        self.last_input = [(0.0, 0.0, 0.0)] * 6  # (q, v̂, u) of each joint's newest input

    def on_configure(self, body: Control) -> None:
        assert body.label and body.scheme and body.n_ticks  # (CONTROL_NEEDS)
        self.run_label = body.label
        self.scheme = Scheme.parse(body.scheme)
        self.n_ticks = body.n_ticks
        self.slots = {}
        self.newest_computed = -1
        self.rec = Recorder(self.n_ticks, DYNAMICS_FIELDS)
        self.base = 0 if self.runtime.clock == "lockstep" else None
        for c in ("computed", "budget_misses", "incomplete", "stray", "lost_inputs", "stale_inputs"):
            self.counters[c] = 0
        self.last_input = [(0.0, 0.0, 0.0)] * 6

    def on_deactivate(self, body: Control) -> None:
        if self.rec is not None:
            self._fill_parts(self.rec)
            self.send_telemetry(
                self.run_label,
                "dynamics.npz",
                self.rec,
                mismatch=str(self.model.mismatch_record()),
                **self.activity_meta(),
            )
        self.end_of_activity()

    def status_extra(self) -> dict[str, Any]:
        return {"mismatch": self.model.mismatch_record()["mismatch"]}

    def handle(self, key: str, payload: bytes, recv_ns: int) -> None:
        """JOINT_STATE by the fast path (no objects built); anything else the general way."""
        fast = decode_joint_state(payload)
        if fast is None:
            super().handle(key, payload, recv_ns)
        else:
            self._on_state(*fast, recv_ns)

    def on_message(self, key: str, msg: Message, recv_ns: int) -> None:
        """A lost joint state (lockstep fault injection): reuse that joint's newest input (q, v̂,
        u held from its last tick, counted), so τ(k) still goes out at the simulated time the
        loss was noticed. The plant's STATUS naming the warm start's start tick: rows from there."""
        start = warm_start_tick(key, msg, self.keys)
        if start is not None and self.base is None:
            self.base = start
            return
        if isinstance(msg, LostMsg) and msg.lost_type == MessageType.JOINT_STATE and msg.header.joint < 6:
            self.counters["lost_inputs"] += 1
            h = msg.header
            q, v, u = self.last_input[h.joint]
            self._on_state(h.joint, h.k, h.sample_time, h.sim_time, 0, q, v, u, recv_ns)

    def _on_state(
        self,
        j: int,
        k: int,
        sample_time: float,
        sim_time: float,
        send_ns: int,
        q: float,
        v_hat: float,
        u: float,
        recv_ns: int,
    ) -> None:
        if self.state != State.ACTIVE or self.rec is None:
            return
        row = None if self.base is None or k < self.base else k - self.base  # None: warm start
        if not self.scheme.uses_dynamics_server or (row is not None and row >= self.n_ticks):
            self.counters["stray"] += 1
            return
        if k <= self.newest_computed:  # τ(k) went out already: a replayed or duplicated state
            self.counters["stale_inputs"] += 1
            return
        if k > self.newest_computed + MAX_TICKS_AHEAD and self.newest_computed >= 0:
            self.counters["stray"] += 1  # far in the future: no joint sends that (a forged tick)
            return
        slot = self.slots.get(k)
        if slot is None:
            slot = self.slots[k] = _Slot()
        slot.q[j], slot.v[j], slot.u[j] = q, v_hat, u
        self.last_input[j] = q, v_hat, u
        slot.have[j] = True
        slot.sim_time = max(slot.sim_time, sim_time)
        slot.sample_time = sample_time
        if row is not None:
            self.rec["state_latency_ns"][row, j] = hop_latency_ns(recv_ns, send_ns)
        if all(slot.have):
            self._compute(k, slot, recv_ns, row)

    def _fill_parts(self, rec: Recorder) -> None:
        """The parts of every recorded τ(k) (tau_inertial, tau_velocity, tau_gravity:
        InverseDynamics.parts at the row's q, v̂ and τ), rows without a τ left NaN."""
        law, tau = self.scheme.torque_law, rec["tau"]
        for row in np.flatnonzero(np.isfinite(tau[:, 0])).tolist():
            inertial, velocity, gravity = self.model.parts(law, rec["q"][row], rec["v_hat"][row], tau[row])
            rec["tau_inertial"][row], rec["tau_velocity"][row] = inertial, velocity
            rec["tau_gravity"][row] = gravity

    def _compute(self, k: int, slot: _Slot, complete_ns: int, row: int | None) -> None:
        """τ(k) for wire tick k, published; recorded in `row` (None: a warm-start tick, computed
        and sent all the same, not recorded nor counted)."""
        assert self.rec is not None
        t0 = time.perf_counter_ns()
        q, v = np.array(slot.q), np.array(slot.v)
        tau = self.model.torque(self.scheme.torque_law, q, v, np.array(slot.u))  # its parts after the send
        slow = self.runtime.dynamics_slow
        if slow and self.runtime.clock == "realtime":  # a slow Marinco (fault injection): busy
            end = t0 + round(slow * 1e9)
            while time.perf_counter_ns() < end:
                pass
        id_ns = time.perf_counter_ns() - t0
        sim_time = slot.sim_time + self.runtime.latency("torque") + slow
        payload = encode_torque(k, slot.sample_time, sim_time, time.monotonic_ns(), tau, id_ns)
        compute_ns = time.perf_counter_ns() - t0  # inverse dynamics + encode
        self.torque_pub.put(payload)
        publish_ns = time.monotonic_ns()
        self.yield_cpu()  # the joints' τ handlers on this CPU: before the records
        if row is not None:
            rec = self.rec
            rec["tau"][row], rec["q"][row], rec["v_hat"][row] = tau, q, v  # (its parts: _fill_parts)
            rec["complete_ns"][row], rec["publish_ns"][row], rec["compute_ns"][row] = (
                complete_ns,
                publish_ns,
                compute_ns,
            )
            self.counters["computed"] += 1
            if publish_ns - complete_ns > self.deadlines.dynamics_budget * 1e9:
                self.counters["budget_misses"] += 1
            if self.live_pub is not None and row % self.live_every == 0:  # after τ(k): off its path
                self.live_pub.put(
                    encode_live_dynamics(
                        row,
                        slot.sample_time,
                        time.monotonic_ns(),
                        rec["state_latency_ns"][row],
                        compute_ns,
                        self.counters["budget_misses"],
                        self.counters["computed"],
                        v_hat=slot.v,
                    )
                )
        del self.slots[k]
        self.newest_computed = k
        for old in [t for t in self.slots if t < k]:
            del self.slots[old]
            self.counters["incomplete"] += 1
