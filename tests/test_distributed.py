"""The distributed runtime against the in-process reference (nine processes over zenoh, lockstep)."""

import dataclasses
import subprocess
import time

import numpy as np
import pytest
from processes import ddarm_processes_with

from bus.model.config import ALL_SCHEMES, RuntimeConfig, Scheme, SimConfig
from deploy.launch import LaunchFailed, run_distributed
from deploy.reference import run_scheme
from dynamics_server.model import InverseDynamics
from supervisor.report import read_mcap
from supervisor.trajectory import load_trajectory

T1 = load_trajectory("T1")
SIM = SimConfig()


def reference(scheme: str, sim: SimConfig = SIM):
    return run_scheme(T1, Scheme.parse(scheme), sim, InverseDynamics(sim.mismatch, sim.mismatch_seed))


@pytest.mark.timeout(600)
def test_lockstep_nine_schemes_reproduce_the_reference(tmp_path):
    # over zenoh on every link, as between hosts (on one host the tick links default to this
    # host's queues: tests/test_mq_runs.py runs the nine schemes over those)
    schemes = [Scheme.parse(s) for s in ALL_SCHEMES]
    runtime = RuntimeConfig(clock="lockstep", links={"fieldbus": "zenoh", "wiring": "zenoh"})
    run_dir, summary = run_distributed("T1", schemes, SIM, runtime, out_base=tmp_path, quiet=True)
    runs = read_mcap(run_dir / "timeseries.mcap")
    for entry in summary["schemes"]:
        name = entry["scheme"]
        ref = reference(name)
        dist = runs[name]
        assert dist["q"].shape == ref["q"].shape
        err = np.abs(dist["q"] - ref["q"]).max()
        assert err <= 1e-9, f"{name}: distributed run differs from the reference by {err:.3g} rad"
        np.testing.assert_allclose(dist["tau"], ref["tau"], atol=1e-9)
        ticks = entry["ticks"]
        assert ticks == len(ref.t)
        uses_dyn = Scheme.parse(name).uses_dynamics_server
        expected_hops = {"sample", "command", "sample_to_applied"} | (
            {"state", "torque"} if uses_dyn else set()
        )
        assert set(entry["message_counts"]) == expected_hops
        for hop, count in entry["message_counts"].items():
            assert count == 6 * ticks, (
                f"{name}: hop {hop} carried {count} messages for {ticks} ticks × 6 joints"
            )
        assert entry["deadline_misses"]["total"] == 0
    for key in ("ticks", "deadline_misses", "latency_us"):
        assert key in summary
    assert summary["links"] == {"fieldbus": "zenoh", "wiring": "zenoh", "control plane": "zenoh"}
    for name in (
        "summary.json",
        "provenance.json",
        "timeseries.mcap",
        "latency_histograms.json",
        "figures/fig20_torque_components_CT3_joint3.png",
    ):
        assert (run_dir / name).exists(), name
    for hop in ("sample", "state", "torque", "command", "sample_to_applied"):
        assert set(summary["latency_us"][hop]) >= {"p50", "p90", "p99", "p999", "max"}
    assert not ddarm_processes_with(str(run_dir))


@pytest.mark.timeout(300)
def test_negative_control_one_tick_of_delay_on_one_link_breaks_the_match(tmp_path):
    runtime = RuntimeConfig(clock="lockstep", sim_latency={"command": SIM.period})
    run_dir, summary = run_distributed(
        "T1", [Scheme.parse("CT3")], SIM, runtime, out_base=tmp_path, quiet=True, figures=False
    )
    assert not (run_dir / "figures").exists() and (run_dir / "timeseries.mcap").exists()  # figures=False
    dist = read_mcap(run_dir / "timeseries.mcap")["CT3"]
    err = np.abs(dist["q"] - reference("CT3")["q"]).max()
    assert err > 1e-6, f"a tick of extra delay should change the trajectory, but it differs by only {err:.3g}"
    assert not ddarm_processes_with(str(run_dir))


