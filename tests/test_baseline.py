"""bench/baseline.py: the system's own figures. Behaviour only, never timing (the VM stalls)."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "bench" / "baseline.py"
sys.path.insert(0, str(ROOT))

from bench.baseline import (  # noqa: E402
    bare_timer_loop,
    format_table,
    main,
    parse_period,
    percentiles_us,
    zenoh_pingpong,
)

KEYS = {"p50", "p90", "p99", "p999", "max"}


def pong_processes() -> list[int]:
    """PIDs of running processes whose command line is this baseline's hidden --pong mode."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            args = Path(f"/proc/{entry}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"--pong" in args and any(a.endswith(b"baseline.py") for a in args):
            pids.append(int(entry))
    return pids


def test_percentiles_us_converts_and_rounds():
    p = percentiles_us([1000, 2000, 3000, 4000, 5000])
    assert set(p) == KEYS
    assert p["p50"] == 3.0 and p["max"] == 5.0
    assert all(isinstance(v, float) for v in p.values())
    assert percentiles_us([1234.56])["max"] == 1.2
    assert all(v != v for v in percentiles_us([]).values())  # NaN when empty


def test_parse_period():
    assert parse_period("2ms") == pytest.approx(0.002)
    assert parse_period("1ms") == pytest.approx(0.001)
    assert parse_period("500us") == pytest.approx(0.0005)
    assert parse_period("0.002") == pytest.approx(0.002)


@pytest.mark.timeout(60)
def test_bare_timer_loop_returns_all_keys():
    r = bare_timer_loop(0.002, 0.2)
    assert r["ticks"] + r["skipped_deadlines"] == 100
    assert r["ticks"] >= 50  # ~100; a VM stall may swallow some periods
    assert {"ticks", "late_ticks", "late_rate", "lateness_us"} <= set(r)
    assert set(r["lateness_us"]) == KEYS
    assert 0 <= r["late_ticks"] <= r["ticks"]
    assert r["late_rate"] == pytest.approx(r["late_ticks"] / r["ticks"])
    assert r["lateness_us"]["p50"] >= 0
    r = bare_timer_loop(0.002, 0.2, skip_missed=False)
    assert r["ticks"] == 100 and r["skipped_deadlines"] == 0


def test_next_deadline_skips_or_catches_up():
    from bench.baseline import _next_k

    t0, T = 1_000, 2_000_000
    assert _next_k(3, t0 + 3 * T + 5_000, t0, T, skip_missed=True) == 4  # on time
    assert _next_k(3, t0 + 3 * T + 7_500_000, t0, T, skip_missed=True) == 7  # stalled 7.5 ms
    assert _next_k(3, t0 + 3 * T + 7_500_000, t0, T, skip_missed=False) == 4


@pytest.mark.timeout(60)
def test_bare_timer_loop_knobs_are_reported_and_restored():
    import gc

    cpus = os.sched_getaffinity(0)
    policy = os.sched_getscheduler(0)
    r = bare_timer_loop(0.002, 0.05, timer_slack_ns=1000, gc_disable=True, cpu=min(cpus), fifo=10)
    knobs = r["knobs"]
    assert knobs["gc_disable"] is True
    assert knobs["cpu"] == [min(cpus)] or str(knobs["cpu"]).startswith("not applied")
    assert knobs["fifo"] == 10 or str(knobs["fifo"]).startswith("not applied")
    assert knobs["timer_slack_ns"] == 1000 or str(knobs["timer_slack_ns"]).startswith("not applied")
    assert gc.isenabled()
    assert os.sched_getaffinity(0) == cpus
    assert os.sched_getscheduler(0) == policy


@pytest.mark.timeout(60)
def test_zenoh_pingpong_echoes_and_reaps_the_pong():
    started = []
    r = zenoh_pingpong(0.002, 1.0, on_pong_started=started.append)
    assert r["sent"] + r["skipped_deadlines"] == 500 and r["sent"] > 0
    assert r["received"] > 0.5 * r["sent"]
    assert r["lost"] == r["sent"] - r["received"]
    assert set(r["rtt_us"]) == KEYS and set(r["one_way_est_us"]) == KEYS
    assert r["one_way_est_us"]["p50"] == pytest.approx(r["rtt_us"]["p50"] / 2, abs=0.1)
    (proc,) = started
    assert proc.returncode is not None  # reaped
    assert r["pong_pid"] not in pong_processes()


@pytest.mark.timeout(60)
def test_main_runs_the_chosen_baselines():
    r = main(0.002, 0.1, "timer", progress=False)
    assert "timer" in r and "zenoh" not in r
    assert "timer wake-up lateness" in format_table(r)
    with pytest.raises(ValueError):
        main(0.002, 0.1, "bogus", progress=False)


@pytest.mark.timeout(60)
def test_cli_help():
    out = subprocess.run(
        [sys.executable, str(SCRIPT), "--help"], capture_output=True, text=True, timeout=30, cwd="/"
    )
    assert out.returncode == 0, out.stderr
    assert "--period" in out.stdout and "--duration" in out.stdout and "--what" in out.stdout
    assert "--pong" not in out.stdout  # hidden


@pytest.mark.timeout(60)
def test_cli_runs_from_anywhere():
    before = set(pong_processes())
    out = subprocess.run(
        [sys.executable, str(SCRIPT), "--period", "1ms", "--duration", "0.5", "--what", "timer,zenoh"],
        capture_output=True,
        text=True,
        timeout=50,
        cwd="/",
    )
    assert out.returncode == 0, out.stderr
    assert "zenoh RTT" in out.stdout and "timer wake-up lateness" in out.stdout
    assert not set(pong_processes()) - before
