"""KPI monitor (Eq. 8-10) against hand-worked sequences: drops (k > 0), clock offset, stale, out of order."""

import math

import pytest

from uav_agent.kpi import DUPLICATE, FAILED, FOLLOW_WINDOW_S, FRESH, OUT_OF_ORDER, STALE, KpiMonitor


def cmd(seq, t_gen, t_capture, status="ok"):
    return {
        "u": [9.81, 0, 0],
        "cmd_seq": seq,
        "t_gen": t_gen,
        "state_seq": seq,
        "t_capture": t_capture,
        "echo": 1,
        "solve_ms": 1.0,
        "status": status,
    }


# The edge clock runs 100 s ahead of the UAV's: t_edge = t_uav + 100 (offset = +100).
OFF = 100.0


def test_hand_worked_sequence_with_drops_and_offset():
    m = KpiMonitor(t_exec=0.05, latency="downlink")
    # u1 generated at edge 110.000 (uav 10.000), arrives 10.030; answers a state captured at 9.990
    v, s1 = m.on_command(10.030, cmd(1, 110.000, 9.990), speed=0.5, offset=OFF)
    assert v == FRESH and s1.l_c is None and s1.e is None and s1.l_loop == pytest.approx(0.040)
    # u2 arrives 10.080: k = 0, l_c = 0.050, l_d = 10.080 - 10.050 = 0.030
    _, s2 = m.on_command(10.080, cmd(2, 110.050, 10.040), speed=0.6, offset=OFF)
    assert (s2.k, s2.l_c, s2.l_d, s2.v) == (0, pytest.approx(0.05), pytest.approx(0.03), 0.5)
    assert s2.e_c == pytest.approx(0.5 * 0.05) and s2.e_d == pytest.approx(0.5 * 0.03)
    assert s2.e == pytest.approx((0.025 + 0.015) / 2)
    # u3, u4 lost; u5 generated 110.200 arrives 10.260: k = 2
    # l_c = 10.260 - 10.080 = 0.180; l_d = 10.260 - 10.200 + 0.05 * 2 = 0.160; v = speed at u2 = 0.6
    _, s5 = m.on_command(10.260, cmd(5, 110.200, 10.190), speed=0.4, offset=OFF)
    assert s5.k == 2
    assert s5.l_c == pytest.approx(0.180) and s5.l_d == pytest.approx(0.160)
    assert s5.e_c == pytest.approx(0.6 * 0.180) and s5.e_d == pytest.approx(0.6 * 0.160)
    assert s5.e == pytest.approx(0.6 * (0.18 + 0.16) / 2)
    assert m.e_window == pytest.approx((s2.e + s5.e) / 2)


def test_loop_latency_needs_no_clock_sync():
    """latency="loop": e_d = v (t'_i - t_capture + t_exec k), identical whatever the clocks' offset."""
    results = []
    for off in (0.0, 3600.0, -52.5):
        m = KpiMonitor(t_exec=0.05, latency="loop")
        m.on_command(10.03, cmd(1, 10.0 + off, 9.99), speed=0.5, offset=None)
        _, s = m.on_command(10.33, cmd(3, 10.1 + off, 10.04), speed=0.5, offset=None)
        results.append(s)
    for s in results:
        assert s.k == 1 and s.l_loop == pytest.approx(0.29)
        assert s.l_d is None  # no time-sync sample: Eq. 9 unknown
        assert s.e_d == pytest.approx(0.5 * (0.29 + 0.05))
        assert s.e == pytest.approx(0.5 * (0.30 + 0.34) / 2)


def test_downlink_latency_sees_offset_and_falls_back_without_sync():
    m = KpiMonitor(latency="downlink", stale_bound=1.0)
    m.on_command(1.0, cmd(1, 50.95, 0.9), speed=1.0, offset=50.0)
    _, s = m.on_command(1.1, cmd(2, 51.0, 0.95), speed=1.0, offset=50.0)
    assert s.l_d == pytest.approx(0.1) and s.e_d == pytest.approx(0.1)
    _, s = m.on_command(1.2, cmd(3, 51.1, 1.05), speed=1.0, offset=None)
    assert s.l_d is None and s.e_d == pytest.approx(1.2 - 1.05)  # loop fallback


def test_out_of_order_duplicate_failed_count_as_dropped():
    m = KpiMonitor(t_exec=0.05)
    m.on_command(1.00, cmd(1, 0, 0.98), 1.0)
    m.on_command(1.05, cmd(3, 0, 1.03), 1.0)  # 2 is late
    v, s = m.on_command(1.06, cmd(2, 0, 0.99), 1.0)
    assert (v, s) == (OUT_OF_ORDER, None)
    v, s = m.on_command(1.07, cmd(3, 0, 1.03), 1.0)
    assert (v, s) == (DUPLICATE, None)
    v, s = m.on_command(1.10, cmd(4, 0, 1.08, status="failed"), 1.0)
    assert (v, s) == (FAILED, None)
    v, s = m.on_command(1.15, cmd(5, 0, 1.13), 1.0)
    assert v == FRESH and s.k == 1 and s.l_c == pytest.approx(0.10)  # since u3, the last valid one
    assert m.counts == {FRESH: 3, STALE: 0, OUT_OF_ORDER: 1, DUPLICATE: 1, FAILED: 1}


