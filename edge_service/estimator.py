"""Delay-compensating state estimator of the edge (paper Sec. II-A.2, Eq. 3-6). Sans-IO: times are passed in.

A state captured on the UAV at t_j (UAV clock) arrives at the edge at t'_j (edge clock) after the uplink
delay (Eq. 3)::

    l_u = t'_j - (t_j + offset)          offset = edge clock - UAV clock (the UAV's time-sync estimate)

so the received state is the state of l_u seconds ago, p_hat(t) = p(t - l_u), v_hat(t) = v(t - l_u). The
estimator predicts it forward to "now" (Eq. 4): v_hat(t + l_u) = v_hat(t) + integral of v_dot over the delay,
and likewise for p, phi and theta. Two ways to evaluate that integral:

* ``"model"`` (default): integrate Eq. 1 (RK4) over [t_j, t'_j] with the commands the edge sent during that
  interval (each held from its send time until the next one); this is Eq. 4 evaluated exactly for the model.
* ``"taylor"``: the paper's first-order form, Eq. 5-6: v_hat(t + l_u) = v + v_dot l_u, p_hat = p + v l_u, and
  phi, theta "in a similar manner": phi_hat = phi + phi_dot l_u, with v_dot, phi_dot from Eq. 1 at the
  received state and the last command sent.

Option (``lookahead_s``, default 0 = the paper's): also predict through the expected compute and downlink
delay, so the command fits the moment it will be applied.

Offset-free (``offset_free``, default on): each state kept also feeds the session's disturbance observer
(:mod:`edge_service.observer`), and the prediction integrates Eq. 1 with its estimate d (both methods), the d
the MPC then carries through its horizon.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from edge_service.observer import DisturbanceObserver
from uavedge.arrays import ArrayLike, Vec
from uavedge.history import InputHistory, integrate_through
from uavedge.model import dynamics
from uavedge.params import CRAZYFLIE, VehicleParams

METHODS = ("model", "taylor")


@dataclass(frozen=True)
class Estimate:
    x: Vec  # estimated state at t_edge (edge clock)
    l_u: float  # uplink delay used (s), after clamping
    l_u_raw: float | None  # measured uplink delay (None: no clock offset known yet)
    horizon_s: float  # how far the state was predicted (l_u + lookahead)
    t_mission: float  # mission time of the estimate
    d: Vec | None = None  # the disturbance estimate it was predicted with (None: offset-free off)


class Estimator:
    """Eq. 3-6 with a short history of the commands sent (their edge-clock send times).

    ``max_delay_s`` clamps l_u (a clock-sync glitch or a very stale state must not extrapolate for
    seconds); a negative l_u (sync error larger than the delay) is treated as 0.
    """

    def __init__(
        self,
        params: VehicleParams = CRAZYFLIE,
        method: str = "model",
        lookahead_s: float = 0.0,
        max_delay_s: float = 1.0,
        history_s: float = 5.0,
        max_step: float = 0.01,
        offset_free: bool = True,
    ) -> None:
        if method not in METHODS:
            raise ValueError(f"--estimator: unknown method {method!r}; choose one of {', '.join(METHODS)}")
        if lookahead_s < 0:
            raise ValueError("--lookahead: must be >= 0")
        self.p = params
        self.method = method
        self.lookahead_s = float(lookahead_s)
        self.max_delay_s = float(max_delay_s)
        self.history_s = float(history_s)
        self.max_step = max_step
        self.history = InputHistory(params.u_hover, history_s)  # the commands sent, by edge-clock send time
        self.observer = DisturbanceObserver(self.history, params) if offset_free else None

    # -- command history --------------------------------------------------------------------------
    def record_command(self, t_edge: float, u: ArrayLike) -> None:
        """A command carrying input ``u`` was sent at ``t_edge`` (edge clock; kept ordered if it steps back)."""
        self.history.record(t_edge, u)

    def input_at(self, t_edge: float) -> Vec:
        """The command in effect at ``t_edge``: the last one sent at or before it (u_hover before any)."""
        return self.history.at(t_edge)

    @property
    def last_input(self) -> Vec:
        return self.history.last

    def segments(self, t0: float, t1: float) -> list[tuple[float, Vec]]:
        """[(duration, u)] covering [t0, t1] with the commands in effect (split at their send times)."""
        return self.history.segments(t0, t1)

    # -- the disturbance ------------------------------------------------------------------------
    def observe(
        self, x: ArrayLike, t_capture: float, offset: float | None, now: float, u: ArrayLike | None = None
    ) -> bool:
        """A state kept by the session (newer than any before), captured at ``t_capture`` (UAV clock) and
        received at ``now`` (edge clock), with the input the vehicle held up to it (``u``, if it says): the
        disturbance observer's update (its capture time on the edge clock by Eq. 3, clamped like l_u; the
        arrival time while no clock offset is known). Returns whether it reset the observer (an outage)."""
        if self.observer is None:
            return False
        raw = self.uplink_delay(t_capture, offset, now)
        l_u = 0.0 if raw is None else min(max(raw, 0.0), self.max_delay_s)
        return self.observer.observe(x, t_capture, now - l_u, u)

    @property
    def d(self) -> Vec | None:
        """The disturbance estimate (None: offset-free off)."""
        return None if self.observer is None else self.observer.d

    # -- Eq. 3-6 --------------------------------------------------------------------------------
    @staticmethod
    def uplink_delay(t_capture: float, offset: float | None, t_arrival: float) -> float | None:
        """Eq. 3: l_u = t'_j - t_j, with t_j (UAV clock) mapped into the edge clock by ``offset``."""
        if offset is None:
            return None
        return t_arrival - (t_capture + offset)

    def predict(self, x: ArrayLike, t_from: float, t_to: float, d: ArrayLike | None = None) -> Vec:
        """The state ``x`` measured at ``t_from`` predicted to ``t_to`` (edge clock), Eq. 4-6, with the
        disturbance ``d`` (None: 0)."""
        xs: Vec = np.array(x, dtype=float)
        horizon = t_to - t_from
        if horizon <= 0:
            return xs
        if self.method == "taylor":
            xdot = dynamics(xs, self.input_at(t_from), self.p, d=d)
            out = xs.copy()
            out[0:3] = xs[0:3] + xs[3:6] * horizon  # Eq. 6: p_hat = p + v l_u
            out[3:6] = xs[3:6] + xdot[3:6] * horizon  # Eq. 5: v_hat = v + v_dot l_u
            out[6:8] = xs[6:8] + xdot[6:8] * horizon  # phi, theta "in a similar manner"
            return out
        return integrate_through(xs, self.segments(t_from, t_to), self.max_step, self.p, d)  # Eq. 4: the model's

    def estimate(self, x: ArrayLike, t_capture: float, t_mission: float, offset: float | None, now: float) -> Estimate:
        """Delay-compensate a state captured at ``t_capture`` (UAV clock) for use at ``now`` (edge clock).

        Without a clock offset (no time-sync sample yet on the UAV) l_u is unknown and taken as 0.
        """
        raw = self.uplink_delay(t_capture, offset, now)
        l_u = 0.0 if raw is None else min(max(raw, 0.0), self.max_delay_s)
        horizon = l_u + self.lookahead_s
        t_meas = now - l_u  # the capture time on the edge clock (clamped)
        d = self.d
        x_hat = self.predict(x, t_meas, t_meas + horizon, d)
        return Estimate(x_hat, l_u, raw, horizon, t_mission + horizon, d)
