"""Lockstep runs with the fieldbus and the wiring on CAN reproduce the quantized reference.

udp_multicast runs here on the host (multicast on loopback: the fixture turns it on as root, or
skips saying how). The SocketCAN vcan tests are in test_vcan.py.
"""

import subprocess
import sys
from pathlib import Path

import can_lane
import numpy as np
import pytest
from processes import ddarm_processes_with

from bus.can.frames import DBC_CLASSIC, Quantizer
from bus.model.config import ALL_SCHEMES, RuntimeConfig, Scheme
from deploy.launch import run_distributed
from deploy.reference import run_scheme
from dynamics_server.model import InverseDynamics
from supervisor.report import read_mcap
from supervisor.trajectory import load_trajectory

#: The CAN lane's short trajectory and configuration (tests/can_lane.py): every joint moving,
#: 246 ticks a scheme; the tests below run it without the lane's fieldbus jitter.
V1 = load_trajectory(can_lane.TRAJECTORY)
SIM = can_lane.SIM


@pytest.fixture(scope="module")
def udp_links():
    why = can_lane.loopback_multicast()
    if why:
        pytest.skip(why)
    return can_lane.udp_links()


def reference(scheme: str, links: dict[str, str] | None):
    quantizer = Quantizer.for_links(links, SIM.period) if links else None
    return run_scheme(
        V1, Scheme.parse(scheme), SIM, InverseDynamics(SIM.mismatch, SIM.mismatch_seed), quantizer=quantizer
    )


def check_against_reference(run_dir: Path, summary: dict, links: dict[str, str]) -> None:
    """Every scheme ≡ the quantized reference (≤ 1e-9 rad), no deadline miss, every hop 6
    messages per tick, no bad frame; no process of the run left."""
    runs = read_mcap(run_dir / "timeseries.mcap")
    for entry in summary["schemes"]:
        name = entry["scheme"]
        ref = reference(name, links)
        err = np.abs(runs[name]["q"] - ref["q"]).max()
        assert err <= 1e-9, f"{name}: the CAN run differs from the quantized reference by {err:.3g} rad"
        np.testing.assert_allclose(runs[name]["tau"], ref["tau"], atol=1e-9)
        assert entry["deadline_misses"]["total"] == 0
        can_lane.assert_links_clean(entry)
    assert not ddarm_processes_with(str(run_dir))


@pytest.fixture(scope="module")
def udp_run(udp_links, tmp_path_factory):
    """The CAN lane (tests/can_lane.py: V1, every joint moving, fieldbus jitter) with all nine schemes."""
    return can_lane.run(udp_links, tmp_path_factory.mktemp("udp"), schemes=ALL_SCHEMES)


@pytest.mark.timeout(900)
def test_udp_multicast_nine_schemes_reproduce_the_quantized_reference(udp_run):
    """The nine schemes over CAN (udp_multicast): each ≡ the quantized reference with the run's
    fallbacks replayed (≤ 1e-9 rad), one message per joint, tick and hop, no bad frame, every
    DBC signal non-zero at least once (tests/can_lane.py: what the vcan VM checks of three);
    and the quantization shows, but stays small, against the unquantized reference."""
    run_dir, summary = udp_run
    refs = can_lane.check(run_dir, summary)
    assert sum(int(r["fallback"].sum()) for r in refs.values()) > 0
    runs = read_mcap(run_dir / "timeseries.mcap")
    unquantized = can_lane.references({n: r["fallback"] for n, r in refs.items()}, quantized=False)
    distance = {n: float(np.abs(runs[n]["q"] - u["q"]).max()) for n, u in unquantized.items()}
    print("\nquantized CAN run vs the unquantized reference, max |Δq| (rad):", distance)
    assert all(0 < d < 1e-3 for d in distance.values()), distance
    assert not ddarm_processes_with(str(run_dir))


