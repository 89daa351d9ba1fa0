"""NMPC (Eq. 2): closed loop without a network, both solver paths, statuses and warm start."""

import numpy as np
import pytest

pytest.importorskip("casadi")

from edge_service.control import Refs, feedforward_input, horizon_refs
from edge_service.mpc import Nmpc
from experiments.bench import closed_loop, tracking_rmse
from uavedge.missions import Circle, Hover, KeepOut, by_name
from uavedge.model import dynamics, hover_state, integrate
from uavedge.params import CRAZYFLIE, MPC_HORIZON, ND, P_HOME


@pytest.fixture(scope="module")
def rti():
    return Nmpc("rti")


def test_feedforward_reproduces_the_reference_acceleration():
    a, v = np.array([0.25, -0.1, 0.05]), np.array([0.3, 0.4, 0.0])
    u = feedforward_input(a, v)
    x = np.zeros(8)
    x[3:6], x[6], x[7] = v, u[1], u[2]  # steady attitude = reference (K = 1)
    np.testing.assert_allclose(dynamics(x, u)[3:6], a, atol=1e-12)


def test_feedforward_of_rest_is_hover():
    np.testing.assert_allclose(feedforward_input(np.zeros(3), np.zeros(3)), CRAZYFLIE.u_hover, atol=1e-15)


def test_horizon_refs_shape_and_times():
    m = Circle()
    refs = horizon_refs(m, 10.0, MPC_HORIZON, 0.05)
    assert refs.x_d.shape == (MPC_HORIZON, 8) and refs.u_d.shape == (MPC_HORIZON, 3)
    np.testing.assert_allclose(refs.x_d[0, :3], m.reference(10.05).p)
    np.testing.assert_allclose(refs.x_d[-1, 3:6], m.reference(10.0 + MPC_HORIZON * 0.05).v)


def test_hover_closed_loop_recovers_from_an_offset(rti):
    rti.reset()
    m = Hover()
    x0 = np.array([P_HOME[0] + 0.5, P_HOME[1] - 0.3, P_HOME[2] + 0.2, 0, 0, 0, 0, 0])
    run = closed_loop(rti, m, 8.0, x0=x0)
    err = np.linalg.norm(run["x"][:, :3] - run["ref"], axis=1)
    assert err[0] == pytest.approx(np.linalg.norm([0.5, 0.3, 0.2]))
    assert err[-1] < 0.01
    assert tracking_rmse(run, after=5.0) < 0.02
    assert run["ok"].all()


def test_rti_tracks_the_circle(rti):
    """Measured here: RMSE after the lead-in about 0.4 mm (model = plant, no delay)."""
    rti.reset()
    run = closed_loop(rti, by_name("circle"), 20.0)
    rmse = tracking_rmse(run, after=Circle().lead_in_s)
    assert rmse < 0.03
    # it really moved around the circle
    assert np.ptp(run["x"][:, 0]) > 1.8 and np.ptp(run["x"][:, 1]) > 1.8
    assert run["ok"].all()


def test_inputs_respect_bounds(rti):
    rti.reset()
    x0 = np.array([P_HOME[0] + 3.0, P_HOME[1], P_HOME[2] - 0.5, 0, 0, 0, 0, 0])  # far: saturates
    sol = rti.solve(x0, CRAZYFLIE.u_hover, horizon_refs(Hover(), 0.0))
    assert sol.ok
    lo, hi = np.array(CRAZYFLIE.u_min), np.array(CRAZYFLIE.u_max)
    assert np.all(sol.plan >= lo - 1e-6) and np.all(sol.plan <= hi + 1e-6)
    assert sol.u[2] == pytest.approx(-CRAZYFLIE.angle_max, abs=1e-3)  # pitch towards -x, at the limit
    assert sol.u[0] > CRAZYFLIE.g  # climbs


def test_ipopt_matches_rti_on_the_circle():
    ip = Nmpc("ipopt")
    run = closed_loop(ip, by_name("circle"), 8.0)
    fast = Nmpc("rti")
    run2 = closed_loop(fast, by_name("circle"), 8.0)
    np.testing.assert_allclose(run["x"][:, :3], run2["x"][:, :3], atol=5e-3)


def test_warm_start_and_reset(rti):
    rti.reset()
    assert not rti.warm
    m = Hover()
    x0 = np.array([*P_HOME, 0, 0, 0, 0, 0])
    cold = rti.solve(x0, CRAZYFLIE.u_hover, horizon_refs(m, 0.0))
    assert rti.warm and cold.iterations >= 1
    warm = rti.solve(x0, CRAZYFLIE.u_hover, horizon_refs(m, 0.05))
    assert warm.iterations == 1
    np.testing.assert_allclose(warm.u, CRAZYFLIE.u_hover, atol=1e-6)


def test_failed_solve_is_reported_and_resets(rti):
    rti.solve(np.array([*P_HOME, 0, 0, 0, 0, 0]), CRAZYFLIE.u_hover, horizon_refs(Hover(), 0.0))
    bad = np.full(8, np.nan)
    sol = rti.solve(bad, CRAZYFLIE.u_hover, horizon_refs(Hover(), 0.0))
    assert not sol.ok
    assert not rti.warm
    np.testing.assert_allclose(sol.u, CRAZYFLIE.u_hover)  # a failed solve answers a level hover (never applied)


