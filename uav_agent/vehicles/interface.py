"""The vehicle as the agent core sees it (sans-IO): read the state, write a thrust + roll/pitch setpoint.

:class:`~uav_agent.agent.AgentCore` drives one :class:`VehicleIO`. The simulator
(:class:`uav_agent.vehicles.sim.SimVehicle`) is one implementation; adapters to real autopilots implement the same
methods over buffers that their I/O shell fills and drains, so the core never does I/O.
"""

from __future__ import annotations

from typing import Protocol

from uavedge.arrays import Vec


class VehicleIO(Protocol):
    """One vehicle. Times are on the agent's clock (seconds)."""

    def advance(self, now: float) -> None:
        """Time has passed up to ``now`` (a simulator integrates its physics with the held setpoint)."""

    def odometry(self, now: float) -> Vec | None:
        """A new state measurement x = [p, v, phi, theta] (our frame: x east, y north, z up) if one arrived or
        fell due since the last call, else None."""

    def measured_at(self, now: float) -> float:
        """When the newest measurement :meth:`odometry` returned was taken, on the agent's clock (<= ``now``):
        the agent stamps the state it sends with it (``t_capture``), so the loop age includes the sensor's
        latency. The simulator measures when it is read; a real vehicle's adapter maps the vehicle's own stamp
        (a MAVLink autopilot's through TIMESYNC), or says it uses the arrival time."""

    def setpoint(self, u: Vec, now: float) -> None:
        """Hold u = [T (mass-normalised thrust, m/s^2), phi_ref, theta_ref (rad)] from ``now`` on."""

    def truth(self) -> Vec:
        """The best known true state, for the log: a simulator's ground truth, else the newest measurement."""
