"""The onboard safety filter (a control barrier function on the PID's commanded acceleration): a vehicle aimed
through a keep-out zone slides round it instead of entering, and the onboard PID flies the obstacles route
without ever being inside a zone."""

import numpy as np
import pytest

from uav_agent.safety import KeepOutFilter
from uavedge.missions import KeepOut

ZONE = KeepOut(2.0, 0.0, 0.5)


def _fly(a_des_of, p0, v0, seconds=8.0, dt=0.01, lag=0.2):
    """A point mass whose acceleration follows the filtered command with a first-order lag (the attitude loop)."""
    f = KeepOutFilter((ZONE,), margin=0.15)
    p, v, a = np.array(p0, float), np.array(v0, float), np.zeros(2)
    closest, active = np.inf, 0
    for _ in range(int(seconds / dt)):
        cmd, on = f.filter(np.r_[p, 0.8], np.r_[v, 0.0], a_des_of(p, v))
        active += on
        a += (cmd - a) * dt / lag
        v += a * dt
        p += v * dt
        closest = min(closest, float(np.hypot(p[0] - ZONE.x, p[1] - ZONE.y)) - ZONE.radius)
    return p, closest, active


def _toward(goal, kp=2.5, kd=2.8):
    return lambda p, v: kp * (np.asarray(goal) - p) - kd * v


def test_aimed_straight_through_the_centre_it_stops_outside():
    p, closest, active = _fly(_toward((4.0, 0.0)), (0.0, 0.0), (0.5, 0.0))
    assert closest > 0.0 and active > 0  # never inside (the margin absorbs the lag), the filter did act
    assert p[0] < ZONE.x  # blocked: a pure PD aimed at the centre has no way round


def test_aimed_past_the_side_it_slides_round_and_goes_on():
    p, closest, _ = _fly(_toward((4.0, 0.1)), (0.0, 0.05), (0.5, 0.0), seconds=15.0)
    assert closest > 0.0 and p[0] > 3.5  # round the zone, and on to the goal


def test_far_from_every_zone_it_changes_nothing():
    f = KeepOutFilter((ZONE,))
    a, on = f.filter(np.array([-3.0, 0.0, 0.8]), np.array([0.5, 0.0, 0.0]), np.array([0.3, -0.2]))
    assert not on and np.allclose(a, [0.3, -0.2])


@pytest.mark.parametrize("profile", ["nominal", "blackout"])
def test_the_onboard_pid_flies_the_obstacles_route_and_never_enters_a_zone(profile):
    pytest.importorskip("casadi")
    from experiments.config import run_config
    from experiments.lab import run_virtual

    s = run_virtual(run_config(profile, policy="onboard-only", mission="obstacles", seed=1, plots=False), write=False)
    tr = s["tracking"]
    assert tr["keepout_violation_s"] == 0.0 and tr["keepout_max_depth_m"] == 0.0, tr
    assert tr["route_progress"] >= (1.0 if profile == "nominal" else 0.5), tr
    assert s["counters"]["uav"]["ticks_safety_filter"] > 0
    bare = run_virtual(  # the route's first 20 s hold its first zones (1.7 s inside there; 2.6-4.0 s in 60 s)
        run_config(profile, policy="onboard-only", mission="obstacles", seed=1, plots=False,
                   fallback="continue", agent_args=("--no-safety-filter",), duration_s=20.0),
        write=False,
    )  # fmt: skip
    assert bare["tracking"]["keepout_violation_s"] > 1.0  # without it the PID flies through
