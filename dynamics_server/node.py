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

import struct
import time
from typing import Any

import numpy as np

from bus.model.config import RuntimeConfig, Scheme, SimConfig
from bus.node import RoleNode, State, TableRecorder, warm_start_tick
from bus.transports.transport import Transport
from bus.wire.control_plane import Control
from bus.wire.messages import (
    LATENCY_NOT_MEASURED,
    STATE_INLINE,
    STATE_TAG,
    KeySpace,
    LostMsg,
    Message,
    MessageType,
    encode_joint_state,
    encode_live_dynamics,
    encode_torque,
)
from bus.wire.records import DYNAMICS_FIELDS
from dynamics_server.model import InverseDynamics

#: an input this many ticks past the newest τ sent is no joint's (counted stray, never held)
MAX_TICKS_AHEAD = 1000
_ACTIVE = State.ACTIVE  # (a module constant: an Enum member's lookup costs ~0.1 µs a state)
_unpack_state, _StructError = STATE_INLINE.unpack, struct.error
_now_ns = time.monotonic_ns


#: the mask of a tick whose six inputs are in (bit j: joint j's)
ALL_SIX = (1 << 6) - 1
#: what a computed tick records of its row, side by side in the record's table (one
#: struct.pack_into: bus.node.TableRecorder), then τ's parts (filled at deactivate: _fill_parts)
ROW_FIELDS = ("tau", "q", "v_hat", "state_latency_ns", "complete_ns", "publish_ns", "compute_ns")
TABLE_ORDER = (*ROW_FIELDS, "tau_inertial", "tau_velocity", "tau_gravity")


