"""The plan onboard, a first-class object (sans-IO): the newest command's whole horizon, time-indexed by its
stamps, and the trajectory it predicts.

A command answers the state the agent captured at ``t_capture``; the edge solved Eq. 2 from its estimate of
that state at mission time ``t_mission`` (the capture time plus the uplink delay it compensated, Eq. 3-6), so
the plan's input j holds over mission time [t_mission + j dt, t_mission + (j + 1) dt).

The prediction is the agent's own (the edge sends only the inputs, which keeps the command small): from the
very state it sent (its own record, by ``state_seq``), Eq. 1 is integrated with the inputs it actually applied
until the plan starts, then with the plan's inputs, and with the disturbance the edge planned with (the
command's ``d``, offset-free tracking). That is what the plan expects the vehicle to do, so:

* **plan deviation** = |measured position - the prediction at now|: how far the flight has left the plan
  (model mismatch, wind, a stale plan played too long);
* **plan remaining** = the seconds of horizon left at now.

Together they judge a gap by its effect on the flight, not by counting command periods.
"""

from __future__ import annotations

import bisect
from collections import deque

import numpy as np

from uavedge.arrays import ArrayLike, Vec
from uavedge.history import InputHistory, integrate_through
from uavedge.model import integrate
from uavedge.params import CRAZYFLIE, MPC_DT_S, VehicleParams

PREDICT_STEP_S = 0.05  # the prediction's RK4 step: one per plan input (Eq. 1's fastest time constant is 0.5 s)


class Plan:
    """One command's plan: ``inputs`` (N x 3) from mission time ``t0``, one per ``dt``, and the trajectory it
    predicts: from ``t_capture`` (the state the command answers) through ``x_start`` at ``t0`` (the state then,
    after the inputs applied meanwhile), then through the plan's inputs.

    The prediction is made lazily, input by input, only as far as someone asks (:meth:`position_at`): a plan
    that is superseded 50 ms later costs one or two RK4 steps, not the horizon's forty."""

    def __init__(
        self,
        t0: float,
        dt: float,
        inputs: ArrayLike,
        cmd_seq: int,
        *,
        x_start: ArrayLike | None = None,
        t_capture: float | None = None,
        p_capture: ArrayLike | None = None,
        params: VehicleParams = CRAZYFLIE,
        d: ArrayLike | None = None,
    ) -> None:
        self.t0, self.dt, self.cmd_seq = float(t0), float(dt), cmd_seq
        self.inputs: Vec = np.atleast_2d(np.asarray(inputs, dtype=float))
        self.params = params
        self.d: Vec | None = None if d is None else np.array(d, dtype=float)
        x = np.zeros(8) if x_start is None else np.asarray(x_start, dtype=float)
        t_c = self.t0 if t_capture is None else min(float(t_capture), self.t0)
        p_c = x[:3] if p_capture is None else np.asarray(p_capture, dtype=float)[:3]
        self._times: list[float] = [t_c, self.t0]
        self._positions: list[Vec] = [p_c, x[:3].copy()]
        self._x: Vec = x.copy()  # the predicted state at _times[-1]
        self._next = 0  # the next input to integrate through

    @property
    def t_end(self) -> float:
        return self.t0 + self.dt * len(self.inputs)

    def input_at(self, t: float) -> Vec | None:
        """The plan's input for mission time ``t`` (None before it starts or after it ends)."""
        j = int(np.floor((t - self.t0) / self.dt + 1e-9))
        if j < 0 or j >= len(self.inputs):
            return None
        out: Vec = self.inputs[j]
        return out

    def remaining(self, t: float) -> float:
        """Seconds of horizon left at mission time ``t`` (0 once it has run out)."""
        return max(0.0, self.t_end - t)

    def _predict_to(self, t: float) -> None:
        while self._times[-1] < t and self._next < len(self.inputs):
            self._x = integrate(self._x, self.inputs[self._next], self.dt, PREDICT_STEP_S, self.params, self.d)
            self._next += 1
            self._times.append(self.t0 + self.dt * self._next)
            self._positions.append(self._x[:3].copy())

    def position_at(self, t: float) -> Vec:
        """The predicted position at mission time ``t`` (held at the ends): ``np.interp`` of each axis over the
        predicted times, computed as it computes it (the interval by the rightmost time at or before ``t``, a time
        met exactly gives its own point, else slope * (t - t_j) + p_j), from the two points around ``t`` alone:
        the same floats, without building an array of the whole prediction at every control tick."""
        self._predict_to(t)
        ts, ps = self._times, self._positions
        if not t < ts[-1]:  # at or after the last point (or NaN, which np.interp passes through)
            return np.full(3, t) if t != t else ps[-1].copy()
        if t < ts[0]:
            return ps[0].copy()
        j = bisect.bisect_right(ts, t) - 1
        if ts[j] == t:
            return ps[j].copy()
        slope = (ps[j + 1] - ps[j]) / (ts[j + 1] - ts[j])
        out: Vec = slope * (t - ts[j]) + ps[j]
        return out

    def deviation(self, t: float, position: ArrayLike) -> float:
        """|position - the prediction at t| (m)."""
        return float(np.linalg.norm(np.asarray(position, dtype=float)[:3] - self.position_at(t)))

    def predict(self, inputs: int) -> bool:
        """Extend the prediction through at most ``inputs`` more of the plan's inputs (one RK4 step each); True
        once it covers the whole horizon. The positions are those :meth:`position_at` gives, whoever asks first."""
        self._predict_to(self.t0 + self.dt * min(self._next + max(inputs, 0), len(self.inputs)))
        return self._next >= len(self.inputs)

    def predicted(self) -> tuple[list[float], list[Vec]]:
        """The mission times and positions predicted so far, from the plan's start ``t0`` on."""
        return self._times[1:], self._positions[1:]


