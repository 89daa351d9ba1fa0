"""Missions: references are continuous, their derivatives are consistent, and bad specs are rejected."""

import numpy as np
import pytest

from uavedge import missions
from uavedge.params import P_HOME


def _numeric_derivative(f, t, h=1e-5):
    return (f(t + h) - f(t - h)) / (2 * h)


@pytest.mark.parametrize("name", missions.MISSIONS)
def test_velocity_and_acceleration_are_derivatives(name):
    m = missions.by_name(name)
    for t in np.linspace(0.1, 30.0, 61):
        r = m.reference(t)
        v_num = _numeric_derivative(lambda s: m.reference(s).p, t)
        a_num = _numeric_derivative(lambda s: m.reference(s).v, t)
        assert np.allclose(r.v, v_num, atol=1e-4), (name, t)
        assert np.allclose(r.a, a_num, atol=1e-3), (name, t)


def test_circle_defaults_match_the_paper():
    c = missions.by_name("circle")
    assert c.center == P_HOME and c.radius == 1.0 and c.speed == 0.5
    # starts at home, at rest: the UAV takes off hovering at the centre
    r0 = c.reference(0.0)
    assert np.allclose(r0.p, P_HOME) and np.allclose(r0.v, 0) and np.allclose(r0.a, 0)
    # after the lead-in: on the circle at the set speed, centripetal acceleration v^2 / R
    for t in np.linspace(c.lead_in_s, c.lead_in_s + 20, 41):
        r = c.reference(t)
        assert np.linalg.norm(r.p - np.array(P_HOME)) == pytest.approx(1.0, abs=1e-9)
        assert np.linalg.norm(r.v) == pytest.approx(0.5, abs=1e-9)
        assert np.linalg.norm(r.a) == pytest.approx(0.25, abs=1e-9)


def test_lead_in_is_smooth():
    """No step in velocity or acceleration anywhere (the UAV can fly it from rest)."""
    c = missions.by_name("circle")
    ts = np.arange(0, 12, 0.001)
    v = np.array([c.reference(t).v for t in ts])
    a = np.array([c.reference(t).a for t in ts])
    assert np.abs(np.diff(v, axis=0)).max() < 1e-3
    assert np.abs(np.diff(a, axis=0)).max() < 1e-3
    assert np.abs(a).max() < 0.6  # gentle: well inside what 15 deg of tilt gives (2.6 m/s^2)


def test_waypoints_pass_through_points_and_end_at_last():
    w = missions.by_name("waypoints")
    t = 0.0
    t0s, durs, starts, ends = w._legs
    for t0, dur, a, b in zip(t0s, durs, starts, ends):
        assert np.allclose(w.reference(t0).p, a)
        assert np.allclose(w.reference(t0 + dur).p, b)
        t = t0 + dur
    assert np.allclose(w.reference(t + 5).p, w.points[-1])
    assert np.allclose(w.reference(t + 5).v, 0)


def test_spec_round_trip():
    for name in missions.MISSIONS:
        m = missions.by_name(name)
        assert missions.from_spec(m.spec()) == m


@pytest.mark.parametrize("name", ["circle", "figure8"])
def test_a_horizon_past_the_lead_in_is_bit_for_bit_the_general_formulas(name):
    # all times past the lead-in take a shorter path (s = 1): the same values to the bit as the general formulas,
    # which a horizon that starts a little before the end of the lead-in takes
    m = missions.by_name(name)
    for t0 in (m.lead_in_s, m.lead_in_s + 0.013, 31.7):
        ts = t0 + 0.05 * np.arange(42)
        short = m.references(ts)
        general = m.references(np.concatenate([[m.lead_in_s - 0.5], ts]))
        for x, y in zip(short, general, strict=True):
            assert np.array_equal(x, y[1:]) and np.array_equal(np.signbit(x), np.signbit(y[1:])), (name, t0)


@pytest.mark.parametrize(
    "spec, field",
    [
        ({"kind": "spiral"}, "kind"),
        ({"kind": "circle", "radius": -1}, "radius"),
        ({"kind": "circle", "center": [1, 2]}, "center"),
        ({"kind": "hover", "point": "here"}, "point"),
        ({"kind": "waypoints", "points": []}, "points"),
        ({"kind": "waypoints", "points": [[0, 0, 1], [1, "x", 1]]}, "points[1]"),
        ("circle", "map"),
    ],
)
def test_bad_specs_name_the_field(spec, field):
    with pytest.raises(ValueError, match=field.replace("[", r"\[").replace("]", r"\]")):
        missions.from_spec(spec)


def test_unknown_mission_name_names_the_flag():
    with pytest.raises(ValueError, match="--mission"):
        missions.by_name("loop")


@pytest.mark.parametrize("name", missions.MISSIONS)
def test_vectorised_references_equal_the_scalar_ones(name):
    m = missions.by_name(name)
    times = np.concatenate([[-1.0, 0.0], np.linspace(0.01, 40.0, 333), [m.lead_in_s]])
    p, v, a = m.references(times)
    for i, t in enumerate(times):
        r = m.reference(float(t))
        assert np.allclose(p[i], r.p, atol=1e-12) and np.allclose(v[i], r.v, atol=1e-12)
        assert np.allclose(a[i], r.a, atol=1e-12), (name, t)


@pytest.mark.parametrize(
    "spec, field",
    [
        ({"kind": "circle", "radius": float("nan")}, "radius"),
        ({"kind": "circle", "speed": float("inf")}, "speed"),
        ({"kind": "circle", "center": [0, 1e300, 0]}, "center"),
        ({"kind": "circle", "lead_in_s": True}, "lead_in_s"),
        ({"kind": "hover", "point": [0, float("nan"), 1]}, "point"),
        ({"kind": "waypoints", "speed": 0}, "speed"),
    ],
)
def test_non_finite_or_out_of_range_specs_are_refused(spec, field):
    with pytest.raises(ValueError, match=field):
        missions.from_spec(spec)
