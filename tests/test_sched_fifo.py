"""The knob sched_fifo: a realtime run's processes run SCHED_FIFO at one priority (root), a
lockstep run's never; its flag and its check; what a process says when it may not."""

import os
import subprocess
import sys

import pytest

from bus.model.config import DEFAULT_SCHED_FIFO, ConfigError, RealtimeKnobs
from deploy import roles
from deploy.cli import build_parser, runtime_from_args

ROOT = os.geteuid() == 0


def _policy_after(knobs: RealtimeKnobs, clock: str) -> tuple[dict[str, str], int, int]:
    """apply_knobs in a child process (its policy must not leak into the test runner): what it
    said, the child's policy and priority afterwards."""
    code = (
        "import os, sys; from bus.model.config import RealtimeKnobs; from deploy.roles import apply_knobs; "
        f"said = apply_knobs(RealtimeKnobs(sched_fifo={knobs.sched_fifo}, cpu_latency_us=None, "
        "pin_cpus=False), "
        f"'joint1', {clock!r}); "
        "print(repr(said), os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=30, check=True
    ).stdout.rsplit(maxsplit=2)
    return eval(out[0]), int(out[1]), int(out[2])  # noqa: S307 (our own child's repr)


@pytest.mark.skipif(not ROOT, reason="SCHED_FIFO needs root (CI runs as root)")
def test_realtime_runs_fifo_at_the_default_priority_and_lockstep_never():
    said, policy, priority = _policy_after(RealtimeKnobs(), "realtime")
    assert (policy, priority) == (os.SCHED_FIFO, DEFAULT_SCHED_FIFO)
    assert said == {"sched_fifo": str(DEFAULT_SCHED_FIFO)}
    said, policy, _ = _policy_after(RealtimeKnobs(), "lockstep")
    assert policy == os.SCHED_OTHER and "sched_fifo" not in said
    said, policy, _ = _policy_after(RealtimeKnobs(sched_fifo=0), "realtime")
    assert policy == os.SCHED_OTHER and "sched_fifo" not in said


def test_without_the_right_it_says_so_and_goes_on(monkeypatch):
    def refused(pid, policy, param):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refused)
    said = roles.apply_knobs(RealtimeKnobs(cpu_latency_us=None, pin_cpus=False), "plant", "realtime")
    assert said["sched_fifo"].startswith("not applied: ")


@pytest.mark.parametrize(
    ("flag", "expected"), [([], DEFAULT_SCHED_FIFO), (["--sched-fifo", "0"], 0), (["--sched-fifo", "30"], 30)]
)
def test_the_flag_sets_the_knob(flag, expected):
    args = build_parser().parse_args(["run", "--clock", "realtime", *flag])
    assert runtime_from_args(args).knobs.sched_fifo == expected


def test_a_priority_out_of_range_is_refused():
    with pytest.raises(ConfigError, match="sched_fifo"):
        RealtimeKnobs(sched_fifo=100)
    with pytest.raises(ConfigError, match="sched_fifo"):
        RealtimeKnobs(sched_fifo=-1)
