"""A joint's tick with its compiled path (joint_controllers.tick_path) over a same-host inbox.

`CompiledJointLoop` is joint_controllers.loop.JointLoop (the tick in Python) whose serve loop, in
realtime over the queues (`ddarm run --fieldbus mq --wiring mq`, the same-host default), waits
on the inbox through the compiled TickPath: the steady ticks' SAMPLE and τ(k) are taken there,
from the wake-up to the put and the yield, and the rest of each (records, counts, the pending
tick) runs here after it (`after_fast_sample`, `after_fast_torque`); every other message goes
through the transport's dispatch to JointLoop's handlers, as without it. After each message the
Python path handled, the path is armed again for what the node's state now allows
(`_arm_tick_path`). Anything else (lockstep, zenoh or CAN links, faults on a link) is JointLoop's
alone.
"""

from __future__ import annotations

import os

from bus.node import State
from bus.transports.mq_transport import MqPublisher
from bus.transports.transport import InboxClaim
from bus.wire.messages import (
    COMMAND_INLINE,
    COMMAND_TAG,
    SAMPLE_TAG,
    STATE_INLINE,
    STATE_TAG,
    TORQUE_TAG,
    JointReader,
)
from joint_controllers import tick_path
from joint_controllers.controller import JointState, new_state
from joint_controllers.loop import JointLoop

_ACTIVE = State.ACTIVE

if (tick_path.SAMPLE_SIZE, tick_path.TORQUE_SIZE, tick_path.STATE_SIZE, tick_path.COMMAND_SIZE) != (
    JointReader(0).sample.size,
    JointReader(0).torque.size,
    STATE_INLINE.size,
    COMMAND_INLINE.size,
):
    raise ImportError(
        "joint_controllers.tick_path's message layouts are not bus.wire.messages': rebuild it "
        "(bash deploy/setup.sh) after a change to the wire format, and change both together"
    )


class CompiledJointLoop(JointLoop):
    """JointLoop with the compiled tick path where it applies (module docstring)."""

    tick_path: tick_path.TickPath | None = None  # realtime over a same-host inbox (own_receive)
    _tick_path_pubs: tuple[MqPublisher, MqPublisher] | None = None  # its state's and command's

    def handle(self, key: str, payload: bytes, recv_ns: int) -> None:
        """JointLoop.handle; then, with the compiled tick path, whether it may take the next."""
        super().handle(key, payload, recv_ns)
        if self.tick_path is not None:
            self._arm_tick_path()

    def own_receive(self, claim: InboxClaim) -> InboxClaim:
        """Realtime over a same-host inbox that the node may read itself (Transport.raw_inbox: no
        faults on it), with the state and the command each to one same-host inbox: the compiled
        tick path waits on the inbox, and takes the steady ticks' messages itself; else `claim`."""
        raw = self.transport.raw_inbox()
        state_pub, command_pub = self.state_pub, self.command_pub
        if raw is None or not self.realtime:
            return claim
        if not (isinstance(state_pub, MqPublisher) and isinstance(command_pub, MqPublisher)):
            return claim
        inbox, message_size, dispatch = raw
        self._tick_path_pubs = state_pub, command_pub
        self.tick_path = tick_path.TickPath(
            self, _ACTIVE, self.joint, inbox, message_size, dispatch,
            self.sample_key.encode(), self.torque_key.encode(), SAMPLE_TAG, TORQUE_TAG,
            state_pub.prefix[:-1], (state_pub.link, state_pub.names[0]), STATE_TAG,
            command_pub.prefix[:-1], (command_pub.link, command_pub.names[0]), COMMAND_TAG,
            state_pub.transport.count_drop,
        )  # fmt: skip
        with self._lock:
            self._arm_tick_path()
        return self.tick_path.receive, claim[1]

    def _arm_tick_path(self) -> None:
        """Arm the compiled tick path for the steady ticks (CT, RCT; ticking; the warm start's
        base named; the filter steady; both receivers' inboxes open), with the trajectory's piece
        of the last tick; else disarm it. Under the node's lock, after each message the Python
        path handled (`handle`): each may change any of these."""
        path, pubs, controller = self.tick_path, self._tick_path_pubs, self.controller
        if path is None or pubs is None:
            return
        base = self.warm_start.base
        steady = controller.estimator.steady_step() if controller is not None else None
        state_queues, command_queues = pubs[0].descriptors(), pubs[1].descriptors()
        state_queue = state_queues[0] if state_queues is not None and len(state_queues) == 1 else None
        command_queue = command_queues[0] if command_queues is not None and len(command_queues) == 1 else None
        if (
            not self.ticking()
            or controller is None
            or not self.with_dynamics
            or base is None
            or steady is None
            or state_queue is None
            or command_queue is None
        ):
            path.disarm()
            return
        x, gain, T, half_T2 = steady
        path.arm(
            state_queue, command_queue, base, self.n_ticks, self.sim.settle_ticks, self.sim.period,
            controller.segments.piece(), x, gain, T, half_T2,
            controller.scheme.accel_law, controller.kp, controller.kv, controller.tau_max,
            self.state_latency, self.command_latency, self.yield_cpu is os.sched_yield,
        )  # fmt: skip

    def after_fast_sample(
        self, k: int, wire_k: int, sample_time: float, sim_time: float, send_ns: int, recv_ns: int,
        t: float, q: float, q_hat: float, v_hat: float, q_d: float, v_d: float, a_d: float, u: float,
    ) -> None:  # fmt: skip
        """The rest of a sample that the compiled path took (its state is out, the CPU yielded):
        as `_on_sample` after its put."""
        assert self.controller is not None
        st = new_state(JointState, (k, t, q, q_hat, v_hat, q_d, v_d, a_d, u, self.controller.J * u))
        self.controller.last = st
        self.last_k = k
        self.pending_overdue = self.schedule.overdue(send_ns, sample_time)
        self.pending = (k, sample_time, sim_time, recv_ns + self.torque_wait_ns)
        self.sample_row = (k, st, recv_ns, send_ns)
        self.counters["compiled_samples"] += 1
        self._sampled(k, st, recv_ns)

    def after_fast_torque(
        self, k: int, wire_k: int, sample_time: float, recv_ns: int, send_ns: int, tau: float, sent_ns: int
    ) -> None:
        """The rest of a τ(k) that the compiled path took (its command is out, unflagged; the CPU
        yielded): as `_on_torque` and `_command` after its put."""
        self.torque_row = (k, recv_ns, send_ns)
        self.pending = None
        self.misses.on_time()
        self.counters["compiled_torques"] += 1
        self._commanded(k, sample_time, tau, 0, False, sent_ns)
