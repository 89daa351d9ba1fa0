"""The edge's disturbance observer (sans-IO): offset-free tracking from the states the edge already receives.

The MPC (Eq. 2) predicts with the model of Eq. 1; a real vehicle is not the model (its drag, its attitude
loop) and the wind pushes it, so a constant error would stay that the MPC cannot remove. Eq. 1 is therefore
augmented with a disturbance d (:func:`uavedge.model.dynamics`)::

    v_dot   = R(phi, theta) [0, 0, T] - A v - g e_z + d_{x,y,z}          (an acceleration bias per axis)
    phi_dot = (K_phi (phi_ref + d_phi) - phi) / tau_phi                   (an offset of the attitude reference)

and d is estimated by a Kalman filter on the augmented state, from the prediction error of Eq. 1: each state
received is predicted from the filter's previous one with the input the vehicle held in between and the current
d; the error corrects the state and d. The input is the state's own record of it (its ``u``: what the vehicle
was given, whoever gave it); a state without one falls back on the commands the edge sent, held from their send
times as the delay compensation of Eq. 4 holds them. The record matters: a command acts a downlink delay and
up to a control tick after it was sent, which the edge cannot see (the commands sent bias d_phi by -0.06 on a
plant that is exactly the model, and cost figure8 15 % of its RMSE), and a UAV on its onboard PID, on its plan
or slewing between them flies inputs the edge never sent.

The acceleration part is one linear filter per axis on (p, v, d) (the thrust is known; the attitude is
measured), the attitude part one per axis on (phi, d_phi). The attitude term matters where the attitude works
hard: the realistic plant's loops are 20 % slower than the model's, and on figure8, whose roll references reach
their limit, that alone doubles the RMSE. An offset of the reference, followed within a few states, makes the
slower loop fly the model's response (a disturbance observer: the offset the MPC then adds to its references is
the push the slow loop lacks), which measured better than telling the MPC the true time constant: on figure8
with only the attitude mismatch, RMSE 0.015 m with the offset, 0.022 m with the loop's rate estimated instead
(d_phi scaling (K phi_ref - phi) / tau), 0.021 m with the plant's true tau in the MPC, 0.015 m for the model
itself (tuning seeds 101-104).

d is carried as a constant through the MPC's horizon and through the uplink delay (Eq. 4).

It must not destabilise: every component is clipped to its physical bound (:data:`~uavedge.params.D_ACCEL_MAX`,
:data:`~uavedge.params.D_ATTITUDE_MAX`); a state older than the newest one held is ignored; a gap of
``reset_after_s`` without a state (an outage: the UAV may have flown its onboard controller, or been carried by
the wind, in between) resets the filter, and a new session starts with a fresh one.
"""

from __future__ import annotations

import math

import numpy as np

from uavedge.arrays import ArrayLike, Vec
from uavedge.history import InputHistory
from uavedge.model import as_floats, rk4_floats
from uavedge.params import (
    CRAZYFLIE,
    D_ACCEL_MAX,
    D_ATTITUDE_MAX,
    DEFAULT_OBSERVER,
    ND,
    NU,
    NX,
    VICON_ATT_STD,
    VICON_POS_STD,
    VICON_VEL_STD,
    ObserverTuning,
    VehicleParams,
)

MAX_STEP_S = 0.02  # the prediction's RK4 step: one per 50 Hz state (Eq. 1's fastest time constant is 0.5 s)


