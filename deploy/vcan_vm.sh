#!/usr/bin/env bash
# Run pytest inside a small virtme-ng VM that has real SocketCAN (vcan0, vcan1).
#
# Usage: deploy/vcan_vm.sh [PYTEST ARGS...]        (default: -m vcan tests/test_vcan.py)
#        deploy/vcan_vm.sh --help
#
# Why a VM: this machine's kernel has no CONFIG_CAN, so `ip link add vcan0 type vcan` fails.
# The VM boots Debian's kernel (linux-image-amd64) over this machine's own filesystem (read
# only, /tmp as a throwaway overlay), so the guest runs the project's .venv as is. KVM hangs
# here, so qemu runs in software emulation (--disable-kvm): tests inside must not assert timing.
#
# Before the VM boots, the host runs the CAN lane over udp_multicast and computes its in-process
# references (`python tests/can_lane.py $VCAN_RESULTS/reference`, ~30 s here; each would take
# minutes under emulation); the guest gets them as DDARM_VCAN_REFERENCE.
#
# Inside the guest: vcan0 and vcan1 up, loopback up with multicast and 239.0.0.0/8 routed to it
# (for python-can udp_multicast), DDARM_VCAN=1 exported, then, from the repo root:
#   .venv/bin/python -m pytest ARGS --junitxml=$VCAN_RESULTS/vcan-junit.xml -p no:cacheprovider
# The host then reads the JUnit XML and prints
#   vcan VM: N passed, F failed, E errors, S skipped (in X s)      (X: boot + tests, wall time)
#
# Environment:
#   VCAN_RESULTS     results dir, emptied first; the only dir the guest writes back; holds
#                    vcan-junit.xml, vm.log (guest output) (default /tmp/ddarm-vcan)
#   VCAN_VM_MEMORY   guest memory (default 3G)
#   VCAN_VM_TIMEOUT  seconds before the VM is killed (default 1200, a hang: the lane took
#                    215 s on 2026-12-16, boot included, its roles forked (--prefork); its 492
#                    lockstep ticks take 6.6 min at a slow day's 0.8 s a tick, the rest ~2 min)
#   VCAN_REFERENCE   a folder of references already computed (skips the host's lane run; e.g.
#                    to run a negative control: references of one DBC, the VM on another)
#   VCAN_EXPECT      exit 1 unless exactly this many passed and none failed, errored or was
#                    skipped (default, with the default arguments: the number of vcan tests
#                    pytest collects here on the host, which must be > 0)
# Exit status: 1 if the JUnit XML is missing (the VM did not run the tests) or VCAN_EXPECT is not
# met; otherwise the guest's (pytest's) status. 124 from `timeout` means the VM hung.
# First run installs (idempotently) qemu-system-x86, busybox-static, linux-image-amd64 (apt) and
# virtme-ng (pip, into .venv). Needs root for apt.
set -euo pipefail
if [[ ${1:-} == -h || ${1:-} == --help ]]; then sed -n '2,/^set -euo/p' "$0" | sed '$d; s/^# \{0,1\}//'; exit 0; fi

