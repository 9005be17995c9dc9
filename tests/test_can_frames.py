"""The DBC-driven frame codec, the bus-load budget, and the CAN transport's handling of bad frames
(python-can's in-process `virtual` interface: no kernel CAN needed)."""

import math
import threading
import time

import can
import numpy as np
import pytest

from bus.can.frames import DBC_CLASSIC, DBC_FD, ENCODER_RESOLUTION, FrameAssembler, FrameCodec, Quantizer
from bus.can.load import budget, classic_frame_bits, frame_time_s
from bus.model.config import ConfigError, RuntimeConfig, SimConfig
from bus.model.segments import Segment
from bus.transports.can_transport import (
    ACCEPT_NOTHING,
    CAN_ERR_BUSOFF,
    CanLink,
    CanTransport,
    LinkRouter,
    acceptance_filters,
    open_bus,
)
from bus.transports.transport import TransportConfig
from bus.wire import messages as m

KEYS = m.KeySpace()


def roundtrip(codec: FrameCodec, payload: bytes) -> list[tuple[str, bytes]]:
    asm = FrameAssembler(codec)
    out = []
    for frame in codec.frames(payload):
        out += asm.feed(frame.frame_id, frame.data)
    return out


@pytest.mark.parametrize("fd", [False, True])
def test_every_tick_message_survives_its_frames(fd):
    codec = FrameCodec(fd)
    counts = [100, -200, 300, 4, 5, -32768]
    q_meas = [c * ENCODER_RESOLUTION for c in counts]
    ((key, payload),) = roundtrip(codec, m.encode_sample(70000, 0.1, 0.1, 5, counts, q_meas, [math.nan] * 6))
    sample = m.decode(payload)
    assert key == KEYS.sample and isinstance(sample, m.SampleMsg)
    assert sample.counts == tuple(counts) and sample.q_meas == tuple(q_meas)  # encoder angles: lossless
    assert sample.header.k == 70000 % 65536  # a first frame is believed as it is
    assert sample.header.send_ns == 0  # frames carry no time
    ((key, payload),) = roundtrip(
        codec, m.encode_joint_state(2, 7, 0, 0, 1, 1000 * ENCODER_RESOLUTION, 1.2345, -7.891)
    )
    state = m.decode(payload)
    assert key == KEYS.joint_state(2) and isinstance(state, m.JointStateMsg)
    assert state.q == 1000 * ENCODER_RESOLUTION
    assert state.header.sample_time == 7 * codec.period
    tol = 0.0 if fd else 0.006
    assert abs(state.v_hat - 1.2345) <= tol and abs(state.u + 7.891) <= tol
    tau = np.array([150.123, -40.1, 19.9, 0.5, -0.25, 0.0123])
    ((key, payload),) = roundtrip(codec, m.encode_torque(7, 0, 0, 1, tau, 3))
    torque = m.decode(payload)
    assert key == KEYS.torque and isinstance(torque, m.TorqueMsg)
    np.testing.assert_allclose(torque.tau, tau, atol=0.0 if fd else 0.005)
    ((key, payload),) = roundtrip(codec, m.encode_command(5, 7, 0, 0, 1, 0.0987654321, m.FLAG_FALLBACK))
    command = m.decode(payload)
    assert key == KEYS.command(5) and isinstance(command, m.CommandMsg)
    assert command.flags == m.FLAG_FALLBACK
    assert command.tau == (0.0987654321 if fd else float(np.float32(0.0987654321)))
    seg = Segment(1, 0.35, 0.2, (0.1, 0.2, 0.3, 0.4, 0.5, 0.6))
    frames = codec.frames(m.encode_segment(seg, 2, 3, 1))
    assert len(frames) == (2 if fd else 8)
    ((key, payload),) = roundtrip(codec, m.encode_segment(seg, 2, 3, 1))
    back = m.decode(payload)
    assert key == KEYS.segment(1) and isinstance(back, m.SegmentMsg) and (back.index, back.count) == (2, 3)
    assert back.segment == seg if fd else abs(back.segment.t_start - 0.35) < 1e-7


