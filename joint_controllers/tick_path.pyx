# cython: language_level=3, boundscheck=False, wraparound=False, initializedcheck=False, cdivision=True
"""A joint's tick path over its same-host inbox, compiled: SAMPLE in → JOINT_STATE out, τ(k) in →
COMMAND out, from the inbox's wake-up to the put and the yield, with no Python on the way.

Why compiled: in a realtime CT tick over the queues the six joints' handlers run three to a CPU,
one after another, twice a tick (the sample, then τ(k)); each wake-up finds its caches cold, and
the Python of a handler — the receive loop, the dispatch, the inline read, the bookkeeping, the
encode, the put — costs ~25–30 µs cold against 5–8 warm (bench/joint_tick.py), of which the
filter and the law are 2–6 (docs/realtime.md, 2026-12-22). Here the same steps are a
mq_timedreceive, a memcpy, the arithmetic and a mq_send.

`TickPath.receive(timeout)` takes the place of the transport's receive_one in the joint's serve
loop (bus.node.Node._serve_inbox). It waits on the inbox (without the GIL), then:

* a SAMPLE or TORQUE that the fast path can take (`armed` and the checks below) is handled here,
  under the node's lock: the state (or the command) out, the CPU yielded, then the node's
  after-hook in Python (JointLoop.after_fast_sample / after_fast_torque: the records, the
  counters, the pending tick), off the tick's path;
* anything else goes to the transport's own dispatch (`dispatch(message)`: the subscriptions,
  the node's Python handlers) as before, unchanged.

The fast sample is the Python path's steady case, the same arithmetic in the same order (a test
holds the two to the last bit): wire tick K ≥ base, row k = K − base in 0..n_ticks−1 and past
the last handled, no tick pending, a finite angle, t = (k − settle_ticks)·T inside the
trajectory piece that was armed. Then

    q_d, v_d, a_d = the piece's quintic at τ = t − t_start (Horner; or its held angle, at rest)
    q⁻ = q̂ + T v̂ + T²/2 â,  v⁻ = v̂ + T â,  y = q − q⁻          (the steady Kalman step, gain K)
    q̂ = q⁻ + K₀ y,  v̂ = v⁻ + K₁ y,  â = â + K₂ y                (in the estimator's own array)
    u = k_p (q_d − q) − k_v v̂ | + k_v (v_d − v̂) | + a_d           (eq. 2, 3, 4)

and the JOINT_STATE (q, v̂, u) goes out. The fast τ(k) is that pending tick's, finite and within
±τ_max: the COMMAND goes out unflagged. Every other case (warm start, a miss, a fallback, a
saturated or corrupt τ, a new piece, a lost sample) is the Python path's.

Byte layouts (bus.wire.messages; little-endian, packed; the header's first two bytes read as one
u16 tag = version | type << 8):

    SAMPLE       u16 tag, u16 joint, u32 k, f64 sample_time, f64 sim_time, i64 send_ns,
                 6 × i64 counts, 6 × f64 q (rad), 6 × f64 v (rad/s)
    JOINT_STATE  header, f64 q (rad), f64 v_hat (rad/s), f64 u (rad/s²)
    TORQUE       header, 6 × f64 τ (N·m), i64 compute_ns
    COMMAND      header, f64 τ (N·m), u8 flags

joint_controllers.loop checks at import that these sizes are bus.wire.messages' sizes.
"""

from libc.errno cimport EAGAIN, EBADF, EINTR, ETIMEDOUT, errno
from libc.math cimport isfinite
from libc.stdint cimport int64_t, uint8_t, uint16_t, uint32_t
from libc.stdlib cimport free, malloc
from libc.string cimport memcmp, memcpy
from posix.time cimport CLOCK_MONOTONIC, CLOCK_REALTIME, clock_gettime, timespec
from cpython.bytes cimport PyBytes_AS_STRING, PyBytes_FromStringAndSize, PyBytes_GET_SIZE

import logging

log = logging.getLogger(__name__)


cdef extern from "<mqueue.h>" nogil:
    ctypedef int mqd_t
    ssize_t mq_timedreceive(mqd_t mqdes, char *msg, size_t msg_len, unsigned int *prio,
                            const timespec *abs_timeout)
    int mq_send(mqd_t mqdes, const char *msg, size_t msg_len, unsigned int prio)

cdef extern from "<sched.h>" nogil:
    int sched_yield()


