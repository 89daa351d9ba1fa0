"""What the edge's protocol needs of a controller, with no CasADi: the Eq. 2 references of a horizon, the
solution a controller returns, and the controller interface the NMPC (:mod:`edge_service.mpc`) implements.

The edge core (:mod:`edge_service.core`) and the virtual-time lab use only this module, so edge protocol tests
can run with a stub controller and no CasADi.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from uavedge.arrays import ArrayLike, Vec
from uavedge.missions import KeepOut, Mission, routed_references
from uavedge.model import saturate, tilt_for
from uavedge.params import CRAZYFLIE, MPC_DT_S, MPC_HORIZON, VehicleParams

# The NMPC's solver paths (edge_service.mpc): the real-time one (compiled), the reference (ipopt), the real-time
# iteration on CasADi's SX virtual machine (the baseline every speed figure is measured against), and the compiled
# step with a primal-only warm start (the other QP path bench mpc measures side by side).
SOLVERS = ("rti", "ipopt", "rti-sx", "rti-primal")
FAST, REFERENCE, BASELINE, PRIMAL = SOLVERS
RTI_SOLVERS = (FAST, BASELINE, PRIMAL)  # one Gauss-Newton SQP step per sample


@dataclass(frozen=True)
class Refs:
    """Horizon references of Eq. 2: ``x_d`` (N x 8) for x_1..x_N and ``u_d`` (N x 3) for u_0..u_{N-1}; for a
    mission with keep-out zones, the zone each stage keeps out of (N x 3: centre x, y and radius); and the
    disturbance ``d`` (:data:`~uavedge.params.ND`, None: 0) that Eq. 1 carries through the horizon (offset-free
    tracking: the edge's estimate, :mod:`edge_service.observer`), which ``u_d`` already compensates."""

    x_d: Vec
    u_d: Vec
    zones: Vec | None = None
    d: Vec | None = None


@dataclass(frozen=True)
class Solution:
    """What one solve produced. Its timing is the caller's (a solve never reads a clock)."""

    u: Vec  # the first input u_0 (what the command carries)
    plan: Vec  # u_0..u_{N-1} (N x 3)
    ok: bool  # False: the solver produced no usable input (``u`` is then a level hover)
    iterations: int = 1


ControllerFactory = Callable[[float, int], "Controller"]
"""Builds a session's controller: from its control period (s) and its keep-out constraints per stage (0 or 1)."""


class Controller(Protocol):
    """One session's controller: its own warm start, never solved by two threads at once."""

    params: VehicleParams
    horizon: int

    def solve(self, x0: ArrayLike, u_prev: ArrayLike, refs: Refs) -> Solution: ...


def feedforward_inputs(
    a_ref: ArrayLike, v_ref: ArrayLike, p: VehicleParams = CRAZYFLIE, d: ArrayLike | None = None
) -> Vec:
    """u_d for each row of ``a_ref``, ``v_ref`` (K x 3): the thrust and attitude references that produce a_ref at
    v_ref in Eq. 1 in steady attitude: the inverse of Eq. 1 (:func:`uavedge.model.tilt_for`) of
    f = a_ref + A v_ref + [0, 0, g] - d_{x,y,z} (the disturbance's acceleration, if given), divided by the
    attitude gains K_phi, K_theta, less the disturbance's attitude reference offsets, within the input bounds."""
    f = np.atleast_2d(np.asarray(a_ref, float)) + np.array([p.a_x, p.a_y, p.a_z]) * np.atleast_2d(v_ref)
    f[:, 2] += p.g
    if d is not None:
        f -= np.asarray(d, float)[:3]
    u = np.atleast_2d(tilt_for(f))  # [T, phi, theta], made [T, phi_ref, theta_ref] in place
    u[:, 1] /= p.k_phi
    u[:, 2] /= p.k_theta
    if d is not None:
        u[:, 1:] -= np.asarray(d, float)[3:5]
    return saturate(u, p)


def feedforward_input(a_ref: ArrayLike, v_ref: ArrayLike, p: VehicleParams = CRAZYFLIE) -> Vec:
    """:func:`feedforward_inputs` for one reference point."""
    out: Vec = feedforward_inputs(np.reshape(a_ref, (1, 3)), np.reshape(v_ref, (1, 3)), p)[0]
    return out


def nearest_zones(pos: Vec, zones: tuple[KeepOut, ...]) -> Vec:
    """For each position, the zone whose boundary is nearest (rows: centre x, y and radius): the one each stage
    of the MPC keeps out of (one soft constraint per stage, whatever the mission's number of zones)."""
    table = np.array([[z.x, z.y, z.radius] for z in zones], dtype=float)
    gap = np.hypot(pos[:, None, 0] - table[None, :, 0], pos[:, None, 1] - table[None, :, 1]) - table[None, :, 2]
    out: Vec = table[np.argmin(gap, axis=1)]
    return out


def horizon_refs(
    mission: Mission,
    t_m: float,
    horizon: int = MPC_HORIZON,
    dt: float = MPC_DT_S,
    p: VehicleParams = CRAZYFLIE,
    d: ArrayLike | None = None,
) -> Refs:
    """Eq. 2 references for an estimated state at mission time ``t_m``: x_d,j and u_d,j at t_m + j dt.

    x_d = [p_ref, v_ref, phi_ff, theta_ff] with the feed-forward attitude (the steady attitude of u_d),
    u_d = :func:`feedforward_inputs` of a_ref (compensating the disturbance ``d``, which the references carry
    on to the OCP). With keep-out zones the positions are bent around them
    (:func:`uavedge.missions.routed_references`, the path the onboard fallback flies too).
    """
    times = t_m + dt * np.arange(0, horizon + 2)  # one point on each side, for the differences
    pos, vel, acc = routed_references(mission, times, dt)
    pos, vel, acc = pos[1:-1], vel[1:-1], acc[1:-1]
    u_d = feedforward_inputs(acc, vel, p, d)
    att = u_d[:, 1:] if d is None else u_d[:, 1:] + np.asarray(d, float)[3:5]  # the steady attitude u_d gives
    x_d = np.empty((len(pos), 8))
    x_d[:, 0:3], x_d[:, 3:6], x_d[:, 6], x_d[:, 7] = pos, vel, p.k_phi * att[:, 0], p.k_theta * att[:, 1]
    dd = None if d is None else np.array(d, dtype=float)
    return Refs(x_d, u_d, nearest_zones(pos, mission.zones) if mission.zones else None, dd)


def hover_solution(p: VehicleParams, horizon: int) -> Solution:
    """The failed solve's answer: a level hover, never applied by the UAV."""
    hover = np.array(p.u_hover)
    return Solution(hover, np.tile(hover, (horizon, 1)), ok=False, iterations=0)