cd "$(dirname "$0")/.."
ROOT=$(pwd)
VIRTME_NG_VERSION=1.42
RESULTS=${VCAN_RESULTS:-/tmp/ddarm-vcan}
MEMORY=${VCAN_VM_MEMORY:-3G}
TIMEOUT=${VCAN_VM_TIMEOUT:-1200}
if [[ $# -eq 0 ]]; then
    set -- -m vcan tests/test_vcan.py
    if [[ -z ${VCAN_EXPECT:-} && -x .venv/bin/python ]]; then
        VCAN_EXPECT=$(.venv/bin/python -m pytest -m vcan --collect-only -q -p no:cacheprovider tests/test_vcan.py 2>/dev/null \
            | grep -c '::' || true)
        [[ $VCAN_EXPECT -gt 0 ]] || { echo "vcan VM: pytest collects no vcan tests here" >&2; exit 1; }
        echo "vcan VM: expecting $VCAN_EXPECT vcan tests to pass"
    fi
fi

# --- 1. Install what is missing -------------------------------------------------------------
missing=()
for pkg in qemu-system-x86 busybox-static linux-image-amd64; do
    dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q 'install ok installed' || missing+=("$pkg")
done
if [[ ${#missing[@]} -gt 0 ]]; then
    echo "vcan VM: installing ${missing[*]}"
    apt-get update -q
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q --no-install-recommends "${missing[@]}"
fi
[[ -x .venv/bin/python ]] || bash deploy/setup.sh
if [[ $(.venv/bin/python -c 'import importlib.metadata as m; print(m.version("virtme-ng"))' 2>/dev/null) \
      != "$VIRTME_NG_VERSION" ]]; then
    .venv/bin/pip install -q "virtme-ng==$VIRTME_NG_VERSION"
fi
# vng runs its helper `virtme-run` by name: the venv's bin must be on PATH.
export PATH="$ROOT/.venv/bin:$PATH"
KERNEL=$(ls /boot/vmlinuz-* 2>/dev/null | sort -V | tail -n 1)
[[ -n $KERNEL ]] || { echo "vcan VM: no /boot/vmlinuz-* kernel" >&2; exit 1; }

# --- 2. The guest script, written to the results dir (bash, so args are quoted with %q) ------
rm -rf "$RESULTS" && mkdir -p "$RESULTS"
# matplotlib's font cache, built here in a second: the guest sees $HOME read-only and would
# rebuild it under emulation (minutes) for the run's figures
MPLCONFIGDIR="$RESULTS/mpl" .venv/bin/python -c 'import matplotlib.font_manager' 2>/dev/null || true
XML="$RESULTS/vcan-junit.xml"
REFERENCE=${VCAN_REFERENCE:-$RESULTS/reference}
if [[ -z ${VCAN_REFERENCE:-} ]]; then
    echo "vcan VM: the CAN lane on the host (udp_multicast) for the guest's references"
    ref_start=$SECONDS
    .venv/bin/python tests/can_lane.py "$REFERENCE"
    echo "vcan VM: references in $((SECONDS - ref_start)) s"
fi
cat > "$RESULTS/guest.sh" <<EOF
set -euo pipefail
modprobe vcan
for dev in vcan0 vcan1; do ip link add dev \$dev type vcan; ip link set up \$dev; done
ip link set lo up
ip link set lo multicast on
out=\$(ip route add 239.0.0.0/8 dev lo 2>&1) || grep -q 'File exists' <<<"\$out" || { echo "\$out"; exit 1; }
export DDARM_VCAN=1 DDARM_VCAN_OUT=$(printf '%q' "$RESULTS")  # tests may keep run dirs there
export DDARM_VCAN_REFERENCE=$(printf '%q' "$REFERENCE")
export MPLCONFIGDIR=$(printf '%q' "$RESULTS/mpl")
export OPENBLAS_NUM_THREADS=1  # no BLAS pool: the test process forks the roles (deploy.prefork)
set +e
.venv/bin/python -m pytest $(printf '%q ' "$@")--junitxml=$(printf '%q' "$XML") -p no:cacheprovider
rc=\$?
echo \$rc > $(printf '%q' "$RESULTS/guest-rc")
exit \$rc
EOF

# --- 3. Boot, under a timeout; never leave a qemu behind --------------------------------------
# `timeout` puts itself and its children (vng -> virtme-run -> exec qemu) in a process group of
# its own (pgid = its pid): on timeout it kills that group; on any exit of ours we kill it too.
VM_PID=
cleanup() {
    [[ -n $VM_PID ]] || return 0
    if pgrep -g "$VM_PID" >/dev/null; then
        kill -TERM -- "-$VM_PID" 2>/dev/null || true; sleep 2
        kill -KILL -- "-$VM_PID" 2>/dev/null || true
    fi
}
trap cleanup EXIT
trap 'exit 130' INT; trap 'exit 143' TERM
echo "vcan VM: booting $KERNEL (memory $MEMORY, timeout ${TIMEOUT}s): pytest $*"
start=$SECONDS
# qemu reopens /proc/self/fd/1 and 2 for the guest's output: were they a regular file, it would
# truncate and overwrite it. So they go to a pipe, through tee (a copy lands in vm.log).
timeout "$TIMEOUT" vng -r "$KERNEL" --disable-kvm --memory "$MEMORY" --cpus 2 \
    --rwdir "$RESULTS" --cwd "$ROOT" --exec "bash $(printf '%q' "$RESULTS/guest.sh")" \
    </dev/null > >(tee "$RESULTS/vm.log") 2>&1 &
VM_PID=$!
rc=0; wait "$VM_PID" || rc=$?
wait  # for tee to flush
elapsed=$((SECONDS - start))
cleanup; VM_PID=

# --- 4. Summary from the JUnit XML -------------------------------------------------------------
if [[ ! -s $XML ]]; then
    why="vng exited $rc"; [[ $rc -eq 124 ]] && why="the VM timed out, VCAN_VM_TIMEOUT=$TIMEOUT"
    echo "vcan VM: no JUnit XML at $XML: the tests did not run ($why, after ${elapsed}s)" >&2
    exit 1
fi
read -r passed failed errors skipped < <(.venv/bin/python -c '
import sys, xml.etree.ElementTree as ET
root = ET.parse(sys.argv[1]).getroot()
suites = [root] if root.tag == "testsuite" else root.iter("testsuite")
t = f = e = s = 0
for x in suites:
    t += int(x.get("tests", 0)); f += int(x.get("failures", 0))
    e += int(x.get("errors", 0)); s += int(x.get("skipped", 0))
print(t - f - e - s, f, e, s)' "$XML")
echo "vcan VM: $passed passed, $failed failed, $errors errors, $skipped skipped (in $elapsed s)"
if [[ -n ${VCAN_EXPECT:-} ]]; then
    if [[ $passed -ne $VCAN_EXPECT || $failed -ne 0 || $errors -ne 0 || $skipped -ne 0 ]]; then
        echo "vcan VM: expected $VCAN_EXPECT passed and none failed, errored or skipped" >&2
        exit 1
    fi
fi
exit "$rc"
