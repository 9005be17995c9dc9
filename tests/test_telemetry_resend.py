"""A role node keeps the telemetry it sent for the run and puts it again when the supervisor
asks (CONTROL resend_telemetry, addressed to it): a file lost in flight is not lost."""

from bus import messages as m
from bus.config import RuntimeConfig, SimConfig
from bus.inproc import InProcTransport
from bus.node import Recorder, RoleNode
from bus.transport import TransportConfig


def test_a_role_node_resends_the_files_it_is_asked_for_and_only_this_runs():
    with InProcTransport(TransportConfig(backend="inproc", hub="test-telemetry-resend")) as transport:
        got = []
        transport.subscribe("ddarm/telemetry/joint3", lambda key, payload: got.append(m.decode(payload)))
        node = RoleNode("joint3", transport, SimConfig(), RuntimeConfig())
        rec = Recorder(4, {"q": ()})
        node.send_telemetry("00-CT3", "joint3.npz", rec)
        node.send_telemetry("01-IJC3", "joint3.npz", rec)  # the next run: the first one is dropped
        assert [t.label for t in got] == ["00-CT3", "01-IJC3"]

        def control(**body):
            payload = m.encode_json(m.MessageType.CONTROL, {"command": "resend_telemetry", **body}, 0)
            node.handle("ddarm/control", payload, 0)

        control(nodes=["joint3"], label="01-IJC3", files=["joint3.npz", "other.npz"])
        assert [t.label for t in got] == ["00-CT3", "01-IJC3", "01-IJC3"]
        assert got[2].data == got[1].data
        control(nodes=["joint3"], label="00-CT3", files=["joint3.npz"])  # not kept any more
        control(nodes=["joint5"], label="01-IJC3", files=["joint3.npz"])  # another node's request
        control(label="01-IJC3", files=["joint3.npz"])  # not addressed: ignored
        assert len(got) == 3