def test_bus_load_of_the_run_within_budget(udp_run):
    _, summary = udp_run
    fieldbus = summary["can_bus_load"]["fieldbus"]
    assert fieldbus["budget_per_tick"]["CT3"]["load"] == 0.54
    assert fieldbus["budget_per_tick"]["IJC3"]["frames"] == 0
    measured = fieldbus["measured"]
    assert 0.5 <= measured["mean_load"] <= 0.60, measured  # over the CT and RCT runs' ticks
    assert measured["busiest_tick_us"] <= SIM.period * 1e6 * 0.6
    assert summary["can_bus_load"]["wiring"]["measured"]["busiest_tick_load"] <= 0.6


def decode_with_cantools(log: Path, dbc: Path = DBC_CLASSIC) -> list[str]:
    text = log.read_text()
    result = subprocess.run(
        [sys.executable, "-m", "cantools", "decode", "--single-line", str(dbc)],
        input=text,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    return result.stdout.splitlines()


def test_candump_log_decodes_with_cantools(udp_run):
    run_dir, _ = udp_run
    for link, names in (
        ("fieldbus", ("STATE_1", "TORQUE_A", "SEGMENT_3")),
        ("wiring", ("ENCODER_B", "COMMAND_6")),
    ):
        log = run_dir / "can" / f"{link}.log"
        lines = decode_with_cantools(log)
        assert len(lines) == len(log.read_text().splitlines()) > 1000
        assert all(" :: " in line and "Unknown" not in line for line in lines), [
            ln for ln in lines if " :: " not in ln
        ][:3]
        for name in names:
            assert any(f":: {name}(" in line for line in lines), name


@pytest.mark.timeout(300)
def test_can_fd_float64_frames_reproduce_the_unquantized_reference(udp_links, tmp_path):
    fd_links = {name: spec.replace("can:", "canfd:", 1) for name, spec in udp_links.items()}
    runtime = RuntimeConfig(clock="lockstep", links=fd_links)
    run_dir, summary = run_distributed(
        "V1", [Scheme.parse("CT3")], SIM, runtime, out_base=tmp_path, quiet=True, figures=False
    )
    dist = read_mcap(run_dir / "timeseries.mcap")["CT3"]
    err = np.abs(dist["q"] - reference("CT3", None)["q"]).max()
    assert err <= 1e-9, f"CAN FD carries float64: the run should be the reference, but differs by {err:.3g}"
    assert summary["can_bus_load"]["fieldbus"]["budget_per_tick"]["CT3"]["frames"] == 7


@pytest.mark.timeout(300)
def test_topology_binds_links_and_a_host_may_name_its_own_channel(udp_links, tmp_path):
    from deploy.topology import load_topology

    fieldbus, wiring = udp_links["fieldbus"], udp_links["wiring"]
    own_wiring = wiring.rsplit(":", 1)[0] + f":{int(wiring.rsplit(':', 1)[1]) + 100}"
    topo = tmp_path / "one-host.toml"
    topo.write_text(
        f'name = "one-host"\n[hosts.here]\nexec = ""\n[hosts.here.can]\nwiring = "{own_wiring}"\n'
        f'[roles]\nplant = "here"\ndynamics = "here"\nsupervisor = "here"\njoints = "here"\n'
        f'[links]\nfieldbus = "{fieldbus}"\nwiring = "{wiring}"\n'
    )
    topology = load_topology(topo)
    assert topology.links_of("plant") == {"fieldbus": fieldbus, "wiring": own_wiring}
    run_dir, summary = run_distributed(
        "V1",
        [Scheme.parse("CT3")],
        SIM,
        RuntimeConfig(clock="lockstep"),
        out_base=tmp_path,
        quiet=True,
        topology=topology,
    )
    check_against_reference(run_dir, summary, {"fieldbus": fieldbus, "wiring": own_wiring})
    # the launcher's candump listens on the topology's wiring channel, which nobody used
    assert summary["can_bus_load"]["wiring"]["measured"]["frames"] == 0
    assert summary["can_bus_load"]["fieldbus"]["measured"]["frames"] > 1000
    bad = tmp_path / "bad.toml"
    bad.write_text(topo.read_text().replace(f'fieldbus = "{fieldbus}"', 'fieldbus = "can:pcan:usb0"'))
    with pytest.raises(ValueError, match="interface must be one of"):
        load_topology(bad)
