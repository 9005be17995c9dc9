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


def test_the_other_bounds_sum_the_groups_budget_and_say_which_cannot_be_predicted(tmp_path):
    from bench.other_bounds import budget, format_bounds, predicts

    counted = budget([{"budget_misses": 1, "computed": 1000}, {"budget_misses": 0, "computed": 1000}])
    assert counted == {"misses": 1, "computed": 2000, "share": 0.0005, "met": True}
    assert not budget([{"budget_misses": 3, "computed": 1000}])["met"]
    (tmp_path / "summary.json").write_text('{"outcome": "safe_stop"}')
    unpredicted = predicts([str(tmp_path)])  # (no completed run: nothing to compare)
    assert unpredicted == {"predicted": False, "error": "no completed run among those given"}
    group = {"link": "mq", "trajectory": "T1", "period_ms": 2.0}
    tick = {"calls": 10, "rounds": [(6.0, 8.0)], "median_p99_us": 8.0, "met": True}
    tick.update(bare_p99_us=7.0, floor_p99_us=6.5)
    speed = {"trajectory": "T1", "ms_a_tick": 1.2, "outcome": "completed", "met": False}
    table = format_bounds(
        [{**group, "dynamics_budget": counted, "lockstep_predicts": unpredicted}],
        {"dynamics_tick": tick, "lockstep_speed": speed},
    )
    row = "| mq | T1 | 2 | 1 of 2000 (0.050 %) met | no completed run among those given **not met** |"
    assert row in table
    assert "median of 1 p99s 8.0 µs (≤ 10: met)" in table and "1.200 ms of wall time a tick" in table
    assert "2× faster than real time at 2 ms: **not met**" in table


def test_a_groups_floor_is_the_mean_of_the_floors_before_and_after_its_runs():
    from bench.shortest_period import bracketed

    def chain(p50: float, latencies_ns: list[int]) -> dict:
        hist = histogram(np.array(latencies_ns))
        return {"p50_us": p50, "p99_us": 2 * p50, "late_share": 0.0, "cpu_share": 0.1, "histogram": hist}

    before = {**chain(200.0, [200_000]), "with_compute": chain(180.0, [180_000])}
    after = {**chain(140.0, [140_000, 141_000]), "with_compute": chain(190.0, [190_000])}
    fl = bracketed(before, after)
    assert (fl["p50_us"], fl["p99_us"], fl["cpu_share"]) == (170.0, 340.0, 0.1)
    assert fl["with_compute"]["p50_us"] == 185.0 and "with_compute_physics" not in fl
    assert sum(fl["histogram"]["counts"]) == 3  # both floors' samples
    assert fl["before"] is before and fl["after"] is after
