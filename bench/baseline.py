"""The system's own figures, measured in the same run as a benchmark and reported beside it.

Two baselines, neither of which involves any of ddarm's own code:

* ``timer``: a lone Python loop waiting for absolute deadlines k·T (``time.sleep`` until ~200 µs
  before the deadline, then spinning on ``time.perf_counter_ns``), recording how late each wake-up
  is. This is the best any Python control loop can do on this machine; a distributed controller's
  late ticks should be read against it (on the 2-core VM this project runs on, ~1.5 % of 2 ms ticks
  wake more than 1 ms late, with no other load).
* ``zenoh``: a ping-pong between this process and a pong subprocess over Eclipse Zenoh (peer mode,
  TCP on loopback, multicast scouting off), one timestamped ping per period on absolute deadlines,
  as a control loop sends. Its round-trip time is the floor for one request/reply hop of the bus.

Usage: .venv/bin/python bench/baseline.py [--period 2ms] [--duration 20] [--what timer,zenoh]

From another benchmark: ``from bench.baseline import main, format_table`` then
``res = main(0.002, 20, "timer,zenoh")`` (progress goes to stderr, nothing to stdout).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import gc
import json
import os
import re
import select
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import numpy as np  # noqa: E402

PING_KEY = "ddarm/bench/ping"
PONG_KEY = "ddarm/bench/pong"
PONG_FLAG = "--pong"

PR_SET_TIMERSLACK = 29
PR_GET_TIMERSLACK = 30

# ping payload header: kind (0 = warm-up, 1 = measured), sequence number, send time (perf_counter_ns)
_HEADER = struct.Struct("<BQq")
_WARMUP, _MEASURED = 0, 1

_PERCENTILES = (("p50", 50.0), ("p90", 90.0), ("p99", 99.0), ("p999", 99.9))


# --------------------------------------------------------------------------------------- helpers


def percentiles_us(samples_ns: Iterable[float]) -> dict[str, float]:
    """p50, p90, p99, p99.9 and max of samples given in ns, in µs rounded to 0.1 µs.

    Percentiles interpolate linearly between samples (numpy's default). With no samples every value
    is NaN."""
    a = np.asarray(list(samples_ns) if not isinstance(samples_ns, np.ndarray) else samples_ns, dtype=float)
    if a.size == 0:
        return {k: float("nan") for k in ("p50", "p90", "p99", "p999", "max")}
    qs = np.percentile(a, [q for _, q in _PERCENTILES])
    out = {name: round(float(v) / 1e3, 1) for (name, _), v in zip(_PERCENTILES, qs, strict=True)}
    out["max"] = round(float(a.max()) / 1e3, 1)
    return out


def parse_period(text: str | float) -> float:
    """'2ms', '1ms', '500us', '500µs', '0.002s' or '0.002' (seconds) → seconds."""
    if isinstance(text, int | float):
        return float(text)
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(ms|us|µs|ns|s)?\s*", text)
    if not m:
        raise argparse.ArgumentTypeError(f"not a duration: {text!r} (e.g. 2ms, 500us, 0.002)")
    scale = {"ms": 1e-3, "us": 1e-6, "µs": 1e-6, "ns": 1e-9, "s": 1.0, None: 1.0}[m.group(2)]
    value = float(m.group(1)) * scale
    if value <= 0:
        raise argparse.ArgumentTypeError(f"duration must be positive: {text!r}")
    return value


def _wait_until(deadline_ns: int, spin_ns: int) -> int:
    """Sleep until ``spin_ns`` before the absolute deadline (perf_counter_ns clock), then spin.
    Returns the wake-up time."""
    remaining = deadline_ns - time.perf_counter_ns() - spin_ns
    if remaining > 0:
        time.sleep(remaining * 1e-9)
    now = time.perf_counter_ns()
    while now < deadline_ns:
        now = time.perf_counter_ns()
    return now


def _next_k(k: int, woke_ns: int, t0_ns: int, period_ns: int, skip_missed: bool) -> int:
    """Index of the next deadline t0 + k·T: k + 1 when catching up, else the first one still ahead."""
    return max(k + 1, (woke_ns - t0_ns) // period_ns + 1) if skip_missed else k + 1


def _log(msg: str) -> None:
    print(f"[baseline] {msg}", file=sys.stderr, flush=True)


def _libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL(None, use_errno=True)
    except OSError:
        return None


@contextlib.contextmanager
def _timer_slack(ns: int | None, applied: dict):
    """Set this thread's timer slack (Linux prctl) for the block, then restore the old value."""
    if ns is None:
        yield
        return
    libc = _libc()
    if libc is None:
        applied["timer_slack_ns"] = "not applied: prctl needs Linux"
        yield
        return
    libc.prctl.restype = ctypes.c_int
    old = libc.prctl(PR_GET_TIMERSLACK, 0, 0, 0, 0)
    rc = libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(int(ns)), ctypes.c_ulong(0), 0, 0)
    if rc != 0:
        applied["timer_slack_ns"] = f"not applied: prctl errno {ctypes.get_errno()}"
        yield
        return
    applied["timer_slack_ns"] = int(ns)
    try:
        yield
    finally:
        if old > 0:
            libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(old), ctypes.c_ulong(0), 0, 0)


