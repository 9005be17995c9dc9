"""The files of examples/: the ssh topologies parsed and validated (no ssh is run), the config file
checked field by field against the dataclasses' defaults, the local topology and the trajectory
file run (one lockstep CT3 run of the nine processes, checked against the in-process reference)."""

from __future__ import annotations

import dataclasses
import ipaddress
import json
import re
import shlex
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from bus.model.arm import MAX_JOINT_ACCELERATION
from bus.model.config import RuntimeConfig, Scheme, SimConfig
from bus.node import NODE_NAMES
from bus.transports.transport import TransportConfig
from deploy.cli import build_parser
from deploy.launch import secured_links
from deploy.topology import is_safe_path, load_topology
from supervisor.trajectory import load_trajectory

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
SSH_TOPOLOGIES = ("three-hosts.toml", "three-hosts-secured.toml")


def usage_lines(path: Path) -> list[list[str]]:
    """The commands a file's header comment shows (`#   usage: CMD` and the `#          CMD` lines
    under it), each as argv."""
    commands, inside = [], False
    for line in path.read_text().splitlines():
        if not line.startswith("#"):
            break
        text = line[1:].strip()
        if text.startswith("usage:"):
            inside, text = True, text[len("usage:") :].strip()
        elif not (inside and line.startswith("#      ")):
            inside = False
            continue
        commands.append(shlex.split(text, comments=True))
    return commands


def parse_ddarm_usage(path: Path) -> list[Any]:
    """Every `ddarm ...` command of the file's usage lines, parsed by the real command line (as the
    user would type it: a flag renamed or removed fails here); returns the argparse namespaces."""
    parsed = []
    for argv in usage_lines(path):
        if argv and argv[0].endswith("/ddarm"):
            parsed.append(build_parser().parse_args(argv[1:]))
    assert parsed, f"{path.name}: no `ddarm` usage line in its header"
    return parsed


def test_every_example_is_tested_and_shows_how_it_is_used():
    names = {p.name for p in EXAMPLES.iterdir()}
    tested = {*SSH_TOPOLOGIES, "local.toml", "config.toml", "blended-move.toml"}
    assert names == tested, f"examples/ has files this test does not use: {sorted(names - tested)}"
    for name in sorted(names):
        for args in parse_ddarm_usage(EXAMPLES / name):
            for option in ("topology", "config", "trajectory"):
                value = getattr(args, option, None)
                if value and value.startswith("examples/"):
                    assert (ROOT / value).exists(), f"{name}: its usage names {value}, which is not there"


@pytest.mark.parametrize("name", SSH_TOPOLOGIES)
def test_ssh_topology_parses_and_places_every_role(name):
    topology = load_topology(EXAMPLES / name)
    assert set(topology.placement) == set(NODE_NAMES)
    assert topology.placement["plant"] == "arm" and topology.placement["dynamics"] == "marinco"
    assert {topology.placement[n] for n in NODE_NAMES if n.startswith("joint")} == {"console"}
    assert topology.placement["supervisor"] == "console"
    for host in topology.hosts.values():
        assert host.exec_prefix[0] == "ssh" and host.exec_prefix[-1] == host.name, host
        assert "BatchMode=yes" in host.exec_prefix  # a password prompt fails, it does not hang
        assert is_safe_path(host.workdir), host  # shares no file system: the files are shipped
    addresses = [h.address for h in topology.hosts.values()]
    assert len(set(addresses)) == len(addresses) == 3
    deploys = [a for a in parse_ddarm_usage(EXAMPLES / name) if a.command == "deploy"]
    assert deploys and all(a.topology == f"examples/{name}" for a in deploys)


