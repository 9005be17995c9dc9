"""A role killed (SIGKILL) while the run starts or while the arm is active: the run notices at
once (the launcher tells the supervisor), stops the arm safely if it is active (when the plant
itself dies there is nothing left to command, and the summary says so), ends within 10 s
naming the role, and leaves no process behind. Lockstep for both phases, realtime for the
active one. Realtime at REALTIME_PERIOD (5 ms): what is tested — who notices the death, the safe
stop, the end, nothing left — does not depend on the period, and 5 ms keeps this VM's realtime
run out of its warm start's limit even on its slowest hours (at 2 ms a host that stalls misses
the warm start's 50 on-time ticks in a row for 2 s, and the run stops before the kill). And the
run's own stops are loosened there so that it reaches the kill (REALTIME_LOOSE: a 1 s heartbeat
timeout, 1000 misses in a row): on such an hour a 150 ms stall of a joint's host stopped the run
in its warm start; the death itself is the launcher's word in every case, as in lockstep (the
watchdogs' own tests: tests/test_supervisor_watchdog.py, tests/test_safety.py).

`python tests/test_deaths.py` prints the table of docs/runtime.md (kill → safe-stop decision → end).
"""

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from processes import ddarm_processes_with
from test_safety import StderrLines

ROLES = ("plant", "dynamics", "joint3", "supervisor")
REALTIME_PERIOD = "5ms"
REALTIME_LOOSE = ["--heartbeat-timeout", "1s", "--max-misses", "1000"]
CASES = [(role, "starting", "lockstep") for role in ROLES]
CASES += [(role, "configuring", "lockstep") for role in ("plant", "joint3")]
CASES += [(role, "active", clock) for clock in ("lockstep", "realtime") for role in ROLES]
CASES += [(role, "after the arm", "lockstep") for role in ("plant", "joint3")]


def recorded_pid(out: Path, role: str) -> tuple[Path, int] | None:
    for pids in out.glob("*/pids.json"):
        try:
            procs = json.loads(pids.read_text())["processes"]
        except (OSError, ValueError, KeyError):
            continue
        if role in procs:
            return pids.parent, int(procs[role]["pid"])
    return None


def kill_and_measure(role: str, phase: str, clock: str, out: Path) -> dict:
    """Start `ddarm run` (CT3 on T1), SIGKILL `role` in `phase`, and measure."""
    cmd = [sys.executable, "-m", "deploy.cli", "run", "--trajectory", "T1", "--scheme", "CT3"]
    cmd += ["--clock", clock, "--no-figures", "--out", str(out)]
    if clock == "realtime":
        cmd += ["--period", REALTIME_PERIOD, *REALTIME_LOOSE]
    else:  # tick links on zenoh (~3.5 ms a tick): over this host's queues (the default, ~0.75 ms)
        cmd += ["--fieldbus", "zenoh", "--wiring", "zenoh"]  # T1 can end before a kill at tick 100
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stderr = StderrLines(proc)
    try:
        end = time.monotonic() + 120
        found = None
        while found is None and time.monotonic() < end:
            found = recorded_pid(out, role)
            time.sleep(0.05)
        assert found is not None, "the role never started"
        run_dir, pid = found
        if phase == "starting":
            time.sleep(1.0)  # the roles are still starting
        elif phase == "configuring":
            stderr.wait_for_line("CT3: configuring", 120)  # configure, segments, activate
        elif phase == "active":
            stderr.wait_for_tick("CT3", 100, 120)
        else:  # the plant has finished: deactivate and telemetry (or just after)
            stderr.wait_for_tick("CT3", 1876, 120)
        subprocess.run(["kill", "-9", str(pid)], timeout=10, check=False)
        killed = time.monotonic()
        proc.stdout.read()
        proc.wait(timeout=120)
        ended = time.monotonic() - killed
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
    err = stderr.text()
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else {}
    stop = summary.get("safe_stop", {})
    time.sleep(0.2)
    return {
        "role": role,
        "phase": phase,
        "clock": clock,
        "exit": proc.returncode,
        "stop_kind": stop.get("kind"),
        "kill_to_decision_ms": stop.get("death_to_decision_ms", stop.get("silence_ms")),
        "stopped_by": stop.get("node"),
        "kill_to_end_s": round(ended, 2),
        "left": ddarm_processes_with(str(run_dir)),
        "stderr": err,
        "summary": summary,
    }


