"""The NMPC of Eq. 2 on the model of Eq. 1 (CasADi), with two solver paths selectable by name.

Both paths solve the same optimal control problem, by multiple shooting with one RK4 step per interval
(dt = ``MPC_DT_S``, N = ``MPC_HORIZON`` by default)::

    min  sum_{j=1..N} |x_d,j - x_j|^2_Qx + |u_d,j - u_{j-1}|^2_Qu + |u_{j-1} - u_{j-2}|^2_Qdu     (Eq. 2)
    s.t. x_{j} = RK4(x_{j-1}, u_{j-1}, d, dt)   (Eq. 1),   u_min <= u <= u_max,   x_0 = x_hat

where u_{-1} is the last command sent and d the disturbance estimate (offset-free tracking,
:mod:`edge_service.observer`), a parameter held constant through the horizon. The input-rate term couples
neighbouring stages; carrying the previous input in the state, x_aug = [x; u_prev], restores the pure stage
structure that HPIPM exploits.

Solver names (``SOLVERS``):

* ``"rti"`` (the real-time path, default): SQP real-time iteration. One Gauss-Newton SQP step per sample
  (the cost is linear least squares, so its Hessian is exact and constant; the dynamics are linearised at the
  shifted previous solution), the QP solved by HPIPM (a Riccati-based interior point method for OCP-structured
  QPs that ships with CasADi). A cold start iterates the same step to convergence. The whole step is compiled C
  (:mod:`edge_service.codegen`: CasADi-generated QP data, HPIPM called directly with its workspace kept across
  solves, warm-started from the shifted previous solution and its duals); where it cannot be compiled (no C
  compiler and nothing cached) it falls back to the ``"rti-sx"`` path and says so (``backend`` = ``"sx"``).
* ``"rti-sx"`` (the baseline): the same iteration with the QP data evaluated by CasADi's SX virtual machine and
  the QP solved through CasADi's ``conic`` interface: the path before the compiled one, kept as the baseline of
  every speed figure.
* ``"rti-primal"``: the compiled step with a primal-only warm start (the QP path ``bench mpc`` measures beside
  the default).
* ``"ipopt"`` (the reference path): the full NLP solved to convergence by ipopt, warm-started from the
  shifted previous solution.

This module imports CasADi; only the edge service imports it (lazily, from ``serve`` and ``bench``).
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import casadi as ca
import numpy as np

from edge_service import codegen
from edge_service.control import (
    BASELINE,
    FAST,
    PRIMAL,
    REFERENCE,
    RTI_SOLVERS,
    SOLVERS,
    Refs,
    Solution,
    feedforward_input,
    feedforward_inputs,
    horizon_refs,
    hover_solution,
)
from uavedge.arrays import ArrayLike, Vec
from uavedge.model import rk4_step, saturate
from uavedge.params import (
    CRAZYFLIE,
    DEFAULT_WEIGHTS,
    KEEPOUT_MARGIN_M,
    KEEPOUT_MU,
    KEEPOUT_RHO,
    MPC_DT_S,
    MPC_HORIZON,
    ND,
    NU,
    NX,
    MpcWeights,
    VehicleParams,
)

CASADI_OPS = SimpleNamespace(sin=ca.sin, cos=ca.cos, vertcat=ca.vertcat)
NA = NX + NU  # augmented state x_aug = [x; u_prev]
COMPILED, SX = "compiled", "sx"  # CompiledNmpc.backend: the compiled C step, or CasADi's SX virtual machine
QP_TOL = 1e-5  # HPIPM's residual tolerances on both RTI paths (see CompiledNmpc._build_rti)
QP_ITER_MAX = 50
log = logging.getLogger("uavedge.edge")
_FALLBACK_LOGGED: set[str] = set()


class _Ocp:
    """The symbolic OCP shared by both paths: variable layout, bounds, the Eq. 2 cost and the keep-out zones.

    With ``zones`` = 1, each stage's input carries one slack s_k >= 0 and the stage keeps out of its zone i_k (the
    nearest to its reference, :func:`edge_service.control.nearest_zones`) with the soft constraint

        |p_{k,xy} - c_{i_k}| - (r_{i_k} + margin) + s_k >= 0        (vertical cylinders)

    (on x_k, k < N: each stage's constraints may only touch its own variables) with the exact penalty ``rho`` s_k
    (+ a small quadratic ``mu`` s_k^2 for the QP's conditioning) in the cost:
    with rho above the constraint's multipliers the solution is the hard-constrained one whenever that exists,
    and the problem stays feasible when it does not (the UAV starts inside a zone, a gust pushes it in). The
    zones' centres and radii are parameters, so one build serves every mission with zones.

    The disturbance d (:data:`~uavedge.params.ND` numbers, the last parameters) enters Eq. 1 in every stage's
    dynamics (:func:`uavedge.model.rk4_step`'s ``d``), held constant through the horizon. The warm-start guesses
    (:meth:`initial_guess`, :meth:`shift`) extrapolate with the nominal model (``f_rk4``, d = 0): a guess only,
    which the dynamics' gaps correct.
    """

    def __init__(self, horizon: int, dt: float, weights: MpcWeights, p: VehicleParams, zones: int = 0) -> None:
        self.N, self.dt, self.p, self.nz = horizon, dt, p, zones
        N = horizon
        self.ns = 1 if zones else 0  # slacks per stage
        self.nu = NU + self.ns
        stride = NA + self.nu
        self.nw = N * stride + NA
        # w = [xa_0, u_0, xa_1, u_1, ..., xa_N]  (HPIPM's ordering); u_k = [T, phi_ref, theta_ref, (slack)]
        self.ix = [k * stride for k in range(N + 1)]
        self.iu = [k * stride + NA for k in range(N)]
        self._plan_idx = np.array(self.iu)[:, None] + np.arange(NU)[None, :]  # w[...] -> u_0..u_{N-1} (N x NU)
        w = ca.SX.sym("w", self.nw)
        # [x_d (N x 8) row-major, u_d (N x 3) row-major, each stage's zone (N x 3: cx, cy, r) row-major, d (ND)]
        nzpar = 3 * N if zones else 0
        self.npar = N * (NX + NU) + nzpar + ND
        par = ca.SX.sym("p", self.npar)
        x_d = ca.reshape(par[: N * NX], NX, N)
        u_d = ca.reshape(par[N * NX : N * (NX + NU)], NU, N)
        zpar = ca.reshape(par[N * (NX + NU) : N * (NX + NU) + nzpar], 3, N) if zones else ca.SX(3, 0)
        dpar = par[self.npar - ND :]
        qx, qu, qdu = (ca.DM(weights.q_x), ca.DM(weights.q_u), ca.DM(weights.q_du))
        xs = ca.SX.sym("x", NX)
        us = ca.SX.sym("u", NU)
        self.f_rk4 = ca.Function("f_rk4", [xs, us], [rk4_step(xs, us, dt, p, CASADI_OPS)])
        ds = ca.SX.sym("d", ND)
        f_rk4_d = ca.Function("f_rk4_d", [xs, us, ds], [rk4_step(xs, us, dt, p, CASADI_OPS, d=ds)])
        cost = 0
        rows, is_gap = [], []  # per stage: the gap rows, then the keep-out rows on (x_k, u_k) (HPIPM's order)
        for k in range(N):
            xa, uk, xa_next = self._xa(w, k), self._u(w, k), self._xa(w, k + 1)
            u = uk[:NU]
            x, u_prev = xa[:NX], xa[NX:]
            du = u - u_prev
            eu = u - u_d[:, k]
            ex = xa_next[:NX] - x_d[:, k]
            cost += ca.dot(qx * ex, ex) + ca.dot(qu * eu, eu) + ca.dot(qdu * du, du)
            # gap_k (HPIPM's [A_k B_k -I] row): f(x_k, u_k) - x_{k+1}
            rows.append(ca.vertcat(f_rk4_d(x, u, dpar), u) - xa_next)
            is_gap += [True] * NA
            if zones:  # on x_k (x_0 is the estimate, fixed: its slack absorbs it), with the slack of u_k
                slack = uk[NU]
                cost += KEEPOUT_RHO * slack + KEEPOUT_MU * slack * slack
                d = ca.sqrt((x[0] - zpar[0, k]) ** 2 + (x[1] - zpar[1, k]) ** 2 + 1e-6)
                rows.append(d - (zpar[2, k] + KEEPOUT_MARGIN_M) + slack)
                is_gap.append(False)
        self.w, self.par, self.cost = w, par, cost
        self.g = ca.vertcat(*rows)
        self.is_gap = np.array(is_gap)
        self.lbg = np.zeros(self.g.shape[0])
        self.ubg = np.where(self.is_gap, 0.0, np.inf)
        lbu, ubu = np.array(p.u_min), np.array(p.u_max)
        self.lbw = np.full(self.nw, -np.inf)
        self.ubw = np.full(self.nw, np.inf)
        for k in range(N):
            self.lbw[self.iu[k] : self.iu[k] + NU] = lbu
            self.ubw[self.iu[k] : self.iu[k] + NU] = ubu
            if self.ns:
                self.lbw[self.iu[k] + NU] = 0.0  # the slack; no upper bound

    def _xa(self, w: Any, k: int) -> Any:
        return w[self.ix[k] : self.ix[k] + NA]

    def _u(self, w: Any, k: int) -> Any:
        return w[self.iu[k] : self.iu[k] + self.nu]

    def params(self, refs: Refs) -> Vec:
        if bool(self.nz) != (refs.zones is not None):
            raise ValueError(
                f"this controller was built for {self.nz} keep-out constraint(s) per stage, the references have "
                f"{'none' if refs.zones is None else 'zones'}"
            )
        parts = [np.asarray(refs.x_d, float).ravel(), np.asarray(refs.u_d, float).ravel()]
        if refs.zones is not None:
            parts.append(np.asarray(refs.zones, float).reshape(self.N, 3).ravel())
        parts.append(np.zeros(ND) if refs.d is None else np.asarray(refs.d, float).reshape(ND))
        return np.concatenate(parts)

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
        s = NA + self.nu
        out = np.empty_like(w)
        out[:-s] = w[s:]
        last = w[self.iu[self.N - 1] : self.iu[self.N - 1] + self.nu]
        xa_n = w[self.ix[self.N] :]
        out[self.iu[self.N - 1] : self.iu[self.N - 1] + self.nu] = last
        xa_next = np.concatenate([np.asarray(self.f_rk4(xa_n[:NX], last[:NU])).ravel(), last[:NU]])
        out[self.ix[self.N - 1] : self.ix[self.N - 1] + NA] = xa_n
        out[self.ix[self.N] :] = xa_next
        return out

    def plan(self, w: Vec) -> Vec:
        out: Vec = w[self._plan_idx]
        return out

    def slacks(self, w: Vec) -> Vec:
        return np.array([w[i + NU] for i in self.iu]) if self.ns else np.zeros(0)


class CompiledNmpc:
    """The compiled part of the NMPC (Eq. 2): the OCP and its CasADi functions (the compiled step for ``rti`` and
    ``rti-primal``, the QP data and HPIPM's conic for ``rti-sx``, the ipopt NLP for ``ipopt``), built once and shared
    by every session's :class:`Nmpc`, which keeps only its own warm start. Building one takes ~60-100 ms
    (measured, N = 40; the compiled step ~0.5 s when cached, a few seconds more the first time, when it compiles);
    a session then costs no build at all. ``backend`` says what runs: ``"compiled"`` or ``"sx"`` (and
    ``fallback_reason`` why a compiled solver runs on the SX path: no compiler, a failed compile).

    Not safe to call from two threads at once on the SX path: concurrent calls of one HPIPM conic or of one ipopt
    nlpsol crash the process (measured with CasADi 3.8.2: a segmentation fault or glibc's "malloc(): unaligned
    tcache chunk" within 100 concurrent solves, in every run), although CasADi checks out separate memory per call.
    So the controllers sharing one are given one ``guard`` (a lock, from the caller: this module never touches a
    thread), held around each solve. The compiled step is reentrant (each controller holds its own CasADi memory,
    so its own HPIPM workspace; the C code's only shared state, its pool of workspaces, is behind a mutex; tested
    with two controllers in two threads and no lock), but the guard is kept for every backend: threads add no
    throughput here (see :mod:`edge_service.server`). Building is not thread-safe (the caller serialises builds).
    """

    def __init__(
        self,
        solver: str = FAST,
        horizon: int = MPC_HORIZON,
        dt: float = MPC_DT_S,
        weights: MpcWeights = DEFAULT_WEIGHTS,
        params: VehicleParams = CRAZYFLIE,
        zones: int = 0,
        cache: Path | None = None,
    ) -> None:
        if solver not in SOLVERS:
            raise ValueError(f"--solver: unknown solver {solver!r}; choose one of {', '.join(SOLVERS)}")
        if horizon < 2:
            raise ValueError("--horizon: must be >= 2")
        self.solver, self.horizon, self.dt, self.params = solver, horizon, dt, params
        self.zones = zones
        self.ocp = _Ocp(horizon, dt, weights, params, zones)
        self.backend = SX
        self.fallback_reason: str | None = None  # why a compiled solver runs on the SX path
        self.step: Any = None  # the compiled step (casadi.external), for backend == COMPILED
        self.hpipm: str | None = None  # the compiled step's HPIPM/BLASFEO: "casadi" or a CPU target (hpipm.py)
        self.dual_warm = solver == FAST  # the compiled step also warm-starts HPIPM's duals
        if solver in (FAST, PRIMAL):
            try:
                self.built: codegen.Built | None = codegen.build_rti(self.ocp, cache)
                self.step = self.built.function
                self.backend = COMPILED
                self.hpipm = self.built.hpipm
                why = self.built.hpipm_why
                if why is not None and why not in _FALLBACK_LOGGED:  # one line per process and reason
                    _FALLBACK_LOGGED.add(why)
                    log.warning("mpc: the compiled step links casadi's HPIPM/BLASFEO, not the imported ones: %s", why)
            except codegen.Unavailable as exc:
                self.built = None
                self.fallback_reason = str(exc)
                if self.fallback_reason not in _FALLBACK_LOGGED:  # one line per process and reason
                    _FALLBACK_LOGGED.add(self.fallback_reason)
                    log.warning(
                        "mpc backend sx: the compiled RTI step is not available (%s); solving on CasADi's SX "
                        "virtual machine instead (slower)",
                        exc,
                    )
        if solver not in RTI_SOLVERS:
            self._build_ipopt()
        elif self.backend == SX:
            self._build_rti()

    def controller(self, guard: AbstractContextManager[Any] | None = None, cold_iterations: int = 20) -> Nmpc:
        """A session's controller on this build: its own warm start, no build."""
        return Nmpc(compiled=self, guard=guard, cold_iterations=cold_iterations)

    # -------------------------------------------------------------------------------------------
    def _build_rti(self) -> None:
        o = self.ocp
        H, grad = ca.hessian(o.cost, o.w)
        g_lin = grad - ca.mtimes(H, o.w)  # cost is quadratic: J = 1/2 w'Hw + g_lin'w + const
        g_lin = ca.substitute(g_lin, o.w, ca.DM.zeros(o.nw))
        A = ca.jacobian(o.g, o.w)
        b = ca.mtimes(A, o.w) - o.g  # linearised gaps: A w = A wbar - g(wbar)
        self.qp_data = ca.Function("qp_data", [o.w, o.par], [H, g_lin, A, b])
        self.is_gap = o.is_gap
        # HPIPM treats every bound as a constraint and replaces infinite ones by ``inf``; its default (1e8)
        # ruins the interior point's conditioning (no convergence in 100 iterations); 1e3 (m, m/s, rad) is
        # far outside any reachable state. "speed_abs" + primal warm start from the shifted solution: about
        # 3 interior-point iterations per sample instead of 10-13.
        opts: dict[str, Any] = {
            "error_on_fail": False,
            "print_problem": False,
            "print_time": False,
            "inf": 1e3,
            # residual tolerances 1e-5 (the default's 1e-8 buys nothing a 20 Hz loop can use: the closed-loop
            # tracking is the same to 1 %, measured by bench mpc) save an interior-point iteration or two
            "hpipm": {
                "iter_max": QP_ITER_MAX,
                "mode": "speed_abs",
                "warm_start": 1,
                "res_g_max": QP_TOL,
                "res_b_max": QP_TOL,
                "res_d_max": QP_TOL,
                "res_m_max": QP_TOL,
            },
        }
        self.qp = ca.conic("qp", "hpipm", {"h": H.sparsity(), "a": A.sparsity()}, opts)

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
        self.nlp = ca.nlpsol("nlp", "ipopt", nlp, opts)


class Nmpc:
    """One session's NMPC (Eq. 2): its own warm start over a :class:`CompiledNmpc` (its own build, unless
    ``compiled`` is given; then it shares that one, and ``guard`` is held around each solve). Never solved by
    two threads at once (one session owns one).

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
        zones: int = 0,
        *,
        compiled: CompiledNmpc | None = None,
        guard: AbstractContextManager[Any] | None = None,
    ) -> None:
        c = compiled or CompiledNmpc(solver, horizon, dt, weights, params, zones)
        self.compiled = c
        self.solver, self.horizon, self.dt, self.params, self.zones = c.solver, c.horizon, c.dt, c.params, c.zones
        self.ocp = c.ocp
        self.cold_iterations = cold_iterations
        self._guard: AbstractContextManager[Any] = guard if guard is not None else nullcontext()
        self._w: Vec | None = None
        self._lam_g: Vec | None = None
        self._lam_x: Vec | None = None
        self._dual: Vec | None = None  # the compiled step's HPIPM duals, for its next warm start
        self._call: _CompiledCall | None = None
        self.backend = c.backend
        # With a clock (the caller's, e.g. a benchmark's time.perf_counter), each solve records where its time went:
        # ``last_split`` = (QP data ms, QP solve ms), summed over its SQP iterations. Without one nothing is timed.
        self.profile_clock: Callable[[], float] | None = None
        self.last_split: tuple[float, float] | None = None

    # -------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the warm start (the next solve is a cold start)."""
        self._w = self._lam_g = self._lam_x = self._dual = None

    @property
    def warm(self) -> bool:
        return self._w is not None

    @property
    def short_solves(self) -> bool:
        """Whether a steady solve is short and bounded: the compiled RTI step (one SQP iteration, a capped QP, a
        few tenths of a millisecond), which the edge's shell runs on its event loop (``edge serve --solves``)."""
        return self.backend == COMPILED and self.solver in RTI_SOLVERS

    def solve(self, x0: ArrayLike, u_prev: ArrayLike, refs: Refs) -> Solution:
        """Solve Eq. 2 from the estimated state ``x0`` with the last command sent ``u_prev``.

        The first call (or the first after :meth:`reset` or a failure) is a cold start; later calls warm
        start from the shifted previous solution. A solve never reads a clock: its caller times it.
        """
        with self._guard:  # the shared build's functions (f_rk4 in the guess too), one caller at a time
            return self._solve(x0, u_prev, refs)

    def _solve(self, x0: ArrayLike, u_prev: ArrayLike, refs: Refs) -> Solution:
        xa0 = np.concatenate([np.asarray(x0, float).ravel(), np.asarray(u_prev, float).ravel()])
        par = self.ocp.params(refs)
        cold = self._w is None
        self.last_split = None
        w_out: Vec | None
        try:
            if self.backend == COMPILED:
                w_out, ok, iters = self._rti_compiled(xa0, par, refs)
            else:
                w = self.ocp.initial_guess(xa0, refs) if self._w is None else self.ocp.shift(self._w)
                w[:NA] = xa0
                lbw, ubw = self.ocp.bounds(xa0)
                if self.solver in RTI_SOLVERS:
                    w_out, ok, iters = self._rti(w, par, lbw, ubw, self.cold_iterations if cold else 1)
                else:
                    w_out, ok, iters = self._ipopt(w, par, lbw, ubw, cold)
        except Exception:  # a solver crash must not take the service down
            w_out, ok, iters = None, False, 0
        if not ok or w_out is None or not np.all(np.isfinite(w_out)):
            self.reset()
            return hover_solution(self.params, self.horizon)
        self._w = w_out
        plan = saturate(self.ocp.plan(w_out), self.params)
        return Solution(plan[0].copy(), plan, ok=True, iterations=iters)

    def _rti(self, w: Vec, par: Vec, lbw: Vec, ubw: Vec, iterations: int) -> tuple[Vec, bool, int]:
        ok = True
        c = self.compiled
        clock = self.profile_clock
        data_ms = qp_ms = 0.0
        for i in range(iterations):
            t0 = clock() if clock else 0.0
            H, g, A, b_dm = c.qp_data(w, par)
            b = np.asarray(b_dm).ravel()
            t1 = clock() if clock else 0.0
            # the dynamics' gaps are equalities; the keep-out rows are J w >= J w_bar - h(w_bar)
            uba = np.where(c.is_gap, b, np.inf)
            sol = c.qp(h=H, g=g, a=A, lba=b, uba=uba, lbx=lbw, ubx=ubw, x0=w)
            if clock:
                t2 = clock()
                data_ms, qp_ms = data_ms + 1e3 * (t1 - t0), qp_ms + 1e3 * (t2 - t1)
                self.last_split = (data_ms, qp_ms)
            ok = bool(c.qp.stats().get("success", False))  # memory 0's: the guard makes it this call's
            w_new = np.asarray(sol["x"]).ravel()
            if not ok:
                return w_new, False, i + 1
            step = float(np.max(np.abs(w_new - w)))
            w = w_new
            if iterations > 1 and step < 1e-7:
                return w, True, i + 1
        return w, ok, iterations

    def _rti_compiled(self, xa0: Vec, par: Vec, refs: Refs) -> tuple[Vec | None, bool, int]:
        """The compiled step (:mod:`edge_service.codegen`): a warm start shifts the previous solution in C and
        (``rti``) starts HPIPM from the previous duals too; a cold start iterates from the initial guess."""
        call = self._call
        if call is None:
            call = self._call = _CompiledCall(self.compiled.step)
        cold = self._w is None
        call.x0[:] = xa0
        call.par[:] = par
        dual_warm = self.compiled.dual_warm
        if cold:
            call.w[:] = self.ocp.initial_guess(xa0, refs)
            iterations, shift, mode = self.cold_iterations, 0.0, 0.0
        else:
            assert self._w is not None
            call.w[:] = self._w
            iterations, shift = 1, 1.0
            mode = 2.0 if dual_warm and self._dual is not None else 0.0
            if mode:
                assert self._dual is not None
                call.dual_in[:] = self._dual
        profile = 1.0 if self.profile_clock else 0.0
        data_ms = qp_ms = 0.0
        done = 0
        for i in range(iterations):
            call.cfg[:] = (QP_TOL, QP_ITER_MAX, profile, mode, shift)
            if call() != 0:
                return None, False, i + 1
            done = i + 1
            if profile:
                data_ms, qp_ms = data_ms + call.info[3], qp_ms + call.info[4]
                self.last_split = (data_ms, qp_ms)
            if call.info[0] != 0:  # HPIPM's status: 0 is success (as the sx path's conic reports it)
                return None, False, done
            if iterations > 1:  # a cold start: iterate from this solution (x_0 is the estimate in both)
                step = float(np.max(np.abs(call.w_out - call.w)))
                call.w[:] = call.w_out
                shift = 0.0
                if dual_warm:
                    call.dual_in[:] = call.dual_out
                    mode = 1.0  # the same problem, linearised anew: its duals as they are
                if step < 1e-7:
                    break
        self._dual = call.dual_out.copy() if dual_warm else None
        return call.w_out.copy(), True, done

    def _ipopt(self, w: Vec, par: Vec, lbw: Vec, ubw: Vec, cold: bool) -> tuple[Vec, bool, int]:
        args: dict[str, Any] = {"x0": w, "p": par, "lbx": lbw, "ubx": ubw, "lbg": self.ocp.lbg, "ubg": self.ocp.ubg}
        if not cold and self._lam_g is not None:
            args.update(lam_g0=self._lam_g, lam_x0=self._lam_x)
        nlp = self.compiled.nlp
        sol = nlp(**args)
        st = nlp.stats()  # memory 0's: the guard makes it this call's
        ok = bool(st.get("success", False))
        self._lam_g = np.asarray(sol["lam_g"]).ravel()
        self._lam_x = np.asarray(sol["lam_x"]).ravel()
        return np.asarray(sol["x"]).ravel(), ok, int(st.get("iter_count", 0))


class _CompiledCall:
    """One controller's handle on the compiled step: its own CasADi memory (so its own HPIPM workspace; calls on
    two handles are independent) and the arrays the step reads and writes, bound once through CasADi's
    ``FunctionBuffer`` (a call converts nothing: about 4 us of overhead instead of about 300 us)."""

    def __init__(self, step: Any) -> None:
        def vec(i: int, out: bool = False) -> Vec:
            sp = step.sparsity_out(i) if out else step.sparsity_in(i)
            return np.zeros(sp.numel())

        self.w, self.x0, self.par, self.cfg, self.dual_in = (vec(i) for i in range(5))
        self.w_out, self.info, self.dual_out = (vec(i, out=True) for i in range(3))
        self._buf, self._trigger = step.buffer()
        for i, a in enumerate((self.w, self.x0, self.par, self.cfg, self.dual_in)):
            self._buf.set_arg(i, a.data)
        for i, a in enumerate((self.w_out, self.info, self.dual_out)):
            self._buf.set_res(i, a.data)

    def __call__(self) -> int:
        self._trigger()
        return int(self._buf.ret())


__all__ = [
    "BASELINE",
    "CASADI_OPS",
    "COMPILED",
    "FAST",
    "PRIMAL",
    "REFERENCE",
    "SOLVERS",
    "SX",
    "CompiledNmpc",
    "Nmpc",
    "Refs",
    "Solution",
    "feedforward_input",
    "feedforward_inputs",
    "horizon_refs",
]
