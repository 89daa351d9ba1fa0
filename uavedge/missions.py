"""Missions: reference trajectories p_ref(t), v_ref(t), a_ref(t) as functions of mission time t (seconds), and
the keep-out zones a mission may declare.

Both sides build the same mission from the spec the UAV declares in its ``hello`` (see :func:`from_spec`), so
the edge's horizon references and the onboard PID's targets come from one definition. A mission is named
(:data:`MISSIONS`) or given as a spec file (JSON or TOML, :func:`load_mission`).

Kinds: ``hover``; ``circle`` (the paper's); ``waypoints`` (straight legs, rest to rest); ``figure8`` (a fast
lemniscate that needs most of the vehicle's tilt authority, so the attitude loop's lag and input saturation
matter and the MPC's preview pays). Any kind may carry ``zones``: keep-out vertical cylinders that the edge's MPC
flies around (soft constraints) and the onboard PID knows nothing of; ``obstacles`` is the named route whose
straight legs cross such zones.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from uavedge.arrays import ArrayLike, Vec
from uavedge.model import tilt_for
from uavedge.params import CRAZYFLIE, KEEPOUT_MARGIN_M, P_HOME, VehicleParams


@dataclass(frozen=True)
class Reference:
    p: Vec  # position (m)
    v: Vec  # velocity (m/s), feed-forward for the PID
    a: Vec  # acceleration (m/s^2), feed-forward for the PID


def _smootherstep(s: float) -> tuple[float, float, float]:
    """Quintic 6s^5 - 15s^4 + 10s^3 on [0, 1] and its first two derivatives (C2 at both ends)."""
    if s <= 0.0:
        return 0.0, 0.0, 0.0
    if s >= 1.0:
        return 1.0, 0.0, 0.0
    return (s**3 * (10 - 15 * s + 6 * s * s), 30 * s * s * (1 - s) ** 2, 60 * s * (1 - s) * (1 - 2 * s))


@dataclass(frozen=True)
class KeepOut:
    """A keep-out zone: the vertical cylinder of ``radius`` around (x, y), at every height."""

    x: float
    y: float
    radius: float

    def depth(self, p: ArrayLike) -> Vec:
        """How far inside the zone each position (K x 2 or 3) is, in m: > 0 inside, <= 0 outside."""
        q = np.atleast_2d(np.asarray(p, dtype=float))
        out: Vec = self.radius - np.hypot(q[:, 0] - self.x, q[:, 1] - self.y)
        return out

    def spec(self) -> dict[str, Any]:
        return {"center": [self.x, self.y], "radius": self.radius}


def keepout_depth(zones: tuple[KeepOut, ...], p: ArrayLike) -> Vec:
    """The deepest penetration of any zone at each position (m; <= 0: outside all, -inf with no zones)."""
    q = np.atleast_2d(np.asarray(p, dtype=float))
    if not zones:
        return np.full(len(q), -np.inf)
    out: Vec = np.max(np.vstack([z.depth(q) for z in zones]), axis=0)
    return out


class Mission:
    kind: str = "mission"
    lead_in_s: float = 0.0  # tracking metrics are taken after the lead-in
    zones: tuple[KeepOut, ...] = ()  # keep-out cylinders (the subclasses' dataclass field)

    def route(self) -> Vec | None:
        """The polyline a route mission follows (K x 3), for its route progress; None for other missions."""
        return None

    def _zones_spec(self) -> dict[str, Any]:
        return {"zones": [z.spec() for z in self.zones]} if self.zones else {}

    def reference(self, t: float) -> Reference:
        raise NotImplementedError

    def spec(self) -> dict[str, Any]:
        raise NotImplementedError

    def references(self, times: ArrayLike) -> tuple[Vec, Vec, Vec]:
        """p, v, a at many times at once, each of shape (len(times), 3). Subclasses vectorise this; the
        edge calls it for every horizon (N = 40 points) at every tick."""
        refs = [self.reference(float(t)) for t in np.atleast_1d(np.asarray(times, dtype=float))]
        return (
            np.array([r.p for r in refs]).reshape(-1, 3),
            np.array([r.v for r in refs]).reshape(-1, 3),
            np.array([r.a for r in refs]).reshape(-1, 3),
        )

    def positions(self, times: ArrayLike) -> Vec:
        return self.references(times)[0]


@dataclass(frozen=True)
class Hover(Mission):
    """Hold one point (default p_home)."""

    point: tuple[float, float, float] = P_HOME
    zones: tuple[KeepOut, ...] = ()
    kind = "hover"

    def reference(self, t: float) -> Reference:
        return Reference(np.array(self.point, dtype=float), np.zeros(3), np.zeros(3))

    def references(self, times: ArrayLike) -> tuple[Vec, Vec, Vec]:
        n = len(np.atleast_1d(np.asarray(times)))
        return np.tile(np.array(self.point, float), (n, 1)), np.zeros((n, 3)), np.zeros((n, 3))

    def spec(self) -> dict[str, Any]:
        return {"kind": "hover", "point": list(self.point), **self._zones_spec()}


@dataclass(frozen=True)
class Circle(Mission):
    """A horizontal circle around ``center`` (default p_home, as the paper's experiment).

    The UAV starts hovering at the centre. During the lead-in the radius grows from 0 to R and the angular
    rate from 0 to speed / R, both along a C2 quintic, so position, velocity and acceleration are continuous:
    r(t) = R s(t/T), theta_dot(t) = omega s(t/T). After the lead-in it flies the circle at ``speed``.
    """

    center: tuple[float, float, float] = P_HOME
    radius: float = 1.0
    speed: float = 0.5
    lead_in_s: float = 6.0
    zones: tuple[KeepOut, ...] = ()
    kind = "circle"

    def __post_init__(self) -> None:
        if self.radius <= 0:
            raise ValueError("circle: radius must be > 0")
        if self.speed <= 0:
            raise ValueError("circle: speed must be > 0")
        if self.lead_in_s <= 0:
            raise ValueError("circle: lead_in_s must be > 0")

    def _angle(self, t: float) -> tuple[float, float, float]:
        """theta(t), theta_dot, theta_ddot with theta_dot = omega * s(t/T)."""
        omega, T = self.speed / self.radius, self.lead_in_s
        if t <= 0:
            return 0.0, 0.0, 0.0
        if t >= T:
            # integral of s over [0, 1] is 1/2 for the quintic
            return omega * (T / 2 + (t - T)), omega, 0.0
        s = t / T
        # integral of smootherstep from 0 to s: s^6 - 3 s^5 + 2.5 s^4
        integral = s**6 - 3 * s**5 + 2.5 * s**4
        sv, ds, _ = _smootherstep(s)
        return omega * T * integral, omega * sv, omega * ds / T

    def reference(self, t: float) -> Reference:
        T = self.lead_in_s
        s, ds, dds = _smootherstep(t / T)
        r, r_d, r_dd = self.radius * s, self.radius * ds / T, self.radius * dds / (T * T)
        th, th_d, th_dd = self._angle(t)
        c, sn = math.cos(th), math.sin(th)
        e_r, e_t = np.array([c, sn, 0.0]), np.array([-sn, c, 0.0])
        p = np.array(self.center, dtype=float) + r * e_r
        v = r_d * e_r + r * th_d * e_t
        a = (r_dd - r * th_d * th_d) * e_r + (r * th_dd + 2 * r_d * th_d) * e_t
        return Reference(p, v, a)

    def references(self, times: ArrayLike) -> tuple[Vec, Vec, Vec]:
        """The same formulas as :meth:`reference`, over an array of times (one numpy pass, column by column: the
        edge computes one horizon per command, so each numpy call counts)."""
        t = np.asarray(times, dtype=float)
        T, R, omega = self.lead_in_s, self.radius, self.speed / self.radius
        r: Vec | float
        r_d: Vec | float
        r_dd: Vec | float
        th_d: Vec | float
        th_dd: Vec | float
        if t.size and t.min() >= T:  # past the lead-in (almost every horizon): s = 1, its derivatives 0
            r, r_d, r_dd, th_d, th_dd = R * 1.0, R * 0.0 / T, R * 0.0 / (T * T), omega * 1.0, omega * 0.0 / T
            th = omega * (T / 2 + (t - T))
        else:
            s_ = np.minimum(np.maximum(t / T, 0.0), 1.0)  # np.clip's values, without its wrapper
            inside = (t > 0) & (t < T)
            sv = s_**3 * (10 - 15 * s_ + 6 * s_ * s_)
            ds = np.where(inside, 30 * s_ * s_ * (1 - s_) ** 2, 0.0)
            dds = np.where(inside, 60 * s_ * (1 - s_) * (1 - 2 * s_), 0.0)
            r, r_d, r_dd = R * sv, R * ds / T, R * dds / (T * T)
            th = np.where(t >= T, omega * (T / 2 + (t - T)), omega * T * (s_**6 - 3 * s_**5 + 2.5 * s_**4))
            th_d, th_dd = omega * sv, omega * ds / T
        c, sn = np.cos(th), np.sin(th)
        n = len(t)
        p, v, a = np.empty((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
        cx, cy, cz = (float(x) for x in self.center)
        # p = center + r e_r, v = r_d e_r + r th_d e_t, a = (r_dd - r th_d^2) e_r + (r th_dd + 2 r_d th_d) e_t with
        # e_r = (c, s, 0), e_t = (-s, c, 0)
        p[:, 0], p[:, 1], p[:, 2] = cx + r * c, cy + r * sn, cz
        rw = r * th_d
        v[:, 0], v[:, 1] = r_d * c + rw * -sn, r_d * sn + rw * c
        ar, at = r_dd - r * th_d * th_d, r * th_dd + 2 * r_d * th_d
        a[:, 0], a[:, 1] = ar * c + at * -sn, ar * sn + at * c
        return p, v, a

    def spec(self) -> dict[str, Any]:
        return {
            "kind": "circle",
            "center": list(self.center),
            "radius": self.radius,
            "speed": self.speed,
            "lead_in_s": self.lead_in_s,
            **self._zones_spec(),
        }


@dataclass(frozen=True)
class Waypoints(Mission):
    """Fly through ``points`` in order, starting at the first, on a quintic (rest-to-rest) per leg.

    Each leg lasts 1.875 d / speed (the quintic's peak speed is 1.875 times its mean), at least 1 s; the
    mission holds the last point afterwards.
    """

    points: tuple[tuple[float, float, float], ...] = (P_HOME, (1.0, 4.0, 1.0), (1.0, 5.0, 1.0), P_HOME)
    speed: float = 0.5
    zones: tuple[KeepOut, ...] = ()
    kind = "waypoints"

    def route(self) -> Vec | None:
        return np.array(self.points, dtype=float)

    def __post_init__(self) -> None:
        if len(self.points) < 1:
            raise ValueError("waypoints: need at least one point")
        if self.speed <= 0:
            raise ValueError("waypoints: speed must be > 0")
        for i, pt in enumerate(self.points):
            if len(pt) != 3:
                raise ValueError(f"waypoints: point {i} must have 3 coordinates")

    @functools.cached_property
    def _legs(self) -> tuple[Vec, Vec, Vec, Vec]:
        """(start times, durations, start points, end points) of the legs, computed once."""
        t0s, durs, a_s, b_s = [], [], [], []
        t = 0.0
        for pa, pb in itertools.pairwise(self.points):
            a, b = np.array(pa, float), np.array(pb, float)
            dur = max(1.0, 1.875 * float(np.linalg.norm(b - a)) / self.speed)
            t0s.append(t)
            durs.append(dur)
            a_s.append(a)
            b_s.append(b)
            t += dur
        return np.array(t0s), np.array(durs), np.array(a_s).reshape(-1, 3), np.array(b_s).reshape(-1, 3)

    def references(self, times: ArrayLike) -> tuple[Vec, Vec, Vec]:
        """The legs' quintics over an array of times (one numpy pass); the last point held after the last leg."""
        t = np.atleast_1d(np.asarray(times, dtype=float))
        t0s, durs, a_s, b_s = self._legs
        n = len(t)
        last = np.array(self.points[-1], float)
        if not len(durs):
            return np.tile(last, (n, 1)), np.zeros((n, 3)), np.zeros((n, 3))
        k = np.clip(np.searchsorted(t0s + durs, t, side="right"), 0, len(durs) - 1)
        after = t >= t0s[-1] + durs[-1]
        s_ = np.clip((t - t0s[k]) / durs[k], 0.0, 1.0)
        inside = (s_ > 0) & (s_ < 1)
        sv = s_**3 * (10 - 15 * s_ + 6 * s_ * s_)
        ds = np.where(inside, 30 * s_ * s_ * (1 - s_) ** 2, 0.0)
        dds = np.where(inside, 60 * s_ * (1 - s_) * (1 - 2 * s_), 0.0)
        d = b_s[k] - a_s[k]
        p = a_s[k] + sv[:, None] * d
        v = (ds / durs[k])[:, None] * d
        a = (dds / durs[k] ** 2)[:, None] * d
        p[after], v[after], a[after] = last, 0.0, 0.0
        return p, v, a

    def reference(self, t: float) -> Reference:
        p, v, a = self.references([t])
        return Reference(p[0], v[0], a[0])

    def spec(self) -> dict[str, Any]:
        return {
            "kind": "waypoints",
            "points": [list(p) for p in self.points],
            "speed": self.speed,
            **self._zones_spec(),
        }


@dataclass(frozen=True)
class Figure8(Mission):
    """A horizontal lemniscate (of Gerono) around ``center``, fast enough to need most of the tilt authority:

        x = cx + L sin(th),   y = cy + W sin(2 th),   th_dot = 2 pi / period  (after the lead-in)

    ``L`` = ``half_length`` (x extent +-L), ``W`` = ``half_width`` (each lobe +-W in y). The UAV starts hovering
    at the centre; during the lead-in the angular rate grows from 0 along a C2 quintic, as the circle's does, so
    position, velocity and acceleration are continuous. :func:`limits_used` says which share of the tilt and
    thrust limits it needs; :func:`from_spec` refuses one that leaves less than a 10 % margin.
    """

    center: tuple[float, float, float] = P_HOME
    half_length: float = 1.5
    half_width: float = 0.6
    period_s: float = 7.0  # 83 % of angle_max at the peak (limits_used), 1.7 m/s
    lead_in_s: float = 6.0
    zones: tuple[KeepOut, ...] = ()
    kind = "figure8"

    def __post_init__(self) -> None:
        if self.half_length <= 0 or self.half_width <= 0:
            raise ValueError("figure8: half_length and half_width must be > 0")
        if self.period_s <= 0 or self.lead_in_s <= 0:
            raise ValueError("figure8: period_s and lead_in_s must be > 0")

    def _angle(self, t: Vec) -> tuple[Vec, Vec, Vec]:
        """th, th_dot, th_ddot with th_dot = omega s(t/T) (the circle's lead-in)."""
        omega, T = 2 * math.pi / self.period_s, self.lead_in_s
        if t.size and t.min() >= T:  # past the lead-in (almost every horizon): the same values, fewer numpy calls
            return omega * (T / 2 + (t - T)), np.full(t.shape, omega * 1.0), np.full(t.shape, omega * 0.0 / T)
        s_ = np.minimum(np.maximum(t / T, 0.0), 1.0)
        inside = (t > 0) & (t < T)
        sv = s_**3 * (10 - 15 * s_ + 6 * s_ * s_)
        ds = np.where(inside, 30 * s_ * s_ * (1 - s_) ** 2, 0.0)
        th = np.where(t >= T, omega * (T / 2 + (t - T)), omega * T * (s_**6 - 3 * s_**5 + 2.5 * s_**4))
        return np.where(t > 0, th, 0.0), omega * sv, omega * ds / T

    def references(self, times: ArrayLike) -> tuple[Vec, Vec, Vec]:
        t = np.atleast_1d(np.asarray(times, dtype=float))
        th, thd, thdd = self._angle(t)
        L, W = self.half_length, self.half_width
        s1, c1, s2, c2 = np.sin(th), np.cos(th), np.sin(2 * th), np.cos(2 * th)
        n = len(t)
        p, v, a = np.empty((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
        cx, cy, cz = (float(x) for x in self.center)
        p[:, 0], p[:, 1], p[:, 2] = cx + L * s1, cy + W * s2, cz
        v[:, 0], v[:, 1] = L * c1 * thd, 2 * W * c2 * thd
        a[:, 0], a[:, 1] = -L * s1 * thd**2 + L * c1 * thdd, -4 * W * s2 * thd**2 + 2 * W * c2 * thdd
        return p, v, a

    def reference(self, t: float) -> Reference:
        p, v, a = self.references([t])
        return Reference(p[0], v[0], a[0])

    def spec(self) -> dict[str, Any]:
        return {
            "kind": "figure8",
            "center": list(self.center),
            "half_length": self.half_length,
            "half_width": self.half_width,
            "period_s": self.period_s,
            "lead_in_s": self.lead_in_s,
            **self._zones_spec(),
        }


# The named route that crosses keep-out zones: straight legs from the circle's centre out and back, each leg
# passing through a zone the reference ignores (the MPC flies around it; the onboard PID does not know of it).
OBSTACLE_ROUTE = ((0.0, 4.0, 0.8), (4.0, 4.0, 0.8), (4.0, 7.0, 0.8), (0.0, 7.0, 0.8), (0.0, 4.0, 0.8))
OBSTACLE_ZONES = (KeepOut(2.0, 4.0, 0.5), KeepOut(4.0, 5.5, 0.5), KeepOut(2.0, 7.0, 0.5))
MISSIONS = ("hover", "circle", "waypoints", "figure8", "obstacles")
LIMIT_MARGIN = 0.9  # a reference may use at most 90 % of the tilt and thrust limits


@functools.lru_cache(maxsize=64)
def _inflated(zones: tuple[KeepOut, ...], margin: float) -> Vec:
    """The zones as rows (centre x, y and radius + ``margin``), as :func:`around_zones` tests them."""
    out = np.array([(z.x, z.y, z.radius + margin) for z in zones], dtype=float).reshape(-1, 3)
    out.setflags(write=False)  # shared by every caller
    return out


def around_zones(pos: Vec, vel: Vec, zones: tuple[KeepOut, ...], margin: float = KEEPOUT_MARGIN_M) -> Vec:
    """The path around keep-out zones (the edge's plan and the onboard fallback's): each reference point inside a
    zone (inflated by ``margin``) moves across its direction of travel onto the zone's boundary, so a straight leg
    through a zone becomes the arc around it (on the leg's own side of the centre; a leg through the centre goes
    round on its left). The MPC's soft constraints then hold the UAV on that arc, and its linearisation starts
    where the optimum is; the onboard PID tracks the same arc behind its safety filter."""
    out = np.array(pos, dtype=float)
    table = _inflated(zones, margin)  # first, one test of every point against every zone: mostly none is inside
    if not (np.hypot(out[:, 0:1] - table[:, 0], out[:, 1:2] - table[:, 1]) < table[:, 2]).any():
        return out
    speed = np.hypot(vel[:, 0], vel[:, 1])
    moving = speed > 1e-6
    d = np.zeros((len(pos), 2))
    d[moving] = vel[moving, :2] / speed[moving, None]
    n = np.column_stack([-d[:, 1], d[:, 0]])  # left of the travel
    for z in zones:
        R = z.radius + margin
        rel = out[:, :2] - (z.x, z.y)
        inside = moving & (np.hypot(rel[:, 0], rel[:, 1]) < R)
        if not inside.any():
            continue  # (a point at rest inside a zone is not bent: the constraints still push the UAV out)
        s_along = np.einsum("ij,ij->i", rel, d)
        side = np.where(np.einsum("ij,ij->i", rel, n) >= -1e-9, 1.0, -1.0)
        h = side * np.sqrt(np.maximum(R * R - s_along * s_along, 0.0))
        bent = np.array((z.x, z.y)) + s_along[:, None] * d + h[:, None] * n
        out[inside, :2] = bent[inside]
    return out


def routed_references(mission: Mission, times: ArrayLike, dt: float) -> tuple[Vec, Vec, Vec]:
    """The mission's references at ``times`` (equally spaced by ``dt``), bent around its keep-out zones
    (:func:`around_zones`), the velocities and accelerations then following the bent path (finite differences;
    the first and last points have one-sided ones). The path the edge's MPC is given (its horizon's references)
    and the one the onboard fallback flies with ``continue``, defined once."""
    pos, vel, acc = mission.references(times)
    if mission.zones:
        bent = around_zones(pos, vel, mission.zones)
        if not np.array_equal(bent, pos):
            pos = bent
            vel = np.gradient(pos, dt, axis=0)
            acc = np.gradient(vel, dt, axis=0)
    return pos, vel, acc


MAX_COORD_M = 1e4  # a mission spans at most 10 km from the origin
MAX_SPEED_MS = 50.0


def _number(value: Any, field_name: str, lo: float, hi: float) -> float:
    """A finite number in [lo, hi]; a received spec may carry anything (NaN, 1e308, strings)."""
    if isinstance(value, bool):
        raise ValueError(f"mission: {field_name} must be a number")
    try:
        v = float(value)
    except OverflowError:  # an integer too large for a float: out of range, as 1e309 is
        v = math.inf
    except (TypeError, ValueError):
        raise ValueError(f"mission: {field_name} must be a number") from None
    if not math.isfinite(v) or not lo <= v <= hi:
        raise ValueError(f"mission: {field_name} must be a finite number in [{lo:g}, {hi:g}]")
    return v


def _point(value: Any, field_name: str) -> tuple[float, float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise ValueError(f"mission: {field_name} must be a list of 3 numbers")
    return tuple(_number(v, field_name, -MAX_COORD_M, MAX_COORD_M) for v in value)  # type: ignore[return-value]


def _zones(value: Any) -> tuple[KeepOut, ...]:
    if not isinstance(value, (list, tuple)) or len(value) > 64:
        raise ValueError("mission: zones must be a list of at most 64 zones")
    out = []
    for i, z in enumerate(value):
        where = f"zones[{i}]"
        if isinstance(z, dict):
            unknown = set(z) - {"center", "radius"}
            if unknown:
                raise ValueError(f"mission: {where}: unknown field {sorted(unknown)[0]!r} (fields: center, radius)")
            c = z.get("center")
            if not isinstance(c, (list, tuple)) or len(c) != 2:
                raise ValueError(f"mission: {where}.center must be a list of 2 numbers [x, y]")
            x, y = (_number(v, f"{where}.center", -MAX_COORD_M, MAX_COORD_M) for v in c)
            r = _number(z.get("radius"), f"{where}.radius", 0.0, MAX_COORD_M)
        elif isinstance(z, (list, tuple)) and len(z) == 3:
            x, y = (_number(v, f"{where}", -MAX_COORD_M, MAX_COORD_M) for v in z[:2])
            r = _number(z[2], f"{where}.radius", 0.0, MAX_COORD_M)
        else:
            raise ValueError(f"mission: {where} must be {{center: [x, y], radius: r}} or [x, y, r]")
        if r <= 0:
            raise ValueError(f"mission: {where}.radius must be > 0, got {r:g}")
        out.append(KeepOut(x, y, r))
    return tuple(out)


def limits_used(
    mission: Mission, p: VehicleParams = CRAZYFLIE, horizon_s: float = 120.0, dt: float = 0.02
) -> dict[str, float]:
    """The share of the vehicle's limits the reference needs over ``horizon_s``: the steady tilt (the inverse of
    Eq. 1 of a_ref + A v_ref + g) against ``angle_max``, and the thrust against its bounds."""
    t = np.arange(0.0, horizon_s, dt)
    _, v, a = mission.references(t)
    f = a + np.array([p.a_x, p.a_y, p.a_z]) * v
    f[:, 2] += p.g
    u = np.atleast_2d(tilt_for(f))
    tilt = float(np.max(np.hypot(u[:, 1], u[:, 2])))
    return {
        "tilt_deg": round(math.degrees(tilt), 2),
        "tilt_share": round(tilt / p.angle_max, 3),
        "thrust_max_share": round(float(np.max(u[:, 0])) / p.t_max, 3),
        "thrust_min_share": round(p.t_min / float(np.min(u[:, 0])), 3),
    }


def _check(m: Mission) -> Mission:
    """Refuse a mission that starts inside a zone, or whose reference leaves too little of the limits."""
    start = m.reference(0.0).p
    for i, z in enumerate(m.zones):
        if float(z.depth(start)[0]) > -0.05:
            raise ValueError(f"mission: zones[{i}] overlaps the start {list(np.round(start, 3))} (keep 5 cm clear)")
    if isinstance(m, Figure8):
        used = limits_used(m)
        if max(used["tilt_share"], used["thrust_max_share"], used["thrust_min_share"]) > LIMIT_MARGIN:
            raise ValueError(
                f"mission: figure8 needs {used['tilt_deg']:g} deg of tilt ({100 * used['tilt_share']:.0f} % of "
                f"angle_max) and {100 * used['thrust_max_share']:.0f} % of the thrust; keep both under "
                f"{100 * LIMIT_MARGIN:.0f} % (a longer period_s or a smaller size)"
            )
    return m


def from_spec(spec: Any) -> Mission:
    """Build a mission from a (possibly untrusted, e.g. received) spec dict; ``ValueError`` names the field."""
    if not isinstance(spec, dict):
        raise ValueError("mission: spec must be a map")
    kind = spec.get("kind")
    zones = _zones(spec["zones"]) if "zones" in spec else ()
    m: Mission
    try:
        if kind == "hover":
            m = Hover(point=_point(spec.get("point", P_HOME), "point"), zones=zones)
        elif kind == "circle":
            m = Circle(
                center=_point(spec.get("center", P_HOME), "center"),
                radius=_number(spec.get("radius", 1.0), "radius", 1e-3, MAX_COORD_M),
                speed=_number(spec.get("speed", 0.5), "speed", 1e-3, MAX_SPEED_MS),
                lead_in_s=_number(spec.get("lead_in_s", 6.0), "lead_in_s", 1e-2, 3600.0),
                zones=zones,
            )
        elif kind == "figure8":
            d = Figure8()
            m = Figure8(
                center=_point(spec.get("center", d.center), "center"),
                half_length=_number(spec.get("half_length", d.half_length), "half_length", 1e-2, MAX_COORD_M),
                half_width=_number(spec.get("half_width", d.half_width), "half_width", 1e-2, MAX_COORD_M),
                period_s=_number(spec.get("period_s", d.period_s), "period_s", 0.5, 3600.0),
                lead_in_s=_number(spec.get("lead_in_s", d.lead_in_s), "lead_in_s", 1e-2, 3600.0),
                zones=zones,
            )
        elif kind in ("waypoints", "obstacles"):
            default = Waypoints.points if kind == "waypoints" else OBSTACLE_ROUTE
            pts = spec.get("points", [list(p) for p in default])
            if not isinstance(pts, (list, tuple)) or not 1 <= len(pts) <= 256:
                raise ValueError("mission: points must be a list of 1 to 256 points")
            m = Waypoints(
                points=tuple(_point(p, f"points[{i}]") for i, p in enumerate(pts)),
                speed=_number(spec.get("speed", 0.5), "speed", 1e-3, MAX_SPEED_MS),
                zones=zones if "zones" in spec or kind == "waypoints" else OBSTACLE_ZONES,
            )
        else:
            raise ValueError(f"mission: unknown kind {kind!r}; choose one of {', '.join(MISSIONS)}")
    except TypeError as exc:
        raise ValueError(f"mission: {exc}") from None
    return _check(m)


def by_name(name: str) -> Mission:
    """The default mission of each kind: ``hover``, ``circle`` (the paper's), ``waypoints``, ``figure8`` or
    ``obstacles``."""
    if name not in MISSIONS:
        raise ValueError(f"--mission: unknown mission {name!r}; choose one of {', '.join(MISSIONS)}")
    return from_spec({"kind": name})
