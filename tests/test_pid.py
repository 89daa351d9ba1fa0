"""Onboard PID (Eq. 7): hover, recovery from a 0.5 m offset, saturation, anti-windup, feed-forward.

Stated bounds (measured with the default gains, no noise): after a 0.5 m step the overshoot is below
0.02 m laterally and 0.04 m vertically; we assert <= 0.05 m (10 %) and settling within 0.05 m by 4 s.
"""

import numpy as np
import pytest

from uav_agent.pid import PidGains, PositionPid
from uav_agent.vehicles.sim import Vehicle
from uavedge.missions import Circle, Hover, Reference
from uavedge.model import hover_state
from uavedge.params import CRAZYFLIE, P_HOME

DT = 0.02


def fly(mission, x0, seconds, gains=PidGains()):
    v, pid = Vehicle(x0), PositionPid(gains)
    xs, us = [], []
    t = 0.0
    while t < seconds - 1e-9:
        u = pid.update(DT, v.x, mission.reference(t))
        v.step(u, DT)
        t += DT
        xs.append(v.x.copy())
        us.append(u)
    return np.array(xs), np.array(us), pid


def test_hover_is_an_equilibrium():
    xs, us, _ = fly(Hover(), hover_state(P_HOME), 5)
    assert np.abs(xs[:, :3] - P_HOME).max() < 1e-6
    assert np.allclose(us[-1], CRAZYFLIE.u_hover, atol=1e-6)


@pytest.mark.parametrize("axis,sign", [(0, 1), (1, -1), (2, -1), (2, 1)])
def test_recovers_from_half_metre_offset_without_overshoot(axis, sign):
    offset = np.zeros(3)
    offset[axis] = 0.5 * sign
    xs, _, _ = fly(Hover(), hover_state(np.array(P_HOME) + offset), 10)
    along = (xs[:, axis] - P_HOME[axis]) * sign  # starts at +0.5, overshoot means < 0
    assert -along.min() <= 0.05, f"overshoot {-along.min():.3f} m"
    err = np.linalg.norm(xs[:, :3] - P_HOME, axis=1)
    assert err[int(4 / DT) :].max() < 0.05
    assert err[-1] < 0.02


def test_output_saturated_as_eq7():
    _xs, us, _ = fly(Hover(), hover_state(np.array(P_HOME) + [3.0, -3.0, -2.0]), 2)
    lo, hi = np.array(CRAZYFLIE.u_min), np.array(CRAZYFLIE.u_max)
    assert (us >= lo - 1e-12).all() and (us <= hi + 1e-12).all()
    assert np.isclose(us[:, 1:], hi[1]).any()  # the angles did hit u_th


def test_anti_windup_integral_frozen_while_saturated():
    pid = PositionPid()
    far = Reference(np.array([5.0, 0.0, 1.0]), np.zeros(3), np.zeros(3))
    x = hover_state((0, 0, 1))
    for _ in range(500):
        pid.update(DT, x, far)
    assert pid.saturated
    assert abs(pid.integral[0]) < 1e-12  # x is pinned by pitch saturation: no wind-up
    # clamp: an unsaturated but persistent error never exceeds i_max
    pid2 = PositionPid()
    near = Reference(np.array([0.2, 0.0, 1.0]), np.zeros(3), np.zeros(3))
    for _ in range(5000):
        pid2.update(DT, x, near)
    assert not pid2.saturated
    assert pid2.integral[0] == pytest.approx(PidGains().i_max[0])  # reached the clamp, not beyond


def test_derivative_on_measurement_no_kick_on_reference_step():
    """A reference position step moves the output only by Kp*step (no derivative kick)."""
    pid = PositionPid(PidGains(att_boost=0.0))
    x = hover_state((0, 0, 1))
    a = pid.update(DT, x, Reference(np.array([0.0, 0, 1]), np.zeros(3), np.zeros(3)))
    b = pid.update(DT, x, Reference(np.array([0.01, 0, 1]), np.zeros(3), np.zeros(3)))
    expected = np.arctan2(PidGains().kp[0] * 0.01, CRAZYFLIE.g)
    assert b[2] - a[2] == pytest.approx(expected, rel=0.05)


def _circle_lag(ff: bool) -> float:
    c = Circle()
    xs, _, _ = fly(c, hover_state(c.reference(0).p), 24, PidGains(feed_forward=ff))
    ts = (np.arange(len(xs)) + 1) * DT
    ref = c.positions(ts)
    keep = ts > 12
    return float(np.linalg.norm(xs[keep, :3] - ref[keep], axis=1).mean())


def test_feed_forward_removes_circle_lag():
    with_ff, without = _circle_lag(True), _circle_lag(False)
    assert with_ff < 0.02, with_ff
    assert without > 0.1, without
