"""bench/shortest_period.py's raw histograms: the bare timer loop's wake-ups, and our runs'
sample → applied summed over the runs (the benchmark's figures themselves are not tested here)."""

from __future__ import annotations

import numpy as np
import pytest

from bench.shortest_period import summed_histograms, timer_floor
from supervisor.telemetry import histogram


def test_the_runs_histograms_sum_bin_by_bin_and_refuse_other_edges():
    a, b = histogram(np.array([2_000, 150_000, 150_500])), histogram(np.array([150_000, 9_000_000]))
    total = summed_histograms([a, b])
    assert total is not None and total["edges_us"] == a["edges_us"]
    assert total["counts"] == (np.array(a["counts"]) + np.array(b["counts"])).tolist()
    assert sum(total["counts"]) == 5 and summed_histograms([]) is None
    with pytest.raises(ValueError):
        summed_histograms([a, {"edges_us": a["edges_us"][:-1], "counts": a["counts"][:-1]}])


def test_the_timer_loop_counts_every_wake_up_it_paces():
    timer = timer_floor(0.002, 0.05)  # 25 periods, this process's scheduler as it is
    assert sum(timer["histogram"]["counts"]) == 25
    assert 0 <= timer["late_p50_us"] <= timer["late_p99_us"] and 0 <= timer["cpu_share"] <= 1
