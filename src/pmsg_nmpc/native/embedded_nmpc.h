/* embedded_nmpc.h: the NMPC's NLP (control/nmpc/formulation.py) solved by a small SQP
 * made for a controller board: single shooting (the states eliminated: 3N variables
 * u_0..u_N-1, s_1..s_N), a Gauss-Newton Hessian plus the constraints' convex curvature,
 * and a dense dual active-set QP solver warm-started with the last active set. No heap,
 * no recursion, <math.h> (sqrt) only; every array has a size fixed at compile time.
 *
 * Two schemes (enmpc_params_t.rti): the real-time iteration (1, the board's): every call
 * linearises at its start (the last answer), solves one Gauss-Newton QP and returns the
 * full step, its slacks raised to cover the bus rows and every input pulled into the
 * circle and the ellipse at its predicted voltage; the Hessian's factor is kept for
 * hessian_every calls unless the load, the speed or v_dc moves (an event). Or SQP
 * iterations to the tolerances (0: the reference the host compares against).
 *
 * Precision: ENMPC_REAL is double (default) or float. Horizon: ENMPC_N (default 10).
 *
 * The interface uses the NLP's multiple-shooting layout (variables u_0 | s_1 x_1 u_1 | ...
 * | s_N x_N, rows circle, ellipse, two dynamics rows, bus row per stage), so a solution
 * is a start of the CasADi backends and the other way round; the dynamics rows'
 * multipliers are not used (written 0). */
#ifndef EMBEDDED_NMPC_H
#define EMBEDDED_NMPC_H

#ifndef ENMPC_REAL
#ifdef CTRL_FLOAT /* the exported controller's precision */
#define ENMPC_REAL CTRL_FLOAT
#else
#define ENMPC_REAL double
#endif
#endif
#ifndef ENMPC_N
#define ENMPC_N 10
#endif

typedef ENMPC_REAL enmpc_real;

#define ENMPC_NZ (3 * ENMPC_N)  /* condensed variables: u (2N), then s (N) */
#define ENMPC_NC (4 * ENMPC_N)  /* rows: circle (N), ellipse (N), bus (N), s >= 0 (N) */
#define ENMPC_NW (5 * ENMPC_N)  /* the NLP's variables */
#define ENMPC_NG (5 * ENMPC_N)  /* the NLP's constraints */
#define ENMPC_NP 9              /* the NLP's parameters */

/* Return codes (enmpc_stats_t.status). */
#define ENMPC_CONVERGED 0
#define ENMPC_MAX_ITER 1   /* the iteration bound cut the solve: the latest iterate (every
                            * real-time iteration whose start was not within the
                            * tolerances) */
#define ENMPC_QP_FAILED 2  /* a QP hit its bound or a dependent active set */
#define ENMPC_NOT_FINITE 3 /* a parameter or an iterate not finite */

/* The problem data (formulation.build_problem), SI units. */
typedef struct {
  enmpc_real T_s, C, R_bus, v_ref;      /* s, F, Ohm, V */
  enmpc_real q_v, q_e, r_d, r_q;        /* weights: 1/V^2, 1/(V s)^2, 1/A^2 */
  enmpc_real rho1, rho2;                /* slack penalties: 1/V, 1/V^2 */
  enmpc_real margin, lag;               /* voltage margin (-), current-loop lag (s) */
  enmpc_real L_d, L_q, lambda_m, r_s;   /* H, H, V s, Ohm */
  enmpc_real i_peak;                    /* A */
  enmpc_real v_centre, v_half;          /* V: (v_min + v_max)/2, (v_max - v_min)/2 */
  enmpc_real tol_pr, tol_du;            /* scaled rows; stationarity of the cost */
  int max_iter, max_qp_iter;            /* SQP iterations (QPs), QP active-set changes */
  int rti;                              /* 1: one QP per call (real-time iteration) */
  int hessian_every;                    /* rti: calls a Gauss-Newton Hessian is kept */
} enmpc_params_t;

typedef struct {
  int status;         /* ENMPC_CONVERGED, ... */
  int iterations;     /* QPs solved */
  int qp_iterations;  /* active-set changes over all QPs */
  enmpc_real pr_inf;  /* largest violation of a (scaled) row at the returned iterate */
  enmpc_real du_inf;  /* largest |gradient of the Lagrangian| at the returned iterate */
  enmpc_real objective;
  int limited;        /* 1: cut by the iteration bound with u_0 outside the limits, which
                       * was pulled back into them (enmpc_limit) */
  int gauss_newton;   /* iterations whose exact Hessian was not convex (Gauss-Newton) */
  int qp_cut;         /* 1: the QP's bound cut the real-time iteration (the start
                       * returned, u_0 within the limits) */
} enmpc_stats_t;

/* Work memory of a solve (57 kB in double for N = 10; one per controller), zeroed
 * by its owner before the first solve (a static object, or memset). */
