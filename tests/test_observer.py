"""The edge's disturbance observer (offset-free tracking): it finds the disturbance a plant that is not the model
shows, stays bounded whatever it is fed, and starts again after an outage and in a new session."""

import math
from dataclasses import replace

import numpy as np
import pytest

from edge_service.estimator import Estimator
from edge_service.observer import DisturbanceObserver
from uavedge.history import InputHistory
from uavedge.model import hover_state, integrate
from uavedge.params import CRAZYFLIE, D_ACCEL_MAX, D_ATTITUDE_MAX, DEFAULT_OBSERVER, ND

DT = 0.02  # 50 Hz states
HOVER = np.array(CRAZYFLIE.u_hover)
NOISE = np.array([0.002] * 3 + [0.005] * 3 + [0.0002] * 2)  # the Vicon-like odometry's


def fly(ob, plant_d, seconds, *, plant=CRAZYFLIE, inputs=None, t0=0.0, x0=None, noise=True, seed=0, send_u=True,
        trace=None):  # fmt: skip
    """Feed ``ob`` the states of a plant (Eq. 1 with ``plant``'s parameters and the disturbance ``plant_d``)
    flown with ``inputs(t)`` (default: hover), 50 Hz, Vicon-like noise; returns the last true state (and appends
    each estimate to ``trace``)."""
    rng = np.random.default_rng(seed)
    x = hover_state((0.0, 4.0, 0.8)) if x0 is None else np.array(x0, float)
    u = HOVER if inputs is None else inputs(t0)
    for k in range(round(seconds / DT)):
        t = t0 + k * DT
        z = x + (NOISE * rng.standard_normal(8) if noise else 0.0)
        ob.observe(z, t, t + 1000.0, u if send_u else None)  # the edge's clock is 1000 s ahead
        if trace is not None:
            trace.append(ob.d)
        u = HOVER if inputs is None else inputs(t)
        x = integrate(x, u, DT, 0.0025, plant, plant_d)
    return x


def test_a_steady_acceleration_bias_is_found():
    d_true = np.array([0.14, -0.07, 0.05, 0.0, 0.0])  # a 1 m/s wind east through the realistic drag, and so on
    ob = DisturbanceObserver(InputHistory(HOVER))
    fly(ob, d_true, 3.0)
    np.testing.assert_allclose(ob.d[:3], d_true[:3], atol=0.03)
    assert abs(ob.d[3]) < 0.1 and abs(ob.d[4]) < 0.1  # the attitude loops are not excited: near the model's


def test_an_attitude_trim_error_is_found_as_a_reference_offset():
    """An LLC that flies its attitude references offset (a trim error: +0.03 rad roll, -0.02 rad pitch) is found
    as d_phi, d_theta, however the loops are excited."""
    d_true = np.array([0.0, 0.0, 0.0, 0.03, -0.02])

    def weave(t):
        return np.array([CRAZYFLIE.g, 0.1 * math.sin(1.3 * t), 0.08 * math.cos(0.7 * t)])

    for inputs in (None, weave):
        ob, trace = DisturbanceObserver(InputHistory(HOVER)), []
        fly(ob, d_true, 4.0, inputs=inputs, trace=trace)
        np.testing.assert_allclose(np.mean(trace[-50:], axis=0)[3:], d_true[3:], atol=0.002)  # the last second's
        assert np.all(np.abs(np.array(trace[-50:])[:, 3:] - d_true[3:]) < 0.01)  # each state's


def test_a_slower_attitude_loop_is_followed_by_the_offset_that_makes_it_fly_the_model():
    """The realistic plant's attitude loops are 20 % slower than the model's (tau 0.6 s, not 0.5 s). The offset
    that makes the model's loop fly as the plant's is d = (phi_ref - phi) (tau_model / tau_plant - 1), which
    changes as fast as the attitude is asked to; the observer follows it within a few states."""
    plant = replace(CRAZYFLIE, tau_phi=0.6, tau_theta=0.6)

    def weave(t):
        return np.array([CRAZYFLIE.g, 0.2 * math.sin(1.8 * t), 0.2 * math.cos(0.9 * t)])

    ob = DisturbanceObserver(InputHistory(HOVER))
    rng = np.random.default_rng(0)
    x, u = hover_state((0.0, 4.0, 0.8)), HOVER
    x_prev, got, want = x, [], []
    for k in range(350):  # 7 s; judged over the last 5
        t = k * DT
        ob.observe(x + NOISE * rng.standard_normal(8), t, t + 1000.0, u)
        if t >= 2.0:
            got.append(ob.d[3:])
            want.append((u[1:] - x_prev[6:8]) * (0.5 / 0.6 - 1))  # over the step just observed
        x_prev, u = x, weave(t)
        x = integrate(x, u, DT, 0.0025, plant)
    got, want = np.array(got), np.array(want)
    for j in range(2):  # measured: correlation 0.98 and 0.97, RMS error 19 % and 26 % of the offset's
        assert np.corrcoef(got[:, j], want[:, j])[0, 1] > 0.93
        assert np.sqrt(np.mean((got[:, j] - want[:, j]) ** 2)) < 0.35 * np.sqrt(np.mean(want[:, j] ** 2))
    # the model itself flown the same way: no offset, no bias
    ob = DisturbanceObserver(InputHistory(HOVER))
    fly(ob, None, 10.0, inputs=weave)
    assert np.all(np.abs(ob.d[3:]) < 0.002) and np.all(np.abs(ob.d[:3]) < 0.06)


