/* The grid's network advanced over one interval: grid/network.py's Network.derivative
 * and plant/rk4.py's RK4, operation for operation (compiled with -ffp-contract=off, it
 * rounds as the Python reference does: the two agree bit for bit, tests/test_grid.py).
 *
 * lay (ints): G, N, Cc, B, Lj, D, size, then the offsets of v, i_d, i_q, i_c, i_o, soc,
 *   v_dmp, e_mech, e_cu, e_bleed, e_load, e_cable, e_chem, e_bat, e_dmp in x.
 * idx (ints): cab_from[Cc], cab_to[Cc], load_node[Lj], bat_node[B], dmp_node[D].
 * par (doubles): r_s, L_d, L_q, lam [G each], C, R [N], cab_R, cab_L [Cc],
 *   bat_tau, bat_r, bat_v0, bat_dv, bat_q [B], dmp_R, dmp_C [D].
 * flags (ints): gen_on [G], node_on [N], cable_on [Cc], load_kind [Lj].
 * in (doubles): d_d, d_q, omega [G], load_value, load_knee [Lj], i_cmd [B].
 * work: 8 * size + 6 * N doubles of scratch.
 */
#include <math.h>

enum { O_V = 7, O_ID, O_IQ, O_IC, O_IO, O_SOC, O_VD, O_EMECH, O_ECU, O_EBLEED, O_ELOAD,
       O_ECABLE, O_ECHEM, O_EBAT, O_EDMP };

