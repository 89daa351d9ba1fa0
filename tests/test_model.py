"""Eq. 1 through both ops namespaces (numpy and CasADi) and the RK4 integrator."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uavedge.model import NUMPY_OPS, dynamics, hover_state, integrate, rk4_floats, rk4_step, saturate
from uavedge.params import CRAZYFLIE, ND, NU, NX

ca = pytest.importorskip("casadi")
from edge_service.mpc import CASADI_OPS  # noqa: E402

finite = st.floats(-3, 3, allow_nan=False, allow_infinity=False)
angles = st.floats(-0.6, 0.6, allow_nan=False, allow_infinity=False)
states = st.tuples(finite, finite, finite, finite, finite, finite, angles, angles)
inputs = st.tuples(st.floats(0, 20, allow_nan=False), angles, angles)

_xs, _us = ca.SX.sym("x", NX), ca.SX.sym("u", NU)
F_CA = ca.Function("f", [_xs, _us], [dynamics(_xs, _us, CRAZYFLIE, CASADI_OPS)])
RK4_CA = ca.Function("rk4", [_xs, _us], [rk4_step(_xs, _us, 0.05, CRAZYFLIE, CASADI_OPS)])


@settings(max_examples=200, deadline=None)
@given(states, inputs)
def test_dynamics_numpy_matches_casadi(x, u):
    a = dynamics(np.array(x), np.array(u), CRAZYFLIE, NUMPY_OPS)
    b = np.asarray(F_CA(x, u)).ravel()
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(states, inputs)
def test_rk4_numpy_matches_casadi(x, u):
    a = rk4_step(np.array(x), np.array(u), 0.05, CRAZYFLIE, NUMPY_OPS)
    b = np.asarray(RK4_CA(x, u)).ravel()
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_hover_is_an_equilibrium():
    x = hover_state((0.0, 4.0, 0.8))
    np.testing.assert_allclose(dynamics(x, np.array(CRAZYFLIE.u_hover)), np.zeros(NX), atol=1e-15)
    np.testing.assert_allclose(integrate(x, CRAZYFLIE.u_hover, 2.0), x, atol=1e-12)


def test_thrust_vector_directions():
    # pitch theta > 0 accelerates +x, roll phi > 0 accelerates -y (R_{x,y} as in the LTU model)
    T, ang = CRAZYFLIE.g, 0.1
    xd = dynamics(np.array([0, 0, 0, 0, 0, 0, 0.0, ang]), np.array([T, 0, ang]))
    assert xd[3] == pytest.approx(T * math.sin(ang)) and xd[7] == pytest.approx(0.0)
    yd = dynamics(np.array([0, 0, 0, 0, 0, 0, ang, 0.0]), np.array([T, ang, 0]))
    assert yd[4] == pytest.approx(-T * math.sin(ang))


def test_integrate_matches_analytic_damping():
    # level attitude, T = g: v(t) = v0 exp(-A t), p(t) = v0 (1 - exp(-A t)) / A
    x = hover_state()
    x[3:6] = (1.0, -0.5, 0.2)
    t = 1.3
    out = integrate(x, CRAZYFLIE.u_hover, t)
    A = np.array([CRAZYFLIE.a_x, CRAZYFLIE.a_y, CRAZYFLIE.a_z])
    np.testing.assert_allclose(out[3:6], x[3:6] * np.exp(-A * t), rtol=1e-9)
    np.testing.assert_allclose(out[0:3], x[3:6] * (1 - np.exp(-A * t)) / A, rtol=1e-9)


def test_rk4_converges_with_order_four():
    x = np.array([0, 0, 0, 0.3, -0.2, 0.1, 0.2, -0.1])
    u = np.array([11.0, -0.2, 0.25])
    ref = integrate(x, u, 1.0, max_step=1e-4)
    e1 = np.abs(integrate(x, u, 1.0, max_step=0.1) - ref).max()
    e2 = np.abs(integrate(x, u, 1.0, max_step=0.05) - ref).max()
    assert e2 < e1 / 10  # 2^4 = 16 in theory


def test_saturate_clips_to_bounds():
    u = saturate(np.array([100.0, -1.0, 1.0]))
    np.testing.assert_allclose(u, [CRAZYFLIE.t_max, -CRAZYFLIE.angle_max, CRAZYFLIE.angle_max])


disturbances = st.tuples(finite, finite, finite, st.floats(-0.5, 0.5), st.floats(-0.5, 0.5))
_ds = ca.SX.sym("d", ND)
F_CA_D = ca.Function("fd", [_xs, _us, _ds], [dynamics(_xs, _us, CRAZYFLIE, CASADI_OPS, _ds)])
RK4_CA_D = ca.Function("rk4d", [_xs, _us, _ds], [rk4_step(_xs, _us, 0.05, CRAZYFLIE, CASADI_OPS, d=_ds)])


@settings(max_examples=100, deadline=None)
@given(states, inputs, disturbances)
def test_the_disturbed_model_is_one_model_on_both_sides(x, u, d):
    """Eq. 1 with its disturbance: the same in numpy, in floats and in CasADi (the MPC's)."""
    a = dynamics(np.array(x), np.array(u), CRAZYFLIE, NUMPY_OPS, np.array(d))
    np.testing.assert_allclose(a, np.asarray(F_CA_D(x, u, d)).ravel(), rtol=1e-12, atol=1e-12)
    b = rk4_step(np.array(x), np.array(u), 0.05, CRAZYFLIE, NUMPY_OPS, np.array(d))
    np.testing.assert_allclose(b, np.asarray(RK4_CA_D(x, u, d)).ravel(), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b, rk4_floats(x, u, 0.05, CRAZYFLIE, d), rtol=1e-12, atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(states, inputs, disturbances)
def test_what_the_disturbance_does(x, u, d):
    """d_x..d_z add to the acceleration; d_phi, d_theta offset the attitude references; d = 0 is the model."""
    x, u = np.array(x), np.array(u)
    nominal = dynamics(x, u)
    np.testing.assert_array_equal(dynamics(x, u, d=np.zeros(ND)), nominal)
    out = dynamics(x, u, d=np.array(d))
    np.testing.assert_allclose(out[:3], nominal[:3])
    np.testing.assert_allclose(out[3:6], nominal[3:6] + np.array(d[:3]), atol=1e-12)
    gain = np.array([CRAZYFLIE.k_phi / CRAZYFLIE.tau_phi, CRAZYFLIE.k_theta / CRAZYFLIE.tau_theta])
    np.testing.assert_allclose(out[6:8], nominal[6:8] + gain * np.array(d[3:]), atol=1e-12)


def test_integrate_through_chains_integrate_bit_for_bit():
    """The segments are integrated over floats from the first to the last, without numpy between them: the same
    floats as integrate() segment by segment, with and without a disturbance."""
    from uavedge.history import integrate_through

    rng = np.random.default_rng(3)
    for _ in range(50):
        x = rng.normal(size=8) * 0.3
        segments = [(float(rng.uniform(0.001, 0.12)), rng.normal(size=3) * 0.2 + [9.81, 0, 0]) for _ in range(6)]
        for d in (None, rng.normal(size=5) * 0.1):
            chained = np.array(x, dtype=float)
            for duration, u in segments:
                chained = integrate(chained, u, duration, 0.05, d=d)
            assert integrate_through(x, segments, 0.05, d=d).tobytes() == chained.tobytes()


def _rk4_over_dynamics(x, u, dt, p, d):
    """RK4 over :func:`dynamics` with FLOAT_OPS, stage by stage: rk4_floats' definition, as it was written."""
    from uavedge.model import FLOAT_OPS

    def f(y):
        return dynamics(y, u, p, FLOAT_OPS, d)

    k1 = f(x)
    k2 = f(tuple(a + dt / 2 * k for a, k in zip(x, k1, strict=True)))
    k3 = f(tuple(a + dt / 2 * k for a, k in zip(x, k2, strict=True)))
    k4 = f(tuple(a + dt * k for a, k in zip(x, k3, strict=True)))
    return tuple(a + dt / 6 * (q1 + 2 * q2 + 2 * q3 + q4) for a, q1, q2, q3, q4 in zip(x, k1, k2, k3, k4, strict=True))


def test_rk4_floats_is_rk4_over_dynamics_to_the_bit():
    """The hot loop's written-out Eq. 1 (the stages share what they read) gives the very floats of RK4 over
    :func:`dynamics`: the lab's telemetry does not move when it is made faster. 20 steps from each of 1,000 seeded
    random states (a last-bit difference in one stage mostly vanishes in a step's sum: over 20 steps it shows),
    with and without a disturbance, on the model and on the realistic plant."""
    import random

    from uav_agent.vehicles.sim import PLANTS, mismatched

    rnd = random.Random(20261218)
    for p in (CRAZYFLIE, mismatched(CRAZYFLIE, PLANTS["realistic"].mismatch)):
        for i in range(500):
            x = a = tuple(rnd.uniform(-3, 3) for _ in range(6)) + tuple(rnd.uniform(-0.5, 0.5) for _ in range(2))
            u = (rnd.uniform(2, 19), rnd.uniform(-0.4, 0.4), rnd.uniform(-0.4, 0.4))
            d = None if i % 2 else tuple(rnd.uniform(-1, 1) for _ in range(3)) + (rnd.uniform(-0.1, 0.1),) * 2
            dt = rnd.choice((0.0025, 0.005, 0.02, 0.05))
            for _ in range(20):
                x, a = rk4_floats(x, u, dt, p, d), _rk4_over_dynamics(a, u, dt, p, d)
            assert x == a, (p, u, d, dt)
