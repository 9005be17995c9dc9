"""Secured runs: mutual TLS between all peers, and access control by role (bus/wire/security.py)."""

import collections
import json
import queue
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bus.model.config import RuntimeConfig, Scheme, SimConfig
from bus.transports.transport import TransportConfig, TransportUnavailable, open_transport
from bus.wire.security import IDENTITIES, PUBLISHERS
from deploy.launch import free_port, run_distributed
from deploy.reference import run_scheme
from supervisor.report import read_mcap
from supervisor.trajectory import load_trajectory

ROOT = Path(__file__).resolve().parent.parent


def make_certs(folder: Path, *ips: str) -> Path:
    """A CA and the four role certificates, made by the project's own script (openssl)."""
    out = subprocess.run(
        ["bash", str(ROOT / "deploy" / "certs.sh"), str(folder), *ips],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    return folder


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    return make_certs(tmp_path_factory.mktemp("certs"), "10.77.0.1", "10.77.0.2", "10.77.0.3")


@pytest.fixture(scope="module")
def other_ca(tmp_path_factory):
    return make_certs(tmp_path_factory.mktemp("other-ca"))


def secured(certs: Path, identity: str, **kw) -> TransportConfig:
    return TransportConfig(tls_dir=str(certs), tls_identity=identity, access_control=True, **kw)


def deliveries(
    receiver_identity: str,
    sender_identity: str,
    key: str,
    certs: Path,
    sender_certs: Path | None = None,
    n: int = 20,
) -> int:
    """How many of n puts on `key` from a peer with `sender_identity` reach a subscriber of a
    secured peer with `receiver_identity` (our own counter: zenoh drops denied puts silently)."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    got: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    with open_transport(secured(certs, receiver_identity, listen=(endpoint,))) as rx:
        rx.subscribe(key, lambda k, p: got.put(p))
        with open_transport(secured(sender_certs or certs, sender_identity, connect=(endpoint,))) as tx:
            pub = tx.publisher(key, reliable=True)
            deadline = time.monotonic() + 3.0
            while time.monotonic() < deadline and not tx.peer_count():
                time.sleep(0.05)
            time.sleep(0.5)  # declarations propagate
            for i in range(n):
                pub.put(i.to_bytes(4, "little"))
                time.sleep(0.01)
            time.sleep(0.5)
            linked = bool(tx.peer_count())
    count = got.qsize()
    return count if linked else -1


@pytest.mark.timeout(120)
def test_every_key_is_delivered_only_from_the_identities_the_key_table_allows(certs):
    """A secured receiver subscribes to every key; a peer of each identity in turn puts every
    key of the table: a put arrives iff the table lets that identity publish it (zenoh drops
    the rest silently: counted here by the receiver). The supervisor has no command rights,
    a joint neither another joint's keys nor the e-stop."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    got: collections.Counter[tuple[str, str]] = collections.Counter()
    linked: dict[str, bool] = {}
    with open_transport(secured(certs, "supervisor", listen=(endpoint,))) as rx:
        rx.subscribe("ddarm/**", lambda k, p: got.update([(k, p.decode())]))
        for sender in IDENTITIES:
            with open_transport(secured(certs, sender, connect=(endpoint,))) as tx:
                pubs = {key: tx.publisher(f"ddarm/{key}", reliable=True) for key in PUBLISHERS}
                deadline = time.monotonic() + 3.0
                while time.monotonic() < deadline and not tx.peer_count():
                    time.sleep(0.05)
                time.sleep(0.5)  # declarations propagate
                for _ in range(3):
                    for pub in pubs.values():
                        pub.put(sender.encode())
                time.sleep(0.3)
                linked[sender] = bool(tx.peer_count())
    assert all(linked.values()), linked
    wrong = [
        (key, sender, got[(f"ddarm/{key}", sender)])
        for key, allowed in PUBLISHERS.items()
        for sender in IDENTITIES
        if (got[(f"ddarm/{key}", sender)] > 0) != (sender in allowed)
    ]
    assert not wrong, wrong  # (key, identity, puts delivered) that the table says otherwise of
    assert got[("ddarm/estop", "operator")] > 0 and got[("ddarm/estop", "joint1")] == 0
    assert got[("ddarm/wiring/command/3", "supervisor")] == 0
    assert got[("ddarm/fieldbus/state/5", "joint1")] == 0 and got[("ddarm/fieldbus/state/5", "joint5")] > 0


def test_the_documented_key_table_is_the_code_s():
    """The table "Keys and who may publish them" (docs/deploy-and-security.md) lists
    bus.wire.messages.key_publishers."""
    text = (ROOT / "docs" / "deploy-and-security.md").read_text()
    section = text.split("## Keys and who may publish them", 1)[1].split("\n#", 1)[0]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip().strip("`") for c in line.strip().strip("|").split("|")]
        if len(cells) == 2 and cells[0].startswith("ddarm/"):
            rows[cells[0][len("ddarm/") :]] = tuple(x.strip() for x in cells[1].split(","))
    assert rows == PUBLISHERS


