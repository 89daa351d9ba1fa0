"""What going onboard would cost on this mission: the onboard controller's tracking error, forecast once.

The onboard PID (with its keep-out safety filter) flies the mission's route (what the ``continue`` fallback
flies) on the model of Eq. 1, from the mission's start, with no wind and no sensor noise; its error against the
mission's reference over mission time is the forecast. On the paper's circle it stays within a few centimetres
(the PID is as good as the edge there); on the figure8 it is tens of centimetres (the PID lags a reference that
uses most of the tilt authority); round keep-out zones it grows where the route bends. The ``adaptive`` switch
(:class:`uav_agent.switch.AdaptiveSwitch`) reads it as the stake of a switch: how much accuracy the next seconds
onboard would cost. Sans-IO and deterministic: the same mission, vehicle and rate give the same forecast, so one
forecast per process serves every agent that flies that mission (memoised).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from uav_agent.pid import PositionPid
from uav_agent.safety import KeepOutFilter
from uavedge.arrays import Vec
from uavedge.missions import Mission, Reference, from_spec, routed_references
from uavedge.model import hover_state, rk4_floats
from uavedge.params import CRAZYFLIE, VehicleParams

FORECAST_HZ = 50.0  # the forecast's control rate (the agent's own)
PHYSICS_STEPS = 2  # RK4 substeps per control tick (100 Hz: the forecast needs the PID's lag, not the last mm)
HORIZON_S = 3.0  # the stake at t: the forecast's RMS error over [t, t + HORIZON_S]


@dataclass(frozen=True)
class OnboardForecast:
    """The onboard controller's forecast error (m) at mission times ``k / rate``, and its running sums."""

    rate: float
    error: Vec
    csum2: Vec  # cumulative sum of the squared error, with a leading 0

    def stake(self, t: float, horizon: float = HORIZON_S) -> float:
        """The forecast RMS error over [t, t + horizon] (m); past the mission's end, its last value."""
        n = len(self.error)
        if n == 0:
            return 0.0
        a = min(max(int(t * self.rate), 0), n - 1)
        b = min(max(a + int(horizon * self.rate), a + 1), n)
        return math.sqrt(max(0.0, float(self.csum2[b] - self.csum2[a])) / (b - a))


def forecast(
    mission: Mission, duration: float, vehicle: VehicleParams = CRAZYFLIE, safety_filter: bool = True
) -> OnboardForecast:
    """The onboard forecast of ``mission`` over ``duration`` seconds (memoised per mission, vehicle and filter)."""
    spec = json.dumps(mission.spec(), sort_keys=True)
    return _forecast(spec, round(float(duration), 3), vehicle, safety_filter)


@lru_cache(maxsize=32)
def _forecast(spec: str, duration: float, vehicle: VehicleParams, safety_filter: bool) -> OnboardForecast:
    mission = from_spec(json.loads(spec))
    zones = mission.zones if safety_filter else ()
    pid = PositionPid(p=vehicle, safety=KeepOutFilter(zones, p=vehicle) if zones else None)
    dt = 1.0 / FORECAST_HZ
    n = int(duration * FORECAST_HZ) + 1
    times = dt * np.arange(-2, n + 2)  # the route at every tick, at once (the fallback's, around the zones)
    pos, vel, acc = routed_references(mission, times, dt)
    ref = mission.positions(times[2:-2])
    x = tuple(float(v) for v in hover_state(ref[0]))
    err = np.zeros(n)
    for k in range(n):
        xa = np.array(x)
        err[k] = float(np.linalg.norm(xa[:3] - ref[k]))
        target = Reference(pos[k + 2], vel[k + 2], acc[k + 2])
        u = tuple(float(v) for v in pid.update(dt, xa, target))
        for _ in range(PHYSICS_STEPS):
            x = rk4_floats(x, u, dt / PHYSICS_STEPS, vehicle)
    return OnboardForecast(FORECAST_HZ, err, np.concatenate([[0.0], np.cumsum(err * err)]))


__all__ = ["HORIZON_S", "OnboardForecast", "forecast"]
