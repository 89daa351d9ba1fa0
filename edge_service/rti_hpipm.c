/* One RTI step of the edge NMPC (Eq. 2) in C: the QP data by CasADi-generated code, the QP by HPIPM's OCP QP
 * interior point solver with its workspace kept across solves (edge_service/codegen.py builds this file).
 *
 * Compiled with two generated files: the CasADi-generated source of UAVEDGE_STAGE (one stage's linearisation:
 * (xa_k, u_k, p_k) -> A_k, B_k, b_k, C_k, D_k, lg_k, the blocks of x_{k+1} = A_k x_k + B_k u_k + b_k and of
 * C_k x_k + D_k u_k >= lg_k) and UAVEDGE_GRAD (par -> q, r: the cost's linear terms), and layout.h (force-included)
 * with the dimensions (UAVEDGE_N horizon, UAVEDGE_NX augmented state, UAVEDGE_NU inputs with a slack, UAVEDGE_NG
 * inequalities per stage k < N, UAVEDGE_NW, UAVEDGE_NPAR, UAVEDGE_NP stage parameters), the constant Hessian
 * blocks Q, S, R, the input bounds lbu, ubu, and stage_par[k][j]: which entries of par are stage k's p_k.
 * An infinite input bound (a slack's upper one) is masked out, not clipped to a large number.
 *
 * It exports a CasADi external function `uavedge_rti` (the C API of casadi.external):
 *   inputs  w (NW: the linearisation point; with the shift flag, the previous solution, shifted here), x0 (NX: the
 *           estimate, stage 0 of the linearisation point), par (NPAR), cfg (5: tolerance, iter_max, profile flag,
 *           dual mode: 0 primal warm start only, 1 the duals given, 2 the duals given shifted by one stage, shift
 *           flag), dual (ND: a previous solve's duals)
 *   outputs w_new (NW), info (6: HPIPM status, iterations, max residual, QP data ms, QP solve ms, 1 if the warm
 *           start from the duals failed and the QP was solved again from the primal alone; the two times only with
 *           the profile flag, else 0: no clock is read), dual (ND: this solve's)
 * Each CasADi memory (checkout) owns one HPIPM workspace, so calls on different memories are independent;
 * the edge still serialises calls per build (edge_service.mpc.CompiledNmpc).
 */
#include <math.h>
#include <pthread.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include <blasfeo_d_aux.h>
#include <hpipm_d_ocp_qp.h>
#include <hpipm_d_ocp_qp_dim.h>
#include <hpipm_d_ocp_qp_ipm.h>
#include <hpipm_d_ocp_qp_sol.h>

#ifndef casadi_int
#define casadi_int long long int
#endif
#ifndef casadi_real
#define casadi_real double
#endif

#define N_ UAVEDGE_N
#define NX_ UAVEDGE_NX
#define NU_ UAVEDGE_NU
#define NG_ UAVEDGE_NG
#define NW_ UAVEDGE_NW
#define NP_ UAVEDGE_NP
#ifndef UAVEDGE_DUAL_ITER_MAX
#define UAVEDGE_DUAL_ITER_MAX 10 /* a warm start from the duals that needs more is started again without them */
#endif

int UAVEDGE_STAGE(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);
int UAVEDGE_STAGE_WORK(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w);
int UAVEDGE_GRAD(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem);
int UAVEDGE_GRAD_WORK(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w);

/* the outputs of UAVEDGE_STAGE, then UAVEDGE_GRAD's, in order (codegen.STAGE_OUT, codegen.GRAD_OUT) */
enum { O_A, O_B, O_b, O_C, O_D, O_lg, O_q, O_r, N_OUT };
static const int out_size[N_OUT] = {NX_ * NX_ * N_, NX_ * NU_ * N_, NX_ * N_, NG_ * NX_ * N_,
                                    NG_ * NU_ * N_, NG_ * N_,       NX_ * (N_ + 1), NU_ * N_};
