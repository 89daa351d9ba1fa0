"""The plan onboard (time-indexed horizon, its predicted trajectory), the plan policy stepped through time, and
the plan flown through gaps in virtual time."""

import math

import links as L
import numpy as np
import pytest
from typer.testing import CliRunner

from uav_agent.plan import PathFollower, Plan, PlanTracker
from uav_agent.switch import EDGE, ONBOARD, KpiView, PlanSwitch
from uavedge.model import hover_state, integrate
from uavedge.params import CRAZYFLIE
from uavedge.telemetry import Reason

HOVER = np.array(CRAZYFLIE.u_hover)


def test_a_plan_is_indexed_by_its_stamps_and_predicts_the_model():
    tr = PlanTracker()
    x0 = hover_state((1.0, 2.0, 1.0))
    tr.state_sent(7, 10.0, x0)
    tr.input_applied(9.5, HOVER)
    up = HOVER + [2.0, 0.0, 0.05]  # climb and pitch: the prediction must move
    rows = np.array([up] * 20 + [HOVER] * 20)
    plan = tr.on_command(7, 10.1, rows, cmd_seq=3)
    assert plan is tr.plan and plan.t0 == 10.1 and plan.t_end == pytest.approx(12.1)
    np.testing.assert_allclose(plan.input_at(10.1), up)
    np.testing.assert_allclose(plan.input_at(11.07), up)  # stage 19 (10.1 + 19 * 0.05 = 11.05)
    np.testing.assert_allclose(plan.input_at(11.12), HOVER)  # stage 20
    assert plan.input_at(12.2) is None and plan.input_at(10.0) is None
    assert plan.remaining(11.6) == pytest.approx(0.5) and plan.remaining(13.0) == 0.0
    # the prediction: the applied hover from the capture to the plan's start, then the plan's inputs
    x = integrate(x0, HOVER, 0.1)
    for u in rows[:10]:
        x = integrate(x, u, 0.05)
    np.testing.assert_allclose(plan.position_at(10.6), x[:3], atol=1e-4)
    assert plan.deviation(10.6, x[:3] + [0.0, 0.03, 0.0]) == pytest.approx(0.03, abs=1e-4)
    # predicted lazily: only as far as asked (10 of the 40 inputs), and then the same to the end
    assert len(plan._times) == 2 + 10
    for u in rows[10:]:
        x = integrate(x, u, 0.05)
    np.testing.assert_allclose(plan.position_at(20.0), x[:3], atol=1e-4)  # held after the end
    np.testing.assert_allclose(plan.position_at(9.0), x0[:3], atol=1e-12)  # and before the capture


def test_input_at_the_boundaries_of_a_stage():
    p = Plan(0.0, 0.05, np.array([[1.0, 0, 0], [2.0, 0, 0]]), 1)
    assert p.input_at(0.0)[0] == 1.0 and p.input_at(0.04999)[0] == 1.0 and p.input_at(0.05)[0] == 2.0
    assert p.input_at(0.1) is None


def test_no_plan_without_the_state_it_answers():
    tr = PlanTracker()
    tr.state_sent(5, 1.0, hover_state())
    assert tr.on_command(4, 1.0, [HOVER], 1) is None  # a state from before a restart
    assert tr.on_command(5, 1.0, np.zeros((0, 3)), 1) is None


def view(t, **kw):
    base = {
        "now": t,
        "since_plan": 0.02,
        "plan_deviation": 0.005,
        "plan_remaining": 1.95,
        "sinr_db": 20.0,
        "sinr_status": "ok",
        "since_fresh": 0.02,
    }
    return KpiView(**{**base, **kw})


def run(policy, views):
    return [(t, *policy.update(t, v).__dict__.values()) for t, v in views]


def test_plan_policy_engages_then_trips_on_what_the_gap_does():
    p = PlanSwitch()
    assert p.update(0.0, view(0.0, since_plan=math.inf, plan_deviation=None, plan_remaining=0.0)).reason == (
        Reason.NO_SESSION
    )
    assert p.update(0.02, view(0.02)).mode == EDGE  # engaged
    # a 0.6 s gap: the plan bridges it (remaining falls, deviation small): no trip
    for k in range(30):
        t = 0.04 + 0.02 * k
        d = p.update(t, view(t, since_plan=0.02 * k, since_fresh=0.02 * k, plan_remaining=1.95 - 0.02 * k))
        assert d.mode == EDGE and d.reason == Reason.OK
    assert p.update(1.0, view(1.0, plan_deviation=0.06)).reason == Reason.PLAN_DEVIATION
    p2 = PlanSwitch()
    p2.update(0.0, view(0.0))
    assert p2.update(0.1, view(0.1, plan_remaining=0.49)).reason == Reason.PLAN_EXHAUSTED
    p3 = PlanSwitch()
    p3.update(0.0, view(0.0))
    assert p3.update(0.1, view(0.1, sinr_db=4.0, sinr_status="low")).reason == Reason.SINR
    p4 = PlanSwitch()
    p4.update(0.0, view(0.0))
    assert p4.update(0.1, view(0.1, e_window=0.2)).reason == Reason.ERROR


