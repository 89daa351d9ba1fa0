"""Switch policies stepped through time with a fake clock (in the style of PX4's failsafe_test.cpp).

A tiny KPI model produces a KpiView every 20 ms control tick from a "link" described by what arrives: commands
every 50 ms with a given loop latency and speed, or nothing (blackout), plus the SINR.
"""

import itertools

import pytest

from uav_agent.kpi import KpiMonitor
from uav_agent.sinr import SinrMonitor
from uav_agent.switch import (
    EDGE,
    ONBOARD,
    FixedSwitch,
    KpiView,
    PaperSwitch,
    ResilientSwitch,
    RttSwitch,
    TimeoutSwitch,
    default_fallback,
    make_policy,
)
from uavedge.params import E_TH_M

TICK, CMD = 0.02, 0.05


class FakeLink:
    """Feeds a real KpiMonitor/SinrMonitor: ``latency(t)`` (None = lost), ``sinr(t)`` (None = no report)."""

    def __init__(self, latency=lambda t: 0.03, sinr=lambda t: 20.0, speed=0.5, feed=True):
        self.kpi = KpiMonitor(t_exec=CMD)
        self.sinr_mon = SinrMonitor(enabled=feed, start=0.0)
        self.latency, self.sinr, self.speed = latency, sinr, speed
        self.seq = 0
        self.next_cmd = 0.0
        self.next_feed = 0.0
        self.pending = []

    def view(self, now):
        fresh = False
        while self.next_cmd <= now:
            self.seq += 1
            lat = self.latency(self.next_cmd)
            if lat is not None:
                self.pending.append((self.next_cmd + lat, self.seq, self.next_cmd))
            self.next_cmd += CMD
        for item in sorted(p for p in self.pending if p[0] <= now):
            self.pending.remove(item)
            arr, seq, t_gen = item
            body = {
                "u": [0, 0, 0],
                "cmd_seq": seq,
                "t_gen": t_gen,
                "state_seq": seq,
                "t_capture": t_gen - 0.01,
                "echo": 1,
                "solve_ms": 1,
                "status": "ok",
            }
            v, _ = self.kpi.on_command(arr, body, self.speed)
            fresh |= v == "fresh"
        while self.next_feed <= now:
            self.sinr_mon.on_report(self.sinr(self.next_feed), self.next_feed)
            self.next_feed += 0.25
        k = self.kpi
        return KpiView(
            now,
            k.e_window,
            k.e_short,
            k.e_pending(now),
            k.since_fresh(now),
            k.since_valid(now),
            k.info_age(now),
            self.sinr_mon.current(now),
            self.sinr_mon.status(now),
            fresh,
        )


def run(policy, link, seconds):
    """[(t, mode, reason)] at every tick."""
    out = []
    for i in range(round(seconds / TICK)):
        t = i * TICK
        d = policy.update(t, link.view(t))
        out.append((t, d.mode, d.reason))
    return out


def switches(trace, to=ONBOARD):
    return [t for (t0, m0, _), (t, m, r) in itertools.pairwise(trace) if m != m0 and m == to and r != "engaged"]


def mode_at(trace, t):
    return next(m for (tt, m, _) in trace if tt >= t - 1e-9)


ALL = ["paper", "resilient", "timeout", "rtt"]


@pytest.mark.parametrize("name", ALL)
def test_nominal_kpis_never_switch(name):
    p = make_policy(name)
    tr = run(p, FakeLink(), 30)
    assert switches(tr) == [] and switches(tr, EDGE) == []
    assert mode_at(tr, 1.0) == EDGE and tr[-1][1] == EDGE
    assert tr[0][2] == "no_session"  # before the first command arrives
    assert any(r == "engaged" for _, _, r in tr)


def latency_surge(t):
    """Loop latency ramps 0.2 s per s from t = 10 (an uplink queue filling), capped at 0.84 s."""
    return 0.03 if t < 10 or t >= 25 else 0.03 + min(0.2 * (t - 10), 0.84)


def test_latency_surge_trips_paper_on_error_window():
    tr = run(PaperSwitch(), FakeLink(latency=latency_surge), 35)
    on = switches(tr)
    assert len(on) == 1 and 10 < on[0] < 15
    assert {t: r for t, _, r in tr}[on[0]] == "error"
    back = switches(tr, EDGE)
    assert len(back) == 1 and back[0] > 25
    assert {t: r for t, _, r in tr}[back[0]] == "recovered"


