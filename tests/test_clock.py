"""The NTP-style time-sync filter, including RTTs of hundreds of ms."""

import random

import pytest

from uavedge.clock import AgentClock, TimeSyncFilter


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
    f.add(*exchange(0.0, 1.0, 0.001, 0.0, 0.001))   # very good, but old
    f.add(*exchange(100.0, 1.5, 0.2, 0.0, 0.2))     # worse, fresh
    assert f.offset(now=100.5) == pytest.approx(1.5)
    assert f.offset() == pytest.approx(1.0)         # without now: min RTT overall


def test_window_bounds_memory():
    f = TimeSyncFilter(window=4)
    f.add(*exchange(0.0, 9.0, 0.001, 0.0, 0.001))
    for i in range(1, 5):
        f.add(*exchange(i, 1.0, 0.1, 0.0, 0.1))
    assert f.offset() == pytest.approx(1.0)  # the best sample slid out of the window
    with pytest.raises(ValueError):
        TimeSyncFilter(window=0)


def test_agent_clock_offset():
    c = AgentClock(-100.0)
    import time
    assert c.now() == pytest.approx(time.time() - 100.0, abs=1.0)
