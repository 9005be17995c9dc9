"""Bus load of the CAN links: bits per tick from the DBC (worst-case bit stuffing), and measured
from a run's candump log.

Frame length on the wire, standard 11-bit id, n data bytes (ISO 11898-1):

  classic CAN:  47 + 8n bits, of which the 34 + 8n from start-of-frame to the end of the CRC are
                stuffed; worst case one stuff bit per 4 after the first: ⌊(34 + 8n − 1)/4⌋.
                8 bytes → 111 + 24 = 135 bits = 135 µs at 1 Mbit/s (the interframe space of 3 bits
                included).
  CAN FD (BRS): arbitration at the nominal rate — SOF, id, RRS, IDE, FDF, res, BRS (17 bits,
                ⌊16/4⌋ = 4 stuff bits) and ACK, delimiters, EOF, IFS (12 bits); data phase at
                the data rate — ESI, DLC, 8n data bits with dynamic stuffing ⌊(5 + 8n − 1)/4⌋,
                stuff count 4, CRC 17 (n ≤ 16) or 21 bits with a fixed stuff bit every 4
                (⌈CRC/4⌉ + 1 more), CRC delimiter.

A tick's frames per link and scheme (CT/RCT: the joints' states and the torques ride the
fieldbus; IJC needs no dynamics server, so no fieldbus traffic per tick; every scheme has the
encoder samples and commands on the wiring):
"""

from __future__ import annotations

import math
import re
from collections import defaultdict
from pathlib import Path
from typing import Any

from bus.can.frames import FrameCodec
from bus.errors import ProtocolError
from bus.model.config import FIELDBUS, WIRING

NOMINAL_BITRATE = 1_000_000
DATA_BITRATE = 5_000_000


def classic_frame_bits(n: int) -> int:
    return 47 + 8 * n + (34 + 8 * n - 1) // 4


def fd_frame_bits(n: int) -> tuple[int, int]:
    """(bits at the nominal rate, bits at the data rate) of a CAN FD frame with BRS."""
    crc = 17 if n <= 16 else 21
    data_phase = 1 + 4 + 8 * n + (5 + 8 * n - 1) // 4 + 4 + crc + math.ceil(crc / 4) + 1 + 1
    return 17 + 4 + 12, data_phase


def frame_time_s(n: int, fd: bool, nominal: int = NOMINAL_BITRATE, data: int = DATA_BITRATE) -> float:
    """Worst-case time on the wire of one frame with n data bytes, s."""
    if not fd:
        return classic_frame_bits(n) / nominal
    a, d = fd_frame_bits(n)
    return a / nominal + d / data


def tick_frames(codec: FrameCodec, link: str, uses_dynamics: bool) -> list[Any]:
    """The DBC messages one tick sends on `link` ("fieldbus" or "wiring")."""
    if link == WIRING:
        return [*codec.encoder, *codec.command]
    return [*codec.state, *codec.torque] if uses_dynamics else []


def budget(codec: FrameCodec, link: str, uses_dynamics: bool, period: float) -> dict[str, Any]:
    """Frames, bits and time per tick and load at the nominal bit rate, worst-case stuffing."""
    msgs = tick_frames(codec, link, uses_dynamics)
    t = sum(frame_time_s(msg.length, codec.fd) for msg in msgs)
    bits = sum(
        classic_frame_bits(msg.length) if not codec.fd else sum(fd_frame_bits(msg.length)) for msg in msgs
    )
    return {
        "frames": len(msgs),
        "bits": bits,
        "bus_time_us": round(t * 1e6, 1),
        "load": round(t / period, 3),
    }


