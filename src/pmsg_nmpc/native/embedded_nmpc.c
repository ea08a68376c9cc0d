/* embedded_nmpc.c: the SQP of embedded_nmpc.h.
 *
 * Each iteration linearises the NLP at the current inputs u and slacks s by simulating
 * the prediction model forward with its sensitivities dv_k/du_j, de_k/du_j (single
 * shooting: the dynamics hold exactly at every iterate), builds the QP
 *   min 1/2 dz' H dz + g' dz   s.t.  A dz <= -c
 * with H = 2 J'J + 2 R + 2 rho2 I (Gauss-Newton on the squared cost terms) plus the
 * constraints' convex curvature times their multipliers (circle, the ellipse's input
 * part, the bus rows), and solves it by a dual active-set method on H^-1 (formed from
 * the Cholesky factor of H whenever H is new, and kept with it; Goldfarb-Idnani in the
 * form of a primal active set on the dual, as DAQP): the Gram matrix a_i' H^-1 a_j over
 * the working set is factored incrementally. Full steps, no line search. Converged when
 * the largest row violation is within tol_pr and the gradient of the Lagrangian within
 * tol_du. */
#include "embedded_nmpc.h"

#include <math.h>

#define ER(x) ((enmpc_real)(x))
/* A real-time iteration whose step moves an input by more than this share of I_peak
 * (an event: a load or speed step) makes the next call refresh the Hessian. */
#define ENMPC_EVENT_STEP 0.05
#define N_ ENMPC_N
#define NU_ (2 * ENMPC_N)
#define NZ_ ENMPC_NZ
#define NC_ ENMPC_NC

#define ENMPC_IS_float 1
#define ENMPC_IS_double 2
#define ENMPC_PASTE_(a, b) a##b
#define ENMPC_PASTE(a, b) ENMPC_PASTE_(a, b)
#if ENMPC_PASTE(ENMPC_IS_, ENMPC_REAL) == 1
#define ENMPC_SQRT sqrtf
#define ENMPC_EPS ER(1.1920929e-07)
/* The smallest tolerances float can reach: the rows are O(1) (eps ~ 1e-7 and the
 * rounding of their terms); the gradient of the Lagrangian sums terms up to ~1e4 (the
 * slacks' linear penalty against their multipliers), so its rounding is ~1e-3 (measured
 * on case 1: it stalls between 2e-6 and 3e-5, with u within 4e-5 A of double's). */
#define ENMPC_TOL_PR_MIN ER(1e-5)
#define ENMPC_TOL_DU_MIN ER(1e-3)
#elif ENMPC_PASTE(ENMPC_IS_, ENMPC_REAL) == 2
#define ENMPC_SQRT sqrt
#define ENMPC_EPS ER(2.220446049250313e-16)
#define ENMPC_TOL_PR_MIN ER(0.0)
#define ENMPC_TOL_DU_MIN ER(0.0)
#else
#error "ENMPC_REAL must be float or double"
#endif

static int finite(enmpc_real x) { return x - x == ER(0.0); } /* false for inf and nan */

static enmpc_real dot(const enmpc_real* x, const enmpc_real* y, int n) {
  enmpc_real acc = ER(0.0);
  int i;
  for (i = 0; i < n; ++i) acc += x[i] * y[i];
  return acc;
}

/* a_i x over the row's structure (u entries [lo, hi), one slack entry or none). */
static enmpc_real row_dot(const enmpc_work_t* w, int i, const enmpc_real* x) {
  const enmpc_real* a = w->a[i];
  enmpc_real acc = ER(0.0);
  int j;
  for (j = w->lo[i]; j < w->hi[i]; ++j) acc += a[j] * x[j];
  if (w->si[i] >= 0) acc += a[w->si[i]] * x[w->si[i]];
  return acc;
}

/* The Gram entry a_i' H^-1 a_j, as a_i' pa_j over the input entries of the row with
 * fewer of them (pa_j = H^-1 a_j), plus the slack entry. H^-1 is block diagonal (inputs,
 * slacks), so a slack entry meets only the same slack; a slack bound has no input entries,
 * so its pa's (zero, not written) are never read. */
static inline enmpc_real gram_entry(const enmpc_work_t* w, int i, int j) {
  const int lo_i = w->lo[i], n_i = w->hi[i] - lo_i, lo_j = w->lo[j], n_j = w->hi[j] - lo_j;
  const int s = w->si[i];
  enmpc_real acc;
  if (n_j < n_i) {
    acc = dot(w->a[j] + lo_j, w->pa[i] + lo_j, n_j);
    if (s >= 0 && s == w->si[j]) acc += w->a[j][s] * w->pa[i][s];
  } else {
    acc = dot(w->a[i] + lo_i, w->pa[j] + lo_i, n_i);
    if (s >= 0 && s == w->si[j]) acc += w->a[i][s] * w->pa[j][s];
  }
  return acc;
}

/* The rows' structure: circle k on u_k, ellipse k on u_0..u_k, bus k on u_0..u_k-1 and
 * s_k, s_k >= 0 on s_k. The ellipse's and the bus row's entries before u_k are a multiple
 * of the sensitivity row sv_k (their stage's bus voltage): sens = k. */
static void structure(enmpc_work_t* w) {
  int k;
  for (k = 0; k < NC_; ++k) w->sens[k] = -1;
  for (k = 0; k < N_; ++k) {
    if (k) w->sens[N_ + k] = k;
    w->sens[2 * N_ + k] = k + 1;
    w->lo[k] = 2 * k;
    w->hi[k] = 2 * k + 2;
    w->si[k] = -1;
    w->lo[N_ + k] = 0;
    w->hi[N_ + k] = 2 * k + 2;
    w->si[N_ + k] = -1;
    w->lo[2 * N_ + k] = 0;
    w->hi[2 * N_ + k] = 2 * k + 2;
    w->si[2 * N_ + k] = NU_ + k;
    w->lo[3 * N_ + k] = w->hi[3 * N_ + k] = NU_; /* no input entries */
    w->si[3 * N_ + k] = NU_ + k;
  }
}

/* The power to the bus with the currents at (i_d, i_q) and its gradient. */
static enmpc_real power(const enmpc_params_t* q, enmpc_real omega, enmpc_real i_d,
                        enmpc_real i_q, enmpc_real* d_d, enmpc_real* d_q) {
  enmpc_real dl = q->L_d - q->L_q;
  *d_d = ER(-1.5) * omega * dl * i_q - ER(3.0) * q->r_s * i_d;
  *d_q = ER(-1.5) * omega * (q->lambda_m + dl * i_d) - ER(3.0) * q->r_s * i_q;
  return ER(-1.5) * omega * (q->lambda_m * i_q + dl * i_d * i_q) -
         ER(1.5) * q->r_s * (i_d * i_d + i_q * i_q);
}

/* Whether u = (i_d, i_q) lies in the current circle and the voltage ellipse at the bus
 * voltage v, to the relative tolerance tol. */
static int inside(const enmpc_params_t* q, const enmpc_real* p, enmpc_real v,
                  const enmpc_real u[2], enmpc_real tol) {
  const enmpc_real kw = p[4] * p[3], flux_d = q->L_d * u[0] + q->lambda_m;
  const enmpc_real reach = (ER(1.0) - q->margin) * ER(0.5) * v;
  const enmpc_real need = kw * kw * (q->L_q * q->L_q * u[1] * u[1] + flux_d * flux_d);
  if (!(u[0] * u[0] + u[1] * u[1] <= q->i_peak * q->i_peak * (ER(1.0) + tol))) return 0;
  return need <= reach * reach * (ER(1.0) + tol);
}

/* The largest t in [0, 1] with a t^2 + b t + c <= 0 on [0, t], for a >= 0 and c <= 0
 * (t = 0 inside, or on the boundary): 1, or the larger root (in the form without
 * cancellation). */
static enmpc_real reach_of(enmpc_real a, enmpc_real b, enmpc_real c) {
  const enmpc_real root = ENMPC_SQRT(b * b - ER(4.0) * a * c);
  if (a + b + c <= ER(0.0)) return ER(1.0);
  if (b >= ER(0.0)) return b + root > ER(0.0) ? ER(-2.0) * c / (b + root) : ER(0.0);
  return (root - b) / (ER(2.0) * a); /* a > 0 here: a + b + c > 0 with b < 0, c <= 0 */
}

/* enmpc_limit at the bus voltage v: the segment's point on the nearer boundary, from the
 * two quadratics in the segment's parameter (a smooth function of u and the parameters,
 * unlike a bisection, whose last halving a rounding-level change of them can flip). */
