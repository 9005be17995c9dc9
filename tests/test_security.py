"""Secured runs: mutual TLS between all peers, and access control by role (bus/security.py)."""

import queue
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from bus.config import RuntimeConfig, Scheme, SimConfig
from bus.transport import TransportConfig, TransportUnavailable, open_transport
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


@pytest.mark.timeout(60)
def test_only_the_dynamics_server_gets_a_torque_to_a_joint(certs):
    assert deliveries("joint", "dynamics", "ddarm/fieldbus/torque", certs) == 20
    for wrong in ("plant", "supervisor", "joint"):
        assert deliveries("joint", wrong, "ddarm/fieldbus/torque", certs) == 0, wrong


@pytest.mark.timeout(60)
def test_only_joints_and_the_supervisor_command_the_plant(certs):
    assert deliveries("plant", "joint", "ddarm/wiring/command/3", certs) == 20
    assert deliveries("plant", "supervisor", "ddarm/wiring/command/3", certs) == 20
    assert deliveries("plant", "dynamics", "ddarm/wiring/command/3", certs) == 0


@pytest.mark.timeout(60)
def test_a_peer_without_a_valid_certificate_cannot_join(certs, other_ca):
    # its certificate is from another CA: the TLS handshake fails, no link, nothing delivered
    assert deliveries("joint", "dynamics", "ddarm/fieldbus/torque", certs, sender_certs=other_ca) == -1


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