def test_the_dbc_is_the_only_layout_classic_frames_are_eight_bytes():
    classic, fd = FrameCodec(False), FrameCodec(True)
    assert DBC_CLASSIC.exists() and DBC_FD.exists()
    assert all(msg.length <= 8 and not msg.is_fd for msg in classic.db.messages)
    assert all(msg.is_fd and msg.length in (12, 16, 20, 24, 32, 48, 64) for msg in fd.db.messages)
    assert {msg.name for msg in classic.db.messages} >= {"TORQUE_A", "TORQUE_B", "ENCODER_A", "ENCODER_B"}
    ids = [msg.frame_id for msg in classic.db.messages]
    assert len(ids) == len(set(ids))
    # the torques outrank the states, which outrank segments (lower id wins arbitration)
    assert max(msg.frame_id for msg in classic.torque) < min(msg.frame_id for msg in classic.state)
    assert max(msg.frame_id for msg in classic.state) < min(msg.frame_id for msg in classic.segment)
    # a value outside a signal's range is clipped, counted, never an exception
    classic.frames(m.encode_torque(1, 0, 0, 1, [1e6, 0, 0, 0, 0, 0], 0))
    assert classic.clipped == 1


def test_bus_load_budget_of_a_ct_tick():
    codec = FrameCodec(False, 0.002)
    assert classic_frame_bits(8) == 135  # worst-case stuffing
    ct = budget(codec, "fieldbus", True, 0.002)
    assert ct["frames"] == 8 and ct["bus_time_us"] == 1080.0 and ct["load"] == 0.54  # ≤ 60 %
    assert budget(codec, "fieldbus", False, 0.002)["frames"] == 0  # IJC: no dynamics server
    assert budget(FrameCodec(False, 0.001), "fieldbus", True, 0.001)["load"] > 1.0  # classic: 1 ms cannot fit
    fd = budget(FrameCodec(True, 0.001), "fieldbus", True, 0.001)
    assert fd["frames"] == 7 and 0.7 < fd["load"] < 0.85  # FD, float64 signals: 1 ms fits, barely
    assert frame_time_s(64, True) < frame_time_s(8, False) * 2


def test_quantizer_is_the_codecs_round_trip():
    q = Quantizer.for_links({"fieldbus": "can:virtual:x", "wiring": "zenoh"}, 0.002)
    assert q is not None and q.wiring is None
    assert Quantizer.for_links({"fieldbus": "zenoh", "wiring": "zenoh"}, 0.002) is None
    assert q.command(0, 1, 0.123456789) == 0.123456789  # wiring on zenoh: untouched
    qq, v, u = q.state(0, 1, 5 * ENCODER_RESOLUTION, 0.12345, 1.23456)
    assert (
        qq == 5 * ENCODER_RESOLUTION
        and v == pytest.approx(0.123, abs=1e-3)
        and u == pytest.approx(1.23, abs=0.01)
    )


def test_link_specs_are_checked():
    assert CanLink.parse("can:socketcan:vcan0") == CanLink(False, "socketcan", "vcan0")
    assert CanLink.parse("canfd:udp_multicast:239.74.163.2:43114").port == 43114
    for bad in ("can:vcan0", "lin:socketcan:vcan0", "can:pcan:usb1", "can:socketcan:vcan0:5", "can:virtual:"):
        with pytest.raises(ValueError):
            CanLink.parse(bad)
    with pytest.raises(ConfigError, match="carry no time"):
        RuntimeConfig(links={"fieldbus": "can:virtual:x"}, sim_latency={"state": 0.001})
    with pytest.raises(ConfigError, match="unknown links"):
        RuntimeConfig(links={"ethercat": "zenoh"})
    with pytest.raises(ConfigError, match="tachometer"):
        RuntimeConfig(links={"wiring": "can:virtual:x"}).check_links(SimConfig(velocity_sensor=True))
    RuntimeConfig(links={"wiring": "canfd:virtual:x"}).check_links(SimConfig(velocity_sensor=True))


# ----------------------------------------------------------------------- bad frames, live transport


