"""Topology files: which role runs on which host, and how to reach each host.

    name = "three-hosts"

    [hosts.arm]                          # a host: how to run a command there, where peers reach it
    exec = "ip netns exec ddarm-arm"     # command prefix (default "ssh {host}"; "" = this machine)
    address = "10.77.0.1"                # its IP for zenoh endpoints (default 127.0.0.1)

    [hosts.marinco]
    exec = "ip netns exec ddarm-marinco"
    address = "10.77.0.2"
    workdir = "/var/tmp/ddarm"           # optional: no shared file system with the launcher

    [hosts.console]
    exec = "ip netns exec ddarm-console"
    address = "10.77.0.3"

    [roles]                              # role → host; "joints" places all six at once
    plant = "arm"
    dynamics = "marinco"
    supervisor = "console"
    joints = "console"                   # or joint1 = "...", ..., joint6 = "..."

    [links]                              # optional: what each link rides (default auto)
    fieldbus = "can:socketcan:can0"
    wiring = "zenoh"

    [hosts.marinco.can]                  # optional: this host's own channel for a CAN link
    fieldbus = "can:socketcan:can1"      # (same bus, another interface name on that machine)

Every role must be placed. The supervisor listens on `address:zenoh_port` of its host (the hub
peer; `zenoh_port` top-level, default: a free port); every other role connects to it and listens
on an ephemeral port of its own host's address.

Files: only the supervisor writes the run directory (the other roles send their telemetry to it
over the bus). A host without `workdir` reads config.json from, and (if it runs the supervisor)
writes, the launcher's own run directory: a file system shared with the launcher's machine (this
machine itself, network namespaces, NFS). A host with `workdir` (an absolute path, plain
characters only) shares nothing: the launcher ships config.json there through `exec` and brings
the supervisor's run directory back at the end (deploy.staging).
"""

from __future__ import annotations

import re
import shlex
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bus.model.config import LINKS, ConfigError
from bus.node import NODE_NAMES

#: What a host's workdir (and every path derived from it) may contain: no spaces, no shell syntax.
SAFE_PATH = re.compile(r"/[A-Za-z0-9_./+-]*")


#: a plain name (hosts, the topology's own): no spaces, quotes or path separators
PLAIN = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
#: an IPv4/IPv6 address or a host name
ADDRESS = re.compile(r"[A-Za-z0-9:._%-]{1,253}")


def is_safe_path(path: object) -> bool:
    """An absolute path of SAFE_PATH characters with no `..` step (fit for a remote command line)."""
    return isinstance(path, str) and bool(SAFE_PATH.fullmatch(path)) and "/../" not in f"{path}/"


@dataclass(frozen=True)
class Host:
    name: str
    exec_prefix: tuple[str, ...]
    address: str = "127.0.0.1"
    can: dict[str, str] = field(default_factory=dict)  # link → this host's CAN channel spec
    workdir: str | None = None  # its own folder for the run's files (None: shares the launcher's)


@dataclass(frozen=True)
class Topology:
    name: str
    hosts: dict[str, Host]
    placement: dict[str, str]  # node name → host name
    zenoh_port: int | None = None
    source: str = ""
    extra: dict[str, Any] = field(default_factory=dict)
    links: dict[str, str] = field(default_factory=dict)  # link → spec, for every host

    def host_of(self, node: str) -> Host:
        return self.hosts[self.placement[node]]

    def links_of(self, node: str) -> dict[str, str]:
        """The link specs of a node: the topology's [links], over them its host's [hosts.H.can]."""
        return {**self.links, **self.host_of(node).can}

    @classmethod
    def local(cls) -> Topology:
        """Everything on this machine, on loopback (what `ddarm run` uses)."""
        host = Host("localhost", ())
        return cls("local", {"localhost": host}, {n: "localhost" for n in NODE_NAMES})


