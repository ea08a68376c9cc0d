/* Per-sample kernels of the closed loop, compiled once into the package's cache and
 * called through cffi (pmsg_nmpc/native/kernels.py).
 *
 * Each function does the floating-point operations of its Python reference in the same
 * order (compiled without contraction into fused multiply-adds, -ffp-contract=off), so
 * the trajectories agree with the references to rounding, usually bit for bit:
 *   pmsg_reduced_bus_advance  sim/loop.py  run_reduced_loop's bus over an outer period
 *   pmsg_averaged_advance   plant/averaged.py   AveragedPlant.advance (RK4 of
 *                           plant/machine.py current_derivative and plant/bus.py)
 *   pmsg_switching_advance  plant/switching.py  SwitchingPlant.advance under PWM
 *   pmsg_current_step       control/current_loop/controller.py  CurrentController.step
 *                           (the law is current_law.h, which the exported C controller
 *                           compiles too)
 * The load is one of plant/loads.py: kind 0 resistive (value = R), 1 constant current
 * (value = I), 2 constant power (value = P, knee = v_knee).
 */
#include <math.h>

#include "load_current.h"

/* ------------------------------------------------------------------ averaged plant */

/* plant = (r_s, L_d, L_q, lambda_m, R, C). */
static void averaged_derivative(const double *p, double v, double i_d, double i_q, double d_d,
                                double d_q, double omega, double i_load, double *dx) {
    double v_d = 0.5 * d_d * v, v_q = 0.5 * d_q * v;
    dx[1] = (-p[0] * i_d + omega * p[2] * i_q + v_d) / p[1];
    dx[2] = (-p[0] * i_q - omega * p[1] * i_d - omega * p[3] + v_q) / p[2];
    double i_bridge = -0.75 * (d_d * i_d + d_q * i_q);
    dx[0] = (i_bridge - v / p[4] - i_load) / p[5];
}

/* One outer period of the reduced model (sim/loop.py run_reduced_loop): plant/rk4.py's
 * RK4 of plant/bus.py reduced_bus_derivative with the references held, operation for
 * operation. plant = (r_s, L_d, L_q, lambda_m, R, C); *v is replaced by the bus voltage
 * after dt. Returns 1 without a result where a stage would divide by a zero bus (the
 * Python step then runs: it handles that), else 0. */
int pmsg_reduced_bus_advance(const double *plant, double *v, double i_d, double i_q,
                             double omega, int load_kind, double load_value, double v_knee,
                             double dt, int substeps) {
    const double *p = plant;
    double pe = 1.5 * omega * (p[3] * i_q + (p[1] - p[2]) * i_d * i_q);
    double cu = 1.5 * p[0] * (pow(i_d, 2.0) + pow(i_q, 2.0));
    double to_bus = -pe - cu, h = dt / substeps, x = *v;
#define F(s) ((to_bus / (s) - (s) / p[4] - load_current(load_kind, load_value, v_knee, (s))) / p[5])
    for (int n = 0; n < substeps; n++) {
        if (x == 0.0) return 1;
        double k1 = F(x), y = x + 0.5 * h * k1;
        if (y == 0.0) return 1;
        double k2 = F(y);
        y = x + 0.5 * h * k2;
        if (y == 0.0) return 1;
        double k3 = F(y);
        y = x + h * k3;
        if (y == 0.0) return 1;
        double k4 = F(y);
        x = x + h / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4);
    }
#undef F
    *v = x;
    return 0;
}

/* x = (v_dc, i_d, i_q), replaced by the state after dt with the duties held. */
void pmsg_averaged_advance(const double *plant, double *x, double d_d, double d_q,
                           double omega, int load_kind, double load_value, double v_knee,
                           double dt, int substeps) {
    double h = dt / substeps;
    double s[3] = {x[0], x[1], x[2]};
    for (int n = 0; n < substeps; n++) {
        double k1[3], k2[3], k3[3], k4[3], y[3];
        averaged_derivative(plant, s[0], s[1], s[2], d_d, d_q, omega,
                            load_current(load_kind, load_value, v_knee, s[0]), k1);
        for (int j = 0; j < 3; j++) y[j] = s[j] + 0.5 * h * k1[j];
        averaged_derivative(plant, y[0], y[1], y[2], d_d, d_q, omega,
                            load_current(load_kind, load_value, v_knee, y[0]), k2);
        for (int j = 0; j < 3; j++) y[j] = s[j] + 0.5 * h * k2[j];
        averaged_derivative(plant, y[0], y[1], y[2], d_d, d_q, omega,
                            load_current(load_kind, load_value, v_knee, y[0]), k3);
        for (int j = 0; j < 3; j++) y[j] = s[j] + h * k3[j];
        averaged_derivative(plant, y[0], y[1], y[2], d_d, d_q, omega,
                            load_current(load_kind, load_value, v_knee, y[0]), k4);
        for (int j = 0; j < 3; j++)
            s[j] = s[j] + h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j]);
    }
    x[0] = s[0];
    x[1] = s[1];
    x[2] = s[2];
}

