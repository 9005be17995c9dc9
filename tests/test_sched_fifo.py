"""The knob sched_fifo: a realtime run's tick nodes run SCHED_FIFO at one priority (root), every
thread, while ACTIVE only (their start and their telemetry at the normal scheduler); the
supervisor and a lockstep run's never; its flag and its check; what a process says when it may not."""

import os
import subprocess
import sys

import pytest

from bench.joint_tick import active_joint
from bus.model.config import DEFAULT_SCHED_FIFO, ConfigError, RealtimeKnobs, RuntimeConfig
from bus.node import set_fifo
from deploy.cli import build_parser, runtime_from_args

ROOT = os.geteuid() == 0


def _said(knobs: RealtimeKnobs, node: str, clock: str) -> dict[str, str]:
    """What apply_knobs says for `node` (in a child process: nothing it applies may leak into the
    test runner), and the child's policy afterwards (SCHED_FIFO is not applied at start)."""
    code = (
        "import os; from bus.model.config import RealtimeKnobs; from deploy.roles import apply_knobs; "
        f"said = apply_knobs(RealtimeKnobs(sched_fifo={knobs.sched_fifo}, cpu_latency_us=None, "
        f"pin_cpus=False), {node!r}, {clock!r}); print(repr(said), os.sched_getscheduler(0))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30, check=True)
    said, policy = out.stdout.rsplit(maxsplit=1)
    assert int(policy) == os.SCHED_OTHER  # at start, the normal scheduler whatever the knob
    return eval(said)  # noqa: S307 (our own child's repr)


def test_the_tick_nodes_say_fifo_while_active_in_realtime_only_and_the_supervisor_never():
    assert _said(RealtimeKnobs(), "joint1", "realtime") == {
        "sched_fifo": f"{DEFAULT_SCHED_FIFO} while active"
    }
    assert "sched_fifo" not in _said(RealtimeKnobs(), "joint1", "lockstep")
    assert "sched_fifo" not in _said(RealtimeKnobs(sched_fifo=0), "plant", "realtime")
    assert "sched_fifo" not in _said(RealtimeKnobs(), "supervisor", "realtime")


#: a child process: a realtime joint on an inproc bus, with a thread started before activate;
#: its threads' policies before activate, while active, after deactivate
ACTIVE_POLICIES = """
import os, threading
from bench.joint_tick import active_joint
from bus.model.config import RealtimeKnobs, RuntimeConfig
from bus.wire import messages as m
def policies():
    return sorted({os.sched_getscheduler(int(t)) for t in os.listdir("/proc/self/task")})
stop = threading.Event()
threading.Thread(target=stop.wait, daemon=True).start()  # a thread started before activate
from joint_controllers.node import JointNode
JointNode.fifo_priority = %d  # as deploy.roles sets it on a realtime role (this process only)
runtime = RuntimeConfig(clock="realtime", knobs=RealtimeKnobs(cpu_latency_us=None, pin_cpus=False))
before = policies()
node = active_joint(0.002, 10, runtime, hub="test-sched-fifo")
active = policies()
prio = os.sched_getparam(0).sched_priority
node.handle("c", m.encode_json(m.MessageType.CONTROL, {"command": "deactivate"}, 0), 0)
print(before, active, prio, policies(), repr(node.fifo_said))
stop.set(); node.close()
"""


def _policies(priority: int) -> str:
    out = subprocess.run(
        [sys.executable, "-c", ACTIVE_POLICIES % priority],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    return out.stdout.strip()


@pytest.mark.skipif(not ROOT, reason="SCHED_FIFO needs root (CI runs as root)")
def test_a_realtime_node_runs_every_thread_fifo_while_active_and_the_normal_scheduler_otherwise():
    other, fifo = os.SCHED_OTHER, os.SCHED_FIFO
    assert _policies(DEFAULT_SCHED_FIFO) == f"[{other}] [{fifo}] {DEFAULT_SCHED_FIFO} [{other}] 'SCHED_OTHER'"
    assert _policies(0) == f"[{other}] [{other}] 0 [{other}] ''"  # the knob off: never


def test_a_node_built_in_another_process_never_changes_its_scheduling():
    """A test or a bench that activates a realtime node in process keeps its own policy (only the
    role's process shell, deploy.roles, gives a node its fifo_priority)."""
    node = active_joint(0.002, 10, RuntimeConfig(clock="realtime"), hub="test-sched-fifo-in-process")
    assert node.fifo_priority == 0 and node.fifo_said == ""
    assert os.sched_getscheduler(0) == os.SCHED_OTHER
    node.close()


def test_without_the_right_it_says_so_and_goes_on(monkeypatch):
    def refused(pid, policy, param):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refused)
    assert set_fifo(DEFAULT_SCHED_FIFO).startswith("not applied: ")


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
