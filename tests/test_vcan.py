"""SocketCAN on vcan0 / vcan1 (marker `vcan`): this kernel has no SocketCAN, so
`deploy/vcan_vm.sh` runs these inside a small VM under software emulation (CI does).

The module imports only what the guest's test process needs: the in-process references (which
take minutes each under emulation) are computed on the host before the VM boots and handed in
(DDARM_VCAN_REFERENCE, written by `python tests/can_lane.py DIR`); without them the test computes
them itself, from the run's own fallbacks.
"""

import os
import time
from pathlib import Path

import can_lane
import pytest
from processes import ddarm_processes_with

pytestmark = pytest.mark.vcan

VCAN_LINKS = {"fieldbus": "can:socketcan:vcan0", "wiring": "can:socketcan:vcan1"}


@pytest.fixture
def vcan():
    missing = [n for n in ("vcan0", "vcan1") if not Path(f"/sys/class/net/{n}").exists()]
    if missing:
        pytest.skip(
            f"no SocketCAN {', '.join(missing)} on this kernel: run deploy/vcan_vm.sh (a VM with vcan)"
        )


@pytest.mark.timeout(300)
def test_vcan_the_kernel_hands_a_node_only_the_frames_it_subscribes_to(vcan):
    """The acceptance filters: of six commands, an unknown id and a short frame on vcan0, a node
    subscribed to joint 2's command is woken by its two frames only (the kernel drops the rest),
    decodes the good one and counts the short one."""
    import can

    from bus.can.frames import FrameCodec
    from bus.transports.can_transport import CanTransport
    from bus.transports.transport import TransportConfig
    from bus.wire import messages as m

    keys = m.KeySpace()
    codec = FrameCodec(False)
    node = CanTransport(TransportConfig(backend="can", can_link="can:socketcan:vcan0"))
    raw = can.Bus(interface="socketcan", channel="vcan0", receive_own_messages=False)
    got = []
    try:
        node.subscribe(keys.command(2), lambda key, payload: got.append(m.decode(payload)))
        for j in range(6):  # six commands, one of them this node's
            for frame in codec.frames(m.encode_command(j, 7, 0, 0, 1, 0.25, 0)):
                raw.send(can.Message(arbitration_id=frame.frame_id, data=frame.data, is_extended_id=False))
        raw.send(can.Message(arbitration_id=0x7F0, data=b"\x00" * 8, is_extended_id=False))  # unknown id
        raw.send(can.Message(arbitration_id=codec.command[2].frame_id, data=b"\x01", is_extended_id=False))
        end = time.monotonic() + 30
        while time.monotonic() < end and node.counters.wrong_length == 0:
            time.sleep(0.01)
        assert [(msg.header.joint, msg.header.k) for msg in got] == [(2, 7)]
        # the kernel passed this node's id only: its good frame and its short one, nothing else
        assert node.counters.frames == 2 and node.counters.wrong_length == 1
        assert node.counters.unknown_id == 0
    finally:
        raw.shutdown()
        node.close()


@pytest.mark.timeout(1200)
def test_vcan_lane_reproduces_the_quantized_reference(vcan, tmp_path):
    """The CAN lane (tests/can_lane.py) over SocketCAN, fieldbus on vcan0 and wiring on vcan1:
    CT3 and IJC3 on V1 ≡ the quantized reference with the same fallbacks (≤ 1e-9 rad),
    one message per joint, tick and hop, no bad frame, every DBC signal non-zero at least once."""
    # software emulation is ~50× slower: an interpreter takes ~1 min to import the roles'
    # libraries, so the nine are forked from this one once it has (prefork); ticks are slow too
    slow_host = {"lockstep_timeout": 600.0, "timeout_scale": 30.0, "heartbeat_period": 0.5}
    out = Path(os.environ.get("DDARM_VCAN_OUT", tmp_path))  # in the VM: a folder the host can watch
    handed_in = os.environ.get("DDARM_VCAN_REFERENCE")
    refs = can_lane.load_references(Path(handed_in)) if handed_in else None
    run_dir, summary = can_lane.run(VCAN_LINKS, out, prefork=True, **slow_host)
    can_lane.check(run_dir, summary, refs)
    assert not ddarm_processes_with(str(run_dir))
