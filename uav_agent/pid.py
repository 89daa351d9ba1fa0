"""Onboard position PID (Section II-A.3) with the saturation of Eq. 7.

Position error -> desired acceleration a = a_ref + Kp e_p + Ki int(e_p) + Kd (v_ref - v) (derivative on
measurement: the D term acts on the measured velocity, never on a differentiated reference step), with
feed-forward of the reference's velocity and acceleration, and compensation of Eq. 1's linear drag A v.
The thrust vector a + [0, 0, g] is mapped to u = [T, phi_ref, theta_ref] by inverting Eq. 1's rotation,
then saturated to [u_min, u_max] (Eq. 7: u_i = +/- u_th beyond the bounds). Yaw is not part of Eq. 1's state;
the yaw-rate output is always 0.

Anti-windup: conditional integration (the integral is frozen on an axis whose input is saturated) plus a
hard clamp. An inner attitude boost (phi_ref = phi_des + b (phi_des - phi)) speeds up the LLC's first-order
response (tau = 0.5 s) by 1 + b. The PID runs every control tick whatever the mode
(hot standby), so its integrator never jumps at a switch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from uavedge.arrays import Vec
from uavedge.missions import Reference
from uavedge.model import tilt_for
from uavedge.params import CRAZYFLIE, VehicleParams

if TYPE_CHECKING:
    from uav_agent.safety import KeepOutFilter


@dataclass(frozen=True)
class PidGains:
    kp: tuple[float, float, float] = (2.5, 2.5, 4.0)
    ki: tuple[float, float, float] = (0.05, 0.05, 0.3)
    kd: tuple[float, float, float] = (2.8, 2.8, 3.5)
    i_max: tuple[float, float, float] = (0.5, 0.5, 1.0)  # clamp of Ki * integral (m/s^2)
    feed_forward: bool = True
    att_boost: float = 1.5  # inner attitude loop: phi_ref = phi_des + att_boost (phi_des - phi), tau / (1 + boost)


DEFAULT_GAINS = PidGains()


class PositionPid:
    """Eq. 7 PID. :meth:`update(dt, x, ref)` returns the saturated u = [T, phi_ref, theta_ref]."""

    def __init__(
        self, gains: PidGains = DEFAULT_GAINS, p: VehicleParams = CRAZYFLIE, safety: KeepOutFilter | None = None
    ) -> None:
        self.g = gains
        self.p = p
        self.safety = safety  # the keep-out CBF on the commanded acceleration (uav_agent.safety), if any
        self.filtered = False  # the safety filter changed the last command
        self.kp = np.array(gains.kp)
        self.ki = np.array(gains.ki)
        self.kd = np.array(gains.kd)
        self.i_max = np.array(gains.i_max)
        self.integral = np.zeros(3)  # Ki * int(e) (m/s^2), kept in output units so gains can change
        self.yaw_rate = 0.0
        self.saturated = False

    def reset(self) -> None:
        self.integral[:] = 0.0

    def _to_input(self, acc: Vec, x: Vec) -> Vec:
        """The inverse of Eq. 1 (:func:`uavedge.model.tilt_for`) for the attitude; the thrust from the vertical
        balance at the vehicle's actual attitude (the LLC lags the reference), then the inner attitude boost."""
        f = np.array([acc[0], acc[1], max(acc[2] + self.p.g, 0.1 * self.p.g)])
        _, phi, theta = tilt_for(f)
        thrust = f[2] / max(math.cos(x[6]) * math.cos(x[7]), 0.5)
        b = self.g.att_boost
        return np.array([thrust, phi + b * (phi - x[6]), theta + b * (theta - x[7])])

    def update(self, dt: float, x: Vec, ref: Reference) -> Vec:
        x = np.asarray(x, dtype=float)
        pos, vel = x[:3], x[3:6]
        e = ref.p - pos
        ff = self.g.feed_forward
        v_ref = ref.v if ff else np.zeros(3)
        a_ref = ref.a if ff else np.zeros(3)
        drag = np.array([self.p.a_x, self.p.a_y, self.p.a_z]) * vel
        acc_unsat = a_ref + drag + self.kp * e + self.kd * (v_ref - vel)
        acc = acc_unsat + self.integral
        self.filtered = False
        if self.safety is not None:  # the achieved acceleration is the command less the drag the model compensates
            a_safe, self.filtered = self.safety.filter(pos, vel, acc[:2] - drag[:2])
            acc[:2] = a_safe + drag[:2]
        u_raw = self._to_input(acc, x)
        u = np.clip(u_raw, self.p.u_min, self.p.u_max)  # Eq. 7
        sat = u != u_raw
        self.saturated = bool(sat.any())
        # conditional integration: freeze the axis whose controlling input (x: pitch, y: roll, z: thrust)
        # is saturated, so the integral cannot wind up while the output is pinned at u_th
        axis_sat = np.array([sat[2] or self.filtered, sat[1] or self.filtered, sat[0]])  # nor against the filter
        if dt > 0:
            self.integral = np.clip(self.integral + np.where(axis_sat, 0.0, self.ki * e * dt), -self.i_max, self.i_max)
        return u
