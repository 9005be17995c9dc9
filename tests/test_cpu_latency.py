"""The knob cpu_latency_us: the PM QoS request every process of a run holds
(/dev/cpu_dma_latency), its flag, its config check, and what a process says when it cannot."""

import os
import struct
import subprocess
import sys

import pytest

from bus.model.config import ConfigError, RealtimeKnobs
from deploy import roles
from deploy.cli import build_parser, runtime_from_args

DEVICE = roles.CPU_LATENCY_DEVICE


def test_the_default_holds_zero_in_every_node_and_off_holds_nothing(monkeypatch):
    """Whatever the clock (lockstep: SCHED_FIFO is never asked for, tests/test_sched_fifo.py)."""
    held = []
    monkeypatch.setattr(roles, "hold_cpu_latency", lambda us: held.append(us) or f"{us} us")
    assert roles.apply_knobs(RealtimeKnobs(), "joint1", "lockstep") == {"cpu_latency": "0 us"}
    assert roles.apply_knobs(RealtimeKnobs(), "supervisor", "lockstep") == {"cpu_latency": "0 us"}
    unpinned = RealtimeKnobs(cpu_latency_us=None, sched_fifo=0, pin_cpus=False)
    assert roles.apply_knobs(unpinned, "plant", "realtime") == {}
    assert held == [0, 0]


@pytest.mark.parametrize(("flag", "expected"), [("off", None), ("0", 0), ("25", 25)])
def test_the_flag_sets_the_knob(flag, expected):
    args = build_parser().parse_args(["run", "--clock", "realtime", "--cpu-latency-us", flag])
    assert runtime_from_args(args).knobs.cpu_latency_us == expected


def test_a_bad_flag_or_value_is_refused():
    with pytest.raises(SystemExit):
        build_parser().parse_args(["run", "--cpu-latency-us", "-3"])
    with pytest.raises(ConfigError, match="cpu_latency_us"):
        RealtimeKnobs(cpu_latency_us=-1)


def test_without_the_device_it_says_so_and_goes_on(tmp_path):
    assert roles.hold_cpu_latency(0, str(tmp_path / "no-such-device")).startswith("not applied: ")


@pytest.mark.skipif(not os.access(DEVICE, os.W_OK), reason=f"{DEVICE} not writable here (root only)")
def test_the_request_stands_while_the_process_lives_and_goes_with_it():
    """A child holds 7 µs: the kernel's limit (read back from the device) is at most 7 while it
    lives; the request ends with the process (no holder left behind)."""
    code = (
        "import sys; from deploy.roles import hold_cpu_latency; print(hold_cpu_latency(7), flush=True); "
        "sys.stdin.readline()"
    )
    child = subprocess.Popen(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert child.stdout is not None and child.stdout.readline().strip() == "7 us"
        with open(DEVICE, "rb") as f:
            assert struct.unpack("i", f.read(4))[0] <= 7
    finally:
        child.communicate("\n", timeout=10)
    assert child.returncode == 0
    with open(DEVICE, "rb") as f:  # its 7 µs went with it (another holder's limit may stand)
        assert struct.unpack("i", f.read(4))[0] != 7
