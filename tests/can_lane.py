"""The short CAN equivalence run, shared by the host (udp_multicast) and the vcan VM (SocketCAN).

What it is: trajectory V1 (246 ticks a scheme: every joint moving, every segment coefficient
non-zero), 2 mrad of encoder noise (with V1's start, every amplifier saturates at least once),
CT3 (every frame type: segments, joint states, torques, encoders, commands) and IJC3 (no
dynamics server; its feedback saturates the amplifiers CT3's does not), lockstep, fieldbus and
wiring on classic CAN, and a seeded exponential jitter on the fieldbus (mean 0.2 ms where a
joint waits 0.7 ms for τ(k)), so that a few torques arrive after their joint's deadline and
that joint applies its declared fallback J_j u_j, flagged in its COMMAND frame. (RCT3 sends
CT3's frames; the host runs all nine schemes this way over udp_multicast.) Lockstep fault
decisions are seeded per link, key, tick and receiver, so the same ticks fall back on any
transport and host: the host computes the run's in-process references (the fallbacks replayed,
`deploy.reference.run_scheme(fallbacks=)`) and the VM, where each would take minutes under
emulation, is handed them.

What it proves, per scheme: the CAN run ≡ the quantized reference (≤ 1e-9 rad, τ ≤ 1e-9 N·m),
every hop carries one message per joint and tick, no bad frame (a τ beyond its TORQUE signal's
range is clipped to it, as the DBC says, and counted: the joint clamps it to its amplifier's
smaller limit anyway, and the quantized reference clips it the same way), the fallbacks are
exactly the deadline misses counted; and over the run's candump logs, every signal of every
frame of the DBC is non-zero at least once (so a wrong scale, offset or bit position shows).

    python tests/can_lane.py DIR     run it over udp_multicast here, check it, write DIR/*.npz
"""

from __future__ import annotations

import os
import random
import subprocess
import sys
from pathlib import Path

import numpy as np

if __name__ == "__main__":  # run as a script from the repo root: the packages are beside tests/
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bus.can.frames import DBC_CLASSIC, Quantizer
from bus.model.config import RuntimeConfig, Scheme, SimConfig
from supervisor.trajectory import load_trajectory

TRAJECTORY = "V1"
SCHEMES = ("CT3", "IJC3")
#: 10 ticks of settling, V1's 0.45 s, 10 ticks of tail: 246 ticks a scheme; encoder noise (the
#: plant's, so the reference has it too) that makes joints 3 and 6 saturate too.
SIM = SimConfig(settle_time=0.02, tail_time=0.02, encoder_noise_std=0.002)
#: Lockstep: a torque later than torque_wait (explicit, so a change of the default does not move
#: the deadline) after its sample falls back; P(Exp(0.2 ms) > 0.7 ms) ≈ 3 % of the joints' ticks.
FAULTS = {"fieldbus": {"jitter": 0.0002, "jitter_dist": "exponential"}}
TORQUE_WAIT = 0.0007


def runtime(links: dict[str, str], **slow_host: float) -> RuntimeConfig:
    """The lane's runtime on these links; slow_host: RuntimeConfig timeouts for the emulated VM."""
    return RuntimeConfig(
        clock="lockstep", links=links, faults=FAULTS, fault_seed=1, torque_wait=TORQUE_WAIT, **slow_host
    )


def udp_links() -> dict[str, str]:
    """A fresh pair of udp_multicast channels on loopback (no other run's frames)."""
    port = random.randrange(20000, 40000, 2)
    return {
        "fieldbus": f"can:udp_multicast:239.74.163.2:{port}",
        "wiring": f"can:udp_multicast:239.74.163.2:{port + 1}",
    }


def loopback_multicast() -> str | None:
    """Make sure 239.0.0.0/8 multicast is routed on lo; None if ready, else why not."""
    route = subprocess.run(["ip", "route", "show", "239.0.0.0/8"], capture_output=True, text=True, timeout=10)
    if "dev lo" in route.stdout:
        return None
    if os.geteuid() != 0:
        return (
            "udp_multicast on loopback needs (as root): "
            "ip link set lo multicast on; ip route add 239.0.0.0/8 dev lo"
        )
    subprocess.run(["ip", "link", "set", "lo", "multicast", "on"], check=True, timeout=10)
    subprocess.run(["ip", "route", "add", "239.0.0.0/8", "dev", "lo"], check=True, timeout=10)
    return None


def run(
    links: dict[str, str],
    out_base: Path,
    schemes: tuple[str, ...] = SCHEMES,
    prefork: bool = False,
    **slow_host: float,
):
    """The lane's distributed run: (run_dir, summary); no figures. prefork: the roles forked
    from this process once it imported their libraries (deploy.prefork; the emulated VM)."""
    from deploy.launch import run_distributed

    return run_distributed(
        TRAJECTORY,
        [Scheme.parse(s) for s in schemes],
        SIM,
        runtime(links, **slow_host),
        out_base=out_base,
        quiet=True,
        figures=False,
        prefork=prefork,
    )


