"""The fault layer (bus/transports/faults.py): spec parsing, seeded and deterministic decisions, lockstep
LOST notices and simulated delays, realtime delays, and the CLI's errors for bad specs."""

import math
import subprocess
import sys
import time

import pytest

from bus.model.config import ConfigError, RuntimeConfig
from bus.model.segments import Segment
from bus.transports.faults import FaultSpecError, LinkFaults, LinkInjector, parse_faults, with_faults
from bus.transports.transport import TransportConfig, open_transport
from bus.wire import messages as m

KEYS = m.KeySpace()


def torque(k: int) -> bytes:
    return m.encode_torque(k, k * 0.002, k * 0.002, 1, [1.0, 2.0, 3.0, 0.1, 0.1, 0.01], 0)


def test_specs_parse_into_link_faults_and_the_rest():
    plan = parse_faults(
        [
            "fieldbus:delay=0.3ms,jitter=0.2ms,drop=1%",
            "wiring:dup=0.5%,reorder=2%,corrupt=0.1,burst=3,jitter=1ms,jitter_dist=exponential",
            "sensor:encoder_noise=1e-4,stuck=3@0.5s",
            "dynamics:slow=300us",
            "process:stop=dynamics@1s,for=0.2s",
        ]
    )
    assert plan.links["fieldbus"] == LinkFaults(delay=0.0003, jitter=0.0002, drop=0.01)
    assert plan.links["wiring"].burst == 3 and plan.links["wiring"].jitter_dist == "exponential"
    assert plan.sensor == {"encoder_noise_std": 1e-4, "stuck_encoders": {"3": 0.5}}
    assert plan.dynamics_slow == pytest.approx(3e-4)
    assert plan.process == [{"action": "stop", "node": "dynamics", "at": 1.0, "for": 0.2}]


@pytest.mark.parametrize(
    "spec, says",
    [
        ("fieldbus:drop=150%", r"drop=150%.*outside \[0, 1\]"),
        ("fieldbus:delay=fast", "not a duration"),
        ("fieldbus:lag=1ms", "unknown link fault"),
        ("ethernet:drop=1%", "unknown fault target"),
        ("fieldbus", "TARGET:KIND=VALUE"),
        ("wiring:jitter_dist=cauchy", "jitter_dist"),
        ("process:kill=joint3", "NODE@TIME"),
        ("sensor:stuck=9@1s", "JOINT@TIME"),
    ],
)
def test_bad_specs_say_what_is_wrong(spec, says):
    with pytest.raises(FaultSpecError, match=says):
        parse_faults([spec])


def test_the_cli_refuses_a_bad_fault_with_one_line_and_exit_2(tmp_path):
    result = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "run", "--fault", "fieldbus:drop=2", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 2
    assert "drop" in result.stderr and "Traceback" not in result.stderr
    assert not any(tmp_path.iterdir())  # nothing started, nothing written


def test_runtime_config_checks_faults():
    with pytest.raises(ConfigError, match="unknown link"):
        RuntimeConfig(faults={"ethercat": {"drop": 0.1}})
    with pytest.raises(ConfigError, match="faults.fieldbus"):
        RuntimeConfig(faults={"fieldbus": {"drop": -1}})
    with pytest.raises(ConfigError, match="process_faults"):
        RuntimeConfig(process_faults=[{"action": "explode", "node": "plant", "at": 1}])


def decisions(injector: LinkInjector, n: int = 4000) -> list[tuple[int, str]]:
    out = []
    for k in range(n):
        for payload, _ in injector.receive(KEYS.torque, torque(k)):
            msg = m.decode(payload)
            out.append((k, type(msg).__name__))
    return out


