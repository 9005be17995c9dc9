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
from bus.node import RoleNode, State, TableRecorder, warm_start_tick
from bus.transports.mq_transport import MqPublisher
from bus.transports.transport import InboxClaim, Publisher, Transport
from bus.wire import messages as wire
from bus.wire.control_plane import Control
from bus.wire.messages import (
    LATENCY_NOT_MEASURED,
    STATE_TAG,
    KeySpace,
    LostMsg,
    Message,
    MessageType,
    encode_joint_state,
    encode_live_dynamics,
)
from bus.wire.records import DYNAMICS_FIELDS
from dynamics_server.model import InverseDynamics
from dynamics_server.tick_codec import (
    COMPLETE,
    FILED,
    NO_SLOT,
    STATE_SIZE,
    TORQUE_SIZE,
    StateFiler,
    StateInbox,
    TickSlot,
    TorqueEncoder,
)

_WIRE_SIZES = (wire.STATE_INLINE.size, wire.HEADER.size + wire.PAYLOADS[MessageType.TORQUE].size)
if (STATE_SIZE, TORQUE_SIZE) != _WIRE_SIZES:  # (a build of another layout)
    raise ImportError(
        f"dynamics_server.tick_codec reads {STATE_SIZE}-byte states and writes {TORQUE_SIZE}-byte "
        f"torques, bus.wire.messages {_WIRE_SIZES[0]} and {_WIRE_SIZES[1]}: rebuild it (bash deploy/setup.sh)"
    )

#: an input this many ticks past the newest τ sent is no joint's (counted stray, never held)
MAX_TICKS_AHEAD = 1000
_ACTIVE = State.ACTIVE  # (a module constant: an Enum member's lookup costs ~0.1 µs a state)
_now_ns = time.monotonic_ns


