"""The simulated vehicle (Eq. 1 via the shared model, RK4 >= 200 Hz), wind and odometry."""

import numpy as np
import pytest

from uav_agent.vehicles.sim import Odometry, Vehicle, Wind
from uavedge.model import hover_state, integrate
from uavedge.params import CRAZYFLIE


def test_hover_input_holds_position():
    v = Vehicle(hover_state((0, 4, 0.8)))
    for _ in range(100):
        v.step(CRAZYFLIE.u_hover, 0.02)
    assert np.allclose(v.x[:3], (0, 4, 0.8), atol=1e-9)


def test_step_matches_shared_model_integrate():
    x0 = hover_state((0, 0, 1))
    u = np.array([10.5, 0.05, -0.03])
    v = Vehicle(x0, physics_hz=400)
    v.step(u, 0.5)
    assert np.allclose(v.x, integrate(x0, u, 0.5, max_step=1 / 400), atol=1e-9)


def test_input_is_saturated_before_the_llc():
    v = Vehicle()
    v.step([100.0, 2.0, -2.0], 0.01)
    assert v.u[0] == CRAZYFLIE.t_max and v.u[1] == CRAZYFLIE.angle_max and v.u[2] == -CRAZYFLIE.angle_max


@pytest.mark.parametrize("hz", [0.0, -5.0, float("nan")])
def test_a_physics_rate_that_is_not_positive_is_refused(hz):
    with pytest.raises(ValueError, match="physics_hz"):
        Vehicle(physics_hz=hz)


def test_steady_wind_pushes_downwind():
    v = Vehicle(hover_state((0, 0, 1)), wind=Wind(mean=(2.0, 0.0, 0.0)))
    for _ in range(50):
        v.step(CRAZYFLIE.u_hover, 0.02)
    assert v.x[3] > 0.15 and v.x[0] > 0.05
    assert abs(v.x[1]) < 1e-9


def test_gusts_are_seeded():
    runs = []
    for _ in range(2):
        v = Vehicle(hover_state(), wind=Wind(gust_std=1.0), seed=7)
        for _ in range(20):
            v.step(CRAZYFLIE.u_hover, 0.02)
        runs.append(v.x.copy())
    assert np.allclose(runs[0], runs[1]) and np.abs(runs[0][3:5]).max() > 0


def test_odometry_noise_is_vicon_like():
    odo = Odometry(rate_hz=100, seed=1)
    x = hover_state((1, 2, 3))
    m = np.array([odo.measure(x, 0.01 * k) for k in range(2000)])
    assert odo.period == pytest.approx(0.01)
    assert np.std(m[:, 0]) == pytest.approx(0.002, rel=0.15)
    assert np.std(m[:, 3]) == pytest.approx(0.005, rel=0.15)
    assert np.allclose(Odometry(50, 0, 0, 0).measure(x), x)


def test_noise_and_gusts_are_functions_of_the_seed_and_the_time():
    """Common random numbers: however a run steps (real time jitters, virtual time does not), the same seed gives
    the same sensor noise and the same gusts at the same mission time."""
    a, b = Odometry(50, seed=7), Odometry(50, seed=7)
    x = hover_state((0, 0, 1))
    times = [0.02 * k for k in range(200)]
    sparse = {t: a.measure(x, t) for t in times[::3]}  # one run samples every third period ...
    dense = {t: b.measure(x, t + 0.003) for t in times}  # ... the other every period, 3 ms later
    for t, v in sparse.items():
        np.testing.assert_allclose(v, dense[t])
    assert not np.allclose(Odometry(50, seed=8).measure(x, 1.0), a.measure(x, 1.02))
    w = Wind(gust_std=0.3)
    v1, v2 = Vehicle(x, wind=w, seed=3, t0=-4.0), Vehicle(x, wind=w, seed=3, t0=-2.0)
    np.testing.assert_allclose(v1.gust(5.0), v2.gust(5.0))
    assert np.linalg.norm(v1.gust(5.0)) > 0


def test_odometry_rate_validated():
    with pytest.raises(ValueError, match="--sensor-rate"):
        Odometry(rate_hz=0)