def budget_table(periods: tuple[float, ...] = (0.002, 0.001)) -> str:
    """Markdown table of the per-tick budget of every link, frame format and period, from the DBCs."""
    rows = [
        "| link | frames | schemes | frames/tick | bits/tick | bus time/tick (µs) | "
        + " | ".join(f"load at T = {p * 1e3:g} ms" for p in periods)
        + " |",
        "| --- | --- | --- | ---: | ---: | ---: | " + " | ".join("---:" for _ in periods) + " |",
    ]
    for fd in (False, True):
        codec = FrameCodec(fd)
        kind = "CAN FD (BRS 1/5 Mbit/s)" if fd else "classic (1 Mbit/s)"
        for link, uses_dyn, schemes in (
            (FIELDBUS, True, "CT, RCT"),
            (FIELDBUS, False, "IJC"),
            (WIRING, True, "all"),
        ):
            b = [budget(codec, link, uses_dyn, p) for p in periods]
            loads = " | ".join(f"{x['load'] * 100:.0f} %" for x in b)
            rows.append(
                f"| {link} | {kind} | {schemes} | {b[0]['frames']} | {b[0]['bits']} | "
                f"{b[0]['bus_time_us']:g} | {loads} |"
            )
    return "\n".join(rows)


def format_run_load(can_bus_load: dict[str, Any], period: float) -> str:
    """The bus-load lines `ddarm run` prints for a run with CAN links."""
    lines = [
        f"CAN bus load at T = {period * 1e3:g} ms (worst-case bit stuffing; measured from the candump log)"
    ]
    for link, info in can_bus_load.items():
        m = info["measured"]
        per_scheme = ", ".join(
            f"{s} {b['frames']} frames {b['load'] * 100:.0f} %" for s, b in info["budget_per_tick"].items()
        )
        lines.append(
            f"  {link} ({info['frames']}): budget per tick {per_scheme}; measured mean "
            f"{m['mean_load'] * 100:.1f} %, busiest tick {m['busiest_tick_us']:g} µs "
            f"({m['busiest_tick_load'] * 100:.0f} %), {m['frames']} frames; log {info['log']}"
        )
    return "\n".join(lines)


_LOG_LINE = re.compile(
    r"^\((?P<ts>[\d.]+)\)\s+\S+\s+(?P<id>[0-9A-Fa-f]+)#(?P<fd>#[0-9A-Fa-f])?(?P<data>[0-9A-Fa-f]*)"
)


def measured(log_path: Path, codec: FrameCodec, period: float, n_ticks: int) -> dict[str, Any]:
    """Load of one link from its candump log: frames bucketed by the tick they carry (segments,
    which carry none, in the setup phase), worst-case stuffing; mean over `n_ticks` ticks and the
    busiest tick. A run of several schemes logs them all: mean and max are over the whole log."""
    per_tick: dict[int, float] = defaultdict(float)
    setup_s, frames, total_s = 0.0, 0, 0.0
    run = 0
    last_tick = -1
    for line in log_path.read_text().splitlines():
        match = _LOG_LINE.match(line)
        if match is None:
            continue
        frame_id, data = int(match["id"], 16), bytes.fromhex(match["data"])
        t = frame_time_s(len(data), match["fd"] is not None)
        frames += 1
        total_s += t
        try:
            msg, values = codec.decode(frame_id, data)
        except (KeyError, ProtocolError):
            msg = None
        if msg is None or msg.name.startswith("SEGMENT"):
            setup_s += t
            continue
        tick = int(values["Tick"])
        if tick + 16 < last_tick:  # the next scheme's run started from tick 0 (a run's own frames
            # arrive at most a few ticks out of order; a run has more than 16 ticks)
            run += 1
        last_tick = tick
        per_tick[run * 65536 + tick] += t
    busiest = max(per_tick.values(), default=0.0)
    ticks = max(n_ticks, 1)
    return {
        "frames": frames,
        "mean_load": round((total_s - setup_s) / (ticks * period), 3),
        "busiest_tick_us": round(busiest * 1e6, 1),
        "busiest_tick_load": round(busiest / period, 3),
        "setup_frames_time_ms": round(setup_s * 1e3, 2),
    }
