"""The NMPC of Eq. 2 on the model of Eq. 1 (CasADi), with two solver paths selectable by name.

Both paths solve the same optimal control problem, by multiple shooting with one RK4 step per interval
(dt = ``MPC_DT_S``, N = ``MPC_HORIZON`` by default)::

    min  sum_{j=1..N} |x_d,j - x_j|^2_Qx + |u_d,j - u_{j-1}|^2_Qu + |u_{j-1} - u_{j-2}|^2_Qdu     (Eq. 2)
    s.t. x_{j} = RK4(x_{j-1}, u_{j-1}, dt)   (Eq. 1),   u_min <= u <= u_max,   x_0 = x_hat

where u_{-1} is the last command sent. The input-rate term couples neighbouring stages; carrying the previous
input in the state, x_aug = [x; u_prev], restores the pure stage structure that HPIPM exploits.

Solver names (``SOLVERS``):

* ``"rti"`` (the real-time path, default): SQP real-time iteration. One Gauss-Newton SQP step per sample
  (the cost is linear least squares, so its Hessian is exact and constant; the dynamics are linearised at the
  shifted previous solution), the QP solved by HPIPM (a Riccati-based interior point method for OCP-structured
  QPs that ships with CasADi). A cold start iterates the same step to convergence.
* ``"ipopt"`` (the reference path): the full NLP solved to convergence by ipopt, warm-started from the
  shifted previous solution.

This module imports CasADi; only the edge service imports it (lazily, from ``serve`` and ``bench``).
"""

from __future__ import annotations

from types import SimpleNamespace
from typing import Any

import casadi as ca
import numpy as np

from edge_service.control import (
    FAST,
    REFERENCE,
    SOLVERS,
    Refs,
    Solution,
    feedforward_input,
    feedforward_inputs,
    horizon_refs,
    hover_solution,
)
from uavedge.arrays import ArrayLike, Vec
from uavedge.model import rk4_step
from uavedge.params import CRAZYFLIE, DEFAULT_WEIGHTS, MPC_DT_S, MPC_HORIZON, NU, NX, MpcWeights, VehicleParams

CASADI_OPS = SimpleNamespace(sin=ca.sin, cos=ca.cos, vertcat=ca.vertcat)
NA = NX + NU  # augmented state x_aug = [x; u_prev]