def test_horizon_is_configurable():
    c = Nmpc("rti", horizon=12)
    sol = c.solve(np.array([*P_HOME, 0, 0, 0, 0, 0]), CRAZYFLIE.u_hover, horizon_refs(Hover(), 0.0, 12))
    assert sol.plan.shape == (12, 3)


def test_unknown_solver_rejected():
    with pytest.raises(ValueError, match="--solver"):
        Nmpc("nope")


def test_refs_type():
    r = Refs(np.zeros((3, 8)), np.zeros((3, 3)))
    assert r.x_d.shape == (3, 8)


@pytest.mark.parametrize("solver", ["rti", "ipopt"])
def test_keepout_zones_are_flown_around(solver):
    """The obstacle route's first leg goes through a zone: the MPC (both paths) flies around it, the edge's plan
    bends the reference along the zone, and the soft constraint keeps the UAV out of the zone."""
    from uavedge.missions import keepout_depth

    m = by_name("obstacles")
    c = Nmpc(solver, zones=1)
    run = closed_loop(c, m, 16.0)  # the first leg, past the first zone
    depth = keepout_depth(m.zones, run["x"][:, :3])
    assert depth.max() < 0.0, depth.max()
    assert run["x"][:, 0].max() > 3.0  # it got past the zone along the leg
    assert np.abs(run["x"][:, 1] - 4.0).max() > 0.5  # by going round it


def test_one_keepout_build_serves_any_zones():
    from uavedge.missions import Waypoints

    c = Nmpc("rti", horizon=20, zones=1)
    for zones in ((KeepOut(2.0, 0.0, 0.5),), (KeepOut(1.0, 0.2, 0.3), KeepOut(3.0, -0.2, 0.3))):
        c.reset()
        m = Waypoints(points=((0.0, 0.0, 1.0), (4.0, 0.0, 1.0)), speed=0.5, zones=zones)
        sol = c.solve(np.array([0.0, 0.0, 1.0, 0, 0, 0, 0, 0]), CRAZYFLIE.u_hover, horizon_refs(m, 2.0, 20))
        assert sol.ok
    with pytest.raises(ValueError, match="keep-out"):
        Nmpc("rti", horizon=20).solve(np.zeros(8), CRAZYFLIE.u_hover, horizon_refs(m, 0.0, 20))


def _fly_with(controller, mission, seconds, plant_d, given_d, plant=CRAZYFLIE):
    """A closed loop with no network over a plant with the disturbance ``plant_d`` (Eq. 1's), the controller
    told ``given_d`` (None: nothing); returns times, positions and references."""
    controller.reset()
    x = hover_state(mission.reference(0.0).p)
    u_prev = np.array(CRAZYFLIE.u_hover)
    ts, ps, refs_p = [], [], []
    for i in range(round(seconds / 0.05)):
        t = i * 0.05
        refs = horizon_refs(mission, t, controller.horizon, 0.05, CRAZYFLIE, given_d)
        sol = controller.solve(x, u_prev, refs)
        assert sol.ok
        ts.append(t), ps.append(x[:3].copy()), refs_p.append(mission.reference(t).p)
        x = integrate(x, sol.u, 0.05, 0.005, plant, plant_d)
        u_prev = sol.u
    return np.array(ts), np.array(ps), np.array(refs_p)


def test_the_disturbance_is_a_parameter_carried_through_the_horizon(rti):
    """Offset-free tracking: a hover pushed by a constant acceleration (a steady wind). Told the disturbance (the
    OCP's last parameters, which the references' feed-forward also compensates), the MPC holds the point; not
    told, it settles where the push balances its cost (measured: 0.12 m off)."""
    d = np.array([0.3, -0.2, 0.1, 0.0, 0.0])
    assert rti.ocp.npar == MPC_HORIZON * 11 + ND
    _, told, _ = _fly_with(rti, Hover(), 8.0, d, d)
    _, blind, _ = _fly_with(rti, Hover(), 8.0, d, None)
    assert np.linalg.norm(told[-1] - P_HOME) < 1e-3
    assert np.linalg.norm(blind[-1] - P_HOME) > 0.01


def test_an_attitude_reference_offset_is_flown_through():
    """An LLC that flies its attitude references offset (a trim error, 0.03 rad of roll, -0.02 rad of pitch):
    told the offsets, the MPC holds the hover point; not told, the tilt it does not know of holds the UAV off it
    (measured: 0.04 m)."""
    c = Nmpc("rti")
    d = np.array([0.0, 0.0, 0.0, 0.03, -0.02])
    _, told, _ = _fly_with(c, Hover(), 8.0, d, d)
    _, blind, _ = _fly_with(c, Hover(), 8.0, d, None)
    assert np.linalg.norm(told[-1] - P_HOME) < 1e-3
    assert np.linalg.norm(blind[-1] - P_HOME) > 0.02