def test_the_way_back_needs_a_dwell_and_a_plan_with_reserve_and_backs_off():
    p = PlanSwitch(dwell=1.0)
    p.update(0.0, view(0.0))
    p.update(0.1, view(0.1, plan_remaining=0.2))  # exhausted: onboard
    assert p.mode == ONBOARD
    assert p.update(0.2, view(0.2, plan_remaining=1.4)).reason == Reason.PLAN_EXHAUSTED  # < margin + reserve
    assert p.update(0.3, view(0.3, plan_deviation=0.03)).reason == Reason.PLAN_DEVIATION  # >= bound / 2
    assert p.update(0.4, view(0.4)).reason == Reason.DWELL
    assert p.update(1.39, view(1.39)).mode == ONBOARD
    d = p.update(1.41, view(1.41))
    assert d.mode == EDGE and d.reason == Reason.RECOVERED
    p.update(2.0, view(2.0, plan_remaining=0.1))  # undone within the flap window: the dwell doubles
    assert p.dwell == 2.0


def test_plan_flags_are_checked_by_name(tmp_path):
    from experiments.cli import app
    from uavedge.keys import write_key

    key = write_key(tmp_path / "k")
    for args, flag in ((["--plan-deviation", "-1"], "--plan-deviation"), (["--plan-margin", "20"], "--plan-margin")):
        r = CliRunner().invoke(app, ["uav", "fly", "--edge", "127.0.0.1:9", "--key-file", str(key), *args])
        assert r.exit_code == 2 and flag in r.output, r.output


def test_the_plan_policy_names_a_margin_the_horizon_cannot_cover():
    p = PlanSwitch(plan_margin=0.5, return_reserve=1.0)
    assert p.horizon_problem(2.0) is None  # the default N = 40 x 50 ms
    problem = p.horizon_problem(20 * 0.05)
    assert problem is not None and "plan_margin 0.5 s + return_reserve 1 s = 1.5 s" in problem and "1 s" in problem
    assert p.horizon_problem(30 * 0.05) is not None  # exactly the horizon: a plan never arrives with all of it left
    assert PlanSwitch(plan_margin=0.2, return_reserve=0.5).horizon_problem(1.0) is None
    from uav_agent.switch import make_policy

    for name in ("resilient", "paper", "timeout", "rtt", "edge-only", "onboard-only"):
        assert make_policy(name).horizon_problem(0.1) is None  # they do not fly the plan's horizon


pytest.importorskip("casadi")


def _sim(policy, link, duration=20.0):
    from experiments import lab
    from uav_agent.config import AgentConfig

    cfg = AgentConfig(policy=policy, duration=duration, sinr_enabled=True, physics_hz=200, seed=1)
    return lab.simulate(cfg, link)


def test_a_short_outage_is_flown_on_the_plan_not_handed_to_the_pid():
    plan = _sim("plan", L.blackout(10.0, 10.6), 14.0)
    assert plan.switch_times("onboard") == [] and plan.stats["ticks_plan"] > 25
    resilient = _sim("resilient", L.blackout(10.0, 10.6), 14.0)
    assert len(resilient.switch_times("onboard")) == 1  # its deadline of 3 command periods trips


def test_a_long_outage_goes_onboard_before_the_plan_runs_out():
    r = _sim("plan", L.blackout(10.0, 14.0), 20.0)
    (t_on,) = r.switch_times("onboard")
    assert 10.0 < t_on < 12.0  # the plan has 2 s: onboard before it runs out
    on = next(row for row in r.rows if row["t"] >= t_on)
    assert on["reason"] in (Reason.PLAN_DEVIATION, Reason.PLAN_EXHAUSTED)
    t, err = r.column("t"), r.column("error_m")
    assert err[t > 6].max() <= 0.10