class DisturbanceObserver:
    """A Kalman filter on Eq. 1 + d (see the module docstring). Feed it each state the edge keeps, in order, with
    its capture time on the UAV's clock (the step between two states) and on the edge's (where the commands sent
    are looked up); read :attr:`d`.

    ``history``: the commands the edge sent, by edge-clock send time (the estimator's, shared)."""

    def __init__(
        self,
        history: InputHistory,
        params: VehicleParams = CRAZYFLIE,
        tuning: ObserverTuning = DEFAULT_OBSERVER,
        noise: tuple[float, float, float] = (VICON_POS_STD, VICON_VEL_STD, VICON_ATT_STD),
    ) -> None:
        self.history = history
        self.p = params
        self.tuning = tuning
        self.r_p, self.r_v, self.r_att = (s * s for s in noise)
        self._drag = (params.a_x, params.a_y, params.a_z)
        self._tau = (params.tau_phi, params.tau_theta)
        self._k_att = (params.k_phi, params.k_theta)
        self.resets = 0  # outages that reset the filter
        self.updates = 0
        self.reset()

    # ------------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything: d = 0, no state held (the next state starts the filter)."""
        self._x: tuple[float, ...] | None = None
        self._d = [0.0] * ND
        self._t_uav = 0.0
        self._t_edge = 0.0
        tn = self.tuning
        # per axis, the symmetric covariance of (p, v, d) as [pp, pv, pd, vv, vd, dd], of (phi, d_phi) as [aa, ad, dd]
        self._pa = [[self.r_p, 0.0, 0.0, self.r_v, 0.0, tn.d_std0**2] for _ in range(3)]
        self._pt = [[self.r_att, 0.0, tn.datt_std0**2] for _ in range(2)]

    @property
    def d(self) -> Vec:
        """The disturbance estimate [d_x, d_y, d_z, d_phi, d_theta] (0 before the filter has a state)."""
        return np.array(self._d)

    @property
    def x(self) -> Vec | None:
        """The filter's state at the newest state's capture (None before the first)."""
        return None if self._x is None else np.array(self._x)

    @property
    def active(self) -> bool:
        return self._x is not None

    # ------------------------------------------------------------------------------------------------
    def observe(self, x: ArrayLike, t_uav: float, t_edge: float, u: ArrayLike | None = None) -> bool:
        """A state ``x`` captured at ``t_uav`` (the UAV's clock), that is ``t_edge`` on the edge's clock; ``u``: the
        input the vehicle held up to the capture, if the state says (else the commands sent are assumed).
        Returns whether it reset the filter (the state came after an outage)."""
        z = as_floats(x, NX)
        if self._x is None:
            self._start(z, t_uav, t_edge)
            return False
        h = t_uav - self._t_uav
        if h <= 0:
            return False  # not newer than the state held
        if h > self.tuning.reset_after_s:  # an outage: whatever flew the UAV meanwhile, start again
            self.resets += 1
            self.reset()
            self._start(z, t_uav, t_edge)
            return True
        if u is not None:  # what the vehicle held over the step (the state's own record)
            segments: list[tuple[float, ArrayLike]] = [(h, u)]
        else:  # the commands sent, from their send times
            segments = list(self.history.segments(self._t_edge, self._t_edge + h))
        d = tuple(self._d)
        xp = self._x
        for duration, uu in segments:  # Eq. 1 + d, RK4 steps of at most MAX_STEP_S
            n = max(1, math.ceil(duration / MAX_STEP_S - 1e-9))
            step, ut = duration / n, as_floats(uu, NU)
            for _ in range(n):
                xp = rk4_floats(xp, ut, step, self.p, d)
        out = list(xp)
        for i in range(3):  # acceleration: (p, v, d) per axis, measured p and v
            p_, v_, d_ = self._kalman_accel(i, h, z[i] - xp[i], z[3 + i] - xp[3 + i])
            out[i] += p_
            out[3 + i] += v_
            self._d[i] = _clip(d[i] + d_, D_ACCEL_MAX)
        for j in range(2):  # attitude: (phi, d_phi) per axis, measured phi
            k = 6 + j
            a_, d_ = self._kalman_att(j, h, z[k] - xp[k])
            out[k] += a_
            self._d[3 + j] = _clip(d[3 + j] + d_, D_ATTITUDE_MAX)
        self._x = tuple(out)
        self._t_uav, self._t_edge = t_uav, self._t_edge + h
        self.updates += 1
        return False

    def _start(self, z: tuple[float, ...], t_uav: float, t_edge: float) -> None:
        self._x = z
        self._t_uav, self._t_edge = t_uav, t_edge

    def _kalman_accel(self, i: int, h: float, nu_p: float, nu_v: float) -> tuple[float, float, float]:
        """One predict + update of axis ``i``'s (p, v, d) filter; returns the correction of (p, v, d)."""
        tn = self.tuning
        pp, pv, pd, vv, vd, dd = self._pa[i]
        f = 1.0 - self._drag[i] * h
        h2 = 0.5 * h * h
        # P = F P F' + Q with F = [[1, h, h^2/2], [0, f, h], [0, 0, 1]]
        pp, pv, pd, vv, vd = (
            pp + 2 * h * pv + 2 * h2 * pd + h * h * vv + 2 * h * h2 * vd + h2 * h2 * dd + tn.q_p * h,
            pv * f + pd * h + h * (vv * f + vd * h) + h2 * (vd * f + dd * h),
            pd + h * vd + h2 * dd,
            f * f * vv + 2 * f * h * vd + h * h * dd + tn.q_v * h,
            f * vd + h * dd,
        )
        dd += tn.q_d * h
        # measurement (p, v): S = P[:2, :2] + R, K = P[:, :2] S^-1, P -= K [P_p; P_v]
        s00, s11 = pp + self.r_p, vv + self.r_v
        det = s00 * s11 - pv * pv
        i00, i01, i11 = s11 / det, -pv / det, s00 / det
        k0p, k0v = pp * i00 + pv * i01, pp * i01 + pv * i11
        k1p, k1v = pv * i00 + vv * i01, pv * i01 + vv * i11
        k2p, k2v = pd * i00 + vd * i01, pd * i01 + vd * i11
        self._pa[i] = [
            pp - (k0p * pp + k0v * pv),
            pv - (k0p * pv + k0v * vv),
            pd - (k0p * pd + k0v * vd),
            vv - (k1p * pv + k1v * vv),
            vd - (k1p * pd + k1v * vd),
            dd - (k2p * pd + k2v * vd),
        ]
        return k0p * nu_p + k0v * nu_v, k1p * nu_p + k1v * nu_v, k2p * nu_p + k2v * nu_v

    def _kalman_att(self, j: int, h: float, nu: float) -> tuple[float, float]:
        """One predict + update of attitude axis ``j``'s (phi, d_phi) filter; returns the correction of both."""
        tn = self.tuning
        aa, ad, dd = self._pt[j]
        f = math.exp(-h / self._tau[j])
        sens = self._k_att[j] * (1.0 - f)  # d phi(h) / d d_phi of the first-order loop
        # F = [[f, sens], [0, 1]]
        naa = f * f * aa + 2 * f * sens * ad + sens * sens * dd + tn.q_att * h
        nad = f * ad + sens * dd
        ndd = dd + tn.q_datt * h
        s = naa + self.r_att
        ka, kd = naa / s, nad / s
        self._pt[j] = [naa - ka * naa, nad - ka * nad, ndd - kd * nad]
        return ka * nu, kd * nu


def _clip(v: float, bound: float) -> float:
    return bound if v > bound else -bound if v < -bound else v


__all__ = ["DisturbanceObserver"]