@contextlib.contextmanager
def _affinity(cpu: int | Sequence[int] | None, applied: dict):
    if cpu is None:
        yield
        return
    cpus = {cpu} if isinstance(cpu, int) else set(cpu)
    try:
        old = os.sched_getaffinity(0)
        os.sched_setaffinity(0, cpus)
    except (AttributeError, OSError, ValueError) as e:
        applied["cpu"] = f"not applied: {e}"
        yield
        return
    applied["cpu"] = sorted(cpus)
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            os.sched_setaffinity(0, old)


@contextlib.contextmanager
def _fifo(priority: int | None, applied: dict):
    if priority is None:
        yield
        return
    try:
        old_policy = os.sched_getscheduler(0)
        old_param = os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(int(priority)))
    except (AttributeError, PermissionError, OSError) as e:
        applied["fifo"] = f"not applied: {e}"
        yield
        return
    applied["fifo"] = int(priority)
    try:
        yield
    finally:
        with contextlib.suppress(OSError):
            os.sched_setscheduler(0, old_policy, old_param)


@contextlib.contextmanager
def _gc_off(disable: bool, applied: dict):
    if not disable:
        yield
        return
    was_enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    applied["gc_disable"] = True
    try:
        yield
    finally:
        if was_enabled:
            gc.enable()


# ----------------------------------------------------------------------------------- timer loop


def bare_timer_loop(
    period_s: float,
    duration_s: float,
    late_threshold_s: float = 1e-3,
    *,
    timer_slack_ns: int | None = None,
    gc_disable: bool = False,
    cpu: int | Sequence[int] | None = None,
    fifo: int | None = None,
    spin_s: float = 200e-6,
    skip_missed: bool = True,
    progress: bool = False,
) -> dict:
    """A lone Python loop waking at absolute deadlines k·period; how late was each wake-up?

    After a stall the loop goes on with the next deadline still ahead (on the same k·T grid), as a
    control loop that drops missed periods does: a 100 ms stall at 2 ms is one very late tick, and
    ``skipped_deadlines`` counts the 49 periods it swallowed. With ``skip_missed=False`` it instead
    fires back to back until it has caught up, so the same stall shows as ~50 late ticks (one
    ``late_episodes``: a run of consecutive late ticks). ``ticks + skipped_deadlines`` is always
    ``round(duration_s / period_s)``.

    Knobs (each reported in ``"knobs"``, with ``"not applied: …"`` when it could not be set; all are
    restored afterwards): ``timer_slack_ns`` (prctl PR_SET_TIMERSLACK), ``gc_disable`` (gc.disable()
    during the loop), ``cpu`` (sched_setaffinity), ``fifo`` (SCHED_FIFO priority).
    """
    period_ns = int(round(period_s * 1e9))
    spin_ns = int(round(spin_s * 1e9))
    threshold_ns = late_threshold_s * 1e9
    n = max(1, int(round(duration_s / period_s)))
    knobs: dict = {
        "timer_slack_ns": None if timer_slack_ns is None else "pending",
        "gc_disable": False,
        "cpu": None if cpu is None else "pending",
        "fifo": None if fifo is None else "pending",
    }
    lateness = [0] * n
    progress_every = max(1, int(round(5.0 / period_s))) if progress else 0
    with (
        _affinity(cpu, knobs),
        _fifo(fifo, knobs),
        _timer_slack(timer_slack_ns, knobs),
        _gc_off(gc_disable, knobs),
    ):
        t0 = time.perf_counter_ns() + period_ns
        k = ticks = 0
        next_log = progress_every
        while k < n:
            deadline = t0 + k * period_ns
            woke = _wait_until(deadline, spin_ns)
            lateness[ticks] = woke - deadline
            ticks += 1
            k = _next_k(k, woke, t0, period_ns, skip_missed)
            if progress_every and k >= next_log:
                next_log += progress_every
                _log(f"timer loop: {k * period_s:.0f} / {duration_s:g} s")
    late = np.asarray(lateness[:ticks], dtype=np.int64)
    is_late = late > threshold_ns
    episodes = int(np.count_nonzero(is_late[1:] & ~is_late[:-1]) + int(is_late[0]))
    return {
        "period_s": period_s,
        "duration_s": duration_s,
        "late_threshold_s": late_threshold_s,
        "ticks": ticks,
        "skipped_deadlines": n - ticks,
        "late_ticks": int(is_late.sum()),
        "late_rate": float(is_late.mean()),
        "late_episodes": episodes,
        "lateness_us": percentiles_us(late),
        "skip_missed": skip_missed,
        "knobs": knobs,
    }