def references(fallbacks: dict[str, np.ndarray], quantized: bool = True) -> dict[str, dict[str, np.ndarray]]:
    """The in-process reference of each scheme (scheme → (n, 6) fallbacks, the run's, replayed),
    through classic CAN's quantization unless quantized=False: scheme → {"q", "tau", "fallback"}."""
    from deploy.reference import run_scheme
    from dynamics_server.model import InverseDynamics

    traj = load_trajectory(TRAJECTORY)
    links = {"fieldbus": "can:virtual:x", "wiring": "can:virtual:y"}
    quantizer = Quantizer.for_links(links, SIM.period) if quantized else None
    dynamics = InverseDynamics(SIM.mismatch, SIM.mismatch_seed)
    out = {}
    for name, mask in fallbacks.items():
        ref = run_scheme(traj, Scheme.parse(name), SIM, dynamics, quantizer=quantizer, fallbacks=mask)
        out[name] = {"q": ref["q"], "tau": ref["tau"], "fallback": ref["fallback"]}
    return out


def write_references(folder: Path, refs: dict[str, dict[str, np.ndarray]]) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for name, series in refs.items():
        np.savez(folder / f"{name}.npz", **series)


def load_references(folder: Path) -> dict[str, dict[str, np.ndarray]]:
    out = {}
    for name in SCHEMES:
        with np.load(folder / f"{name}.npz") as f:
            out[name] = {k: f[k] for k in f.files}
    return out


def silent_signals(logs: list[Path], dbc: Path = DBC_CLASSIC) -> list[str]:
    """ "FRAME.Signal" of every DBC signal that is zero (or absent) in every frame of the logs."""
    import can
    import cantools

    db = cantools.database.load_file(str(dbc))
    seen: set[tuple[str, str]] = set()
    for log in logs:
        with can.LogReader(str(log)) as reader:
            for msg in reader:
                frame = db.get_message_by_frame_id(msg.arbitration_id)
                for signal, value in frame.decode(msg.data, decode_choices=False).items():
                    if value != 0:
                        seen.add((frame.name, signal))
    return [f"{f.name}.{s.name}" for f in db.messages for s in f.signals if (f.name, s.name) not in seen]


def assert_links_clean(entry: dict) -> None:
    """One scheme's summary entry: every hop carried one message per joint and tick, and no node
    counted a bad frame (a clipped τ is counted but not bad: module docstring)."""
    name, ticks = entry["scheme"], entry["ticks"]
    for hop, count in entry["message_counts"].items():
        assert count == 6 * ticks, f"{name}: hop {hop} carried {count} for {ticks} ticks"
    for node, counters in entry["can"].items():
        bad = {
            k: v for k, v in counters.items() if v and not k.endswith(("frames", "frames_sent", "clipped"))
        }
        assert not bad, f"{name}: {node} counted bad frames {bad}"


def check(run_dir: Path, summary: dict, refs: dict[str, dict[str, np.ndarray]] | None = None) -> dict:
    """Assert the lane's claims (module docstring) of a finished run; return the references used
    (computed here from the run's fallbacks unless given)."""
    from supervisor.report import read_mcap

    runs = read_mcap(run_dir / "timeseries.mcap")
    fallbacks = {e["scheme"]: runs[e["scheme"]]["fallback"] for e in summary["schemes"]}
    if refs is None:
        refs = references(fallbacks)
    assert list(fallbacks) == list(refs), f"the run has {list(fallbacks)}, the references {list(refs)}"
    for entry in summary["schemes"]:
        name = entry["scheme"]
        ref = refs[name]
        np.testing.assert_array_equal(
            fallbacks[name], ref["fallback"], err_msg=f"{name}: other ticks fell back"
        )
        err = np.abs(runs[name]["q"] - ref["q"]).max()
        assert err <= 1e-9, f"{name}: the CAN run differs from the quantized reference by {err:.3g} rad"
        np.testing.assert_allclose(runs[name]["tau"], ref["tau"], atol=1e-9, err_msg=name)
        assert_links_clean(entry)
        misses = entry["deadline_misses"]
        assert misses["joint_fallbacks"] == misses["total"] == int(fallbacks[name].sum()), misses
    ct_fallbacks = int(fallbacks["CT3"].sum())
    assert 0 < ct_fallbacks < 0.2 * fallbacks["CT3"].size, f"CT3 fell back {ct_fallbacks} times"
    silent = silent_signals([run_dir / "can" / "fieldbus.log", run_dir / "can" / "wiring.log"])
    assert not silent, f"DBC signals never non-zero in the run: {silent}"
    return refs


def main(argv: list[str]) -> int:
    if len(argv) != 1 or argv[0].startswith("-"):
        print(__doc__.rsplit("\n\n", 1)[1], file=sys.stderr)
        return 2
    why = loopback_multicast()
    if why:
        print(f"can_lane: {why}", file=sys.stderr)
        return 1
    import tempfile

    folder = Path(argv[0])
    with tempfile.TemporaryDirectory(prefix="ddarm-can-lane-") as tmp:
        run_dir, summary = run(udp_links(), Path(tmp))
        refs = check(run_dir, summary)
    write_references(folder, refs)
    counts = {name: int(r["fallback"].sum()) for name, r in refs.items()}
    print(f"can_lane: udp_multicast run checked; references written to {folder} (fallbacks {counts})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