def load_topology(path: str | Path) -> Topology:
    """Parse and check a topology file; ConfigError with one clear line on any problem."""
    try:
        with open(path, "rb") as f:
            data = tomllib.load(f)
    except (OSError, tomllib.TOMLDecodeError) as e:
        raise ConfigError(f"{path}: {e}") from None
    unknown = set(data) - {"name", "hosts", "roles", "zenoh_port", "links"}
    if unknown:
        raise ConfigError(f"{path}: unknown keys {sorted(unknown)}")
    hosts = {}
    for hname, h in (data.get("hosts") or {}).items():
        if not isinstance(h, dict) or set(h) - {"exec", "address", "can", "workdir"}:
            raise ConfigError(
                f"{path}: host {hname!r}: only 'exec', 'address', 'workdir' and 'can' are allowed"
            )
        if not PLAIN.fullmatch(hname):
            raise ConfigError(f"{path}: host name {hname!r}: letters, digits, -, _ and . only")
        prefix = h.get("exec", f"ssh {hname}")
        if not isinstance(prefix, str):
            raise ConfigError(
                f"{path}: host {hname!r}: exec must be a command line (a string), got {prefix!r}"
            )
        try:
            exec_prefix = tuple(shlex.split(prefix))
        except ValueError as e:  # e.g. an unclosed quote
            raise ConfigError(f"{path}: host {hname!r}: exec {prefix!r}: {e}") from None
        address = h.get("address", "127.0.0.1")
        if not (isinstance(address, str) and ADDRESS.fullmatch(address)):
            raise ConfigError(
                f"{path}: host {hname!r}: address must be an IP address or host name, got {address!r}"
            )
        can = _links(path, f"hosts.{hname}.can", h.get("can", {}))
        workdir = h.get("workdir")
        if workdir is not None and not is_safe_path(workdir):
            raise ConfigError(
                f"{path}: host {hname!r}: workdir must be an absolute path of letters, digits and _ . / + -"
            )
        hosts[hname] = Host(hname, exec_prefix, address, can, workdir)
    if not hosts:
        raise ConfigError(f"{path}: no [hosts.NAME] tables")
    placement: dict[str, str] = {}
    roles = data.get("roles") or {}
    if not isinstance(roles, dict):
        raise ConfigError(f'{path}: [roles] must be a table of role = "host"')
    for role, hname in roles.items():
        if not isinstance(hname, str):
            raise ConfigError(f"{path}: role {role!r}: the host must be a name (a string), got {hname!r}")
        if hname not in hosts:
            raise ConfigError(f"{path}: role {role!r} is placed on unknown host {hname!r}")
        if role == "joints":
            for j in range(1, 7):
                placement.setdefault(f"joint{j}", hname)
        elif role in NODE_NAMES:
            placement[role] = hname
        else:
            raise ConfigError(f"{path}: unknown role {role!r} (roles: {', '.join(NODE_NAMES)}, joints)")
    missing = [n for n in NODE_NAMES if n not in placement]
    if missing:
        raise ConfigError(f"{path}: roles not placed on any host: {', '.join(missing)}")
    port = data.get("zenoh_port")
    if port is not None and not (isinstance(port, int) and 0 < port < 65536):
        raise ConfigError(f"{path}: zenoh_port must be a TCP port number")
    links = _links(path, "links", data.get("links", {}))
    name = data.get("name", Path(path).stem)
    if not (isinstance(name, str) and PLAIN.fullmatch(name)):
        raise ConfigError(f"{path}: name {name!r}: letters, digits, -, _ and . only")
    return Topology(name, hosts, placement, port, str(path), links=links)


def _links(path: str | Path, where: str, table: Any) -> dict[str, str]:
    from bus.transports.can_transport import check_link_spec

    if not isinstance(table, dict) or set(table) - set(LINKS):
        raise ConfigError(f"{path}: [{where}] may set only fieldbus and wiring")
    for name, spec in table.items():
        try:
            check_link_spec(str(spec))
        except ValueError as e:
            raise ConfigError(f"{path}: [{where}] {name}: {e}") from None
    return {k: str(v) for k, v in table.items()}
