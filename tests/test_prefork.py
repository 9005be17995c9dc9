"""`ddarm run --prefork`: the roles forked from one launcher that imported their libraries once
(deploy.prefork; the vcan VM lane starts this way) run the same as nine fresh interpreters: the
lockstep run equals the in-process reference, each forked role shows its own `ddarm role …`
command line (ps / pgrep), writes its own log, and every one is reaped."""

import json
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from processes import ddarm_processes_with

from bus.model.config import Scheme, SimConfig
from deploy.reference import run_scheme
from dynamics_server.model import InverseDynamics
from supervisor.report import read_mcap
from supervisor.trajectory import load_trajectory


@pytest.mark.timeout(300)
def test_prefork_run_equals_the_reference_and_each_role_has_its_command_line(tmp_path):
    seen: set[str] = set()
    running = True

    def watch() -> None:  # the role command lines while the run is on
        while running:
            for line in ddarm_processes_with(str(tmp_path)):
                if " role " in line:
                    seen.add(line.split(" role ", 1)[1].split(" --config")[0])
            time.sleep(0.2)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        done = subprocess.run(
            [sys.executable, "-m", "deploy.cli", "run", "--prefork", "--trajectory", "V1", "--scheme", "CT3"]
            + ["--no-figures", "--json", "--out", str(tmp_path)],
            capture_output=True,
            text=True,
            timeout=240,
        )
    finally:
        running = False
        watcher.join(timeout=10)
    assert done.returncode == 0, done.stderr
    assert "not forking" not in done.stderr, done.stderr  # a fresh launcher has no threads to fear
    summary = json.loads(done.stdout)
    run_dir = tmp_path / summary["run_dir"].rsplit("/", 1)[1]
    expected = {"supervisor", "plant", "dynamics"} | {f"joint --joint {j}" for j in range(1, 7)}
    assert seen == expected, seen
    for name in ("plant", "dynamics", "joint1", "joint6"):
        assert (run_dir / "logs" / f"{name}.log").exists()
    sim = SimConfig()
    ref = run_scheme(
        load_trajectory("V1"), Scheme.parse("CT3"), sim, InverseDynamics(sim.mismatch, sim.mismatch_seed)
    )
    dist = read_mcap(run_dir / "timeseries.mcap")["CT3"]
    assert np.abs(dist["q"] - ref["q"]).max() <= 1e-9
    assert summary["outcome"] == "completed" and summary["deadline_misses"] == 0
    assert not ddarm_processes_with(str(run_dir))


def test_a_role_freezes_the_heap_it_starts_with():
    """freeze_startup_heap moves what exists into the permanent generation (a full collection no
    longer walks it); what is made afterwards is collected as always."""
    import gc

    from deploy.roles import freeze_startup_heap

    gc.unfreeze()
    try:
        before = len(gc.get_objects())
        frozen = freeze_startup_heap()
        assert frozen >= before > 0 and len(gc.get_objects()) < before
        cycle: list = []
        cycle.append(cycle)  # a cycle made after the freeze: still garbage the collector finds
        del cycle
        assert gc.collect() >= 1
    finally:
        gc.unfreeze()