/* ----------------------------------------------------------------- switching plant */

#define SQRT3_2 0.8660254037844386 /* math.sqrt(3.0) / 2.0 */
#define INV_SQRT3 0.5773502691896258 /* 1.0 / math.sqrt(3.0) */
#define TWO_PI_3 2.0943951023931953 /* 2.0 * math.pi / 3.0 */
#define SAMPLE 3 /* the sample event's leg (SwitchingPlant's SAMPLE) */

/* The devices' conduction drop in dq at the electrical angle with cosine c and sine s
 * (plant/switching.py device_drop_dq): each phase loses v_0 tanh(i_x / DEVICE_KNEE_A)
 * (the on-resistance is in r_s), back to dq by the amplitude-invariant Park. */
#define DEVICE_KNEE_A 1.0
static void device_drop_dq(double v_0, double i_d, double i_q, double c, double s,
                           double *e_d, double *e_q) {
    double c_b = -0.5 * c + SQRT3_2 * s, s_b = -0.5 * s - SQRT3_2 * c;
    double c_c = -0.5 * c - SQRT3_2 * s, s_c = -0.5 * s + SQRT3_2 * c;
    double e_a = v_0 * tanh((i_d * c - i_q * s) / DEVICE_KNEE_A);
    double e_b = v_0 * tanh((i_d * c_b - i_q * s_b) / DEVICE_KNEE_A);
    double e_c = v_0 * tanh((i_d * c_c - i_q * s_c) / DEVICE_KNEE_A);
    *e_d = (2.0 / 3.0) * (e_a * c + e_b * c_b + e_c * c_c);
    *e_q = -((2.0 / 3.0) * (e_a * s + e_b * s_b + e_c * s_c));
}

/* sw = (1/L_d, 1/L_q, r_s, L_q, L_d, lambda_m, 1/C, 1/R, period, dead_time, max_step,
 * device drop v_0, sample delay t_s); r_s includes the devices' on-resistance. */
