"""The NTP-style time-sync filter, including RTTs of hundreds of ms."""

import random

import pytest

from uav_agent.client import AgentClock
from uavedge.clock import TimeSyncFilter


def exchange(t1, offset, up, proc, down):
    """One request/reply: UAV sends at t1 (UAV clock); the edge clock is UAV clock + offset."""
    t2 = t1 + up + offset
    t3 = t2 + proc
    t4 = t3 - offset + down
    return t1, t2, t3, t4


def test_symmetric_delay_gives_the_exact_offset():
    f = TimeSyncFilter()
    s = f.add(*exchange(100.0, 3.25, 0.02, 0.001, 0.02))
    assert s.offset == pytest.approx(3.25)
    assert s.rtt == pytest.approx(0.04)
    assert f.to_edge(10.0) == pytest.approx(13.25)
    assert f.to_local(13.25) == pytest.approx(10.0)


def test_asymmetry_error_is_bounded_by_half_the_rtt():
    f = TimeSyncFilter()
    s = f.add(*exchange(0.0, -7.0, 0.3, 0.0, 0.01))
    assert abs(s.offset - (-7.0)) <= s.rtt / 2 + 1e-12


def test_hundreds_of_ms_rtt_keeps_the_best_sample():
    """Congested uplink: RTTs 300-900 ms with random asymmetry; no RTT cap, min-RTT sample wins."""
    rng = random.Random(7)
    f = TimeSyncFilter(window=64)
    true_offset = 1234.5
    for i in range(200):
        up, down = rng.uniform(0.15, 0.6), rng.uniform(0.15, 0.3)
        s = f.add(*exchange(i * 0.25, true_offset, up, 0.0005, down))
        assert s is not None  # never dropped for being slow
    b = f.best()
    assert b.rtt >= 0.3
    assert abs(f.offset() - true_offset) <= b.rtt / 2
    assert abs(f.offset() - true_offset) < 0.2  # better than the typical half-RTT
    assert f.n_samples == 200 and f.n_rejected == 0


def test_one_fast_sample_among_slow_ones_is_chosen():
    f = TimeSyncFilter()
    for i in range(10):
        f.add(*exchange(i, 2.0, 0.4, 0.0, 0.1))  # biased by (0.4 - 0.1) / 2 = 0.15
    f.add(*exchange(20, 2.0, 0.01, 0.0, 0.01))
    assert f.offset() == pytest.approx(2.0)


def test_impossible_samples_rejected():
    f = TimeSyncFilter()
    assert f.add(10.0, 5.0, 6.0, 10.5) is None  # rtt = 0.5 - 1.0 < 0
    assert f.n_rejected == 1 and not f.has_estimate
    assert f.offset() is None and f.to_edge(1.0) is None


def test_old_samples_give_way_to_fresh_ones():
    f = TimeSyncFilter(max_age=10.0)
    f.add(*exchange(0.0, 1.0, 0.001, 0.0, 0.001))  # very good, but old
    f.add(*exchange(5.0, 1.5, 0.2, 0.0, 0.2))  # worse, fresh
    assert f.offset() == pytest.approx(1.0)  # both inside the window: min RTT
    assert f.offset(now=12.0) == pytest.approx(1.5)  # at 12 s the good one is older than max_age
    f.add(*exchange(100.0, 2.0, 0.3, 0.0, 0.3))
    assert f.offset() == pytest.approx(2.0)  # the window moved past both
    assert f.offset(now=500.0) == pytest.approx(2.0)  # all stale: the newest is the best there is


def test_window_keeps_the_pre_congestion_sample_through_a_long_congestion():
    """20 s of a saturated uplink (1.4 s up, 60 ms down, 10 exchanges a second) after a good minute: the
    filter keeps the fast pre-congestion sample, so the offset stays right instead of drifting by half the
    asymmetry (0.67 s)."""
    f = TimeSyncFilter()
    true_offset = -42.0
    for i in range(100):
        f.add(*exchange(i * 0.1, true_offset, 0.004, 0.0005, 0.004))
    for i in range(200):
        f.add(*exchange(10.0 + i * 0.1, true_offset, 1.4, 0.0005, 0.06))
    assert f.offset(now=30.0) == pytest.approx(true_offset, abs=0.005)


def test_candidates_stay_few_and_capped():
    rng = random.Random(3)
    f = TimeSyncFilter(window=8, max_age=1e9)
    for i in range(10_000):
        f.add(*exchange(float(i), 0.0, rng.uniform(0.001, 0.5), 0.0, rng.uniform(0.001, 0.5)))
    assert len(f._cands) <= 8
    ts = [c.t_local for c in f._cands]
    rtts = [c.rtt for c in f._cands]
    assert ts == sorted(ts) and rtts == sorted(rtts)
    with pytest.raises(ValueError):
        TimeSyncFilter(window=0)


def test_agent_clock_offset():
    c = AgentClock(-100.0)
    import time

    assert c.now() == pytest.approx(time.time() - 100.0, abs=1.0)