def test_the_plan_predicts_with_the_disturbance_the_edge_planned_with():
    """A command's ``d`` (the edge's estimate): the plan's trajectory is Eq. 1 with it, so a plan made for a
    steady push east expects the vehicle 0.5 * 0.4 * 1^2 = 0.2 m further east after a second of hover inputs."""
    d = np.array([0.4, 0.0, 0.0, 0.0, 0.0])
    x0 = hover_state((1.0, 2.0, 1.0))
    plans = []
    for dd in (None, d):
        tr = PlanTracker()
        tr.state_sent(7, 10.0, x0)
        plans.append(tr.on_command(7, 10.0, np.array([HOVER] * 40), cmd_seq=1, d=dd))
    nominal, pushed = plans
    assert nominal.d is None and pushed.d is not None
    np.testing.assert_allclose(nominal.position_at(11.0), x0[:3], atol=1e-12)
    np.testing.assert_allclose(pushed.position_at(11.0), integrate(x0, HOVER, 1.0, 0.05, CRAZYFLIE, d)[:3])
    assert pushed.position_at(11.0)[0] - x0[0] == pytest.approx(0.2, rel=0.05)  # less Eq. 1's drag


def _plan(t0=0.0, n=40, climb=1.0):
    rows = np.array([HOVER + [climb, 0.0, 0.02]] * n)
    return Plan(t0, 0.05, rows, 1, x_start=hover_state((0.0, 0.0, 1.0)))


def test_a_plan_predicts_in_steps_the_very_positions_it_gives_when_asked():
    stepped, asked = _plan(), _plan()
    steps = 0
    while not stepped.predict(7):
        steps += 1
        times, _ = stepped.predicted()
        assert len(times) == 1 + 7 * steps  # t0, then at most 7 more inputs per step
    times, positions = stepped.predicted()
    assert len(times) == 41 and times[0] == 0.0 and times[-1] == pytest.approx(2.0)
    for t, p in zip(times, positions):
        np.testing.assert_array_equal(p, asked.position_at(t))  # the same prediction, whoever asks first
    assert stepped.predict(7) and len(stepped.predicted()[0]) == 41  # done: nothing more to integrate


def test_the_path_follower_completes_one_plan_at_a_time_and_each_once():
    follower = PathFollower(inputs_per_step=10)
    first, second, third = _plan(), _plan(0.05), _plan(0.10)
    assert follower.step(None) is None
    assert [follower.step(first) for _ in range(3)] == [None] * 3
    assert follower.step(second) is first  # the fourth step completes the first plan (40 inputs), newer or not
    assert len(first.predicted()[0]) == 41 and len(second.predicted()[0]) == 1  # the newer one untouched so far
    assert [follower.step(third) for _ in range(3)] == [None] * 3  # then the newest
    assert follower.step(third) is third
    assert follower.step(third) is None  # each plan once
    with pytest.raises(ValueError, match="inputs_per_step"):
        PathFollower(0)


# ------------------------------------------------------------------------------------------------
# The edge's horizon against the plan margin, in virtual time (the welcome says the horizon)
# ------------------------------------------------------------------------------------------------


class _Hover:
    """A stub controller: a level hover over ``horizon`` steps (no NMPC: the check is the protocol's)."""

    def __init__(self, horizon):
        self.params, self.horizon = CRAZYFLIE, horizon

    def solve(self, x0, u_prev, refs):
        from edge_service.control import Solution

        return Solution(HOVER.copy(), np.tile(HOVER, (self.horizon, 1)), ok=True)


def _fly_against_horizon(horizon, **policy_opts):
    from edge_service.core import CoreConfig
    from experiments import lab
    from uav_agent.config import AgentConfig
    from uav_agent.switch import PolicySpec

    cfg = AgentConfig(policy=PolicySpec("plan", policy_opts), duration=3.0, physics_hz=200, seed=1)
    edge = CoreConfig(horizon=horizon)
    return lab.simulate(cfg, L.nominal(), controller=lambda dt, zones: _Hover(horizon), edge_cfg=edge)


def test_a_plan_margin_the_edges_horizon_cannot_cover_stops_the_agent_before_it_flies():
    r = _fly_against_horizon(20, plan_margin=0.5)  # 1 s of horizon, 1.5 s asked
    assert r.rows == []  # stopped before mission t = 0 (the lab's warm-up): no row, nothing flown
    assert r.agent.refused is not None and r.agent.done(math.inf)
    assert "plan_margin 0.5 s + return_reserve 1 s = 1.5 s" in r.agent.refused
    assert "the edge's horizon 1 s" in r.agent.refused and "--plan-margin" in r.agent.refused
    assert r.stats["sessions_refused"] == 1 and r.stats["commands_applied"] == 0 and r.stats["ticks_edge"] == 0
    assert r.edge_stats["bye_rx"] == 1  # the agent said bye: the edge's session ends with it


