"""Delay compensation (Eq. 3-6) against hand-worked cases."""

import math

import numpy as np
import pytest

from edge_service.estimator import Estimator
from uavedge.params import CRAZYFLIE

A = np.array([CRAZYFLIE.a_x, CRAZYFLIE.a_y, CRAZYFLIE.a_z])


def test_uplink_delay_maps_capture_into_the_edge_clock():
    # UAV clock 5 s behind the edge: captured at 100.0 (UAV) = 105.0 (edge), arrives 105.2 -> l_u = 0.2
    assert Estimator.uplink_delay(100.0, 5.0, 105.2) == pytest.approx(0.2)
    assert Estimator.uplink_delay(100.0, None, 105.2) is None


def test_taylor_is_the_papers_first_order_form():
    """Eq. 5-6 by hand: p = (0,0,1), v = (1,0,0), level, hover thrust -> v_dot = (-a_x, 0, 0)."""
    est = Estimator(method="taylor")
    x = np.array([0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0, 0.0])
    e = est.estimate(x, t_capture=10.0, t_mission=3.0, offset=0.0, now=10.2)
    assert e.l_u == pytest.approx(0.2)
    np.testing.assert_allclose(e.x[:3], [0.2, 0.0, 1.0])  # p + v l_u
    np.testing.assert_allclose(e.x[3:6], [1.0 - 0.1 * 0.2, 0.0, 0.0])  # v + v_dot l_u
    assert e.t_mission == pytest.approx(3.2)


def test_taylor_attitude_follows_the_last_command():
    est = Estimator(method="taylor")
    est.record_command(9.0, [CRAZYFLIE.g, 0.1, -0.2])
    x = np.zeros(8)
    e = est.estimate(x, 10.0, 0.0, 0.0, 10.1)
    # phi_dot = (K phi_ref - phi) / tau = 0.1 / 0.5 = 0.2 rad/s -> phi_hat = 0.02
    assert e.x[6] == pytest.approx(0.02)
    assert e.x[7] == pytest.approx(-0.04)


def test_model_prediction_matches_the_closed_form():
    """Eq. 4 integrated exactly: level attitude, T = g -> v(t) = v0 e^{-At}, p = v0 (1 - e^{-At}) / A."""
    est = Estimator()
    x = np.array([1.0, 2.0, 3.0, 0.5, -0.4, 0.3, 0.0, 0.0])
    e = est.estimate(x, t_capture=50.0, t_mission=7.0, offset=-20.0, now=30.35)  # l_u = 0.35
    assert e.l_u == pytest.approx(0.35)
    t = 0.35
    np.testing.assert_allclose(e.x[3:6], x[3:6] * np.exp(-A * t), rtol=1e-9)
    np.testing.assert_allclose(e.x[:3], x[:3] + x[3:6] * (1 - np.exp(-A * t)) / A, rtol=1e-9)


def test_model_prediction_uses_the_commands_sent_during_the_delay():
    """Roll reference 0 until t = 10.1, then 0.2: phi(t) = 0.2 (1 - e^{-(t - 10.1)/tau}) at t = 10.3."""
    est = Estimator()
    est.record_command(9.5, CRAZYFLIE.u_hover)
    est.record_command(10.1, [CRAZYFLIE.g, 0.2, 0.0])
    x = np.zeros(8)
    e = est.estimate(x, 10.0, 0.0, 0.0, 10.3)
    assert e.x[6] == pytest.approx(0.2 * (1 - math.exp(-0.2 / CRAZYFLIE.tau_phi)), rel=1e-6)
    segs = est.segments(10.0, 10.3)
    assert [round(d, 9) for d, _ in segs] == [0.1, 0.2]
    np.testing.assert_allclose(segs[0][1], CRAZYFLIE.u_hover)


def test_before_any_command_hover_is_assumed():
    est = Estimator()
    np.testing.assert_allclose(est.input_at(0.0), CRAZYFLIE.u_hover)
    x = np.array([0, 4, 0.8, 0, 0, 0, 0, 0], float)
    np.testing.assert_allclose(est.estimate(x, 1.0, 0.0, 0.0, 1.5).x, x, atol=1e-12)


def test_no_offset_means_no_compensation():
    est = Estimator()
    x = np.array([0, 0, 1, 1, 0, 0, 0, 0], float)
    e = est.estimate(x, 123.0, 4.0, None, 999.0)
    assert e.l_u == 0.0 and e.l_u_raw is None
    np.testing.assert_allclose(e.x, x)
    assert e.t_mission == 4.0


def test_delay_is_clamped():
    est = Estimator(max_delay_s=0.5)
    x = np.zeros(8)
    assert est.estimate(x, 10.0, 0.0, 0.0, 9.9).l_u == 0.0  # negative (sync error) -> 0
    e = est.estimate(x, 10.0, 0.0, 0.0, 15.0)
    assert e.l_u == 0.5 and e.l_u_raw == pytest.approx(5.0)


def test_lookahead_predicts_past_the_uplink_delay():
    est = Estimator(method="taylor", lookahead_s=0.05)
    x = np.array([0, 0, 0, 2.0, 0, 0, 0, 0], float)
    e = est.estimate(x, 10.0, 1.0, 0.0, 10.1)
    assert e.horizon_s == pytest.approx(0.15)
    assert e.x[0] == pytest.approx(0.3)
    assert e.t_mission == pytest.approx(1.15)


def test_history_is_pruned_but_keeps_the_command_in_effect():
    est = Estimator(history_s=1.0)
    for i in range(100):
        est.record_command(i * 0.05, [CRAZYFLIE.g, 0.001 * i, 0.0])
    assert len(est.history) < 30
    np.testing.assert_allclose(est.input_at(4.0)[1], 0.080)
    np.testing.assert_allclose(est.last_input[1], 0.099)


def test_unknown_method_rejected():
    with pytest.raises(ValueError, match="--estimator"):
        Estimator(method="kalman")
