"""Whole missions in virtual time (the real agent core and the real edge core with the real NMPC, over a
seeded link model, no sockets): each policy against the situations the scenarios judge."""

import numpy as np
import pytest

pytest.importorskip("casadi")

import links as L

from edge_service.builds import controller_factory
from edge_service.control import Solution, hover_solution
from experiments import lab as H
from uav_agent.config import AgentConfig


class Flaky:
    """The real NMPC, but every n-th solve fails (a solver that sometimes finds no solution)."""

    def __init__(self, inner, every):
        self.inner, self.every, self.n = inner, every, 0
        self.params, self.horizon = inner.params, inner.horizon

    def solve(self, x0, u_prev, refs) -> Solution:
        self.n += 1
        sol = self.inner.solve(x0, u_prev, refs)
        return hover_solution(self.params, self.horizon) if self.n % self.every == 0 else sol


def sim(policy, link, duration=30.0, **kw):
    cfg = AgentConfig(policy=policy, duration=duration, sinr_enabled=True, physics_hz=200, seed=1)
    return H.simulate(cfg, link, **kw)


def reason_at(r, t):
    return next(row["reason"] for row in r.rows if row["t"] >= t - 1e-9)


@pytest.mark.parametrize("policy", ["resilient", "paper"])
def test_nominal_no_switch_and_tracks(policy):
    r = sim(policy, L.nominal(), 20)
    assert r.switch_times("onboard") == [] and r.switch_times("edge") == []
    assert all(row["mode"] == "edge" for row in r.rows)
    t, err = r.column("t"), r.column("error_m")
    assert np.sqrt(np.mean(err[t > 6] ** 2)) < 0.05
    assert r.stats["commands_stale"] == 0 and r.stats["ticks_pid_fill"] == 0


def test_blackout_resilient_fast_timeout_slow_paper_never():
    res = sim("resilient", L.blackout(10, 13), 20)
    on = res.switch_times("onboard")
    assert len(on) == 1 and 10.0 < on[0] <= 10.2 and reason_at(res, on[0]) == "deadline"
    back = res.switch_times("edge")
    assert len(back) == 1 and 13.0 < back[0] < 16.0
    t, err = res.column("t"), res.column("error_m")
    assert err[t > 6].max() <= 0.5
    tmo = sim("timeout", L.blackout(10, 13), 20)
    assert tmo.switch_times("onboard")[0] > on[0] + 0.7
    paper = sim("paper", L.blackout(10, 13), 20)
    assert paper.switch_times("onboard") == []  # see PaperSwitch: the frozen window never trips


@pytest.mark.parametrize("policy", ["resilient", "paper"])
def test_sinr_dips_three_switches_each_within_half_a_second(policy):
    dips = ((8.0, 12.0), (18.0, 22.0), (28.0, 32.0))
    r = sim(policy, L.sinr_dips(dips), 36)
    on, back = r.switch_times("onboard"), r.switch_times("edge")
    assert len(on) == 3 and len(back) == 3
    for (a, b), t_on, t_back in zip(dips, on, back):
        assert a <= t_on <= a + 0.5 and t_back > b


def test_congestion_trips_both_and_returns_after():
    res = sim("resilient", L.congestion(10.0, 25.0), 32)
    on = res.switch_times("onboard")
    assert len(on) == 1 and 10.0 < on[0] <= 11.2
    assert len(res.switch_times("edge")) == 1 and res.switch_times("edge")[0] > 25.0
    paper = sim("paper", L.congestion(10.0, 25.0), 32)
    on = paper.switch_times("onboard")
    assert len(on) == 1 and 10.0 < on[0] <= 15.0 and reason_at(paper, on[0]) == "error"
    assert len(paper.switch_times("edge")) == 1 and paper.switch_times("edge")[0] > 25.0
    assert np.nanmax(paper.column("e_window")) > 0.15
    # stale commands were never applied, yet they fed the KPIs
    assert paper.stats["commands_stale"] > 50


def test_flapping_link_resilient_backs_off():
    r = sim("resilient", L.flapping(10, 25, on=0.4, off=1.1), 30)
    assert 1 <= len(r.switch_times("onboard")) <= 3
    assert r.rows[-1]["mode"] == "edge"


def test_edge_restart_new_session_and_clock_offsets():
    r = sim("resilient", L.nominal(), 16, edge_down=(6.0, 8.0), agent_offset=-7200.0, edge_offset=5.0e5)
    assert r.stats["edge_sessions"] == 2
    assert len(r.switch_times("onboard")) == 1 and len(r.switch_times("edge")) == 1
    assert r.stats["commands_out_of_order"] == 0 and r.stats["rejected_replay"] == 0
    t, err = r.column("t"), r.column("error_m")
    assert err[t > 6].max() < 0.1  # the hot-standby PID continued the mission


def test_failed_solves_are_skipped_not_applied():
    cfg = AgentConfig(duration=10, physics_hz=200, seed=1)
    mpc = controller_factory()
    r = H.simulate(cfg, L.nominal(), controller=lambda period, zones: Flaky(mpc(period, zones), 4))
    assert r.stats["commands_failed"] > 20
    assert r.switch_times("onboard") == []
    ks = r.column("k")
    assert np.nanmax(ks) == 1


def test_busy_edge_skipping_ticks_is_bridged_not_a_switch():
    """The edge stalls 0.25 s (5 ticks) a few times while the link is fine: fast time-sync round trips after
    the last command prove it alive, so resilient keeps the edge (plan/PID bridge); a real outage of the
    same length trips it."""
    stalls = ((5.0, 5.25), (9.0, 9.25), (13.0, 13.25))
    r = sim("resilient", L.nominal(), 16, edge_stalls=stalls)
    assert r.switch_times("onboard") == []
    assert r.stats["ticks_pid_fill"] > 0
    dead = L.outages(stalls)
    assert len(sim("resilient", dead, 16).switch_times("onboard")) == 3


def test_offset_free_under_a_steady_wind():
    """The realistic plant (attitude 20 % slower, drag 40 % larger, 0.3 m/s gusts) in a steady 1 m/s wind from
    the west, edge-only on the circle: with the edge's disturbance estimate the mean error over the last 20 s is
    at most 0.02 m (the issue's target); with the nominal model alone the wind pushes the UAV several
    centimetres downwind, which the MPC never removes."""
    from edge_service.core import CoreConfig
    from uav_agent.vehicles.sim import PLANTS, Wind, mismatched
    from uavedge.params import CRAZYFLIE

    def fly(offset_free):
        cfg = AgentConfig(policy="edge-only", duration=40.0, physics_hz=200, seed=1,
                          plant=mismatched(CRAZYFLIE, PLANTS["realistic"].mismatch),
                          wind=Wind(mean=(1.0, 0.0, 0.0), gust_std=PLANTS["realistic"].gust_std))  # fmt: skip
        r = H.simulate(cfg, L.nominal(), edge_cfg=CoreConfig(offset_free=offset_free))
        t, err = r.column("t"), r.column("error_m")
        return float(np.mean(err[t >= 20.0])), r

    on, r = fly(True)
    off, _ = fly(False)
    assert on <= 0.02 and off > 2 * on, (on, off)
    d_x = r.column("d_x")
    assert np.nanmean(d_x[r.column("t") >= 20.0]) == pytest.approx(0.14, abs=0.05)  # A_plant * 1 m/s
    assert r.edge_stats["disturbance_resets"] == 0
