"""The system's responses to faults, end to end on the nine processes: fallbacks, held commands,
amplifier watchdogs, safe stops (N misses, tracking error, a killed or hung process, e-stop),
and never a torque beyond its limit at the plant. Lockstep where the outcome must be
deterministic; realtime for the heartbeat bound (asserting the reported detection latency)."""

import dataclasses
import json
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from processes import ddarm_processes_with

from bus.model.arm import arm_limits
from bus.model.config import RuntimeConfig, Scheme, SimConfig
from deploy.launch import run_distributed
from supervisor.report import read_mcap

SIM = SimConfig()
TAU_MAX = np.asarray(arm_limits().tau_max)


def run(tmp_path, schemes="CT3", sim=SIM, trajectory="T1", **runtime):
    runtime.setdefault("clock", "lockstep")
    run_dir, summary = run_distributed(
        trajectory,
        [Scheme.parse(s) for s in schemes.split(",")],
        sim,
        RuntimeConfig(**runtime),
        out_base=tmp_path,
        quiet=True,
    )
    assert not ddarm_processes_with(str(run_dir))
    return run_dir, summary


def plant_file(run_dir: Path, label: str = "00-CT3") -> dict:
    with np.load(run_dir / "telemetry" / label / "plant.npz") as f:
        return {k: f[k] for k in f.files}


@pytest.mark.timeout(600)
def test_lost_torques_fall_back_and_the_run_is_the_same_for_the_same_seed(tmp_path):
    # on V1 (601 ticks, every joint moving), not T1 (1876): three runs of what the point needs
    faults = {"fieldbus": {"drop": 0.03}, "wiring": {"drop": 0.01}}
    a_dir, a = run(tmp_path / "a", trajectory="V1", faults=faults, fault_seed=5)
    b_dir, b = run(tmp_path / "b", trajectory="V1", faults=faults, fault_seed=5)
    assert a["outcome"] == b["outcome"] == "completed"
    ea, eb = a["schemes"][0], b["schemes"][0]
    assert ea["deadline_misses"]["joint_fallbacks"] > 20  # lost τ(k) → IJC fallback, counted
    for kind in ("joint_fallbacks", "late_at_plant"):  # (the dynamics budget is wall-clock time)
        assert ea["deadline_misses"][kind] == eb["deadline_misses"][kind]
    qa, qb = (
        read_mcap(a_dir / "timeseries.mcap")["CT3"]["q"],
        read_mcap(b_dir / "timeseries.mcap")["CT3"]["q"],
    )
    assert np.array_equal(qa, qb)  # lockstep + seeded faults: bit for bit
    plant = plant_file(a_dir)
    assert int(np.nansum(plant["lost"])) > 0  # lost commands held (zero-order hold), counted
    assert a["faults"]["injected"]  # what was injected is recorded
    c_dir, _ = run(tmp_path / "c", trajectory="V1", faults=faults, fault_seed=6)
    assert not np.array_equal(qa, read_mcap(c_dir / "timeseries.mcap")["CT3"]["q"])


@pytest.mark.timeout(300)
def test_n_consecutive_deadline_misses_stop_the_arm_safely(tmp_path):
    # 1 ms of fieldbus latency each way: every τ(k), 2 ms after its sample, misses the 0.75 T = 1.5 ms wait
    run_dir, summary = run(tmp_path, faults={"fieldbus": {"delay": 0.001}}, max_consecutive_misses=20)
    assert summary["outcome"] == "safe_stop"
    stop = summary["safe_stop"]
    assert stop["kind"] == "fault" and stop["fault"]["kind"] == "deadline_misses"
    assert stop["fault"]["consecutive"] == 20 and stop["fault"]["tick"] == 19
    plant = stop["plant"]
    assert all(t >= 0 for t in plant["braked_tick"]) and plant["complete_tick"] >= plant["started_tick"]