def test_stale_command_still_feeds_the_window():
    m = KpiMonitor(t_exec=0.05, stale_bound=0.2)
    m.on_command(1.0, cmd(1, 0, 0.95), 0.5)
    v, s = m.on_command(1.05, cmd(2, 0, 0.80), 0.5)  # state 250 ms old
    assert v == STALE and s is not None and s.l_loop == pytest.approx(0.25)
    assert s.e == pytest.approx(0.5 * (0.05 + 0.25) / 2)
    assert m.n_samples == 1
    assert m.last_fresh_t == 1.0 and m.last_valid_t == 1.05
    assert m.since_fresh(1.2) == pytest.approx(0.2)


def test_window_is_fifty_samples():
    m = KpiMonitor(t_exec=0.05, stale_bound=10)
    t = 0.0
    m.on_command(t, cmd(1, 0, t), 1.0)
    for i in range(2, 80):
        t += 0.05
        m.on_command(t, cmd(i, 0, t - (1.0 if i > 29 else 0.0)), 1.0)
    # last 50 samples all have l_c = 0.05 and l_loop = 1.0
    assert m.n_samples == 50
    assert m.e_window == pytest.approx((0.05 + 1.0) / 2)


def test_new_edge_session_resets_sequence_tracking():
    m = KpiMonitor()
    m.on_command(1.0, cmd(500, 0, 0.99), 1.0)
    m.on_command(1.05, cmd(501, 0, 1.04), 1.0)
    m.reset_session()
    v, s = m.on_command(1.5, cmd(1, 0, 1.49), 1.0)  # a restarted edge counts from 1 again
    assert v == FRESH and s.l_c is None and s.k == 0
    _, s = m.on_command(1.55, cmd(2, 0, 1.54), 1.0)
    assert s.k == 0 and s.l_c == pytest.approx(0.05)
    assert m.n_samples == 2  # the window (the link's history) is kept


def test_pending_error_grows_while_silent():
    m = KpiMonitor()
    assert m.e_pending(5.0) == 0.0 and math.isinf(m.since_fresh(5.0))
    m.on_command(1.0, cmd(1, 0, 0.99), 0.5)
    assert m.e_pending(1.0) == 0.0  # no previous valid command yet
    m.on_command(1.05, cmd(2, 0, 1.04), 0.8)
    assert m.e_pending(1.05 + 0.5) == pytest.approx(0.8 * 0.5)


def test_bad_config_rejected():
    with pytest.raises(ValueError, match="--latency"):
        KpiMonitor(latency="rtt")


# ---------------------------------------------------------------------- a stale bound that follows the link
def _fly(m, t0, t1, age, seq0, rate=20.0):
    """Commands every 1/rate s from t0 to t1, each answering a state ``age(t)`` old; their verdicts."""
    out, seq, t = [], seq0, t0
    while t < t1 - 1e-9:
        seq += 1
        out.append(m.on_command(t, cmd(seq, 0, t - age(t)), 1.0)[0])
        t += 1.0 / rate
    return out, seq


def test_a_following_bound_keeps_a_steady_long_round_trip_fresh():
    fixed = KpiMonitor(stale_bound=0.25)
    following = KpiMonitor(stale_bound=0.25, stale_cap=0.45)
    for m, want in ((fixed, STALE), (following, FRESH)):
        verdicts, _ = _fly(m, 0.0, 20.0, lambda t: 0.30, 0)  # a 300 ms loop (the drive-1150 trace's 285 ms RTT)
        assert set(verdicts) == {want}
    assert following.bound(20.0) == pytest.approx(0.45)  # 1.5 x 0.30, at the cap
    assert KpiMonitor(stale_bound=0.25, stale_cap=0.6).bound(0.0) == 0.25  # nothing seen yet: the floor


def test_congestion_stays_stale_under_a_following_bound():
    m = KpiMonitor(stale_bound=0.25, stale_cap=0.45)
    before, seq = _fly(m, 0.0, 10.0, lambda t: 0.06, 0)  # a healthy 60 ms loop
    assert set(before) == {FRESH} and m.bound(10.0) == 0.25  # 1.5 x 0.06 is below the floor
    # the uplink congests: the queue adds age by 0.5 s per second (paper-latency grows to about a second), or,
    # slower, by 0.1 s per second: stale once past the floor, and it stays so (faster than the bound follows, then
    # past the cap)
    for rate, within in ((0.5, 0.4), (0.1, 2.0)):
        m = KpiMonitor(stale_bound=0.25, stale_cap=0.45)
        _, seq = _fly(m, 0.0, 10.0, lambda t: 0.06, 0)
        during, _ = _fly(m, 10.0, 30.0, lambda t, r=rate: 0.06 + r * (t - 10.0), seq)
        first_stale = during.index(STALE)
        assert first_stale <= within * 20 and set(during[first_stale:]) == {STALE}, rate


def test_a_following_bound_forgets_a_short_age_after_its_window():
    m = KpiMonitor(stale_bound=0.25, stale_cap=0.45)
    _, seq = _fly(m, 0.0, 5.0, lambda t: 0.05, 0)
    verdicts, _ = _fly(m, 5.0, 20.0, lambda t: 0.30, seq)  # the loop lengthens for good at t = 5 s
    times = [5.0 + i / 20.0 for i in range(len(verdicts))]
    moved_on = 5.0 + FOLLOW_WINDOW_S  # the last short age leaves the window
    assert all(v == STALE for v, t in zip(verdicts, times, strict=True) if t < moved_on - 0.1)  # short ages held
    assert all(v == FRESH for v, t in zip(verdicts, times, strict=True) if t > moved_on + 0.1)


def test_a_cap_below_the_bound_is_refused():
    with pytest.raises(ValueError, match=r"stale_cap 0\.2 s is below the stale bound 0\.25 s"):
        KpiMonitor(stale_bound=0.25, stale_cap=0.2)
