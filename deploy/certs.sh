#!/usr/bin/env bash
# Make the certificates of a secured ddarm run: a CA, and one certificate per identity
# (CN = supervisor, plant, dynamics, joint1 … joint6, and operator: the e-stop's, which may
# publish nothing but the e-stop), each valid for the given IP addresses (and 127.0.0.1,
# localhost), for both TLS server and client use (zenoh peers are both). The identities are
# bus/wire/security.py's IDENTITIES.
#   usage: deploy/certs.sh DIR [IP ...]
# DIR/ca.key stays with the operator; hosts need ca.pem and their role's .pem and .key.
set -euo pipefail
dir=${1:?usage: deploy/certs.sh DIR [IP ...]}
shift
mkdir -p "$dir"
cd "$dir"
san="IP:127.0.0.1,DNS:localhost"
for ip in "$@"; do san="$san,IP:$ip"; done
openssl req -x509 -newkey rsa:2048 -nodes -keyout ca.key -out ca.pem -days 365 -subj "/CN=ddarm-ca" 2>/dev/null
for role in supervisor plant dynamics joint1 joint2 joint3 joint4 joint5 joint6 operator; do
    openssl req -newkey rsa:2048 -nodes -keyout "$role.key" -out "$role.csr" -subj "/CN=$role" 2>/dev/null
    printf 'subjectAltName=%s\nbasicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=serverAuth,clientAuth\n' \
        "$san" > "$role.ext"
    openssl x509 -req -in "$role.csr" -CA ca.pem -CAkey ca.key -CAcreateserial -out "$role.pem" -days 365 \
        -extfile "$role.ext" 2>/dev/null
    rm -f "$role.csr" "$role.ext"
done
chmod 600 ./*.key
echo "certificates for ${san} in $(pwd)"