# ------------------------------------------------------------------------------------- ping-pong


def _zenoh_config(*, listen: str | None = None, connect: str | None = None, low_latency: bool = False):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([listen] if listen else []))
    conf.insert_json5("connect/endpoints", json.dumps([connect] if connect else []))
    if low_latency:
        # lowlatency transport requires QoS off (both sides must agree)
        conf.insert_json5("transport/unicast/lowlatency", "true")
        conf.insert_json5("transport/unicast/qos/enabled", "false")
    return conf


def _publisher_options(express: bool, realtime_priority: bool, congestion_control: str = "drop") -> dict:
    import zenoh

    cc = {"drop": zenoh.CongestionControl.DROP, "block": zenoh.CongestionControl.BLOCK}[congestion_control]
    opts: dict = {"express": express, "congestion_control": cc}
    if realtime_priority:
        opts["priority"] = zenoh.Priority.REAL_TIME
    return opts


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _pong_main(
    port: int, express: bool, realtime_priority: bool, low_latency: bool, congestion_control: str = "drop"
) -> int:
    """The echo side: republish every ping on PONG_KEY until stdin closes (or SIGTERM)."""
    import zenoh

    conf = _zenoh_config(listen=f"tcp/127.0.0.1:{port}", low_latency=low_latency)
    with zenoh.open(conf) as session:
        pub = session.declare_publisher(
            PONG_KEY, **_publisher_options(express, realtime_priority, congestion_control)
        )

        def echo(sample) -> None:
            pub.put(sample.payload)

        sub = session.declare_subscriber(PING_KEY, echo)
        print("READY", flush=True)
        try:
            while sys.stdin.buffer.read(4096):
                pass
        except (KeyboardInterrupt, OSError):
            pass
        finally:
            sub.undeclare()
            pub.undeclare()
    return 0


