/* current_law.h: one sample of the inner dq current controller, the one C source of the
 * law (its readable definition is control/current_loop/controller.py
 * CurrentController._step_python; the floating-point operations are the same, in the
 * same order).
 *
 * Used twice: the simulator's compiled kernels (native/kernels.c, LAW_REAL double, the
 * parameters filled from Python through ctypes) and the exported controller (ctrl.h
 * includes it with LAW_REAL = CTRL_FLOAT; ctrl_params.h bakes the gains as a static const
 * current_law_gains_t, ctrl.c computes the per-speed model). C99 with <math.h> only.
 *
 * LAW_REAL is the precision of the law: the token double (default) or float, which also
 * picks sqrt/hypot/cos/sin or sqrtf/hypotf/cosf/sinf. Constants are float literals (exact
 * in both). */
#ifndef CURRENT_LAW_H
#define CURRENT_LAW_H

#include <math.h>

#ifndef LAW_REAL
#define LAW_REAL double
#endif
#define LAW_PASTE_(a, b) a##b
#define LAW_PASTE(a, b) LAW_PASTE_(a, b)
#define LAW_REAL_IS_float 1
#define LAW_REAL_IS_double 2
#if LAW_PASTE(LAW_REAL_IS_, LAW_REAL) == 1
#define LAW_SQRT sqrtf
#define LAW_HYPOT hypotf
#define LAW_COS cosf
#define LAW_SIN sinf
#elif LAW_PASTE(LAW_REAL_IS_, LAW_REAL) == 2
#define LAW_SQRT sqrt
#define LAW_HYPOT hypot
#define LAW_COS cos
#define LAW_SIN sin
#else
#error "LAW_REAL must be float or double"
#endif

/* The reference governor's share of the circle at any current (GOVERN_BEYOND of
 * controller.py, 1.2 as the same double there): a reference far beyond the voltage limit
 * otherwise saturates the loop so deeply that i_d runs past I_peak within a few samples. */
#define CURRENT_LAW_V_BEYOND ((LAW_REAL)6.0f / (LAW_REAL)5.0f)

/* The designed gains, per axis j (0: d, 1: q). */
typedef struct {
  LAW_REAL a[2];       /* -: per-axis model i(k+1) = a i(k) + b u(k) */
  LAW_REAL b[2];       /* A/V */
  LAW_REAL hold[2];    /* V/A: (1 - a)/b, the u that holds a current */
  LAW_REAL l_i[2];     /* -: observer gain on the current */
  LAW_REAL l_delta[2]; /* -: observer gain on the disturbance */
  LAW_REAL T[2];       /* V/A: reference feed-forward */
  LAW_REAL k_i[2];     /* V/A: state feedback on the filtered current */
  LAW_REAL k_u[2];     /* V/V: on the delay state (0 without delay) */
  LAW_REAL d_max;      /* -: modulation circle |d| <= d_max */
  /* The reference governor (CurrentController._governed): from a reference or a
   * filtered current of i_govern on, a reference whose holding voltage exceeds v_govern
   * of the modulator's circle has its q current reduced until it does not; below
   * i_govern the same with CURRENT_LAW_V_BEYOND in place of v_govern. */
  LAW_REAL i_govern; /* A */
  LAW_REAL v_govern; /* - */
  /* Dead-time compensation (CurrentController._compensation_duty): each phase's duty
   * gains dt_comp times the mean of clamp(i_x / dt_band, -1, 1) at its two PWM edges
   * (current_law_phase_signs); 0: none. */
  LAW_REAL dt_comp; /* -: (2/3) 2 t_d / T_s, a phase's average duty error, Park's 2/3 */
  LAW_REAL dt_band; /* A: below it a phase's compensation falls linearly to zero */
  /* Device-drop compensation (CurrentController._compensation_duty): each phase's duty
   * gains drop_comp / (v_dc / 2) times the same clamp; 0: none. */
  LAW_REAL drop_comp; /* V: (2/3) v_0, a phase's conduction drop, Park's 2/3 */
  int delay;        /* 1: the duty acts one sample later, 0: at once */
} current_law_gains_t;

