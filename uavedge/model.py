"""Eq. 1, written once for numpy (the simulator, the estimator, the agent) and CasADi (the MPC).

The dynamics take an ``ops`` namespace that supplies ``sin``, ``cos`` and ``vertcat``: :data:`NUMPY_OPS` here,
and ``edge_service.mpc`` passes CasADi's. This module never imports CasADi.

Eq. 1 takes an optional disturbance ``d`` (:data:`~uavedge.params.ND` numbers,
:data:`~uavedge.params.DISTURBANCE_NAMES`): an acceleration bias on each axis and an offset of each attitude
reference. The simulator's wind is such an acceleration; the edge estimates ``d`` (offset-free
tracking) and the MPC, the edge's delay compensation and the agent's plan predictor integrate the same Eq. 1
with it.

It also holds the two facts every controller derives from Eq. 1: the hover state, and the inverse of Eq. 1's
thrust rotation (:func:`tilt_for`), which maps a wanted specific-thrust vector to the thrust and attitude
that produce it (the MPC's feed-forward references and the onboard PID both use it).
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Any

import numpy as np

from uavedge.arrays import ArrayLike, Vec
from uavedge.params import CRAZYFLIE, NU, NX, VehicleParams

NUMPY_OPS = SimpleNamespace(sin=np.sin, cos=np.cos, vertcat=lambda *xs: np.array(xs, dtype=float))
# The same Eq. 1 over plain Python floats (a state is a tuple): several times faster than numpy on 8 numbers, for
# the hot loops (the simulator's 400 Hz physics, the estimator's prediction over the uplink delay).
FLOAT_OPS = SimpleNamespace(sin=math.sin, cos=math.cos, vertcat=lambda *xs: xs)


def dynamics(x: Any, u: Any, p: VehicleParams = CRAZYFLIE, ops: Any = NUMPY_OPS, d: Any = None) -> Any:
    """Eq. 1: x_dot = f(x, u, d) with x = [p, v, phi, theta] and u = [T, phi_ref, theta_ref].

    R_{x,y}(theta, phi) [0, 0, T] is the thrust vector rotated by roll phi (about x) then pitch theta
    (about y) with zero yaw, as in the LTU NMPC for this model:
    a_x = T cos(phi) sin(theta), a_y = -T sin(phi), a_z = T cos(phi) cos(theta).

    ``d`` (None: 0) = [d_x, d_y, d_z, d_phi, d_theta] is the disturbance: d_x..d_z (m/s^2) add to the
    acceleration (wind through the drag, -A (v - w) = -A v + A w; drag and thrust errors), and d_phi, d_theta
    (rad) offset the attitude references the low-level controller flies, phi_dot = (K_phi (phi_ref + d_phi) -
    phi) / tau_phi: a loop that does not quite hold what it is asked (a trim error, or, followed as fast as it
    changes, a loop slower or faster than the model's).
    """
    vx, vy, vz, phi, theta = x[3], x[4], x[5], x[6], x[7]
    thrust, phi_ref, theta_ref = u[0], u[1], u[2]
    cphi = ops.cos(phi)
    ax = thrust * cphi * ops.sin(theta) - p.a_x * vx
    ay = -thrust * ops.sin(phi) - p.a_y * vy
    az = thrust * cphi * ops.cos(theta) - p.g - p.a_z * vz
    if d is not None:
        ax, ay, az = ax + d[0], ay + d[1], az + d[2]
        phi_ref, theta_ref = phi_ref + d[3], theta_ref + d[4]
    return ops.vertcat(
        vx,
        vy,
        vz,
        ax,
        ay,
        az,
        (p.k_phi * phi_ref - phi) / p.tau_phi,
        (p.k_theta * theta_ref - theta) / p.tau_theta,
    )


def rk4_step(x: Any, u: Any, dt: float, p: VehicleParams = CRAZYFLIE, ops: Any = NUMPY_OPS, d: Any = None) -> Any:
    """One classic Runge-Kutta 4 step of Eq. 1 with the input and the disturbance ``d`` held over ``dt``."""

    def f(y: Any) -> Any:
        return dynamics(y, u, p, ops, d)

    k1 = f(x)
    k2 = f(x + dt / 2 * k1)
    k3 = f(x + dt / 2 * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def rk4_floats(
    x: tuple[float, ...],
    u: tuple[float, ...],
    dt: float,
    p: VehicleParams = CRAZYFLIE,
    d: tuple[float, ...] | None = None,
) -> tuple[float, ...]:
    """:func:`rk4_step` over floats: :func:`dynamics` written out over floats, term by term in its order, and the
    same RK4 unrolled over the NX = 8 states, so bit for bit RK4 over :func:`dynamics` with :data:`FLOAT_OPS`
    (``tests/test_model.py`` holds it so over 20,000 steps). The simulator's physics, the edge's observer and its
    delay compensation call it thousands of times a second; what the four stages share (the input, the
    disturbance, the parameters) is read once a step: 0.66x the time of calling :func:`dynamics` four times
    (6.9 against 10.4 us a step, measured side by side in a slow spell of this machine)."""
    cos, sin, h2 = math.cos, math.sin, dt / 2
    thrust, phi_ref, theta_ref = u[0], u[1], u[2]
    dx = dy = dz = 0.0
    if d is not None:
        dx, dy, dz = d[0], d[1], d[2]
        phi_ref, theta_ref = phi_ref + d[3], theta_ref + d[4]
    has_d = d is not None
    pax, pay, paz, g = p.a_x, p.a_y, p.a_z, p.g
    kp, kt, tp, tt = p.k_phi * phi_ref, p.k_theta * theta_ref, p.tau_phi, p.tau_theta

    # the four stages of Eq. 1 (dynamics' terms in its order); a stage's position rates are the velocities
    x0, x1, x2, x3, x4, x5, x6, x7 = x
    a0, a1, a2 = x3, x4, x5
    cphi, sphi, sth, cth = cos(x6), sin(x6), sin(x7), cos(x7)
    a3, a4, a5 = thrust * cphi * sth - pax * x3, -thrust * sphi - pay * x4, thrust * cphi * cth - g - paz * x5
    if has_d:
        a3, a4, a5 = a3 + dx, a4 + dy, a5 + dz
    a6, a7 = (kp - x6) / tp, (kt - x7) / tt
    b0, b1, b2, y6, y7 = x3 + h2 * a3, x4 + h2 * a4, x5 + h2 * a5, x6 + h2 * a6, x7 + h2 * a7
    cphi, sphi, sth, cth = cos(y6), sin(y6), sin(y7), cos(y7)
    b3, b4, b5 = thrust * cphi * sth - pax * b0, -thrust * sphi - pay * b1, thrust * cphi * cth - g - paz * b2
    if has_d:
        b3, b4, b5 = b3 + dx, b4 + dy, b5 + dz
    b6, b7 = (kp - y6) / tp, (kt - y7) / tt
    c0, c1, c2, y6, y7 = x3 + h2 * b3, x4 + h2 * b4, x5 + h2 * b5, x6 + h2 * b6, x7 + h2 * b7
    cphi, sphi, sth, cth = cos(y6), sin(y6), sin(y7), cos(y7)
    c3, c4, c5 = thrust * cphi * sth - pax * c0, -thrust * sphi - pay * c1, thrust * cphi * cth - g - paz * c2
    if has_d:
        c3, c4, c5 = c3 + dx, c4 + dy, c5 + dz
    c6, c7 = (kp - y6) / tp, (kt - y7) / tt
    e0, e1, e2, y6, y7 = x3 + dt * c3, x4 + dt * c4, x5 + dt * c5, x6 + dt * c6, x7 + dt * c7
    cphi, sphi, sth, cth = cos(y6), sin(y6), sin(y7), cos(y7)
    e3, e4, e5 = thrust * cphi * sth - pax * e0, -thrust * sphi - pay * e1, thrust * cphi * cth - g - paz * e2
    if has_d:
        e3, e4, e5 = e3 + dx, e4 + dy, e5 + dz
    e6, e7 = (kp - y6) / tp, (kt - y7) / tt
    h6 = dt / 6
    return (
        x0 + h6 * (a0 + 2 * b0 + 2 * c0 + e0),
        x1 + h6 * (a1 + 2 * b1 + 2 * c1 + e1),
        x2 + h6 * (a2 + 2 * b2 + 2 * c2 + e2),
        x3 + h6 * (a3 + 2 * b3 + 2 * c3 + e3),
        x4 + h6 * (a4 + 2 * b4 + 2 * c4 + e4),
        x5 + h6 * (a5 + 2 * b5 + 2 * c5 + e5),
        x6 + h6 * (a6 + 2 * b6 + 2 * c6 + e6),
        x7 + h6 * (a7 + 2 * b7 + 2 * c7 + e7),
    )


def as_floats(x: ArrayLike, n: int | None = None) -> tuple[float, ...]:
    """``x`` as the tuple of Python floats :func:`rk4_floats` takes (``n``: reshaped to n numbers): the same
    floats ``float(v)`` of each would give; a list of floats (as the wire decodes a state) is taken as it is."""
    if isinstance(x, list) and (n is None or len(x) == n) and all(type(v) is float for v in x):
        return tuple(x)
    a = np.asarray(x, dtype=float)
    return tuple((a if n is None else a.reshape(n)).tolist())


def integrate(
    x: ArrayLike,
    u: ArrayLike,
    duration: float,
    max_step: float = 0.005,
    p: VehicleParams = CRAZYFLIE,
    d: ArrayLike | None = None,
) -> Vec:
    """x after ``duration`` seconds with ``u`` (and the disturbance ``d``) held, in RK4 steps of at most
    ``max_step``."""
    xs = as_floats(x)
    if duration > 0:
        xs = integrate_floats(xs, as_floats(u), duration, max_step, p, None if d is None else as_floats(d))
    return np.array(xs, dtype=float)


def integrate_floats(
    xs: tuple[float, ...],
    uu: tuple[float, ...],
    duration: float,
    max_step: float,
    p: VehicleParams = CRAZYFLIE,
    dd: tuple[float, ...] | None = None,
) -> tuple[float, ...]:
    """:func:`integrate` over floats (:func:`as_floats`), for a caller that chains several held inputs (a
    history's segments) without a round trip through numpy between them: the same steps, the same floats."""
    if duration > 0:
        n = max(1, math.ceil(duration / max_step))
        h = duration / n
        for _ in range(n):
            xs = rk4_floats(xs, uu, h, p, dd)
    return xs


def saturate(u: ArrayLike, p: VehicleParams = CRAZYFLIE) -> Vec:
    """Clip an input to the vehicle's bounds (the LLC never receives extreme commands, Eq. 7)."""
    # np.clip's values (NaN included) without its wrapper: the edge saturates a horizon per command, the simulator
    # an input per step
    out: Vec = np.minimum(np.maximum(np.asarray(u, dtype=float), p.u_min), p.u_max)
    return out


def hover_state(position: ArrayLike = (0.0, 0.0, 0.0)) -> Vec:
    """The state of a vehicle hovering at ``position``: at rest, level."""
    x = np.zeros(NX)
    x[:3] = np.asarray(position, dtype=float)[:3]
    return x


def tilt_for(f: ArrayLike) -> Vec:
    """The inverse of Eq. 1's thrust rotation: rows ``[T, phi, theta]`` whose thrust vector is ``f``.

    ``f`` (K x 3, or one 3-vector) is the specific thrust the vehicle must produce, acceleration + drag +
    gravity compensation: f = a + A v + [0, 0, g]. With a_x = T cos(phi) sin(theta), a_y = -T sin(phi),
    a_z = T cos(phi) cos(theta): T = |f|, phi = asin(-f_y / T) = atan2(-f_y, hypot(f_x, f_z)),
    theta = atan2(f_x, f_z). The angles are the attitude itself (divide by K_phi, K_theta for references).
    """
    ff = np.atleast_2d(np.asarray(f, dtype=float))
    out: Vec = np.empty((len(ff), 3))  # columns written in place (the edge calls this once per command)
    out[:, 0] = np.maximum(np.sqrt(np.add.reduce(ff * ff, axis=1)), 1e-9)  # |f|, as np.linalg.norm computes it
    out[:, 1] = np.arctan2(-ff[:, 1], np.hypot(ff[:, 0], ff[:, 2]))
    out[:, 2] = np.arctan2(ff[:, 0], ff[:, 2])
    return out if np.ndim(f) > 1 else out[0]


__all__ = [
    "NU",
    "NUMPY_OPS",
    "NX",
    "as_floats",
    "dynamics",
    "hover_state",
    "integrate",
    "integrate_floats",
    "rk4_floats",
    "rk4_step",
    "saturate",
    "tilt_for",
]
