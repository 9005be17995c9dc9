"""A same-host link over POSIX message queues (posix-ipc): one inbox per receiving node.

Link spec ``mq:NAMESPACE`` (``ddarm run --fieldbus mq --wiring mq``: the launcher adds a
namespace of its own run, so two runs on one host never cross). A node has one inbox per
namespace, ``/ddarm.NAMESPACE.NODE``, whatever links of that namespace it reads (the fieldbus and
the wiring on the same namespace are one MqTransport: bus.transports.can_transport.open_bus). Who receives
what is the key table's (`receivers`, from bus.wire.messages' table): a publisher sends each message
to the inbox of every node that reads its key, a node's subscriptions (wildcards too) filter what
comes into its own inbox.

One queue message = the key (UTF-8), a NUL, the payload; an empty key is a wake-up (`wake`).
Who waits on the inbox: a receive thread per transport blocks in mq_timedreceive and runs the
matching subscriptions' callbacks itself (no hand-off), until a node's serve loop claims the
inbox (`claim_receive`): then the receive thread ends and the serve loop waits on the inbox
itself, with its next deadline as the timeout, so a tick message costs one wake-up of one
thread. Sends never block on tick data: a full inbox is a counted drop (`drops`, by link and
receiver; a blocking send into a full queue deadlocked the CT chain at 1 ms: the dynamics and
the joints each waiting on the other's inbox); reliable publishers (lockstep, the trajectory's
segments) wait up to RELIABLE_WAIT_S for room, then count a drop (and an inbox that made them wait
that long in vain is tried without a wait until it takes one again). A queue holds INBOX_DEPTH
messages where the host allows it (`fs.mqueue.msg_max`, 10 by default, bounds it; root may raise
it), else msg_max.

Queues outlive their processes until unlinked, also after a ``kill -9``. Each node unlinks its
inbox when it closes; and every transport records its namespace and its process in
REGISTRY_DIR, so `clean_stale()` (the launcher calls it before every run) unlinks the queues of
namespaces whose processes are all gone.
"""

from __future__ import annotations

import json
import logging
import os
import re
import threading
from pathlib import Path
from typing import Any

from bus.model.config import FIELDBUS, WIRING
from bus.transports.transport import (
    MAX_MATCH_CACHE,
    BusError,
    Callback,
    InboxClaim,
    Publisher,
    RawInbox,
    Subscribers,
    Subscription,
    Transport,
    TransportConfig,
    TransportUnavailable,
)

log = logging.getLogger(__name__)

JOINTS = tuple(f"joint{j}" for j in range(1, 7))
INBOX_DEPTH = 64
MESSAGE_SIZE = 1024  # bytes; the largest tick message (a SAMPLE) is ~200 with its key
RELIABLE_WAIT_S = 1.0
RECEIVE_TIMEOUT_S = 0.05  # the receive thread's poll of its stop flag
REGISTRY_DIR = Path(os.environ.get("DDARM_MQ_REGISTRY", "/tmp/ddarm-mq"))
NAMESPACE = re.compile(r"[A-Za-z0-9_-]{1,64}")


def receivers(key: str) -> tuple[str, ...]:
    """The nodes that read `key` (bus.wire.messages' key table; prefix and link chunks first)."""
    chunks = key.split("/")[1:]
    match chunks:
        case ["wiring", "sample"] | ["fieldbus", "torque"]:
            return JOINTS
        case ["wiring", "command", _]:
            return ("plant",)
        case ["fieldbus", "state", _]:
            return ("dynamics",)
        case ["fieldbus", "segment", j] if j in "123456" and len(j) == 1:
            return (f"joint{j}",)
        case ["fieldbus" | "wiring", *_]:
            return ()
    raise ValueError(f"{key!r} is not a key of a link")


#: the nodes with an inbox on each link
INBOXES = {FIELDBUS: ("dynamics", *JOINTS), WIRING: ("plant", *JOINTS)}
#: every node that may have an inbox
INBOX_NODES = tuple(dict.fromkeys(n for nodes in INBOXES.values() for n in nodes))


def parse_link(spec: str) -> str:
    """The namespace of ``mq:NAMESPACE``; ValueError otherwise."""
    kind, _, namespace = spec.partition(":")
    if kind != "mq" or not NAMESPACE.fullmatch(namespace):
        raise ValueError(f"{spec!r}: expected mq:NAMESPACE (letters, digits, _ or -; up to 64)")
    return namespace