static int pull(const enmpc_params_t* q, const enmpc_real* p, enmpc_real v, enmpc_real u[2]) {
  const enmpc_real cancel = q->lambda_m / q->L_d, kw = p[4] * p[3];
  const enmpc_real reach = (ER(1.0) - q->margin) * ER(0.5) * v;
  enmpc_real anchor[2], d[2], f0, t, te;
  anchor[0] = -(cancel < q->i_peak ? cancel : q->i_peak);
  anchor[1] = ER(0.0);
  if (inside(q, p, v, u, ER(0.0)) && finite(u[0] + u[1])) return 1;
  if (!inside(q, p, v, anchor, ER(0.0)) || !finite(u[0] + u[1])) {
    u[0] = anchor[0];
    u[1] = anchor[1];
    return inside(q, p, v, anchor, ER(0.0));
  }
  d[0] = u[0] - anchor[0];
  d[1] = u[1] - anchor[1];
  /* circle: |anchor + t d|^2 = I_peak^2 */
  t = reach_of(d[0] * d[0] + d[1] * d[1], ER(2.0) * anchor[0] * d[0],
               anchor[0] * anchor[0] - q->i_peak * q->i_peak);
  /* ellipse: (kappa omega)^2 (L_q^2 (t d_q)^2 + (f0 + L_d t d_d)^2) = reach^2 */
  f0 = q->L_d * anchor[0] + q->lambda_m;
  te = reach_of(kw * kw * (q->L_q * q->L_q * d[1] * d[1] + q->L_d * q->L_d * d[0] * d[0]),
                ER(2.0) * kw * kw * q->L_d * d[0] * f0, kw * kw * f0 * f0 - reach * reach);
  if (te < t) t = te;
  /* a hair inside, so that the rounding of the point stays within the limits */
  t *= ER(1.0) - ER(16.0) * ENMPC_EPS;
  u[0] = anchor[0] + t * d[0];
  u[1] = anchor[1] + t * d[1];
  return 1;
}

/* A squared cost term weight * r^2 with the gradient row of r (its first n entries). */
static void add_square(enmpc_work_t* w, enmpc_real weight, enmpc_real r, const enmpc_real* row,
                       int n, enmpc_real* f) {
  int i;
  enmpc_real two_wr = ER(2.0) * weight * r;
  *f += weight * r * r;
  for (i = 0; i < n; ++i) w->grad[i] += two_wr * row[i];
}

/* h += weight row row' over the first n entries (lower triangle). */
static void add_outer(enmpc_work_t* w, enmpc_real weight, const enmpc_real* row, int n) {
  int i, j;
  for (i = 0; i < n; ++i) {
    const enmpc_real wi = weight * row[i];
    enmpc_real* hi = w->h[i];
    for (j = 0; j <= i; ++j) hi[j] += wi * row[j];
  }
}


/* h[i][j] += x in the lower triangle (i, j in any order). */
static void add_lower(enmpc_work_t* w, int i, int j, enmpc_real x) {
  if (i >= j)
    w->h[i][j] += x;
  else
    w->h[j][i] += x;
}

/* The curvature of the rows and the dynamics in the Hessian of the Lagrangian, on top of
 * the squared cost terms' Gauss-Newton part (in w->h): with exact, the second derivatives
 * of the dynamics times their adjoints (a backward pass), of the low-point term and of
 * the ellipse in v; otherwise only the convex bus rows' (the circle's and the ellipse's
 * curvature in u_k is added in linearize). */
static void curvature(const enmpc_params_t* q, const enmpc_real* p, enmpc_work_t* w,
                      int exact) {
  const enmpc_real omega = p[3], v_ref = q->v_ref, dl = q->L_d - q->L_q;
  const enmpc_real es = ER(1.0) / (ER(0.25) * v_ref * v_ref);
  const enmpc_real mg = ER(0.25) * (ER(1.0) - q->margin) * (ER(1.0) - q->margin);
  /* the inductances' energy is part of the model only with the lag */
  const enmpc_real sd = q->lag > ER(0.0) ? ER(1.5) * q->L_d : ER(0.0);
  const enmpc_real sq = q->lag > ER(0.0) ? ER(1.5) * q->L_q : ER(0.0);
  enmpc_real lam_next = ER(0.0), eta_next = ER(0.0);
  int i, j, k;
  for (k = N_; k >= 1; --k) {
    const enmpc_real v = w->v[k], cv = q->C * v;
    const enmpc_real mu_bus = w->mu[2 * N_ + k - 1], mu_ell = k < N_ ? w->mu[N_ + k] : ER(0.0);
    enmpc_real coef = ER(2.0) * q->q_v + mu_bus / q->v_half, lam, grad_v;
    grad_v = ER(2.0) * q->q_v * (v - v_ref) - ER(2.0) * es * mg * v * mu_ell +
             mu_bus * (v - q->v_centre) / q->v_half;
    if (exact) coef -= ER(2.0) * es * mg * mu_ell;
    lam = grad_v;
    if (k < N_) {
      /* stage k: v_k+1 = g(v_k, u_k, u_k-1), its second derivatives times lam_next */
      const enmpc_real i_d = w->z[2 * k], i_q = w->z[2 * k + 1];
      const enmpc_real ub_d = w->z[2 * k - 2], ub_q = w->z[2 * k - 1];
      enmpc_real dpa, dpb, dpba, dpbb, energy = ER(0.0), dea = ER(0.0), deb = ER(0.0);
      enmpc_real deua = ER(0.0), deub = ER(0.0), drop, gv, wd, hl[5][5];
      const enmpc_real pw = power(q, omega, i_d, i_q, &dpa, &dpb);
      const enmpc_real paa = ER(-3.0) * q->r_s, pab = ER(-1.5) * omega * dl;
      int idx[5], l, n;
      if (q->lag > ER(0.0)) {
        enmpc_real pb = power(q, omega, ub_d, ub_q, &dpba, &dpbb);
        energy = ER(0.75) * (q->L_d * (i_d * i_d - ub_d * ub_d) +
                             q->L_q * (i_q * i_q - ub_q * ub_q)) + q->lag * (pw - pb);
        dea = ER(1.5) * q->L_d * i_d + q->lag * dpa;
        deb = ER(1.5) * q->L_q * i_q + q->lag * dpb;
        deua = -(ER(1.5) * q->L_d * ub_d + q->lag * dpba);
        deub = -(ER(1.5) * q->L_q * ub_q + q->lag * dpbb);
      }
      drop = energy / cv;
      gv = ER(1.0) + q->T_s * (-pw / (v * v) - ER(1.0) / q->R_bus) / q->C + drop / v;
      /* the low point's term, 2 q_v l (d l / d v_k), and its weight on the drop */
      wd = lam_next;
      if (q->lag > ER(0.0) && v - drop - v_ref < ER(0.0)) {
        enmpc_real two_ql = ER(2.0) * q->q_v * (v - drop - v_ref);
        lam += two_ql * (ER(1.0) + drop / v);
        wd += two_ql;
      }
      lam += lam_next * gv - q->T_s * eta_next;
      if (exact) {
        /* local variables (v_k, i_d,k, i_q,k, i_d,k-1, i_q,k-1) */
        const enmpc_real tf = lam_next * q->T_s / cv;
        for (i = 0; i < 5; ++i)
          for (j = 0; j < 5; ++j) hl[i][j] = ER(0.0);
        hl[0][0] = tf * ER(2.0) * pw / (v * v) - wd * ER(2.0) * drop / (v * v);
        hl[0][1] = -tf * dpa / v + wd * dea / (cv * v);
        hl[0][2] = -tf * dpb / v + wd * deb / (cv * v);
        hl[0][3] = wd * deua / (cv * v);
        hl[0][4] = wd * deub / (cv * v);
        hl[1][1] = tf * paa - wd * (sd + q->lag * paa) / cv;
        hl[2][2] = tf * paa - wd * (sq + q->lag * paa) / cv;
        hl[1][2] = tf * pab - wd * q->lag * pab / cv;
        hl[3][3] = wd * (sd + q->lag * paa) / cv;
        hl[4][4] = wd * (sq + q->lag * paa) / cv;
        hl[3][4] = wd * q->lag * pab / cv;
        coef += hl[0][0];
        idx[1] = 2 * k;
        idx[2] = 2 * k + 1;
        idx[3] = 2 * k - 2;
        idx[4] = 2 * k - 1;
        n = 2 * k;
        for (l = 1; l < 5; ++l) { /* v_k with the inputs: sv e' + e sv' */
          const int c = idx[l], m = c < n ? c : n;
          const enmpc_real x = hl[0][l], *sv = w->sv[k];
          enmpc_real* row = w->h[c];
          for (i = 0; i < m; ++i) row[i] += x * sv[i]; /* the entries left of the diagonal */
          for (i = c; i < n; ++i) w->h[i][c] += (i == c ? ER(2.0) : ER(1.0)) * x * sv[i];
          for (j = l; j < 5; ++j) add_lower(w, c, idx[j], j == l ? hl[l][l] : hl[l][j]);
        }
      }
    }
    { /* coef sv sv' + 2 q_e se se' (the states' curvature and Gauss-Newton terms);
       * stage N's covers the whole inputs' block: it sets it, the others add */
      const enmpc_real *sv = w->sv[k], *se = w->se[k], qe2 = ER(2.0) * q->q_e;
      for (i = 0; i < 2 * k; ++i) {
        const enmpc_real a = coef * sv[i], b = qe2 * se[i];
        enmpc_real* row = w->h[i];
        if (k == N_)
          for (j = 0; j <= i; ++j) row[j] = a * sv[j] + b * se[j];
        else
          for (j = 0; j <= i; ++j) row[j] += a * sv[j] + b * se[j];
      }
    }
    eta_next = ER(2.0) * q->q_e * w->e[k] + eta_next;
    lam_next = lam;
  }
  if (exact) { /* stage 0: v_0 is measured, u_-1 a parameter: only the u_0 block */
    const enmpc_real v = w->v[0], cv = q->C * v;
    const enmpc_real paa = ER(-3.0) * q->r_s, pab = ER(-1.5) * omega * dl;
    enmpc_real wd = lam_next, tf = lam_next * q->T_s / cv;
    if (q->lag > ER(0.0)) {
      enmpc_real dpa, dpb, dpba, dpbb, drop;
      const enmpc_real pw = power(q, omega, w->z[0], w->z[1], &dpa, &dpb);
      const enmpc_real pb = power(q, omega, p[5], p[6], &dpba, &dpbb);
      drop = (ER(0.75) * (q->L_d * (w->z[0] * w->z[0] - p[5] * p[5]) +
                          q->L_q * (w->z[1] * w->z[1] - p[6] * p[6])) + q->lag * (pw - pb)) / cv;
      if (v - drop - v_ref < ER(0.0)) wd += ER(2.0) * q->q_v * (v - drop - v_ref);
    }
    w->h[0][0] += tf * paa - wd * (sd + q->lag * paa) / cv;
    w->h[1][1] += tf * paa - wd * (sq + q->lag * paa) / cv;
    w->h[1][0] += tf * pab - wd * q->lag * pab / cv;
  }
}