/* The model at the current speed (design.coupled_zoh_model, design.decoupling_matrices):
 * i(k+1) = phi i(k) + gamma (v(k) + e), decoupling v = d_u u + d_x i_pred + v_0; and what
 * the bridge compensation predicts the phase currents at the PWM edges with: the speed
 * omega (rad/s), ripple = (2/3)(T_s/4)/L_d, (2/3)(T_s/4)/L_q (A/V: the dq current a
 * quarter period of a leg's volt-seconds against its average moves, per volt, Park's 2/3
 * in it) and quarter_t = T_s/4 (s). */
typedef struct {
  LAW_REAL phi[2][2], gamma[2][2], e[2], d_u[2][2], d_x[2][2], v_0[2];
  LAW_REAL omega, ripple[2], quarter_t;
} current_law_model_t;

/* The law's state between samples. */
typedef struct {
  LAW_REAL prior[2];     /* A: observer's prediction for this sample */
  LAW_REAL delta[2];     /* A: disturbance estimate (current change per sample) */
  LAW_REAL d_applied[2]; /* -: duty being applied now */
  LAW_REAL theta;        /* rad: set by the caller, the angle the next duty is modulated at */
  LAW_REAL comp[2];      /* -: the dead-time compensation held in d_applied */
  int saturated;         /* 1 if the last duty was limited */
} current_law_state_t;

/* What both passes of the compensation share at one sample (current_law_edges): the
 * phases' axes at the modulation angle theta, the predicted currents along them and their
 * turn with the rotor, the PWM ripple's coupling from each leg into each phase's current
 * and the rotor's turn in a quarter period. */
typedef struct {
  LAW_REAL cs[3], sn[3]; /* -: cos and sin of theta, theta - 2 pi/3, theta + 2 pi/3 */
  LAW_REAL ix[3];        /* A: the predicted current along each phase's axis */
  LAW_REAL di[3];        /* A/rad: its derivative in the angle */
  /* A: phase x's current ripple per quarter period leg y is high beyond its average,
   * 2 (k_d cs_x cs_y + k_q sn_x sn_y) with k = the ripple gain times v_dc/2 (symmetric) */
  LAW_REAL ripple[3][3];
  LAW_REAL turn; /* rad: omega T_s/4 */
} current_law_edges_t;

/* How long (quarter periods) a leg high on [0, c) and [r, f) (leg = c, r, f) has been
 * high u quarter periods after the carrier peak, for u in [0, 2] (a rising edge, the
 * sample: f >= 2, the falling edge at 3 + d_y or later) and for v in [2, 4] (a falling
 * edge: c <= t_d < 2). */
static inline LAW_REAL current_law_high_early(const LAW_REAL leg[3], LAW_REAL u) {
  LAW_REAL high = u < leg[0] ? u : leg[0], on = u - leg[1];
  return on > 0.0f ? high + on : high;
}

static inline LAW_REAL current_law_high_late(const LAW_REAL leg[3], LAW_REAL v) {
  LAW_REAL on = (v < leg[2] ? v : leg[2]) - leg[1];
  return on > 0.0f ? leg[0] + on : leg[0];
}

/* The compensation's shared part at the predicted currents i (A), the modulation angle
 * theta (its cosine co and sine si) and half the bus voltage half_vdc (V). The
 * ripple's coupling: a leg's volt-seconds against its average, 2 (high(u) - p u) quarter
 * periods of v_dc/2 (p its share of the period high), move the dq current by k_d and k_q
 * per unit along the leg's axis (amplitude-invariant Park, its 2/3 in the gains); phase
 * x sees that along its own axis. */
static inline void current_law_edges(const current_law_model_t* m, const LAW_REAL i[2],
                                     LAW_REAL co, LAW_REAL si, LAW_REAL half_vdc,
                                     current_law_edges_t* e) {
  LAW_REAL r3 = 0.5f * LAW_SQRT(3.0f);
  LAW_REAL k_d = 2.0f * (m->ripple[0] * half_vdc), k_q = 2.0f * (m->ripple[1] * half_vdc);
  LAW_REAL kc[3], ks[3];
  int x, y;
  e->cs[0] = co;
  e->sn[0] = si;
  e->cs[1] = -0.5f * co + r3 * si; /* cos(theta - 2 pi/3) */
  e->sn[1] = -0.5f * si - r3 * co; /* sin(theta - 2 pi/3) */
  e->cs[2] = -0.5f * co - r3 * si; /* cos(theta + 2 pi/3) */
  e->sn[2] = -0.5f * si + r3 * co; /* sin(theta + 2 pi/3) */
  for (x = 0; x < 3; ++x) {
    e->ix[x] = i[0] * e->cs[x] - i[1] * e->sn[x];
    e->di[x] = -(i[0] * e->sn[x]) - i[1] * e->cs[x]; /* d i_x / d theta */
    kc[x] = k_d * e->cs[x];
    ks[x] = k_q * e->sn[x];
  }
  for (x = 0; x < 3; ++x)
    for (y = x; y < 3; ++y) {
      e->ripple[x][y] = kc[x] * e->cs[y] + ks[x] * e->sn[y];
      e->ripple[y][x] = e->ripple[x][y];
    }
  e->turn = m->omega * m->quarter_t;
}