def queue_name(namespace: str, node: str) -> str:
    """The inbox of `node` in `namespace`."""
    return f"/ddarm.{namespace}.{node}"


def msg_max() -> int:
    """fs.mqueue.msg_max: the deepest queue this host lets a process create (10 by default)."""
    try:
        return int(Path("/proc/sys/fs/mqueue/msg_max").read_text())
    except (OSError, ValueError):
        return 10


def _open(name: str) -> Any:
    """The queue `name`, created if need be, INBOX_DEPTH deep, or msg_max where the host allows
    no deeper (raise it: `sysctl fs.mqueue.msg_max=64`)."""
    import posix_ipc

    error: Exception | None = None
    for depth in dict.fromkeys((INBOX_DEPTH, min(INBOX_DEPTH, msg_max()))):
        try:
            return posix_ipc.MessageQueue(
                name, posix_ipc.O_CREAT, mode=0o600, max_messages=depth, max_message_size=MESSAGE_SIZE
            )
        except ValueError as e:  # deeper than this host allows
            error = e
        except (posix_ipc.Error, OSError) as e:
            error = e
            break
    raise TransportUnavailable(f"mq: cannot open queue {name}: {error}") from error


class MqPublisher(Publisher):
    """Sends to the inbox of every node that reads `key`. Unreliable (tick data): through
    descriptors opened O_NONBLOCK, so a full inbox fails at once (a counted drop) with no
    timeout to compute (mq_send ~0.6 µs a message here, mq_timedsend ~0.95); reliable: waits up
    to RELIABLE_WAIT_S for room, then counts a drop."""

    def __init__(self, transport: MqTransport, key: str, reliable: bool) -> None:
        import posix_ipc

        super().__init__(key)
        self.transport = transport
        self.names = receivers(key)
        self.blocking = reliable
        self.targets: list[Any] = [transport.queue_to(node, reliable) for node in self.names]  # None: not yet
        self.link = key.split("/")[1]
        self.prefix = key.encode() + b"\0"
        self._busy = posix_ipc.BusyError
        self._interrupted = posix_ipc.SignalError

    def put(self, payload: bytes) -> None:
        if self._closed:
            raise BusError(f"{self!r} is closed")
        message = self.prefix + payload
        if self.blocking:
            self._put_waiting(message)
            return
        for i, queue in enumerate(self.targets):
            if queue is None and (queue := self._reopen(i)) is None:
                continue
            try:
                queue.send(message, None)
            except self._busy:
                self.transport.count_drop(self.link, self.names[i])
            except ValueError as e:  # too long for the queue's message size
                raise BusError(f"mq: {self.key}: {len(message)} bytes: {e}") from e

    def descriptors(self) -> tuple[int, ...] | None:
        """The mq descriptors of this publisher's receivers' inboxes, in `names`' order,
        O_NONBLOCK (a tick path that sends itself: joint_controllers.tick_path,
        dynamics_server.tick_codec); None if it is reliable or closed, or an inbox is not there
        (yet: nothing was sent, so no drop is counted)."""
        if self.blocking or self._closed:
            return None
        for i, queue in enumerate(self.targets):
            if queue is None:
                self.targets[i] = self.transport.queue_to(self.names[i], False)
        if any(queue is None for queue in self.targets):
            return None
        return tuple(int(queue.mqd) for queue in self.targets)

    def _reopen(self, i: int) -> Any:
        """Target i's inbox, opened now if its owner has created it since; None if it has not
        (yet), or has gone: then a counted drop."""
        node = self.names[i]
        queue = self.targets[i] = self.transport.queue_to(node, self.blocking)
        if queue is None:
            self.transport.count_drop(self.link, node)
        return queue

    def _put_waiting(self, message: bytes) -> None:
        """A reliable put: wait up to RELIABLE_WAIT_S for room in each inbox, then a counted drop;
        an inbox that made this transport wait that long in vain (its reader dead or stuck:
        MqTransport.stalled) is tried without a wait until it takes a message again, so a dead
        peer costs its senders one wait, not one a message. A signal ending the wait is a drop
        too (the process is being stopped: its handler runs next)."""
        stalled = self.transport.stalled
        for i, queue in enumerate(self.targets):
            node = self.names[i]
            if queue is None and (queue := self._reopen(i)) is None:
                continue
            try:
                queue.send(message, 0 if node in stalled else RELIABLE_WAIT_S)
            except self._busy:
                stalled.add(node)
                self.transport.count_drop(self.link, node)
            except self._interrupted:
                self.transport.count_drop(self.link, node)
            except ValueError as e:  # too long for the queue's message size
                raise BusError(f"mq: {self.key}: {len(message)} bytes: {e}") from e
            else:
                stalled.discard(node)


