"""A short history of the inputs a vehicle was given, and Eq. 1 integrated through it (sans-IO).

Both ends predict a state forward with the inputs in effect: the edge's estimator over the uplink delay
(Eq. 4, with the commands it sent), and the agent's plan over the gap since the state a command answered (with
the inputs it applied, then the command's plan).
"""

from __future__ import annotations

import bisect

import numpy as np

from uavedge.arrays import ArrayLike, Vec
from uavedge.model import as_floats, integrate_floats
from uavedge.params import CRAZYFLIE, VehicleParams


class InputHistory:
    """Inputs with the times from which each held (ascending), pruned to the last ``keep_s`` seconds but for
    the one in effect at the cut. Before the first input, ``default`` (a level hover) is in effect."""

    def __init__(self, default: ArrayLike, keep_s: float = 5.0) -> None:
        self.default: Vec = np.array(default, dtype=float)
        self.keep_s = float(keep_s)
        self._times: list[float] = []
        self._inputs: list[Vec] = []

    def __len__(self) -> int:
        return len(self._times)

    def record(self, t: float, u: ArrayLike) -> None:
        """Input ``u`` holds from ``t`` on (a time before the newest is moved up to it: the history stays
        ordered even if a clock steps back)."""
        uu: Vec = np.array(u, dtype=float)
        if self._times and t < self._times[-1]:
            t = self._times[-1]
        self._times.append(float(t))
        self._inputs.append(uu)
        drop = bisect.bisect_left(self._times, t - self.keep_s) - 1  # keep the one in effect at the cut
        if drop > 0:
            del self._times[:drop]
            del self._inputs[:drop]

    def at(self, t: float) -> Vec:
        """The input in effect at ``t``: the last one recorded at or before it."""
        i = bisect.bisect_right(self._times, t) - 1
        return self._inputs[i].copy() if i >= 0 else self.default.copy()

    @property
    def last(self) -> Vec:
        return self._inputs[-1].copy() if self._inputs else self.default.copy()

    def segments(self, t0: float, t1: float) -> list[tuple[float, Vec]]:
        """[(duration, u)] covering [t0, t1] with the inputs in effect (split where one was recorded)."""
        out: list[tuple[float, Vec]] = []
        if t1 <= t0:
            return out
        t, u = t0, self.at(t0)
        i = bisect.bisect_right(self._times, t0)
        while i < len(self._times) and self._times[i] < t1:
            out.append((self._times[i] - t, u))
            t, u = self._times[i], self._inputs[i]
            i += 1
        out.append((t1 - t, u))
        return [(d, u) for d, u in out if d > 0]


def integrate_through(x: ArrayLike, segments: list[tuple[float, Vec]], max_step: float,
                      p: VehicleParams = CRAZYFLIE, d: ArrayLike | None = None) -> Vec:  # fmt: skip
    """Eq. 1 integrated from ``x`` through ``segments`` ([(duration, u)], each input held for its duration), with
    the disturbance ``d`` (None: 0) held throughout."""
    xs = as_floats(x)
    dd = None if d is None else as_floats(d)
    for duration, u in segments:  # over floats from the first segment to the last (model.integrate_floats)
        xs = integrate_floats(xs, as_floats(u), duration, max_step, p, dd)
    return np.array(xs, dtype=float)