#: what a computed tick records of its row, side by side in the record's table (one
#: struct.pack_into: bus.node.TableRecorder), then τ's parts (filled at deactivate: _fill_parts)
ROW_FIELDS = ("tau", "q", "v_hat", "state_latency_ns", "complete_ns", "publish_ns", "compute_ns")
TABLE_ORDER = (*ROW_FIELDS, "tau_inertial", "tau_velocity", "tau_gravity")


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
        self.slots: dict[int, TickSlot] = {}  # the ticks open, by wire tick (the filer fills them)
        self.filer = StateFiler(self.slots, STATE_TAG, LATENCY_NOT_MEASURED)
        self.encoder = TorqueEncoder(wire.PROTOCOL_VERSION, MessageType.TORQUE, wire.ALL_JOINTS)
        self.torque_direct = False  # τ(k) put by the encoder itself (realtime over the queues: on_configure)
        self.state_inbox: StateInbox | None = (
            None  # the compiled inbox (realtime over the queues: own_receive)
        )
        self.spare: list[TickSlot] = []  # slots to reuse
        self.last = TickSlot()  # the slot of the last tick computed: its inputs (held for a lost state)
        self.newest_computed = -1  # wire tick of the newest τ sent
        self.rec: TableRecorder | None = None
        self.counters.update(
            computed=0,
            budget_misses=0,
            incomplete=0,
            stray=0,
            lost_inputs=0,
            stale_inputs=0,
            compiled_states=0,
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
        self.slots.clear()  # (the filer's dict too)
        self.newest_computed = -1
        self.rec = TableRecorder(self.n_ticks, DYNAMICS_FIELDS, TABLE_ORDER)
        self.row_struct, _ = self.rec.packer(ROW_FIELDS)  # (at offset 0: the row's first fields)
        self.base = 0 if self.runtime.clock == "lockstep" else None
        for c in (
            "computed",
            "budget_misses",
            "incomplete",
            "stray",
            "lost_inputs",
            "stale_inputs",
            "compiled_states",
        ):
            self.counters[c] = 0
        self.last.inputs[:] = 0.0
        self.torque_direct = self.runtime.clock == "realtime" and send_directly(self.torque_pub, self.encoder)
        if self.state_inbox is not None:
            self.state_inbox.taken = 0

    def own_receive(self, claim: InboxClaim) -> InboxClaim:
        """Realtime over a same-host inbox the node may read itself (Transport.raw_inbox: no
        faults on it): the compiled StateInbox waits on it and files the states; else `claim`."""
        raw = self.transport.raw_inbox()
        if raw is None or self.runtime.clock != "realtime":
            return claim
        inbox, message_size, dispatch = raw
        stem = self.keys.joint_state(0).rsplit("/", 1)[0] + "/"
        self.state_inbox = StateInbox(
            self.filer, self, _ACTIVE, self._lock, self._compute, inbox, message_size, dispatch, stem.encode()
        )
        return self.state_inbox.receive, claim[1]

    def on_deactivate(self, body: Control) -> None:
        self.spare += self.slots.values()  # no input is filed after the run
        self.slots.clear()
        if self.state_inbox is not None:
            self.counters["compiled_states"] = self.state_inbox.taken  # (the states filed there)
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
        """JOINT_STATE by the compiled fast path (dynamics_server.tick_codec.StateFiler: read and
        filed in its tick's slot with no Python object made; the sixth completes it:
        `_compute`); a state of a tick with no slot yet by `_open_slot`; anything else the
        general way (`decode`, which counts what it drops)."""
        filed = self.filer.file(payload, recv_ns)
        if filed == FILED:
            return
        if filed == COMPLETE:
            if self.state is _ACTIVE:
                self._compute(self.filer.tick, recv_ns)
        elif filed == NO_SLOT:
            if self._open_slot(self.filer.tick, self.filer.sample_time) is not None:
                self.filer.file(payload, recv_ns)  # (its tick's first input: FILED, never COMPLETE)
        else:
            super().handle(key, payload, recv_ns)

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

    def _open_slot(self, k: int, sample_time: float) -> TickSlot | None:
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

    def _new_slot(self, k: int, sample_time: float) -> TickSlot:
        """Tick k's slot, empty (a spare one reused), filed under k."""
        slot = self.spare.pop() if self.spare else TickSlot()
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

    def _compute(self, k: int, complete_ns: int) -> None:
        """τ(k) for wire tick k, its inputs complete at complete_ns, published; recorded in row
        k − base (none in the warm start, while the base is not named or k is before it: computed
        and sent all the same, not counted)."""
        assert self.rec is not None
        slot = self.slots[k]
        t0 = _now_ns()  # (one clock, CLOCK_MONOTONIC: the ID's end is τ's send time)
        tau = self.torque_fn(slot.q, slot.v, slot.u)  # (InverseDynamics.torque_of) its parts after the send
        if self.busy_ns:  # a slow Marinco (fault injection, realtime): busy
            end = t0 + self.busy_ns
            while _now_ns() < end:
                pass
        send_ns = _now_ns()
        sim_time = slot.sim_time + self.torque_delay
        payload = self.encoder.encode(k, slot.sample_time, sim_time, send_ns, tau, send_ns - t0)
        compute_ns = _now_ns() - t0  # inverse dynamics + encode
        if self.torque_direct:
            self.encoder.send()  # (the payload just encoded)
        else:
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


def send_directly(pub: Publisher, encoder: TorqueEncoder) -> bool:
    """With τ(k)'s publisher to the six joints' same-host inboxes, all open: the encoder set to
    put each TORQUE itself (TorqueEncoder.send_to: no Python on the way), True; else False (the
    publisher puts it)."""
    queues = pub.descriptors() if isinstance(pub, MqPublisher) else None
    if not isinstance(pub, MqPublisher) or queues is None:
        return False
    receivers = tuple((pub.link, name) for name in pub.names)
    encoder.send_to(pub.prefix[:-1], queues, receivers, pub.transport.count_drop)
    return True