static void switching_integrate(const double *sw, double *x, double theta0, double omega,
                                double t0, double t1, double S_alpha, double S_beta,
                                int kind, double value, double knee) {
    double inv_L_d = sw[0], inv_L_q = sw[1], r_s = sw[2];
    double wLq = omega * sw[3], wLd = omega * sw[4], w_lam = omega * sw[5];
    double inv_C = sw[6], inv_R = sw[7], v_0 = sw[11];
    double v = x[0], i_d = x[1], i_q = x[2];
    double span = t1 - t0;
    int n = (int)ceil(span / sw[10] - 1e-9);
    if (n < 1) n = 1;
    double h = span / n, half = 0.5 * h, sixth = h / 6.0;
    if (!(S_alpha != 0.0 || S_beta != 0.0) && v_0 == 0.0) {
        /* the zero vector without drops: no stator voltage, no trigonometry */
        for (int k = 0; k < n; k++) {
            double k1v = -(v * inv_R + load_current(kind, value, knee, v)) * inv_C;
            double k1d = (-r_s * i_d + wLq * i_q) * inv_L_d;
            double k1q = (-r_s * i_q - wLd * i_d - w_lam) * inv_L_q;
            double v2 = v + half * k1v, d2 = i_d + half * k1d, q2 = i_q + half * k1q;
            double k2v = -(v2 * inv_R + load_current(kind, value, knee, v2)) * inv_C;
            double k2d = (-r_s * d2 + wLq * q2) * inv_L_d;
            double k2q = (-r_s * q2 - wLd * d2 - w_lam) * inv_L_q;
            double v3 = v + half * k2v, d3 = i_d + half * k2d, q3 = i_q + half * k2q;
            double k3v = -(v3 * inv_R + load_current(kind, value, knee, v3)) * inv_C;
            double k3d = (-r_s * d3 + wLq * q3) * inv_L_d;
            double k3q = (-r_s * q3 - wLd * d3 - w_lam) * inv_L_q;
            double v4 = v + h * k3v, d4 = i_d + h * k3d, q4 = i_q + h * k3q;
            double k4v = -(v4 * inv_R + load_current(kind, value, knee, v4)) * inv_C;
            double k4d = (-r_s * d4 + wLq * q4) * inv_L_d;
            double k4q = (-r_s * q4 - wLd * d4 - w_lam) * inv_L_q;
            v += sixth * (k1v + 2.0 * (k2v + k3v) + k4v);
            i_d += sixth * (k1d + 2.0 * (k2d + k3d) + k4d);
            i_q += sixth * (k1q + 2.0 * (k2q + k3q) + k4q);
        }
    } else {
        /* e: the devices' drop (device_drop_dq) at each stage, 0 without one (a
         * subtraction of 0.0 changes no bit) */
        double e_d = 0.0, e_q = 0.0;
        double angle = theta0 + omega * t0;
        double c0 = cos(angle), s0 = sin(angle);
        for (int k = 0; k < n; k++) {
            double cm = cos(angle + omega * half), sm = sin(angle + omega * half);
            angle += omega * h;
            double c1 = cos(angle), s1 = sin(angle);
            double Sd0 = S_alpha * c0 + S_beta * s0, Sq0 = S_beta * c0 - S_alpha * s0;
            double Sdm = S_alpha * cm + S_beta * sm, Sqm = S_beta * cm - S_alpha * sm;
            double Sd1 = S_alpha * c1 + S_beta * s1, Sq1 = S_beta * c1 - S_alpha * s1;
            if (v_0 != 0.0) device_drop_dq(v_0, i_d, i_q, c0, s0, &e_d, &e_q);
            double k1v = (-0.75 * (Sd0 * i_d + Sq0 * i_q) - v * inv_R
                          - load_current(kind, value, knee, v)) * inv_C;
            double k1d = (-r_s * i_d + wLq * i_q + 0.5 * v * Sd0 - e_d) * inv_L_d;
            double k1q = (-r_s * i_q - wLd * i_d - w_lam + 0.5 * v * Sq0 - e_q) * inv_L_q;
            double v2 = v + half * k1v, d2 = i_d + half * k1d, q2 = i_q + half * k1q;
            if (v_0 != 0.0) device_drop_dq(v_0, d2, q2, cm, sm, &e_d, &e_q);
            double k2v = (-0.75 * (Sdm * d2 + Sqm * q2) - v2 * inv_R
                          - load_current(kind, value, knee, v2)) * inv_C;
            double k2d = (-r_s * d2 + wLq * q2 + 0.5 * v2 * Sdm - e_d) * inv_L_d;
            double k2q = (-r_s * q2 - wLd * d2 - w_lam + 0.5 * v2 * Sqm - e_q) * inv_L_q;
            double v3 = v + half * k2v, d3 = i_d + half * k2d, q3 = i_q + half * k2q;
            if (v_0 != 0.0) device_drop_dq(v_0, d3, q3, cm, sm, &e_d, &e_q);
            double k3v = (-0.75 * (Sdm * d3 + Sqm * q3) - v3 * inv_R
                          - load_current(kind, value, knee, v3)) * inv_C;
            double k3d = (-r_s * d3 + wLq * q3 + 0.5 * v3 * Sdm - e_d) * inv_L_d;
            double k3q = (-r_s * q3 - wLd * d3 - w_lam + 0.5 * v3 * Sqm - e_q) * inv_L_q;
            double v4 = v + h * k3v, d4 = i_d + h * k3d, q4 = i_q + h * k3q;
            if (v_0 != 0.0) device_drop_dq(v_0, d4, q4, c1, s1, &e_d, &e_q);
            double k4v = (-0.75 * (Sd1 * d4 + Sq1 * q4) - v4 * inv_R
                          - load_current(kind, value, knee, v4)) * inv_C;
            double k4d = (-r_s * d4 + wLq * q4 + 0.5 * v4 * Sd1 - e_d) * inv_L_d;
            double k4q = (-r_s * q4 - wLd * d4 - w_lam + 0.5 * v4 * Sq1 - e_q) * inv_L_q;
            v += sixth * (k1v + 2.0 * (k2v + k3v) + k4v);
            i_d += sixth * (k1d + 2.0 * (k2d + k3d) + k4d);
            i_q += sixth * (k1q + 2.0 * (k2q + k3q) + k4q);
            c0 = c1;
            s0 = s1;
        }
    }
    x[0] = v;
    x[1] = i_d;
    x[2] = i_q;
}

