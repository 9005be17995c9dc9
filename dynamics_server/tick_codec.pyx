# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False
"""The dynamics server's tick path, compiled: JOINT_STATE in, filed in its tick's slot; TORQUE out.

Why compiled: the server's work for one tick — six JOINT_STATEs decoded and filed, τ(k) by
Pinocchio's RNEA, the TORQUE encoded — costs ~9.5 µs through the same steps in Python on this
VM, whose periodic ~10 µs stops then land on more than 1 % of ticks (p99 ~20 µs against the ≤ 10
asked); the same work with no bookkeeping at all (bench/dynamics_tick.py: bare) is ~5.5 µs.
Here the decode and the filing are a memcpy and a few stores, the encode one memcpy: ~6 µs
a tick in all, ~2 of it the RNEA call (docs/realtime.md, 2026-12-22).

The byte layouts are bus.wire.messages' (the shared contract; little-endian, packed):

    JOINT_STATE  u16 tag (version | type << 8), u16 joint, u32 k, f64 sample_time,
                 f64 sim_time, i64 send_ns, f64 q (rad), f64 v_hat (rad/s), f64 u (rad/s²)
    TORQUE       u8 version, u8 type, u16 joint (ALL_JOINTS), u32 k, f64 sample_time,
                 f64 sim_time, i64 send_ns, 6 × f64 τ (N·m), i64 compute_ns

dynamics_server.node checks at import that these sizes are bus.wire.messages' sizes, and
tests/test_dynamics_tick_codec.py that both codecs read and write the same bytes.
"""

from libc.stdint cimport int64_t, uint8_t, uint16_t, uint32_t
from libc.string cimport memcpy
from cpython.bytes cimport PyBytes_AS_STRING, PyBytes_FromStringAndSize, PyBytes_GET_SIZE

import numpy as np

cdef packed struct JointState:
    uint16_t tag
    uint16_t joint
    uint32_t k
    double sample_time
    double sim_time
    int64_t send_ns
    double q
    double v_hat
    double u

cdef packed struct Torque:
    uint8_t version
    uint8_t kind
    uint16_t joint
    uint32_t k
    double sample_time
    double sim_time
    int64_t send_ns
    double tau[6]
    int64_t compute_ns

#: bytes of a JOINT_STATE and of a TORQUE message
STATE_SIZE = sizeof(JointState)
TORQUE_SIZE = sizeof(Torque)

cdef enum:
    ALL_SIX = 0x3F  # the mask of a tick whose six inputs are in (bit j: joint j's)

#: what StateFiler.file made of a payload
NOT_STATE = -1  # not a JOINT_STATE of joints 0..5 (the general decode's: it counts what it drops)
NO_SLOT = -2  # a JOINT_STATE of a tick with no open slot (`tick`, `sample_time` say which)
FILED = 0  # filed in its tick's slot
COMPLETE = 1  # filed, and the tick's six inputs are in (`tick` says which)


cdef class TickSlot:
    """Tick k's inputs as they come: `inputs` = [q_0..q_5, v̂_0..v̂_5, u_0..u_5] (rad, rad/s,
    rad/s²) in one float64 array, read as the views q, v, u (Pinocchio's arguments, no copy at
    completion); mask (bit j: joint j's input is in); latency_ns (each state hop's, ns:
    recv − send, `not_measured` without a send time, −1 while missing); sim_time (the latest
    input's, s); sample_time (the tick's sample instant, s: its first input's). Reused for a
    later tick (`reset`): no array is made on the tick."""

    cdef public object inputs, q, v, u
    cdef double[::1] values
    cdef public int mask
    cdef public double sim_time, sample_time
    cdef public list latency_ns

    def __init__(self):
        self.inputs = np.zeros(18)
        self.values = self.inputs
        self.q, self.v, self.u = self.inputs[:6], self.inputs[6:12], self.inputs[12:]
        self.reset(0.0)

    cpdef reset(self, double sample_time):
        """Empty, for a tick sampled at sample_time (its old values stay until overwritten: all
        18 are before the mask is complete)."""
        self.mask = 0
        self.latency_ns = [-1] * 6
        self.sim_time = 0.0
        self.sample_time = sample_time


cdef class StateFiler:
    """Files each JOINT_STATE payload in the slot of its tick: `slots` (wire tick → TickSlot,
    the node's dict: the node opens and drops slots, the filer only fills them)."""

    cdef public dict slots
    cdef uint16_t tag
    cdef int64_t not_measured
    cdef public unsigned int tick  # the tick of the last NO_SLOT or COMPLETE
    cdef public double sample_time  # its sample time (NO_SLOT: to open its slot with)

    def __init__(self, dict slots, int state_tag, int64_t latency_not_measured):
        self.slots = slots
        self.tag = state_tag
        self.not_measured = latency_not_measured
        self.tick = 0
        self.sample_time = 0.0

    cpdef int file(self, bytes payload, int64_t recv_ns):
        """One payload received at recv_ns (CLOCK_MONOTONIC, ns): NOT_STATE, NO_SLOT, FILED or
        COMPLETE. A joint's input filed twice in a tick is overwritten (the last one counts)."""
        cdef JointState s
        if PyBytes_GET_SIZE(payload) != sizeof(JointState):
            return NOT_STATE
        memcpy(&s, PyBytes_AS_STRING(payload), sizeof(JointState))
        if s.tag != self.tag or s.joint >= 6:
            return NOT_STATE
        found = self.slots.get(s.k)
        if found is None:
            self.tick, self.sample_time = s.k, s.sample_time
            return NO_SLOT
        cdef TickSlot slot = <TickSlot>found
        cdef int j = s.joint
        if slot.mask == 0:  # the tick's first input (its slot may be opened ahead)
            slot.sample_time = s.sample_time
        slot.values[j] = s.q
        slot.values[6 + j] = s.v_hat
        slot.values[12 + j] = s.u
        slot.latency_ns[j] = recv_ns - s.send_ns if s.send_ns else self.not_measured
        if s.sim_time > slot.sim_time:
            slot.sim_time = s.sim_time
        slot.mask |= 1 << j
        if slot.mask == ALL_SIX:
            self.tick = s.k
            return COMPLETE
        return FILED


cdef class TorqueEncoder:
    """TORQUE messages for all joints, each one memcpy (the same bytes as
    bus.wire.messages.encode_torque)."""

    cdef Torque message

    def __init__(self, int version, int kind, int all_joints):
        self.message.version = version
        self.message.kind = kind
        self.message.joint = all_joints

    def encode(
        self, uint32_t k, double sample_time, double sim_time, int64_t send_ns,
        const double[::1] tau, int64_t compute_ns,
    ):
        """The TORQUE of tick k: τ (6 N·m) and its compute time (ns), sent at send_ns."""
        cdef int i
        if tau.shape[0] != 6:
            raise ValueError(f"a TORQUE carries 6 torques, not {tau.shape[0]}")
        self.message.k = k
        self.message.sample_time = sample_time
        self.message.sim_time = sim_time
        self.message.send_ns = send_ns
        for i in range(6):
            self.message.tau[i] = tau[i]
        self.message.compute_ns = compute_ns
        return PyBytes_FromStringAndSize(<char *>&self.message, sizeof(Torque))
