"""Who may publish what: the access-control policy of a secured run, and its TLS files.

With mutual TLS every peer proves its identity by a certificate from the run's CA; its common
name (CN) is its role: plant, dynamics, supervisor, joint (one certificate for the six joint
boards). Every peer applies the same policy to what it receives (zenoh `access_control`,
ingress, default deny): a put is let in only from the roles below (egress is left to the
receiver: zenoh judges an egress by the receiving peer's identity). Declarations (subscribers,
liveliness) are allowed between known roles so that allowed puts can flow at all. A peer whose
certificate does not chain to the CA cannot connect; a peer with a valid certificate but
another CN (or the wrong role) gets its puts dropped silently by zenoh at the receiver.

| key (prefix ddarm/) | may be put by |
| --- | --- |
| wiring/sample | plant |
| fieldbus/state/* | joint |
| fieldbus/torque | dynamics (only the dynamics server may send torques to the joints) |
| wiring/command/* | joint, supervisor (joints command the plant; the supervisor its safe stop) |
| control, fieldbus/segment/* | supervisor |
| status/* | every role |
| telemetry/* | plant, dynamics, joint (their telemetry files, to the supervisor) |

Certificates: `deploy/certs.sh DIR IP...` (openssl) writes DIR/ca.pem and DIR/{role}.{pem,key}.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

ROLE_IDENTITIES = ("plant", "dynamics", "supervisor", "joint")

PUBLISHERS: dict[str, tuple[str, ...]] = {
    "wiring/sample": ("plant",),
    "fieldbus/state/*": ("joint",),
    "fieldbus/torque": ("dynamics",),
    "wiring/command/*": ("joint", "supervisor"),
    "control": ("supervisor",),
    "fieldbus/segment/*": ("supervisor",),
    "status/*": ROLE_IDENTITIES,
    "start": ("plant",),
    "telemetry/*": ("plant", "dynamics", "joint"),
}


def identity_of(node: str) -> str:
    """The certificate name of a node: joint1..joint6 share 'joint'."""
    return "joint" if node.startswith("joint") else node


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
    subjects = [{"id": role, "cert_common_names": [role]} for role in ROLE_IDENTITIES]
    policies: list[dict[str, Any]] = [{"rules": ["declarations", "send"], "subjects": list(ROLE_IDENTITIES)}]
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