def test_a_margin_the_horizon_covers_flies():
    ok = _fly_against_horizon(40, plan_margin=0.5)  # 2 s of horizon, 1.5 s asked
    assert ok.agent.refused is None and ok.stats["sessions_refused"] == 0
    assert ok.rows and ok.rows[-1]["t"] >= 2.9 and ok.stats["ticks_edge"] > 100
    narrow = _fly_against_horizon(20, plan_margin=0.2, return_reserve=0.5)  # 1 s of horizon, 0.7 s asked
    assert narrow.agent.refused is None and narrow.stats["ticks_edge"] > 100


# ------------------------------------------------------------------------------------------------
# bridge (the default): a gap is flown on the plan while the flight keeps to it; onboard at the timeout
# ------------------------------------------------------------------------------------------------


def _sim_on(policy, link, mission, duration, plant=None):
    from experiments import lab
    from uav_agent.config import AgentConfig
    from uavedge.missions import by_name

    cfg = AgentConfig(policy=policy, duration=duration, sinr_enabled=True, physics_hz=200, seed=1,
                      mission=by_name(mission))  # fmt: skip
    return lab.simulate(cfg, link)


def test_bridge_flies_short_gaps_on_the_plan_where_timeout_hands_them_to_the_pid():
    """figure8 (the PID is 10x worse there): 0.6 s outages every 1.2 s. bridge plays each gap on the newest plan,
    as edge-only does; timeout stays in edge mode too, but hands every gap to the PID after the stale bound."""
    bridge = _sim_on("bridge", L.flapping(8.0, 20.0), "figure8", 22.0)
    timeout = _sim_on("timeout", L.flapping(8.0, 20.0), "figure8", 22.0)
    assert bridge.switch_times("onboard") == [] and timeout.switch_times("onboard") == []
    assert bridge.stats["ticks_pid_fill"] <= 5 < timeout.stats["ticks_pid_fill"]
    t = bridge.column("t")
    late = t > 8.0
    assert bridge.column("error_m")[late].max() < 0.5 * timeout.column("error_m")[late].max()


def test_bridge_goes_onboard_at_its_timeout_and_back_on_the_first_fresh_command():
    r = _sim_on("bridge", L.blackout(10.0, 13.0), "circle", 18.0)
    (t_on,) = r.switch_times("onboard")
    (t_back,) = r.switch_times("edge")[-1:]
    assert 10.9 < t_on < 11.2  # PX4's COM_OF_LOSS_T, 1 s
    assert 13.0 < t_back < 13.3
    t, err = r.column("t"), r.column("error_m")
    assert err[t > 6].max() <= 0.10


def test_bridge_goes_onboard_on_a_congested_uplink_and_back_when_it_clears():
    """Under the paper's congestion the commands keep coming, stale (they answer an ever older state): after a
    run of them the switch goes onboard ("congestion"), once, and returns on the first fresh command after the
    congestion clears: the paper's one switch each way, with no plan flown from a stale command."""
    r = _sim_on("bridge", L.congestion(6.0, 16.0), "circle", 18.0)
    assert r.stats["commands_stale"] > 20
    (t_on,) = r.switch_times("onboard")
    (t_back,) = r.switch_times("edge")
    assert 6.0 < t_on < 7.0 and t_back > 16.0
    reasons = {row["reason"] for row in r.rows if t_on + 0.1 < row["t"] < t_back - 0.1}
    assert reasons == {"congestion"}
    t, err = r.column("t"), r.column("error_m")
    assert err[t > 6].max() <= 0.10


def test_bridges_stale_bound_follows_a_round_trip_that_steps_up_and_stays():
    """The loop steps from about 30 ms to about 300 ms (140 ms each way) at 8 s and stays there until 16 s (a
    driving trace's handover). The first commands after the step are stale (their ages jumped), so bridge goes
    onboard (congestion); once the window holds only the long ages, the bound follows them (to 1.5x, at most
    0.45 s) and bridge is back on the edge for the rest of the step. With a fixed bound (stale_cap = 0) every
    command of the step is stale: onboard until the step ends."""
    from uav_agent.kpi import FOLLOW_WINDOW_S
    from uav_agent.switch import PolicySpec

    def step():
        return L.link([(8.0, 16.0, {"uplink": "delay 140ms 1ms", "downlink": "delay 140ms 1ms"})])

    following = _sim_on("bridge", step(), "circle", 18.0)
    (t_on,) = following.switch_times("onboard")
    (t_back,) = following.switch_times("edge")[-1:]
    assert 8.0 < t_on < 8.8 and t_back < 8.0 + FOLLOW_WINDOW_S + 0.8
    fixed = _sim_on(PolicySpec("bridge", {"stale_cap": 0}), step(), "circle", 18.0)
    (f_on,) = fixed.switch_times("onboard")
    (f_back,) = fixed.switch_times("edge")[-1:]
    assert 8.0 < f_on < 8.8 and f_back > 16.0


