"""The knob pin_cpus: in realtime each node runs on one CPU, the nodes spread over the CPUs in
PIN_ORDER (the supervisor beside the dynamics server); cpu_affinity wins; lockstep never pins; the flag
and the run-config file turn it off."""

import os
import subprocess
import sys

import pytest

from bus.model.config import PIN_ORDER, RealtimeKnobs, pinned_cpu
from deploy.cli import build_parser, runtime_from_args
from deploy.run_config import RunConfig

NODES = ("supervisor", *PIN_ORDER)


def test_on_two_cpus_each_fan_out_splits_evenly_and_the_supervisor_is_off_the_plants_cpu():
    on = {node: pinned_cpu(node, {0, 1}) for node in NODES}
    assert on == {
        "supervisor": 1,
        "plant": 0,
        "dynamics": 1,
        "joint1": 0,
        "joint2": 1,
        "joint3": 0,
        "joint4": 1,
        "joint5": 0,
        "joint6": 1,
    }
    joints = [on[f"joint{j}"] for j in range(1, 7)]
    assert joints.count(0) == joints.count(1) == 3  # six samples, six torques: three per CPU


def test_the_cpus_a_process_may_use_are_counted_in_order_and_one_cpu_pins_nothing():
    assert {node: pinned_cpu(node, {3, 7}) for node in ("plant", "dynamics", "joint1")} == {
        "plant": 3,
        "dynamics": 7,
        "joint1": 3,
    }
    assert [pinned_cpu(node, {0, 1, 2}) for node in PIN_ORDER] == [0, 1, 2, 0, 1, 2, 0, 1]
    assert pinned_cpu("plant", {5}) is None
    assert pinned_cpu("launcher", {0, 1}) is None  # not a node of the run


def test_cpu_affinity_wins_and_lockstep_or_the_knob_off_pins_nothing():
    knobs = RealtimeKnobs(cpu_affinity={"joints": [1], "plant": [0, 1]})
    assert knobs.cpus_for("joint1", "realtime", {0, 1}) == [1]
    assert knobs.cpus_for("plant", "realtime", {0, 1}) == [0, 1]
    assert knobs.cpus_for("dynamics", "realtime", {0, 1}) == [1]  # not named: pinned
    assert RealtimeKnobs().cpus_for("dynamics", "lockstep", {0, 1}) is None
    assert RealtimeKnobs(pin_cpus=False).cpus_for("dynamics", "realtime", {0, 1}) is None


def _affinity_after(node: str, clock: str, pin: bool) -> tuple[dict[str, str], set[int]]:
    """apply_knobs in a child process (its affinity must not leak into the test runner): what
    it said, and the CPUs the child may use afterwards."""
    code = (
        "import os; from bus.model.config import RealtimeKnobs; from deploy.roles import apply_knobs; "
        f"said = apply_knobs(RealtimeKnobs(cpu_latency_us=None, sched_fifo=0, pin_cpus={pin}), "
        f"{node!r}, {clock!r}); print(repr(said)); print(repr(os.sched_getaffinity(0)))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=30, check=True
    ).stdout.splitlines()
    return eval(out[0]), eval(out[1])  # noqa: S307 (our own child's repr)


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason="pinning spreads over two CPUs or more")
def test_a_realtime_process_is_pinned_where_the_layout_says_and_a_lockstep_one_is_not():
    mine = os.sched_getaffinity(0)
    for node in ("plant", "dynamics", "joint2"):
        said, cpus = _affinity_after(node, "realtime", True)
        assert cpus == {pinned_cpu(node, mine)}
        assert said == {"cpus": str(pinned_cpu(node, mine))}
    assert _affinity_after("dynamics", "lockstep", True) == ({}, mine)
    assert _affinity_after("dynamics", "realtime", False) == ({}, mine)


def test_the_flag_and_the_file_turn_it_off(tmp_path):
    parse = build_parser().parse_args
    assert runtime_from_args(parse(["run", "--clock", "realtime"])).knobs.pin_cpus is True
    assert runtime_from_args(parse(["run", "--clock", "realtime", "--no-pin-cpus"])).knobs.pin_cpus is False
    config = tmp_path / "run.toml"
    config.write_text("[runtime]\nclock = 'realtime'\n[runtime.knobs]\npin_cpus = false\n")
    assert RunConfig.from_toml(config).runtime.knobs.pin_cpus is False