/* The compensation's sums (dq, before its gain) with the duty d (dq) the compensation goes
 * into (its estimate), from the shared part e. A phase loses t_d/2 at each of its two
 * edges against the sign of its current there (docs/current_loop.md), so per phase x the
 * sums take clamp(i_x / dt_band, -1, 1) at its commanded rising and falling edges (t_r =
 * (1 - d_x) T_s/4 and T_s - t_r), along the phase's axis, back to dq. The current at an
 * edge: the predicted current (the sample's, t_s = t_d/2 after the carrier peak, t_d/2 =
 * (3/4) dt_comp T_s/2) turned to the edge's angle (theta is the pulses' centre, T_s/2 +
 * t_s after the peak; cosine and sine to third order, the angle being below 0.1 rad at
 * 11400 rpm), plus the PWM ripple from the sample to the edge: each leg y's volt-seconds
 * against its average, 2 (high_y(u) - p_y u), through e->ripple. For the ripple each leg
 * switches as the bridge does with the sign of its predicted current: against a positive
 * one its rising edge t_d late, against a negative one its falling edge, which past the
 * period's end it carries into the next (the leg high from the peak for t_d - t_on, or
 * the whole low pulse lost where the rising edge comes first: docs/switching.md). With
 * omega = 0, no ripple and no dead time both edges see i_x.
 * The dead time's sums (dead, twice their value: the caller halves the gain) weigh each
 * edge by what the bridge can lose there: a rising edge delayed against a positive
 * current shortens the high pulse by t_d, or takes it whole where it is shorter, (1 +
 * d_x) T_s/2; a falling edge delayed against a negative one lengthens it by t_d, or by the
 * low pulse at the carrier peak, (1 - d_x) T_s/2, which it then takes whole: the loss per
 * t_d is w_h (1 + s_rise)/2 - w_l (1 - s_fall)/2, w = min(1, pulse/t_d) (with both pulses
 * at least t_d long the mean of the two signs), each edge's part along the phase's axis
 * at the rotor's angle when it is lost. The devices' drop (drop) takes the mean of the
 * two signs unweighted, at theta. */
