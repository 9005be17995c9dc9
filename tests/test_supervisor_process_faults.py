"""Process faults on their own (supervisor.process_faults): a fault fires at its plant tick,
a SIGSTOP with `for` is followed by its SIGCONT, an unknown pid is noted, not raised."""

import subprocess
import time

from supervisor.process_faults import ProcessFaults


def state_of(pid: int) -> str:
    return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]


def test_faults_fire_at_their_tick_for_their_scheme_and_stopped_processes_resume():
    sleeper = subprocess.Popen(["sleep", "30"])
    try:
        faults = ProcessFaults()
        plan = [
            {"node": "joint2", "action": "stop", "at": 0.5, "for": 0.05},
            {"node": "joint5", "action": "kill", "at": 0.1, "scheme": "IJC"},  # another scheme's
        ]
        faults.arm(plan, "CT3")
        assert [f["node"] for f in faults.pending] == ["joint2"]
        faults.inject(tick=100, period=0.002, pid_of=lambda node: sleeper.pid)  # 0.2 s: not yet
        assert faults.done == [] and faults.pending
        faults.inject(tick=250, period=0.002, pid_of=lambda node: sleeper.pid)
        assert faults.pending == [] and faults.done[0]["pid"] == sleeper.pid and faults.done[0]["tick"] == 250
        time.sleep(0.05)
        assert state_of(sleeper.pid) == "T"
        time.sleep(0.05)  # its `for` has passed: the next call sends the SIGCONT
        faults.inject(tick=275, period=0.002, pid_of=lambda node: sleeper.pid)
        time.sleep(0.05)
        assert state_of(sleeper.pid) in ("S", "R")
        faults.resume_stopped()  # (every stopped process again: harmless for a running one)
        assert state_of(sleeper.pid) in ("S", "R")
    finally:
        sleeper.kill()
        sleeper.wait(timeout=10)


def test_a_fault_for_a_node_without_a_pid_is_noted_and_a_kill_is_left_to_the_watchdog():
    faults = ProcessFaults()
    faults.arm([{"node": "plant", "action": "kill", "at": 0.0}], "CT3")
    faults.inject(tick=0, period=0.002, pid_of=lambda node: 0)
    assert faults.done[0]["error"] == "no such process" and faults.killed == set()