def test_secured_topology_is_the_ssh_one_with_tls_and_access_control():
    plain = load_topology(EXAMPLES / "three-hosts.toml")
    secured = load_topology(EXAMPLES / "three-hosts-secured.toml")
    assert secured.placement == plain.placement
    assert secured.hosts == plain.hosts  # the same machines, reached the same way
    assert secured.links == {"fieldbus": "zenoh", "wiring": "zenoh"}
    assert secured.zenoh_port is not None
    # what `deploy up --tls-dir certs/ --access-control` does with the links: accepted, all zenoh
    runtime = dataclasses.replace(RuntimeConfig(), links={**RuntimeConfig().links, **secured.links})
    transport = TransportConfig(tls_dir="certs", access_control=True)
    assert set(secured_links(runtime, transport).links.values()) == {"zenoh"}
    up = [a for a in parse_ddarm_usage(EXAMPLES / "three-hosts-secured.toml") if a.command == "deploy"]
    assert up[0].action == "up" and up[0].tls_dir == "certs/" and up[0].access_control
    # the certificates certs.sh makes are valid for every host's endpoint: its IPs are the addresses
    certs = next(
        argv for argv in usage_lines(EXAMPLES / "three-hosts-secured.toml") if "certs.sh" in " ".join(argv)
    )
    ips = {str(ipaddress.ip_address(a)) for a in certs[3:]}
    assert ips == {str(ipaddress.ip_address(h.address)) for h in secured.hosts.values()}