typedef struct {
  /* the rows' structure and the working set first: short offsets for a board's loads */
  int lo[ENMPC_NC], hi[ENMPC_NC], si[ENMPC_NC]; /* the rows' structure */
  int sens[ENMPC_NC]; /* k > 0: the row's entries before 2k are scale_i sv_k */
  int have_m[ENMPC_NC], in_set[ENMPC_NC], set[ENMPC_NZ], n_set;
  int first[ENMPC_NZ]; /* the first nonzero of each row of chol */
  int n_lead;          /* the working set's leading slack bounds */
  int n_hsv;           /* hsv holds H^-1 sv_k for 0 < k < n_hsv */
  int lp_on[ENMPC_N];
  int factor_kept;     /* hinv, hinv_s hold the inverse of the last QP's Hessian */
  int h_age;           /* rti: calls since that factor was computed */
  int structured;      /* lo, hi, si, sens are set */
  enmpc_real p_factor[4]; /* rti: v_dc, e_int, i_L, omega_r when it was computed */
  enmpc_real z[ENMPC_NZ], mu[ENMPC_NC], dz[ENMPC_NZ], mu_qp[ENMPC_NC];
  enmpc_real v[ENMPC_N + 1], e[ENMPC_N + 1];
  enmpc_real grad[ENMPC_NZ], c[ENMPC_NC], norm[ENMPC_NC];
  enmpc_real gv[ENMPC_N], dsv[ENMPC_N][4];  /* sv_k+1 = gv_k sv_k + dsv_k (at 2k-2..2k+1) */
  enmpc_real scale[ENMPC_NC];
  /* QP */
  enmpc_real b_set[ENMPC_NC];        /* a_i d0 + c_i of the rows met */
  enmpc_real lam[ENMPC_NZ], lam_new[ENMPC_NZ], rhs[ENMPC_NZ], d0[ENMPC_NZ], y[ENMPC_NZ];
  enmpc_real hinv_s[ENMPC_N];                /* H^-1, the slacks' (diagonal) */
  enmpc_real sv[ENMPC_N + 1][2 * ENMPC_N], se[ENMPC_N + 1][2 * ENMPC_N];
  enmpc_real lp[ENMPC_N][2 * ENMPC_N]; /* gradients of the low points below v* */
  enmpc_real h[ENMPC_NZ][ENMPC_NZ];
  enmpc_real a[ENMPC_NC][ENMPC_NZ];
  enmpc_real hinv[2 * ENMPC_N][2 * ENMPC_N]; /* H^-1, the inputs' block (full) */
  enmpc_real pa[ENMPC_NC][ENMPC_NZ]; /* H^-1 a_i of the rows met (and H^-1's scratch) */
  enmpc_real hsv[ENMPC_N + 1][2 * ENMPC_N]; /* H^-1 sv_k (sensitivities()) */
  enmpc_real gram[ENMPC_NZ][ENMPC_NZ], chol[ENMPC_NZ][ENMPC_NZ];
} enmpc_work_t;

/* Solve from (w0, lam_w0, lam_g0) (the NLP's layout; the states of w0 are not read:
 * single shooting recomputes them) for the parameters p (v_dc, e_int, i_L, omega_r,
 * kappa, i_d*_-1, i_q*_-1, i_d°, i_q°); writes the iterate it stops at into w, lam_w,
 * lam_g (which may be w0, lam_w0, lam_g0). Returns stats->status. */
int enmpc_solve(const enmpc_params_t* prm, const enmpc_real p[ENMPC_NP],
                const enmpc_real* w0, const enmpc_real* lam_w0, const enmpc_real* lam_g0,
                enmpc_real* w, enmpc_real* lam_w, enmpc_real* lam_g, enmpc_work_t* work,
                enmpc_stats_t* stats);

/* Whether u = (i_d, i_q) lies in the current circle and the voltage ellipse of stage 0
 * (the measured v_dc of p), to the relative tolerance tol. */
int enmpc_applicable(const enmpc_params_t* prm, const enmpc_real p[ENMPC_NP],
                     const enmpc_real u[2], enmpc_real tol);

/* u pulled back, along the segment to a point inside both limits (on the d axis: the
 * current that cancels the magnet's flux, within the circle), to the last point within
 * them (the nearer root of the circle's and the ellipse's quadratic along the segment);
 * returns 0 if no point of the d axis is inside (then u is the d-axis point), 1
 * otherwise. */
int enmpc_limit(const enmpc_params_t* prm, const enmpc_real p[ENMPC_NP], enmpc_real u[2]);

/* sizeof(enmpc_params_t), sizeof(enmpc_work_t), sizeof(enmpc_real), ENMPC_N: for a binding
 * to check its layout. */
void enmpc_layout(long out[4]);

#endif /* EMBEDDED_NMPC_H */