PATH_INPUTS_PER_TICK = 5  # RK4 steps a viewer's or a log's path costs the control loop per tick (~0.3 ms)


class PathFollower:
    """The plans' whole predicted paths, for a viewer or a log (sans-IO). Predicting a horizon of 40 inputs is a
    few ms of Python, too much for one control tick; so each :meth:`step` extends one plan's prediction by at most
    ``inputs_per_step`` inputs and returns that plan once its whole horizon is predicted, then takes the newest
    plan. A path is thus at most horizon / ``inputs_per_step`` ticks old, and the control loop never pays for more
    than ``inputs_per_step`` RK4 steps at once. The steps extend the plan's own prediction (:meth:`Plan.predict`),
    which the agent then finds done."""

    def __init__(self, inputs_per_step: int = PATH_INPUTS_PER_TICK) -> None:
        if inputs_per_step < 1:
            raise ValueError(f"inputs_per_step must be >= 1, got {inputs_per_step}")
        self.inputs_per_step = inputs_per_step
        self._current: Plan | None = None
        self._last: Plan | None = None

    def step(self, newest: Plan | None) -> Plan | None:
        """One tick's share of the prediction; the plan whose path it completed (once per plan), else None."""
        if self._current is None:
            if newest is None or newest is self._last:
                return None
            self._current = newest
        if not self._current.predict(self.inputs_per_step):
            return None
        self._last, self._current = self._current, None
        return self._last


class PlanTracker:
    """Keeps what a plan is built from: the states the agent sent (by sequence number) and the inputs it
    applied; turns each fresh command into a :class:`Plan`."""

    def __init__(self, params: VehicleParams = CRAZYFLIE, keep_s: float = 5.0, sent: int = 400) -> None:
        self.p = params
        self.applied = InputHistory(params.u_hover, keep_s)
        self._sent: deque[tuple[int, float, Vec]] = deque(maxlen=sent)  # (state seq, mission time, x)
        self.plan: Plan | None = None

    def state_sent(self, seq: int, t: float, x: ArrayLike) -> None:
        self._sent.append((seq, t, np.array(x, dtype=float)))

    def input_applied(self, t: float, u: ArrayLike) -> None:
        self.applied.record(t, u)

    def _state(self, seq: int) -> tuple[float, Vec] | None:
        for s, t, x in reversed(self._sent):
            if s == seq:
                return t, x
            if s < seq:
                break
        return None

    def on_command(self, state_seq: int, t_mission: float, inputs: ArrayLike, cmd_seq: int,
                   dt: float = MPC_DT_S, d: ArrayLike | None = None) -> Plan | None:  # fmt: skip
        """A command whose plan starts at mission time ``t_mission``: the new plan (None if the state it
        answers is not in the record, e.g. after a restart, or it has no inputs). ``d``: the disturbance the
        edge planned with (its estimate, carried by the command); the prediction integrates Eq. 1 with it."""
        rows = np.atleast_2d(np.asarray(inputs, dtype=float))
        found = self._state(state_seq)
        if found is None or not rows.size:
            return None
        t_c, x_c = found
        x = x_c
        if t_mission > t_c:  # from the capture to the plan's start: what the agent applied meanwhile
            x = integrate_through(x, self.applied.segments(t_c, t_mission), PREDICT_STEP_S, self.p, d)
        self.plan = Plan(
            float(t_mission), dt, rows, cmd_seq, x_start=x, t_capture=t_c, p_capture=x_c, params=self.p, d=d
        )
        return self.plan