static void derivative(const int *lay, const int *idx, const double *par, const int *flags,
                       const double *in, const double *x, double *dx, double *w) {
    int G = lay[0], N = lay[1], Cc = lay[2], B = lay[3], Lj = lay[4], D = lay[5];
    const int *cab_from = idx, *cab_to = idx + Cc, *load_node = idx + 2 * Cc;
    const int *bat_node = load_node + Lj, *dmp_node = bat_node + B;
    const double *r_s = par, *L_d = par + G, *L_q = par + 2 * G, *lam = par + 3 * G;
    const double *C = par + 4 * G, *R = C + N, *cab_R = R + N, *cab_L = cab_R + Cc;
    const double *bat_tau = cab_L + Cc, *bat_r = bat_tau + B, *bat_v0 = bat_r + B;
    const double *bat_dv = bat_v0 + B, *bat_q = bat_dv + B, *dmp_R = bat_q + B;
    const double *dmp_C = dmp_R + D;
    const int *gen_on = flags, *node_on = flags + G, *cable_on = node_on + N;
    const int *load_kind = cable_on + Cc;
    const double *d_d = in, *d_q = in + G, *omega = in + 2 * G, *load_value = in + 3 * G;
    const double *load_knee = load_value + Lj, *i_cmd = load_knee + Lj;
    const double *v = x + lay[O_V], *i_d = x + lay[O_ID], *i_q = x + lay[O_IQ];
    const double *i_c = x + lay[O_IC], *i_o = x + lay[O_IO], *soc = x + lay[O_SOC];
    const double *v_dmp = x + lay[O_VD];
    double *l_sum = w, *f_sum = w + N, *t_sum = w + 2 * N, *b_sum = w + 3 * N;
    double *dm_sum = w + 4 * N, *i_src = w + 5 * N;
    for (int n = 0; n < N; n++) {
        l_sum[n] = 0.0; f_sum[n] = 0.0; t_sum[n] = 0.0; b_sum[n] = 0.0; dm_sum[n] = 0.0;
        i_src[n] = 0.0;
    }
    for (int g = 0; g < G; g++) {
        double vg = v[g];
        double v_d = 0.5 * d_d[g] * vg, v_q = 0.5 * d_q[g] * vg, om = omega[g];
        double di_d = (-r_s[g] * i_d[g] + om * L_q[g] * i_q[g] + v_d) / L_d[g];
        double di_q = (-r_s[g] * i_q[g] - om * L_d[g] * i_d[g] - om * lam[g] + v_q) / L_q[g];
        i_src[g] = -0.75 * (d_d[g] * i_d[g] + d_q[g] * i_q[g]);
        double p_e = 1.5 * om * (lam[g] * i_q[g] + (L_d[g] - L_q[g]) * i_d[g] * i_q[g]);
        int on = gen_on[g];
        dx[lay[O_ID] + g] = on ? di_d : 0.0;
        dx[lay[O_IQ] + g] = on ? di_q : 0.0;
        dx[lay[O_EMECH] + g] = on ? -p_e : 0.0;
        dx[lay[O_ECU] + g] = on ? 1.5 * r_s[g] * (i_d[g] * i_d[g] + i_q[g] * i_q[g]) : 0.0;
    }
    for (int j = 0; j < Lj; j++) {
        int n = load_node[j];
        double vl = v[n], value = load_value[j], knee = load_knee[j], i;
        if (load_kind[j] == 2)
            i = vl >= knee ? value / vl : value * vl / (knee * knee);
        else if (load_kind[j] == 0)
            i = vl / value;
        else
            i = value;
        l_sum[n] += i;
        dx[lay[O_ELOAD] + j] = node_on[n] ? vl * i : 0.0;
    }
    for (int c = 0; c < Cc; c++) {
        f_sum[cab_from[c]] += i_c[c];
        t_sum[cab_to[c]] += i_c[c];
        double di = (v[cab_from[c]] - v[cab_to[c]] - cab_R[c] * i_c[c]) / cab_L[c];
        dx[lay[O_IC] + c] = cable_on[c] ? di : 0.0;
        dx[lay[O_ECABLE] + c] = cable_on[c] ? cab_R[c] * i_c[c] * i_c[c] : 0.0;
    }
    for (int b = 0; b < B; b++) {
        b_sum[bat_node[b]] += i_o[b];
        double v_oc = bat_v0[b] + bat_dv[b] * soc[b];
        double p = v[bat_node[b]] * i_o[b];
        double arg = v_oc * v_oc - 4.0 * bat_r[b] * p;
        double root = sqrt(arg > 0.0 ? arg : 0.0);
        double i_b = 2.0 * p / (v_oc + root);
        int on = node_on[bat_node[b]]; /* a battery on a node out of service stops */
        dx[lay[O_IO] + b] = on ? (i_cmd[b] - i_o[b]) / bat_tau[b] : 0.0;
        dx[lay[O_SOC] + b] = on ? -i_b / bat_q[b] : 0.0;
        dx[lay[O_ECHEM] + b] = on ? v_oc * i_b : 0.0;
        dx[lay[O_EBAT] + b] = on ? bat_r[b] * i_b * i_b : 0.0;
    }
    for (int k = 0; k < D; k++) {
        int n = dmp_node[k];
        double i = (v[n] - v_dmp[k]) / dmp_R[k];
        dm_sum[n] += i;
        dx[lay[O_VD] + k] = node_on[n] ? i / dmp_C[k] : 0.0;
        dx[lay[O_EDMP] + k] = node_on[n] ? dmp_R[k] * i * i : 0.0;
    }
    for (int n = 0; n < N; n++) {
        double i_out = l_sum[n];
        if (Cc) i_out = i_out + f_sum[n] - t_sum[n];
        double src = i_src[n];
        if (B) src = src + b_sum[n];
        if (D) i_out = i_out + dm_sum[n];
        double dv = (src - v[n] / R[n] - i_out) / C[n];
        dx[lay[O_V] + n] = node_on[n] ? dv : 0.0;
        dx[lay[O_EBLEED] + n] = node_on[n] ? v[n] * v[n] / R[n] : 0.0;
    }
}

void grid_advance(const int *lay, const int *idx, const double *par, const int *flags,
                  const double *in, double *x, double dt, int substeps, double *work) {
    int size = lay[6], N = lay[1];
    double h = dt / substeps;
    double *k1 = work, *k2 = work + size, *k3 = work + 2 * size, *k4 = work + 3 * size;
    double *y = work + 4 * size, *scratch = work + 5 * size;
    (void)N;
    for (int s = 0; s < substeps; s++) {
        derivative(lay, idx, par, flags, in, x, k1, scratch);
        for (int j = 0; j < size; j++) y[j] = x[j] + 0.5 * h * k1[j];
        derivative(lay, idx, par, flags, in, y, k2, scratch);
        for (int j = 0; j < size; j++) y[j] = x[j] + 0.5 * h * k2[j];
        derivative(lay, idx, par, flags, in, y, k3, scratch);
        for (int j = 0; j < size; j++) y[j] = x[j] + h * k3[j];
        derivative(lay, idx, par, flags, in, y, k4, scratch);
        for (int j = 0; j < size; j++)
            x[j] = x[j] + h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j]);
    }
}

/* grid_advance with generators integrated outside the network (their switching plants):
 * flags holds them out of service (their node and machine frozen, their node's loads and
 * bleeder not counted here), and for each such generator g (ext[g] = 1) the energy the
 * network receives at its node, v_g (sum of its cables' currents out - in), is the state
 * at o_in + g (grid/network.py's e_ext_in; e_ext_out, at o_out, is the coupler's). */