def field_defaults(cls: type) -> dict[str, Any]:
    """Each field of a config dataclass → its default as TOML reads it back: tuples as lists, a
    nested config dataclass as a table (a dict of its own defaults), None (TOML has no null) as None."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(cls):
        value = f.default if f.default is not dataclasses.MISSING else f.default_factory()  # type: ignore[misc]
        if dataclasses.is_dataclass(value):
            value = field_defaults(type(value))
        elif isinstance(value, tuple):
            value = list(value)
        out[f.name] = value
    return out


def compare_with_defaults(cls: type, have: dict[str, Any], text: str, where: str = "") -> list[str]:
    """What in `have` (a TOML file's table) differs from the defaults of `cls`'s fields: a field
    missing, another value or type, a key that is no field; a None default must be written as a
    commented-out line `# name = ...` and not be set."""
    problems = []
    defaults = field_defaults(cls)
    for f in dataclasses.fields(cls):
        name, default = f.name, defaults[f.name]
        nested = f.default is dataclasses.MISSING and dataclasses.is_dataclass(f.default_factory())  # type: ignore[misc]
        if nested:
            if not isinstance(have.get(name), dict):
                problems.append(f"[{where}{name}] missing")
            else:
                problems += compare_with_defaults(
                    type(f.default_factory()), have[name], text, f"{where}{name}."
                )  # type: ignore[misc]
        elif default is None:
            if not re.search(rf"^# {re.escape(name)} = ", text, re.MULTILINE):
                problems.append(f"{where}{name}: default None (unset), expected a '# {name} = ...' line")
            if name in have:
                problems.append(f"{where}{name} = {have[name]!r}, but its default is unset (None)")
        elif name not in have:
            problems.append(f"{where}{name} missing (default {default!r})")
        elif have[name] != default or type(have[name]) is not type(default):
            problems.append(f"{where}{name} = {have[name]!r}, but its default is {default!r}")
    problems += [f"{where}{n}: not a field of {cls.__name__}" for n in sorted(set(have) - set(defaults))]
    return problems


def test_config_example_lists_every_field_with_its_default():
    path = EXAMPLES / "config.toml"
    text = path.read_text()
    problems = compare_with_defaults(SimConfig, tomllib.loads(text), text)
    assert not problems, "examples/config.toml and bus/model/config.py disagree:\n" + "\n".join(problems)
    assert SimConfig.from_toml(path) == SimConfig()
    parse_ddarm_usage(path)


def test_config_check_catches_a_drift():
    """The comparison is not vacuous: a field the file lacks (as after one is added to the
    dataclass), a default changed, a key that is no field, a None default not written: each named."""
    path = EXAMPLES / "config.toml"
    text = path.read_text()
    drifted = text.replace("tail_time = 0.25", "tail_time = 0.3").replace("noise_seed = 0 ", "")
    data = tomllib.loads(drifted.replace("[stuck_encoders]", "legacy_field = 1\n[stuck_encoders]", 1))
    problems = "\n".join(compare_with_defaults(SimConfig, data, drifted))
    assert "tail_time = 0.3, but its default is 0.25" in problems
    assert "noise_seed missing" in problems and "legacy_field: not a field of SimConfig" in problems
    no_comment = text.replace("# encoder_std = ", "# encoder std ")
    assert "kalman.encoder_std" in "\n".join(
        compare_with_defaults(SimConfig, tomllib.loads(no_comment), no_comment)
    )


def test_trajectory_example_has_blends_and_fits_the_arm():
    trajectory = load_trajectory(EXAMPLES / "blended-move.toml")
    assert trajectory.name == "blended-move" and trajectory.blend == 0.3
    assert len(trajectory.t) >= 3 and np.all(np.ptp(trajectory.q, axis=0) > 0)  # every joint moves
    t = np.arange(0.0, trajectory.t_end, 0.001)
    a = np.array([[table.evaluate(float(x))[2] for table in trajectory.tables()] for x in t])
    assert np.abs(a).max() <= MAX_JOINT_ACCELERATION
    assert abs(np.abs(a[:, 1]).max() - 1.5 * (2 * 0.3 / 0.45) / 0.3) < 0.01  # the header's 6.7 rad/s²


@pytest.mark.timeout(180)
def test_local_topology_runs_the_trajectory_example_with_the_config_example(tmp_path):
    """`ddarm deploy up` of the local topology, the example config and the example trajectory, CT3
    in lockstep: completes, and equals the in-process reference (as every lockstep run does)."""
    from deploy.reference import run_scheme
    from supervisor.report import read_mcap

    out = tmp_path / "runs"
    argv = [
        *("deploy", "up", "--topology", "examples/local.toml", "--config", "examples/config.toml"),
        *("--trajectory", "examples/blended-move.toml", "--scheme", "CT3", "--no-figures", "--out", str(out)),
    ]
    done = subprocess.run(
        [sys.executable, "-m", "deploy.cli", *argv], cwd=ROOT, capture_output=True, text=True, timeout=150
    )
    assert done.returncode == 0, done.stderr[-3000:]
    run_dir = Path(re.findall(r"^run directory: (.+)$", done.stdout, re.MULTILINE)[-1])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["outcome"] == "completed" and summary["trajectory"] == "blended-move"
    # stderr a pipe: the launcher relays the supervisor's lines and its progress as plain lines
    assert "\x1b" not in done.stderr and "\r" not in done.stderr
    lines = done.stderr.splitlines()
    assert "  CT3: configuring" in lines and "  CT3: done, 976 ticks, 0 deadline misses" in lines
    assert any(re.fullmatch(r"  CT3: tick 976/976, 0 misses, \d+\.\d s", line) for line in lines), lines
    trajectory = load_trajectory(EXAMPLES / "blended-move.toml")
    sim = SimConfig.from_toml(EXAMPLES / "config.toml")
    (entry,) = summary["schemes"]
    assert entry["scheme"] == "CT3" and entry["ticks"] == sim.tick_count(trajectory.t_end)
    assert entry["deadline_misses"]["total"] == 0
    assert not (out / "deploy-local.json").exists()  # the deploy state file is gone: nothing left
    assert "Maximum tracking errors on blended-move" in (run_dir / "report.html").read_text()
    run = read_mcap(run_dir / "timeseries.mcap")["CT3"]
    ref = run_scheme(trajectory, Scheme.parse("CT3"), sim)
    err = np.abs(run["q"] - ref["q"]).max()
    assert err <= 1e-9, f"the example run differs from the reference by {err:.3g} rad"
    assert max(entry["max_pos_error"]) < 0.01  # CT3 tracks the blended move to a few mrad
