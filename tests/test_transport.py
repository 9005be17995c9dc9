"""bus.transports.transport: the interface, the registry, the inproc hub and the zenoh backend on loopback."""

from __future__ import annotations

import argparse
import json
import logging
import queue
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from bus.transports import inproc, transport
from bus.transports.inproc import InProcTransport, key_matches
from bus.transports.transport import (
    BusError,
    ProtocolError,
    ProtocolVersionError,
    TransportConfig,
    TransportUnavailable,
    check_key_expr,
    open_transport,
)
from deploy.flags import add_transport_flags, transport_from_flags

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_until(predicate: Callable[[], bool], timeout: float, step: float = 0.01) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(step)
    return predicate()


@pytest.fixture(autouse=True)
def no_leaks() -> Iterator[None]:
    """Fail a test that leaves an inproc hub or a zenoh session open (as python-can's tests do)."""
    hubs_before = set(inproc._HUBS)
    yield
    assert set(inproc._HUBS) == hubs_before, "an InProcTransport was left open"
    if "bus.transports.zenoh_transport" in sys.modules:
        open_sessions = list(sys.modules["bus.transports.zenoh_transport"]._OPEN)
        for t in open_sessions:
            t.close()
        assert not open_sessions, f"zenoh sessions left open: {open_sessions}"


def inproc_config(hub: str = "test") -> TransportConfig:
    return TransportConfig(backend="inproc", hub=hub)


# ------------------------------------------------------------------------------------ exceptions


def test_exception_tree():
    assert issubclass(TransportUnavailable, BusError)
    assert issubclass(ProtocolError, BusError)
    assert issubclass(ProtocolVersionError, ProtocolError)
    assert not issubclass(BusError, ValueError)


# ---------------------------------------------------------------------------------------- config


def test_config_defaults_and_validation():
    c = TransportConfig()
    assert (c.backend, c.mode, c.connect, c.listen) == ("zenoh", "peer", (), ())
    assert c.express and c.realtime_priority and not c.low_latency and not c.multicast_scouting
    with pytest.raises(ValueError, match="unknown transport backend 'udp'.*inproc, zenoh"):
        TransportConfig(backend="udp")
    with pytest.raises(ValueError, match="unknown transport mode 'server'"):
        TransportConfig(mode="server")
    with pytest.raises(ValueError, match="PROTOCOL/ADDRESS"):
        TransportConfig(connect=("127.0.0.1:7447",))
    with pytest.raises(ValueError, match="sequence of endpoints"):
        TransportConfig(listen="tcp/127.0.0.1:0")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="hub"):
        TransportConfig(hub="")
    listed = TransportConfig(connect=["tcp/127.0.0.1:1"])  # type: ignore[arg-type]
    assert listed.connect == ("tcp/127.0.0.1:1",) and hash(listed)


def test_bus_arguments():
    parser = argparse.ArgumentParser()
    add_transport_flags(parser)
    assert transport_from_flags(parser.parse_args([])) == TransportConfig()
    args = parser.parse_args(
        "--transport inproc --connect tcp/127.0.0.1:1 --connect tcp/127.0.0.1:2 --listen tcp/127.0.0.1:0 "
        "--zenoh-config z.json5 --no-express --no-realtime-priority --low-latency".split()
    )
    assert transport_from_flags(args) == TransportConfig(
        backend="inproc",
        connect=("tcp/127.0.0.1:1", "tcp/127.0.0.1:2"),
        listen=("tcp/127.0.0.1:0",),
        config_file="z.json5",
        express=False,
        realtime_priority=False,
        low_latency=True,
    )
    base = TransportConfig(express=False, hub="h", connect=("tcp/127.0.0.1:9",))
    assert transport_from_flags(parser.parse_args([]), base) == base
    with pytest.raises(SystemExit):
        parser.parse_args(["--transport", "bogus"])