/* Simulate, the cost, its gradient, the rows and their gradients at w->z (hessian()
 * then adds the Hessian). Returns the objective. */
static enmpc_real linearize(const enmpc_params_t* q, const enmpc_real* p, enmpc_work_t* w) {
  const enmpc_real omega = p[3], kappa = p[4], i_load = p[2], v_ref = q->v_ref;
  const enmpc_real cs = ER(1.0) / (q->i_peak * q->i_peak);
  const enmpc_real es = ER(1.0) / (ER(0.25) * v_ref * v_ref);
  const enmpc_real kw2 = kappa * kappa * omega * omega;
  const enmpc_real mg = ER(0.25) * (ER(1.0) - q->margin) * (ER(1.0) - q->margin);
  const enmpc_real sq_lq = q->L_q * q->L_q;
  enmpc_real f;
  int i, j, k;
  for (i = 0; i < NZ_; ++i) w->grad[i] = ER(0.0);
  /* sv_0 = se_0 = 0 is not stored: its readers' loops over j < 2k are empty at k = 0 */
  w->v[0] = p[0];
  w->e[0] = p[1];
  f = q->q_v * (p[0] - v_ref) * (p[0] - v_ref) + q->q_e * p[1] * p[1];
  for (k = 0; k < N_; ++k) {
    const enmpc_real i_d = w->z[2 * k], i_q = w->z[2 * k + 1];
    const enmpc_real ub_d = k ? w->z[2 * k - 2] : p[5], ub_q = k ? w->z[2 * k - 1] : p[6];
    const enmpc_real v = w->v[k], cv = q->C * v;
    enmpc_real dpa, dpb, energy = ER(0.0), dea = ER(0.0), deb = ER(0.0), deua = ER(0.0),
                         deub = ER(0.0), drop, gv, flux_d, di_d, di_q;
    const enmpc_real pw = power(q, omega, i_d, i_q, &dpa, &dpb);
    const int n = 2 * k + 2; /* entries of stage k's rows that may be nonzero */
    if (q->lag > ER(0.0)) {
      enmpc_real dpba, dpbb, pb = power(q, omega, ub_d, ub_q, &dpba, &dpbb);
      energy = ER(0.75) * (q->L_d * (i_d * i_d - ub_d * ub_d) + q->L_q * (i_q * i_q - ub_q * ub_q)) +
               q->lag * (pw - pb);
      dea = ER(1.5) * q->L_d * i_d + q->lag * dpa;
      deb = ER(1.5) * q->L_q * i_q + q->lag * dpb;
      deua = -(ER(1.5) * q->L_d * ub_d + q->lag * dpba);
      deub = -(ER(1.5) * q->L_q * ub_q + q->lag * dpbb);
    }
    drop = energy / cv;
    w->v[k + 1] = v + q->T_s * (pw / v - v / q->R_bus - i_load) / q->C - drop;
    w->e[k + 1] = w->e[k] + q->T_s * (v_ref - v);
    gv = ER(1.0) + q->T_s * (-pw / (v * v) - ER(1.0) / q->R_bus) / q->C + drop / v;
    w->scale[N_ + k] = -es * ER(2.0) * mg * v; /* the ellipse row's entries on sv_k */
    for (j = 0; j < 2 * k; ++j) {
      w->sv[k + 1][j] = gv * w->sv[k][j];
      w->se[k + 1][j] = w->se[k][j] - q->T_s * w->sv[k][j];
      w->a[N_ + k][j] = w->scale[N_ + k] * w->sv[k][j];
    }
    w->sv[k + 1][2 * k] = w->dsv[k][2] = (q->T_s * dpa - dea) / cv;
    w->sv[k + 1][2 * k + 1] = w->dsv[k][3] = (q->T_s * dpb - deb) / cv;
    w->se[k + 1][2 * k] = w->se[k + 1][2 * k + 1] = ER(0.0);
    /* entries 2k + 2 and on of sv[k + 1], se[k + 1] are never read */
    w->gv[k] = gv;
    w->dsv[k][0] = w->dsv[k][1] = ER(0.0);
    if (k) {
      w->dsv[k][0] = -(deua / cv);
      w->dsv[k][1] = -(deub / cv);
      w->sv[k + 1][2 * k - 2] -= deua / cv;
      w->sv[k + 1][2 * k - 1] -= deub / cv;
    }
    /* the input cost */
    di_d = i_d - p[7];
    di_q = i_q - p[8];
    f += q->r_d * di_d * di_d + q->r_q * di_q * di_q;
    w->grad[2 * k] += ER(2.0) * q->r_d * di_d;
    w->grad[2 * k + 1] += ER(2.0) * q->r_q * di_q;
    /* the low point inside the period, penalised below v* */
    w->lp_on[k] = q->lag > ER(0.0) && v - drop - v_ref < ER(0.0);
    if (w->lp_on[k]) {
      const enmpc_real scale = ER(1.0) + drop / v;
      enmpc_real* row = w->lp[k];
      for (j = 0; j < 2 * k; ++j) row[j] = scale * w->sv[k][j];
      row[2 * k] = -dea / cv;
      row[2 * k + 1] = -deb / cv;
      if (k) {
        row[2 * k - 2] -= deua / cv;
        row[2 * k - 1] -= deub / cv;
      }
      add_square(w, q->q_v, v - drop - v_ref, row, n, &f);
    }
    /* current circle */
    w->c[k] = (i_d * i_d + i_q * i_q) * cs - ER(1.0);
    w->a[k][2 * k] = ER(2.0) * cs * i_d;
    w->a[k][2 * k + 1] = ER(2.0) * cs * i_q;
    /* voltage ellipse at the stage's bus voltage */
    flux_d = q->L_d * i_d + q->lambda_m;
    w->c[N_ + k] = es * (kw2 * (sq_lq * i_q * i_q + flux_d * flux_d) - mg * v * v);
    w->a[N_ + k][2 * k] = es * ER(2.0) * kw2 * q->L_d * flux_d;
    w->a[N_ + k][2 * k + 1] = es * ER(2.0) * kw2 * sq_lq * i_q;
  }
  for (k = 1; k <= N_; ++k) {
    const int is = NU_ + k - 1, rb = 2 * N_ + k - 1, rs = 3 * N_ + k - 1;
    const enmpc_real s = w->z[is], dv = w->v[k] - q->v_centre, rv = w->v[k] - v_ref;
    const enmpc_real re = w->e[k], two_v = ER(2.0) * q->q_v * rv, two_e = ER(2.0) * q->q_e * re;
    const enmpc_real *sv = w->sv[k], *se = w->se[k];
    /* the squared terms q_v (v_k - v*)^2 and q_e e_k^2 (add_square's), and the bus row's
     * entries on sv_k, in one pass */
    w->scale[rb] = dv / q->v_half;
    f += q->q_v * rv * rv;
    f += q->q_e * re * re;
    for (j = 0; j < 2 * k; ++j) {
      w->grad[j] += two_v * sv[j];
      w->grad[j] += two_e * se[j];
      w->a[rb][j] = w->scale[rb] * sv[j];
    }
    f += q->rho1 * s + q->rho2 * s * s;
    w->grad[is] += q->rho1 + ER(2.0) * q->rho2 * s;
    /* the bus bounds, one soft row: ((v - c)^2 - h^2) / (2 h) <= s */
    w->c[rb] = (dv * dv - q->v_half * q->v_half) / (ER(2.0) * q->v_half) - s;
    w->a[rb][is] = ER(-1.0);
    w->c[rs] = -s;
    w->a[rs][is] = ER(-1.0);
  }
  return f;
}