def _read_ready(proc: subprocess.Popen, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    assert proc.stdout is not None
    buf = b""
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            return False
        r, _, _ = select.select([proc.stdout], [], [], 0.05)
        if r:
            chunk = os.read(proc.stdout.fileno(), 256)
            if not chunk:
                return False
            buf += chunk
            if b"READY" in buf:
                return True
    return False


def _stop(proc: subprocess.Popen, timeout_s: float = 5.0) -> None:
    """Close the pong's stdin (it then exits cleanly), else terminate, else kill; always reap."""
    if proc.stdin is not None:
        with contextlib.suppress(OSError):
            proc.stdin.close()
    try:
        proc.wait(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.terminate()
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    if proc.stdout is not None:
        with contextlib.suppress(OSError):
            proc.stdout.close()


def zenoh_pingpong(
    period_s: float,
    duration_s: float,
    payload_bytes: int = 32,
    express: bool = True,
    realtime_priority: bool = True,
    low_latency: bool = False,
    *,
    congestion_control: str = "drop",
    skip_missed: bool = True,
    ready_timeout_s: float = 10.0,
    drain_s: float = 1.0,
    spin_s: float = 200e-6,
    progress: bool = False,
    on_pong_started: Callable[[subprocess.Popen], None] | None = None,
) -> dict:
    """Round-trip time of a Zenoh ping-pong paced at one ping per ``period_s``.

    Ping (this process) publishes on ``ddarm/bench/ping`` at absolute deadlines; a pong subprocess
    echoes on ``ddarm/bench/pong``; a callback subscriber here stamps each echo's arrival. Echoes not
    back within ``drain_s`` after the last ping count as lost; with ``congestion_control="drop"``
    (zenoh's default) zenoh itself drops messages it cannot queue within ~1 ms, so a VM stall shows
    as a burst of losses rather than as a long RTT (``"block"`` trades those for a longer tail). RTT
    percentiles are over the echoes received. Raises RuntimeError if the pong does not echo within
    ``ready_timeout_s``; the pong is always stopped and reaped before returning or raising.
    Pings are paced as ``bare_timer_loop`` paces its ticks (``skip_missed`` likewise).
    """
    import zenoh

    payload_bytes = max(payload_bytes, _HEADER.size)
    pad = bytes(payload_bytes - _HEADER.size)
    period_ns = int(round(period_s * 1e9))
    spin_ns = int(round(spin_s * 1e9))
    n = max(1, int(round(duration_s / period_s)))
    port = _free_port()
    cmd = [sys.executable, str(Path(__file__).resolve()), PONG_FLAG, "--port", str(port)]
    cmd += [] if express else ["--no-express"]
    cmd += [] if realtime_priority else ["--no-realtime-priority"]
    cmd += ["--low-latency"] if low_latency else []
    cmd += ["--congestion-control", congestion_control]

    rtt_ns = [-1] * n
    received = [0]
    warm_echo = threading.Event()
    lock = threading.Lock()

    def on_echo(sample) -> None:
        t = time.perf_counter_ns()
        kind, seq, t_sent = _HEADER.unpack_from(sample.payload.to_bytes())
        if kind == _MEASURED and seq < n:
            with lock:
                if rtt_ns[seq] < 0:
                    rtt_ns[seq] = t - t_sent
                    received[0] += 1
        else:
            warm_echo.set()

    errlog = tempfile.TemporaryFile()
    proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=errlog)
    pong_pid = proc.pid
    sent_seqs: list[int] = []
    try:
        if on_pong_started is not None:
            on_pong_started(proc)
        t_start = time.monotonic()
        if not _read_ready(proc, ready_timeout_s):
            try:
                why = f"exited with code {proc.wait(timeout=1.0)}"
            except subprocess.TimeoutExpired:
                why = f"was not ready within {ready_timeout_s:g} s"
            raise RuntimeError(f"zenoh pong (tcp/127.0.0.1:{port}) {why}{_stderr_tail(errlog)}")
        conf = _zenoh_config(connect=f"tcp/127.0.0.1:{port}", low_latency=low_latency)
        with zenoh.open(conf) as session:
            pub = session.declare_publisher(
                PING_KEY, **_publisher_options(express, realtime_priority, congestion_control)
            )
            sub = session.declare_subscriber(PONG_KEY, on_echo)
            try:
                # wait for the first echo: the connection and both declarations have propagated
                i = 0
                while not warm_echo.is_set():
                    if time.monotonic() - t_start > ready_timeout_s:
                        raise RuntimeError(
                            f"no echo from the zenoh pong within {ready_timeout_s:g} s "
                            f"(tcp/127.0.0.1:{port}){_stderr_tail(errlog)}"
                        )
                    if proc.poll() is not None:
                        raise RuntimeError(f"zenoh pong exited with {proc.returncode}{_stderr_tail(errlog)}")
                    pub.put(_HEADER.pack(_WARMUP, i, time.perf_counter_ns()) + pad)
                    i += 1
                    warm_echo.wait(0.02)
                if progress:
                    _log(f"zenoh ping-pong: pong ready after {time.monotonic() - t_start:.2f} s")
                progress_every = max(1, int(round(5.0 / period_s))) if progress else 0
                next_log = progress_every
                t0 = time.perf_counter_ns() + period_ns
                k = 0
                while k < n:
                    woke = _wait_until(t0 + k * period_ns, spin_ns)
                    pub.put(_HEADER.pack(_MEASURED, k, time.perf_counter_ns()) + pad)
                    sent_seqs.append(k)
                    k = _next_k(k, woke, t0, period_ns, skip_missed)
                    if progress_every and k >= next_log:
                        next_log += progress_every
                        _log(f"zenoh ping-pong: {k * period_s:.0f} / {duration_s:g} s")
                drain_until = time.monotonic() + drain_s
                while received[0] < len(sent_seqs) and time.monotonic() < drain_until:
                    time.sleep(0.005)
            finally:
                sub.undeclare()
                pub.undeclare()
    finally:
        _stop(proc)
        errlog.close()
    with lock:
        samples = [rtt_ns[i] for i in sent_seqs if rtt_ns[i] >= 0]
        lost_seqs = [i for i in sent_seqs if rtt_ns[i] < 0]
    sent, got = len(sent_seqs), len(samples)
    rtt = percentiles_us(samples)
    return {
        "period_s": period_s,
        "duration_s": duration_s,
        "payload_bytes": payload_bytes,
        "express": express,
        "realtime_priority": realtime_priority,
        "low_latency": low_latency,
        "congestion_control": congestion_control,
        "rtt_us": rtt,
        "one_way_est_us": {k: round(v / 2, 1) for k, v in rtt.items()},
        "sent": sent,
        "received": got,
        "lost": sent - got,
        "skipped_deadlines": n - sent,
        "pong_pid": pong_pid,
        "pong_returncode": proc.returncode,
        "lost_seqs": lost_seqs[:100],  # the first 100 lost sequence numbers
    }


def _stderr_tail(f) -> str:
    try:
        f.seek(0)
        text = f.read().decode(errors="replace").strip()
    except (OSError, ValueError):
        return ""
    return f"; pong stderr: {text[-1500:]}" if text else ""


# ------------------------------------------------------------------------------------------ main


def _what(what: str | Iterable[str]) -> list[str]:
    items = [w.strip().lower() for w in (what.split(",") if isinstance(what, str) else what)]
    items = [w for w in items if w]
    if items == ["all"]:
        items = ["timer", "zenoh"]
    bad = [w for w in items if w not in ("timer", "zenoh")]
    if bad or not items:
        raise ValueError(f"--what takes timer, zenoh or both (comma-separated), not {what!r}")
    return items


def main(
    period_s: float,
    duration_s: float,
    what: str | Iterable[str] = "timer,zenoh",
    *,
    timer_options: dict | None = None,
    zenoh_options: dict | None = None,
    progress: bool = True,
) -> dict:
    """Run the chosen baselines one after the other; returns {"period_s", "duration_s", "timer"?,
    "zenoh"?} with each function's dict. Progress on stderr; prints nothing on stdout (see
    ``format_table``)."""
    items = _what(what)
    out: dict = {"period_s": period_s, "duration_s": duration_s}
    if "timer" in items:
        if progress:
            _log(f"bare timer loop: {duration_s:g} s at {period_s * 1e3:g} ms …")
        out["timer"] = bare_timer_loop(period_s, duration_s, progress=progress, **(timer_options or {}))
    if "zenoh" in items:
        if progress:
            _log(f"zenoh ping-pong: {duration_s:g} s at {period_s * 1e3:g} ms …")
        out["zenoh"] = zenoh_pingpong(period_s, duration_s, progress=progress, **(zenoh_options or {}))
    return out


def format_table(result: dict) -> str:
    """A small Markdown table of main()'s result."""
    period_ms = result["period_s"] * 1e3
    lines = [
        f"System baseline, T = {period_ms:g} ms, {result['duration_s']:g} s each (µs)",
        "",
        "| measure | p50 | p90 | p99 | p99.9 | max | count |",
        "| :------ | --: | --: | --: | ----: | --: | :---- |",
    ]

    def row(name: str, p: dict, count: str) -> str:
        cells = " | ".join(f"{p[k]:.1f}" for k in ("p50", "p90", "p99", "p999", "max"))
        return f"| {name} | {cells} | {count} |"

    if "timer" in result:
        t = result["timer"]
        thr_ms = t["late_threshold_s"] * 1e3
        count = (
            f"{t['ticks']} ticks, {t['late_ticks']} > {thr_ms:g} ms late ({100 * t['late_rate']:.2f} %), "
            f"{t['late_episodes']} episodes"
        )
        count += f", {t['skipped_deadlines']} deadlines skipped" if t["skip_missed"] else ", catch-up"
        lines.append(row("timer wake-up lateness", t["lateness_us"], count))
    if "zenoh" in result:
        z = result["zenoh"]
        count = f"{z['received']}/{z['sent']} echoed, {z['lost']} lost, {z['skipped_deadlines']} skipped"
        lines.append(row("zenoh RTT", z["rtt_us"], count))
        lines.append(row("zenoh one-way (RTT/2)", z["one_way_est_us"], ""))
        opts = [f"{z['payload_bytes']} B"]
        opts += ["express"] if z["express"] else []
        opts += ["REAL_TIME priority"] if z["realtime_priority"] else []
        opts += ["lowlatency transport"] if z["low_latency"] else []
        opts += [f"congestion control {z['congestion_control']}"]
        lines.append("")
        lines.append(f"zenoh: peer mode, TCP loopback, {', '.join(opts)}")
    if "timer" in result:
        knobs = {k: v for k, v in result["timer"]["knobs"].items() if v not in (None, False)}
        if knobs:
            lines.append(f"timer knobs: {knobs}")
    return "\n".join(lines)


def _cli(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="bench/baseline.py", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--period", type=parse_period, default=0.002, help="control period: 2ms, 1ms, 500us, 0.002"
    )
    p.add_argument("--duration", type=parse_period, default=20.0, help="seconds per baseline (default 20)")
    p.add_argument("--what", default="timer,zenoh", help="timer, zenoh, or timer,zenoh (default)")
    p.add_argument("--late-threshold", type=parse_period, default=1e-3, help="late wake-up threshold (1ms)")
    p.add_argument("--timer-slack-ns", type=int, default=None, help="prctl(PR_SET_TIMERSLACK) for the loop")
    p.add_argument("--gc-disable", action="store_true", help="gc.disable() during the timer loop")
    p.add_argument("--cpu", type=int, default=None, help="pin the timer loop to this CPU")
    p.add_argument("--fifo", type=int, default=None, help="SCHED_FIFO priority for the timer loop")
    p.add_argument(
        "--catch-up",
        dest="skip_missed",
        action="store_false",
        help="after a stall, fire back to back through the missed deadlines (default: skip them)",
    )
    p.add_argument("--payload", type=int, default=32, help="ping payload bytes (default 32)")
    p.add_argument("--no-express", dest="express", action="store_false")
    p.add_argument("--no-realtime-priority", dest="realtime_priority", action="store_false")
    p.add_argument("--low-latency", action="store_true", help="zenoh lowlatency transport (QoS off)")
    p.add_argument(
        "--congestion-control",
        choices=("drop", "block"),
        default="drop",
        help="zenoh publishers' congestion control (default drop, zenoh's default)",
    )
    p.add_argument("--json", action="store_true", help="print the result as JSON instead of a table")
    p.add_argument(PONG_FLAG, action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.pong:
        return _pong_main(a.port, a.express, a.realtime_priority, a.low_latency, a.congestion_control)
    try:
        what = _what(a.what)
    except ValueError as e:
        p.error(str(e))
    result = main(
        a.period,
        a.duration,
        what,
        timer_options={
            "late_threshold_s": a.late_threshold,
            "timer_slack_ns": a.timer_slack_ns,
            "gc_disable": a.gc_disable,
            "cpu": a.cpu,
            "fifo": a.fifo,
            "skip_missed": a.skip_missed,
        },
        zenoh_options={
            "payload_bytes": a.payload,
            "express": a.express,
            "realtime_priority": a.realtime_priority,
            "low_latency": a.low_latency,
            "congestion_control": a.congestion_control,
            "skip_missed": a.skip_missed,
        },
    )
    print(json.dumps(result, indent=2) if a.json else format_table(result))
    return 0


if __name__ == "__main__":
    sys.exit(_cli())
