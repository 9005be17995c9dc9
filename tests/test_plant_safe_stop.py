"""The safe stop's state machine on its own (plant_sim.safe_stop): velocities and ticks in, the
axes to brake and the stop's completion out; one test per brake cause."""

import dataclasses

import numpy as np
import pytest

from bus.model.config import SimConfig
from plant_sim.safe_stop import SAG_WINDOW, SLOW_WINDOW, SafeStop, stop_ids

SIM = SimConfig()
T, H = SIM.period, SIM.physics_substep
REST = SIM.safety.rest_velocity
K0 = 100


def new_stop(sim=SIM, substep=0, tripped=None) -> SafeStop:
    return SafeStop(sim, "test", K0, substep, stop_ids(5_000, 2_000), tripped or {})


def sample(stop: SafeStop, k: int, v, braked, q=None) -> list[int]:
    """Sample k as the plant shell feeds it: recorded, then checked; the axes it brakes engage."""
    v = np.asarray(v, dtype=float)
    q = np.full(6, 0.1) if q is None else np.asarray(q, dtype=float)
    stop.record_sample(k, q, v, q)
    brake = stop.check(k, v, braked.copy(), q_lock=q, q=q)
    braked[brake] = True
    return brake


def test_rest_at_the_stop_sample_and_within_a_period():
    stop, braked = new_stop(), np.zeros(6, dtype=bool)
    assert stop.status["braked_tick"] == [None] * 6 and "complete_tick" not in stop.status
    v = np.full(6, 0.5)
    v[2] = REST / 2
    assert sample(stop, K0, v, braked) == [2]
    assert stop.brake_cause[2] == "rest" and stop.braked_tick[2] == K0
    braked[4] = True  # the plant braked axis 5 within period K0 (it went through rest)
    assert sample(stop, K0 + 1, v * 0.5, braked, q=np.full(6, 0.3)) == []
    assert stop.brake_cause[4] == "rest" and stop.braked_tick[4] == K0  # the period's tick
    assert stop.status["braked_tick"][4] == K0  # the status follows
    assert not stop.complete


def test_driven_an_axis_never_slower_than_at_the_stop_for_a_sag_window():
    stop, braked = new_stop(), np.zeros(6, dtype=bool)
    sag = round(SAG_WINDOW / T)
    for i in range(sag + 1):
        v = np.full(6, 0.5 * 0.8**i)  # the damping takes these off
        v[0] = 0.5 + 0.01 * i  # gravity outdoes it on axis 1
        brake = sample(stop, K0 + i, v, braked)
        assert (brake == [0]) == (i == sag), i
    assert stop.brake_cause[0] == "driven" and stop.braked_tick[0] == K0 + sag


def test_driven_an_axis_that_keeps_above_slow_fraction_for_a_slow_window():
    stop, braked = new_stop(), np.zeros(6, dtype=bool)
    slow = round(SLOW_WINDOW / T)
    for i in range(slow + 1):
        v = np.full(6, 0.5)  # the other axes: held below the start, not sagging, braked at the end
        v[1:] = 0.49
        v[0] = 0.5 * (1 - 0.001 * (i + 1))  # below its start (no sag), but barely slowing
        brake = sample(stop, K0 + i, v, braked)
        assert (0 in brake) == (i == slow), i
    assert stop.brake_cause[0] == "driven" and stop.braked_tick[0] == K0 + slow


@pytest.mark.parametrize("substep", [0, 2])
def test_timeout_brakes_every_axis_still_moving_then_completes_once_they_hold(substep):
    safety = dataclasses.replace(SIM.safety, stop_timeout=0.02)
    sim = dataclasses.replace(SIM, safety=safety)
    stop, braked = new_stop(sim, substep), np.zeros(6, dtype=bool)
    n = 10 + (1 if substep else 0)  # (k − k0)·T − substep·h ≥ stop_timeout
    for i in range(n + 1):
        brake = sample(stop, K0 + i, np.full(6, 0.5 * 0.9**i), braked)
        assert brake == (list(range(6)) if i == n else []), i
    assert stop.brake_cause == ["timeout"] * 6 and stop.timed_out and not stop.complete
    assert sample(stop, K0 + n + 1, np.full(6, 0.5 * REST), braked) == []  # the brakes hold
    st = stop.status
    assert stop.complete and st["complete_tick"] == K0 + n + 1 and st["timed_out"]
    assert st["duration_s"] == pytest.approx((n + 1) * T - substep * H)
    assert st["q_at_brake"] == [0.1] * 6 and st["q_end"] == [0.1] * 6
    assert st["stop_received_ns"] == 5_000 and st["detect_to_plant_ns"] == 3_000


def test_a_full_stop_record_times_the_stop_out_and_completes_it():
    stop, braked = new_stop(), np.zeros(6, dtype=bool)
    assert stop.rec is not None
    last = K0 + stop.rec.n - 1
    for k in range(K0, last + 1):
        sample(stop, k, np.full(6, 0.5), braked)  # never slowing: driven axes brake early
    assert stop.complete and stop.status["complete_tick"] == last  # (driven at the sag window)


def test_watchdog_brakes_before_the_stop_are_kept_and_the_rest_complete_it():
    stop, braked = new_stop(tripped={3: (42, 0.25)}), np.zeros(6, dtype=bool)
    braked[3] = True
    assert stop.brake_cause[3] == "watchdog" and stop.status["braked_tick"][3] == 42
    assert sample(stop, K0, np.full(6, REST / 2), braked) == [0, 1, 2, 4, 5]
    assert stop.complete and stop.status["complete_tick"] == K0
    assert stop.status["q_at_brake"][3] == 0.25 and stop.status["brake_cause"][3] == "watchdog"
    assert stop.rec is not None and stop.rec["braked"][0].all()  # the brakes as period K0 starts


def test_a_stop_in_the_warm_start_is_complete_at_once_and_one_in_error_says_so():
    q0 = np.array([0.1, -0.2, 0.3, 0.0, 0.5, -0.4])
    stop = SafeStop.in_warm_start(SIM, "test", stop_ids(7, None), q0)
    st = stop.status
    assert stop.complete and stop.rec is None and st["complete_tick"] == 0 and st["duration_s"] == 0.0
    assert st["brake_cause"] == ["warm_start"] * 6 and st["q_end"] == q0.tolist()
    assert "warm start" in st["note"] and "detected_ns" not in st
    err = SafeStop.in_error_status("boom", 12, q0)
    assert err["complete_tick"] == err["started_tick"] == 12 and "ERROR" in err["note"]