class MqTransport(Transport):
    """The same-host links of one namespace (config.mq_link = "mq:NAMESPACE") for one node
    (config.mq_node): `links`, e.g. ("fieldbus", "wiring")."""

    def __init__(self, config: TransportConfig, links: str | tuple[str, ...]) -> None:
        super().__init__(config)
        self.namespace = parse_link(config.mq_link)
        self.links = (links,) if isinstance(links, str) else tuple(links)
        self.node = config.mq_node
        self.drops: dict[str, dict[str, int]] = {link: {} for link in self.links}
        self._queues: dict[tuple[str, bool], Any] = {}  # (node, blocking) → its inbox, opened
        self.stalled: set[str] = set()  # receivers a reliable put waited on in vain (MqPublisher)
        # key off the wire → (the key, the callback) of the one subscription it matches, for
        # receive_one's short path; emptied when a subscription comes or goes
        self._single: dict[bytes, tuple[str, Callback]] = {}
        self._subs = Subscribers(on_change=self._single.clear)
        self._stop = threading.Event()
        _register(self.namespace, self.links)
        has_inbox = any(self.node in INBOXES[link] for link in self.links)
        self._inbox = _open(queue_name(self.namespace, self.node)) if has_inbox else None
        import posix_ipc  # (once here, not at each receive)

        # a wait ended by a signal (EINTR: posix_ipc raises, it does not retry) is a wake-up with
        # nothing: the caller's loop looks again, and the signal's Python handler runs (SIGTERM's exit)
        self._busy = (posix_ipc.BusyError, posix_ipc.SignalError)
        self._gone = (posix_ipc.ExistentialError, posix_ipc.PermissionsError)
        self._rx: threading.Thread | None = None
        if self._inbox is not None:
            self._rx = threading.Thread(target=self._receive, name="mq-rx", daemon=True)
            self._rx.start()

    def queue_to(self, node: str, blocking: bool = True) -> Any:
        """`node`'s inbox, opened (never created: only its owner creates it, and unlinks it when it
        closes, so no queue outlives its node), or None while it does not exist. blocking=False:
        a descriptor of its own, O_NONBLOCK (a send into a full inbox fails at once)."""
        import posix_ipc

        queue = self._queues.get((node, blocking))
        if queue is None:
            if node == self.node and self._inbox is not None and blocking:
                return self._inbox
            try:
                queue = posix_ipc.MessageQueue(queue_name(self.namespace, node))
            except posix_ipc.ExistentialError:
                return None
            queue.block = blocking
            self._queues[(node, blocking)] = queue
        return queue

    def count_drop(self, link: str, node: str) -> None:
        drops = self.drops.setdefault(link, {})
        drops[node] = drops.get(node, 0) + 1

    def _publisher(self, key: str, reliable: bool) -> Publisher:
        return MqPublisher(self, key, reliable)

    def _subscribe(self, key_expr: str, callback: Callback) -> Subscription:
        return self._subs.add(key_expr, callback)

    def _receive(self) -> None:
        while not self._stop.is_set():
            if self.receive_one(RECEIVE_TIMEOUT_S) is None:
                return

    def receive_one(self, timeout: float) -> bool | None:
        """Wait up to `timeout` s (0: do not wait) for one message in this node's inbox and run
        the subscriptions it matches, in the calling thread. True if a message came (a wake-up
        counts), False if none did (or a signal ended the wait), None once the inbox is gone (the
        transport closed)."""
        assert self._inbox is not None
        try:
            message, _ = self._inbox.receive(timeout)
        except self._busy:
            return False
        except self._gone:
            return None  # unlinked and closed under us: the transport is closing
        self.dispatch(message)
        return True

    def dispatch(self, message: bytes) -> None:
        """Run the subscriptions one inbox message (the key, a NUL, the payload) matches, in the
        calling thread (an empty key: a wake-up, nothing to run)."""
        key_bytes, sep, payload = message.partition(b"\0")
        single = self._single.get(key_bytes)
        if single is not None:  # the key's one subscription, called here: two frames less a message
            key, callback = single
            try:
                callback(key, payload)
            except Exception:
                log.exception("mq: %s: callback failed", key)
        elif sep and key_bytes:
            self._subs.dispatch_bytes(key_bytes, payload)
            matched = self._subs.matched_bytes(key_bytes)
            if matched is not None and len(matched[1]) == 1 and len(self._single) < MAX_MATCH_CACHE:
                self._single[key_bytes] = (matched[0], matched[1][0].callback)

    def wake(self) -> None:
        """Make a wait in receive_one return now (a control-plane handler moved the node's
        deadline earlier). Never blocks: a full inbox wakes the waiter anyway."""
        import posix_ipc

        if self._inbox is not None:
            try:
                self._inbox.send(b"\0", timeout=0)
            except (posix_ipc.BusyError, posix_ipc.ExistentialError):
                pass

    def claim_receive(self) -> InboxClaim | None:
        """Hand this node's inbox to the caller's loop: the receive thread ends (within
        RECEIVE_TIMEOUT_S) and the caller calls receive_one itself, and wake from other threads.
        None when this node has no inbox here."""
        if self._inbox is None:
            return None
        self._stop.set()
        if self._rx is not None:
            self._rx.join(timeout=2 * RECEIVE_TIMEOUT_S + 1.0)
            self._rx = None
        return self.receive_one, self.wake

    def raw_inbox(self) -> RawInbox | None:
        """This node's inbox as its descriptor, its message size and `dispatch`, for a loop that
        reads the queue itself (joint_controllers.tick_path); None without an inbox. Only once
        the inbox is claimed (claim_receive): no other thread may read it."""
        if self._inbox is None or self._rx is not None:
            return None
        return self._inbox.mqd, self._inbox.max_message_size, self.dispatch

    def stats(self, link: str | None = None) -> dict[str, Any]:
        """{"link": "mq:NAMESPACE", "drops": {receiver: sends dropped on a full inbox}} of `link`
        (default: of all this transport's links together)."""
        if link is not None:
            drops = dict(self.drops.get(link, {}))
        else:
            drops = {}
            for per_link in self.drops.values():
                for node, n in per_link.items():
                    drops[node] = drops.get(node, 0) + n
        return {"link": f"mq:{self.namespace}", "drops": drops}

    def _close(self) -> None:
        self._stop.set()
        if self._rx is not None:
            self._rx.join(timeout=1.0)
        for queue in self._queues.values():
            queue.close()
        if self._inbox is not None:
            try:
                self._inbox.unlink()
            except Exception:
                log.debug("mq: unlink of %s failed", self._inbox.name, exc_info=True)
            self._inbox.close()
        _registry_entry(self.namespace, self.links).unlink(missing_ok=True)