def test_bridge_fills_a_congestions_onset_with_the_pid_not_with_an_old_plan():
    """At a congestion's onset the time-sync round trips slow down (the uplink queue delays the requests too):
    once one has come back queue_rtt (0.1 s) slower than the link's best, bridge lets the hot-standby PID fill
    the gap, not the last fresh plan, which answers an ever older state while the congestion outlasts it. The
    trip itself is unchanged. An outage loses round trips rather than slowing them: bridged as before, to the bit."""
    from uav_agent.switch import PolicySpec
    from uavedge.telemetry import Source

    off = PolicySpec("bridge", {"queue_rtt": 0.0})

    def onset(r):
        (t_on,) = r.switch_times("onboard")
        return [row["u_source"] for row in r.rows if 6.0 <= row["t"] <= t_on]

    queued, blind = (_sim_on(p, L.congestion(6.0, 16.0), "circle", 18.0) for p in ("bridge", off))
    assert Source.PID_FILL in onset(queued) and Source.PID_FILL not in onset(blind)
    assert Source.PLAN in onset(queued)  # the onset's first ticks, before a slow round trip came back
    assert queued.switch_times("onboard") == blind.switch_times("onboard")
    out, out_blind = (_sim_on(p, L.blackout(10.0, 13.0), "circle", 18.0) for p in ("bridge", off))
    assert out.stats["ticks_pid_fill"] == out_blind.stats["ticks_pid_fill"]
    assert out.column("error_m").tobytes() == out_blind.column("error_m").tobytes()


def test_one_or_two_stale_commands_do_not_take_bridge_onboard():
    from uav_agent.switch import KpiView, make_policy

    p = make_policy("bridge")
    assert p.update(0.0, KpiView(now=0.0, since_fresh=0.0, since_valid=0.0, fresh_rx=True)).mode == "edge"
    for n in (1, 2, 4):
        assert p.update(0.1, KpiView(now=0.1, since_fresh=0.1, since_valid=0.0, stale_run=n)).mode == "edge"
    d = p.update(0.2, KpiView(now=0.2, since_fresh=0.2, since_valid=0.0, stale_run=5))
    assert (d.mode, d.reason) == ("onboard", "congestion")
    d = p.update(0.3, KpiView(now=0.3, since_fresh=0.3, since_valid=0.0, stale_run=6))
    assert (d.mode, d.reason) == ("onboard", "congestion")
    d = p.update(0.4, KpiView(now=0.4, since_fresh=0.0, since_valid=0.0, fresh_rx=True))
    assert d.mode == "edge"


def test_bridge_refuses_bad_options_by_name():
    from uav_agent.switch import PolicyError, PolicySpec

    for opt, bad in (("timeout", 0), ("bridge_deviation", 0), ("congested_after", 0), ("queue_rtt", -0.1)):
        with pytest.raises(PolicyError) as e:
            PolicySpec("bridge", {opt: bad})
        assert e.value.option == opt


def test_position_at_is_np_interp_of_the_prediction_bit_for_bit():
    """position_at interpolates from the two points around t alone; it must give np.interp's floats over the whole
    prediction, axis by axis: inside, at each predicted time, before the capture and after the horizon."""
    rng = np.random.default_rng(5)
    for _ in range(300):
        inputs = rng.normal(size=(int(rng.integers(1, 45)), 3)) * 0.2 + [9.81, 0, 0]
        t0 = float(rng.uniform(0, 50))
        tc = t0 - float(rng.choice([0.0, rng.uniform(0, 0.5)]))  # a capture at the plan's start, or before it
        plan = Plan(t0, 0.05, inputs, 1, x_start=rng.normal(size=8) * 0.5, t_capture=tc, p_capture=rng.normal(size=3))
        end = t0 + 0.05 * len(inputs)
        for t in [*rng.uniform(tc - 0.2, end + 0.3, size=10), tc, t0, t0 + 0.05, end]:
            got = plan.position_at(float(t))
            pos = np.array(plan._positions)
            want = np.array([np.interp(t, plan._times, pos[:, i]) for i in range(3)])
            assert got.tobytes() == want.tobytes(), (t, got, want)
