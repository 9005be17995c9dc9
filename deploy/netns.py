"""Test hosts on one machine: Linux network namespaces joined by a bridge (root only).

    create_hosts({"arm": "10.77.0.1", "marinco": "10.77.0.2"}, prefix="ddarm")
        → namespaces ddarm-arm, ddarm-marinco, each with eth0 on bridge ddarm-br0 (10.77.0.0/24)
    delete_hosts(...)  removes them again (idempotent)

Traffic stays inside these namespaces. `host_exec(name)` is the exec prefix a topology file
uses for such a host ("ip netns exec ddarm-arm").
"""

from __future__ import annotations

import subprocess


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=10, check=check)


def host_exec(name: str, prefix: str = "ddarm") -> str:
    return f"ip netns exec {prefix}-{name}"


def create_hosts(hosts: dict[str, str], prefix: str = "ddarm", subnet_bits: int = 24) -> None:
    """Create one namespace per host with its address on a shared bridge; undo all on failure."""
    bridge = f"{prefix}-br0"
    try:
        _ip("link", "add", bridge, "type", "bridge")
        _ip("link", "set", bridge, "up")
        for i, (name, address) in enumerate(hosts.items()):
            ns = f"{prefix}-{name}"
            veth = f"{prefix}-v{i}"
            _ip("netns", "add", ns)
            _ip("link", "add", veth, "type", "veth", "peer", "name", "eth0", "netns", ns)
            _ip("link", "set", veth, "master", bridge, "up")
            _ip("-n", ns, "addr", "add", f"{address}/{subnet_bits}", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")
            _ip("-n", ns, "link", "set", "lo", "up")
    except subprocess.CalledProcessError as e:
        delete_hosts(hosts, prefix)
        raise RuntimeError(f"cannot create test hosts: {' '.join(e.cmd)}: {e.stderr.strip()}") from None


def delete_hosts(hosts: dict[str, str], prefix: str = "ddarm") -> None:
    for name in hosts:
        _ip("netns", "del", f"{prefix}-{name}", check=False)
    for i in range(len(hosts)):
        _ip("link", "del", f"{prefix}-v{i}", check=False)
    _ip("link", "del", f"{prefix}-br0", check=False)
