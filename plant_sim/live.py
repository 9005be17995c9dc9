"""The plant's LIVE payloads (ddarm/live/plant, with --live only): no transport here.

Every N-th row k (`every`) goes out at sample k + 1, right after it (its period is over, its
commands are in by now in lockstep): true q, v at sample k, the six commands of tick k (τ taken,
hop latency, q_meas, saturated and fallback flags), the brakes, the stop, the late commands and
watchdog trips so far, each joint's fallbacks taken. A row past the plant record (a safe stop
runs on past its rows) carries no commands (τ NaN, latency −1).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from bus.node import Recorder
from bus.wire.messages import encode_live_plant


class LiveRows:
    """The row awaiting its commands, and the payload of each row the live view carries."""

    def __init__(self, every: int, counters: dict[str, int], fallbacks: np.ndarray):
        """Every `every`-th row; the node's counters (late_commands, watchdog_trips) and each
        joint's fallback commands taken, as they grow."""
        self.every, self.counters, self.fallbacks = every, counters, fallbacks
        self.held: tuple[int, float, np.ndarray, np.ndarray] | None = None  # (row, t s, q rad, v rad/s)

    def at_sample(
        self,
        k: int,
        sample: tuple[float, np.ndarray, np.ndarray],
        rec: Recorder | None,
        stop_k0: int | None,
        braked: np.ndarray,
        done: bool,
        now_ns: Callable[[], int],
    ) -> bytes | None:
        """At sample k = (time s, q, v): the LIVE of row k − 1 if it is one the live view carries
        (`row`), else None; and hold row k's state if it is one."""
        payload = self.row(k, rec, stop_k0, braked, done, now_ns)
        if k % self.every == 0:
            self.held = (k, *sample)
        return payload

    def row(
        self,
        k: int,
        rec: Recorder | None,
        stop_k0: int | None,
        braked: np.ndarray,
        done: bool,
        now_ns: Callable[[], int],
    ) -> bytes | None:
        """The LIVE of the held row if it is row k − 1 (its period is over: sample k is due, or
        the run ended at k), else None; the row is let go either way. stop_k0: the tick a safe
        stop began at (the plant record ends there), None without one; braked: the brakes
        engaged; done: the run is."""
        held, self.held = self.held, None
        if held is None or held[0] != k - 1:
            return None
        row, row_time, q_row, v_row = held
        if rec is not None and row < rec.n and not (stop_k0 is not None and row > stop_k0):
            tau, latency = rec["tau"][row], rec["cmd_latency_ns"][row]
            q_meas, saturated, fallback = rec["q_meas"][row], rec["saturated"][row], rec["fallback"][row]
        else:  # past the record (a safe stop runs on past its rows): no commands are taken
            tau, latency = np.full(6, math.nan), np.full(6, -1)
            q_meas, saturated, fallback = q_row, np.zeros(6), np.zeros(6)
        return encode_live_plant(
            row,
            row_time,
            now_ns(),
            q_row,
            v_row,
            tau,
            latency,
            braked,
            stop_k0 is not None,
            done,
            self.counters["late_commands"],
            self.counters["watchdog_trips"],
            q_meas=q_meas,
            saturated=saturated == 1.0,  # (NaN: not in yet)
            fallback=fallback == 1.0,
            fallbacks=self.fallbacks,
        )