def test_key_expressions():
    for ok in ("a", "a/b/c", "a/*/c", "a/**", "**", "*/**", "@x/y", "a b"):
        check_key_expr(ok, wildcards=True)
    for bad in ("", "/a", "a/", "a//b", "a/**/**", "a/**/*", "a#b", "a?b", "a/$*", "a/b*", "a/*b"):
        with pytest.raises(ValueError):
            check_key_expr(bad, wildcards=True)
    with pytest.raises(ValueError, match="concrete"):
        check_key_expr("a/*", wildcards=False)


# -------------------------------------------------------------------------------------- registry


def test_open_inproc_by_name():
    with open_transport(inproc_config()) as bus:
        assert isinstance(bus, InProcTransport) and not bus.closed
    assert bus.closed


def test_backend_whose_module_fails_to_import(monkeypatch):
    monkeypatch.setitem(transport.BACKENDS, "broken", ("bus._no_such_backend_module", "Nothing"))
    config = TransportConfig(backend="broken")
    with pytest.raises(TransportUnavailable, match="'broken'.*bus._no_such_backend_module"):
        open_transport(config)
    monkeypatch.setitem(transport.BACKENDS, "noclass", ("bus.transports.inproc", "NoSuchTransport"))
    with pytest.raises(TransportUnavailable, match="'noclass'.*NoSuchTransport"):
        open_transport(TransportConfig(backend="noclass"))
    with open_transport(inproc_config()) as bus:  # the other backends are unaffected
        assert isinstance(bus, InProcTransport)


def test_backend_removed_from_registry_after_config(monkeypatch):
    config = TransportConfig(backend="inproc")
    monkeypatch.delitem(transport.BACKENDS, "inproc")
    with pytest.raises(ValueError, match="unknown transport backend 'inproc'"):
        open_transport(config)


# ---------------------------------------------------------------------------------------- inproc


def test_inproc_pub_sub_between_transports_of_one_hub():
    got: list[tuple[str, bytes]] = []
    with InProcTransport(inproc_config()) as a, InProcTransport(inproc_config()) as b:
        b.subscribe("arm/state/3", lambda k, p: got.append((k, p)))
        pub = a.publisher("arm/state/3")
        pub.put(b"\x00\x01payload")
        a.publisher("arm/state/4").put(b"other")
        assert got == [("arm/state/3", b"\x00\x01payload")]


def test_inproc_hubs_are_separate():
    got: list[bytes] = []
    with InProcTransport(inproc_config("one")) as a, InProcTransport(inproc_config("two")) as b:
        b.subscribe("**", lambda k, p: got.append(p))
        a.publisher("x").put(b"1")
        assert got == []


def test_inproc_wildcards():
    got: dict[str, list[str]] = {}
    exprs = ["a/*/c", "a/**", "**", "a/**/c", "*", "a/b", "*/b/**"]
    with InProcTransport(inproc_config()) as bus:
        for e in exprs:
            bus.subscribe(e, lambda k, p, e=e: got.setdefault(e, []).append(k))
        for key in ("a", "a/b", "a/b/c", "a/x/y/c", "b/b", "a/@x/c", "@a"):
            bus.publisher(key).put(b"")
    assert got["a/*/c"] == ["a/b/c"]
    assert got["a/**"] == ["a", "a/b", "a/b/c", "a/x/y/c"]  # `**` matches zero chunks too
    assert got["**"] == ["a", "a/b", "a/b/c", "a/x/y/c", "b/b"]  # never an `@` chunk
    assert got["a/**/c"] == ["a/b/c", "a/x/y/c"]
    assert got["*"] == ["a"]
    assert got["a/b"] == ["a/b"]
    assert got["*/b/**"] == ["a/b", "a/b/c", "b/b"]


def test_inproc_matching_agrees_with_zenoh():
    zenoh = pytest.importorskip("zenoh")
    exprs = ["a", "*", "**", "a/*", "a/**", "*/b", "**/b", "a/*/c", "a/**/c", "**/c/**", "*/*/**", "@a/**"]
    exprs += ["a/**/b/**/c", "*/**/c", "@a/*", "a/@b/**"]
    keys = ["a", "b", "a/b", "a/b/c", "a/c", "x/b/c", "a/b/b/c", "a/b/x/c/c", "@a", "@a/b", "a/@b/c", "c"]
    keys += ["a/x/b/y/z/c", "a/@b", "x/c/y"]
    for e in exprs:
        for k in keys:
            expected = zenoh.KeyExpr(e).includes(zenoh.KeyExpr(k))
            assert key_matches(tuple(e.split("/")), tuple(k.split("/"))) == expected, (e, k)