static const int out_stage[6] = {NX_ * NX_, NX_ * NU_, NX_, NG_ * NX_, NG_ * NU_, NG_};

typedef struct {
  struct d_ocp_qp_dim dim;
  struct d_ocp_qp qp;
  struct d_ocp_qp_sol sol;
  struct d_ocp_qp_ipm_arg arg;
  struct d_ocp_qp_ipm_ws ws;
  void *m_dim, *m_qp, *m_sol, *m_arg, *m_ws;
  double* out[N_OUT];
  const casadi_real** b_arg;
  casadi_real** b_res;
  casadi_int* b_iw;
  casadi_real* b_w;
  double tol;
  int iter_max;
  int idxbx0[NX_], idxbu[NU_];
  double guess[NW_];
} rti_mem;

static rti_mem** pool = 0;
static int pool_n = 0, pool_cap = 0;
static char* pool_busy = 0;
static pthread_mutex_t pool_lock = PTHREAD_MUTEX_INITIALIZER;

static void* xcalloc(size_t n) {
  void* p = calloc(1, n ? n : 1);
  return p;
}

static void bound_set(int k, const double* v, int upper, rti_mem* m);

static rti_mem* mem_new(void) {
  rti_mem* m = (rti_mem*)xcalloc(sizeof(rti_mem));
  int nx[N_ + 1], nu[N_ + 1], nbx[N_ + 1], nbu[N_ + 1], ng[N_ + 1], k, i;
  casadi_int sz_arg = 0, sz_res = 0, sz_iw = 0, sz_w = 0;
  if (!m) return 0;
  for (k = 0; k <= N_; ++k) {
    nx[k] = NX_;
    nu[k] = k < N_ ? NU_ : 0;
    nbx[k] = k == 0 ? NX_ : 0; /* x_0 is the estimate: lb = ub */
    nbu[k] = k < N_ ? NU_ : 0;
    ng[k] = k < N_ ? NG_ : 0;
  }
  m->m_dim = xcalloc(d_ocp_qp_dim_memsize(N_));
  d_ocp_qp_dim_create(N_, &m->dim, m->m_dim);
  for (k = 0; k <= N_; ++k) { /* field by field: the same calls in HPIPM's releases before and after ns was split */
    d_ocp_qp_dim_set_nx(k, nx[k], &m->dim); /* (casadi's, and one imported for the CPU: edge_service/hpipm.py) */
    d_ocp_qp_dim_set_nu(k, nu[k], &m->dim);
    d_ocp_qp_dim_set_nbx(k, nbx[k], &m->dim);
    d_ocp_qp_dim_set_nbu(k, nbu[k], &m->dim);
    d_ocp_qp_dim_set_ng(k, ng[k], &m->dim);
  }
  d_ocp_qp_dim_set_nbxe(0, NX_, &m->dim); /* x_0 = the estimate: an equality, not two inequalities */
  m->m_qp = xcalloc(d_ocp_qp_memsize(&m->dim));
  d_ocp_qp_create(&m->dim, &m->qp, m->m_qp);
  m->m_sol = xcalloc(d_ocp_qp_sol_memsize(&m->dim));
  d_ocp_qp_sol_create(&m->dim, &m->sol, m->m_sol);
  m->m_arg = xcalloc(d_ocp_qp_ipm_arg_memsize(&m->dim));
  d_ocp_qp_ipm_arg_create(&m->dim, &m->arg, m->m_arg);
  d_ocp_qp_ipm_arg_set_default(SPEED_ABS, &m->arg);
  {
    int warm = 1;
    d_ocp_qp_ipm_arg_set_warm_start(&warm, &m->arg);
  }
  m->tol = -1.0;
  m->iter_max = -1;
  m->m_ws = xcalloc(d_ocp_qp_ipm_ws_memsize(&m->dim, &m->arg));
  d_ocp_qp_ipm_ws_create(&m->dim, &m->arg, &m->ws, m->m_ws);
  for (i = 0; i < NX_; ++i) m->idxbx0[i] = i;
  for (i = 0; i < NU_; ++i) m->idxbu[i] = i;
  d_ocp_qp_set_idxbx(0, m->idxbx0, &m->qp);
  d_ocp_qp_set_idxbxe(0, m->idxbx0, &m->qp);
  for (k = 0; k <= N_; ++k) { /* what does not change from one solve to the next: set once */
    d_ocp_qp_set_Q(k, (double*)hess_Q[k], &m->qp);
    if (k == N_) break;
    d_ocp_qp_set_idxbu(k, m->idxbu, &m->qp);
    d_ocp_qp_set_S(k, (double*)hess_S[k], &m->qp);
    d_ocp_qp_set_R(k, (double*)hess_R[k], &m->qp);
    bound_set(k, bound_lbu[k], 0, m);
    bound_set(k, bound_ubu[k], 1, m);
#if NG_ > 0
    {
      double ug[NG_], gmask[NG_];
      for (i = 0; i < NG_; ++i) {
        ug[i] = 0.0;
        gmask[i] = 0.0; /* h(x) >= lg only */
      }
      d_ocp_qp_set_ug(k, ug, &m->qp);
      d_ocp_qp_set_ug_mask(k, gmask, &m->qp);
    }
#endif
  }
  for (i = 0; i < N_OUT; ++i) m->out[i] = (double*)xcalloc(sizeof(double) * out_size[i]);
  {
    casadi_int a2 = 0, r2 = 0, iw2 = 0, w2 = 0;
    UAVEDGE_STAGE_WORK(&sz_arg, &sz_res, &sz_iw, &sz_w);
    UAVEDGE_GRAD_WORK(&a2, &r2, &iw2, &w2);
    if (a2 > sz_arg) sz_arg = a2;
    if (r2 > sz_res) sz_res = r2;
    if (iw2 > sz_iw) sz_iw = iw2;
    if (w2 > sz_w) sz_w = w2;
  }
  m->b_arg = (const casadi_real**)xcalloc(sizeof(casadi_real*) * (sz_arg > 3 ? sz_arg : 3));
  m->b_res = (casadi_real**)xcalloc(sizeof(casadi_real*) * (sz_res > 6 ? sz_res : 6));
  m->b_iw = (casadi_int*)xcalloc(sizeof(casadi_int) * sz_iw);
  m->b_w = (casadi_real*)xcalloc(sizeof(casadi_real) * sz_w);
  return m;
}