class _Ocp:
    """The symbolic OCP shared by both paths: variable layout, bounds and the Eq. 2 cost."""

    def __init__(self, horizon: int, dt: float, weights: MpcWeights, p: VehicleParams) -> None:
        self.N, self.dt, self.p = horizon, dt, p
        N = horizon
        self.nw = N * (NA + NU) + NA
        # w = [xa_0, u_0, xa_1, u_1, ..., xa_N]  (HPIPM's ordering)
        self.ix = [k * (NA + NU) for k in range(N + 1)]
        self.iu = [k * (NA + NU) + NA for k in range(N)]
        w = ca.SX.sym("w", self.nw)
        par = ca.SX.sym("p", N * (NX + NU))  # [x_d (N x 8) row-major, u_d (N x 3) row-major]
        x_d = ca.reshape(par[: N * NX], NX, N)
        u_d = ca.reshape(par[N * NX :], NU, N)
        qx, qu, qdu = (ca.DM(weights.q_x), ca.DM(weights.q_u), ca.DM(weights.q_du))
        xs = ca.SX.sym("x", NX)
        us = ca.SX.sym("u", NU)
        self.f_rk4 = ca.Function("f_rk4", [xs, us], [rk4_step(xs, us, dt, p, CASADI_OPS)])
        cost = 0
        gaps = []
        for k in range(N):
            xa, u, xa_next = self._xa(w, k), self._u(w, k), self._xa(w, k + 1)
            x, u_prev = xa[:NX], xa[NX:]
            du = u - u_prev
            eu = u - u_d[:, k]
            ex = xa_next[:NX] - x_d[:, k]
            cost += ca.dot(qx * ex, ex) + ca.dot(qu * eu, eu) + ca.dot(qdu * du, du)
            # gap_k (HPIPM's [A_k B_k -I] row): f(x_k, u_k) - x_{k+1}
            gaps.append(ca.vertcat(self.f_rk4(x, u), u) - xa_next)
        self.w, self.par, self.cost = w, par, cost
        self.g = ca.vertcat(*gaps)
        lbu, ubu = np.array(p.u_min), np.array(p.u_max)
        self.lbw = np.full(self.nw, -np.inf)
        self.ubw = np.full(self.nw, np.inf)
        for k in range(N):
            self.lbw[self.iu[k] : self.iu[k] + NU] = lbu
            self.ubw[self.iu[k] : self.iu[k] + NU] = ubu

    def _xa(self, w: Any, k: int) -> Any:
        return w[self.ix[k] : self.ix[k] + NA]

    def _u(self, w: Any, k: int) -> Any:
        return w[self.iu[k] : self.iu[k] + NU]

    def bounds(self, xa0: Vec) -> tuple[Vec, Vec]:
        lbw, ubw = self.lbw.copy(), self.ubw.copy()
        lbw[:NA] = xa0
        ubw[:NA] = xa0
        return lbw, ubw

    def initial_guess(self, xa0: Vec, refs: Refs) -> Vec:
        """Cold start: hold x_0 and the reference inputs (a feasible-enough guess for Newton steps)."""
        w = np.zeros(self.nw)
        xa = np.array(xa0, float)
        for k in range(self.N):
            w[self.ix[k] : self.ix[k] + NA] = xa
            u = refs.u_d[k]
            w[self.iu[k] : self.iu[k] + NU] = u
            xa = np.concatenate([np.asarray(self.f_rk4(xa[:NX], u)).ravel(), u])
        w[self.ix[self.N] :] = xa
        return w

    def shift(self, w: Vec) -> Vec:
        """Warm start: drop stage 0, repeat the last stage (the standard MPC shift)."""
        s = NA + NU
        out = np.empty_like(w)
        out[:-s] = w[s:]
        last_u = w[self.iu[self.N - 1] : self.iu[self.N - 1] + NU]
        xa_n = w[self.ix[self.N] :]
        out[self.iu[self.N - 1] : self.iu[self.N - 1] + NU] = last_u
        xa_next = np.concatenate([np.asarray(self.f_rk4(xa_n[:NX], last_u)).ravel(), last_u])
        out[self.ix[self.N - 1] : self.ix[self.N - 1] + NA] = xa_n
        out[self.ix[self.N] :] = xa_next
        return out

    def plan(self, w: Vec) -> Vec:
        return np.array([w[i : i + NU] for i in self.iu])