def test_inproc_order_thread_and_copy():
    seen: list[tuple[str, bytes, int]] = []
    with InProcTransport(inproc_config()) as bus:
        bus.subscribe("k/**", lambda k, p: seen.append(("first", p, threading.get_ident())))
        bus.subscribe("k/x", lambda k, p: seen.append(("second", p, threading.get_ident())))
        pub = bus.publisher("k/x")
        buf = bytearray(b"m0")
        pub.put(buf)  # type: ignore[arg-type]
        buf[:] = b"XX"
        for i in range(1, 50):
            pub.put(f"m{i}".encode())
    me = threading.get_ident()
    assert [s[0] for s in seen[:4]] == ["first", "second", "first", "second"]
    assert [p for who, p, _ in seen if who == "first"] == [f"m{i}".encode() for i in range(50)]
    assert all(t == me for _, _, t in seen)
    assert all(type(p) is bytes for _, p, _ in seen)


def test_inproc_close():
    got: list[bytes] = []
    bus = InProcTransport(inproc_config())
    with bus:
        sub = bus.subscribe("a", lambda k, p: got.append(p))
        other = bus.subscribe("a", lambda k, p: got.append(b"other " + p))
        pub = bus.publisher("a")
        pub.put(b"1")
        sub.close()
        sub.close()  # idempotent
        assert sub.closed
        pub.put(b"2")
        assert got == [b"1", b"other 1", b"other 2"]
    assert bus.closed and pub.closed and other.closed
    bus.close()  # idempotent
    with pytest.raises(BusError, match="closed"):
        pub.put(b"3")
    with pytest.raises(BusError, match="closed"):
        bus.publisher("a")
    with pytest.raises(BusError, match="closed"):
        bus.subscribe("a", lambda k, p: None)


def test_inproc_closing_one_transport_leaves_the_other():
    got: list[bytes] = []
    with InProcTransport(inproc_config()) as a:
        b = InProcTransport(inproc_config())
        b.subscribe("a", lambda k, p: got.append(b"b"))
        a.subscribe("a", lambda k, p: got.append(b"a"))
        b.close()
        a.publisher("a").put(b"")
        assert got == [b"a"]


def test_inproc_callback_error_is_logged_and_delivery_goes_on(caplog):
    got: list[bytes] = []

    def broken(key: str, payload: bytes) -> None:
        raise RuntimeError("boom")

    with InProcTransport(inproc_config()) as bus, caplog.at_level(logging.ERROR):
        bus.subscribe("a", broken)
        bus.subscribe("a", lambda k, p: got.append(p))
        bus.publisher("a").put(b"x")
    assert got == [b"x"]
    assert "boom" in caplog.text


def test_inproc_callback_may_subscribe_publish_and_close():
    got: list[str] = []
    with InProcTransport(inproc_config()) as bus:
        reply = bus.publisher("reply")
        bus.subscribe("reply", lambda k, p: got.append("reply"))
        subs = []

        def on_request(key: str, payload: bytes) -> None:
            got.append("request")
            reply.put(payload)
            subs.append(bus.subscribe("request", lambda k, p: got.append("late")))
            subs[0].close()

        bus.subscribe("request", on_request)
        request = bus.publisher("request")
        request.put(b"")
        request.put(b"")
    # the late subscription, made inside the first delivery, is closed there too
    assert got == ["request", "reply", "request", "reply"]