def test_latency_surge_trips_resilient_fast_and_returns_after_dwell():
    tr = run(ResilientSwitch(), FakeLink(latency=latency_surge), 35)
    on = switches(tr)
    assert len(on) == 1 and 10 < on[0] < 11.2
    back = switches(tr, EDGE)
    assert len(back) == 1 and back[0] >= 26.0  # latency clears at 25, + window + dwell


def blackout(t):
    return None if 10 <= t < 13 else 0.03


def test_blackout_trips_resilient_within_deadline():
    tr = run(ResilientSwitch(), FakeLink(latency=blackout), 20)
    on = switches(tr)
    assert len(on) == 1 and 10.0 < on[0] <= 10.0 + 0.03 + 3 * CMD + TICK + 1e-6
    assert {t: r for t, _, r in tr}[on[0]] == "deadline"
    back = switches(tr, EDGE)
    assert len(back) == 1 and 13.0 + 1.0 <= back[0] < 15.5


def test_blackout_and_paper_formulas():
    """The paper's window only moves when commands arrive: during a 3 s blackout it is frozen (the mode
    stays edge), and the one late sample afterwards (l_c = 3.05 s, k = 59) adds ~1.5 m / 50 = 0.03 m to
    the mean: the paper's error switch never trips on a blackout at 0.5 m/s."""
    link = FakeLink(latency=blackout)
    tr = run(PaperSwitch(), link, 20)
    assert switches(tr) == []
    assert link.kpi.e_window < E_TH_M
    # only a faster vehicle (or a longer outage) would trip it, and only once the link is back:
    link = FakeLink(latency=lambda t: None if 10 <= t < 16 else 0.03, speed=1.5)
    tr = run(PaperSwitch(), link, 20)
    on = switches(tr)
    assert len(on) == 1 and on[0] > 16.0


def test_blackout_timeout_baseline_is_slower():
    tr = run(TimeoutSwitch(), FakeLink(latency=blackout), 20)
    on = switches(tr)
    assert len(on) == 1 and 11.0 <= on[0] <= 11.1
    assert switches(tr, EDGE)[0] == pytest.approx(13.04, abs=0.05)  # first fresh command


@pytest.mark.parametrize("name", ["paper", "resilient"])
def test_sinr_dips_trip_immediately(name):
    dips = [(10, 14), (24, 28), (38, 42)]
    sinr = lambda t: 2.0 if any(a <= t < b for a, b in dips) else 20.0
    tr = run(make_policy(name), FakeLink(sinr=sinr), 50)
    on, back = switches(tr), switches(tr, EDGE)
    assert len(on) == 3 and len(back) == 3
    for (a, b), t_on, t_back in zip(dips, on, back):
        assert a <= t_on <= a + 0.3  # the next feed report + one tick
        assert b <= t_back <= b + (1.5 if name == "resilient" else 0.3)
        assert {t: r for t, _, r in tr}[t_on] == "sinr"


def flapping_latency(t):
    """From 10 to 30 s the loop latency swings as a triangle between 30 ms and 0.83 s every 4 s (it falls
    slower than real time, so commands stay in order): the KPIs flap around the threshold."""
    if 10 <= t < 30:
        ph = (t - 10) % 4.0
        return 0.03 + 0.4 * (ph if ph < 2 else 4 - ph)
    return 0.03


def test_flapping_kpis_make_paper_chatter_and_resilient_hold():
    paper = run(PaperSwitch(), FakeLink(latency=flapping_latency, speed=0.8), 40)
    res_policy = ResilientSwitch()
    res = run(res_policy, FakeLink(latency=flapping_latency, speed=0.8), 40)
    n_paper = len(switches(paper))
    n_res = len(switches(res))
    assert n_paper >= 4, n_paper
    assert n_res <= 2
    # at most one switch to onboard per dwell: successive trips are >= dwell apart
    on = switches(res)
    assert all(b - a >= res_policy.base_dwell for a, b in itertools.pairwise(on))


def flapping_blackouts(t):
    """The link dies for 0.3 s every 1.5 s (bursty loss): one good second between bursts."""
    return None if 10 <= t < 40 and (t - 10) % 1.5 < 0.3 else 0.03


