"""Missions that need the MPC: the figure-8 (most of the tilt authority), keep-out zones and the obstacle route,
mission spec files, and the summary's keep-out and route metrics."""

import json

import numpy as np
import pytest

from experiments.summary import keepout_metrics, route_progress, summarize, telemetry_from_rows
from uavedge import missions
from uavedge.mission_file import load_mission
from uavedge.missions import Figure8, KeepOut, Waypoints, from_spec, keepout_depth, limits_used
from uavedge.params import KEEPOUT_MARGIN_M


def test_figure8_uses_most_of_the_tilt_but_stays_feasible():
    m = missions.by_name("figure8")
    used = limits_used(m)
    assert 0.7 <= used["tilt_share"] <= missions.LIMIT_MARGIN
    assert used["thrust_max_share"] < 0.9 and used["thrust_min_share"] < 0.9
    p, v, a = m.references(np.arange(0.0, 30.0, 0.01))
    dv = np.gradient(p, 0.01, axis=0)
    np.testing.assert_allclose(dv[5:-5], v[5:-5], atol=2e-3)  # v is the derivative of p ...
    np.testing.assert_allclose(np.gradient(v, 0.01, axis=0)[5:-5], a[5:-5], atol=5e-3)  # ... and a of v
    np.testing.assert_allclose(p[0], m.center) and np.testing.assert_allclose(v[0], 0)  # starts at rest
    assert np.ptp(p[:, 0]) == pytest.approx(2 * m.half_length, rel=1e-3)


def test_a_figure8_beyond_the_limits_is_refused():
    with pytest.raises(ValueError, match="tilt"):
        from_spec({"kind": "figure8", "period_s": 4.0})
    assert limits_used(Figure8(period_s=9.0))["tilt_share"] < limits_used(Figure8())["tilt_share"]


def test_the_obstacle_route_crosses_its_zones():
    m = missions.by_name("obstacles")
    assert isinstance(m, Waypoints) and len(m.zones) == 3
    p, _, _ = m.references(np.arange(0.0, 60.0, 0.05))
    assert (keepout_depth(m.zones, p) > 0).any()  # the reference itself goes through them
    assert from_spec(m.spec()) == m


@pytest.mark.parametrize(
    "zones, match",
    [
        ([{"center": [0.0, 4.0], "radius": 0.3}], r"zones\[0\] overlaps the start"),
        ([{"center": [2.0, 4.0], "radius": -1.0}], r"zones\[0\]\.radius"),
        ([{"center": [2.0, float("nan")], "radius": 0.5}], r"zones\[0\]\.center"),
        ([{"center": [2.0], "radius": 0.5}], r"zones\[0\]\.center"),
        ([{"center": [2.0, 4.0], "radius": 0.5, "height": 3}], r"zones\[0\]: unknown field 'height'"),
        ("far away", "zones must be a list"),
        ([[2.0, 4.0, 0.0]], r"zones\[0\]\.radius must be > 0"),
    ],
)
def test_bad_zones_are_refused_naming_the_field(zones, match):
    with pytest.raises(ValueError, match=match):
        from_spec({"kind": "obstacles", "zones": zones})


def test_mission_spec_files(tmp_path):
    j = tmp_path / "route.json"
    j.write_text(
        json.dumps(
            {
                "kind": "waypoints",
                "points": [[0, 0, 1], [3, 0, 1]],
                "speed": 0.4,
                "zones": [{"center": [1.5, 0.0], "radius": 0.4}],
            }
        )
    )
    m = load_mission(str(j))
    assert m.zones == (KeepOut(1.5, 0.0, 0.4),) and m.speed == 0.4
    t = tmp_path / "f8.toml"
    t.write_text('kind = "figure8"\nperiod_s = 8.0\nhalf_width = 0.5\n')
    assert load_mission(str(t)) == Figure8(period_s=8.0, half_width=0.5)
    bad = tmp_path / "bad.toml"
    bad.write_text('kind = "circle"\nradius = -2\n')
    with pytest.raises(ValueError, match=r"bad\.toml: mission: radius"):
        load_mission(str(bad))
    with pytest.raises(ValueError, match="no such mission file"):
        load_mission(str(tmp_path / "nope.json"))
    (tmp_path / "x.json").write_bytes(b"\xff{")
    with pytest.raises(ValueError, match=r"x\.json"):
        load_mission(str(tmp_path / "x.json"))
    with pytest.raises(ValueError, match="choose one of"):
        load_mission("loop")


