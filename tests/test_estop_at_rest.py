"""An operator e-stop that comes while the arm is not active (configuring, between schemes) is
honoured, not a run failure: no scheme starts after it, the plant is never activated, and the
stop is recorded with the phase it came in."""

import time

import pytest

from bus.model.config import RuntimeConfig, Scheme, SimConfig
from bus.transports.inproc import InProcTransport
from bus.transports.transport import TransportConfig
from bus.wire import messages as m
from supervisor.node import SafetyStop, SupervisorNode
from supervisor.trajectory import load_trajectory


def test_an_estop_while_the_arm_is_at_rest_stops_the_next_scheme_before_it_moves(tmp_path):
    with InProcTransport(TransportConfig(backend="inproc", hub="test-estop-at-rest")) as transport:
        commands = []
        transport.subscribe(
            "ddarm/control", lambda key, payload: commands.append(m.decode(payload).control.to_json())
        )
        node = SupervisorNode(transport, SimConfig(), RuntimeConfig(), tmp_path)
        estop = transport.publisher("ddarm/estop", reliable=True)
        estop.put(m.encode_json(m.MessageType.CONTROL, {"command": "estop", "reason": "test"}, 0))
        # not watching (no scheme active): noted, not raised as a failure of the run
        node.pump(lambda: node.estop_request is not None, 2.0, "the e-stop to arrive")
        assert node.estop_request is not None and node.estop_request.kind == "estop"
        with pytest.raises(SafetyStop) as stopped:
            node.run_scheme(load_trajectory("V1"), Scheme.parse("CT3"), 0)
        assert "operator e-stop: test" in str(stopped.value)
        record = node.stop_record
        assert record is not None and record["phase"] == "before configure" and record["label"] == "00-CT3"
        assert record["plant"]["note"].startswith("never activated")
        time.sleep(0.05)
        assert not [c for c in commands if c.get("command") in ("configure", "activate")], commands
        node.close()