def test_resilient_backs_off_on_a_link_that_keeps_failing():
    p = ResilientSwitch()
    tr = run(p, FakeLink(latency=flapping_blackouts), 50)
    on, back = switches(tr), switches(tr, EDGE)
    assert 1 <= len(on) <= 3, on
    # one early return at most: after a trip soon after a return the dwell doubles past the 1.2 s good
    # stretches, so the link is not trusted again until the bursts end at 40 s
    assert len([t for t in back if 10 < t < 40]) <= 1
    assert back[-1] >= 38.8 + 2 * p.base_dwell  # last burst ends 38.8 s; the dwell was doubled
    assert tr[-1][1] == EDGE and p.dwell == p.base_dwell  # a long good spell relaxes the back-off


def test_missing_sinr_handled():
    # no feed at all: unknown, never trips
    tr = run(ResilientSwitch(), FakeLink(feed=False), 10)
    assert switches(tr) == [] and tr[-1][1] == EDGE
    # feed that reports nothing (None) from t = 5: silent after the timeout -> onboard for both
    for name in ("paper", "resilient"):
        tr = run(make_policy(name), FakeLink(sinr=lambda t: None if t >= 5 else 20.0), 10)
        on = switches(tr)
        assert len(on) == 1 and 6.2 <= on[0] <= 7.0
        assert {t: r for t, _, r in tr}[on[0]] == "sinr_silent"


def test_resilient_sinr_return_is_hysteretic():
    sinr = lambda t: 2.0 if 5 <= t < 8 else (7.0 if 8 <= t < 12 else 20.0)  # 7 dB: above s_th, below s_return
    tr = run(ResilientSwitch(), FakeLink(sinr=sinr), 16)
    back = switches(tr, EDGE)
    assert len(switches(tr)) == 1 and len(back) == 1 and back[0] >= 13.0
    tr = run(PaperSwitch(), FakeLink(sinr=sinr), 16)
    assert switches(tr, EDGE)[0] < 8.3  # paper returns as soon as s >= s_th


def test_rtt_baseline_trips_on_latency():
    tr = run(RttSwitch(threshold=0.25), FakeLink(latency=latency_surge), 30)
    on = switches(tr)
    assert on and 10.5 < on[0] < 11.5
    assert {t: r for t, _, r in tr}[on[0]] == "latency"


def test_fixed_policies_and_factory():
    assert FixedSwitch(EDGE).update(0, KpiView(0)).mode == EDGE
    assert make_policy("onboard-only").update(0, KpiView(0)).mode == ONBOARD
    assert make_policy("resilient", deadline=0.5).deadline == 0.5
    with pytest.raises(ValueError, match="threshold"):
        make_policy("resilient", threshold=3)  # an option resilient has not is refused by name
    with pytest.raises(ValueError, match="unknown policy 'bogus'"):
        make_policy("bogus")
    assert default_fallback("paper") == "home" and default_fallback("resilient") == "continue"
    from uavedge.missions import by_name

    assert default_fallback("resilient", by_name("obstacles")) == "continue"  # the safety filter keeps it out
    assert default_fallback("resilient", by_name("obstacles"), safety_filter=False) == "hold"  # the bare PID
    assert default_fallback("paper", by_name("circle")) == "home"
    with pytest.raises(ValueError):
        ResilientSwitch(e_return=0.2)  # above e_th


def test_resilient_deadline_extended_only_by_liveness_after_the_last_command():
    p = ResilientSwitch()
    base = {"e_window": 0.02, "e_short": 0.02, "sinr_status": "unknown"}
    p.update(0.0, KpiView(0.0, since_fresh=0.0, **base))
    assert p.mode == EDGE
    # commands late by 0.3 s, but a fast time-sync reply came 0.05 s ago (after the last command): busy edge
    d = p.update(0.3, KpiView(0.3, since_fresh=0.3, since_link_ok=0.05, **base))
    assert d.mode == EDGE
    d = p.update(0.45, KpiView(0.45, since_fresh=0.45, since_link_ok=0.05, **base))
    assert (d.mode, d.reason) == (ONBOARD, "deadline")  # compute deadline (8 periods) exceeded
    # a dead link: the last reply came before the last command -> the strict 3-period deadline
    p = ResilientSwitch()
    p.update(0.0, KpiView(0.0, since_fresh=0.0, **base))
    d = p.update(0.16, KpiView(0.16, since_fresh=0.16, since_link_ok=0.18, **base))
    assert (d.mode, d.reason) == (ONBOARD, "deadline")
