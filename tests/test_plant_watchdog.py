"""The amplifier watchdog's rules on their own (plant_sim.watchdog): ticks and events in, trips out."""

import numpy as np

from plant_sim.watchdog import AmplifierWatchdog

FREE = np.zeros(6, dtype=bool)


def lockstep_ticks(
    wd: AmplifierWatchdog, unusable_per_tick: list[set[int]], braked=FREE
) -> dict[int, list[int]]:
    """Run ticks 0, 1, … with the given axes' inputs unusable; {tick k: axes due after period k−1}."""
    due = {}
    for k, bad in enumerate(unusable_per_tick):
        wd.new_tick()
        for j in range(6):
            if j in bad:
                wd.unusable(j)
            else:
                wd.usable(j, k)
        axes = wd.lockstep(k + 1, braked)
        for j in axes:
            wd.trip(j, k + 1)
        due[k + 1] = axes
    return due


def test_lockstep_trips_after_m_consecutive_unusable_ticks():
    wd = AmplifierWatchdog(3)
    due = lockstep_ticks(wd, [set(), {2}, {2}, {2}, set()])
    assert due == {1: [], 2: [], 3: [], 4: [2], 5: []}
    assert wd.trips == {"3": 4}


def test_lockstep_a_usable_tick_restarts_the_count():
    wd = AmplifierWatchdog(3)
    due = lockstep_ticks(wd, [{1}, {1}, set(), {1}, {1}])
    assert all(axes == [] for axes in due.values()) and wd.trips == {}


def test_lockstep_never_trips_a_braked_axis_nor_when_disarmed():
    braked = np.array([False, True, False, False, False, False])
    wd = AmplifierWatchdog(2)
    assert lockstep_ticks(wd, [{1}, {1}, {1}], braked) == {1: [], 2: [], 3: []}
    off = AmplifierWatchdog(0)
    assert lockstep_ticks(off, [{0}] * 5) == {k: [] for k in range(1, 6)}


def test_realtime_trips_after_more_than_m_on_time_samples_since_the_newest_usable_command():
    m = 4
    wd = AmplifierWatchdog(m)
    braked = FREE.copy()
    due_at = {}
    for k in range(20):
        wd.sample(on_time=True)
        for j in wd.realtime(k, braked):
            wd.trip(j, k)
            braked[j] = True  # the caller brakes it
            due_at[j] = k
        for j in range(6):
            if j != 3 or k <= 10:  # joint 4 goes silent after its command of tick 10
                wd.usable(j, k)
    assert due_at == {3: 10 + m + 1} and wd.trips == {"4": 10 + m + 1}


def test_realtime_overrun_samples_do_not_count():
    m = 4
    wd = AmplifierWatchdog(m)
    for k in range(5):
        wd.sample(on_time=True)
        assert wd.realtime(k, FREE) == []
        for j in range(6):
            wd.usable(j, k)
    for k in range(5, 35):  # a host stall: 30 samples caught up late, no command meanwhile
        wd.sample(on_time=False)
        assert wd.realtime(k, FREE) == []
    for k in range(35, 35 + m):  # m on-time samples after the newest command (tick 4): not yet
        wd.sample(on_time=True)
        assert wd.realtime(k, FREE) == []
    wd.sample(on_time=True)
    assert wd.realtime(35 + m, FREE) == list(range(6))  # the (m+1)-th one: all six are due


def test_realtime_samples_not_yet_reported_count_as_on_time_and_braked_axes_are_skipped():
    m = 3
    wd = AmplifierWatchdog(m)
    wd.newest_usable[:] = [30, 30, 30, 29, 30, 30]
    assert wd.realtime(30 + m, FREE) == [3]  # joint 4's newest is 29: more than m since
    braked = np.array([False, False, False, True, False, False])
    assert wd.realtime(30 + m, braked) == []
    assert AmplifierWatchdog(0).realtime(100, FREE) == []
    assert wd.trips == {}  # nothing recorded until the caller says it tripped