def test_inproc_thread_safety():
    counts = [0]
    lock = threading.Lock()

    def count(key: str, payload: bytes) -> None:
        with lock:
            counts[0] += 1

    with InProcTransport(inproc_config()) as bus:
        bus.subscribe("t/**", count)

        def worker(i: int) -> None:
            pub = bus.publisher(f"t/{i}")
            for _ in range(500):
                pub.put(b"x")
            # subscribe and close concurrently with the others' puts
            bus.subscribe("t/none", count).close()

        threads = [threading.Thread(target=worker, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(10)
    assert counts[0] == 2000


# ----------------------------------------------------------------------------------------- zenoh

try:
    from bus.transports import zenoh_transport
    from bus.transports.zenoh_transport import ZenohTransport
except ImportError:  # eclipse-zenoh missing: the inproc tests above still run
    zenoh_transport = None  # type: ignore[assignment]

needs_zenoh = pytest.mark.skipif(zenoh_transport is None, reason="eclipse-zenoh is not installed")


def zcfg(**kw) -> TransportConfig:
    return TransportConfig(backend="zenoh", **kw)


def wait_linked(pub, received: Callable[[], bool], timeout: float = 15.0) -> None:
    """Put probes until the far side reports one: declarations have propagated."""
    deadline = time.monotonic() + timeout
    while not received():
        assert time.monotonic() < deadline, "no probe arrived: the sessions did not link"
        pub.put(b"probe")
        time.sleep(0.05)


@needs_zenoh
def test_zenoh_config_is_built_from_the_fields(tmp_path):
    import zenoh

    z = zenoh_transport.build_zenoh_config(
        zcfg(connect=("tcp/127.0.0.1:7000",), low_latency=True, multicast_scouting=False)
    )
    assert json.loads(z.get_json("mode")) == "peer"
    assert json.loads(z.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7000"]
    assert json.loads(z.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]  # loopback, not [::]
    assert json.loads(z.get_json("scouting/multicast/enabled")) is False
    assert json.loads(z.get_json("transport/unicast/lowlatency")) is True
    assert json.loads(z.get_json("transport/unicast/qos/enabled")) is False
    strategy = json.loads(z.get_json("scouting/gossip/autoconnect_strategy"))
    assert strategy["peer"]["to_peer"] == "greater-zid"
    client = zenoh_transport.build_zenoh_config(zcfg(mode="client"))
    assert json.loads(client.get_json("listen/endpoints")) == []
    f = tmp_path / "z.json5"
    f.write_text('{ mode: "client", listen: { endpoints: ["tcp/127.0.0.1:7001"] }, // a comment\n }')
    z = zenoh_transport.build_zenoh_config(zcfg(config_file=str(f)))
    assert json.loads(z.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7001"]  # the file's
    assert json.loads(z.get_json("mode")) == "peer"  # the field's
    with pytest.raises(TransportUnavailable, match="config file"):
        zenoh_transport.build_zenoh_config(zcfg(config_file=str(tmp_path / "missing.json5")))
    assert isinstance(z, zenoh.Config)


@needs_zenoh
@pytest.mark.timeout(60)
def test_zenoh_two_sessions_exchange_100_messages_in_order():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    probes = threading.Event()

    def on_sample(key: str, payload: bytes) -> None:
        if key == "test/probe":
            probes.set()
        else:
            inbox.put((key, payload))

    with open_transport(zcfg(listen=(endpoint,))) as b, open_transport(zcfg(connect=(endpoint,))) as a:
        assert isinstance(a, ZenohTransport)
        b.subscribe("test/**", on_sample)
        probe = a.publisher("test/probe")
        data = a.publisher("test/data/7", reliable=True)  # a burst of 100: not to be dropped
        wait_linked(probe, probes.is_set)
        assert data.matching
        sent = [i.to_bytes(4, "little") + bytes(range(256)) * 4 for i in range(100)]
        for payload in sent:
            data.put(payload)
        received = [inbox.get(timeout=10) for _ in sent]
        assert received == [("test/data/7", p) for p in sent]
        assert b.zid in a.peer_ids()
    assert a.closed and b.closed and data.closed


@needs_zenoh
@pytest.mark.timeout(60)
def test_zenoh_gossip_links_peers_that_only_connect_to_the_hub():
    hub = f"tcp/127.0.0.1:{free_port()}"
    got: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    with open_transport(zcfg(listen=(hub,))) as b:
        with open_transport(zcfg(connect=(hub,))) as a, open_transport(zcfg(connect=(hub,))) as c:
            assert isinstance(a, ZenohTransport) and isinstance(c, ZenohTransport)
            c.subscribe("g/**", lambda k, p: got.put(p))
            pub = a.publisher("g/x")
            assert wait_until(lambda: c.zid in a.peer_ids(), 10), "A and C did not link directly"
            wait_linked(pub, lambda: not got.empty())
            b.close()  # the hub peer goes away; A and C keep their direct link
            assert wait_until(lambda: b.zid not in a.peer_ids(), 10)
            while not got.empty():
                got.get()
            for i in range(20):
                pub.put(b"after %d" % i)
            assert [got.get(timeout=10) for _ in range(20)] == [b"after %d" % i for i in range(20)]
            assert c.zid in a.peer_ids()


@needs_zenoh
@pytest.mark.timeout(60)
def test_zenoh_low_latency_peers_mesh_through_the_hub():
    hub = f"tcp/127.0.0.1:{free_port()}"
    got: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    with open_transport(zcfg(listen=(hub,), low_latency=True)) as b:
        with (
            open_transport(zcfg(connect=(hub,), low_latency=True)) as a,
            open_transport(zcfg(connect=(hub,), low_latency=True)) as c,
            open_transport(zcfg(connect=(hub,), low_latency=True)) as d,
        ):
            peers = [t for t in (a, c, d) if isinstance(t, ZenohTransport)]
            assert wait_until(lambda: all(len(t.peer_ids()) == 3 for t in peers), 10), [
                t.peer_ids() for t in peers
            ]
            c.subscribe("ll/**", lambda k, p: got.put(p))
            pub = a.publisher("ll/x")
            wait_linked(pub, lambda: not got.empty())
            b.close()
            while not got.empty():
                got.get()
            pub.put(b"direct")
            assert got.get(timeout=10) == b"direct"


@needs_zenoh
@pytest.mark.timeout(60)
def test_zenoh_without_gossip_peers_do_not_route_through_the_hub(tmp_path):
    """The documented pitfall: a peer does not forward between two other peers."""
    no_gossip = tmp_path / "no-gossip.json5"
    no_gossip.write_text("{ scouting: { gossip: { enabled: false } } }")
    hub = f"tcp/127.0.0.1:{free_port()}"
    at_c: list[bytes] = []
    at_b: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    conf = {"config_file": str(no_gossip), "listen": ("tcp/127.0.0.1:0",)}
    with open_transport(zcfg(listen=(hub,), config_file=str(no_gossip))) as b:
        with (
            open_transport(zcfg(connect=(hub,), **conf)) as a,
            open_transport(zcfg(connect=(hub,), **conf)) as c,
        ):
            assert isinstance(a, ZenohTransport)
            b.subscribe("g/**", lambda k, p: at_b.put(p))
            c.subscribe("g/**", lambda k, p: at_c.append(p))
            pub = a.publisher("g/x")
            wait_linked(pub, lambda: not at_b.empty())  # A reaches B ...
            time.sleep(1.0)
            pub.put(b"to C?")
            time.sleep(0.5)
            assert at_c == []  # ... but nothing reaches C
            assert a.peer_ids() == [b.zid]


ECHO = """
import sys
from bus.transports.transport import TransportConfig, open_transport

with open_transport(TransportConfig(backend="zenoh", connect=(sys.argv[1],))) as bus:
    pong = bus.publisher("test/pong")
    bus.subscribe("test/ping", lambda key, payload: pong.put(payload))
    print("ready", flush=True)
    sys.stdin.read()  # until the test closes our stdin
print("closed", flush=True)
"""


@needs_zenoh
@pytest.mark.timeout(90)
def test_zenoh_round_trip_with_another_process(tmp_path):
    script = tmp_path / "echo.py"
    script.write_text(ECHO)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    pongs: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    with open_transport(zcfg(listen=(endpoint,))) as bus:
        bus.subscribe("test/pong", lambda k, p: pongs.put(p))
        ping = bus.publisher("test/ping")
        proc = subprocess.Popen(
            [sys.executable, str(script), endpoint],
            cwd=ROOT,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        try:
            wait_linked(ping, lambda: not pongs.empty(), timeout=20)
            time.sleep(0.2)
            while not pongs.empty():
                pongs.get()
            for i in range(50):
                payload = b"%03d" % i + bytes([i]) * i
                ping.put(payload)
                assert pongs.get(timeout=10) == payload
        finally:
            try:
                out, err = proc.communicate(timeout=30)  # closes stdin: the echo exits
            except subprocess.TimeoutExpired:
                proc.kill()
                out, err = proc.communicate()
    assert proc.returncode == 0, err
    assert out.split() == ["ready", "closed"]


@needs_zenoh
@pytest.mark.timeout(60)
def test_zenoh_peer_starts_without_its_hub_and_links_when_it_appears():
    hub = f"tcp/127.0.0.1:{free_port()}"
    got: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    started = time.monotonic()
    with open_transport(zcfg(connect=(hub,))) as a:
        assert time.monotonic() - started < 10  # peer mode does not wait for its connect endpoints
        assert isinstance(a, ZenohTransport) and a.peer_ids() == []
        a.subscribe("late/**", lambda k, p: got.put(p))
        with open_transport(zcfg(listen=(hub,))) as b:
            pub = b.publisher("late/x")
            wait_linked(pub, lambda: not got.empty(), timeout=20)  # zenoh retried in the background


@needs_zenoh
@pytest.mark.timeout(60)
def test_zenoh_client_with_unreachable_endpoint_fails_at_once():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    started = time.monotonic()
    with pytest.raises(TransportUnavailable, match=f"zenoh.*client.*{endpoint}"):
        open_transport(zcfg(mode="client", connect=(endpoint,)))
    assert time.monotonic() - started < 10


@needs_zenoh
@pytest.mark.timeout(60)
def test_zenoh_listen_on_a_port_in_use_raises():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        endpoint = f"tcp/127.0.0.1:{taken.getsockname()[1]}"
        with pytest.raises(TransportUnavailable, match=f"zenoh.*{endpoint}.*in use"):
            open_transport(zcfg(listen=(endpoint,)))


@needs_zenoh
@pytest.mark.timeout(60)
def test_zenoh_bad_endpoint_protocol_raises():
    with pytest.raises(TransportUnavailable, match="bogus"):
        open_transport(zcfg(connect=("bogus/127.0.0.1:1",)))


@needs_zenoh
@pytest.mark.timeout(60)
def test_zenoh_close_and_callback_errors(caplog):
    got: queue.SimpleQueue[bytes] = queue.SimpleQueue()

    def broken(key: str, payload: bytes) -> None:
        raise RuntimeError("boom")

    with caplog.at_level(logging.ERROR):
        with open_transport(zcfg(listen=())) as bus:
            bus.subscribe("c/**", broken)
            sub = bus.subscribe("c/**", lambda k, p: got.put(p))
            pub = bus.publisher("c/x")
            pub.put(b"1")  # local delivery: the session's own subscribers
            assert got.get(timeout=10) == b"1"
            # each zenoh subscription has its own callback thread: "broken" may run after the other
            assert wait_until(lambda: "boom" in caplog.text, 10)
            sub.close()
            sub.close()
            pub.close()
            with pytest.raises(BusError):
                pub.put(b"2")
            pub2 = bus.publisher("c/y")
        assert bus.closed and pub2.closed
        bus.close()
        with pytest.raises(BusError):
            pub2.put(b"3")


def test_the_bus_switches_a_launcher_writes_read_back_as_its_transport():
    """transport_switches (what the launcher puts on each role's command line) and
    transport_from_flags (how the role reads them) are each other's reverse."""
    from deploy.flags import transport_switches

    parser = argparse.ArgumentParser()
    add_transport_flags(parser)
    for changed in (
        {},
        {"express": False},
        {"realtime_priority": False, "low_latency": True},
        {"drop_when_congested": False, "access_control": True},
    ):
        transport = TransportConfig(**changed)
        args = parser.parse_args(transport_switches(transport))
        assert transport_from_flags(args) == transport
