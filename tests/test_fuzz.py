"""A fuzzed bus: during a lockstep run a hostile peer puts ≥ 10 000 bad messages, spread over
every key of the key table — truncated, bit-flipped, of the wrong type or joint, replayed or
far-future ticks, JSON over 1 MB or nested 10 000 deep, another protocol version, STATUS and
CONTROL bodies of the wrong shape, random bytes. Every node survives, the run completes and is
still the in-process reference's (nothing but the bad messages was lost), and the drops are
counted per node in summary.json. (Not on the e-stop's key: any message there, however
damaged, stops the arm safely, by design.)

Forged messages that are valid (a well-formed sample of a tick still to come, a CONTROL
shutdown) are not bad input but spoofing, which access control answers (tests/test_security.py):
the fuzzer keeps a mutation only if it is malformed or names a tick the run has passed (< 50,
sent once the run is past tick 100) or will never reach (≥ 100 000).
"""

import json
import random
import threading
import time

import numpy as np
import pytest

from bus.model.config import RuntimeConfig, Scheme, SimConfig
from bus.model.segments import Segment
from bus.transports.transport import ProtocolError, TransportConfig, open_transport
from bus.wire import messages as m
from bus.wire.messages import MessageType, key_publishers
from deploy.launch import run_distributed
from deploy.reference import run_scheme
from supervisor.report import read_mcap
from supervisor.trajectory import load_trajectory

N_MESSAGES = 10_000
SEED = 20261216
# every key but the e-stop's: any message there stops the arm, by design (fail-safe: a damaged
# e-stop is still an e-stop)
KEYS = [f"ddarm/{key}" for key in key_publishers() if key != "estop"]

BAD_STATUS = [
    {"node": "joint1", "fault": "x"},  # the crash of the issue: a fault that is not an object
    {"node": "joint1", "state": "active", "fault": {"kind": 5, "tick": "x"}},
    {"node": "plant", "state": "active", "tick": "12"},
    {"node": "plant", "state": "active", "safe_stop": ["complete_tick"]},
    {"node": "joint2", "state": "active", "counters": [1, 2]},
    {"node": "supervisor", "state": "active", "estop_ack": 5},
    {"node": "plant", "warm_start": {"start_tick": "soon"}},
    {"node": 7, "state": "active"},
    {"node": "../joint3", "state": "active"},
    {"node": "joint4", "state": "dancing"},
    {"node": "dynamics", "state": "inactive", "ack": "deactivate", "telemetry": "dynamics.npz"},
    {"node": "joint5", "state": "active", "clock_node": 1e400},
    ["node", "joint1"],
]
BAD_CONTROL = [
    {"command": 5},
    {"command": "clock", "seq": "x"},
    {"command": "configure", "q0": [1.0], "label": "x"},
    {"command": "configure", "label": "../../etc", "scheme": "CT3", "n_ticks": 10},
    {"command": "safe_stop", "nodes": "plant", "reason": "fuzz"},
    {"command": "resend_telemetry", "nodes": ["joint1"], "files": ["../x"], "label": "00-CT3"},
    {"command": "activate", "run_index": -1},
    {"nodes": ["plant"]},
]


def templates(k: int) -> list[bytes]:
    """Valid tick messages of tick k (the fuzzer's raw material)."""
    ns = 123_456_789
    t = k * 0.002
    out = [
        m.encode_sample(k, t, t, ns, [1] * 6, [0.1] * 6, [np.nan] * 6),
        m.encode_torque(k, t, t, ns, [0.5] * 6, 1000),
        m.encode_segment(Segment(k % 6, 0.0, 1.0, (0.0,) * 6), 0, 1, ns),
        m.encode_lost(m.Header(MessageType.SAMPLE, m.ALL_JOINTS, k, t, t, ns), t, ns),
        m.encode_heartbeat("plant", k, k, ns),
    ]
    for j in range(6):
        out.append(m.encode_joint_state(j, k, t, t, ns, 0.1, 0.0, 0.0))
        out.append(m.encode_command(j, k, t, t, ns, 1.0, 0))
    return out