static void derivative_ext(const int *lay, const int *idx, const double *par,
                           const int *flags, const double *in, const double *x, double *dx,
                           double *w, const int *ext, int o_in, int o_out) {
    int G = lay[0], N = lay[1];
    derivative(lay, idx, par, flags, in, x, dx, w);
    const double *v = x + lay[O_V], *f_sum = w + N, *t_sum = w + 2 * N;
    for (int g = 0; g < G; g++) {
        dx[o_in + g] = ext[g] ? v[g] * (f_sum[g] - t_sum[g]) : 0.0;
        dx[o_out + g] = 0.0;
    }
}

void grid_advance_ext(const int *lay, const int *idx, const double *par, const int *flags,
                      const double *in, double *x, double dt, int substeps, double *work,
                      const int *ext, int o_in, int o_out) {
    int size = lay[6];
    double h = dt / substeps;
    double *k1 = work, *k2 = work + size, *k3 = work + 2 * size, *k4 = work + 3 * size;
    double *y = work + 4 * size, *scratch = work + 5 * size;
    for (int s = 0; s < substeps; s++) {
        derivative_ext(lay, idx, par, flags, in, x, k1, scratch, ext, o_in, o_out);
        for (int j = 0; j < size; j++) y[j] = x[j] + 0.5 * h * k1[j];
        derivative_ext(lay, idx, par, flags, in, y, k2, scratch, ext, o_in, o_out);
        for (int j = 0; j < size; j++) y[j] = x[j] + 0.5 * h * k2[j];
        derivative_ext(lay, idx, par, flags, in, y, k3, scratch, ext, o_in, o_out);
        for (int j = 0; j < size; j++) y[j] = x[j] + h * k3[j];
        derivative_ext(lay, idx, par, flags, in, y, k4, scratch, ext, o_in, o_out);
        for (int j = 0; j < size; j++)
            x[j] = x[j] + h / 6.0 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j]);
    }
}

/* ------------------------------------------------------------------ the coupler's samples
 *
 * grid_chunk runs samples of grid/simulate.py's loop in C: every generator's sensors
 * (ideal currents and angle, no noise: gain, offset, filter, clip and quantisation of the
 * DC-link voltage, the delivered current and the speed), the droop's offsets, the
 * board's sample (protection, the current law of native/current_law.h, the PWM's shadow
 * register; no load observer, feed-forward or voltage scale), the batteries' law, the
 * restoration, the records and the network's step. The operations are simulate.py's, in
 * its order. At an outer sample two Python callbacks do the rest: `speed` samples the
 * varying speed profiles (before anything else of the sample), `outer` steps the
 * outer controllers of the boards whose outer sample it is, with the measurements in
 * out_v, out_i, out_om (flags in out_on), their references and integral state back in
 * ret_iref, ret_eint. It stops at the first sample that needs the Python loop (a load
 * change, an event, an underspeed trip, a protection that would act, a node leaving its
 * band, the run's end check, a sample that is not finite) without changing anything of
 * that sample but the speeds `speed` set (the Python loop sets them again, the same),
 * and returns its index; a callback that fails sets `error`. */
#include <stddef.h>

#include "current_law.h"
#include "load_current.h"

typedef struct { /* kernels.c's current_law_params_t */
    current_law_gains_t gains;
    current_law_model_t model;
} law_params_t;

typedef struct { /* one channel of plant/sensors.py _Channel, without noise */
    int on, filtered, clip, quantised;
    double gain, offset, a, b_prev, b_now, lo, hi, lsb, code_max;
} chan_t;

typedef struct { /* one generator: parameters, then state */
    chan_t ch[3]; /* v_dc, delivered current, speed */
    int prot_enabled, delay;
    double prot_alpha, i_max, v_high, v_low, v_arm;
    double T_s, droop, rating, omega_cached, compensates, rpm; /* compensates: 1 if the law
                                                              * needs the angle */
    law_params_t *law;
    current_law_state_t *law_state;
    double *rows;  /* its record, 17 columns per recorded sample */
    double *v_pre; /* its DC link over the pre-roll */
    /* state */
    int uv_armed, in_band, lost, n_rows;
    double theta, omega, i_ref[2], d_pending[2], d_before[2], e_int, i_filt;
    double ch_y[3], ch_u[3];
} gen_t;

typedef int (*callback_t)(long k);