@pytest.fixture
def virtual_link():
    """A CAN transport on a fresh python-can virtual channel, and a raw bus to inject frames."""
    channel = f"ddarm-test-{time.monotonic_ns()}"
    transport = CanTransport(TransportConfig(backend="can", can_link=f"can:virtual:{channel}"))
    raw = can.Bus(interface="virtual", channel=channel, receive_own_messages=False)
    got: list[m.Message] = []
    arrived = threading.Event()

    def on_sample(key, payload):
        got.append(m.decode(payload))
        arrived.set()

    transport.subscribe(KEYS.command_all, on_sample)
    transport.subscribe("ddarm/fieldbus/segment/*", on_sample)  # (frames nobody wants are skipped)
    yield transport, raw, got, arrived
    raw.shutdown()
    transport.close()


def send_command(raw, codec, j, k, tau=1.0):
    for frame in codec.frames(m.encode_command(j, k, 0, 0, 1, tau, 0)):
        raw.send(can.Message(arbitration_id=frame.frame_id, data=frame.data, is_extended_id=False))


def wait_for(cond, timeout=3.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.005)
    return False


def test_bad_frames_are_dropped_and_counted_and_the_link_keeps_working(virtual_link):
    transport, raw, got, arrived = virtual_link
    codec = FrameCodec(False)
    send_command(raw, codec, 0, 10)
    assert wait_for(lambda: len(got) == 1)
    c = transport.counters
    raw.send(can.Message(arbitration_id=0x060, data=b"\x01\x02", is_extended_id=False))  # wrong length
    raw.send(can.Message(arbitration_id=0x7F0, data=b"\x00" * 8, is_extended_id=False))  # unknown id
    raw.send(
        can.Message(arbitration_id=0x305, data=bytes([0, 1, 9, 0, 0, 0, 0]), is_extended_id=False)
    )  # bad mux
    send_command(raw, codec, 1, 10 + 5000)  # a wild tick far ahead
    raw.send(can.Message(arbitration_id=0x1, is_error_frame=True, data=b"\x00" * 8))  # an error frame
    assert wait_for(
        lambda: c.wrong_length and c.unknown_id and c.bad_payload and c.future_tick and c.error_frames
    )
    assert (c.wrong_length, c.unknown_id, c.bad_payload, c.future_tick, c.error_frames) == (1, 1, 1, 1, 1)
    assert len(got) == 1
    send_command(raw, codec, 2, 3)  # a stale tick still decodes (k = 3): the node decides it is stale
    send_command(raw, codec, 2, 11)
    assert wait_for(lambda: len(got) == 3)
    assert [msg.header.k for msg in got] == [10, 3, 11]


def test_a_flood_of_frames_does_not_stall_the_link(virtual_link):
    transport, raw, got, arrived = virtual_link
    codec = FrameCodec(False)
    for i in range(5000):
        raw.send(
            can.Message(
                arbitration_id=0x7F0 if i % 2 else 0x060,
                data=b"\xff" * (8 if i % 2 else 3),
                is_extended_id=False,
            )
        )
    send_command(raw, codec, 4, 1)
    assert wait_for(lambda: len(got) == 1, timeout=20)
    c = transport.counters
    assert c.unknown_id + c.wrong_length == 5000


def test_acceptance_filters_pass_the_wanted_ids_only(virtual_link):
    transport, *_ = virtual_link
    codec = FrameCodec(False)
    wanted = transport.wanted_ids()  # the fixture subscribes to every command and every segment
    assert wanted == sorted(
        [codec.command[j].frame_id for j in range(6)] + [codec.segment[j].frame_id for j in range(6)]
    )
    filters = acceptance_filters(wanted)
    assert [f["can_id"] for f in filters] == wanted
    assert all(f["can_mask"] == 0x7FF and f["extended"] is False for f in filters)
    assert acceptance_filters([]) == list(ACCEPT_NOTHING)  # python-can reads [] as "everything"
    assert ACCEPT_NOTHING[0]["extended"] is True  # we never send an extended id