/* The states, the cost and the largest row violation (into *pr) at w->z, without
 * derivatives: the real-time iteration's answer (the next call linearises there). The
 * same terms as linearize. */
static enmpc_real evaluate(const enmpc_params_t* q, const enmpc_real* p, enmpc_work_t* w,
                           enmpc_real* pr, int* limited) {
  const enmpc_real omega = p[3], kappa = p[4], i_load = p[2], v_ref = q->v_ref;
  const enmpc_real cs = ER(1.0) / (q->i_peak * q->i_peak);
  const enmpc_real es = ER(1.0) / (ER(0.25) * v_ref * v_ref);
  const enmpc_real kw2 = kappa * kappa * omega * omega;
  const enmpc_real mg = ER(0.25) * (ER(1.0) - q->margin) * (ER(1.0) - q->margin);
  enmpc_real f, unused_d, unused_q;
  int i, k;
  w->v[0] = p[0];
  w->e[0] = p[1];
  f = q->q_v * (p[0] - v_ref) * (p[0] - v_ref) + q->q_e * p[1] * p[1];
  *limited = 0;
  for (k = 0; k < N_; ++k) {
    const enmpc_real ub_d = k ? w->z[2 * k - 2] : p[5], ub_q = k ? w->z[2 * k - 1] : p[6];
    const enmpc_real v = w->v[k], cv = q->C * v;
    enmpc_real i_d, i_q, pw, di_d, di_q, flux_d, energy = ER(0.0), drop;
    /* each stage's input pulled into the circle and the ellipse at its predicted bus
     * voltage where the step left it outside (the step meets the linearised rows, the
     * rows themselves only to second order): every input of the plan is within them */
    if (!inside(q, p, v, w->z + 2 * k, ER(0.0))) {
      (void)pull(q, p, v, w->z + 2 * k);
      if (k == 0) *limited = 1;
    }
    i_d = w->z[2 * k];
    i_q = w->z[2 * k + 1];
    pw = power(q, omega, i_d, i_q, &unused_d, &unused_q);
    di_d = i_d - p[7];
    di_q = i_q - p[8];
    flux_d = q->L_d * i_d + q->lambda_m;
    if (q->lag > ER(0.0))
      energy = ER(0.75) * (q->L_d * (i_d * i_d - ub_d * ub_d) + q->L_q * (i_q * i_q - ub_q * ub_q)) +
               q->lag * (pw - power(q, omega, ub_d, ub_q, &unused_d, &unused_q));
    drop = energy / cv;
    w->v[k + 1] = v + q->T_s * (pw / v - v / q->R_bus - i_load) / q->C - drop;
    w->e[k + 1] = w->e[k] + q->T_s * (v_ref - v);
    f += q->r_d * di_d * di_d + q->r_q * di_q * di_q;
    if (q->lag > ER(0.0) && v - drop - v_ref < ER(0.0))
      f += q->q_v * (v - drop - v_ref) * (v - drop - v_ref);
    w->c[k] = (i_d * i_d + i_q * i_q) * cs - ER(1.0);
    w->c[N_ + k] = es * (kw2 * (q->L_q * q->L_q * i_q * i_q + flux_d * flux_d) - mg * v * v);
  }
  for (k = 1; k <= N_; ++k) {
    /* each slack raised to its bus row's violation where the step left it short: the
     * soft bounds then hold (as at a solution, where s_k = max(0, violation_k)) */
    const enmpc_real dv = w->v[k] - q->v_centre;
    const enmpc_real bus = (dv * dv - q->v_half * q->v_half) / (ER(2.0) * q->v_half);
    enmpc_real s = w->z[NU_ + k - 1];
    if (bus > s) s = w->z[NU_ + k - 1] = bus;
    f += q->q_v * (w->v[k] - v_ref) * (w->v[k] - v_ref) + q->q_e * w->e[k] * w->e[k];
    f += q->rho1 * s + q->rho2 * s * s;
    w->c[2 * N_ + k - 1] = bus - s;
    w->c[3 * N_ + k - 1] = -s;
  }
  *pr = ER(0.0);
  for (i = 0; i < NC_; ++i)
    if (!(w->c[i] <= *pr)) *pr = w->c[i]; /* NaN propagates */
  return f;
}

/* The Hessian of the Lagrangian at the last linearisation (lower triangle; exact or
 * Gauss-Newton, see curvature) and the rows' norms, for the QP. */
static void hessian(const enmpc_params_t* q, const enmpc_real* p, enmpc_work_t* w, int exact) {
  const enmpc_real cs = ER(1.0) / (q->i_peak * q->i_peak);
  const enmpc_real es = ER(1.0) / (ER(0.25) * q->v_ref * q->v_ref);
  const enmpc_real kw2 = p[4] * p[4] * p[3] * p[3];
  int i, k;
  curvature(q, p, w, exact); /* sets the inputs' block (lower triangle) */
  for (i = NU_; i < NZ_; ++i) w->h[i][i] = ER(2.0) * q->rho2;
  for (k = 0; k < N_; ++k) {
    const enmpc_real mc = w->mu[k] * ER(2.0) * cs, me = w->mu[N_ + k] * es * ER(2.0) * kw2;
    w->h[2 * k][2 * k] += ER(2.0) * q->r_d + mc + me * q->L_d * q->L_d;
    w->h[2 * k + 1][2 * k + 1] += ER(2.0) * q->r_q + mc + me * q->L_q * q->L_q;
    if (w->lp_on[k]) add_outer(w, ER(2.0) * q->q_v, w->lp[k], 2 * k + 2);
  }
}

/* Largest row violation and |gradient of the Lagrangian| with the multipliers w->mu. */
static void kkt(enmpc_work_t* w, enmpc_real* pr, enmpc_real* du) {
  enmpc_real r[NZ_];
  int i, j;
  *pr = ER(0.0);
  *du = ER(0.0);
  for (j = 0; j < NZ_; ++j) r[j] = w->grad[j];
  for (i = 0; i < NC_; ++i) {
    if (w->c[i] > *pr) *pr = w->c[i];
    if (w->mu[i] != ER(0.0)) {
      for (j = w->lo[i]; j < w->hi[i]; ++j) r[j] += w->mu[i] * w->a[i][j];
      if (w->si[i] >= 0) r[w->si[i]] += w->mu[i] * w->a[i][w->si[i]];
    }
  }
  for (j = 0; j < NZ_; ++j) {
    enmpc_real x = r[j] < ER(0.0) ? -r[j] : r[j];
    if (!(x <= *du)) *du = x; /* NaN propagates */
  }
}

/* ---- the QP: min 1/2 d' H d + g' d  s.t. a_i d <= -c_i ---- */

/* |a_i|, computed once per QP where a row is violated (to scale its violation). */
static enmpc_real row_norm(enmpc_work_t* w, int i) {
  if (w->norm[i] < ER(0.0)) w->norm[i] = ENMPC_SQRT(row_dot(w, i, w->a[i]));
  return w->norm[i];
}

/* Cholesky factor of w->h in place (lower); 0 if not positive definite. */
static int cholesky(enmpc_work_t* w) {
  int i, j, l;
  for (j = NU_; j < NZ_; ++j) { /* the slacks' block is diagonal */
    if (!(w->h[j][j] > ER(0.0))) return 0;
    w->h[j][j] = ENMPC_SQRT(w->h[j][j]);
  }
  for (j = 0; j < NU_; ++j) { /* row by row: L_jl = (h_jl - L_j. L_l.) / L_ll, then L_jj */
    enmpc_real* row = w->h[j];
    enmpc_real d;
    for (l = 0; l < j; ++l) {
      const enmpc_real* other = w->h[l];
      enmpc_real x0 = row[l], x1 = ER(0.0);
      for (i = 0; i + 1 < l; i += 2) {
        x0 -= row[i] * other[i];
        x1 -= row[i + 1] * other[i + 1];
      }
      if (i < l) x0 -= row[i] * other[i];
      row[l] = (x0 + x1) / other[l];
    }
    d = row[j];
    for (l = 0; l < j; ++l) d -= row[l] * row[l];
    if (!(d > ER(0.0))) return 0;
    row[j] = ENMPC_SQRT(d);
  }
  return 1;
}

