"""The simulated vehicle: Eq. 1 integrated with RK4 at >= 200 Hz, plus wind and a Vicon-like odometry source.

The first-order attitude response of Eq. 1 (tau, K) stands in for the low-level controller (LLC); inputs are
saturated to the vehicle's bounds (Eq. 7's u_th) before they reach it. No CasADi on this side: the dynamics
are :func:`uavedge.model.dynamics` with numpy ops.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from uavedge.arrays import ArrayLike, Vec
from uavedge.model import as_floats, hover_state, rk4_floats, saturate
from uavedge.params import CRAZYFLIE, NX, VICON_ATT_STD, VICON_POS_STD, VICON_VEL_STD, VehicleParams

PHYSICS_HZ = 400.0  # physics substeps per second (>= 200 Hz)


def mismatched(p: VehicleParams, f: float) -> VehicleParams:
    """A plant that is not exactly the model, as every real vehicle: attitude time constants (the LLC's
    response) slower by a factor (1 + f) and linear drag larger by (1 + 2 f). ``f = 0`` is the model itself.
    With delays, such a mismatch is what makes the edge's delay-compensating prediction (Eq. 4-6) drift, and
    so what makes latency cost tracking accuracy, as on the paper's real Crazyflie."""
    if not 0 <= f <= 1:
        raise ValueError("plant mismatch must be in [0, 1]")
    from dataclasses import replace

    return replace(
        p,
        tau_phi=p.tau_phi * (1 + f),
        tau_theta=p.tau_theta * (1 + f),
        a_x=p.a_x * (1 + 2 * f),
        a_y=p.a_y * (1 + 2 * f),
        a_z=p.a_z * (1 + 2 * f),
    )


@dataclass(frozen=True)
class Plant:
    """A named simulated vehicle: how far it is from the MPC's model, and its gusts."""

    mismatch: float  # see :func:`mismatched`
    gust_std: float  # m/s
    about: str


# The MPC's model is Eq. 1 with the Crazyflie parameters; a real vehicle never matches its model exactly, and the
# paper flew a real one. ``realistic`` (the default of every scenario) makes the plant's attitude response 20 %
# slower and its drag 40 % larger than the model and adds 0.3 m/s wind gusts. ``ideal`` flies the model itself:
# then the edge's delay compensation is exact and even 1 s of uplink latency costs almost no tracking accuracy,
# which no real UAV shows.
PLANTS: dict[str, Plant] = {
    "realistic": Plant(0.2, 0.3, "not exactly the MPC's model: attitude 20% slower, drag 40% larger, 0.3 m/s gusts"),
    "ideal": Plant(0.0, 0.0, "the model itself, no wind"),
}
DEFAULT_PLANT = "realistic"  # what scenarios fly (``uav fly`` alone flies ``ideal`` unless told)


@dataclass(frozen=True)
class Wind:
    """A steady wind ``mean`` (m/s, world frame) plus Ornstein-Uhlenbeck gusts of std ``gust_std`` (m/s)
    and correlation time ``gust_tau`` (s). It enters Eq. 1's linear drag: -A (v - w) = -A v + A w."""

    mean: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gust_std: float = 0.0
    gust_tau: float = 2.0


GRID_ORIGIN_S = -30.0  # disturbance and noise streams start here (mission time): common to every run of a seed
GUST_GRID_S = 0.005  # the gusts' time grid (200 Hz)


class SeededStream:
    """Standard normal draws (``dim`` per cell) on a fixed time grid: the draw of the cell that holds ``t``.

    The cells are numbered from ``origin`` and drawn in order from one seeded generator, so the value at a
    given time depends on the seed and the time only, not on when or how often the stream is asked: a run in
    real time and one in virtual time, whose steps fall at other times, see the same gusts and the same sensor
    noise (common random numbers). Queries must not go back by more than the current cell.
    """

    BLOCK = 512

    def __init__(self, seed: int | None, step: float, dim: int, origin: float = GRID_ORIGIN_S, salt: int = 0) -> None:
        self.rng = np.random.default_rng(None if seed is None else [seed, salt])
        self.step, self.dim, self.origin = step, dim, origin
        self._first = 0  # cell index of _block[0]
        self._block = self.rng.standard_normal((self.BLOCK, dim))

    def cell(self, t: float) -> int:
        return max(0, math.floor((t - self.origin) / self.step + 1e-9))

    def at_cell(self, k: int) -> Vec:
        while k >= self._first + self.BLOCK:
            self._first += self.BLOCK
            self._block = self.rng.standard_normal((self.BLOCK, self.dim))
        out: Vec = self._block[max(0, k - self._first)]
        return out