@pytest.mark.timeout(300)
@pytest.mark.parametrize("role, phase, clock", CASES, ids=[f"{r}-{p}-{c}" for r, p, c in CASES])
def test_a_killed_role_ends_the_run_promptly_and_safely(tmp_path, role, phase, clock):
    r = kill_and_measure(role, phase, clock, tmp_path)
    assert not r["left"], r["left"]
    assert r["kill_to_end_s"] < 10.0, r
    if role == "supervisor":  # the launcher sees it die and stops the rest
        assert r["exit"] == 1 and "supervisor was killed by SIGKILL" in r["stderr"], r["stderr"][-2000:]
        return
    if phase in ("configuring", "after the arm") and r["exit"] == 0:  # it ended before the kill landed
        return
    if r["exit"] == 1:  # the arm was not active (the phase is raced: configure takes ~0.1 s)
        assert phase != "active" or "while waiting" in r["stderr"], r["stderr"][-2000:]
        assert role in r["stderr"] and "while waiting for" in r["stderr"], r["stderr"][-2000:]
        return
    assert phase != "starting" and r["exit"] == 4, r["stderr"][-2000:]  # the arm was active: a safe stop
    stop = r["summary"]["safe_stop"]
    named = stop["node"] == role or any(d.get("node") == role for d in stop.get("during_stop", []))
    assert named, stop  # the dead role is named, as the stop's cause or noted during it
    if clock == "lockstep":  # the launcher's word (the lockstep watchdog takes 2 s)
        assert r["stop_kind"] == "died" and stop["node"] == role, stop
        assert r["kill_to_decision_ms"] < 1000, stop
    else:  # realtime: whichever comes first: the launcher's word, the 150 ms heartbeat watchdog,
        # or (the dynamics server dead) a joint's 20 missed torques in a row, 100 ms at 5 ms
        assert r["stop_kind"] in ("died", "heartbeat", "fault"), stop
    if role == "plant":
        assert "nothing left to command" in r["summary"]["schemes"][0]["not_scored"]


if __name__ == "__main__":  # the table of docs/runtime.md
    import tempfile

    print("| role killed | phase | clock | exit | detected by | kill → safe-stop decision (ms) ", end="")
    print("| kill → end (s) | processes left |")
    print("| --- | --- | --- | ---: | --- | ---: | ---: | ---: |")
    for role, phase, clock in CASES:
        with tempfile.TemporaryDirectory() as d:
            r = kill_and_measure(role, phase, clock, Path(d))
        decision = r["kill_to_decision_ms"] if r["kill_to_decision_ms"] is not None else "—"
        by = {"died": "the launcher", "heartbeat": "the heartbeat watchdog"}.get(
            r["stop_kind"], "the launcher"
        )
        cells = [role, phase, clock, r["exit"], by, decision, r["kill_to_end_s"], len(r["left"])]
        print("| " + " | ".join(str(c) for c in cells) + " |", flush=True)


@pytest.mark.timeout(60)
def test_a_death_is_told_again_until_the_run_ends_so_a_supervisor_subscribing_late_hears_it():
    """report_death against a hub that subscribes to `died` only 1.5 s after the word first went
    out (a supervisor still starting when a role died, as in a loaded CI run): it still hears the
    death, and the reporter stops once the launcher's watch is over."""
    import queue
    import socket
    import threading

    from bus.transports.transport import TransportConfig, open_transport
    from bus.wire.messages import KeySpace
    from deploy.launch import report_death
    from supervisor.inbox import read_death

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        hub = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    heard: queue.SimpleQueue[bytes] = queue.SimpleQueue()
    ended = threading.Event()
    with open_transport(TransportConfig(backend="zenoh", listen=(hub,))) as supervisor:
        reporter = threading.Thread(
            target=report_death, args=(hub, "joint3", "was killed by SIGKILL", None, 1, ended), daemon=True
        )
        reporter.start()
        time.sleep(1.5)  # the word is out (and lost) before the supervisor subscribes
        supervisor.subscribe(KeySpace().died, lambda key, payload: heard.put(payload))
        death = read_death(heard.get(timeout=10))
        assert (death.node, death.exit) == ("joint3", "was killed by SIGKILL")
        ended.set()
        reporter.join(timeout=5)
        assert not reporter.is_alive()