/* H^-1 from the Cholesky factor L of H (in w->h), kept with it over the calls that
 * keep the factor: the columns of L^-1 by forward substitution (column c in pa[c],
 * scratch here, entries c and on), then H^-1 = L^-T L^-1 (both triangles). With it a
 * row's H^-1 a_i costs its input entries times 2N, and its Gram entries its own input
 * entries (gram_entry), instead of a dense L^-1 a_i and products of 2N. */
static void invert(enmpc_work_t* w) {
  enmpc_real* inv_diag = w->pa[NU_];
  int c, r, l;
  for (r = 0; r < NU_; ++r) inv_diag[r] = ER(1.0) / w->h[r][r];
  for (c = 0; c < NU_; ++c) { /* L x = e_c, x zero before c; four rows of L per pass */
    enmpc_real* x = w->pa[c];
    x[c] = inv_diag[c];
    for (r = c + 1; r + 3 < NU_; r += 4) {
      const enmpc_real *r0 = w->h[r], *r1 = w->h[r + 1], *r2 = w->h[r + 2], *r3 = w->h[r + 3];
      enmpc_real acc0 = ER(0.0), acc1 = ER(0.0), acc2 = ER(0.0), acc3 = ER(0.0);
      for (l = c; l < r; ++l) {
        const enmpc_real xl = x[l];
        acc0 -= r0[l] * xl;
        acc1 -= r1[l] * xl;
        acc2 -= r2[l] * xl;
        acc3 -= r3[l] * xl;
      }
      x[r] = acc0 * inv_diag[r];
      acc1 -= r1[r] * x[r];
      x[r + 1] = acc1 * inv_diag[r + 1];
      acc2 -= r2[r] * x[r] + r2[r + 1] * x[r + 1];
      x[r + 2] = acc2 * inv_diag[r + 2];
      acc3 -= r3[r] * x[r] + r3[r + 1] * x[r + 1] + r3[r + 2] * x[r + 2];
      x[r + 3] = acc3 * inv_diag[r + 3];
    }
    for (; r < NU_; ++r) {
      enmpc_real acc = ER(0.0);
      for (l = c; l < r; ++l) acc -= w->h[r][l] * x[l];
      x[r] = acc * inv_diag[r];
    }
  }
  for (r = 0; r < NU_; ++r) { /* (L^-1)_lr (L^-1)_lc over l >= r, for c <= r, four c per pass */
    const enmpc_real* xr = w->pa[r];
    for (c = 0; c + 3 <= r; c += 4) {
      const enmpc_real *x0 = w->pa[c], *x1 = w->pa[c + 1], *x2 = w->pa[c + 2], *x3 = w->pa[c + 3];
      enmpc_real acc0 = ER(0.0), acc1 = ER(0.0), acc2 = ER(0.0), acc3 = ER(0.0);
      for (l = r; l < NU_; ++l) {
        const enmpc_real xl = xr[l];
        acc0 += x0[l] * xl;
        acc1 += x1[l] * xl;
        acc2 += x2[l] * xl;
        acc3 += x3[l] * xl;
      }
      w->hinv[r][c] = w->hinv[c][r] = acc0;
      w->hinv[r][c + 1] = w->hinv[c + 1][r] = acc1;
      w->hinv[r][c + 2] = w->hinv[c + 2][r] = acc2;
      w->hinv[r][c + 3] = w->hinv[c + 3][r] = acc3;
    }
    for (; c <= r; ++c) {
      const enmpc_real* xc = w->pa[c];
      enmpc_real acc = ER(0.0);
      for (l = r; l < NU_; ++l) acc += xc[l] * xr[l];
      w->hinv[r][c] = w->hinv[c][r] = acc;
    }
  }
  for (l = 0; l < N_; ++l) {
    const enmpc_real d = w->h[NU_ + l][NU_ + l];
    w->hinv_s[l] = ER(1.0) / (d * d);
  }
}

/* x = scale base + H^-1 e_c coef[c - c0] summed over the columns c in [c0, c1) (the
 * rows of hinv, which is symmetric), over every input entry (the inputs' block of H^-1 is
 * dense); no base: without its term. */
static void combine(const enmpc_work_t* w, enmpc_real* x, const enmpc_real* base,
                    enmpc_real scale, const enmpc_real* coef, int c0, int c1) {
  int r, c;
  if (c1 - c0 == 2) {
    const enmpc_real a0 = coef[0], a1 = coef[1], *h0 = w->hinv[c0], *h1 = w->hinv[c0 + 1];
    if (base)
      for (r = 0; r < NU_; ++r) x[r] = scale * base[r] + a0 * h0[r] + a1 * h1[r];
    else
      for (r = 0; r < NU_; ++r) x[r] = a0 * h0[r] + a1 * h1[r];
  } else if (c1 - c0 == 4 && base) {
    const enmpc_real a0 = coef[0], a1 = coef[1], a2 = coef[2], a3 = coef[3];
    const enmpc_real *h0 = w->hinv[c0], *h1 = w->hinv[c0 + 1], *h2 = w->hinv[c0 + 2],
                     *h3 = w->hinv[c0 + 3];
    for (r = 0; r < NU_; ++r)
      x[r] = scale * base[r] + a0 * h0[r] + a1 * h1[r] + a2 * h2[r] + a3 * h3[r];
  } else {
    for (r = 0; r < NU_; ++r) {
      enmpc_real acc = base ? scale * base[r] : ER(0.0);
      for (c = c0; c < c1; ++c) acc += coef[c - c0] * w->hinv[c][r];
      x[r] = acc;
    }
  }
}

/* H^-1 sv_j for j <= k, each from the one before (sv_j+1 = gv_j sv_j + dsv_j, dsv_j on four
 * inputs): four rows of H^-1 per stage instead of 2j for each sensitivity row. */
static void sensitivities(enmpc_work_t* w, int k) {
  for (; w->n_hsv <= k; ++w->n_hsv) {
    const int j = w->n_hsv;
    if (j == 1)
      combine(w, w->hsv[1], 0, ER(0.0), w->dsv[0] + 2, 0, 2);
    else if (w->dsv[j - 1][0] == ER(0.0) && w->dsv[j - 1][1] == ER(0.0)) /* lag 0 */
      combine(w, w->hsv[j], w->hsv[j - 1], w->gv[j - 1], w->dsv[j - 1] + 2, 2 * j - 2, 2 * j);
    else
      combine(w, w->hsv[j], w->hsv[j - 1], w->gv[j - 1], w->dsv[j - 1], 2 * j - 4, 2 * j);
  }
}

/* pa_i = H^-1 a_i: every input entry (the inputs' block of H^-1 is dense) and the slack
 * entry. A row on sv_k is scale_i H^-1 sv_k plus its own columns (2k on); the others, its
 * columns [lo, hi). A slack bound's input entries are zero and not written (gram_entry
 * and primal do not read them). */
static void solve_row(enmpc_work_t* w, int i) {
  const enmpc_real* a = w->a[i];
  const int k = w->sens[i], s = w->si[i];
  if (k > 0) {
    sensitivities(w, k);
    combine(w, w->pa[i], w->hsv[k], w->scale[i], a + 2 * k, 2 * k, w->hi[i]);
  } else if (w->lo[i] < w->hi[i]) {
    combine(w, w->pa[i], 0, ER(0.0), a + w->lo[i], w->lo[i], w->hi[i]);
  }
  if (s >= 0) w->pa[i][s] = a[s] * w->hinv_s[s - NU_];
}

/* Row t of the working set's Cholesky factor from its Gram row, whose entries before
 * first are zero; 0 if dependent. */
static int factor_row(enmpc_work_t* w, int t, int first) {
  const enmpc_real* g = w->gram[t];
  enmpc_real* row = w->chol[t];
  enmpc_real piv = g[t];
  int u, v;
  /* a leading zero of the row stays zero (not stored: the factor's readers start each
   * row at its first nonzero) */
  while (first < t && g[first] == ER(0.0)) ++first;
  for (u = first; u < t; ++u) {
    const enmpc_real* other = w->chol[u];
    enmpc_real x = g[u];
    for (v = first > w->first[u] ? first : w->first[u]; v < u; ++v) x -= row[v] * other[v];
    x /= other[u];
    row[u] = x;
    piv -= x * x;
  }
  w->first[t] = first;
  if (!(piv > ER(1e3) * ENMPC_EPS * g[t])) return 0;
  row[t] = ENMPC_SQRT(piv);
  return 1;
}

