"""Eq. 1, written once for numpy (the simulator, the estimator, the agent) and CasADi (the MPC).

The dynamics take an ``ops`` namespace that supplies ``sin``, ``cos`` and ``vertcat``: :data:`NUMPY_OPS` here,
and ``edge_service.mpc`` passes CasADi's. This module never imports CasADi.
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import numpy as np

from uavedge.params import CRAZYFLIE, NU, NX, VehicleParams

NUMPY_OPS = SimpleNamespace(sin=np.sin, cos=np.cos, vertcat=lambda *xs: np.array(xs, dtype=float))


def dynamics(x: Any, u: Any, p: VehicleParams = CRAZYFLIE, ops: Any = NUMPY_OPS) -> Any:
    """Eq. 1: x_dot = f(x, u) with x = [p, v, phi, theta] and u = [T, phi_ref, theta_ref].

    R_{x,y}(theta, phi) [0, 0, T] is the thrust vector rotated by roll phi (about x) then pitch theta
    (about y) with zero yaw, as in the LTU NMPC for this model:
    a_x = T cos(phi) sin(theta), a_y = -T sin(phi), a_z = T cos(phi) cos(theta).
    """
    vx, vy, vz, phi, theta = x[3], x[4], x[5], x[6], x[7]
    thrust, phi_ref, theta_ref = u[0], u[1], u[2]
    cphi = ops.cos(phi)
    return ops.vertcat(
        vx,
        vy,
        vz,
        thrust * cphi * ops.sin(theta) - p.a_x * vx,
        -thrust * ops.sin(phi) - p.a_y * vy,
        thrust * cphi * ops.cos(theta) - p.g - p.a_z * vz,
        (p.k_phi * phi_ref - phi) / p.tau_phi,
        (p.k_theta * theta_ref - theta) / p.tau_theta,
    )


def rk4_step(x: Any, u: Any, dt: float, p: VehicleParams = CRAZYFLIE, ops: Any = NUMPY_OPS) -> Any:
    """One classic Runge-Kutta 4 step of Eq. 1 with the input held over ``dt``."""
    k1 = dynamics(x, u, p, ops)
    k2 = dynamics(x + dt / 2 * k1, u, p, ops)
    k3 = dynamics(x + dt / 2 * k2, u, p, ops)
    k4 = dynamics(x + dt * k3, u, p, ops)
    return x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)


def integrate(
    x: np.ndarray, u: np.ndarray, duration: float, max_step: float = 0.005, p: VehicleParams = CRAZYFLIE
) -> np.ndarray:
    """x after ``duration`` seconds with ``u`` held, in RK4 steps of at most ``max_step`` (numpy)."""
    x = np.asarray(x, dtype=float)
    if duration <= 0:
        return x.copy()
    n = max(1, int(np.ceil(duration / max_step)))
    h = duration / n
    u = np.asarray(u, dtype=float)
    for _ in range(n):
        x = rk4_step(x, u, h, p)
    return x


def saturate(u: np.ndarray, p: VehicleParams = CRAZYFLIE) -> np.ndarray:
    """Clip an input to the vehicle's bounds (the LLC never receives extreme commands, Eq. 7)."""
    return np.clip(np.asarray(u, dtype=float), p.u_min, p.u_max)


def hover_state(position=(0.0, 0.0, 0.0)) -> np.ndarray:
    x = np.zeros(NX)
    x[:3] = position
    return x


__all__ = ["NU", "NUMPY_OPS", "NX", "dynamics", "hover_state", "integrate", "rk4_step", "saturate"]