typedef struct {
    int G, N, Cc, B, Lj, n_pre, record_every, use_offset, coordinated, restoration;
    int left_any, pilot, substeps, size, error, speed_varying;
    double T_s, v_ref, v_min, v_max, v_low, v_high, a_droop, rate, limit, delta, departed;
    double next_change, next_event, sqrt3_2, tau;
    const int *lay, *idx;
    const double *par;
    int *flags;
    double *in, *x, *work;
    gen_t *gen;
    double *z, *a_hb, *bp; /* bp: k_fast, k_support, band, soc_min, soc_max, i_dis, i_chg */
    double *p_f, *bleed_R; /* bleed_R: a node's bleeder in the coordinated demand, 0: none */
    double *t_rec, *rec_x, *rec_cmd, *rec_p, *rec_delta, *rec_dep;
    unsigned char *rec_on;
    callback_t speed, outer;
    int *ratio, *out_on;
    double *out_v, *out_i, *out_om, *ret_iref, *ret_eint;
} coupler_t;

static double py_max(double a, double b) { return b > a ? b : a; } /* Python's max(a, b) */
static double py_min(double a, double b) { return b < a ? b : a; }

static double py_mod(double a, double b) { /* Python's float a % b */
    double r = fmod(a, b);
    if (r != 0.0) {
        if ((b < 0.0) != (r < 0.0)) r += b;
    } else {
        r = copysign(0.0, b);
    }
    return r;
}


/* _Channel.__call__ without noise; the filter's new state into *y, *u. */
static double channel(const chan_t *c, double x, double y0, double u0, double *y, double *u) {
    double v = c->gain * x + c->offset;
    *y = y0;
    *u = u0;
    if (c->filtered) {
        double yn = y0 != y0 ? v : c->a * y0 + c->b_prev * u0 + c->b_now * v;
        *y = yn;
        *u = v;
        v = yn;
    }
    if (c->clip) {
        if (v > c->hi) v = c->hi;
        else if (v < c->lo) v = c->lo;
    }
    if (c->quantised && v == v) {
        double code = nearbyint(v / c->lsb); /* round half to even, as Python's round */
        v = (code <= c->code_max ? code : c->code_max) * c->lsb;
    }
    return v;
}

