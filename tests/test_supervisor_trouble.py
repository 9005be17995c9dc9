"""The supervisor's response to trouble on its own (supervisor.trouble): no transport, no clock."""

import pytest

from supervisor.failures import RunFailed, SafetyStop
from supervisor.trouble import Safety


def test_while_watching_trouble_is_a_safety_stop_with_its_tick_and_detection_time():
    safety = Safety(set())
    safety.watching = True
    with pytest.raises(SafetyStop) as stop:
        safety.trouble("fault", "joint2", "joint2: deadline_misses at tick 7", 41, 123, fault={"tick": 7})
    assert stop.value.kind == "fault" and stop.value.node == "joint2"
    assert stop.value.detail == {"tick": 41, "detected_ns": 123, "fault": {"tick": 7}}


def test_a_silence_makes_its_node_lost_and_at_rest_trouble_fails_the_run():
    lost: set[str] = set()
    safety = Safety(lost)
    with pytest.raises(RunFailed) as failed:
        safety.trouble("heartbeat", "joint4", "joint4 lost", 0, 0)
    assert not isinstance(failed.value, SafetyStop) and lost == {"joint4"}


def test_at_rest_a_fault_is_ignored_and_an_estop_is_held_once():
    safety = Safety(set())
    safety.trouble("fault", "joint1", "the last scheme's", 0, 0)
    safety.trouble("estop", "operator", "operator e-stop: a", 5, 10)
    safety.trouble("estop", "operator", "operator e-stop: b", 6, 11)
    assert safety.estop_request is not None and str(safety.estop_request) == "operator e-stop: a"
    assert safety.estop_ack("r1", 6, 99).action == "held"


def test_while_stopping_trouble_is_noted_once_and_losing_the_plant_fails_the_run():
    safety = Safety(set())
    safety.watching, safety.stopping = True, True
    assert safety.estop_ack(None, 0, 0).action == "held" and safety.estop_ack(None, 0, 0).stopping_already
    safety.trouble("fault", "joint3", "joint3: tracking_error", 1, 1)
    safety.trouble("fault", "joint3", "joint3: tracking_error", 2, 2)
    assert safety.during_stop == [{"kind": "fault", "node": "joint3", "reason": "joint3: tracking_error"}]
    with pytest.raises(RunFailed, match="the plant was lost during the safe stop"):
        safety.trouble("died", "plant", "plant killed", 3, 3)
    safety.stopping = False
    assert safety.estop_ack(None, 0, 0).action == "safe_stop"