static inline void current_law_phase_signs(const current_law_gains_t* g,
                                           const current_law_edges_t* e, const LAW_REAL d[2],
                                           LAW_REAL dead[2], LAW_REAL drop[2]) {
  LAW_REAL dx[3], leg[3][3], share[3], at_s[3], lin[3], off[3];
  LAW_REAL sum_c = 0.0f, sum_s = 0.0f, drop_c = 0.0f, drop_s = 0.0f;
  /* (1 +- d_x) times this is a pulse over t_d: T_s/(2 t_d) = 2/(3 dt_comp) */
  LAW_REAL per_t_d = g->dt_comp != 0.0f ? 2.0f / (3.0f * g->dt_comp) : 0.0f;
  LAW_REAL u_s = 1.5f * g->dt_comp; /* t_s = t_d/2 in quarter periods, 2 t_d/T_s */
  LAW_REAL u_d = u_s + u_s;         /* t_d */
  LAW_REAL per_band = 1.0f / g->dt_band, turn_s = e->turn * u_s;
  int x;
  for (x = 0; x < 3; ++x) { /* the phase duties (within the carrier's range), each leg's edges */
    LAW_REAL dd = d[0] * e->cs[x] - d[1] * e->sn[x], rise, fall, carried;
    dx[x] = dd > 1.0f ? 1.0f : (dd < -1.0f ? -1.0f : dd);
    rise = 1.0f - dx[x];
    fall = 3.0f + dx[x];
    carried = 0.0f;
    if (e->ix[x] > 0.0f) {
      rise += u_d;
    } else {
      carried = u_d - rise; /* the last period's falling edge, t_d late */
      carried = carried > 0.0f ? carried : 0.0f;
      fall += u_d;
      fall = fall < 4.0f ? fall : 4.0f;
      if (carried >= rise) { /* the low pulse at the carrier peak lost whole */
        carried = 0.0f;
        rise = 0.0f;
      }
    }
    leg[x][0] = carried;
    leg[x][1] = rise;
    leg[x][2] = fall;
    share[x] = 0.25f * (fall > rise ? carried + (fall - rise) : carried);
  }
  for (x = 0; x < 3; ++x) at_s[x] = current_law_high_early(leg[x], u_s); /* at the sample */
  for (x = 0; x < 3; ++x) { /* phase x's ripple at u: sum_y M_xy high_y(u) - u lin_x - off_x */
    const LAW_REAL* r = e->ripple[x];
    lin[x] = r[0] * share[0] + r[1] * share[1] + r[2] * share[2];
    off[x] = r[0] * at_s[0] + r[1] * at_s[1] + r[2] * at_s[2] - u_s * lin[x];
  }
  for (x = 0; x < 3; ++x) {
    const LAW_REAL* r = e->ripple[x];
    LAW_REAL u = 1.0f - dx[x], v = 4.0f - u; /* the edges, quarter periods after the peak */
    LAW_REAL rise, fall, s_rise, s_fall, w_h, w_l, d_0, d_r, d_f, lost_r, lost_f, a, b;
    /* the rotor's turn from each edge to the pulses' centre, and from where each is lost */
    d_0 = e->turn * (1.0f + dx[x]);
    d_r = d_0 + turn_s;
    d_f = d_0 - turn_s;
    rise = e->ix[x] * (1.0f - 0.5f * d_r * d_r) - e->di[x] * (d_r - d_r * d_r * d_r / 6.0f);
    rise += r[0] * current_law_high_early(leg[0], u) + r[1] * current_law_high_early(leg[1], u) +
            r[2] * current_law_high_early(leg[2], u) - u * lin[x] - off[x];
    fall = e->ix[x] * (1.0f - 0.5f * d_f * d_f) + e->di[x] * (d_f - d_f * d_f * d_f / 6.0f);
    fall += r[0] * current_law_high_late(leg[0], v) + r[1] * current_law_high_late(leg[1], v) +
            r[2] * current_law_high_late(leg[2], v) - v * lin[x] - off[x];
    s_rise = rise * per_band;
    s_rise = s_rise > 1.0f ? 1.0f : (s_rise < -1.0f ? -1.0f : s_rise);
    s_fall = fall * per_band;
    s_fall = s_fall > 1.0f ? 1.0f : (s_fall < -1.0f ? -1.0f : s_fall);
    w_h = (1.0f + dx[x]) * per_t_d;
    w_h = w_h > 1.0f ? 1.0f : w_h;
    w_l = (1.0f - dx[x]) * per_t_d;
    w_l = w_l > 1.0f ? 1.0f : w_l;
    /* what each edge loses (twice), in dq at the rotor's angle when it is lost (t_d/2
     * after the commanded edge, omega (T_s/2 - t_r) before or after the pulses' centre):
     * lost_r at theta - d_0 and -lost_f at theta + d_0 */
    lost_r = w_h * (1.0f + s_rise);
    lost_f = w_l * (1.0f - s_fall);
    a = (lost_r - lost_f) * (1.0f - 0.5f * d_0 * d_0);
    b = (lost_r + lost_f) * (d_0 - d_0 * d_0 * d_0 / 6.0f);
    sum_c += a * e->cs[x] + b * e->sn[x];
    sum_s += a * e->sn[x] - b * e->cs[x];
    drop_c += e->cs[x] * (s_rise + s_fall); /* twice, as dead */
    drop_s += e->sn[x] * (s_rise + s_fall);
  }
  dead[0] = sum_c;
  dead[1] = sum_s;
  drop[0] = drop_c;
  drop[1] = drop_s;
}

/* The compensation's duty (dq) into c from its sums (twice their value, as
 * current_law_phase_signs gives them): the dead time's sums times the duty 2 t_d/T_s the
 * dead time takes from a phase against its current's sign and, with drop_comp, the
 * devices' conduction drop v_0 over half the bus voltage half_vdc (V), per phase along the
 * mean of the same blended signs. */
