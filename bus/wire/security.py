"""Who may publish what: the access-control policy of a secured run, and its TLS files.

With mutual TLS every peer proves its identity by a certificate from the run's CA; its common
name (CN) is its identity: supervisor, plant, dynamics, joint1 … joint6 (one per board), and
operator (the e-stop: `ddarm estop`, the launcher's Ctrl-C and SIGTERM). Every peer applies the
same policy to what it receives (zenoh `access_control`, ingress, default deny): a put on a key
is let in only from the identities the key table gives it (bus.wire.messages.key_publishers, the
one table of keys; egress is left to the receiver: zenoh judges an egress by the receiving
peer's identity). Declarations (subscribers, liveliness) are allowed between known identities
so that allowed puts can flow at all. A peer whose certificate does not chain to the CA cannot
connect; a peer with a valid certificate but another CN gets its puts dropped silently by zenoh
at the receiver. On top of the rules, the supervisor drops (and counts) a STATUS or TELEMETRY
whose body names another node than its key.

Only zenoh carries an identity: a secured run's links are all zenoh (deploy.launch refuses a
same-host or CAN link under access control).

Certificates: `deploy/certs.sh DIR IP...` (openssl) writes DIR/ca.pem and DIR/{identity}.{pem,key}.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from bus.wire.messages import key_publishers

IDENTITIES = (
    "supervisor",
    "plant",
    "dynamics",
    *(f"joint{j}" for j in range(1, 7)),
    "operator",
)

#: {key below the prefix: identities that may put it}: bus.wire.messages' key table
PUBLISHERS: dict[str, tuple[str, ...]] = key_publishers()


def identity_of(node: str) -> str:
    """The certificate name of a node: its own name (joint1 … joint6 each have one)."""
    if node not in IDENTITIES:
        raise ValueError(f"{node!r} has no identity (one of {', '.join(IDENTITIES)})")
    return node


def access_control(prefix: str = "ddarm") -> dict[str, Any]:
    """The zenoh `access_control` block of every peer of a secured run."""
    rules: list[dict[str, Any]] = [
        {
            "id": "declarations",
            "messages": [
                "declare_subscriber",
                "declare_queryable",
                "liveliness_token",
                "declare_liveliness_subscriber",
                "liveliness_query",
                "query",
                "reply",
            ],
            "flows": ["ingress", "egress"],
            "permission": "allow",
            "key_exprs": [f"{prefix}/**"],
        },
        {
            # what this peer sends: the receiver decides (an egress is judged by the receiver's identity)
            "id": "send",
            "messages": ["put"],
            "flows": ["egress"],
            "permission": "allow",
            "key_exprs": [f"{prefix}/**"],
        },
    ]
    subjects = [{"id": name, "cert_common_names": [name]} for name in IDENTITIES]
    policies: list[dict[str, Any]] = [{"rules": ["declarations", "send"], "subjects": list(IDENTITIES)}]
    for i, (key, roles) in enumerate(PUBLISHERS.items()):
        rule_id = f"put-{i}"
        rules.append(
            {
                "id": rule_id,
                "messages": ["put"],
                "flows": ["ingress"],
                "permission": "allow",
                "key_exprs": [f"{prefix}/{key}"],
            }
        )
        policies.append({"rules": [rule_id], "subjects": list(roles)})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def tls_settings(tls_dir: str | Path, identity: str) -> dict[str, Any]:
    """The zenoh `transport/link/tls` block: the run's CA, this peer's certificate, mutual TLS."""
    d = Path(tls_dir)
    for f in (d / "ca.pem", d / f"{identity}.pem", d / f"{identity}.key"):
        if not f.exists():
            raise FileNotFoundError(f"TLS: {f} is missing (make the certificates with deploy/certs.sh)")
    return {
        "root_ca_certificate": str(d / "ca.pem"),
        "enable_mtls": True,
        "listen_private_key": str(d / f"{identity}.key"),
        "listen_certificate": str(d / f"{identity}.pem"),
        "connect_private_key": str(d / f"{identity}.key"),
        "connect_certificate": str(d / f"{identity}.pem"),
    }