@pytest.mark.timeout(300)
def test_tracking_error_beyond_its_bound_stops_the_arm(tmp_path):
    _, summary = run(tmp_path, schemes="IJC1", tracking_error_limit=0.01)
    stop = summary["safe_stop"]
    assert summary["outcome"] == "safe_stop" and stop["fault"]["kind"] == "tracking_error"
    assert stop["fault"]["error"] > 0.01


@pytest.mark.timeout(300)
def test_lost_commands_are_held_and_a_silent_axis_brakes_at_the_amplifier_watchdog(tmp_path):
    # bursts of 400 lost commands: the plant holds the last torque for 10 ticks, then brakes
    sim = dataclasses.replace(SIM, safety=dataclasses.replace(SIM.safety, watchdog_ticks=10))
    run_dir, summary = run(tmp_path, sim=sim, faults={"wiring": {"drop": 0.002, "burst": 400}}, fault_seed=1)
    entry = summary["schemes"][0]
    plant = entry["counters"]["plant"]
    assert plant["lost_commands"] >= 10 and plant["watchdog_trips"] >= 1
    status = entry["node_status"]["plant"]
    assert status["braked"] and set(status["watchdog"]) == {str(j) for j in status["braked"]}
    with np.load(run_dir / "telemetry" / "00-CT3" / "plant.npz") as f:
        lost = f["lost"]
    j = status["braked"][0] - 1
    k_trip = status["watchdog"][str(j + 1)]
    assert np.nansum(lost[k_trip - 10 : k_trip, j]) == 10  # M lost in a row, then the brake


@pytest.mark.timeout(300)
def test_killed_joint_controller_mid_run_brakes_and_stops_safely_naming_it(tmp_path):
    kill = [{"action": "kill", "node": "joint3", "at": 1.0}]
    run_dir, summary = run(tmp_path, process_faults=kill)
    assert summary["outcome"] == "safe_stop"
    stop = summary["safe_stop"]
    assert stop["kind"] == "heartbeat" and stop["node"] == "joint3"
    assert stop["tick"] >= 500  # 1 s of run time at 2 ms
    assert [e["node"] for e in summary["process_exits"]] == ["joint3"]
    assert "SIGKILL" in summary["process_exits"][0]["exit"]
    plant = stop["plant"]
    assert len(plant["braked_tick"]) == 6 and all(t >= 0 for t in plant["braked_tick"])
    with np.load(run_dir / "telemetry" / "00-CT3" / "stop.npz") as f:
        q, v = f["q"], f["v"]
    rows = ~np.isnan(q[:, 2])
    assert np.abs(v[rows][-1]).max() < 0.05  # at rest
    done = q[rows]
    assert abs(done[-1, 2] - plant["q_at_brake"][2]) < 1e-3  # gravity-loaded joint 3 held


@pytest.mark.timeout(300)
def test_sigstop_dynamics_server_joints_fall_back_then_safe_stop(tmp_path):
    # at a 10 ms period: CT in realtime at 2 ms overloads this 2-core VM (README, benchmark), and
    # its own misses would stop the arm before the fault does
    sim = dataclasses.replace(SIM, period=0.01)
    hang = [{"action": "stop", "node": "dynamics", "at": 1.0}]
    run_dir, summary = run(
        tmp_path,
        sim=sim,
        clock="realtime",
        process_faults=hang,
        # 50 in a row (0.5 s without τ), and the joints' warm-up: a cold start's misses (CI saw 50
        # in a row at tick 54, joint states 5–25 ms late just after the start, before the hang)
        # do not count toward the row until 50 torques came on time (or 2 s passed); the 1 s
        # heartbeat timeout, likewise
        max_consecutive_misses=50,
        torque_wait=0.005,
        apply_deadline=0.008,
        heartbeat_timeout=1.0,
        # nor the tracking bound: CT3's wrist at a 10 ms period, fed late torques, once drifted
        # 1.1 rad off its path before the hang (the tracking-error test covers that response)
        tracking_error_limit=1e9,
    )
    assert summary["outcome"] == "safe_stop"
    stop = summary["safe_stop"]
    assert stop["process_faults"], ("the arm was stopped before the hang", stop)
    # the joints noticed first (50 misses × 10 ms < the 1 s heartbeat timeout), or the watchdog did
    assert (stop["kind"], stop["node"]) in {("fault", f"joint{j}") for j in range(1, 7)} | {
        ("heartbeat", "dynamics")
    }
    fault = stop["process_faults"][0]
    assert fault["action"] == "stop" and fault["node"] == "dynamics"
    assert stop["tick"] >= fault["tick"]  # the stop came after the hang, not from misses before it
    with np.load(run_dir / "telemetry" / "00-CT3" / "joint1.npz") as f:
        fallback = f["fallback"]
    assert np.nansum(fallback[fault["tick"] :]) >= 1  # the joints fell back meanwhile


