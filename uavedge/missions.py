"""Missions: reference trajectories p_ref(t), v_ref(t), a_ref(t) as functions of mission time t (seconds).

Both sides build the same mission from the spec the UAV declares in its ``hello`` (see :func:`from_spec`), so
the edge's horizon references and the onboard PID's targets come from one definition.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from uavedge.arrays import ArrayLike, Vec
from uavedge.params import P_HOME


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


class Mission:
    kind: str = "mission"
    lead_in_s: float = 0.0  # tracking metrics are taken after the lead-in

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
    kind = "hover"

    def reference(self, t: float) -> Reference:
        return Reference(np.array(self.point, dtype=float), np.zeros(3), np.zeros(3))

    def references(self, times: ArrayLike) -> tuple[Vec, Vec, Vec]:
        n = len(np.atleast_1d(np.asarray(times)))
        return np.tile(np.array(self.point, float), (n, 1)), np.zeros((n, 3)), np.zeros((n, 3))

    def spec(self) -> dict[str, Any]:
        return {"kind": "hover", "point": list(self.point)}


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
        """The same formulas as :meth:`reference`, over an array of times (one numpy pass)."""
        t = np.asarray(times, dtype=float)
        T, R, omega = self.lead_in_s, self.radius, self.speed / self.radius
        s_ = np.clip(t / T, 0.0, 1.0)
        inside = (t > 0) & (t < T)
        sv = s_**3 * (10 - 15 * s_ + 6 * s_ * s_)
        ds = np.where(inside, 30 * s_ * s_ * (1 - s_) ** 2, 0.0)
        dds = np.where(inside, 60 * s_ * (1 - s_) * (1 - 2 * s_), 0.0)
        r, r_d, r_dd = R * sv, R * ds / T, R * dds / (T * T)
        th = np.where(t >= T, omega * (T / 2 + (t - T)), omega * T * (s_**6 - 3 * s_**5 + 2.5 * s_**4))
        th_d, th_dd = omega * sv, omega * ds / T
        c, sn = np.cos(th), np.sin(th)
        zeros = np.zeros_like(t)
        e_r, e_t = np.column_stack([c, sn, zeros]), np.column_stack([-sn, c, zeros])
        p = np.array(self.center, float) + r[:, None] * e_r
        v = r_d[:, None] * e_r + (r * th_d)[:, None] * e_t
        a = (r_dd - r * th_d * th_d)[:, None] * e_r + (r * th_dd + 2 * r_d * th_d)[:, None] * e_t
        return p, v, a

    def spec(self) -> dict[str, Any]:
        return {
            "kind": "circle",
            "center": list(self.center),
            "radius": self.radius,
            "speed": self.speed,
            "lead_in_s": self.lead_in_s,
        }


@dataclass(frozen=True)
class Waypoints(Mission):
    """Fly through ``points`` in order, starting at the first, on a quintic (rest-to-rest) per leg.

    Each leg lasts 1.875 d / speed (the quintic's peak speed is 1.875 times its mean), at least 1 s; the
    mission holds the last point afterwards.
    """

    points: tuple[tuple[float, float, float], ...] = (P_HOME, (1.0, 4.0, 1.0), (1.0, 5.0, 1.0), P_HOME)
    speed: float = 0.5
    kind = "waypoints"

    def __post_init__(self) -> None:
        if len(self.points) < 1:
            raise ValueError("waypoints: need at least one point")
        if self.speed <= 0:
            raise ValueError("waypoints: speed must be > 0")
        for i, pt in enumerate(self.points):
            if len(pt) != 3:
                raise ValueError(f"waypoints: point {i} must have 3 coordinates")

    @property
    def _legs(self) -> list[tuple[float, float, Vec, Vec]]:
        legs: list[tuple[float, float, Vec, Vec]] = []
        t = 0.0
        for pa, pb in itertools.pairwise(self.points):
            a, b = np.array(pa, float), np.array(pb, float)
            dur = max(1.0, 1.875 * float(np.linalg.norm(b - a)) / self.speed)
            legs.append((t, dur, a, b))
            t += dur
        return legs

    def reference(self, t: float) -> Reference:
        for t0, dur, a, b in self._legs:
            if t < t0 + dur:
                s, ds, dds = _smootherstep((t - t0) / dur)
                d = b - a
                return Reference(a + s * d, ds / dur * d, dds / (dur * dur) * d)
        return Reference(np.array(self.points[-1], float), np.zeros(3), np.zeros(3))

    def spec(self) -> dict[str, Any]:
        return {"kind": "waypoints", "points": [list(p) for p in self.points], "speed": self.speed}


MISSIONS = ("hover", "circle", "waypoints")


MAX_COORD_M = 1e4  # a mission spans at most 10 km from the origin
MAX_SPEED_MS = 50.0


def _number(value: Any, field_name: str, lo: float, hi: float) -> float:
    """A finite number in [lo, hi]; a received spec may carry anything (NaN, 1e308, strings)."""
    if isinstance(value, bool):
        raise ValueError(f"mission: {field_name} must be a number")
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"mission: {field_name} must be a number") from None
    if not math.isfinite(v) or not lo <= v <= hi:
        raise ValueError(f"mission: {field_name} must be a finite number in [{lo:g}, {hi:g}]")
    return v


def _point(value: Any, field_name: str) -> tuple[float, float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise ValueError(f"mission: {field_name} must be a list of 3 numbers")
    return tuple(_number(v, field_name, -MAX_COORD_M, MAX_COORD_M) for v in value)  # type: ignore[return-value]


def from_spec(spec: Any) -> Mission:
    """Build a mission from a (possibly untrusted, e.g. received) spec dict; ``ValueError`` names the field."""
    if not isinstance(spec, dict):
        raise ValueError("mission: spec must be a map")
    kind = spec.get("kind")
    try:
        if kind == "hover":
            return Hover(point=_point(spec.get("point", P_HOME), "point"))
        if kind == "circle":
            return Circle(
                center=_point(spec.get("center", P_HOME), "center"),
                radius=_number(spec.get("radius", 1.0), "radius", 1e-3, MAX_COORD_M),
                speed=_number(spec.get("speed", 0.5), "speed", 1e-3, MAX_SPEED_MS),
                lead_in_s=_number(spec.get("lead_in_s", 6.0), "lead_in_s", 1e-2, 3600.0),
            )
        if kind == "waypoints":
            pts = spec.get("points", [list(p) for p in Waypoints.points])
            if not isinstance(pts, (list, tuple)) or not 1 <= len(pts) <= 256:
                raise ValueError("mission: points must be a list of 1 to 256 points")
            return Waypoints(
                points=tuple(_point(p, f"points[{i}]") for i, p in enumerate(pts)),
                speed=_number(spec.get("speed", 0.5), "speed", 1e-3, MAX_SPEED_MS),
            )
    except TypeError as exc:
        raise ValueError(f"mission: {exc}") from None
    raise ValueError(f"mission: unknown kind {kind!r}; choose one of {', '.join(MISSIONS)}")


def by_name(name: str) -> Mission:
    """The default mission of each kind: ``hover``, ``circle`` (the paper's) or ``waypoints``."""
    if name not in MISSIONS:
        raise ValueError(f"--mission: unknown mission {name!r}; choose one of {', '.join(MISSIONS)}")
    return from_spec({"kind": name})