static inline void current_law_compensation_of(const current_law_gains_t* g,
                                               const LAW_REAL dead[2], const LAW_REAL drop[2],
                                               LAW_REAL half_vdc, LAW_REAL c[2]) {
  LAW_REAL k = 0.5f * g->dt_comp;
  c[0] = k * dead[0];
  c[1] = -(k * dead[1]);
  if (g->drop_comp != 0.0f) {
    k = 0.5f * (g->drop_comp / half_vdc);
    c[0] += k * drop[0];
    c[1] -= k * drop[1];
  }
}

/* The first pass (dq duty into c): the compensation with the duty d being applied, which
 * gives the second pass the estimate of the duty it goes into. What that estimate needs
 * is each edge's weight (a phase duty 0.02 off moves a short pulse's loss by 0.25 us), so
 * the sign is taken once per phase, at the predicted current along its axis (no ripple,
 * no turn: within 0.17 A of the full pass in the docs' table), the edges weighted as in
 * current_law_phase_signs. */
static inline void current_law_compensation_estimate(const current_law_gains_t* g,
                                                     const current_law_edges_t* e,
                                                     const LAW_REAL d[2], LAW_REAL half_vdc,
                                                     LAW_REAL c[2]) {
  LAW_REAL per_t_d = g->dt_comp != 0.0f ? 2.0f / (3.0f * g->dt_comp) : 0.0f;
  LAW_REAL per_band = 1.0f / g->dt_band, dead[2] = {0.0f, 0.0f}, drop[2] = {0.0f, 0.0f};
  int x;
  for (x = 0; x < 3; ++x) {
    LAW_REAL dd = d[0] * e->cs[x] - d[1] * e->sn[x], dx, sign, w_h, w_l, lost;
    dx = dd > 1.0f ? 1.0f : (dd < -1.0f ? -1.0f : dd);
    sign = e->ix[x] * per_band;
    sign = sign > 1.0f ? 1.0f : (sign < -1.0f ? -1.0f : sign);
    w_h = (1.0f + dx) * per_t_d;
    w_h = w_h > 1.0f ? 1.0f : w_h;
    w_l = (1.0f - dx) * per_t_d;
    w_l = w_l > 1.0f ? 1.0f : w_l;
    lost = w_h * (1.0f + sign) - w_l * (1.0f - sign);
    dead[0] += lost * e->cs[x];
    dead[1] += lost * e->sn[x];
    drop[0] += e->cs[x] * (sign + sign);
    drop[1] += e->sn[x] * (sign + sign);
  }
  current_law_compensation_of(g, dead, drop, half_vdc, c);
}

/* The second pass (dq duty into c): the whole compensation with the duty d (dq) it goes
 * into, from the shared part e. */
static inline void current_law_compensation_duty(const current_law_gains_t* g,
                                                 const current_law_edges_t* e,
                                                 const LAW_REAL d[2], LAW_REAL half_vdc,
                                                 LAW_REAL c[2]) {
  LAW_REAL dead[2], drop[2];
  current_law_phase_signs(g, e, d, dead, drop);
  current_law_compensation_of(g, dead, drop, half_vdc, c);
}

/* One step: measured currents y (A), bus voltage v_dc (V), references ref (A), and for
 * the compensation the cosine co and sine si of the modulation angle (s->theta is not
 * read: a caller that has them, as the exported controller's modulation does, saves a
 * cosine and a sine per sample); the duty into d_dq (also s->d_applied) and s updated. */