/* Add row i to the working set (multiplier 0); 0 if it depends on the set. */
static int add_row(enmpc_work_t* w, int i) {
  const int bound = w->lo[i] >= NU_; /* a slack bound */
  int t = w->n_set, u, start = 0;
  if (t >= NZ_) return 0;
  if (!w->have_m[i]) { /* once per QP: H^-1 a_i and a_i d0 + c_i (set_multipliers) */
    solve_row(w, i);
    w->b_set[i] = row_dot(w, i, w->d0) + w->c[i];
    w->have_m[i] = 1;
  }
  /* the Gram row's entries before start are zero by structure (not stored: factor_row
   * starts there, remove_rows writes them as zeros): a row without a slack against the
   * slack bounds that lead the set, a slack bound without its bus row against all */
  if (w->si[i] < 0)
    start = w->n_lead;
  else if (bound && !w->in_set[i - N_])
    start = t;
  for (u = start; u < t; ++u) { /* a slack bound against a row without its slack: zero */
    const int j = w->set[u];
    w->gram[t][u] = bound && w->si[j] != w->si[i] ? ER(0.0) : gram_entry(w, i, j);
  }
  w->gram[t][t] = gram_entry(w, i, i);
  if (!factor_row(w, t, start)) return 0;
  w->set[t] = i;
  w->lam[t] = ER(0.0);
  w->in_set[i] = 1;
  w->n_set = t + 1;
  if (bound && w->n_lead == t) w->n_lead = t + 1;
  return 1;
}

/* Drop the working set's rows at the positions marked in drop (kept in order): the Gram
 * matrix's lower triangle compacted in place (each entry moves to a position at or
 * before its own), the factor's rows before the first dropped one kept, the rest
 * refactored once. */
static void remove_rows(enmpc_work_t* w, const int* drop) {
  int keep[NZ_], u, v, n = 0, first = -1;
  for (u = 0; u < w->n_set; ++u) {
    if (!drop[u]) {
      keep[n++] = u;
      continue;
    }
    w->in_set[w->set[u]] = 0;
    if (first < 0) first = u;
  }
  if (first < 0) return;
  for (u = first; u < n; ++u) {
    w->set[u] = w->set[keep[u]];
    w->lam[u] = w->lam[keep[u]];
  }
  for (u = first; u < n; ++u) { /* the lower triangle (the only one stored) */
    const int zero_before = w->first[keep[u]]; /* the row's leading zeros, not stored */
    for (v = 0; v <= u; ++v)
      w->gram[u][v] = keep[v] < zero_before ? ER(0.0) : w->gram[keep[u]][keep[v]];
  }
  w->n_set = n;
  for (u = first; u < n; ++u) factor_row(w, u, 0);
  for (w->n_lead = 0; w->n_lead < n && w->lo[w->set[w->n_lead]] >= NU_;) ++w->n_lead;
}

static void remove_row(enmpc_work_t* w, int t) {
  int drop[NZ_] = {0};
  drop[t] = 1;
  remove_rows(w, drop);
}

/* G x = b on the working set's Gram factor (b is overwritten). */
static void gram_solve(const enmpc_work_t* w, enmpc_real* b, enmpc_real* x) {
  int t, u, n = w->n_set;
  for (t = 0; t < w->n_lead; ++t) b[t] /= w->chol[t][t]; /* the leading slack bounds' rows */
  for (; t < n; ++t) { /* row t of the factor is zero before first[t] */
    const enmpc_real* row = w->chol[t];
    enmpc_real acc = b[t];
    for (u = w->first[t]; u < t; ++u) acc -= row[u] * b[u];
    b[t] = acc / row[t];
  }
  for (t = n - 1; t >= w->n_lead; --t) { /* by columns of the transpose: row t's nonzeros */
    const enmpc_real* row = w->chol[t];
    const enmpc_real xt = b[t] / row[t];
    x[t] = xt;
    for (u = w->first[t]; u < t; ++u) b[u] -= row[u] * xt;
  }
  for (; t >= 0; --t) x[t] = b[t] / w->chol[t][t];
}

/* Solve the working set's equality QP for its multipliers (into lam_new):
 * G lam = A_W d0 + c_W. */
static void set_multipliers(enmpc_work_t* w) {
  int t;
  for (t = 0; t < w->n_set; ++t) w->rhs[t] = w->b_set[w->set[t]];
  gram_solve(w, w->rhs, w->lam_new);
}

/* Row i is violated and depends on the working set (m_i = sum r_t m_t): raise its
 * multiplier along the dual direction that leaves the primal point unchanged (lam_W
 * - s r, lam_i + s) until a multiplier of the set reaches zero; drop that row and add
 * row i (Goldfarb-Idnani's partial step). Returns 0 if no multiplier bounds the step
 * (the QP is infeasible) or the set stays dependent. */
static int add_dependent(enmpc_work_t* w, int i) {
  enmpc_real raised = ER(0.0);
  int tries;
  for (tries = 0; tries < NZ_; ++tries) {
    enmpc_real step = ER(0.0);
    int t, block = -1;
    for (t = 0; t < w->n_set; ++t) w->rhs[t] = gram_entry(w, i, w->set[t]);
    gram_solve(w, w->rhs, w->y);
    for (t = 0; t < w->n_set; ++t)
      if (w->y[t] > ER(1e3) * ENMPC_EPS) {
        enmpc_real ratio = w->lam[t] / w->y[t];
        if (block < 0 || ratio < step) {
          step = ratio;
          block = t;
        }
      }
    if (block < 0) return 0;
    for (t = 0; t < w->n_set; ++t) w->lam[t] -= step * w->y[t];
    raised += step;
    remove_row(w, block);
    if (add_row(w, i)) {
      w->lam[w->n_set - 1] = raised;
      return 1;
    }
  }
  return 0;
}

/* The primal point of the working set's multipliers w->lam: d = d0 - sum lam_t pa_t. */
static void primal(enmpc_work_t* w) {
  int t, j;
  int dense[NZ_], n = 0;
  for (j = 0; j < NZ_; ++j) w->dz[j] = w->d0[j];
  for (t = 0; t < w->n_set; ++t) {
    const int i = w->set[t], s = w->si[i];
    if (w->lam[t] == ER(0.0)) continue; /* a row just added */
    if (s >= 0) w->dz[s] -= w->lam[t] * w->pa[i][s];
    if (w->lo[i] < w->hi[i]) dense[n++] = t;
  }
  for (t = 0; t + 1 < n; t += 2) { /* the input entries, two rows per pass */
    const enmpc_real l0 = w->lam[dense[t]], l1 = w->lam[dense[t + 1]];
    const enmpc_real *p0 = w->pa[w->set[dense[t]]], *p1 = w->pa[w->set[dense[t + 1]]];
    for (j = 0; j < NU_; ++j) w->dz[j] -= l0 * p0[j] + l1 * p1[j];
  }
  if (t < n) {
    const enmpc_real l0 = w->lam[dense[t]], *p0 = w->pa[w->set[dense[t]]];
    for (j = 0; j < NU_; ++j) w->dz[j] -= l0 * p0[j];
  }
}

/* Solve the QP of the linearisation; the step in w->dz, its multipliers in w->mu_qp.
 * The working set starts as the rows with w->mu > 0 and the ellipse rows that the
 * unconstrained step violates. With factored, w->hinv and w->hinv_s already hold the
 * inverse of the Hessian (a previous solve's). Returns 1 on success, -1 if H is not
 * positive definite, 0 if the QP failed. */
