"""Runs with the fieldbus and the wiring on same-host POSIX message queues (bus.transports.mq_transport):
lockstep over them ≡ the in-process reference (nine schemes), two runs at once never cross,
and a run killed with SIGKILL leaves nothing that survives the next run's start."""

import json
import subprocess
import sys
import time

import can_lane
import numpy as np
import posix_ipc
import pytest
from processes import ddarm_processes_with

from bus.model.config import ALL_SCHEMES, RuntimeConfig, Scheme, SimConfig
from bus.transports import mq_transport
from deploy.launch import run_distributed
from deploy.reference import run_scheme
from dynamics_server.model import InverseDynamics
from supervisor.report import read_mcap
from supervisor.trajectory import load_trajectory

V1 = load_trajectory(can_lane.TRAJECTORY)  # every joint moving, 246 ticks a scheme
SIM = can_lane.SIM


def reference(scheme: str, sim: SimConfig):
    return run_scheme(V1, Scheme.parse(scheme), sim, InverseDynamics(sim.mismatch, sim.mismatch_seed))


def assert_matches_reference(run_dir, summary, sim: SimConfig = SIM) -> None:
    runs = read_mcap(run_dir / "timeseries.mcap")
    for entry in summary["schemes"]:
        name = entry["scheme"]
        err = np.abs(runs[name]["q"] - reference(name, sim)["q"]).max()
        assert err <= 1e-9, f"{name}: the run over mq differs from the reference by {err:.3g} rad"
        assert entry["deadline_misses"]["total"] == 0
        for hop, count in entry["message_counts"].items():
            assert count == 6 * entry["ticks"], (name, hop, count)


@pytest.mark.timeout(600)
def test_lockstep_nine_schemes_over_mq_the_default_on_one_host_reproduce_the_reference(tmp_path):
    run_dir, summary = run_distributed(  # the links left "auto": every node is on this host
        can_lane.TRAJECTORY,
        [Scheme.parse(s) for s in ALL_SCHEMES],
        SIM,
        RuntimeConfig(clock="lockstep"),
        out_base=tmp_path,
        quiet=True,
        figures=False,
    )
    assert_matches_reference(run_dir, summary)
    config = json.loads((run_dir / "config.json").read_text())
    assert all(spec.startswith("mq:") for spec in config["runtime"]["links"].values())  # its own queues
    assert summary["links"] == {"fieldbus": "mq", "wiring": "mq", "control plane": "zenoh"}
    assert not ddarm_processes_with(str(run_dir))


def ddarm_run(out, scheme="CT3"):
    return subprocess.Popen(
        [sys.executable, "-m", "deploy.cli", "run", "--fieldbus", "mq", "--wiring", "mq"]
        + [
            "--trajectory",
            can_lane.TRAJECTORY,
            "--scheme",
            scheme,
            "--no-figures",
            "--json",
            "--out",
            str(out),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


@pytest.mark.timeout(300)
def test_two_runs_at_once_over_mq_never_cross(tmp_path):
    procs = [ddarm_run(tmp_path / "a", "CT3"), ddarm_run(tmp_path / "b", "IJC3")]
    try:
        outs = [p.communicate(timeout=240) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.terminate()
                p.communicate(timeout=60)
    for p, (out, err) in zip(procs, outs, strict=True):
        assert p.returncode == 0, err
        summary = json.loads(out)
        run_dir = (
            tmp_path / ("a" if summary["scheme"] == "CT3" else "b") / summary["run_dir"].rsplit("/", 1)[1]
        )
        assert_matches_reference(run_dir, summary, SimConfig())  # each got its own messages, all


@pytest.mark.timeout(300)
def test_a_run_killed_mid_run_leaves_nothing_past_the_next_start(tmp_path):
    """SIGKILL of the launcher and every role mid-run: their queues outlive them, and the next
    run's start removes them (clean_stale) before it runs normally."""
    proc = ddarm_run(tmp_path / "killed")
    try:
        end = time.monotonic() + 120
        run_dir = None
        while time.monotonic() < end and run_dir is None:
            dirs = [d for d in (tmp_path / "killed").glob("*") if (d / "pids.json").exists()]
            if (
                dirs
                and len(json.loads((dirs[0] / "pids.json").read_text() or "{}").get("processes", {})) == 9
            ):
                run_dir = dirs[0]
            time.sleep(0.1)
        assert run_dir is not None
        namespace = json.loads((run_dir / "config.json").read_text())["runtime"]["links"]["wiring"][3:]
        name = mq_transport.queue_name(namespace, "plant")

        def plant_inbox_open() -> bool:
            try:
                posix_ipc.MessageQueue(name).close()
                return True
            except posix_ipc.ExistentialError:
                return False

        # kill as soon as the plant has its inbox (a fixed wait could outlast a short lockstep run)
        end = time.monotonic() + 60
        while not plant_inbox_open() and time.monotonic() < end:
            time.sleep(0.005)
        pids = [p["pid"] for p in json.loads((run_dir / "pids.json").read_text())["processes"].values()]
        proc.kill()
        for pid in pids:
            try:
                subprocess.run(["kill", "-9", str(pid)], timeout=10, check=False)
            except subprocess.TimeoutExpired:
                pass
        proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=60)
    end = time.monotonic() + 10
    while ddarm_processes_with(str(run_dir)) and time.monotonic() < end:
        time.sleep(0.1)
    posix_ipc.MessageQueue(name).close()  # it survived the kill -9s
    again = ddarm_run(tmp_path / "next")
    out, err = again.communicate(timeout=240)
    assert again.returncode == 0, err
    assert "removed" in err and "message queues of runs no longer alive" in err
    with pytest.raises(posix_ipc.ExistentialError):
        posix_ipc.MessageQueue(name)
    assert json.loads(out)["outcome"] == "completed"