@pytest.mark.timeout(60)
def test_a_peer_without_a_valid_certificate_cannot_join(certs, other_ca):
    # its certificate is from another CA: the TLS handshake fails, no link, nothing delivered
    assert deliveries("joint1", "dynamics", "ddarm/fieldbus/torque", certs, sender_certs=other_ca) == -1


def test_access_control_without_tls_is_refused():
    with pytest.raises((ValueError, TransportUnavailable)):
        with open_transport(TransportConfig(access_control=True)):
            pass


@pytest.mark.timeout(300)
def test_secured_run_reproduces_the_reference(certs, tmp_path):
    sim = SimConfig()
    transport = TransportConfig(tls_dir=str(certs), access_control=True)
    run_dir, summary = run_distributed(
        "T1", [Scheme.parse("CT3")], sim, RuntimeConfig(), out_base=tmp_path, quiet=True, transport=transport
    )
    dist = read_mcap(run_dir / "timeseries.mcap")["CT3"]
    ref = run_scheme(load_trajectory("T1"), Scheme.parse("CT3"), sim)
    assert np.abs(dist["q"] - ref["q"]).max() <= 1e-9
    assert summary["deadline_misses"] == 0


def ddarm(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.cli", *args], capture_output=True, text=True, **kw)


@pytest.mark.timeout(300)
def test_the_secured_estop_stops_the_arm_after_its_acknowledgement(certs, tmp_path):
    """`ddarm estop` on a secured run (TLS + access control) goes with the operator
    certificate the run directory points to, exits 0 once the supervisor acknowledged, and
    the arm stops safely."""
    from test_safety import StderrLines, nine_up

    cmd = [sys.executable, "-m", "deploy.cli", "run", "--trajectory", "T1", "--scheme", "CT3"]
    cmd += ["--tls-dir", str(certs), "--access-control", "--no-figures", "--out", str(tmp_path)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stderr = StderrLines(proc)
    try:
        end = time.monotonic() + 120
        run_dir = None
        while time.monotonic() < end and run_dir is None:
            run_dir = next((d for d in tmp_path.iterdir() if nine_up(d)), None)
            time.sleep(0.1)
        assert run_dir is not None
        stderr.wait_for_tick("CT3", 100, 120)
        estop = ddarm("estop", "--run-dir", str(run_dir), timeout=30)
        assert estop.returncode == 0, estop.stderr
        assert "acknowledged by the supervisor" in estop.stdout and "safe stop began" in estop.stdout
        proc.stdout.read()
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=60)
    assert proc.returncode == 4, stderr.text()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["safe_stop"]["kind"] == "estop"


@pytest.mark.timeout(60)
def test_estop_without_a_supervisor_fails_within_two_seconds(tmp_path):
    from deploy.launch import EstopFailed, send_estop

    hub = f"tcp/127.0.0.1:{free_port()}"  # nobody listens: the supervisor is gone
    started = time.monotonic()
    with pytest.raises(EstopFailed, match="no route to the supervisor"):
        send_estop(hub, "test")
    assert time.monotonic() - started < 2.0
    (tmp_path / "pids.json").write_text(json.dumps({"hub": hub, "processes": {}}))
    out = ddarm("estop", "--run-dir", str(tmp_path), timeout=30)
    assert out.returncode == 1 and "no route to the supervisor" in out.stderr, out
    assert out.stderr.count("\n") == 1  # one line


def test_access_control_refuses_links_without_identity(tmp_path):
    from deploy.launch import LaunchFailed

    secured_transport = TransportConfig(tls_dir="unused", access_control=True)
    for link in ("mq", "can:virtual:ddarm-test"):
        runtime = RuntimeConfig(links={"fieldbus": link, "wiring": "auto"})
        with pytest.raises(LaunchFailed, match="--access-control needs every link on zenoh"):
            run_distributed("T1", [Scheme.parse("CT3")], SimConfig(), runtime, tmp_path, secured_transport)
    assert not any(tmp_path.iterdir())  # refused before a run directory was made
