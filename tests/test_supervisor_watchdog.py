"""The supervisor's heartbeat watchdog on its own: times passed in, no transport, no clock."""

from supervisor.watchdog import WATCH_MARGIN_S, HeartbeatWatchdog


def watchdog() -> HeartbeatWatchdog:
    return HeartbeatWatchdog(heartbeat_period=0.02, heartbeat_timeout=0.15)


def test_a_peer_is_silent_only_past_the_limit_and_is_then_reported_with_its_latency():
    w = watchdog()
    w.heard("joint1", 10.0, watching=True)
    w.heard("plant", 10.1, watching=True)
    assert w.silent(10.149, 0.15) == []  # joint1 just within the limit
    [s] = w.silent(10.2, 0.15)
    assert s.node == "joint1" and abs(s.silence - 0.2) < 1e-9 and abs(s.counted - 0.2) < 1e-9
    detail = w.detail(s)
    assert detail["silence_ms"] == 200.0 and detail["detection_latency_ms"] == 180.0
    assert detail["heartbeat_timeout_ms"] == 150.0 and detail["watchdog_own_stalls"] == 0


def test_a_lost_peer_is_no_longer_watched():
    w = watchdog()
    w.heard("joint1", 10.0, watching=True)
    w.lost.add("joint1")
    assert w.silent(20.0, 0.15) == [] and w.wait(20.0, 0.15) == 0.15 / 4


def test_the_wait_ends_just_past_the_first_instant_a_peer_could_pass_the_limit_at_most_a_quarter():
    w = watchdog()
    assert w.wait(5.0, 0.15) == 0.15 / 4  # nobody watched yet
    w.heard("joint1", 10.0, watching=True)
    assert abs(w.wait(10.14, 0.15) - (0.01 + WATCH_MARGIN_S)) < 1e-9
    assert w.wait(10.0, 0.15) == 0.15 / 4
    assert w.wait(11.0, 0.15) == 0.0  # already past: never negative


def test_an_own_stall_is_counted_and_the_peers_silence_counts_from_its_end():
    w = watchdog()
    w.heard("joint1", 10.0, watching=True)
    assert not w.stalled(0.075, 10.075, 0.15)  # half the limit: not a stall
    assert w.stalled(0.5, 10.5, 0.15)
    assert w.own_stalls == 1 and w.longest_own_stall == 0.5 and w.stall_end == 10.5
    assert w.silent(10.6, 0.15) == []  # 0.6 s since its beat, but 0.1 s counted
    [s] = w.silent(10.7, 0.15)
    assert abs(s.silence - 0.7) < 1e-9 and abs(s.counted - 0.2) < 1e-9
    assert w.detail(s)["watchdog_own_longest_stall_ms"] == 500.0


def test_gaps_are_kept_only_while_watching_and_arm_starts_them_afresh():
    w = watchdog()
    w.heard("joint1", 1.0, watching=False)
    w.heard("joint1", 1.02, watching=False)
    assert w.gaps == {}
    w.heard("joint1", 1.05, watching=True)
    assert list(w.gaps) == ["joint1"] and abs(w.gaps["joint1"][0] - 0.03) < 1e-9
    w.stalled(1.0, 2.0, 0.15)
    w.arm()
    assert w.gaps == {} and w.own_stalls == 0 and w.longest_own_stall == 0.0
    assert w.last_seen == {"joint1": 1.05}  # the peers stay watched


def test_the_report_gives_each_peer_s_gap_percentiles_in_ms():
    w = watchdog()
    for i in range(11):
        w.heard("plant", i * 0.02, watching=True)
    report = w.report()
    assert report["period_ms"] == 20.0 and report["heartbeat_timeout_ms"] == 150.0
    assert report["gaps_ms"]["plant"]["n"] == 10 and report["gaps_ms"]["plant"]["p50"] == 20.0
    assert report["own_stalls"] == 0 and report["own_longest_stall_ms"] == 0.0


def test_a_heartbeat_that_arrived_before_the_newest_heard_says_nothing_new():
    wd = HeartbeatWatchdog(0.05, 0.15)
    wd.heard("plant", 10.0, True)
    wd.heard("plant", 10.05, True)
    wd.heard("plant", 10.02, True)  # taken after the newer one (a HEARTBEAT and a STATUS apart)
    assert wd.last_seen["plant"] == 10.05 and [round(g, 3) for g in wd.gaps["plant"]] == [0.05]