def test_decisions_are_seeded_and_independent_of_arrival_order():
    faults = LinkFaults(drop=0.05, dup=0.02)
    a = decisions(LinkInjector("fieldbus", faults, 7, "joint1", "lockstep", 0.002))
    b = decisions(LinkInjector("fieldbus", faults, 7, "joint1", "lockstep", 0.002))
    c = decisions(LinkInjector("fieldbus", faults, 8, "joint1", "lockstep", 0.002))
    assert a == b and a != c
    lost = sum(1 for _, kind in a if kind == "LostMsg")
    assert 0.035 < lost / 4000 < 0.065  # 5 % ± a few sigma
    dups = len(a) - 4000
    assert 0.01 < dups / 4000 < 0.03
    # per message, not per stream: tick 123's fate is the same whatever came before it
    one = LinkInjector("fieldbus", faults, 7, "joint1", "lockstep", 0.002)
    alone = [type(m.decode(p)).__name__ for p, _ in one.receive(KEYS.torque, torque(123))]
    assert alone == [kind for k, kind in a if k == 123]


def test_lockstep_delay_moves_simulated_arrival_and_a_loss_becomes_a_lost_notice():
    inj = LinkInjector("fieldbus", LinkFaults(delay=0.001), 0, "joint1", "lockstep", 0.002)
    ((payload, wall_delay),) = inj.receive(KEYS.torque, torque(5))
    msg = m.decode(payload)
    assert wall_delay == 0.0 and msg.header.sim_time == pytest.approx(5 * 0.002 + 0.001)
    assert isinstance(msg, m.TorqueMsg) and msg.tau[0] == 1.0
    drop_all = LinkInjector("fieldbus", LinkFaults(drop=1.0, delay=0.0005), 0, "joint1", "lockstep", 0.002)
    ((payload, _),) = drop_all.receive(KEYS.torque, torque(5))
    lost = m.decode(payload)
    assert isinstance(lost, m.LostMsg) and lost.lost_type == m.MessageType.TORQUE and lost.header.k == 5
    assert lost.header.sim_time == pytest.approx(0.0105)
    realtime = LinkInjector("fieldbus", LinkFaults(drop=1.0), 0, "joint1", "realtime", 0.002)
    assert realtime.receive(KEYS.torque, torque(5)) == []  # realtime: a loss is silence


def test_burst_loss_takes_the_following_messages():
    inj = LinkInjector("wiring", LinkFaults(drop=0.01, burst=5), 3, "plant", "lockstep", 0.002)
    kinds = [
        type(m.decode(p)).__name__ for k in range(3000) for p, _ in inj.receive(KEYS.command(0), torque(k))
    ]
    runs, current = [], 0
    for kind in kinds:
        if kind == "LostMsg":
            current += 1
        elif current:
            runs.append(current)
            current = 0
    assert runs and all(r >= 5 for r in runs)


def test_corruption_never_passes_silently():
    inj = LinkInjector("fieldbus", LinkFaults(corrupt=1.0), 1, "joint1", "lockstep", 0.002)
    changed = 0
    for k in range(500):
        ((payload, _),) = inj.receive(KEYS.torque, torque(k))
        msg = m.decode(payload)  # lockstep: what no longer decodes became a LOST notice
        if isinstance(msg, m.LostMsg) or payload != torque(k):
            changed += 1
    assert changed == 500 and inj.counters.corrupted == 500


def test_controls_and_segments_are_never_faulted():
    inj = LinkInjector("fieldbus", LinkFaults(drop=1.0), 1, "joint1", "lockstep", 0.002)
    seg = m.encode_segment(Segment(0, 0.0, 1.0, (0, 0, 0, 0, 0, 0)), 0, 1, 1)
    assert inj.receive(KEYS.segment(0), seg) == [(seg, 0.0)]


def test_realtime_delay_is_served_by_the_timer_thread():
    hub = TransportConfig(backend="inproc", hub=f"faults-{time.monotonic_ns()}")
    with open_transport(hub) as tx:
        rx = with_faults(open_transport(hub), {"fieldbus": {"delay": 0.05}}, 0, "joint1", "realtime", 0.002)
        with rx:
            got: list[float] = []
            rx.subscribe(KEYS.torque, lambda key, payload: got.append(time.monotonic()))
            sent = time.monotonic()
            tx.publisher(KEYS.torque).put(torque(1))
            end = time.monotonic() + 2.0
            while not got and time.monotonic() < end:
                time.sleep(0.005)
            assert got and got[0] - sent >= 0.045  # behaviour: it is held, not dropped
            assert rx.fault_stats()["fieldbus"]["delayed"] == 1
    assert math.isfinite(sent)