typedef struct {
    double t;
    int leg, target;
} Edge;

/* Python's tuple order of (t, leg, target). */
static int edge_less(const Edge *a, const Edge *b) {
    if (a->t != b->t) return a->t < b->t;
    if (a->leg != b->leg) return a->leg < b->leg;
    return a->target < b->target;
}

static void edge_sort(Edge *e, int n) {
    for (int i = 1; i < n; i++) {
        Edge key = e[i];
        int j = i - 1;
        while (j >= 0 && edge_less(&key, &e[j])) {
            e[j + 1] = e[j];
            j--;
        }
        e[j + 1] = key;
    }
}

static double phase_current(double i_d, double i_q, double angle, int leg) {
    double shifted = leg < 2 ? angle - leg * TWO_PI_3 : angle + TWO_PI_3;
    return i_d * cos(shifted) - i_q * sin(shifted);
}

/* One carrier period under PWM; x = (v_dc, i_d, i_q, carried_a, carried_b, carried_c,
 * and the sample's v_dc, i_d, i_q) replaced by the state at its end: carried_x
 * (SwitchingPlant.carried) is the time into the period at which a falling edge the dead
 * time delayed past the previous period's end falls (-1: none), replaced by the one this
 * period leaves to the next; the sample (SwitchingPlant.sample) is the state at t_s after
 * the period's start (the start itself with t_s = 0).
 * events (rows of 8: t, theta, v, i_d, i_q, S_a, S_b, S_c; at most 10 rows) gets the
 * period's start and every change of the leg states, as SwitchingPlant records them;
 * returns the number of rows. */
