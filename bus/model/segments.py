"""Trajectory segments: what the supervisor sends ahead of time and each joint evaluates.

A segment is one polynomial of degree ≤ 5 for one joint, in local time τ = t − t_start (s):

    q(τ) = Σ_{i=0..5} c_i τ^i            rad
    v(τ) = Σ_{i=1..5} i c_i τ^(i−1)      rad/s
    a(τ) = Σ_{i=2..5} i(i−1) c_i τ^(i−2) rad/s²

valid on 0 ≤ τ < duration. Straight lines (c_2..c_5 = 0), the fifth-order corner blends and
rest-to-rest quintics are all of this form, so one message type and one evaluator cover every
trajectory (as CiA 402 interpolated-position mode sends polynomial setpoints). Before the first
segment a joint holds the first segment's start; after the last it holds the last segment's end
at rest. t is trajectory time (t = 0 is the start of scoring); the settling period has t < 0.
"""

from __future__ import annotations

import bisect
import math
from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class Segment:
    """One joint's polynomial piece. joint: 0-based index; t_start, duration in s; coeffs c_0..c_5."""

    joint: int
    t_start: float
    duration: float
    coeffs: tuple[float, float, float, float, float, float]

    def at(self, tau: float) -> tuple[float, float, float]:
        """(q, v, a) at local time tau (s), by Horner's rule."""
        c0, c1, c2, c3, c4, c5 = self.coeffs
        q = c0 + tau * (c1 + tau * (c2 + tau * (c3 + tau * (c4 + tau * c5))))
        v = c1 + tau * (2 * c2 + tau * (3 * c3 + tau * (4 * c4 + tau * 5 * c5)))
        a = 2 * c2 + tau * (6 * c3 + tau * (12 * c4 + tau * 20 * c5))
        return q, v, a

    @property
    def t_end(self) -> float:
        return self.t_start + self.duration


class SegmentTable:
    """The segments of one joint, in time order, evaluated at any trajectory time.

    Segments must be contiguous (each starts where the previous ends, to 1 µs).
    `evaluate(t)` returns (q_d, v_d, a_d); it allocates nothing and is safe in the loop.
    """

    def __init__(self, segments: Sequence[Segment]):
        if not segments:
            raise ValueError("a joint needs at least one segment")
        self.segments = sorted(segments, key=lambda s: s.t_start)
        for prev, nxt in zip(self.segments, self.segments[1:], strict=False):
            if abs(prev.t_end - nxt.t_start) > 1e-6:  # 1 µs: float32 segment times on CAN
                raise ValueError(
                    f"joint {prev.joint + 1}: segment at t={nxt.t_start} s does not start where "
                    f"the previous ends (t={prev.t_end} s)"
                )
        self._starts = [s.t_start for s in self.segments]
        first, last = self.segments[0], self.segments[-1]
        self._q_first = first.at(0.0)[0]
        self._q_last = last.at(last.duration)[0]
        self._piece = self._piece_at(self._starts[0])  # the piece of the last evaluate (`_piece_at`)

    @property
    def t_end(self) -> float:
        return self.segments[-1].t_end

    def evaluate(self, t: float) -> tuple[float, float, float]:
        """Desired (q_d rad, v_d rad/s, a_d rad/s²) at trajectory time t (s): before the first
        segment its start at rest, after the last its end at rest, else the polynomial of the
        segment t falls in at τ = t − t_start, by Horner's rule as `Segment.at` (the same
        arithmetic, inline: a joint evaluates once a tick, and each call it makes finds its
        caches cold). The piece of the last call is kept: the next tick's t is nearly always in
        it; when not, it is found again (`_piece_at`)."""
        lo, hi, t_start, coeffs, held = self._piece
        if not lo <= t < hi:
            lo, hi, t_start, coeffs, held = self._piece = self._piece_at(t)
        if coeffs is None:
            return held
        tau = t - t_start
        c0, c1, c2, c3, c4, c5 = coeffs
        q = c0 + tau * (c1 + tau * (c2 + tau * (c3 + tau * (c4 + tau * c5))))
        v = c1 + tau * (2 * c2 + tau * (3 * c3 + tau * (4 * c4 + tau * 5 * c5)))
        a = 2 * c2 + tau * (6 * c3 + tau * (12 * c4 + tau * 20 * c5))
        return q, v, a

    def piece(self) -> tuple[float, float, float, tuple[float, ...] | None, tuple[float, float, float]]:
        """The piece of the last `evaluate` (or the first), as `_piece_at` gives it."""
        return self._piece

    def _piece_at(
        self, t: float
    ) -> tuple[float, float, float, tuple[float, ...] | None, tuple[float, float, float]]:
        """The piece of the trajectory t is in, as (lo, hi, t_start, coeffs, held): on
        lo ≤ t < hi the segment starting at t_start with `coeffs` (segment i from its start to the
        next one's, as bisect over the starts picks it), or before the first / from the last's
        end on, coeffs None and `held` (q, 0, 0)."""
        starts, end = self._starts, self.segments[-1].t_end
        if t < starts[0]:
            return -math.inf, starts[0], 0.0, None, (self._q_first, 0.0, 0.0)
        if t >= end:
            return end, math.inf, 0.0, None, (self._q_last, 0.0, 0.0)
        i = bisect.bisect_right(starts, t) - 1
        seg = self.segments[i]
        hi = starts[i + 1] if i + 1 < len(starts) else end
        return starts[i], hi, seg.t_start, seg.coeffs, (0.0, 0.0, 0.0)