class Vehicle:
    """Eq. 1 plant. ``step(u, dt)`` holds the (saturated) input over ``dt`` in RK4 substeps; ``t`` is mission
    time (the wind's gusts are a function of it, see :class:`SeededStream`)."""

    def __init__(
        self,
        x0: ArrayLike | None = None,
        p: VehicleParams = CRAZYFLIE,
        wind: Wind | None = None,
        physics_hz: float = PHYSICS_HZ,
        seed: int | None = None,
        t0: float = 0.0,
    ) -> None:
        if not physics_hz > 0:
            raise ValueError("physics_hz must be > 0")
        self.p = p
        self.x: Vec = hover_state() if x0 is None else np.array(x0, dtype=float)
        if self.x.shape != (NX,):
            raise ValueError(f"x0 must have {NX} elements")
        self.wind = wind
        self.max_step = 1.0 / physics_hz
        self._gusts = SeededStream(seed, GUST_GRID_S, 3, salt=1)
        self._gust = np.zeros(3)
        self._gust_cell = -1
        self.u = np.array(p.u_hover, dtype=float)
        self.t = t0

    def gust(self, t: float) -> Vec:
        """The Ornstein-Uhlenbeck gust at time ``t``: exact discretisation on the stream's grid, from rest at its
        origin, so it is a function of the seed and ``t`` (catching up cell by cell, in order)."""
        w = self.wind
        assert w is not None
        k = self._gusts.cell(t)
        if k > self._gust_cell:
            a = math.exp(-GUST_GRID_S / w.gust_tau)
            b = w.gust_std * math.sqrt(1 - a * a)
            for j in range(self._gust_cell + 1, k + 1):
                self._gust = a * self._gust + b * self._gusts.at_cell(j)
            self._gust_cell = k
        return self._gust

    def _wind_accel(self) -> Vec | None:
        w = self.wind
        if w is None or (w.gust_std == 0 and not any(w.mean)):
            return None
        vw = np.asarray(w.mean, dtype=float) + (self.gust(self.t) if w.gust_std > 0 else 0.0)
        out: Vec = np.array([self.p.a_x, self.p.a_y, self.p.a_z]) * vw
        return out

    def step(self, u: ArrayLike, dt: float) -> Vec:
        """Advance ``dt`` seconds with ``u`` = [T, phi_ref, theta_ref] held; returns the new true state."""
        self.u = saturate(u, self.p)
        if dt <= 0:
            return self.x
        n = max(1, math.ceil(dt / self.max_step - 1e-9))
        h = dt / n
        x, u_t = as_floats(self.x), as_floats(self.u)
        for _ in range(n):
            d = self._wind_accel()
            # the wind's drag term, Eq. 1's acceleration disturbance (d_x, d_y, d_z), constant over the substep
            x = rk4_floats(x, u_t, h, self.p, None if d is None else (*map(float, d), 0.0, 0.0))
            self.t += h
        self.x = np.array(x, dtype=float)
        return self.x


# Vicon-like odometry noise (1 sigma): 2 mm position, 5 mm/s velocity, 0.2 mrad attitude (uavedge.params).


class Odometry:
    """A Vicon-like source: the full state x with Gaussian noise (default 2 mm, 5 mm/s, 0.2 mrad).

    ``rate_hz`` is the sensor rate (50-100 Hz); :meth:`due` says when the next sample is due.
    """

    def __init__(
        self,
        rate_hz: float = 50.0,
        pos_std: float = VICON_POS_STD,
        vel_std: float = VICON_VEL_STD,
        att_std: float = VICON_ATT_STD,
        seed: int | None = None,
    ) -> None:
        if not 1.0 <= rate_hz <= 1000.0:
            raise ValueError("--sensor-rate: must be between 1 and 1000 Hz")
        self.rate_hz = rate_hz
        self.period = 1.0 / rate_hz
        self.std = np.array([pos_std] * 3 + [vel_std] * 3 + [att_std] * 2)
        self._noise = SeededStream(seed, self.period, NX, salt=2)

    def measure(self, x: Vec, t: float = 0.0) -> Vec:
        """``x`` plus the noise of the sensor period that holds mission time ``t`` (see :class:`SeededStream`)."""
        if not self.std.any():
            return np.array(x, dtype=float)
        out: Vec = np.asarray(x, dtype=float) + self.std * self._noise.at_cell(self._noise.cell(t))
        return out


class SimVehicle:
    """The simulated vehicle behind the :class:`~uav_agent.vehicles.interface.VehicleIO` interface: Eq. 1 physics
    (:class:`Vehicle`) with wind, sampled by a Vicon-like :class:`Odometry` at its rate."""

    def __init__(self, vehicle: Vehicle, odometry: Odometry, now: float, t0: float | None = None) -> None:
        """``now``: the agent's clock at the start; ``t0``: its mission origin on that clock (default ``now``)."""
        self.vehicle = vehicle
        self.odom = odometry
        self.t = now
        self.t0 = now if t0 is None else t0
        self.u = np.array(vehicle.p.u_hover, dtype=float)
        self._next_sample = now
        self._measured_at = now

    @property
    def sensor_period(self) -> float:
        return self.odom.period

    def advance(self, now: float) -> None:
        dt = now - self.t
        if dt > 0:
            self.vehicle.step(self.u, dt)
            self.t = now

    def odometry(self, now: float) -> Vec | None:
        if now < self._next_sample:
            return None
        self._next_sample = max(self._next_sample + self.odom.period, now - self.odom.period)
        self._measured_at = now
        return self.odom.measure(self.vehicle.x, now - self.t0)

    def measured_at(self, now: float) -> float:
        """The simulator measures when it is read (no sensor latency)."""
        return self._measured_at

    def setpoint(self, u: Vec, now: float) -> None:
        self.advance(now)
        self.u = np.array(u, dtype=float)

    def truth(self) -> Vec:
        return self.vehicle.x