def test_bus_off_reopens_the_bus(virtual_link):
    transport, raw, got, arrived = virtual_link
    codec = FrameCodec(False)
    raw.send(can.Message(arbitration_id=0x40, is_error_frame=True, data=b"\x00" * 8))  # CAN_ERR_BUSOFF
    assert wait_for(lambda: transport.counters.bus_off == 1)
    time.sleep(0.1)
    send_command(raw, codec, 0, 1)
    assert wait_for(lambda: len(got) == 1), "the transport did not recover after bus-off"
    transport.publisher(KEYS.command(3)).put(m.encode_command(3, 2, 0, 0, 1, 0.5, 0))
    assert transport.frames_sent == 1 and transport.counters.send_errors == 0


def test_the_router_sends_each_link_its_keys():
    channel = f"ddarm-router-{time.monotonic_ns()}"
    hub = TransportConfig(backend="inproc", hub=channel)
    links = {"fieldbus": f"can:virtual:{channel}", "wiring": "zenoh"}
    with open_bus(hub, links) as a, open_bus(hub, links) as b:
        assert isinstance(a, LinkRouter) and set(a.links) == {"fieldbus"}
        seen: list[str] = []
        b.subscribe("ddarm/**", lambda key, payload: seen.append(key))
        a.publisher(KEYS.joint_state(0)).put(m.encode_joint_state(0, 1, 0, 0, 1, 0.0, 0.0, 0.0))
        a.publisher(KEYS.command(0)).put(m.encode_command(0, 1, 0, 0, 1, 0.0, 0))  # wiring: inproc
        assert wait_for(lambda: len(seen) == 2)
        assert sorted(seen) == sorted([KEYS.joint_state(0), KEYS.command(0)])
        assert a.can_stats()["fieldbus"]["frames_sent"] == 1


def test_fuzzed_frames_between_real_ones_crash_nothing_and_lose_no_message(virtual_link):
    """10 000 bad frames (seeded): unused ids, valid ids with the wrong length, error frames,
    frames of ticks far ahead, interleaved with 200 real commands: every real command arrives,
    in order, and every bad frame is counted. (A frame of the right id and length is a valid
    frame: CAN carries no sender, so forging one is spoofing, not bad input.)"""
    import random

    transport, raw, got, arrived = virtual_link
    codec = FrameCodec(False)
    rng = random.Random(20261216)
    real = [f for j in range(6) for f in codec.frames(m.encode_command(j, 1, 0, 0, 1, 1.0, 0))]
    lengths = {f.frame_id: len(f.data) for f in real}
    real_ids = sorted(lengths)
    c = transport.counters
    sent_real = []
    for i in range(10_000):
        kind = rng.randrange(5)
        if kind == 0:  # an id nobody uses
            frame = can.Message(arbitration_id=rng.choice([0x7F0, 0x7FF, 0x001]), data=rng.randbytes(8))
        elif kind in (1, 2):  # a real id, the wrong length (the right one would be a forged frame)
            frame_id = rng.choice(real_ids)
            length = rng.choice([n for n in range(0, 9) if n != lengths[frame_id]])
            frame = can.Message(arbitration_id=frame_id, data=rng.randbytes(length))
        elif kind == 3:  # an error frame (not a bus-off: that one is the local controller's own word)
            error_class = rng.randrange(0x800) & ~CAN_ERR_BUSOFF
            frame = can.Message(arbitration_id=error_class, is_error_frame=True, data=b"\x00" * 8)
        else:  # a command frame of a tick far ahead
            for f in codec.frames(m.encode_command(rng.randrange(6), 20_000 + i, 0, 0, 1, 1.0, 0)):
                raw.send(can.Message(arbitration_id=f.frame_id, data=f.data, is_extended_id=False))
            frame = None
        if frame is not None:
            frame.is_extended_id = False
            raw.send(frame)
        if i % 50 == 0:  # a real command between the bad frames
            k = 10 + i // 50
            send_command(raw, codec, k % 6, k)
            sent_real.append(k)

    def bad() -> int:
        return c.unknown_id + c.wrong_length + c.bad_payload + c.future_tick + c.error_frames

    # the bad frames after the last real one may still be on their way: wait for those too
    assert wait_for(lambda: len(got) >= len(sent_real) and bad() >= 10_000, timeout=30), bad()
    assert [msg.header.k for msg in got] == sent_real  # none lost, none invented, in order
