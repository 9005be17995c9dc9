"""A role node keeps the telemetry it sent for the run and puts it again when the supervisor
asks (CONTROL resend_telemetry, addressed to it): a file lost in flight is not lost."""

from bus.model.config import RuntimeConfig, SimConfig
from bus.node import Recorder, RoleNode
from bus.transports.inproc import InProcTransport
from bus.transports.transport import TransportConfig
from bus.wire import messages as m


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


def test_the_supervisor_asks_again_for_a_file_not_in_after_the_ack_and_gets_it(tmp_path, monkeypatch):
    """A node acks deactivate listing joint3.npz, whose first put was lost: TELEMETRY_REASK_S
    after the ack the supervisor asks joint3 (only) again, and collect_telemetry returns once the
    resent file is in; a file that never comes ends in StepTimeout naming it."""
    import numpy as np
    import pytest

    from supervisor import collection
    from supervisor.node import StepTimeout, SupervisorNode

    monkeypatch.setattr(collection, "TELEMETRY_REASK_S", 0.3)
    with InProcTransport(TransportConfig(backend="inproc", hub="test-telemetry-reask")) as transport:
        sup = SupervisorNode(transport, SimConfig(), RuntimeConfig(), tmp_path)
        sup.idle_heartbeat_timeout = 60.0  # this joint3 is a stand-in that sends no heartbeats
        status = transport.publisher("ddarm/status/joint3", reliable=True)
        telemetry = transport.publisher("ddarm/telemetry/joint3", reliable=True)
        rec = Recorder(4, {"q": ()})
        rec["q"][:] = np.arange(4.0)
        file = m.encode_telemetry("joint3", "00-CT3", "joint3.npz", rec.npz_bytes(), 0)
        asked = []

        def on_control(key, payload):
            body = m.decode(payload).control.to_json()
            if body.get("command") == "resend_telemetry":
                asked.append(body)
                telemetry.put(file)  # the resend gets through

        transport.subscribe("ddarm/control", on_control)
        ack = {
            "node": "joint3",
            "state": "inactive",
            "ack": "deactivate",
            "run": 0,
            "telemetry": ["joint3.npz"],
        }
        status.put(m.encode_json(m.MessageType.STATUS, ack, 0))  # its first put was lost
        sup.collect_telemetry(["joint3"], 0, "00-CT3", 10.0, "joint3's telemetry")
        assert [a["nodes"] for a in asked] == [["joint3"]] and asked[0]["files"] == ["joint3.npz"]
        assert (tmp_path / "00-CT3" / "joint3.npz").exists()

        second_ack = {**ack, "run": 1, "telemetry": ["joint3.npz"]}
        asked.clear()
        monkeypatch.setattr(telemetry, "put", lambda payload: None)  # now every put is lost
        status.put(m.encode_json(m.MessageType.STATUS, second_ack, 0))
        with pytest.raises(StepTimeout, match="missing: joint3's joint3.npz"):
            sup.collect_telemetry(["joint3"], 1, "01-CT3", 2.0, "joint3's telemetry")
        assert len(asked) >= 2  # asked every TELEMETRY_REASK_S until the time-out
        sup.close()


def test_a_status_or_telemetry_naming_another_node_than_its_key_is_dropped_and_counted(tmp_path):
    """joint1 speaking for joint5 (a STATUS on status/joint1 saying node joint5, a file of joint5
    on telemetry/joint1): the supervisor drops both and counts them; its own key's pass."""
    import numpy as np

    from supervisor.node import SupervisorNode

    with InProcTransport(TransportConfig(backend="inproc", hub="test-misattributed")) as transport:
        sup = SupervisorNode(transport, SimConfig(), RuntimeConfig(), tmp_path)
        sup.idle_heartbeat_timeout = 60.0
        as_joint1 = transport.publisher("ddarm/status/joint1", reliable=True)
        files_joint1 = transport.publisher("ddarm/telemetry/joint1", reliable=True)
        rec = Recorder(4, {"q": ()})
        rec["q"][:] = np.arange(4.0)
        as_joint1.put(m.encode_json(m.MessageType.STATUS, {"node": "joint5", "state": "error"}, 0))
        files_joint1.put(m.encode_telemetry("joint5", "00-CT3", "joint5.npz", rec.npz_bytes(), 0))
        as_joint1.put(m.encode_json(m.MessageType.STATUS, {"node": "joint1", "state": "inactive"}, 0))
        sup.pump(lambda: "joint1" in sup.status, 5.0, "joint1's own status")
        assert "joint5" not in sup.status and sup.counters["misattributed"] == 2
        assert not (tmp_path / "00-CT3" / "joint5.npz").exists()
        sup.close()
