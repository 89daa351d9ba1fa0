"""Fallback planner: what the onboard PID flies once the switch has gone onboard (Sec. II-A.3, Fig. 4).

* ``continue``: keep flying the mission reference (the paper: the PID acts "to continue the UAV mission").
* ``home``: go to p_home = [0, 4, 0.8] (the circle's centre) and hover, what the paper's experiment did
  (Fig. 4). The way there is a rest-to-rest quintic from where the switch happened, so the PID's target
  never jumps.
* ``hold``: hover where the switch happened.
"""

from __future__ import annotations

import numpy as np

from uavedge.arrays import ArrayLike
from uavedge.missions import Hover, Mission, Reference, Waypoints, routed_references
from uavedge.params import MPC_DT_S, P_HOME

FALLBACKS = ("continue", "home", "hold")
ROUTE_DT_S = MPC_DT_S  # the differences of the routed reference: the edge's own step


def _point(p: ArrayLike) -> tuple[float, float, float]:
    x, y, z = (float(c) for c in np.asarray(p, dtype=float)[:3])
    return x, y, z


class Fallback:
    def __init__(
        self, mission: Mission, target: str = "continue", home: ArrayLike = P_HOME, speed: float = 0.5
    ) -> None:
        if target not in FALLBACKS:
            raise ValueError(f"--fallback: choose one of {', '.join(FALLBACKS)}")
        self.mission = mission
        self.target = target
        self.home = _point(home)
        self.speed = speed
        self._plan: Mission | None = None
        self._t0 = 0.0

    def engage(self, t: float, position: ArrayLike) -> None:
        """The switch went onboard at mission time ``t`` with the UAV at ``position``."""
        pos = _point(position)
        self._t0 = t
        if self.target == "home":
            self._plan = Waypoints(points=(pos, self.home), speed=self.speed)
        elif self.target == "hold":
            self._plan = Hover(point=pos)
        else:
            self._plan = None

    def release(self) -> None:
        self._plan = None

    def reference(self, t: float, mission_ref: Reference | None = None) -> Reference:
        """The onboard target at mission time ``t`` (the mission's route while not engaged). ``mission_ref``:
        the mission's reference at ``t`` if the caller has it already (see :meth:`route`)."""
        if self._plan is None:
            return self.route(t, mission_ref)
        return self._plan.reference(t - self._t0)

    def route(self, t: float, mission_ref: Reference | None = None) -> Reference:
        """The mission's reference at ``t``, around its keep-out zones as the edge's MPC is given it
        (:func:`uavedge.missions.routed_references`): what ``continue`` flies, and the hot-standby PID's target.
        Without zones that is the mission's reference itself: ``mission_ref`` if given (the agent computes it
        once per tick for its log), else computed."""
        if not self.mission.zones:
            return self.mission.reference(t) if mission_ref is None else mission_ref
        times = t + ROUTE_DT_S * np.arange(-2.0, 3.0)  # central differences at the middle point
        pos, vel, acc = routed_references(self.mission, times, ROUTE_DT_S)
        return Reference(pos[2], vel[2], acc[2])