# -- stale queues --------------------------------------------------------------------------------


def _registry_entry(namespace: str, links: tuple[str, ...]) -> Path:
    return REGISTRY_DIR / f"{namespace}.{os.getpid()}.{'+'.join(links)}"


def _register(namespace: str, links: tuple[str, ...]) -> None:
    """Note that this process uses `namespace` (clean_stale keeps a namespace while one lives)."""
    try:
        REGISTRY_DIR.mkdir(parents=True, exist_ok=True)
        _registry_entry(namespace, links).write_text(json.dumps({"pid": os.getpid()}))
    except OSError as e:
        log.warning("mq: cannot register namespace %s in %s: %s", namespace, REGISTRY_DIR, e)


def _alive(pid: int) -> bool:
    """pid is a running process (a zombie, killed but not reaped yet, is not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return True


def clean_stale() -> list[str]:
    """Unlink the queues of every registered namespace none of whose processes is alive; return
    the queue names removed. The launcher runs it before each run."""
    import posix_ipc

    if not REGISTRY_DIR.is_dir():
        return []
    owners: dict[str, list[tuple[Path, int]]] = {}
    for entry in REGISTRY_DIR.iterdir():
        namespace, _, rest = entry.name.partition(".")
        pid = rest.partition(".")[0]
        if NAMESPACE.fullmatch(namespace) and pid.isdigit():
            owners.setdefault(namespace, []).append((entry, int(pid)))
    removed = []
    for namespace, entries in owners.items():
        if any(_alive(pid) for _, pid in entries):
            continue
        for node in INBOX_NODES:
            name = queue_name(namespace, node)
            try:
                posix_ipc.unlink_message_queue(name)
                removed.append(name)
            except posix_ipc.ExistentialError:
                pass
        for entry, _ in entries:
            entry.unlink(missing_ok=True)
    return removed