def test_noise_alone_leaves_d_near_zero():
    ob = DisturbanceObserver(InputHistory(HOVER))
    ds = []
    for s in range(5):
        ob.reset()
        fly(ob, None, 6.0, seed=s)
        ds.append(ob.d)
    assert np.abs(np.array(ds)[:, :3]).max() < 0.1


def test_d_is_clipped_to_its_physical_bounds():
    """A disturbance far beyond any plausible one (5 m/s^2, attitude references 0.5 rad off) saturates the
    estimate at its bounds; it never runs away."""
    ob = DisturbanceObserver(InputHistory(HOVER))
    fly(ob, np.array([5.0, -5.0, 5.0, 0.5, -0.5]), 4.0)
    np.testing.assert_allclose(ob.d, [D_ACCEL_MAX, -D_ACCEL_MAX, D_ACCEL_MAX, D_ATTITUDE_MAX, -D_ATTITUDE_MAX])
    # garbage states (each 1 m off the last) never take it beyond the bounds either
    rng = np.random.default_rng(1)
    for k in range(200):
        ob.observe(rng.normal(0, 1, 8), 10 + k * DT, 1010 + k * DT, HOVER)
        assert np.all(np.abs(ob.d) <= [D_ACCEL_MAX] * 3 + [D_ATTITUDE_MAX] * 2)


def test_an_outage_resets_it_and_a_short_gap_does_not():
    d_true = np.array([0.3, 0.0, 0.0, 0.0, 0.0])
    ob = DisturbanceObserver(InputHistory(HOVER))
    x = fly(ob, d_true, 3.0)
    assert ob.d[0] == pytest.approx(0.3, abs=0.05)
    gap = 0.6  # lost states, shorter than reset_after_s: the filter bridges it
    assert gap < DEFAULT_OBSERVER.reset_after_s
    x = fly(ob, d_true, 1.0, t0=3.0 + gap, x0=x)
    assert ob.resets == 0 and ob.d[0] == pytest.approx(0.3, abs=0.05)
    t = 4.0 + gap + DEFAULT_OBSERVER.reset_after_s + 0.1  # an outage
    assert ob.observe(x, t, t + 1000.0, HOVER) is True
    assert ob.resets == 1 and np.all(ob.d == 0.0) and ob.x is not None
    assert ob.observe(x, t + DT, t + 1000.0 + DT, HOVER) is False  # and it carries on from there


def test_an_older_state_is_ignored():
    ob = DisturbanceObserver(InputHistory(HOVER))
    fly(ob, np.array([0.2, 0, 0, 0, 0]), 2.0)
    d, x = ob.d, ob.x
    ob.observe(np.zeros(8), 1.0, 1001.0, HOVER)  # a state from a second ago
    np.testing.assert_array_equal(ob.d, d)
    np.testing.assert_array_equal(ob.x, x)


def test_without_the_states_input_it_uses_the_commands_sent():
    """An agent that does not say what it held: the commands the edge sent (its history, by edge-clock send
    time), here a tilt east the plant then holds. With them the observer sees no disturbance; had it assumed a
    hover, it would take the pitch that does not level off for a pitch reference offset, the tilt itself."""
    tilt = np.array([CRAZYFLIE.g / math.cos(0.05), 0.0, 0.05])
    hist = InputHistory(HOVER)
    hist.record(1000.0, tilt)  # sent at edge time 1000 s, that is t = 0 on the UAV's clock
    ob = DisturbanceObserver(hist)
    x0 = hover_state((0.0, 4.0, 0.8))
    x0[7] = 0.05  # already tilted
    fly(ob, None, 2.0, inputs=lambda t: tilt, x0=x0, send_u=False, noise=False)
    assert np.all(np.abs(ob.d) < 1e-3)
    hover_only = DisturbanceObserver(InputHistory(HOVER))  # no command recorded: it assumes a hover
    fly(hover_only, None, 2.0, inputs=lambda t: tilt, x0=x0, send_u=False, noise=False)
    assert hover_only.d[4] == pytest.approx(0.05, abs=0.005)  # a pitch that does not level off: "a trim error"


def test_the_estimator_predicts_through_the_delay_with_d():
    """Eq. 4 with the disturbance: a hovering UAV pushed by 0.5 m/s^2 east, its state 0.2 s old, is predicted
    0.5 * 0.5 * 0.2^2 = 1 cm further east than the nominal model would."""
    est = Estimator()
    off = Estimator(offset_free=False)
    assert off.d is None and off.observe(hover_state(), 0.0, 1000.0, 1000.0) is False
    est.observer._d = [0.5, 0.0, 0.0, 0.0, 0.0]  # as if estimated
    x = hover_state((0.0, 4.0, 0.8))
    a = est.estimate(x, t_capture=10.0, t_mission=10.0, offset=1000.0, now=1010.2)
    b = off.estimate(x, t_capture=10.0, t_mission=10.0, offset=1000.0, now=1010.2)
    assert a.d is not None and len(a.d) == ND and b.d is None
    assert a.x[0] - b.x[0] == pytest.approx(0.5 * 0.5 * 0.2**2, rel=0.02)
    assert a.x[3] - b.x[3] == pytest.approx(0.5 * 0.2, rel=0.02)
    taylor = Estimator(method="taylor")
    taylor.observer._d = [0.5, 0.0, 0.0, 0.0, 0.0]
    assert taylor.estimate(x, 10.0, 10.0, 1000.0, 1010.2).x[3] == pytest.approx(0.1, rel=1e-9)  # Eq. 5 with d