static inline void current_law_step_at(const current_law_gains_t* g,
                                       const current_law_model_t* m, current_law_state_t* s,
                                       LAW_REAL co, LAW_REAL si, LAW_REAL y_d, LAW_REAL y_q,
                                       LAW_REAL v_dc, LAW_REAL ref_d, LAW_REAL ref_q,
                                       LAW_REAL d_dq[2]) {
  /* max(v_dc, 1.0) as Python's (a NaN passes): guard a dead bus */
  LAW_REAL half_vdc = 0.5f * (1.0f > v_dc ? 1.0f : v_dc);
  LAW_REAL y[2], ref[2], x_f[2], delta[2], i_pred[2], u_eff[2], u_cmd[2], u_hold[2], w[2];
  LAW_REAL du0, du1, h0, h1, g0, g1, v_limit, hh, r2, end0, end1, alpha, v_d, v_q;
  LAW_REAL comp[2] = {0.0f, 0.0f}, d_eff[2];
  int j, dead = g->dt_comp != 0.0f || g->drop_comp != 0.0f;
  y[0] = y_d;
  y[1] = y_q;
  ref[0] = ref_d;
  ref[1] = ref_q;
  /* observer update at k: filtered currents and disturbance estimate */
  for (j = 0; j < 2; ++j) {
    LAW_REAL innovation = y[j] - s->prior[j];
    x_f[j] = s->prior[j] + g->l_i[j] * innovation;
    delta[j] = s->delta[j] + g->l_delta[j] * innovation;
  }
  /* reference governor: h(ref) = M ref + n, the voltage that holds ref */
  {
    int at_limit =
        LAW_HYPOT(x_f[0], x_f[1]) >= g->i_govern || LAW_HYPOT(ref[0], ref[1]) >= g->i_govern;
    LAW_REAL lim = at_limit ? g->v_govern * g->d_max * half_vdc
                            : CURRENT_LAW_V_BEYOND * g->d_max * half_vdc;
    LAW_REAL n0 = -(m->d_u[0][0] * (delta[0] / g->b[0]) + m->d_u[0][1] * (delta[1] / g->b[1]));
    LAW_REAL n1 = -(m->d_u[1][0] * (delta[0] / g->b[0]) + m->d_u[1][1] * (delta[1] / g->b[1]));
    LAW_REAL p0, p1, q0, q1, pp, pq, qq;
    n0 += m->v_0[0];
    n1 += m->v_0[1];
    p0 = (m->d_u[0][0] * g->hold[0] + m->d_x[0][0]) * ref[0] + n0;
    p1 = (m->d_u[1][0] * g->hold[0] + m->d_x[1][0]) * ref[0] + n1;
    q0 = (m->d_u[0][1] * g->hold[1] + m->d_x[0][1]) * ref[1];
    q1 = (m->d_u[1][1] * g->hold[1] + m->d_x[1][1]) * ref[1];
    if ((p0 + q0) * (p0 + q0) + (p1 + q1) * (p1 + q1) > lim * lim) {
      pp = p0 * p0 + p1 * p1;
      pq = p0 * q0 + p1 * q1;
      qq = q0 * q0 + q1 * q1;
      if (pp < lim * lim) /* the one root in (0, 1) of |p + s q| = lim */
        ref[1] *= (-pq + LAW_SQRT(pq * pq + qq * (lim * lim - pp))) / qq;
      else
        ref[1] = 0.0f;
    }
  }
  if (g->delay) {
    /* i_pred: the currents when the new duty takes effect; u_prev: the virtual input the
     * applied voltage amounts to in the per-axis model */
    d_eff[0] = s->d_applied[0];
    d_eff[1] = s->d_applied[1];
    if (dead) { /* the duty being applied holds a compensation */
      d_eff[0] -= s->comp[0];
      d_eff[1] -= s->comp[1];
    }
    w[0] = d_eff[0] * half_vdc + m->e[0];
    w[1] = d_eff[1] * half_vdc + m->e[1];
    for (j = 0; j < 2; ++j)
      i_pred[j] = m->phi[j][0] * x_f[0] + m->phi[j][1] * x_f[1] + m->gamma[j][0] * w[0] +
                  m->gamma[j][1] * w[1] + delta[j];
    for (j = 0; j < 2; ++j) {
      LAW_REAL u_prev = (i_pred[j] - g->a[j] * x_f[j]) / g->b[j];
      u_eff[j] = g->k_i[j] * x_f[j] + g->k_u[j] * u_prev + g->T[j] * ref[j];
    }
  } else {
    for (j = 0; j < 2; ++j) {
      i_pred[j] = x_f[j];
      u_eff[j] = g->k_i[j] * x_f[j] + g->T[j] * ref[j];
    }
  }
  /* the disturbance adds b u_delta = delta to the next current: command u_eff - delta/b */
  for (j = 0; j < 2; ++j) {
    u_cmd[j] = u_eff[j] - delta[j] / g->b[j];
    u_hold[j] = g->hold[j] * i_pred[j] - delta[j] / g->b[j];
  }
  /* voltage = holding part (keeps i_pred, includes the decoupling) + dynamic part */
  du0 = u_cmd[0] - u_hold[0];
  du1 = u_cmd[1] - u_hold[1];
  h0 = m->d_u[0][0] * u_hold[0] + m->d_u[0][1] * u_hold[1] + m->d_x[0][0] * i_pred[0];
  h0 += m->d_x[0][1] * i_pred[1] + m->v_0[0];
  h1 = m->d_u[1][0] * u_hold[0] + m->d_u[1][1] * u_hold[1] + m->d_x[1][0] * i_pred[0];
  h1 += m->d_x[1][1] * i_pred[1] + m->v_0[1];
  g0 = m->d_u[0][0] * du0 + m->d_u[0][1] * du1;
  g1 = m->d_u[1][0] * du0 + m->d_u[1][1] * du1;
  if (dead) { /* the holding voltage includes the dead time's and the devices' error */
    /* its edges are those of the duty it goes into: estimated from the one being
     * applied, then from the command with that compensation */
    LAW_REAL d_est[2];
    current_law_edges_t e;
    current_law_edges(m, i_pred, co, si, half_vdc, &e);
    current_law_compensation_estimate(g, &e, s->d_applied, half_vdc, comp);
    d_est[0] = (h0 + g0) / half_vdc + comp[0];
    d_est[1] = (h1 + g1) / half_vdc + comp[1];
    current_law_compensation_duty(g, &e, d_est, half_vdc, comp);
    h0 += comp[0] * half_vdc;
    h1 += comp[1] * half_vdc;
  }
  v_limit = g->d_max * half_vdc;
  /* the largest alpha in [0, 1] with |h + alpha g| <= v_limit (0 if h is on or outside) */
  hh = h0 * h0 + h1 * h1;
  r2 = v_limit * v_limit;
  end0 = h0 + g0;
  end1 = h1 + g1;
  if (hh >= r2) {
    alpha = 0.0f;
  } else if (end0 * end0 + end1 * end1 <= r2) {
    alpha = 1.0f;
  } else {
    LAW_REAL gg = g0 * g0 + g1 * g1, hg = h0 * g0 + h1 * g1;
    alpha = (-hg + LAW_SQRT(hg * hg + gg * (r2 - hh))) / gg;
  }
  s->saturated = alpha < 1.0f;
  if (alpha > 0.0f) {
    v_d = h0 + alpha * g0;
    v_q = h1 + alpha * g1;
  } else { /* holding alone needs the whole circle: the command shortened radially */
    LAW_REAL magnitude;
    v_d = h0 + g0;
    v_q = h1 + g1;
    magnitude = LAW_HYPOT(v_d, v_q);
    s->saturated = magnitude > v_limit;
    if (s->saturated) {
      v_d *= v_limit / magnitude;
      v_q *= v_limit / magnitude;
    }
  }
  d_dq[0] = v_d / half_vdc;
  d_dq[1] = v_q / half_vdc;
  /* anti-windup: observer and delay state are driven by the duty actually applied */
  s->delta[0] = delta[0];
  s->delta[1] = delta[1];
  s->d_applied[0] = d_dq[0];
  s->d_applied[1] = d_dq[1];
  s->comp[0] = comp[0];
  s->comp[1] = comp[1];
  if (g->delay) {
    s->prior[0] = i_pred[0];
    s->prior[1] = i_pred[1];
  } else {
    w[0] = (d_dq[0] - comp[0]) * half_vdc + m->e[0];
    w[1] = (d_dq[1] - comp[1]) * half_vdc + m->e[1];
    for (j = 0; j < 2; ++j)
      s->prior[j] = m->phi[j][0] * x_f[0] + m->phi[j][1] * x_f[1] + m->gamma[j][0] * w[0] +
                    m->gamma[j][1] * w[1] + delta[j];
  }
}

/* One step with the compensation at the angle s->theta (the caller sets it). */
static inline void current_law_step(const current_law_gains_t* g, const current_law_model_t* m,
                                    current_law_state_t* s, LAW_REAL y_d, LAW_REAL y_q,
                                    LAW_REAL v_dc, LAW_REAL ref_d, LAW_REAL ref_q,
                                    LAW_REAL d_dq[2]) {
  LAW_REAL co = 0.0f, si = 0.0f;
  if (g->dt_comp != 0.0f || g->drop_comp != 0.0f) {
    co = LAW_COS(s->theta);
    si = LAW_SIN(s->theta);
  }
  current_law_step_at(g, m, s, co, si, y_d, y_q, v_dc, ref_d, ref_q, d_dq);
}

#endif /* CURRENT_LAW_H */