int pmsg_switching_advance(const double *sw, double *x, double d_d, double d_q,
                           double theta, double omega, int kind, double value, double knee,
                           double *events) {
    double T = sw[8], dead = sw[9];
    double theta_mid = theta + 0.5 * omega * T;
    double c = cos(theta_mid), s = sin(theta_mid);
    double c_b = -0.5 * c + SQRT3_2 * s, s_b = -0.5 * s - SQRT3_2 * c;
    double c_c = -0.5 * c - SQRT3_2 * s, s_c = -0.5 * s + SQRT3_2 * c;
    double duties[3] = {d_d * c - d_q * s, d_d * c_b - d_q * s_b, d_d * c_c - d_q * s_c};
    int legs[3] = {-1, -1, -1};
    Edge edges[7], delayed[6];
    int n_edges = 0, n_delayed = 0, n_events = 0;
    double quarter = 0.25 * T;
    for (int k = 0; k < 3; k++) {
        double dk = duties[k];
        if (dk >= 1.0) {
            legs[k] = 1;
        } else if (dk > -1.0) {
            double t_on = (1.0 - dk) * quarter;
            edges[n_edges++] = (Edge){t_on, k, 1};
            edges[n_edges++] = (Edge){T - t_on, k, -1};
        }
    }
    if (sw[12] > 0.0) edges[n_edges++] = (Edge){sw[12], SAMPLE, 0}; /* switches nothing */
    edge_sort(edges, n_edges);
    x[6] = x[0];
    x[7] = x[1];
    x[8] = x[2];
    double carried[3] = {x[3], x[4], x[5]};
    for (int k = 0; k < 3; k++) {
        x[3 + k] = -1.0;
        /* the previous period's last falling edge, still held: the leg starts high and
         * falls then, unless it is commanded high from the start */
        if (carried[k] >= 0.0 && legs[k] < 0) {
            legs[k] = 1;
            delayed[n_delayed++] = (Edge){carried[k], k, -1};
        }
    }
    edge_sort(delayed, n_delayed);
#define EVENT(tt)                                                                 \
    do {                                                                          \
        double *r = events + 8 * n_events++;                                      \
        r[0] = (tt);                                                              \
        r[1] = theta + omega * (tt);                                              \
        r[2] = x[0];                                                              \
        r[3] = x[1];                                                              \
        r[4] = x[2];                                                              \
        r[5] = legs[0];                                                           \
        r[6] = legs[1];                                                           \
        r[7] = legs[2];                                                           \
    } while (0)
    EVENT(0.0);
    events[1] = theta; /* the start's angle as given (theta + omega * 0 == theta) */
    double t = 0.0;
    int j = 0;
    for (;;) {
        double t_next;
        int leg, target, from_delayed = 0;
        if (j < n_edges) {
            t_next = edges[j].t;
            leg = edges[j].leg;
            target = edges[j].target;
        } else {
            t_next = T;
            leg = -1;
            target = 0;
        }
        if (n_delayed > 0 && delayed[0].t < t_next) {
            t_next = delayed[0].t;
            leg = delayed[0].leg;
            target = delayed[0].target;
            from_delayed = 1;
        }
        if (t_next >= T) {
            t_next = T;
            leg = -1;
        }
        if (t_next > t) {
            double S_alpha = (2.0 * legs[0] - legs[1] - legs[2]) / 3.0;
            double S_beta = (legs[1] - legs[2]) * INV_SQRT3;
            switching_integrate(sw, x, theta, omega, t, t_next, S_alpha, S_beta, kind, value,
                                knee);
            t = t_next;
        }
        if (leg < 0) break;
        if (leg == SAMPLE) {
            x[6] = x[0];
            x[7] = x[1];
            x[8] = x[2];
            j++;
            continue;
        }
        if (from_delayed) {
            for (int k = 1; k < n_delayed; k++) delayed[k - 1] = delayed[k];
            n_delayed--;
            legs[leg] = target;
        } else {
            j++;
            if (dead > 0.0) {
                int kept = 0;
                for (int k = 0; k < n_delayed; k++)
                    if (delayed[k].leg != leg) delayed[kept++] = delayed[k];
                n_delayed = kept;
                double i_x = phase_current(x[1], x[2], theta + omega * t, leg);
                int against = (target > 0 && i_x > 0.0) || (target < 0 && i_x < 0.0);
                if (against) {
                    if (t + dead < T) {
                        delayed[n_delayed++] = (Edge){t + dead, leg, target};
                        edge_sort(delayed, n_delayed);
                    } else { /* a falling edge past the period's end: the next one's */
                        x[3 + leg] = t + dead - T;
                    }
                    continue;
                }
            }
            legs[leg] = target;
        }
        EVENT(t);
    }
#undef EVENT
    return n_events;
}

/* ------------------------------------------------------------- current controller */

#include <stddef.h>

#include "current_law.h" /* the law itself, shared with the exported controller */

/* What CurrentController fills through ctypes (native/kernels.py CurrentLawParams). */
typedef struct {
    current_law_gains_t gains;
    current_law_model_t model;
} current_law_params_t;

/* One step of the law; out: d_d, d_q, saturated (0 or 1). */
void pmsg_current_step(const current_law_params_t *p, current_law_state_t *s, double y0,
                       double y1, double v_dc, double ref0, double ref1, double *out) {
    double d[2];
    current_law_step(&p->gains, &p->model, s, y0, y1, v_dc, ref0, ref1, d);
    out[0] = d[0];
    out[1] = d[1];
    out[2] = s->saturated;
}

/* The C layout of the structs, for native/kernels.py to check its ctypes mirror against:
 * sizeof of the parameters, offset of their model, sizeof of the state, offset of its
 * saturated flag. */
void pmsg_current_law_layout(long *out) {
    out[0] = (long)sizeof(current_law_params_t);
    out[1] = (long)offsetof(current_law_params_t, model);
    out[2] = (long)sizeof(current_law_state_t);
    out[3] = (long)offsetof(current_law_state_t, saturated);
}

/* ------------------------------------------------------------------- CSV writing */

#include <stdio.h>
#include <string.h>

/* "%.9g" of x into p (Python's formatting: NaN as "nan" whatever its sign bit); the
 * number of bytes. The digits come from an 80-bit scaling; where that could round
 * differently from the exact decimal value (within 1e-6 of a rounding tie, or outside
 * 1e-290..1e290) snprintf does it, so the text is always the correctly rounded one. */