class _Slot:
    """Tick k's inputs as they come: `inputs` = [q_0..q_5, v̂_0..v̂_5, u_0..u_5] (rad, rad/s,
    rad/s²) in one float64 array, written through `put` (its memoryview: a float stored with no
    numpy call) and read as the views q, v, u (Pinocchio's arguments, no copy at completion);
    mask (bit j: joint j's input is in), latency_ns (each state hop's, LATENCY_NOT_MEASURED
    without a send time; -1 while missing). A slot is reused for a later tick (`reset`): no
    array is made on the tick."""

    __slots__ = ("inputs", "put", "q", "v", "u", "mask", "latency_ns", "sim_time", "sample_time")

    def __init__(self) -> None:
        self.inputs = np.zeros(18)
        self.put = memoryview(self.inputs)  # type: ignore[arg-type]
        self.q, self.v, self.u = self.inputs[:6], self.inputs[6:12], self.inputs[12:]
        self.reset(0.0)

    def reset(self, sample_time: float) -> None:
        """Empty, for a tick sampled at sample_time (its old values stay until overwritten: all
        18 are before the mask is complete)."""
        self.mask = 0
        self.latency_ns = [-1] * 6
        self.sim_time = 0.0
        self.sample_time = sample_time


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
        self.slots: dict[int, _Slot] = {}  # the ticks open, by wire tick
        self.spare: list[_Slot] = []  # slots to reuse
        self.last = _Slot()  # the slot of the last tick computed: its inputs (held for a lost state)
        self.newest_computed = -1  # wire tick of the newest τ sent
        self.rec: TableRecorder | None = None
        self.counters.update(
            computed=0, budget_misses=0, incomplete=0, stray=0, lost_inputs=0, stale_inputs=0
        )
        # τ(k)'s simulated send time is its inputs' + the torque hop's latency + a slow Marinco's
        # time; that time is spent busy (ns) in realtime
        self.torque_delay = runtime.latency("torque") + runtime.dynamics_slow
        self.busy_ns = round(runtime.dynamics_slow * 1e9) if runtime.clock == "realtime" else 0
        self.budget_ns = self.deadlines.dynamics_budget * 1e9

    def on_configure(self, body: Control) -> None:
        assert body.label and body.scheme and body.n_ticks  # (CONTROL_NEEDS)
        self.run_label = body.label
        self.scheme = Scheme.parse(body.scheme)
        self.torque_law, self.uses_server = self.scheme.torque_law, self.scheme.uses_dynamics_server
        if self.uses_server:
            self.torque_fn = self.model.torque_of(self.torque_law)  # τ = f(q, v̂, u), bound
        self.n_ticks = body.n_ticks
        self.spare += self.slots.values()
        self.slots = {}
        self.newest_computed = -1
        self.rec = TableRecorder(self.n_ticks, DYNAMICS_FIELDS, TABLE_ORDER)
        self.row_struct, _ = self.rec.packer(ROW_FIELDS)  # (at offset 0: the row's first fields)
        self.base = 0 if self.runtime.clock == "lockstep" else None
        for c in ("computed", "budget_misses", "incomplete", "stray", "lost_inputs", "stale_inputs"):
            self.counters[c] = 0
        self.last.inputs[:] = 0.0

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
        """JOINT_STATE by the fast path: read inline (bus.wire.messages.STATE_INLINE: no call, no
        object) and filed in its tick's slot (the sixth completes it: `_compute`); anything else
        the general way (`decode`, which counts what it drops)."""
        try:
            tag, j, k, sample_time, sim_time, send_ns, q, v_hat, u = _unpack_state(payload)
        except _StructError:  # not a JOINT_STATE's length
            super().handle(key, payload, recv_ns)
            return
        if tag != STATE_TAG or j >= 6:
            super().handle(key, payload, recv_ns)
            return
        slot = self.slots.get(k)
        if slot is None or self.state is not _ACTIVE:
            slot = self._open_slot(k, sample_time)
            if slot is None:
                return
        mask = slot.mask
        if not mask:  # the tick's first input (its slot may be opened ahead: _open_next)
            slot.sample_time = sample_time
        put = slot.put
        put[j], put[6 + j], put[12 + j] = q, v_hat, u
        slot.latency_ns[j] = recv_ns - send_ns if send_ns else LATENCY_NOT_MEASURED
        if sim_time > slot.sim_time:
            slot.sim_time = sim_time
        slot.mask = mask = mask | 1 << j
        if mask == ALL_SIX:
            self._compute(k, slot, recv_ns)

    def on_message(self, key: str, msg: Message, recv_ns: int) -> None:
        """A lost joint state (lockstep fault injection): reuse that joint's input of the last
        tick computed (q, v̂, u held, counted), so τ(k) still goes out at the simulated time the
        loss was noticed. The plant's STATUS naming the warm start's start tick: rows from there."""
        start = warm_start_tick(key, msg, self.keys)
        if start is not None and self.base is None:
            self.base = start
            return
        if isinstance(msg, LostMsg) and msg.lost_type == MessageType.JOINT_STATE and msg.header.joint < 6:
            self.counters["lost_inputs"] += 1
            h, held = msg.header, self.last.inputs.tolist()
            payload = encode_joint_state(h.joint, h.k, h.sample_time, h.sim_time, 0, *held[h.joint :: 6])
            self.handle(key, payload, recv_ns)

    def _open_slot(self, k: int, sample_time: float) -> _Slot | None:
        """Tick k's slot, new, for its first input; None (counted) when no input of tick k is
        taken: not active, a scheme without the dynamics server, past the run's rows, τ(k)
        sent already (stale) or k far ahead of it (stray)."""
        if self.state is not _ACTIVE or self.rec is None:
            return None
        base = self.base
        if not self.uses_server or (base is not None and k - base >= self.n_ticks):
            self.counters["stray"] += 1
            return None
        newest = self.newest_computed
        if k <= newest:  # τ(k) went out already: a replayed or duplicated state
            self.counters["stale_inputs"] += 1
            return None
        if k > newest + MAX_TICKS_AHEAD and newest >= 0:
            self.counters["stray"] += 1  # far in the future: no joint sends that (a forged tick)
            return None
        return self._new_slot(k, sample_time)

    def _new_slot(self, k: int, sample_time: float) -> _Slot:
        """Tick k's slot, empty (a spare one reused), filed under k."""
        slot = self.spare.pop() if self.spare else _Slot()
        slot.reset(sample_time)
        self.slots[k] = slot
        return slot

    def _fill_parts(self, rec: TableRecorder) -> None:
        """The parts of every recorded τ(k) (tau_inertial, tau_velocity, tau_gravity:
        InverseDynamics.parts at the row's q, v̂ and τ), rows without a τ left NaN."""
        law, tau = self.scheme.torque_law, rec["tau"]
        for row in np.flatnonzero(np.isfinite(tau[:, 0])).tolist():
            inertial, velocity, gravity = self.model.parts(law, rec["q"][row], rec["v_hat"][row], tau[row])
            rec["tau_inertial"][row], rec["tau_velocity"][row] = inertial, velocity
            rec["tau_gravity"][row] = gravity

    def _compute(self, k: int, slot: _Slot, complete_ns: int) -> None:
        """τ(k) for wire tick k, published; recorded in row k − base (none in the warm start, while
        the base is not named or k is before it: computed and sent all the same, not counted)."""
        assert self.rec is not None
        t0 = _now_ns()  # (one clock, CLOCK_MONOTONIC: the ID's end is τ's send time)
        tau = self.torque_fn(slot.q, slot.v, slot.u)  # (InverseDynamics.torque_of) its parts after the send
        if self.busy_ns:  # a slow Marinco (fault injection, realtime): busy
            end = t0 + self.busy_ns
            while _now_ns() < end:
                pass
        send_ns = _now_ns()
        sim_time = slot.sim_time + self.torque_delay
        payload = encode_torque(k, slot.sample_time, sim_time, send_ns, tau, send_ns - t0)
        compute_ns = _now_ns() - t0  # inverse dynamics + encode
        self.torque_pub.put(payload)
        publish_ns = time.monotonic_ns()
        self.yield_cpu()  # the joints' τ handlers on this CPU: before the records
        del self.slots[k]
        self.spare.append(self.last)
        self.last = slot
        self.newest_computed = k
        base = self.base
        if base is not None and k >= base:  # row k − base (its τ's parts: _fill_parts, at the end)
            row = k - base
            values = slot.inputs.tolist()  # [q, v̂, u] (the slot and Pinocchio's τ are reused)
            latency = slot.latency_ns
            if row < self.rec.n:  # its row in place (TableRecorder: one write, no flush)
                at, times = row * self.rec.itemsize, (complete_ns, publish_ns, compute_ns)
                self.row_struct.pack_into(self.rec.buffer, at, *tau.tolist(), *values[:12], *latency, *times)
            self.counters["computed"] += 1
            if publish_ns - complete_ns > self.budget_ns:
                self.counters["budget_misses"] += 1
            if self.live_pub is not None and row % self.live_every == 0:  # after τ(k): off its path
                self.live_pub.put(
                    encode_live_dynamics(
                        row,
                        slot.sample_time,
                        time.monotonic_ns(),
                        latency,
                        compute_ns,
                        self.counters["budget_misses"],
                        self.counters["computed"],
                        v_hat=values[6:12],
                    )
                )
        if self.slots:  # older ticks still open: they never complete
            self._drop_before(k)
        self._open_next(k + 1)

    def _open_next(self, k: int) -> None:
        """Tick k's slot opened ahead, after τ(k − 1) is out: its first input only files itself
        (the checks of `_open_slot` made here, off the tick's path; nothing is counted for it
        while no input comes, and `_drop_before` drops it uncounted if none ever does)."""
        base = self.base
        if k in self.slots or not self.uses_server or (base is not None and k - base >= self.n_ticks):
            return
        self._new_slot(k, 0.0)  # (its sample time: its first input's)

    def _drop_before(self, k: int) -> None:
        """Drop the open ticks before k (counted incomplete; the hops that came recorded)."""
        assert self.rec is not None
        for old in [t for t in self.slots if t < k]:
            partial = self.slots.pop(old)
            if not partial.mask:  # opened ahead (_open_next), no input came: no tick of anyone's
                self.spare.append(partial)
                continue
            self.counters["incomplete"] += 1
            if self.base is not None and 0 <= old - self.base < self.n_ticks:
                self.rec.keep(("state_latency_ns",), (old - self.base, partial.latency_ns))
            self.spare.append(partial)