static void mem_free(rti_mem* m) {
  int i;
  if (!m) return;
  for (i = 0; i < N_OUT; ++i) free(m->out[i]);
  free(m->b_arg);
  free(m->b_res);
  free(m->b_iw);
  free(m->b_w);
  free(m->m_ws);
  free(m->m_arg);
  free(m->m_sol);
  free(m->m_qp);
  free(m->m_dim);
  free(m);
}

static double now_ms(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return 1e3 * (double)t.tv_sec + 1e-6 * (double)t.tv_nsec;
}

static int dual_iter_max = UAVEDGE_DUAL_ITER_MAX;

/* The duals a controller carries from one solve to the next (HPIPM's lam and t of every inequality, stage by
 * stage: [lb (nbu, then nbx), lg, ub, ug] each), so a warm start begins near the previous solution's central path. */
#define NI(k) (2 * (((k) < N_ ? NU_ + NG_ : 0) + ((k) == 0 ? NX_ : 0)))
#define ND_ (2 * (NI(0) + (N_ - 1) * NI(1)))

static void dual_get(rti_mem* m, double* d) {
  int k, off = 0;
  for (k = 0; k <= N_; ++k) {
    int n = NI(k);
    if (!n) continue;
    blasfeo_unpack_dvec(n, &m->sol.lam[k], 0, d + off, 1);
    blasfeo_unpack_dvec(n, &m->sol.t[k], 0, d + off + n, 1);
    off += 2 * n;
  }
}