def harmless(payload: bytes) -> bool:
    """Malformed (decode refuses it), or a tick the run has passed or will never reach."""
    try:
        msg = m.decode(payload)
    except ProtocolError:
        return True
    except Exception:  # decode must never raise anything else: let the test see it
        raise
    if isinstance(msg, m.StatusMsg | m.ControlMsg | m.HeartbeatMsg):
        return False  # a valid CONTROL, STATUS or HEARTBEAT is spoofing, not bad input
    return msg.header.k < 50 or msg.header.k >= 100_000


def bad_message(rng: random.Random) -> tuple[str, bytes, str]:
    """(kind, payload, key): one bad message and where to put it (a bad STATUS on its node's own
    key half of the time, a bad CONTROL on `control`, so that they get past the key binding;
    anything else on any key)."""
    while True:
        kind = rng.choice(
            [
                "truncated",
                "bit-flipped",
                "wrong type",
                "wrong joint",
                "replayed",
                "far-future",
                "other version",
                "bad status",
                "bad control",
                "deep JSON",
                "random bytes",
            ]
        )
        base = rng.choice(templates(rng.randrange(0, 50)))
        key = rng.choice(KEYS)
        if kind == "truncated":
            out = base[: rng.randrange(0, len(base))]
        elif kind == "bit-flipped":
            flipped = bytearray(base)
            bit = rng.randrange(len(flipped) * 8)
            flipped[bit // 8] ^= 1 << (bit % 8)
            out = bytes(flipped)
        elif kind == "wrong type":
            out = bytes([base[0], rng.choice([t for t in range(0, 12) if t != base[1]])]) + base[2:]
        elif kind == "wrong joint":
            out = base[:2] + rng.choice([6, 7, 0x7FFF, 0xFFFE]).to_bytes(2, "little") + base[4:]
        elif kind == "replayed":
            out = base  # a valid message of a tick long handled
        elif kind == "far-future":
            out = base[:4] + rng.randrange(100_000, 2**32).to_bytes(4, "little") + base[8:]
        elif kind == "other version":
            out = bytes([rng.choice([0, 2, 255])]) + base[1:]
        elif kind == "bad status":
            out = m.HEADER.pack(m.PROTOCOL_VERSION, MessageType.STATUS, m.ALL_JOINTS, 0, 0.0, 0.0, 0)
            body = rng.choice(BAD_STATUS)
            out += json.dumps(body).encode()
            node = body.get("node") if isinstance(body, dict) else None
            if f"ddarm/status/{node}" in KEYS and rng.random() < 0.5:
                key = f"ddarm/status/{node}"
        elif kind == "bad control":
            out = m.HEADER.pack(m.PROTOCOL_VERSION, MessageType.CONTROL, m.ALL_JOINTS, 0, 0.0, 0.0, 0)
            out += json.dumps(rng.choice(BAD_CONTROL)).encode()
            if rng.random() < 0.5:
                key = "ddarm/control"
        elif kind == "deep JSON":
            t = rng.choice([MessageType.STATUS, MessageType.CONTROL])
            out = m.HEADER.pack(m.PROTOCOL_VERSION, t, m.ALL_JOINTS, 0, 0.0, 0.0, 0)
            out += rng.choice([b"[" * 10_000, b'{"a":' * 10_000, b'{"node": ' + b"9" * 5000 + b"}"])
        else:
            out = rng.randbytes(rng.randrange(0, 300))
        if kind in ("bad status", "bad control") or harmless(out):  # those two: bad as written
            return kind, out, key


def test_the_fuzzer_only_sends_bad_input_and_decode_never_raises_anything_else():
    rng = random.Random(SEED)
    kinds = {}
    for _ in range(20_000):
        kind, payload, _ = bad_message(rng)
        kinds[kind] = kinds.get(kind, 0) + 1
    assert len(kinds) == 11 and min(kinds.values()) > 1000, kinds
    big = m.HEADER.pack(m.PROTOCOL_VERSION, MessageType.STATUS, 0, 0, 0.0, 0.0, 0) + b" " * (1 << 20) + b"{}"
    with pytest.raises(ProtocolError, match="more than"):
        m.decode(big)


class Fuzzer(threading.Thread):
    """Once the run's plant is past tick 100: N_MESSAGES bad messages over every key."""

    def __init__(self, out_base) -> None:
        super().__init__(daemon=True)
        self.out_base = out_base
        self.sent: dict[str, int] = {}
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            self._run()
        except BaseException as e:  # seen by the test
            self.error = e

    def _run(self) -> None:
        end = time.monotonic() + 120
        hub = None
        while hub is None and time.monotonic() < end:
            for pids in self.out_base.glob("*/pids.json"):
                try:
                    hub = json.loads(pids.read_text())["hub"]
                except (OSError, ValueError, KeyError):
                    pass
            time.sleep(0.05)
        assert hub is not None, "no run came up"
        past_100 = threading.Event()

        def on_plant(key: str, payload: bytes) -> None:
            try:
                msg = m.decode(payload)
            except ProtocolError:
                return
            if isinstance(msg, m.StatusMsg) and (msg.status.tick or 0) > 100:
                past_100.set()

        rng = random.Random(SEED)
        with open_transport(TransportConfig(connect=(hub,), listen=())) as bus:
            bus.subscribe("ddarm/status/plant", on_plant)
            assert past_100.wait(120), "the run never got past tick 100"
            pubs = {key: bus.publisher(key, reliable=True) for key in KEYS}
            for key in ("ddarm/status/joint3", "ddarm/control"):  # two bodies over 1 MB
                pubs[key].put(
                    m.HEADER.pack(m.PROTOCOL_VERSION, MessageType.STATUS, 0, 0, 0.0, 0.0, 0)
                    + json.dumps({"node": "joint3", "state": "active", "pad": "x" * (1 << 20)}).encode()
                )
            for _ in range(N_MESSAGES):
                kind, payload, key = bad_message(rng)
                pubs[key].put(payload)
                self.sent[kind] = self.sent.get(kind, 0) + 1


@pytest.mark.timeout(600)
def test_a_fuzzed_bus_crashes_no_node_and_loses_no_tick(tmp_path):
    sim = SimConfig()
    fuzzer = Fuzzer(tmp_path)
    fuzzer.start()
    # the tick links on zenoh too (on one host they default to this host's queues): the fuzzer
    # speaks zenoh, a peer on the bus, and its bad messages must reach every node's tick handlers
    runtime = RuntimeConfig(links={"fieldbus": "zenoh", "wiring": "zenoh"})
    run_dir, summary = run_distributed(
        "T1", [Scheme.parse("CT3")], sim, runtime, out_base=tmp_path, quiet=True, figures=False
    )
    fuzzer.join(timeout=60)
    assert fuzzer.error is None, fuzzer.error
    assert sum(fuzzer.sent.values()) == N_MESSAGES, "the run ended before the fuzzer did"
    assert summary["outcome"] == "completed"  # every node lived and answered every tick
    ref = run_scheme(load_trajectory("T1"), Scheme.parse("CT3"), sim)
    dist = read_mcap(run_dir / "timeseries.mcap")["CT3"]
    assert np.abs(dist["q"] - ref["q"]).max() <= 1e-9  # nothing but the bad messages was lost
    counters = summary["counters"]
    for node in ("supervisor", "plant", "dynamics", *(f"joint{j}" for j in range(1, 7))):
        assert counters[node].get("malformed", 0) > 0, (node, counters.get(node))
        assert counters[node].get("wrong_version", 0) > 0, (node, counters.get(node))
        per_kind = {k: v for k, v in counters[node].items() if k.startswith("malformed.")}
        assert sum(per_kind.values()) == counters[node]["malformed"], (node, per_kind)  # each drop once
    # each counted under the kind of key it came on
    assert counters["plant"].get("malformed.command", 0) > 0, counters["plant"]
    assert counters["dynamics"].get("malformed.state", 0) > 0, counters["dynamics"]
    assert min(counters["joint1"].get(f"malformed.{k}", 0) for k in ("sample", "torque", "control")) > 0
    assert counters["supervisor"].get("malformed.status", 0) > 0, counters["supervisor"]
