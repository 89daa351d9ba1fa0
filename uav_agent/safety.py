"""The onboard safety filter: a control barrier function (CBF) that keeps the onboard PID out of the mission's
keep-out zones (vertical cylinders) without stopping it, so the fallback can go on flying the route.

For a zone of centre c and radius R (inflated by a margin), let r = p_xy - c and h = |r| - R_eff (>= 0 outside).
h has relative degree two in the horizontal acceleration a, so the filter uses an exponential CBF: with the
unit normal n = r / |r|, the radial speed h' = n . v and the tangential speed v_t,

    h'' = n . a + |v_t|^2 / |r|      and the condition      h'' + (alpha1 + alpha2) h' + alpha1 alpha2 h >= 0

is the half-plane n . a >= b = -|v_t|^2/|r| - (alpha1 + alpha2) h' - alpha1 alpha2 h of accelerations. The filter
returns the acceleration nearest to the PID's that satisfies the half-planes of the nearest zones: a closed-form
projection for one, Dykstra's alternating projections (a tiny QP) for a few; within the vehicle's horizontal
acceleration limit. The poles (alpha) are slow against the attitude loop's lag (its commanded tilt is reached
after ~0.2 s), which is what the margin and the slow poles absorb. Sans-IO, a few dozen flops per zone: light
enough for a flight controller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from uavedge.arrays import Vec
from uavedge.missions import KeepOut
from uavedge.params import CRAZYFLIE, KEEPOUT_MARGIN_M, VehicleParams

ALPHA = (1.5, 1.5)  # poles of h'' + (a1 + a2) h' + a1 a2 h >= 0 (1/s): slow against the attitude lag
NEAREST = 3  # zones considered at once (the nearest boundaries)
DYKSTRA_ITERATIONS = 20


@dataclass(frozen=True)
class KeepOutFilter:
    """The CBF of ``zones`` for a vehicle of parameters ``p``; :meth:`filter` projects a horizontal acceleration."""

    zones: tuple[KeepOut, ...]
    margin: float = KEEPOUT_MARGIN_M
    alpha: tuple[float, float] = ALPHA
    p: VehicleParams = CRAZYFLIE

    @property
    def a_max(self) -> float:
        """The horizontal acceleration the tilt limit allows at hover thrust (m/s^2)."""
        return self.p.g * math.tan(self.p.angle_max)

    def constraints(self, pos: Vec, vel: Vec) -> list[tuple[Vec, float]]:
        """The half-planes n . a >= b of the nearest zones at this state (position and velocity, 3-vectors)."""
        a1, a2 = self.alpha
        out: list[tuple[float, Vec, float]] = []
        for z in self.zones:
            r = np.array([pos[0] - z.x, pos[1] - z.y])
            dist = float(np.hypot(r[0], r[1]))
            if dist < 1e-6:
                r, dist = np.array([1.0, 0.0]), 1e-6  # at the centre: any direction out
            n = r / dist
            h = dist - (z.radius + self.margin)
            v = np.asarray(vel[:2], dtype=float)
            hdot = float(n @ v)
            vt2 = float(v @ v) - hdot * hdot
            b = -vt2 / dist - (a1 + a2) * hdot - a1 * a2 * h
            out.append((h, n, b))
        out.sort(key=lambda c: c[0])
        return [(n, b) for _, n, b in out[:NEAREST]]

    def filter(self, pos: Vec, vel: Vec, a_des: Vec) -> tuple[Vec, bool]:
        """The horizontal acceleration nearest to ``a_des`` (2-vector) that keeps every zone's CBF condition, and
        whether the filter changed it. Infeasible conditions (a state already too close to brake) are met as
        nearly as the acceleration limit allows, pushing out along the normals."""
        a = np.asarray(a_des[:2], dtype=float).copy()
        cons = [c for c in self.constraints(pos, vel) if float(c[0] @ a) < c[1]]
        if not cons:
            return a, False
        if len(cons) == 1:
            n, b = cons[0]
            a = a + (b - float(n @ a)) * n
        else:  # Dykstra: the projection onto the intersection of the half-planes
            x, incs = a.copy(), [np.zeros(2) for _ in cons]
            for _ in range(DYKSTRA_ITERATIONS):
                for i, (n, b) in enumerate(cons):
                    y = x + incs[i]
                    gap = b - float(n @ y)
                    x_new = y + max(gap, 0.0) * n
                    incs[i] = y - x_new
                    x = x_new
            a = x
        norm = float(np.hypot(a[0], a[1]))
        if norm > self.a_max:
            a = a * (self.a_max / norm)
        return a, True


__all__ = ["KeepOutFilter"]
