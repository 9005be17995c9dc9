"""The knob yield_after_send: in realtime a joint yields its CPU (sched_yield) right after its
state and its command go out, before its records (which wait until the command is out);
lockstep, or the knob off, never yields."""

import math
import os

import pytest

from bench.joint_tick import active_joint
from bus.model.config import RealtimeKnobs, RuntimeConfig
from bus.wire import messages as m
from deploy.cli import build_parser, runtime_from_args
from joint_controllers.node import JointNode

PERIOD = 0.002


def _active_joint(runtime: RuntimeConfig, hub: str) -> JointNode:
    """Joint 1, active for CT3 on a hold at 0 rad for 10 rows (bench/joint_tick.py's)."""
    return active_joint(PERIOD, 10, runtime, hub)


@pytest.mark.parametrize(
    ("runtime", "yields"),
    [
        (RuntimeConfig(clock="realtime"), True),
        (RuntimeConfig(clock="lockstep"), False),
        (RuntimeConfig(clock="realtime", knobs=RealtimeKnobs(yield_after_send=False)), False),
    ],
)
def test_only_a_realtime_node_with_the_knob_yields(runtime, yields):
    node = _active_joint(runtime, f"yield-{runtime.clock}-{runtime.knobs.yield_after_send}")
    try:
        assert (node.yield_cpu is os.sched_yield) is yields
        node.yield_cpu()  # (either way it returns at once)
    finally:
        node.close()


def test_a_joint_yields_after_each_send_and_before_its_records():
    node = _active_joint(RuntimeConfig(clock="realtime"), "yield-order")
    sent: list[str] = []
    for key in (node.keys.joint_state(0), node.keys.command(0)):
        node.transport.subscribe(key, lambda key, payload: sent.append(key.split("/")[-2]))
    seen = []  # at each yield: what was out, and whether the tick's sample and command were recorded
    assert node.rec is not None
    rec = node.rec

    def probe() -> None:
        seen.append((list(sent), int(rec["sample_recv_ns"][0]) > 0, int(rec["command_sent_ns"][0]) > 0))

    node.yield_cpu = probe
    try:
        sample = m.encode_sample(0, 0.0, 0.0, 1, [0] * 6, [1e-4] * 6, [math.nan] * 6)
        node.handle(node.keys.sample, sample, 1_000)
        assert seen == [(["state"], False, False)]  # the state out, the sample not yet recorded
        node.handle(node.keys.torque, m.encode_torque(0, 0.0, 0.0, 2, [0.1] * 6, 0), 2_000)
        assert seen[1] == (["state", "command"], False, False)  # the command out, nothing recorded yet
        assert len(seen) == 2 and int(rec["command_sent_ns"][0]) > 0  # and both recorded after
        assert int(rec["sample_recv_ns"][0]) == 1_000 and int(rec["torque_recv_ns"][0]) == 2_000
    finally:
        node.close()


def test_the_flag_turns_it_off():
    parse = build_parser().parse_args
    assert runtime_from_args(parse(["run", "--clock", "realtime"])).knobs.yield_after_send is True
    off = runtime_from_args(parse(["run", "--clock", "realtime", "--no-yield-after-send"]))
    assert off.knobs.yield_after_send is False