/* stage k's inequalities from stage k + 1's (the last stage repeats itself): the duals of the shifted plan;
 * stage 0's bounds on x_0 keep their own */
static void dual_set(rti_mem* m, const double* d, int shift) {
  int k, j, off = 0, n1 = NI(1), half0 = NI(0) / 2, half1 = NI(1) / 2;
  double v[2 * NI(0)];
  for (k = 0; k < N_; ++k) {
    int n = NI(k);
    memcpy(v, d + off, sizeof(double) * 2 * n);
    if (shift && k + 1 < N_) {
      const double* s = d + off + 2 * n; /* stage k + 1 */
      for (j = 0; j < 2; ++j) {          /* lam, then t */
        const double* sj = s + j * n1;
        double* vj = v + j * n;
        if (k == 0) { /* [lbu, lbx, lg, ubu, ubx, ug]: the u and g parts from stage 1's [lbu, lg, ubu, ug] */
          memcpy(vj, sj, sizeof(double) * NU_);
          memcpy(vj + NU_ + NX_, sj + NU_, sizeof(double) * NG_);
          memcpy(vj + half0, sj + half1, sizeof(double) * NU_);
          memcpy(vj + half0 + NU_ + NX_, sj + half1 + NU_, sizeof(double) * NG_);
        } else {
          memcpy(vj, sj, sizeof(double) * n1);
        }
      }
    }
    blasfeo_pack_dvec(n, v, 1, &m->sol.lam[k], 0);
    blasfeo_pack_dvec(n, v + n, 1, &m->sol.t[k], 0);
    off += 2 * n;
  }
}

/* a stage's input bounds, an infinite one masked out (HPIPM's IPM would otherwise carry it as a far constraint) */
static void bound_set(int k, const double* v, int upper, rti_mem* m) {
  double val[NU_], mask[NU_];
  int i, any = 0;
  for (i = 0; i < NU_; ++i) {
    int inf = isinf(v[i]);
    val[i] = inf ? 0.0 : v[i];
    mask[i] = inf ? 0.0 : 1.0;
    any |= inf;
  }
  if (upper) {
    d_ocp_qp_set_ubu(k, val, &m->qp);
    if (any) d_ocp_qp_set_ubu_mask(k, mask, &m->qp);
  } else {
    d_ocp_qp_set_lbu(k, val, &m->qp);
    if (any) d_ocp_qp_set_lbu_mask(k, mask, &m->qp);
  }
}

/* w = [xa_0, u_0, xa_1, u_1, ..., xa_N] */
#define IX(k) ((k) * (NX_ + NU_))
#define IU(k) ((k) * (NX_ + NU_) + NX_)

/* The warm start of the next sample from the previous solution (the standard MPC shift: drop stage 0, repeat the
 * last input, the last state one step of the model further: f(xa_N, u_{N-1}) = A x + B u + b at that very point,
 * whatever par holds), with the new estimate as x_0. */