long grid_chunk(coupler_t *c, long k0, long k1) {
    const int G = c->G, N = c->N, Cc = c->Cc, B = c->B, Lj = c->Lj;
    const int *lay = c->lay, *flags = c->flags;
    const int *cab_from = c->idx, *cab_to = c->idx + Cc, *load_node = c->idx + 2 * Cc;
    const int *bat_node = load_node + Lj;
    const int *gen_on = flags, *node_on = flags + G, *load_kind = flags + G + N + Cc;
    double *d_d = c->in, *d_q = c->in + G, *omega_in = c->in + 2 * G;
    const double *load_value = c->in + 3 * G, *load_knee = load_value + Lj;
    double *i_cmd = c->in + 3 * G + 2 * Lj;
    double *x = c->x;
    double m_v[64], m_i[64], y_new[64][3], u_new[64][3], i_out_g[64], i_filt_new[64];
    double v_seen_g[64], i_seen_g[64];
    int uv_new[64], ib_new[64];
    if (G > 64) return k0; /* coupler.py MAX_GENERATORS: a larger grid runs in Python */
    for (long k = k0; k < k1; k++) {
        double t = (double)k * c->T_s;
        if (k >= 0 && t + 0.5 * c->T_s >= c->next_change) return k;
        if (k >= 0 && c->next_event <= t + 1e-12) return k;
        int any_outer = 0;
        for (int g = 0; g < G; g++) {
            c->out_on[g] = k % c->ratio[g] == 0;
            any_outer = any_outer || c->out_on[g];
        }
        if (any_outer && c->speed_varying) {
            int rc = c->speed(k); /* 1: an underspeed trip, -1: it failed */
            if (rc < 0) c->error = 1;
            if (rc != 0) return k;
        }
        const double *v = x + lay[O_V];
        const double *i_d = x + lay[O_ID], *i_q = x + lay[O_IQ];
        const double *i_c = x + lay[O_IC], *i_o = x + lay[O_IO], *soc = x + lay[O_SOC];
        int rec = k >= 0 && k % c->record_every == 0;
        /* the run's end check (simulate.py makes it after the boards: they do not move x) */
        int n_on = 0, ok = 1;
        for (int n = 0; n < N; n++) {
            if (c->left_any && !node_on[n]) continue;
            n_on++;
            if (!(c->v_low <= v[n] && v[n] <= c->v_high)) ok = 0;
        }
        if (!(n_on > 0 && ok)) return k;
        double p_share = 0.0;
        if (c->coordinated) {
            double rating_on = 0.0, p = 0.0;
            for (int g = 0; g < G; g++)
                if (gen_on[g]) rating_on = rating_on + c->gen[g].rating;
            for (int j = 0; j < Lj; j++) {
                int n = load_node[j];
                if (node_on[n]) p += v[n] * load_current(load_kind[j], load_value[j], load_knee[j], v[n]);
            }
            for (int n = G; n < N; n++)
                if (c->bleed_R[n] != 0.0 && node_on[n]) p += pow(v[n], 2.0) / c->bleed_R[n];
            p_share = rating_on != 0.0 ? p / rating_on : 0.0;
        }
        /* every generator's measurement and protection, nothing written yet */
        for (int g = 0; g < G; g++) {
            if (!gen_on[g]) continue;
            gen_t *u = &c->gen[g];
            double v_dc = v[g];
            int inside = c->v_min <= v_dc && v_dc <= c->v_max;
            ib_new[g] = u->in_band || inside;
            if (k >= 0 && !u->lost && ib_new[g] && !inside) return k;
            double io = 0.0;
            for (int j = 0; j < Lj; j++)
                if (load_node[j] == g)
                    io = io + load_current(load_kind[j], load_value[j], load_knee[j], v_dc);
            for (int q = 0; q < Cc; q++)
                if (cab_from[q] == g) io = io + i_c[q];
            for (int q = 0; q < Cc; q++)
                if (cab_to[q] == g) io = io - i_c[q];
            for (int b = 0; b < B; b++)
                if (bat_node[b] == g) io = io - i_o[b];
            i_out_g[g] = io;
            double th = u->theta, co = cos(th), si = sin(th);
            double ia = co * i_d[g] - si * i_q[g];
            double hc = -0.5 * co, ks = c->sqrt3_2 * si, hs = 0.5 * si, kc = c->sqrt3_2 * co;
            double ib = (hc + ks) * i_d[g] + (hs + kc) * i_q[g];
            double ic = (hc - ks) * i_d[g] + (hs - kc) * i_q[g];
            double sig[3] = {v_dc, io, omega_in[g]};
            for (int s = 0; s < 3; s++) {
                y_new[g][s] = u->ch_y[s];
                u_new[g][s] = u->ch_u[s];
                if (u->ch[s].on)
                    sig[s] = channel(&u->ch[s], sig[s], u->ch_y[s], u->ch_u[s], &y_new[g][s],
                                     &u_new[g][s]);
            }
            m_v[g] = sig[0];
            m_i[g] = sig[1];
            double v_s = sig[0], i_s = sig[1];
            if (c->use_offset || c->coordinated) {
                v_s = c->use_offset ? sig[0] + u->droop * c->p_f[g] - c->delta : sig[0];
                double p_load = c->coordinated ? u->rating * p_share : sig[0] * sig[1];
                i_s = p_load / v_s;
            }
            v_seen_g[g] = v_s;
            i_seen_g[g] = i_s;
            /* Protection.update on (i_abc, v_seen) */
            double total = ia + ib + ic + v_s;
            if (!(total - total == 0.0)) return k;
            double i_peak = fabs(ia);
            if (fabs(ib) > i_peak) i_peak = fabs(ib);
            if (fabs(ic) > i_peak) i_peak = fabs(ic);
            i_filt_new[g] = u->i_filt + u->prot_alpha * (i_peak - u->i_filt);
            uv_new[g] = u->uv_armed || v_s >= u->v_arm;
            if (u->prot_enabled &&
                !(i_filt_new[g] <= u->i_max && v_s <= u->v_high && (v_s >= u->v_low || !uv_new[g])))
                return k;
            /* the board holds the measured speed over its outer period */
            double om = c->out_on[g] ? sig[2] : u->omega;
            if ((om + th) - (om + th) != 0.0) return k;
            if (!c->out_on[g] && om != u->omega_cached) return k;
            c->out_v[g] = v_s;
            c->out_i[g] = i_s;
            c->out_om[g] = om;
        }
        if (any_outer) {
            for (int g = 0; g < G; g++) c->out_on[g] = c->out_on[g] && gen_on[g];
            if (c->outer(k) != 0) {
                c->error = 1;
                return k;
            }
        }
        /* commit: the boards' inner samples */
        for (int g = 0; g < G; g++) {
            if (!gen_on[g]) continue;
            gen_t *u = &c->gen[g];
            double v_dc = v[g];
            for (int s = 0; s < 3; s++) {
                u->ch_y[s] = y_new[g][s];
                u->ch_u[s] = u_new[g][s];
            }
            u->i_filt = i_filt_new[g];
            u->uv_armed = uv_new[g];
            u->in_band = ib_new[g];
            if (k < 0) u->v_pre[k + c->n_pre] = v_dc;
            if (c->out_on[g]) {
                u->omega = c->out_om[g];
                u->i_ref[0] = c->ret_iref[2 * g];
                u->i_ref[1] = c->ret_iref[2 * g + 1];
                u->e_int = c->ret_eint[g];
            }
            double om = u->omega;
            double theta_mod = u->theta + ((u->delay + 0.5) * u->T_s) * om;
            if (u->compensates != 0.0) u->law_state->theta = theta_mod;
            double d[2];
            current_law_step(&u->law->gains, &u->law->model, u->law_state, i_d[g], i_q[g],
                             v_seen_g[g], u->i_ref[0], u->i_ref[1], d);
            double a0 = d[0], a1 = d[1];
            if (u->delay) {
                a0 = u->d_pending[0];
                a1 = u->d_pending[1];
                u->d_pending[0] = d[0];
                u->d_pending[1] = d[1];
            }
            u->d_before[0] = a0;
            u->d_before[1] = a1;
            if (rec) {
                double *r = u->rows + 17 * (long)u->n_rows;
                double row[17] = {t, v_dc, u->e_int, i_d[g], i_q[g], u->i_ref[0], u->i_ref[1],
                                  a0, a1, u->theta, i_out_g[g], u->rpm, m_v[g], i_d[g], i_q[g],
                                  i_seen_g[g], 1.0};
                for (int s = 0; s < 17; s++) r[s] = row[s];
                u->n_rows++;
            }
            d_d[g] = a0;
            d_q[g] = a1;
            c->p_f[g] += (m_v[g] * m_i[g] - c->p_f[g]) * c->a_droop;
        }
        for (int b = 0; b < B; b++) { /* the batteries' converters */
            const double *p = c->bp + 7 * b;
            double e = c->v_ref - v[bat_node[b]];
            c->z[b] += (e - c->z[b]) * c->a_hb[b];
            double excess = py_max(fabs(e) - p[2], 0.0);
            double cmd = p[0] * (e - c->z[b]) + p[1] * copysign(excess, e);
            double high = soc[b] > p[3] ? p[5] : 0.0;
            double low = soc[b] < p[4] ? -p[6] : 0.0;
            i_cmd[b] = py_min(py_max(cmd, low), high);
        }
        if (c->restoration) {
            c->delta += c->rate * (c->v_ref - v[c->pilot]) * c->T_s;
            c->delta = py_min(py_max(c->delta, -c->limit), c->limit);
        }
        if (rec) {
            long r = k / c->record_every;
            c->t_rec[r] = t;
            for (int j = 0; j < c->size; j++) c->rec_x[r * c->size + j] = x[j];
            for (int b = 0; b < B; b++) c->rec_cmd[r * B + b] = i_cmd[b];
            for (int g = 0; g < G; g++) c->rec_p[r * G + g] = c->p_f[g];
            c->rec_delta[r] = c->delta;
            c->rec_dep[r] = c->departed;
            for (int g = 0; g < G; g++) c->rec_on[r * (G + N) + g] = gen_on[g] != 0;
            for (int n = 0; n < N; n++) c->rec_on[r * (G + N) + G + n] = node_on[n] != 0;
        }
        grid_advance(lay, c->idx, c->par, flags, c->in, x, c->T_s, c->substeps, c->work);
        for (int g = 0; g < G; g++)
            c->gen[g].theta = py_mod(c->gen[g].theta + omega_in[g] * c->T_s, c->tau);
    }
    return k1;
}

/* The C layout of the coupler's structs, for grid/coupler.py to check its ctypes mirror
 * against: sizeof coupler_t, offsetof its ret_eint, sizeof gen_t, offsetof its ch_u. */
void grid_coupler_layout(long *out) {
    out[0] = (long)sizeof(coupler_t);
    out[1] = (long)offsetof(coupler_t, ret_eint);
    out[2] = (long)sizeof(gen_t);
    out[3] = (long)offsetof(gen_t, ch_u);
}