static int solve_qp(const enmpc_params_t* q, enmpc_work_t* w, int factored, int* changes) {
  int i, t, iter;
  const enmpc_real tol = ER(1e4) * ENMPC_EPS;
  if (!factored) {
    if (!cholesky(w)) return -1;
    invert(w);
  }
  for (i = 0; i < NC_; ++i) w->norm[i] = ER(-1.0); /* computed where needed (row_norm) */
  for (i = 0; i < NU_; i += 2) { /* d0 = -H^-1 g, two rows per pass (each g_c loaded once) */
    const enmpc_real *h0 = w->hinv[i], *h1 = w->hinv[i + 1], *g = w->grad;
    enmpc_real acc0 = ER(0.0), acc1 = ER(0.0);
    for (t = 0; t < NU_; ++t) {
      acc0 -= h0[t] * g[t];
      acc1 -= h1[t] * g[t];
    }
    w->d0[i] = acc0;
    w->d0[i + 1] = acc1;
  }
  for (i = NU_; i < NZ_; ++i) w->d0[i] = -w->grad[i] * w->hinv_s[i - NU_];
  w->n_set = w->n_lead = 0;
  for (i = 0; i < NC_; ++i) w->have_m[i] = w->in_set[i] = 0;
  w->n_hsv = 1; /* H^-1 sv_k computed as the rows need them (sensitivities) */
  for (t = 0; t < NC_; ++t) {
    /* the slack bounds first (their factor rows are then short, and the other rows'
     * start past them, factor_row); and a slack at zero starts with its bound (the
     * cold start's ten s >= 0 rows, which the QP would otherwise add one at a time) */
    i = t < N_ ? 3 * N_ + t : t - N_;
    if (w->mu[i] > ER(0.0) || (i >= 3 * N_ && w->c[i] >= ER(0.0)))
      (void)add_row(w, i); /* (a zero row is dependent: add_row refuses it) */
  }
  /* and the voltage ellipse's rows that the unconstrained step violates: at a load step
   * they enter one at a time otherwise, a multiplier solve, a primal point and a check
   * of every row each (case 2's step: ten); a row that is not needed leaves at zero at the
   * first multiplier solve, together with the others at zero (remove_rows) */
  for (i = N_; i < 2 * N_; ++i)
    if (!w->in_set[i] && row_dot(w, i, w->d0) + w->c[i] > ER(0.0)) (void)add_row(w, i);
  for (iter = 0; iter < q->max_qp_iter; ++iter) {
    int block = -1, worst = -1;
    enmpc_real step = ER(1.0), most = tol;
    set_multipliers(w);
    for (t = 0; t < w->n_set; ++t)
      if (w->lam_new[t] < ER(0.0)) {
        enmpc_real ratio = w->lam[t] / (w->lam[t] - w->lam_new[t]);
        if (ratio < step || block < 0) {
          step = ratio;
          block = t;
        }
      }
    if (block >= 0) { /* a multiplier would turn negative: step to it, drop its row */
      int drop[NZ_] = {0};
      for (t = 0; t < w->n_set; ++t) w->lam[t] += step * (w->lam_new[t] - w->lam[t]);
      drop[block] = 1;
      if (step == ER(0.0)) /* a zero step: every row at zero that would turn negative */
        for (t = 0; t < w->n_set; ++t)
          if (w->lam[t] == ER(0.0) && w->lam_new[t] < ER(0.0)) drop[t] = 1;
      for (t = 0; t < w->n_set; ++t) *changes += drop[t];
      remove_rows(w, drop);
      continue;
    }
    for (t = 0; t < w->n_set; ++t) w->lam[t] = w->lam_new[t];
    primal(w);
    for (i = 0; i < NC_; ++i) {
      enmpc_real viol;
      if (w->in_set[i]) continue;
      viol = row_dot(w, i, w->dz) + w->c[i];
      if (!(viol > ER(0.0)) || !(row_norm(w, i) > ER(0.0))) continue; /* met, or no row */
      viol /= w->norm[i];
      if (viol > most) {
        most = viol;
        worst = i;
      }
    }
    if (worst < 0) {
      for (i = 0; i < NC_; ++i) w->mu_qp[i] = ER(0.0);
      for (t = 0; t < w->n_set; ++t) w->mu_qp[w->set[t]] = w->lam[t];
      return 1;
    }
    if (!add_row(w, worst) && !add_dependent(w, worst)) break;
    ++*changes;
  }
  /* cut by the bound (or a dependent set): the working set's multipliers, dual feasible,
   * for the next QP to start from; a row just added (multiplier 0) marked by the
   * smallest positive one, so that the next QP starts with it too */
  for (i = 0; i < NC_; ++i) w->mu_qp[i] = ER(0.0);
  for (t = 0; t < w->n_set; ++t)
    w->mu_qp[w->set[t]] = w->lam[t] > ENMPC_EPS ? w->lam[t] : ENMPC_EPS;
  return 0;
}

/* Whether the load's power, the speed or the bus voltage moved by more than
 * ENMPC_EVENT_STEP (of the machine's power at I_peak, of the speed, of the voltage) since
 * the Hessian in the factor was computed: an event, whose first step needs a fresh one. */
static int event(const enmpc_params_t* q, const enmpc_real* p, const enmpc_work_t* w) {
  const enmpc_real scale = ER(1.5) * p[3] * q->lambda_m * q->i_peak;
  const enmpc_real dp = p[0] * p[2] - w->p_factor[0] * w->p_factor[2];
  const enmpc_real dw = p[3] - w->p_factor[3], dv = p[0] - w->p_factor[0];
  const enmpc_real e = ER(ENMPC_EVENT_STEP);
  return !(dp * dp <= e * e * scale * scale && dw * dw <= e * e * p[3] * p[3] &&
           dv * dv <= e * e * p[0] * p[0]);
}

/* A start without multipliers is a cold start. The real-time iteration carries its
 * start's error into the next calls, so it starts every cold start from one guess of
 * its own, whatever the caller's: at every stage the currents of the demanded power on
 * the i_d = 0 axis, i_q = -(v_dc i_L + v_dc^2/R) / (1.5 omega lambda_m) clipped to I_peak,
 * slacks 0 (the exported controller's guess; the Python controller's static optimum
 * would otherwise leave the two runs apart after every restart). Without a usable
 * measurement the caller's guess stays. */
static void cold_start(const enmpc_params_t* q, const enmpc_real* p, const enmpc_real* lam_w0,
                       const enmpc_real* lam_g0, enmpc_work_t* w) {
  enmpc_real i_q;
  int i, k;
  for (i = 0; i < ENMPC_NW; ++i)
    if (lam_w0[i] != ER(0.0) || lam_g0[i] != ER(0.0)) return;
  if (!(p[3] > ER(0.0) && p[0] > ER(0.0) && finite(p[2]))) return;
  i_q = -(p[0] * p[2] + p[0] * p[0] / q->R_bus) / (ER(1.5) * p[3] * q->lambda_m);
  if (i_q > q->i_peak) i_q = q->i_peak;
  if (i_q < -q->i_peak) i_q = -q->i_peak;
  for (k = 0; k < N_; ++k) {
    w->z[2 * k] = ER(0.0);
    w->z[2 * k + 1] = i_q;
    w->z[NU_ + k] = ER(0.0);
  }
}

/* ---- the SQP ---- */