static int shift_guess(rti_mem* m, const double* w_prev, const double* x0, const double* par, double* w) {
  const int S = NX_ + NU_;
  double p[NP_ > 0 ? NP_ : 1], A[NX_ * NX_], B[NX_ * NU_], b[NX_], C[NG_ * NX_ + 1], D[NG_ * NU_ + 1], lg[NG_ + 1];
  const double *xn = w_prev + IX(N_), *un = w_prev + IU(N_ - 1);
  int i, j;
  memcpy(w, w_prev + S, sizeof(double) * (NW_ - S));
  memcpy(w + IU(N_ - 1), un, sizeof(double) * NU_);
  memcpy(w + IX(N_ - 1), xn, sizeof(double) * NX_);
  for (i = 0; i < NP_; ++i) p[i] = par[stage_par[N_ - 1][i]];
  m->b_arg[0] = xn;
  m->b_arg[1] = un;
  m->b_arg[2] = p;
  m->b_res[0] = A;
  m->b_res[1] = B;
  m->b_res[2] = b;
  m->b_res[3] = C;
  m->b_res[4] = D;
  m->b_res[5] = lg;
  if (UAVEDGE_STAGE(m->b_arg, m->b_res, m->b_iw, m->b_w, 0)) return 1;
  for (i = 0; i < NX_; ++i) {
    double v = b[i];
    for (j = 0; j < NX_; ++j) v += A[i + j * NX_] * xn[j];
    for (j = 0; j < NU_; ++j) v += B[i + j * NX_] * un[j];
    w[IX(N_) + i] = v;
  }
  memcpy(w, x0, sizeof(double) * NX_);
  return 0;
}

