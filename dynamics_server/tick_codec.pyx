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

In realtime over the same-host queues the server's serve loop waits on its inbox through
`StateInbox` (the wait without the GIL; each JOINT_STATE filed with no Python object made, the
sixth handed to the node's τ(k)), and τ(k) goes into the six joints' inboxes from
`TorqueEncoder.send` (six mq_sends): in a tick the server wakes six times, each a cold start on
this VM, and its Python around the filer (the transport's receive, the node's dispatch) and the
publisher's put cost more than the filing itself. tests/test_dynamics_state_inbox.py holds both
to the Python path's TORQUEs, counts and rows.
"""

from libc.stdint cimport int64_t, uint8_t, uint16_t, uint32_t
from libc.errno cimport EAGAIN, EBADF, EINTR, ETIMEDOUT, errno
from libc.stdlib cimport free, malloc
from libc.string cimport memcmp, memcpy
from posix.time cimport CLOCK_MONOTONIC, CLOCK_REALTIME, clock_gettime, timespec
from cpython.bytes cimport PyBytes_AS_STRING, PyBytes_FromStringAndSize, PyBytes_GET_SIZE

import logging

import numpy as np

log = logging.getLogger(__name__)

cdef extern from "<mqueue.h>" nogil:
    ctypedef int mqd_t
    ssize_t mq_timedreceive(mqd_t mqdes, char *msg, size_t msg_len, unsigned int *prio,
                            const timespec *abs_timeout)
    int mq_send(mqd_t mqdes, const char *msg, size_t msg_len, unsigned int prio)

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
    OUT_SIZE = 384  # bytes of an outgoing queue message: the key, a NUL, a TORQUE

#: what StateFiler.file made of a payload
cdef enum:
    C_NOT_STATE = -1
    C_NO_SLOT = -2
    C_FILED = 0
    C_COMPLETE = 1

NOT_STATE = C_NOT_STATE  # not a JOINT_STATE of joints 0..5 (the general decode's: it counts what it drops)
NO_SLOT = C_NO_SLOT  # a JOINT_STATE of a tick with no open slot (`tick`, `sample_time` say which)
FILED = C_FILED  # filed in its tick's slot
COMPLETE = C_COMPLETE  # filed, and the tick's six inputs are in (`tick` says which)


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
        return self._file(PyBytes_AS_STRING(payload), PyBytes_GET_SIZE(payload), recv_ns)

    cdef int _file(self, const char *payload, Py_ssize_t size, int64_t recv_ns) except? -3:
        cdef JointState s
        if size != sizeof(JointState):
            return C_NOT_STATE
        memcpy(&s, payload, sizeof(JointState))
        if s.tag != self.tag or s.joint >= 6:
            return C_NOT_STATE
        found = self.slots.get(s.k)
        if found is None:
            self.tick, self.sample_time = s.k, s.sample_time
            return C_NO_SLOT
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
            return C_COMPLETE
        return C_FILED


cdef class TorqueEncoder:
    """TORQUE messages for all joints, each one memcpy (the same bytes as
    bus.wire.messages.encode_torque); `send` puts the last one into the joints' inboxes itself
    (`send_to`: their mq descriptors), with no Python on the way."""

    cdef Torque message
    cdef char out[OUT_SIZE]
    cdef size_t prefix_len
    cdef mqd_t queues[6]
    cdef int n_queues
    cdef tuple receivers
    cdef object count_drop

    def __init__(self, int version, int kind, int all_joints):
        self.message.version = version
        self.message.kind = kind
        self.message.joint = all_joints
        self.n_queues = 0

    def send_to(self, bytes key, tuple queues, tuple receivers, count_drop):
        """`send` puts each TORQUE, its key first (UTF-8, then a NUL: the queues' framing,
        bus.transports.mq_transport), into the inboxes of these descriptors (O_NONBLOCK: a full
        one is a drop, counted by count_drop(*receivers[i]), the transport's (link, node))."""
        if len(key) + 1 + sizeof(Torque) > OUT_SIZE or len(queues) > 6 or len(receivers) != len(queues):
            raise ValueError("a key too long or more than six inboxes for the TORQUE's direct send")
        self.prefix_len = len(key) + 1
        memcpy(self.out, PyBytes_AS_STRING(key + b"\0"), self.prefix_len)
        for i in range(len(queues)):
            self.queues[i] = queues[i]
        self.n_queues = len(queues)
        self.receivers, self.count_drop = receivers, count_drop

    def send(self):
        """The last TORQUE encoded into every inbox of `send_to`, in their order."""
        cdef int i
        cdef size_t size = self.prefix_len + sizeof(Torque)
        memcpy(self.out + self.prefix_len, &self.message, sizeof(Torque))
        for i in range(self.n_queues):
            if mq_send(self.queues[i], self.out, size, 0) != 0:
                if errno != EAGAIN:
                    raise OSError(errno, f"mq_send to {self.receivers[i][1]}")
                self.count_drop(*self.receivers[i])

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


cdef class StateInbox:
    """The dynamics server's same-host inbox read here (realtime over the queues): each
    JOINT_STATE filed by `filer` with no Python on the way, the sixth of a tick handed to
    `compute(tick, recv_ns)` (the node's τ(k): while the node is in state `active`); anything
    else — a state of a tick with no slot yet, a malformed one, any other message — to
    `dispatch(message)`, the transport's, and so to the node's Python handlers, as without it.
    The node's `lock` is held while a state is filed or computed here."""

    cdef StateFiler filer
    cdef object node, active, compute, dispatch, acquire, release
    cdef mqd_t inbox
    cdef char *buffer
    cdef size_t buffer_size
    cdef bytes stem  # the states' keys up to the joint (ddarm/fieldbus/state/), as the queue carries them
    cdef public long long taken  # states filed here (the node zeroes it at each configure)

    def __cinit__(self):
        self.buffer = NULL

    def __init__(self, StateFiler filer, node, active, lock, compute, int inbox, size_t message_size,
                 dispatch, bytes state_stem):
        self.filer, self.node, self.active, self.compute = filer, node, active, compute
        self.acquire, self.release = lock.acquire, lock.release
        self.inbox, self.dispatch, self.stem = inbox, dispatch, state_stem
        self.buffer = <char *>malloc(message_size)
        if self.buffer == NULL:
            raise MemoryError()
        self.buffer_size = message_size
        self.taken = 0

    def __dealloc__(self):
        free(self.buffer)

    def receive(self, double timeout):
        """Wait up to `timeout` s (0: do not wait) for one message and handle it (the class
        docstring). True if one came, False if none did (or a signal ended the wait), None once
        the inbox is gone (closed under us)."""
        cdef timespec until
        cdef ssize_t n
        cdef int64_t recv_ns
        cdef size_t stem_len = PyBytes_GET_SIZE(self.stem)
        cdef const char *nul
        cdef Py_ssize_t key_len
        clock_gettime(CLOCK_REALTIME, &until)
        if timeout > 0:
            until.tv_sec += <long>timeout
            until.tv_nsec += <long>((timeout - <long>timeout) * 1e9)
            if until.tv_nsec >= 1000000000:
                until.tv_sec += 1
                until.tv_nsec -= 1000000000
        with nogil:
            n = mq_timedreceive(self.inbox, self.buffer, self.buffer_size, NULL, &until)
        if n < 0:
            if errno == ETIMEDOUT or errno == EAGAIN or errno == EINTR:
                return False
            if errno == EBADF:
                return None
            raise OSError(errno, "mq_timedreceive on the dynamics server's inbox")
        clock_gettime(CLOCK_MONOTONIC, &until)
        recv_ns = <int64_t>until.tv_sec * 1000000000 + until.tv_nsec
        key_len = <Py_ssize_t>n - <Py_ssize_t>sizeof(JointState) - 1  # a state's key, then a NUL
        if key_len > <Py_ssize_t>stem_len and self.buffer[key_len] == 0 and memcmp(
            self.buffer, PyBytes_AS_STRING(self.stem), stem_len
        ) == 0:
            if self._file(self.buffer + key_len + 1, recv_ns):
                return True
        self.dispatch(PyBytes_FromStringAndSize(self.buffer, n))
        return True

    cdef bint _file(self, const char *payload, int64_t recv_ns) except -1:
        """Filed (or computed) here: True; to be handed on: False."""
        cdef int filed
        self.acquire()
        try:
            filed = self.filer._file(payload, sizeof(JointState), recv_ns)
            if filed == C_FILED:
                self.taken += 1
                return True
            if filed == C_COMPLETE:
                self.taken += 1
                if self.node.state is self.active:
                    self.compute(self.filer.tick, recv_ns)
                return True
            return False
        except Exception:
            log.exception("dynamics: the compiled inbox's state failed")
            return True
        finally:
            self.release()