int enmpc_solve(const enmpc_params_t* q, const enmpc_real p[ENMPC_NP], const enmpc_real* w0,
                const enmpc_real* lam_w0, const enmpc_real* lam_g0, enmpc_real* w_out,
                enmpc_real* lam_w, enmpc_real* lam_g, enmpc_work_t* w, enmpc_stats_t* st) {
  enmpc_real f = ER(0.0), pr = ER(0.0), du = ER(0.0);
  const enmpc_real tol_pr = q->tol_pr > ENMPC_TOL_PR_MIN ? q->tol_pr : ENMPC_TOL_PR_MIN;
  const enmpc_real tol_du = q->tol_du > ENMPC_TOL_DU_MIN ? q->tol_du : ENMPC_TOL_DU_MIN;
  int i, k, rc, status = ENMPC_MAX_ITER;
  st->iterations = 0;
  st->qp_iterations = 0;
  st->gauss_newton = 0;
  st->qp_cut = 0;
  st->limited = 0;
  if (!w->structured) { /* once per work memory (zeroed by its owner) */
    structure(w);
    w->structured = 1;
  }
  for (k = 0; k < N_; ++k) { /* read the start (the NLP's layout) before writing */
    enmpc_real mu_s = -lam_w0[5 * k + 2];
    w->z[2 * k] = w0[5 * k];
    w->z[2 * k + 1] = w0[5 * k + 1];
    w->z[NU_ + k] = w0[5 * k + 2] > ER(0.0) ? w0[5 * k + 2] : ER(0.0);
    w->mu[k] = lam_g0[5 * k] > ER(0.0) ? lam_g0[5 * k] : ER(0.0);
    w->mu[N_ + k] = lam_g0[5 * k + 1] > ER(0.0) ? lam_g0[5 * k + 1] : ER(0.0);
    w->mu[2 * N_ + k] = lam_g0[5 * k + 4] > ER(0.0) ? lam_g0[5 * k + 4] : ER(0.0);
    w->mu[3 * N_ + k] = mu_s > ER(0.0) ? mu_s : ER(0.0);
  }
  if (q->rti) cold_start(q, p, lam_w0, lam_g0, w);
  for (i = 0; i < ENMPC_NP; ++i)
    if (!finite(p[i])) status = ENMPC_NOT_FINITE;
  for (i = 0; i < NZ_; ++i)
    if (!finite(w->z[i])) status = ENMPC_NOT_FINITE;
  if (status != ENMPC_NOT_FINITE && q->rti) {
    /* the real-time iteration: one Gauss-Newton QP from the start (the last answer), its
     * step taken whole; a start within the tolerances is returned as it is */
    f = linearize(q, p, w);
    kkt(w, &pr, &du);
    if (!finite(f + pr + du)) {
      status = ENMPC_NOT_FINITE;
    } else {
      /* the step is taken from a start within the tolerances too: every call contracts
       * towards the solution, so two runs that started apart (the C's and Python's cold
       * starts) become the same run instead of each resting where it met them */
      const int met = pr <= tol_pr && du <= tol_du;
      int qp;
      if (w->factor_kept && w->h_age + 1 < q->hessian_every && !event(q, p, w)) {
        qp = solve_qp(q, w, 1, &st->qp_iterations);
        w->h_age++;
      } else {
        hessian(q, p, w, 0);
        qp = solve_qp(q, w, 0, &st->qp_iterations);
        w->h_age = 0;
        for (i = 0; i < 4; ++i) w->p_factor[i] = p[i];
      }
      w->factor_kept = qp == 1;
      if (qp == 1) {
        enmpc_real moved = ER(0.0);
        for (i = 0; i < NZ_; ++i) w->z[i] += w->dz[i];
        for (i = 0; i < NC_; ++i) w->mu[i] = w->mu_qp[i];
        for (i = 0; i < NU_; ++i)
          if (!(w->dz[i] * w->dz[i] <= moved)) moved = w->dz[i] * w->dz[i];
        /* a large step (an event): the next call refreshes the Hessian */
        if (!(moved <= ER(ENMPC_EVENT_STEP * ENMPC_EVENT_STEP) * q->i_peak * q->i_peak))
          w->h_age = q->hessian_every;
        st->iterations = 1;
        f = evaluate(q, p, w, &pr, &st->limited);
        status = !finite(f + pr) ? ENMPC_NOT_FINITE : met ? ENMPC_CONVERGED : ENMPC_MAX_ITER;
      } else { /* the QP's bound cut it: the start, its u_0 pulled into the limits below,
                * and the QP's working set, which the next call's QP continues */
        st->qp_cut = 1;
        if (qp == 0)
          for (i = 0; i < NC_; ++i) w->mu[i] = w->mu_qp[i];
        f = evaluate(q, p, w, &pr, &st->limited);
        status = !finite(f + pr) ? ENMPC_NOT_FINITE : met ? ENMPC_CONVERGED : ENMPC_MAX_ITER;
      }
    }
  } else if (status != ENMPC_NOT_FINITE) {
    for (;;) {
      f = linearize(q, p, w);
      kkt(w, &pr, &du);
      if (!finite(f + pr + du)) {
        status = ENMPC_NOT_FINITE;
        break;
      }
      if (pr <= tol_pr && du <= tol_du) {
        status = ENMPC_CONVERGED;
        break;
      }
      if (st->iterations >= q->max_iter) {
        status = ENMPC_MAX_ITER;
        break;
      }
      if (st->iterations == 0 && w->factor_kept) {
        /* the first iteration of a solve uses the last QP's Hessian factor (the
         * problem moves little in 0.5 ms; measured: the same iteration counts on case 1,
         * 43 k instead of 74 k instructions for a one-iteration step on a Cortex-M7);
         * the next iterations, if needed, compute it anew */
        rc = solve_qp(q, w, 1, &st->qp_iterations);
      } else {
        hessian(q, p, w, 1);
        rc = solve_qp(q, w, 0, &st->qp_iterations);
        if (rc < 0) { /* the exact Hessian is not convex here: Gauss-Newton */
          st->gauss_newton++;
          hessian(q, p, w, 0);
          rc = solve_qp(q, w, 0, &st->qp_iterations);
        }
      }
      w->factor_kept = rc == 1;
      if (rc != 1) {
        status = ENMPC_QP_FAILED;
        break;
      }
      for (i = 0; i < NZ_; ++i) w->z[i] += w->dz[i];
      for (i = 0; i < NC_; ++i) w->mu[i] = w->mu_qp[i];
      st->iterations++;
    }
  }
  /* cut by the iteration bound: the first input is applied, so it must lie within the
   * current circle and the voltage ellipse at the measured v_dc (the later stages are
   * the next solve's start) */
  if (!q->rti) st->limited = 0; /* a real-time iteration has set it (evaluate) */
  if (status == ENMPC_MAX_ITER && !enmpc_applicable(q, p, w->z, ER(1e-6))) {
    st->limited = 1;
    (void)enmpc_limit(q, p, w->z);
  }
  if (status == ENMPC_NOT_FINITE) w->factor_kept = 0;
  st->status = status;
  st->pr_inf = pr;
  st->du_inf = du;
  st->objective = f;
  for (k = 0; k < N_; ++k) {
    w_out[5 * k] = w->z[2 * k];
    w_out[5 * k + 1] = w->z[2 * k + 1];
    w_out[5 * k + 2] = w->z[NU_ + k];
    w_out[5 * k + 3] = w->v[k + 1];
    w_out[5 * k + 4] = w->e[k + 1];
    for (i = 0; i < 5; ++i) lam_w[5 * k + i] = lam_g[5 * k + i] = ER(0.0);
    lam_w[5 * k + 2] = -w->mu[3 * N_ + k];
    lam_g[5 * k] = w->mu[k];
    lam_g[5 * k + 1] = w->mu[N_ + k];
    lam_g[5 * k + 4] = w->mu[2 * N_ + k];
  }
  return status;
}

int enmpc_applicable(const enmpc_params_t* q, const enmpc_real p[ENMPC_NP],
                     const enmpc_real u[2], enmpc_real tol) {
  return inside(q, p, p[0], u, tol);
}

int enmpc_limit(const enmpc_params_t* q, const enmpc_real p[ENMPC_NP], enmpc_real u[2]) {
  return pull(q, p, p[0], u);
}

void enmpc_layout(long out[4]) {
  out[0] = (long)sizeof(enmpc_params_t);
  out[1] = (long)sizeof(enmpc_work_t);
  out[2] = (long)sizeof(enmpc_real);
  out[3] = (long)ENMPC_N;
}

/* For the tests (ENMPC_TEST_HOOKS): the linearisation at z with multipliers mu: the
 * objective, the gradient of the Lagrangian and the Hessian (mode 1 Gauss-Newton, 2 exact). */
#ifdef ENMPC_TEST_HOOKS
void enmpc_debug_linearize(const enmpc_params_t* q, const enmpc_real* p, const enmpc_real* z,
                           const enmpc_real* mu, int mode, enmpc_work_t* w, enmpc_real* f,
                           enmpc_real* lgrad, enmpc_real* h) {
  int i, j;
  structure(w);
  for (i = 0; i < NZ_; ++i) w->z[i] = z[i];
  for (i = 0; i < NC_; ++i) w->mu[i] = mu[i];
  *f = linearize(q, p, w);
  if (mode) hessian(q, p, w, mode == 2);
  for (j = 0; j < NZ_; ++j) {
    lgrad[j] = w->grad[j];
    for (i = 0; i < NC_; ++i)
      if ((j >= w->lo[i] && j < w->hi[i]) || j == w->si[i]) lgrad[j] += mu[i] * w->a[i][j];
  }
  for (i = 0; i < NZ_; ++i)
    for (j = 0; j < NZ_; ++j) {
      const int hi = i > j ? i : j, lo = i > j ? j : i;
      h[i * NZ_ + j] = (hi >= NU_ && lo != hi) ? ER(0.0) : w->h[hi][lo]; /* s: diagonal */
    }
}

/* The Gauss-Newton QP at z with multipliers mu (its working set's start), solved: its data
 * (h full, g, a dense with zeros outside each row's structure, c) into the out arrays
 * and its step and multipliers into dz, mu_qp. With kept, the QP is solved on the inverse
 * the last call left in w (the real-time iteration's kept factor): h is then not written.
 * Returns solve_qp's code. */
int enmpc_debug_qp(const enmpc_params_t* q, const enmpc_real* p, const enmpc_real* z,
                   const enmpc_real* mu, int kept, enmpc_work_t* w, enmpc_real* h,
                   enmpc_real* g, enmpc_real* a, enmpc_real* c, enmpc_real* dz,
                   enmpc_real* mu_qp) {
  int i, j, changes = 0, rc;
  structure(w);
  w->structured = 1;
  for (i = 0; i < NZ_; ++i) w->z[i] = z[i];
  for (i = 0; i < NC_; ++i) w->mu[i] = mu[i];
  (void)linearize(q, p, w);
  if (!kept) {
    hessian(q, p, w, 0);
    for (i = 0; i < NZ_; ++i)
      for (j = 0; j < NZ_; ++j) {
        const int hi = i > j ? i : j, lo = i > j ? j : i;
        h[i * NZ_ + j] = (hi >= NU_ && lo != hi) ? ER(0.0) : w->h[hi][lo];
      }
  }
  for (i = 0; i < NZ_; ++i) g[i] = w->grad[i];
  for (i = 0; i < NC_; ++i) {
    c[i] = w->c[i];
    for (j = 0; j < NZ_; ++j)
      a[i * NZ_ + j] = (j >= w->lo[i] && j < w->hi[i]) || j == w->si[i] ? w->a[i][j] : ER(0.0);
  }
  rc = solve_qp(q, w, kept, &changes);
  for (i = 0; i < NZ_; ++i) dz[i] = w->dz[i];
  for (i = 0; i < NC_; ++i) mu_qp[i] = w->mu_qp[i];
  return rc;
}
#endif