static int rti_step(rti_mem* m, const double* w_in, const double* x0, const double* par, const double* cfg,
                    const double* dual, double* w_new, double* info, double* dual_out) {
  int k, i, status = -1, iters = 0, profile = cfg && cfg[2] != 0.0;
  const double* w = w_in;
  int dual_mode = cfg && dual ? (int)cfg[3] : 0, warm = dual_mode ? 2 : 1, retried = 0;
  double t0 = 0, t1 = 0, t2 = 0, res[4];
  double* o[N_OUT];
  if (cfg) {
    if (cfg[0] > 0 && cfg[0] != m->tol) {
      m->tol = cfg[0];
      d_ocp_qp_ipm_arg_set_tol_stat(&m->tol, &m->arg);
      d_ocp_qp_ipm_arg_set_tol_eq(&m->tol, &m->arg);
      d_ocp_qp_ipm_arg_set_tol_ineq(&m->tol, &m->arg);
      d_ocp_qp_ipm_arg_set_tol_comp(&m->tol, &m->arg);
    }
    if ((int)cfg[1] > 0 && (int)cfg[1] != m->iter_max) {
      m->iter_max = (int)cfg[1];
      d_ocp_qp_ipm_arg_set_iter_max(&m->iter_max, &m->arg);
    }
  }
  if (profile) t0 = now_ms();
  if (cfg && cfg[4] != 0.0) {
    if (shift_guess(m, w_in, x0, par, m->guess)) return 1;
    w = m->guess;
  } else if (x0) {
    memcpy(m->guess, w_in, sizeof(double) * NW_);
    memcpy(m->guess, x0, sizeof(double) * NX_);
    w = m->guess;
  }
  for (k = 0; k < N_; ++k) { /* one stage's linearisation at a time: the generated code is one stage's */
    double p[NP_ > 0 ? NP_ : 1];
    for (i = 0; i < NP_; ++i) p[i] = par[stage_par[k][i]];
    m->b_arg[0] = w + IX(k);
    m->b_arg[1] = w + IU(k);
    m->b_arg[2] = p;
    for (i = 0; i < 6; ++i) m->b_res[i] = m->out[i] + k * out_stage[i];
    if (UAVEDGE_STAGE(m->b_arg, m->b_res, m->b_iw, m->b_w, 0)) return 1;
  }
  m->b_arg[0] = par;
  m->b_res[0] = m->out[O_q];
  m->b_res[1] = m->out[O_r];
  if (UAVEDGE_GRAD(m->b_arg, m->b_res, m->b_iw, m->b_w, 0)) return 1;
  if (profile) t1 = now_ms();
  for (i = 0; i < N_OUT; ++i) o[i] = m->out[i];
  for (k = 0; k <= N_; ++k) {
    if (k < N_) {
      d_ocp_qp_set_A(k, o[O_A] + k * NX_ * NX_, &m->qp);
      d_ocp_qp_set_B(k, o[O_B] + k * NX_ * NU_, &m->qp);
      d_ocp_qp_set_b(k, o[O_b] + k * NX_, &m->qp);
      d_ocp_qp_set_r(k, o[O_r] + k * NU_, &m->qp);
#if NG_ > 0
      {
        d_ocp_qp_set_C(k, o[O_C] + k * NG_ * NX_, &m->qp);
        d_ocp_qp_set_D(k, o[O_D] + k * NG_ * NU_, &m->qp);
        d_ocp_qp_set_lg(k, o[O_lg] + k * NG_, &m->qp);
      }
#endif
      d_ocp_qp_sol_set_u(k, (double*)w + IU(k), &m->sol);
    }
    d_ocp_qp_set_q(k, o[O_q] + k * NX_, &m->qp);
    d_ocp_qp_sol_set_x(k, (double*)w + IX(k), &m->sol);
  }
  d_ocp_qp_set_lbx(0, (double*)w, &m->qp);
  d_ocp_qp_set_ubx(0, (double*)w, &m->qp);
  if (dual_mode) dual_set(m, dual, dual_mode == 2);
  d_ocp_qp_ipm_arg_set_warm_start(&warm, &m->arg);
  if (dual_mode) d_ocp_qp_ipm_arg_set_iter_max(&dual_iter_max, &m->arg);
  d_ocp_qp_ipm_solve(&m->qp, &m->sol, &m->arg, &m->ws);
  d_ocp_qp_ipm_get_status(&m->ws, &status);
  d_ocp_qp_ipm_get_iter(&m->ws, &iters);
  if (dual_mode) {
    int iter_max = m->iter_max > 0 ? m->iter_max : 50;
    d_ocp_qp_ipm_arg_set_iter_max(&iter_max, &m->arg);
    if (status != 0) { /* the duals led it astray (a constraint that became active): again from the primal alone */
      int more = 0;
      warm = 1;
      retried = 1;
      d_ocp_qp_ipm_arg_set_warm_start(&warm, &m->arg);
      for (k = 0; k <= N_; ++k) {
        if (k < N_) d_ocp_qp_sol_set_u(k, (double*)w + IU(k), &m->sol);
        d_ocp_qp_sol_set_x(k, (double*)w + IX(k), &m->sol);
      }
      d_ocp_qp_ipm_solve(&m->qp, &m->sol, &m->arg, &m->ws);
      d_ocp_qp_ipm_get_status(&m->ws, &status);
      d_ocp_qp_ipm_get_iter(&m->ws, &more);
      iters += more;
    }
  }
  if (dual_out) dual_get(m, dual_out);
  d_ocp_qp_ipm_get_max_res_stat(&m->ws, &res[0]);
  d_ocp_qp_ipm_get_max_res_eq(&m->ws, &res[1]);
  d_ocp_qp_ipm_get_max_res_ineq(&m->ws, &res[2]);
  d_ocp_qp_ipm_get_max_res_comp(&m->ws, &res[3]);
  for (k = 0; k <= N_; ++k) {
    if (k < N_) d_ocp_qp_sol_get_u(k, &m->sol, w_new + IU(k));
    d_ocp_qp_sol_get_x(k, &m->sol, w_new + IX(k));
  }
  if (profile) t2 = now_ms();
  if (info) {
    info[0] = status;
    info[1] = iters;
    info[2] = fmax(fmax(res[0], res[1]), fmax(res[2], res[3]));
    info[3] = profile ? t1 - t0 : 0.0;
    info[4] = profile ? t2 - t1 : 0.0;
    info[5] = retried;
  }
  return 0;
}

/* ---- the casadi.external C API ---------------------------------------------------------------------------------- */
#define EXPORT __attribute__((visibility("default")))

static const casadi_int sp_w[3] = {NW_, 1, 1}; /* dense column vectors */
static const casadi_int sp_par[3] = {UAVEDGE_NPAR, 1, 1};
static const casadi_int sp_x0[3] = {NX_, 1, 1};
static const casadi_int sp_cfg[3] = {5, 1, 1};
static const casadi_int sp_dual[3] = {ND_, 1, 1};
static const casadi_int sp_info[3] = {6, 1, 1};