class Controller:
    """One NMPC instance (Eq. 2) with its own warm start; not thread-safe (one session owns one).

    ``solve(x0, u_prev, refs)`` returns a :class:`~edge_service.control.Solution`; ``ok`` is False if the
    solver produced no usable input (the caller then sends a ``failed`` command, never applied).
    """

    def __init__(
        self,
        solver: str = FAST,
        horizon: int = MPC_HORIZON,
        dt: float = MPC_DT_S,
        weights: MpcWeights = DEFAULT_WEIGHTS,
        params: VehicleParams = CRAZYFLIE,
        cold_iterations: int = 20,
    ) -> None:
        if solver not in SOLVERS:
            raise ValueError(f"--solver: unknown solver {solver!r}; choose one of {', '.join(SOLVERS)}")
        if horizon < 2:
            raise ValueError("--horizon: must be >= 2")
        self.solver, self.horizon, self.dt, self.params = solver, horizon, dt, params
        self.cold_iterations = cold_iterations
        self.ocp = _Ocp(horizon, dt, weights, params)
        self._w: Vec | None = None
        self._lam_g: Vec | None = None
        self._lam_x: Vec | None = None
        if solver == "rti":
            self._build_rti()
        else:
            self._build_ipopt()

    # -------------------------------------------------------------------------------------------
    def _build_rti(self) -> None:
        o = self.ocp
        H, grad = ca.hessian(o.cost, o.w)
        g_lin = grad - ca.mtimes(H, o.w)  # cost is quadratic: J = 1/2 w'Hw + g_lin'w + const
        g_lin = ca.substitute(g_lin, o.w, ca.DM.zeros(o.nw))
        A = ca.jacobian(o.g, o.w)
        b = ca.mtimes(A, o.w) - o.g  # linearised gaps: A w = A wbar - g(wbar)
        self._qp_data = ca.Function("qp_data", [o.w, o.par], [H, g_lin, A, b])
        # HPIPM treats every bound as a constraint and replaces infinite ones by ``inf``; its default (1e8)
        # ruins the interior point's conditioning (no convergence in 100 iterations); 1e3 (m, m/s, rad) is
        # far outside any reachable state. "speed_abs" + primal warm start from the shifted solution: about
        # 3 interior-point iterations per sample instead of 10-13.
        opts: dict[str, Any] = {
            "error_on_fail": False,
            "print_problem": False,
            "print_time": False,
            "inf": 1e3,
            "hpipm": {"iter_max": 50, "mode": "speed_abs", "warm_start": 1},
        }
        self._qp = ca.conic("qp", "hpipm", {"h": H.sparsity(), "a": A.sparsity()}, opts)

    def _build_ipopt(self) -> None:
        o = self.ocp
        nlp = {"x": o.w, "p": o.par, "f": o.cost, "g": o.g}
        opts: dict[str, Any] = {
            "ipopt.print_level": 0,
            "print_time": False,
            "ipopt.sb": "yes",
            "error_on_fail": False,
            "ipopt.max_iter": 200,
            "ipopt.tol": 1e-8,
            "ipopt.warm_start_init_point": "yes",
            "ipopt.mu_init": 1e-3,
        }
        self._nlp = ca.nlpsol("nlp", "ipopt", nlp, opts)
        self._ng = o.g.shape[0]

    # -------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the warm start (the next solve is a cold start)."""
        self._w = self._lam_g = self._lam_x = None

    @property
    def warm(self) -> bool:
        return self._w is not None

    def solve(self, x0: ArrayLike, u_prev: ArrayLike, refs: Refs) -> Solution:
        """Solve Eq. 2 from the estimated state ``x0`` with the last command sent ``u_prev``.

        The first call (or the first after :meth:`reset` or a failure) is a cold start; later calls warm
        start from the shifted previous solution. A solve never reads a clock: its caller times it.
        """
        xa0 = np.concatenate([np.asarray(x0, float).ravel(), np.asarray(u_prev, float).ravel()])
        par = np.concatenate([np.asarray(refs.x_d, float).ravel(), np.asarray(refs.u_d, float).ravel()])
        cold = self._w is None
        w = self.ocp.initial_guess(xa0, refs) if self._w is None else self.ocp.shift(self._w)
        w[:NA] = xa0
        lbw, ubw = self.ocp.bounds(xa0)
        w_out: Vec | None
        try:
            if self.solver == "rti":
                w_out, ok, iters = self._rti(w, par, lbw, ubw, self.cold_iterations if cold else 1)
            else:
                w_out, ok, iters = self._ipopt(w, par, lbw, ubw, cold)
        except Exception:  # a solver crash must not take the service down
            w_out, ok, iters = None, False, 0
        if not ok or w_out is None or not np.all(np.isfinite(w_out)):
            self.reset()
            return hover_solution(self.params, self.horizon)
        self._w = w_out
        plan = np.clip(self.ocp.plan(w_out), self.params.u_min, self.params.u_max)
        return Solution(plan[0].copy(), plan, ok=True, iterations=iters)

    def _rti(self, w: Vec, par: Vec, lbw: Vec, ubw: Vec, iterations: int) -> tuple[Vec, bool, int]:
        ok = True
        for i in range(iterations):
            H, g, A, b = self._qp_data(w, par)
            sol = self._qp(h=H, g=g, a=A, lba=b, uba=b, lbx=lbw, ubx=ubw, x0=w)
            ok = bool(self._qp.stats().get("success", False))
            w_new = np.asarray(sol["x"]).ravel()
            if not ok:
                return w_new, False, i + 1
            step = float(np.max(np.abs(w_new - w)))
            w = w_new
            if iterations > 1 and step < 1e-7:
                return w, True, i + 1
        return w, ok, iterations

    def _ipopt(self, w: Vec, par: Vec, lbw: Vec, ubw: Vec, cold: bool) -> tuple[Vec, bool, int]:
        args: dict[str, Any] = {"x0": w, "p": par, "lbx": lbw, "ubx": ubw, "lbg": 0.0, "ubg": 0.0}
        if not cold and self._lam_g is not None:
            args.update(lam_g0=self._lam_g, lam_x0=self._lam_x)
        sol = self._nlp(**args)
        st = self._nlp.stats()
        ok = bool(st.get("success", False))
        self._lam_g = np.asarray(sol["lam_g"]).ravel()
        self._lam_x = np.asarray(sol["lam_x"]).ravel()
        return np.asarray(sol["x"]).ravel(), ok, int(st.get("iter_count", 0))


__all__ = [
    "CASADI_OPS",
    "FAST",
    "REFERENCE",
    "SOLVERS",
    "Controller",
    "Refs",
    "Solution",
    "feedforward_input",
    "feedforward_inputs",
    "horizon_refs",
]
