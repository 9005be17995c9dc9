"""Deployment across hosts: three network-namespace hosts on this machine, zenoh over TCP."""

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from processes import ddarm_processes_with

from bus.model.config import ConfigError, RuntimeConfig, Scheme, SimConfig
from bus.node import NODE_NAMES
from bus.transports.transport import TransportConfig
from deploy.launch import run_distributed
from deploy.netns import create_hosts, delete_hosts, host_exec
from deploy.reference import run_scheme
from deploy.topology import load_topology
from supervisor.report import read_mcap
from supervisor.trajectory import load_trajectory

HOSTS = {"arm": "10.77.0.1", "marinco": "10.77.0.2", "console": "10.77.0.3"}
PREFIX = f"ddt{os.getpid() % 10000}"

TOPOLOGY = """
name = "three-namespaces"
[hosts.arm]
exec = "{arm}"
address = "10.77.0.1"
[hosts.marinco]
exec = "{marinco}"
address = "10.77.0.2"
[hosts.console]
exec = "{console}"
address = "10.77.0.3"
[roles]
plant = "arm"
dynamics = "marinco"
supervisor = "console"
joints = "console"
"""


ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "deploy.cli", "deploy"]


def deploy(action: str, topology: Path, out: Path) -> subprocess.CompletedProcess:
    """`ddarm deploy ACTION --topology T --out O` (status, down), to its end (60 s at most)."""
    return subprocess.run(
        [*CLI, action, "--topology", str(topology), "--out", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )


@contextlib.contextmanager
def deploy_up(topology: Path, out: Path, *flags: str) -> Iterator[subprocess.Popen]:
    """`ddarm deploy up` started (its output dropped); on leaving, the launcher if still alive
    and every process of the deployment left on any host are killed (never one left behind,
    even when the test fails)."""
    up = subprocess.Popen(
        [*CLI, "up", "--topology", str(topology), "--out", str(out), "--json", *flags],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        yield up
    finally:
        if up.poll() is None:
            up.kill()
            up.wait(timeout=10)
        for line in ddarm_processes_with(str(out)):
            subprocess.run(["kill", "-9", line.split()[0]], timeout=10)


def wait_for_nine(out: Path, timeout: float = 60) -> int:
    """Wait until the deployment under `out` runs its nine processes; how many it runs then."""
    deadline = time.monotonic() + timeout
    while len(ddarm_processes_with(str(out))) < 9 and time.monotonic() < deadline:
        time.sleep(0.2)
    return len(ddarm_processes_with(str(out)))


def can_make_namespaces() -> bool:
    try:
        out = subprocess.run(["ip", "netns", "list"], capture_output=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return False
    return out.returncode == 0 and os.geteuid() == 0


@pytest.fixture
def three_hosts(tmp_path):
    if not can_make_namespaces():
        pytest.skip("needs root and iproute2 to create network namespaces")
    create_hosts(HOSTS, prefix=PREFIX)
    try:
        path = tmp_path / "topology.toml"
        path.write_text(TOPOLOGY.format(**{h: host_exec(h, PREFIX) for h in HOSTS}))
        yield path
    finally:
        delete_hosts(HOSTS, prefix=PREFIX)


def netns_inode(pid: int) -> int:
    return os.stat(f"/proc/{pid}/ns/net").st_ino


@pytest.mark.timeout(300)
def test_three_namespace_hosts_reproduce_the_reference(three_hosts, tmp_path):
    """Plant, dynamics server and console (supervisor + joints) on three hosts, zenoh over mutual
    TLS with access control between them; lockstep CT3 on T1 is the reference's to 1e-9 rad."""
    certs = tmp_path / "certs"
    made = subprocess.run(
        ["bash", "deploy/certs.sh", str(certs), *HOSTS.values()],
        cwd=Path(__file__).resolve().parent.parent,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert made.returncode == 0, made.stderr
    topology = load_topology(three_hosts)
    sim = SimConfig()
    transport = TransportConfig(tls_dir=str(certs), access_control=True)
    run_dir, summary = run_distributed(
        "T1",
        [Scheme.parse("CT3")],
        sim,
        RuntimeConfig(),
        out_base=tmp_path / "runs",
        quiet=True,
        topology=topology,
        transport=transport,
    )
    dist = read_mcap(run_dir / "timeseries.mcap")["CT3"]
    ref = run_scheme(load_trajectory("T1"), Scheme.parse("CT3"), sim)
    err = np.abs(dist["q"] - ref["q"]).max()
    assert err <= 1e-9, f"across three hosts the run differs from the reference by {err:.3g} rad"
    assert summary["deadline_misses"] == 0
    offsets = summary["time_base"]["offsets_us"]
    assert offsets["plant"]["applied"] and offsets["dynamics"]["applied"] and not offsets["joint1"]["applied"]
    assert all(abs(o["offset"]) <= o["rtt"] for o in offsets.values())  # one kernel: offsets ≈ 0
    # each role ran in its host's namespace: the plant's network namespace is arm's, not ours
    pids = json.loads((run_dir / "pids.json").read_text())["processes"]
    assert {p["host"] for p in pids.values()} == set(HOSTS)
    assert pids["plant"]["exec"][-1] == f"{PREFIX}-arm"
    log = (run_dir / "logs" / "plant.log").read_text()
    assert "Traceback" not in log


HIDE = """#!/bin/sh
# hide.sh DIR CMD...: run CMD in a mount namespace of its own in which DIR is an empty tmpfs
dir=$1; shift
exec unshare --mount --propagation private sh -c 'mount -t tmpfs ddarm-hidden "$0" && exec "$@"' "$dir" "$@"
"""


@pytest.mark.timeout(300)
def test_hosts_without_a_shared_file_system_get_their_files_through_exec(three_hosts, tmp_path):
    """Each host has a workdir of its own and cannot see the launcher's run directory at all (an
    empty tmpfs over it, in the roles' mount namespace): config.json is shipped through `exec`,
    the nodes' telemetry reaches the supervisor over the bus, the supervisor's run directory comes
    back through `exec`, and every host's folder is removed afterwards."""
    runs = tmp_path / "runs"
    runs.mkdir()
    hide = tmp_path / "hide.sh"
    hide.write_text(HIDE)
    text = three_hosts.read_text()
    for h in HOSTS:
        ns = host_exec(h, PREFIX)
        text = text.replace(
            f'exec = "{ns}"', f'exec = "{ns} sh {hide} {runs}"\nworkdir = "{tmp_path}/host-{h}"'
        )
    topo_path = tmp_path / "private.toml"
    topo_path.write_text(text)
    topology = load_topology(topo_path)
    assert topology.hosts["arm"].workdir == f"{tmp_path}/host-arm"
    (runs / "marker").write_text("launcher's")
    blind = subprocess.run(
        [*topology.hosts["arm"].exec_prefix, "ls", "-A", str(runs)],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert blind.returncode == 0 and blind.stdout == "", "the hosts must not see the launcher's run base"
    (runs / "marker").unlink()
    sim = SimConfig()
    run_dir, summary = run_distributed(
        "T1", [Scheme.parse("IJC3")], sim, RuntimeConfig(), out_base=runs, quiet=True, topology=topology
    )
    assert summary["outcome"] == "completed"
    dist = read_mcap(run_dir / "timeseries.mcap")["IJC3"]
    ref = run_scheme(load_trajectory("T1"), Scheme.parse("IJC3"), sim)
    assert np.abs(dist["q"] - ref["q"]).max() <= 1e-9
    files = sorted(p.name for p in (run_dir / "telemetry" / "00-IJC3").iterdir())
    assert files == sorted(["plant.npz", "dynamics.npz", *(f"joint{j}.npz" for j in range(1, 7))])
    pids = json.loads((run_dir / "pids.json").read_text())
    assert pids["staged"]["console"]["dir"] == f"{tmp_path}/host-console/{run_dir.name}"
    for h in HOSTS:  # removed afterwards (the workdir itself stays: it is the host's)
        assert not (tmp_path / f"host-{h}" / run_dir.name).exists()
    assert not ddarm_processes_with(str(tmp_path))


def test_topology_errors_are_one_clear_line(tmp_path):
    bad = tmp_path / "t.toml"
    bad.write_text('[hosts.a]\naddress = "10.0.0.1"\n[roles]\nplant = "b"\n')
    with pytest.raises(ConfigError, match="unknown host 'b'"):
        load_topology(bad)
    bad.write_text('[hosts.a]\n[roles]\nplant = "a"\n')
    with pytest.raises(ConfigError, match="not placed.*supervisor"):
        load_topology(bad)
    good = tmp_path / "g.toml"
    good.write_text(
        '[hosts.a]\nexec = ""\n[roles]\nplant = "a"\ndynamics = "a"\nsupervisor = "a"\njoints = "a"\n'
    )
    topo = load_topology(good)
    assert topo.host_of("joint4").name == "a" and topo.host_of("joint4").exec_prefix == ()
    bad.write_text(good.read_text().replace('exec = ""', 'exec = ""\nworkdir = "/tmp/a dir; rm -rf /"'))
    with pytest.raises(ConfigError, match="workdir must be an absolute path"):
        load_topology(bad)
    assert Path(topo.source) == good
    for text, message in (
        (good.read_text().replace('exec = ""', 'exec = "ssh \'arm"'), "exec .*No closing quotation"),
        (good.read_text().replace('plant = "a"', 'plant = ["a"]'), "role 'plant': the host must be a name"),
        (good.read_text().replace('exec = ""', "exec = 3"), "exec must be a command line"),
        (good.read_text().replace('exec = ""', 'address = "a b"'), "address must be an IP"),
        ('name = "../x"\n' + good.read_text(), "name '../x'"),
    ):
        bad.write_text(text)
        with pytest.raises(ConfigError, match=message) as err:
            load_topology(bad)
        assert "\n" not in str(err.value) and str(bad) in str(err.value)


@pytest.mark.timeout(300)
def test_deploy_down_after_a_failed_up_leaves_nothing_running(three_hosts, tmp_path):
    """The launcher of `deploy up` dies (SIGKILL, so it cannot clean up): its nine processes on three
    hosts live on; `deploy down` stops them all, and a second `down` finds nothing to do."""
    out = tmp_path / "runs"
    with deploy_up(three_hosts, out) as up:
        assert wait_for_nine(out) == 9, "the nine processes did not start"
        up.send_signal(signal.SIGKILL)
        up.wait(timeout=10)
        time.sleep(0.5)
        assert len(ddarm_processes_with(str(out))) == 9, "the roles should outlive a killed launcher"
        status = deploy("status", three_hosts, out)
        assert status.stdout.count("running") == 9, status.stdout
        down = deploy("down", three_hosts, out)
        # each of the nine stopped once (a process slow to end on SIGTERM is then sent SIGKILL:
        # a second line for it)
        stopped = {line.split()[1] for line in down.stdout.splitlines() if line.startswith("stopped ")}
        assert down.returncode == 0 and stopped == set(NODE_NAMES), down.stdout + down.stderr
        time.sleep(0.3)
        assert not ddarm_processes_with(str(out))
        again = deploy("down", three_hosts, out)
        assert again.returncode == 0 and "stopped" not in again.stdout


def test_deploy_down_removes_the_folders_a_dead_launcher_left_on_hosts(tmp_path):
    from deploy.launch import stop_recorded

    left = tmp_path / "host-arm" / "20261212T000000Z-run"
    (left / "telemetry").mkdir(parents=True)
    state = tmp_path / "deploy-x.json"
    state.write_text(json.dumps({"processes": {}, "staged": {"arm": {"dir": str(left), "exec": []}}}))
    assert stop_recorded(state) == [f"removed {left} on arm"]
    assert not left.exists() and left.parent.exists() and not state.exists()
    assert stop_recorded(state) == []  # idempotent


@pytest.mark.timeout(300)
def test_a_truncated_state_file_still_lets_deploy_down_stop_everything(tmp_path):
    """The launcher of `deploy up` is killed and its state file is damaged (half written by
    hand: ddarm itself writes it atomically): `deploy down` stops every role of the deployment
    on each host by its command line, and says so."""
    out = tmp_path / "runs"
    topo = tmp_path / "here.toml"
    topo.write_text(
        '[hosts.here]\nexec = ""\n[roles]\nsupervisor = "here"\nplant = "here"\n'
        'dynamics = "here"\njoints = "here"\n'
    )
    with deploy_up(topo, out) as up:
        assert wait_for_nine(out) == 9
        up.send_signal(signal.SIGKILL)
        up.wait(timeout=10)
        state = out / "deploy-here.json"
        state.write_text(state.read_text()[: len(state.read_text()) // 2])  # truncated
        down = deploy("down", topo, out)
        assert down.returncode == 0 and "unreadable" in down.stdout, down.stdout + down.stderr
        time.sleep(0.3)
        assert not ddarm_processes_with(str(out))


def test_a_fetch_is_verified_and_a_host_copy_that_did_not_come_back_whole_is_kept(tmp_path, monkeypatch):
    from deploy import staging
    from deploy.topology import Host

    host = Host("here", (), "127.0.0.1", {}, str(tmp_path / "work"))
    remote = tmp_path / "work" / "run1"
    (remote / "telemetry").mkdir(parents=True)
    (remote / "summary.json").write_text('{"outcome": "completed"}')
    (remote / "telemetry" / "plant.npz").write_bytes(b"\x00" * 1000)
    local = tmp_path / "local" / "run1"
    local.mkdir(parents=True)
    assert sorted(staging.fetch(host, str(remote), local)) == ["summary.json", "telemetry/plant.npz"]
    (local / "summary.json").write_text('{"outcome": "forged"}')
    with pytest.raises(staging.StagingError, match="differ from their originals"):
        staging.verify(host, str(remote), local, ["summary.json"])

    run = staging.RunStaging({"here": host}, "here", local, {})
    monkeypatch.setattr(staging, "verify", lambda *a: (_ for _ in ()).throw(staging.StagingError("damaged")))
    run.__exit__(None, None, None)
    assert remote.exists()  # not deleted: the only good copy
    monkeypatch.undo()
    run.__exit__(None, None, None)
    assert not remote.exists()  # fetched, verified, then removed


@pytest.mark.timeout(300)
def test_deploy_down_stops_the_roles_own_pids_not_their_wrappers(tmp_path):
    """Each host's exec prefix here is a shell that forks the role (as ssh does: the launcher's
    child is not the role): the roles report their own pids (run_dir/roles.json, into the
    state file), and `deploy down` after a killed launcher stops those, not the shells."""
    out = tmp_path / "runs"
    topo = tmp_path / "forking.toml"
    topo.write_text(
        '[hosts.here]\nexec = "sh -c \'\\"$0\\" \\"$@\\"; exit $?\'"\n[roles]\nsupervisor = "here"\n'
        'plant = "here"\ndynamics = "here"\njoints = "here"\n'
    )
    state = out / "deploy-forking.json"
    with deploy_up(topo, out) as up:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            try:
                procs = json.loads(state.read_text())["processes"]
            except (OSError, ValueError, KeyError):
                procs = {}
            if len(procs) == 9 and all("role_pid" in p for p in procs.values()):
                break
            time.sleep(0.2)
        assert len(procs) == 9 and all(p["role_pid"] != p["pid"] for p in procs.values()), procs
        up.send_signal(signal.SIGKILL)
        up.wait(timeout=10)
        down = deploy("down", topo, out)
        assert down.returncode == 0, down.stdout + down.stderr
        time.sleep(0.5)
        assert not ddarm_processes_with(str(out)), ddarm_processes_with(str(out))


@pytest.mark.timeout(300)
def test_a_killed_supervisor_leaves_no_role_running_on_any_host(three_hosts, tmp_path):
    """The launcher of `deploy up` over three namespace hosts and then its supervisor are
    killed (SIGKILL): nobody is left to stop the roles, and on every host each stops by itself
    once the supervisor has been silent for its orphan timeout."""
    from bus.node import ORPHAN_FACTOR, ORPHAN_MIN_S

    out = tmp_path / "runs"
    with deploy_up(three_hosts, out, "--scheme", "CT3") as up:
        deadline = time.monotonic() + 90
        supervisor = None
        while supervisor is None and time.monotonic() < deadline:
            for pids in out.glob("*/roles.json"):  # the roles are up and have reported
                supervisor = json.loads(pids.read_text())["supervisor"]["pid"]
            time.sleep(0.2)
        assert supervisor is not None
        up.send_signal(signal.SIGKILL)
        up.wait(timeout=10)
        subprocess.run(["kill", "-9", str(supervisor)], timeout=10, check=False)
        killed = time.monotonic()
        timeout = max(ORPHAN_MIN_S, ORPHAN_FACTOR * RuntimeConfig().heartbeat().timeout)
        while ddarm_processes_with(str(out)) and time.monotonic() - killed < timeout + 30:
            time.sleep(0.2)
        assert not ddarm_processes_with(str(out)), ddarm_processes_with(str(out))