def test_route_progress_follows_the_legs_in_order():
    route = np.array([[0, 0, 1], [4, 0, 1], [4, 3, 1], [0, 0, 1]], float)  # a closed route
    assert route_progress(route, route[:1]) == 0.0  # at the start (also the end): nothing flown
    half = np.array([[x, 0, 1] for x in np.linspace(0, 4, 20)] + [[4, y, 1] for y in np.linspace(0, 1.5, 8)])
    assert route_progress(route, half) == pytest.approx((4 + 1.5) / 12, abs=0.01)
    detour = np.array([[x, 0.8 * np.sin(np.pi * x / 4), 1] for x in np.linspace(0, 4, 40)])  # round a zone
    assert route_progress(route, detour) == pytest.approx(4 / 12, abs=0.01)
    assert route_progress(route, np.array([[10.0, 10.0, 1.0]])) == 0.0  # far off the route: no progress


def _rows(points, dt=0.02):
    return [
        {"t": dt * i, "px": p[0], "py": p[1], "pz": p[2], "mode": "edge", "reason": "ok", "error_m": 0.0}
        for i, p in enumerate(points)
    ]


def test_keepout_metrics_time_inside_and_depth():
    m = Waypoints(points=((0.0, 0.0, 1.0), (4.0, 0.0, 1.0)), zones=(KeepOut(2.0, 0.0, 0.5),))
    through = [(x, 0.0, 1.0) for x in np.arange(0.0, 4.01, 0.02)]  # 0.02 m per 0.02 s: 1 m/s
    out = keepout_metrics(telemetry_from_rows(_rows(through)), m)
    assert out["keepout_violation_s"] == pytest.approx(1.0, abs=0.05) and out["keepout_max_depth_m"] == 0.5
    assert out["route_progress"] == 1.0
    around = [(x, 0.8 if 1.2 < x < 2.8 else 0.0, 1.0) for x in np.arange(0.0, 4.01, 0.02)]
    clear = keepout_metrics(telemetry_from_rows(_rows(around)), m)
    assert clear["keepout_violation_s"] == 0.0 and clear["keepout_max_depth_m"] == 0.0


def test_summary_tracks_only_where_the_reference_is_feasible(tmp_path):
    spec = tmp_path / "line.json"
    spec.write_text(
        json.dumps(
            {
                "kind": "waypoints",
                "points": [[0, 0, 1], [4, 0, 1]],
                "speed": 1.0,
                "zones": [{"center": [2.0, 0.0], "radius": 0.5}],
            }
        )
    )
    m = load_mission(str(spec))
    t = np.arange(0.0, 10.0, 0.02)
    ref = m.positions(t)
    flown = ref.copy()
    inside = keepout_depth(m.zones, ref) > -KEEPOUT_MARGIN_M  # where the reference is inside the MPC's margin
    flown[inside, 1] += 0.9  # round the zone, 0.9 m off the reference
    rows = [{"t": ti, "px": p[0], "py": p[1], "pz": p[2], "mode": "edge", "reason": "ok"} for ti, p in zip(t, flown)]
    s = summarize(telemetry_from_rows(rows), mission=m)
    tr = s["tracking"]
    assert tr["keepout_violation_s"] == 0.0 and tr["route_progress"] == 1.0
    assert tr["max_error_m"] == 0.0  # the detour where the reference is infeasible is not a tracking error