static const char* names_in[5] = {"w", "x0", "par", "cfg", "dual"};
static const char* names_out[3] = {"w_new", "info", "dual"};
static const casadi_int* sp_in[5] = {sp_w, sp_x0, sp_par, sp_cfg, sp_dual};
static const casadi_int* sp_out[3] = {sp_w, sp_info, sp_dual};

EXPORT casadi_int uavedge_rti_n_in(void) { return 5; }
EXPORT casadi_int uavedge_rti_n_out(void) { return 3; }
EXPORT const char* uavedge_rti_name_in(casadi_int i) { return i >= 0 && i < 5 ? names_in[i] : 0; }
EXPORT const char* uavedge_rti_name_out(casadi_int i) { return i >= 0 && i < 3 ? names_out[i] : 0; }
EXPORT const casadi_int* uavedge_rti_sparsity_in(casadi_int i) { return i >= 0 && i < 5 ? sp_in[i] : 0; }
EXPORT const casadi_int* uavedge_rti_sparsity_out(casadi_int i) { return i >= 0 && i < 3 ? sp_out[i] : 0; }
EXPORT int uavedge_rti_work(casadi_int* sz_arg, casadi_int* sz_res, casadi_int* sz_iw, casadi_int* sz_w) {
  *sz_arg = 5;
  *sz_res = 3;
  *sz_iw = 0;
  *sz_w = 0;
  return 0;
}
EXPORT void uavedge_rti_incref(void) {}
EXPORT void uavedge_rti_decref(void) {}

EXPORT int uavedge_rti_checkout(void) {
  int i, got = -1;
  pthread_mutex_lock(&pool_lock);
  for (i = 0; i < pool_n; ++i)
    if (!pool_busy[i]) {
      got = i;
      break;
    }
  if (got < 0) {
    if (pool_n == pool_cap) {
      int cap = pool_cap ? 2 * pool_cap : 4;
      rti_mem** p = (rti_mem**)realloc(pool, sizeof(rti_mem*) * cap);
      char* b = (char*)realloc(pool_busy, cap);
      if (p) pool = p;
      if (b) pool_busy = b;
      if (p && b) pool_cap = cap;
    }
    if (pool_n < pool_cap) {
      pool[pool_n] = mem_new();
      if (pool[pool_n]) got = pool_n++;
    }
  }
  if (got >= 0) pool_busy[got] = 1;
  pthread_mutex_unlock(&pool_lock);
  return got;
}

EXPORT void uavedge_rti_release(int mem) {
  pthread_mutex_lock(&pool_lock);
  if (mem >= 0 && mem < pool_n) pool_busy[mem] = 0;
  pthread_mutex_unlock(&pool_lock);
}

EXPORT int uavedge_rti(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem) {
  rti_mem* m;
  (void)iw;
  (void)w;
  pthread_mutex_lock(&pool_lock); /* the pool may be growing (realloc) in another thread's checkout */
  m = mem >= 0 && mem < pool_n ? pool[mem] : 0;
  pthread_mutex_unlock(&pool_lock);
  if (!m) return 1;
  if (!arg[0] || !arg[2] || !res[0]) return 1;
  {
    double info[6];
    int rc = rti_step(m, arg[0], arg[1], arg[2], arg[3], arg[4], res[0], info, res[2]);
    if (res[1]) memcpy(res[1], info, sizeof info);
    return rc;
  }
}

__attribute__((destructor)) static void uavedge_rti_unload(void) {
  int i;
  for (i = 0; i < pool_n; ++i) mem_free(pool[i]);
  free(pool);
  free(pool_busy);
  pool = 0;
  pool_busy = 0;
  pool_n = pool_cap = 0;
}