@pytest.mark.timeout(300)
def test_a_process_killed_from_outside_ends_the_run_naming_it(tmp_path):
    """Killed 6 s after start (by then the arm is active here): the launcher tells the
    supervisor at once, which stops the arm safely, and the run ends saying which process died,
    how, and when. (Killed before the arm is active, the run fails at once instead, also naming
    it and the step.) T2 with its tick links on zenoh (~2–4 ms a tick in lockstep): over this
    host's queues (the default, ~0.5 ms a tick on a fast hour) T1 was over before the kill
    (CI of 9d6d325, 2026-12-22 09:40 UTC)."""
    started = time.monotonic()
    try:
        run_dir, summary = run_distributed(
            "T2",
            [Scheme.parse("CT3")],
            SIM,
            RuntimeConfig(clock="lockstep", links={"fieldbus": "zenoh", "wiring": "zenoh"}),
            out_base=tmp_path,
            kill_after=("joint3", 6.0),
            quiet=True,
        )
    except LaunchFailed as err:  # a slow host: still setting up at 6 s
        assert "joint3" in str(err) and "SIGKILL" in str(err)
    else:
        stop = summary["safe_stop"]
        assert summary["outcome"] == "safe_stop" and stop["node"] == "joint3"
        assert summary["process_exits"][0]["node"] == "joint3"
        assert "SIGKILL" in summary["process_exits"][0]["exit"]
        # the launcher's word, not the 2 s heartbeat watchdog: a safe stop within 1 s of the death
        assert (
            stop["kind"] == "died"
            and "SIGKILL" in stop["reason"]
            and "while the arm was active" in stop["reason"]
        )
        assert stop["death_to_decision_ms"] < 1000  # the safe stop decided within 1 s of the death
        died_at = summary["process_exits"][0]["after_s"]
        assert stop["stop_delivery_ms"] >= 0 and summary["wall_time_s"] - died_at < 10.0
    assert time.monotonic() - started < 60
    run_dirs = list(tmp_path.iterdir())
    assert len(run_dirs) == 1
    time.sleep(0.2)
    assert not ddarm_processes_with(str(run_dirs[0]))


@pytest.mark.timeout(120)
def test_a_role_killed_while_starting_fails_the_run_at_once_naming_it_and_the_step(tmp_path):
    """SIGKILL joint3 1.5 s after the launch (the roles are still starting): the launcher tells
    the supervisor, which fails the run naming the role and the step it was waiting for; the run
    ends, every process gone, within 10 s of the kill."""
    started = time.monotonic()
    with pytest.raises(LaunchFailed) as err:
        run_distributed(
            "T1",
            [Scheme.parse("CT3")],
            SIM,
            RuntimeConfig(),
            out_base=tmp_path,
            kill_after=("joint3", 1.5),
            quiet=True,
        )
    took = time.monotonic() - started - 1.5
    assert (
        "joint3" in str(err.value) and "SIGKILL" in str(err.value) and "while waiting for" in str(err.value)
    ), err
    assert took < 10.0, took
    assert not ddarm_processes_with(str(next(tmp_path.iterdir())))


@pytest.mark.timeout(300)
def test_realtime_run_completes_counts_its_misses_and_reaps_everything(tmp_path):
    """Behaviour, not timing (this VM stalls): the realtime clock runs the whole trajectory,
    every deadline miss is counted and declared, and no process outlives the run."""
    # the safety stops off: CT at 2 ms overloads this 2-core VM, and its misses would stop the arm
    # (tests/test_safety.py tests those responses)
    relaxed = RuntimeConfig(
        clock="realtime", max_consecutive_misses=10**9, heartbeat_timeout=2.0, tracking_error_limit=1e9
    )
    # nor the amplifier watchdog: CI once saw a loaded host start so slowly that every axis got no
    # command for its first 10 ticks, braked (a latched trip) and took no torque for the rest of the
    # run, so nothing was "applied" (tests/test_plant_safety.py tests the watchdog)
    sim = dataclasses.replace(SIM, safety=dataclasses.replace(SIM.safety, watchdog_ticks=0))  # 0: off
    run_dir, summary = run_distributed(
        "T1", [Scheme.parse("CT3")], sim, relaxed, out_base=tmp_path, quiet=True
    )
    assert summary["clock"] == "realtime" and summary["outcome"] == "completed"
    assert summary["ticks"] == len(reference("CT3").t)
    kinds = summary["deadline_misses_by_kind"]
    assert kinds["total"] == kinds["joint_fallbacks"] + kinds["late_at_plant"] == summary["deadline_misses"]
    for hop in ("sample", "command", "sample_to_applied"):
        assert summary["latency_us"][hop]["n"] > 0
    assert set(summary["cpu_s"]) == {"supervisor", "plant", "dynamics", *(f"joint{j}" for j in range(1, 7))}
    # over the same-host queues (the realtime default) each joint's compiled tick path took ticks
    assert summary["links"]["fieldbus"] == summary["links"]["wiring"] == "mq"
    for j in range(1, 7):
        counters = summary["counters"][f"joint{j}"]
        assert counters["compiled_samples"] > 0 and counters["compiled_torques"] > 0, counters
    run = read_mcap(run_dir / "timeseries.mcap")["CT3"]
    assert np.isfinite(run["q"]).all()
    assert not ddarm_processes_with(str(run_dir))


@pytest.mark.timeout(120)
def test_ctrl_c_stops_every_process(tmp_path):
    import signal
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    proc = subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", "run", "--scheme", "CT3", "--out", str(tmp_path)],
        cwd=root,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        while len(ddarm_processes_with(str(tmp_path))) < 9 and time.monotonic() < deadline:
            time.sleep(0.2)
        assert len(ddarm_processes_with(str(tmp_path))) == 9, "the nine processes did not start"
        time.sleep(2.0)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
    assert proc.returncode == 130 and "interrupted" in err
    time.sleep(0.2)
    assert not ddarm_processes_with(str(tmp_path))