@pytest.mark.timeout(300)
def test_heartbeat_loss_detected_within_the_bound_in_realtime(tmp_path):
    # A 300 ms timeout, not the 150 ms default, and a 10 ms period: with nine processes on two
    # cores a healthy peer is now and then descheduled for ~150 ms (CI once saw joint3 declared
    # lost before the killed joint5), and at 2 ms, loaded by IJC3's 3500 messages a second, for
    # 300 ms (the idle dynamics server, once); the bound checked is relative to the configured
    # timeout either way.
    runtime = RuntimeConfig(clock="realtime", heartbeat_timeout=0.3)
    kill = [{"action": "kill", "node": "joint5", "at": 0.5, "scheme": "IJC3"}]
    _, summary = run(
        tmp_path,
        schemes="IJC3",
        sim=dataclasses.replace(SIM, period=0.01),
        clock="realtime",
        process_faults=kill,
        tracking_error_limit=1e9,
        heartbeat_timeout=runtime.heartbeat_timeout,
    )
    stop = summary["safe_stop"]
    assert stop["kind"] == "heartbeat" and stop["node"] == "joint5", (
        stop,
        summary["schemes"][0].get("heartbeats"),
    )
    # the bound: the watchdog timeout − the heartbeat period + a 4 ms check, plus the watchdog's
    # own measured stall, which is reported, not counted against the bound
    heartbeat = runtime.heartbeat()
    allowance = (heartbeat.timeout - heartbeat.period) * 1e3 + 10.0 + stop["watchdog_own_longest_stall_ms"]
    assert stop["detection_latency_ms"] <= allowance, stop
    assert stop["stop_delivery_ms"] >= 0


@pytest.mark.timeout(300)
def test_corrupt_messages_never_put_a_torque_beyond_its_limit_at_the_plant(tmp_path):
    faults = {"fieldbus": {"corrupt": 0.05}, "wiring": {"corrupt": 0.05}}
    run_dir, summary = run(tmp_path, faults=faults, fault_seed=3, max_consecutive_misses=1000)
    plant = plant_file(run_dir)
    tau = plant["tau"][~np.isnan(plant["tau"]).any(axis=1)]
    assert np.all(np.abs(tau) <= TAU_MAX + 1e-12)
    assert summary["outcome"] in ("completed", "safe_stop")


def nine_up(run_dir: Path) -> bool:
    """The launcher has recorded all nine processes (pids.json may be mid-write: not yet)."""
    try:
        return len(json.loads((run_dir / "pids.json").read_text())["processes"]) == 9
    except (OSError, ValueError, KeyError):
        return False