cdef packed struct Header:
    uint16_t tag
    uint16_t joint
    uint32_t k
    double sample_time
    double sim_time
    int64_t send_ns

cdef packed struct Sample:
    Header h
    int64_t counts[6]
    double q[6]
    double v[6]

cdef packed struct JointState:
    Header h
    double q
    double v_hat
    double u

cdef packed struct Torque:
    Header h
    double tau[6]
    int64_t compute_ns

cdef packed struct Command:
    Header h
    double tau
    uint8_t flags

#: bytes of each message
SAMPLE_SIZE = sizeof(Sample)
STATE_SIZE = sizeof(JointState)
TORQUE_SIZE = sizeof(Torque)
COMMAND_SIZE = sizeof(Command)

cdef enum:
    ALL_JOINTS = 0xFFFF
    MAX_PREFIX = 256  # bytes of a key and its NUL, at most
    OUT_SIZE = 320  # bytes of an outgoing queue message: the key, a NUL, a JOINT_STATE or COMMAND


cdef inline int64_t monotonic_ns() noexcept nogil:
    cdef timespec ts
    clock_gettime(CLOCK_MONOTONIC, &ts)
    return <int64_t>ts.tv_sec * 1000000000 + ts.tv_nsec


cdef class TickPath:
    """Joint `joint`'s compiled tick path (module docstring) while `node` (the JointLoop) is in
    state `active` (State.ACTIVE), on its inbox (an mq descriptor,
    `inbox`, and its message size), handing what it does not take to `dispatch(message)`, the
    transport's. `node` is the JointLoop: its `_lock` is held while a message is handled here,
    and its after-hooks run after each fast message. Keys are the links' keys as the queues carry
    them (UTF-8, then a NUL). A put into a full inbox is counted by `count_drop(*state_drop)`
    (`*command_drop`): the transport's count, by link and receiver."""

    cdef object node, active, dispatch, acquire, release, count_drop
    cdef object after_sample, after_torque
    cdef mqd_t inbox, state_queue, command_queue
    cdef char *buffer
    cdef size_t buffer_size
    cdef bytes sample_prefix, torque_prefix
    cdef char state_out[OUT_SIZE]
    cdef char command_out[OUT_SIZE]
    cdef size_t state_prefix_len, command_prefix_len
    cdef tuple state_drop, command_drop
    cdef uint16_t sample_tag, torque_tag
    cdef int joint
    # armed (`arm`): the run's numbers and the steady filter's, while the fast path may run
    cdef public bint armed
    cdef int64_t base, n_ticks, settle_ticks
    cdef double period, state_latency, command_latency, tau_max
    cdef double lo, hi, t_start, held_q
    cdef bint held, yields
    cdef double c[6]
    cdef double[::1] x
    cdef double K0, K1, K2, T, half_T2
    cdef int accel_law
    cdef double kp, kv
    cdef JointState state
    cdef Command command

    def __cinit__(self):
        self.buffer = NULL

    def __init__(
        self, node, active, int joint, int inbox, size_t message_size, dispatch,
        bytes sample_key, bytes torque_key, int sample_tag, int torque_tag,
        bytes state_key, tuple state_drop, int state_tag,
        bytes command_key, tuple command_drop, int command_tag,
        count_drop,
    ):
        if len(state_key) + 1 > MAX_PREFIX or len(command_key) + 1 > MAX_PREFIX:
            raise ValueError("a key longer than the tick path's room for it")
        self.node, self.active, self.joint, self.inbox, self.dispatch = node, active, joint, inbox, dispatch
        self.acquire, self.release = node._lock.acquire, node._lock.release
        self.after_sample, self.after_torque = node.after_fast_sample, node.after_fast_torque
        self.buffer = <char *>malloc(message_size)
        if self.buffer == NULL:
            raise MemoryError()
        self.buffer_size = message_size
        self.sample_prefix, self.torque_prefix = sample_key + b"\0", torque_key + b"\0"
        self.sample_tag, self.torque_tag = sample_tag, torque_tag
        self.state_prefix_len, self.command_prefix_len = len(state_key) + 1, len(command_key) + 1
        memcpy(self.state_out, PyBytes_AS_STRING(state_key + b"\0"), self.state_prefix_len)
        memcpy(self.command_out, PyBytes_AS_STRING(command_key + b"\0"), self.command_prefix_len)
        self.state_drop, self.command_drop, self.count_drop = state_drop, command_drop, count_drop
        self.state.h.tag, self.state.h.joint = state_tag, joint
        self.command.h.tag, self.command.h.joint = command_tag, joint
        self.armed = False

    def __dealloc__(self):
        free(self.buffer)

    def arm(
        self, int state_queue, int command_queue, int64_t base, int64_t n_ticks, int64_t settle_ticks, double period,
        tuple piece, double[::1] x, tuple gain, double T, double half_T2,
        int accel_law, double kp, double kv, double tau_max,
        double state_latency, double command_latency, bint yields,
    ):
        """Let the fast path run, its states to the descriptor state_queue and its commands to
        command_queue (O_NONBLOCK: a full inbox is a drop, counted); row 0 is wire tick `base`, n_ticks rows, t = (k − settle)·period;
        `piece` the trajectory piece (lo, hi, t_start, coeffs | None, held: SegmentTable's);
        the steady filter: its state `x` [q̂, v̂, â] (the estimator's own array, updated in
        place), its gain (K₀, K₁, K₂) and F's T and T²/2; the law; the amplifier limit (N·m);
        the simulated hops' latencies (s, added to sim_time); whether to yield after a put."""
        lo, hi, t_start, coeffs, held = piece
        self.state_queue, self.command_queue = state_queue, command_queue
        self.lo, self.hi, self.t_start = lo, hi, t_start
        self.held = coeffs is None
        if self.held:
            self.held_q = held[0]
        else:
            for i in range(6):
                self.c[i] = coeffs[i]
        self.base, self.n_ticks, self.settle_ticks, self.period = base, n_ticks, settle_ticks, period
        self.x = x
        self.K0, self.K1, self.K2 = gain
        self.T, self.half_T2 = T, half_T2
        self.accel_law, self.kp, self.kv, self.tau_max = accel_law, kp, kv, tau_max
        self.state_latency, self.command_latency, self.yields = state_latency, command_latency, yields
        self.armed = True

    def disarm(self):
        """Everything through the Python path from now on (until `arm`)."""
        self.armed = False
        self.x = None

    def receive(self, double timeout):
        """Wait up to `timeout` s (0: do not wait) for one message on the inbox and handle it
        (module docstring). True if one came, False if none did (or a signal ended the wait),
        None once the inbox is gone (closed under us)."""
        cdef timespec until
        cdef ssize_t n
        cdef int64_t recv_ns
        cdef size_t plen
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
            raise OSError(errno, f"mq_timedreceive on the joint's inbox")
        recv_ns = monotonic_ns()
        if self.armed:
            plen = PyBytes_GET_SIZE(self.sample_prefix)
            if <size_t>n == plen + sizeof(Sample) and memcmp(self.buffer, PyBytes_AS_STRING(self.sample_prefix), plen) == 0:
                if self._locked_sample(self.buffer + plen, recv_ns):
                    return True
            else:
                plen = PyBytes_GET_SIZE(self.torque_prefix)
                if <size_t>n == plen + sizeof(Torque) and memcmp(self.buffer, PyBytes_AS_STRING(self.torque_prefix), plen) == 0:
                    if self._locked_torque(self.buffer + plen, recv_ns):
                        return True
        self.dispatch(PyBytes_FromStringAndSize(self.buffer, n))
        return True

    cdef bint _locked_sample(self, const char *payload, int64_t recv_ns) except -1:
        """The sample taken here (True), or to be handed on (False): under the node's lock, armed
        and the node ACTIVE (a state that changed without a message, as on the supervisor's
        silence, ends the fast path as it ends the Python path's). An exception from the
        after-hook is logged, as the transport logs its callbacks' (the message was taken)."""
        self.acquire()
        try:
            return self.armed and self.node.state is self.active and self._sample(payload, recv_ns)
        except Exception:
            log.exception("joint%d: the compiled tick path's sample failed", self.joint + 1)
            return True
        finally:
            self.release()

    cdef bint _locked_torque(self, const char *payload, int64_t recv_ns) except -1:
        """τ(k) taken here, or to be handed on: as `_locked_sample`."""
        self.acquire()
        try:
            return self.armed and self.node.state is self.active and self._torque(payload, recv_ns)
        except Exception:
            log.exception("joint%d: the compiled tick path's τ(k) failed", self.joint + 1)
            return True
        finally:
            self.release()

    cdef bint _sample(self, const char *payload, int64_t recv_ns) except -1:
        cdef Sample s
        cdef int64_t wire_k, k
        cdef double t, tau, q, q_d, v_d, a_d, q_prior, v_prior, y, q_hat, v_hat, e, u
        cdef double c0, c1, c2, c3, c4, c5
        memcpy(&s, payload, sizeof(Sample))
        if s.h.tag != self.sample_tag or not (s.h.joint < 6 or s.h.joint == ALL_JOINTS):
            return False
        wire_k = s.h.k
        k = wire_k - self.base
        if k < 0 or k >= self.n_ticks:
            return False
        node = self.node
        if k <= <int64_t>node.last_k or node.pending is not None:
            return False
        q = s.q[self.joint]
        if not isfinite(q):
            return False
        t = (k - self.settle_ticks) * self.period
        if not (self.lo <= t < self.hi):
            return False
        if self.held:
            q_d, v_d, a_d = self.held_q, 0.0, 0.0
        else:
            tau = t - self.t_start
            c0, c1, c2, c3, c4, c5 = self.c[0], self.c[1], self.c[2], self.c[3], self.c[4], self.c[5]
            q_d = c0 + tau * (c1 + tau * (c2 + tau * (c3 + tau * (c4 + tau * c5))))
            v_d = c1 + tau * (2 * c2 + tau * (3 * c3 + tau * (4 * c4 + tau * 5 * c5)))
            a_d = 2 * c2 + tau * (6 * c3 + tau * (12 * c4 + tau * 20 * c5))
        x = self.x
        q_prior = x[0] + self.T * x[1] + self.half_T2 * x[2]
        v_prior = x[1] + self.T * x[2]
        y = q - q_prior
        q_hat = q_prior + self.K0 * y
        v_hat = v_prior + self.K1 * y
        x[0] = q_hat
        x[1] = v_hat
        x[2] = x[2] + self.K2 * y
        e = q_d - q
        if self.accel_law == 1:
            u = self.kp * e - self.kv * v_hat
        elif self.accel_law == 2:
            u = self.kp * e + self.kv * (v_d - v_hat)
        else:
            u = self.kp * e + self.kv * (v_d - v_hat) + a_d
        self.state.h.k = s.h.k
        self.state.h.sample_time = s.h.sample_time
        self.state.h.sim_time = s.h.sim_time + self.state_latency
        self.state.h.send_ns = monotonic_ns()
        self.state.q, self.state.v_hat, self.state.u = q, v_hat, u
        memcpy(self.state_out + self.state_prefix_len, &self.state, sizeof(JointState))
        if mq_send(self.state_queue, self.state_out, self.state_prefix_len + sizeof(JointState), 0) != 0:
            self._send_failed(self.state_drop)
        if self.yields:
            sched_yield()
        self.after_sample(
            k, wire_k, s.h.sample_time, s.h.sim_time, s.h.send_ns, recv_ns, t, q, q_hat, v_hat,
            q_d, v_d, a_d, u,
        )
        return True

    cdef bint _torque(self, const char *payload, int64_t recv_ns) except -1:
        cdef Torque s
        cdef int64_t wire_k, k, now
        cdef double tau, sample_time
        memcpy(&s, payload, sizeof(Torque))
        if s.h.tag != self.torque_tag or not (s.h.joint < 6 or s.h.joint == ALL_JOINTS):
            return False
        wire_k = s.h.k
        k = wire_k - self.base
        pending = self.node.pending
        if k < 0 or pending is None or <int64_t>pending[0] != k:
            return False
        tau = s.tau[self.joint]
        if not (-self.tau_max <= tau <= self.tau_max):  # (NaN too): the Python path's
            return False
        sample_time = pending[1]
        now = monotonic_ns()
        self.command.h.k = s.h.k
        self.command.h.sample_time = sample_time
        self.command.h.sim_time = s.h.sim_time + self.command_latency
        self.command.h.send_ns = now
        self.command.tau, self.command.flags = tau, 0
        memcpy(self.command_out + self.command_prefix_len, &self.command, sizeof(Command))
        if mq_send(self.command_queue, self.command_out, self.command_prefix_len + sizeof(Command), 0) != 0:
            self._send_failed(self.command_drop)
        if self.yields:
            sched_yield()
        self.after_torque(k, wire_k, sample_time, recv_ns, s.h.send_ns, tau, now)
        return True

    cdef int _send_failed(self, tuple drop) except -1:
        """A send that failed: a full inbox (EAGAIN) is a counted drop (bus.transports.mq_transport)."""
        if errno == EAGAIN:
            self.count_drop(*drop)
            return 0
        raise OSError(errno, f"mq_send to {drop[1]}")