static long double POW10[310]; /* 10^k, exact up to 10^27 */
static const double POW10D[23] = {1e0,  1e1,  1e2,  1e3,  1e4,  1e5,  1e6,  1e7,
                                  1e8,  1e9,  1e10, 1e11, 1e12, 1e13, 1e14, 1e15,
                                  1e16, 1e17, 1e18, 1e19, 1e20, 1e21, 1e22}; /* exact */

static int format_g9(double x, char *p) {
    if (isnan(x)) {
        memcpy(p, "nan", 3);
        return 3;
    }
    if (x == 0.0 || isinf(x) || fabs(x) < 1e-290 || fabs(x) > 1e290)
        return snprintf(p, 24, "%.9g", x);
    char *start = p;
    double original = x;
    if (x < 0) {
        *p++ = '-';
        x = -x;
    }
    int e2;
    frexp(x, &e2); /* x in [2^(e2-1), 2^e2): floor(log10 x) is e10 or e10 + 1 below */
    /* floor((e2 - 1) log10 2) without log10 (a third of the time per number); for every
     * e2 of the range above it is within 1 of floor(log10 x) (checked exhaustively), and
     * the scaling below corrects an error of 1 either way. */
    int e10 = ((e2 - 1) * 1233) >> 12;
    int shift = 8 - e10;
    /* x 10^shift in [1e8, 1e9): one correctly rounded double operation by an exact
     * power (error <= 0.5 ulp, < 1.2e-7 absolute) where |shift| <= 22, else in 80 bits. */
    long double scaled;
    if (shift >= 0 && shift <= 22)
        scaled = x * POW10D[shift];
    else if (shift < 0 && shift >= -22)
        scaled = x / POW10D[-shift];
    else
        scaled = shift >= 0 ? (long double)x * POW10[shift] : (long double)x / POW10[-shift];
    if (scaled < 1e8L) {
        scaled *= 10.0L;
        e10 -= 1;
    } else if (scaled >= 1e9L) {
        scaled /= 10.0L;
        e10 += 1;
    }
    long double fl = floorl(scaled);
    long double frac = scaled - fl;
    if (fabsl(frac - 0.5L) < 1e-6L) return snprintf(start, 24, "%.9g", original);
    long m = (long)fl + (frac > 0.5L);
    if (m >= 1000000000L) {
        m /= 10;
        e10 += 1;
    }
    char d[9];
    for (int k = 8; k >= 0; k--) {
        d[k] = (char)('0' + m % 10);
        m /= 10;
    }
    int last = 8; /* the last significant digit kept (trailing zeros dropped) */
    while (last > 0 && d[last] == '0') last--;
    if (e10 < -4 || e10 >= 9) {
        *p++ = d[0];
        if (last > 0) {
            *p++ = '.';
            for (int k = 1; k <= last; k++) *p++ = d[k];
        }
        *p++ = 'e';
        *p++ = e10 < 0 ? '-' : '+';
        int e = e10 < 0 ? -e10 : e10;
        if (e >= 100) *p++ = (char)('0' + e / 100);
        *p++ = (char)('0' + (e / 10) % 10);
        *p++ = (char)('0' + e % 10);
    } else if (e10 >= 0) {
        for (int k = 0; k <= e10; k++) *p++ = d[k];
        if (last > e10) {
            *p++ = '.';
            for (int k = e10 + 1; k <= last; k++) *p++ = d[k];
        }
    } else {
        *p++ = '0';
        *p++ = '.';
        for (int k = 0; k < -e10 - 1; k++) *p++ = '0';
        for (int k = 0; k <= last; k++) *p++ = d[k];
    }
    return (int)(p - start);
}

/* Rows start .. start + rows - 1 of the columns cols[c][r * strides[c]] (in doubles) as
 * the CSV text numpy.savetxt(fmt="%.9g", delimiter=",") writes for the table of these
 * columns. `out` holds at least rows * ncols * 24 bytes; returns the bytes written. */
long pmsg_format_columns(const double *const *cols, const long *strides, int ncols,
                         long start, long rows, char *out) {
    if (POW10[0] == 0.0L) {
        POW10[0] = 1.0L;
        for (int k = 1; k < 310; k++) POW10[k] = POW10[k - 1] * 10.0L;
    }
    char *p = out;
    for (long r = start; r < start + rows; r++) {
        for (int c = 0; c < ncols; c++) {
            p += format_g9(cols[c][r * strides[c]], p);
            *p++ = c + 1 < ncols ? ',' : '\n';
        }
    }
    return (long)(p - out);
}