class StderrLines:
    """A process's stderr read on a thread, so a test can wait for a line while it runs."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(proc.stderr,), daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            self.lines.append(line)

    def wait_for_tick(self, scheme: str, tick: int, timeout: float) -> None:
        """Until the launcher's progress says `scheme: tick k/n` with k >= tick: the arm is active."""
        pattern = re.compile(rf"{scheme}: tick (\d+)/")
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any((hit := pattern.search(line)) and int(hit.group(1)) >= tick for line in list(self.lines)):
                return
            time.sleep(0.05)
        raise AssertionError(
            f"no progress to {scheme} tick {tick} in {timeout} s: {''.join(self.lines)[-2000:]}"
        )

    def wait_for_line(self, fragment: str, timeout: float) -> None:
        """Until a line containing `fragment` has come."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(fragment in line for line in list(self.lines)):
                return
            time.sleep(0.02)
        raise AssertionError(f"no line with {fragment!r} in {timeout} s: {''.join(self.lines)[-2000:]}")

    def text(self) -> str:
        self._thread.join(timeout=60)
        return "".join(self.lines)


@pytest.mark.timeout(300)
def test_estop_command_and_ctrl_c_trigger_the_same_safe_stop(tmp_path):
    # the tick links on zenoh (~3.5 ms a lockstep tick here): `ddarm estop` is a new process, and
    # its 1-2 s to start and be heard must fit in the run after tick 100; over this host's
    # queues (the default, ~0.75 ms a tick) T1 is over ~1.4 s after it
    cmd = [sys.executable, "-m", "deploy.cli", "run", "--trajectory", "T1", "--scheme", "CT3"]
    cmd += ["--fieldbus", "zenoh", "--wiring", "zenoh", "--out", str(tmp_path)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stderr = StderrLines(proc)
    try:
        run_dir = None
        end = time.monotonic() + 120
        while time.monotonic() < end and run_dir is None:
            dirs = [d for d in tmp_path.iterdir() if nine_up(d)]
            if dirs:
                run_dir = dirs[0]
            time.sleep(0.1)
        assert run_dir is not None
        stderr.wait_for_tick("CT3", 100, 120)  # the arm is active (of 1876 ticks)
        estop = subprocess.run(
            [sys.executable, "-m", "deploy.cli", "estop", "--run-dir", str(run_dir)],
            capture_output=True,
            text=True,
            timeout=60,
        )
        assert estop.returncode == 0, estop.stderr
        assert "acknowledged by the supervisor" in estop.stdout and "safe stop began" in estop.stdout
        out = proc.stdout.read()
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.terminate()  # the launcher stops and reaps its nine processes
            proc.wait(timeout=60)
    err = stderr.text()
    assert proc.returncode == 4, err
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["outcome"] == "safe_stop" and summary["safe_stop"]["kind"] == "estop"
    assert "SAFE STOP" in out
    assert not ddarm_processes_with(str(run_dir))

    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    stderr = StderrLines(proc)
    try:
        stderr.wait_for_tick("CT3", 100, 120)  # the second run's arm is active, as above
        proc.send_signal(signal.SIGINT)
        proc.stdout.read()
        proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.terminate()  # the launcher stops and reaps its nine processes
            proc.wait(timeout=60)
    err = stderr.text()
    assert proc.returncode == 130, err
    assert "e-stop acknowledged by the supervisor" in err
    latest = max((d for d in tmp_path.iterdir() if d != run_dir), key=lambda d: d.stat().st_mtime)
    summary = json.loads((latest / "summary.json").read_text())
    assert summary["safe_stop"]["kind"] == "estop" and "Ctrl-C" in summary["safe_stop"]["reason"]
    assert not ddarm_processes_with(str(latest))


@pytest.mark.timeout(600)
def test_a_safe_stop_ends_its_scheme_and_the_next_starts_from_rest(tmp_path):
    """A fieldbus delay past the torque wait (1.6 ms > 0.75 T) makes CT3 miss its torques 20 in
    a row (a joint's fault: a safe stop), but not IJC3, which needs no torque from the dynamics
    server: IJC3 still runs, from rest, and completes; the run's outcome says a stop happened;
    nothing is left out; CT3's errors, stopped before t = 0, read "not scored"."""
    from supervisor.report import format_table2

    faults = {"fieldbus": {"delay": 0.0016}}
    _, summary = run(tmp_path, schemes="CT3,IJC3", faults=faults)
    by_scheme = {e["scheme"]: e for e in summary["schemes"]}
    assert by_scheme["CT3"]["outcome"] == "safe_stop" and by_scheme["IJC3"]["outcome"] == "completed"
    assert summary["outcome"] == "safe_stop" and summary["safe_stop"]["scheme"] == "CT3"
    assert "not_run" not in summary
    from supervisor.trajectory import load_trajectory

    assert by_scheme["IJC3"]["ticks"] == SIM.tick_count(load_trajectory("T1").t_end)
    if by_scheme["CT3"]["safe_stop"]["tick"] < SIM.settle_ticks:  # stopped while settling
        assert "not scored" in format_table2(summary["schemes"])


@pytest.mark.timeout(600)
def test_a_lost_node_leaves_the_schemes_after_it_out_saying_why(tmp_path):
    kill = [{"action": "kill", "node": "joint3", "at": 0.2, "scheme": "IJC3"}]
    _, summary = run(tmp_path, schemes="IJC3,CT3", process_faults=kill, heartbeat_timeout=1.0)
    assert summary["safe_stop"]["kind"] == "heartbeat" and summary["safe_stop"]["node"] == "joint3"
    assert [e["scheme"] for e in summary["schemes"]] == ["IJC3"]
    assert summary["not_run"] == [{"scheme": "CT3", "reason": summary["not_run"][0]["reason"]}]
    assert "joint3 lost" in summary["not_run"][0]["reason"]


def test_a_scheme_named_twice_is_refused():
    from bus.model.config import ConfigError
    from deploy.cli import parse_schemes

    with pytest.raises(ConfigError, match="CT3 named twice"):
        parse_schemes("CT3,IJC3,CT3")


@pytest.mark.timeout(300)
def test_roles_whose_supervisor_died_stop_by_themselves(tmp_path):
    """SIGKILL the launcher, then the supervisor, mid-run: nobody is left to stop the eight roles,
    and each stops by itself once the supervisor has been silent for its orphan timeout (lockstep:
    6 s); the plant brakes the arm first."""
    from bus.node import ORPHAN_FACTOR, ORPHAN_MIN_S

    cmd = [sys.executable, "-m", "deploy.cli", "run", "--trajectory", "T1", "--scheme", "CT3"]
    cmd += ["--fieldbus", "zenoh", "--wiring", "zenoh"]  # over the queues T1 can end before the kills
    proc = subprocess.Popen(
        [*cmd, "--no-figures", "--out", str(tmp_path)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    stderr = StderrLines(proc)
    try:
        end = time.monotonic() + 120
        run_dir = None
        while time.monotonic() < end and run_dir is None:
            run_dir = next((d for d in tmp_path.iterdir() if nine_up(d)), None)
            time.sleep(0.1)
        assert run_dir is not None
        stderr.wait_for_tick("CT3", 100, 120)
        pids = {n: p["pid"] for n, p in json.loads((run_dir / "pids.json").read_text())["processes"].items()}
        proc.kill()  # the launcher: it cannot clean up now
        proc.wait(timeout=30)
        subprocess.run(["kill", "-9", str(pids["supervisor"])], timeout=10, check=False)
        killed = time.monotonic()
        timeout = max(ORPHAN_MIN_S, ORPHAN_FACTOR * RuntimeConfig().heartbeat().timeout)
        while ddarm_processes_with(str(run_dir)) and time.monotonic() - killed < timeout + 30:
            time.sleep(0.2)
        left = ddarm_processes_with(str(run_dir))
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=30)
    assert not left, left
    assert time.monotonic() - killed >= timeout - 1.0  # they waited for the timeout, not less
