"""bench/message_cost.py: CPU per message. Behaviour only, never timing (the VM stalls)."""

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "bench" / "message_cost.py"
sys.path.insert(0, str(ROOT))

from bench.message_cost import CT_TICK_MESSAGES, cpu_demand, format_table, measure  # noqa: E402


def alive(pid: int) -> bool:
    return Path(f"/proc/{pid}").exists() and "zombie" not in _state(pid)


def _state(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/status").read_text().lower()
    except OSError:
        return "zombie"


@pytest.mark.timeout(90)
@pytest.mark.parametrize("transport", ["zenoh", "udp"])
def test_measure_counts_the_messages_and_reaps_the_receiver(transport):
    r = measure(transport, 0.002, 200)
    assert r["transport"] == transport and r["count"] == 200
    assert 100 <= r["received"] <= 200  # zenoh drops under congestion rather than queueing
    assert r["receive_cpu_us"] > 0  # a delivery is never free
    assert r["receiver_returncode"] == 0  # it exited on its own, after its result
    assert not alive(r["receiver_pid"])


def test_measure_refuses_an_unknown_transport():
    with pytest.raises(ValueError, match="zenoh or udp"):
        measure("carrier-pigeon", 0.002, 10)


def test_cpu_demand_is_the_ticks_messages_at_the_measured_costs():
    d = cpu_demand({"send_cpu_us": 10.0, "receive_cpu_us": 20.0}, 0.002, cores=2)
    sends, deliveries = CT_TICK_MESSAGES
    assert (sends, deliveries) == (14, 24)
    assert d["budget_us"] == 4000.0
    assert d["CT"]["cpu_us"] == 14 * 10.0 + 24 * 20.0
    assert d["CT"]["fraction"] == pytest.approx((140 + 480) / 4000, abs=1e-3)
    assert d["IJC"]["cpu_us"] == 7 * 10.0 + 12 * 20.0
    table = format_table(
        [{"transport": "udp", "count": 5, "received": 5, **d, "send_cpu_us": 10.0, "receive_cpu_us": 20.0}],
        0.002,
    )
    assert "| udp | 10.0 | 20.0 | 5/5 | 620.0 |" in table


@pytest.mark.timeout(60)
def test_cli_help_and_bad_arguments():
    out = subprocess.run([sys.executable, str(SCRIPT), "--help"], capture_output=True, text=True, timeout=30)
    assert out.returncode == 0 and "--period" in out.stdout and "--receiver" not in out.stdout
    bad = subprocess.run(
        [sys.executable, str(SCRIPT), "--what", "tcp"], capture_output=True, text=True, timeout=30
    )
    assert bad.returncode == 2 and "zenoh and/or udp" in bad.stderr
