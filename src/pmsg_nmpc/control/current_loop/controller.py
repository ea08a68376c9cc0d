"""Inner current controller (Section III of the paper), discrete time at T_s = 25 µs.

Structure, per sample k with the measured currents i(k):

1. Observer (steady-state Kalman filter per axis) → î(k|k), and the one-sample
   prediction i_pred = î(k+1|k) from the voltage actually applied during [k, k+1].
2. Per-axis output-regulation law on the decoupled, delayed model
   u(k) = K ξ(k) + T i*, with ξ = (î(k|k), u(k-1)[, z(k)]): the delay state u(k-1) is
   the virtual input the applied voltage amounts to, so the controller, not the
   simulator, carries the delay.
3. Decoupling: v = D_u(ω) u + D_x(ω) i_pred + ω λ_m e_q. With ``decoupling="discrete"``
   (default) D_u, D_x are chosen from the exact ZOH model so that the currents obey the
   per-axis models exactly at any speed; to first order in T_s they equal eq. (ctrlmods)
   (D_u = I, D_x i_pred = (-ω L_q i_pred,q, ω L_d i_pred,d)), which
   ``decoupling="continuous"`` uses as printed. The continuous form leaves a
   cross-coupling of the order of (ω T_s / 2)(L_q/L_d) ≈ 25 % at 11400 rpm (the input
   matrix rotates within a sample); see docs/current_loop.md.
4. Modulation d = 2 v / v_dc with the measured v_dc, limited to the circle |d| ≤ d_max;
   the observer and the delay state are then driven by the limited (applied) voltage,
   which is the anti-windup; the optional integrator is frozen while limited.
5. Dead-time compensation (``dead_time_comp_s`` > 0): the holding voltage includes the
   bridge's average error voltage, per phase (t_d/T_s) v_dc against the sign of the
   phase's predicted current at the modulation angle (``theta`` of ``step``), blended
   linearly to zero within ``dead_time_comp_band_A``; the observer's model takes the duty
   less that compensation as the voltage the machine receives.

Design (``design.design_current_loop``) runs once: LMI disk pole placement (cvxpy) and
the regulator equations; the controller's ``step`` uses plain floats and cached 2×2
matrices. ``step`` runs the compiled ``pmsg_current_step`` of ``pmsg_nmpc.native.kernels``
(the same arithmetic in C, ≈ 30× faster) when ``kernels.library()`` has it at
construction; ``_step_python`` below is its readable reference. The C law is
``native/current_law.h``, the one the exported controller (``export-c``) compiles too.
"""

from __future__ import annotations

import ctypes
import math
from dataclasses import replace

import numpy as np

import pmsg_nmpc.native.kernels as kernels
from pmsg_nmpc.control.current_loop.design import (
    CurrentLoopDesign,
    CurrentLoopParams,
    coupled_zoh_model,
    decoupling_matrices,
)
from pmsg_nmpc.params import MachineParams, ParameterError

# The reference governor (CurrentController._governed; i_govern, v_govern in current_law.h).
GOVERN_CURRENT = 0.98  # acts at or above this share of I_peak (reference or current)
GOVERN_VOLTAGE = 0.95  # keeps the reference's holding voltage within this share of the
# modulator's circle: the rest is the loop's room to move the current
GOVERN_BEYOND = 6.0 / 5.0  # at any current, keeps it within this share (1.2; the C law
# computes it as (LAW_REAL)6 / 5, the same double): a reference far beyond the voltage
# limit drives the saturated loop's currents past I_peak faster than the current limit
# can catch (pi-id0 at 81 kW and 8000 rpm asks 1.5 of the circle); within their reach the
# other controllers ask at most 1.18 of it in the shipped cases (the pulsed 330 µF bus)


def dead_time_gains(params: CurrentLoopParams) -> tuple[float, float]:
    """The law's dead-time compensation (dt_comp, dt_band): a phase loses t_d/T_s of v_dc
    against its current's sign, 2 t_d/T_s of duty (over half v_dc), times the 2/3 of the
    amplitude-invariant Park transform; and the band (A) within which a phase's
    compensation falls linearly to zero."""
    return 2.0 / 3.0 * (2.0 * params.dead_time_comp_s / params.T_s), params.dead_time_comp_band_A


def device_drop_gain(params: CurrentLoopParams) -> float:
    """The law's device-drop compensation drop_comp (V): a phase loses v_0 against its
    current's sign, v_0/(v_dc/2) of duty, times the 2/3 of the amplitude-invariant Park
    transform."""
    return 2.0 / 3.0 * params.device_drop_comp_V


class CurrentController:
    """Discrete current controller: ``step(i_dq_measured, v_dc, omega_r, i_dq_ref) -> (d_d, d_q)``.

    Call every T_s with the samples of that instant. With ``delay == 1`` the caller
    applies the returned duty during the next interval; the controller assumes the duty
    it returned on the previous call is the one applied now (``reset`` sets the first).
    After each step, ``saturated`` tells whether the duty was limited.
    """

    def __init__(self, design: CurrentLoopDesign, machine: MachineParams | None = None) -> None:
        if machine is not None and machine != design.machine:
            raise ParameterError("machine differs from the one the design was made for")
        self.design = design
        self.machine = design.machine
        self.delay = design.params.delay
        ax = (design.d, design.q)
        self._d_max = design.params.d_max
        self._i_govern = GOVERN_CURRENT * self.machine.i_peak
        self._a = (ax[0].a, ax[1].a)
        self._b = (ax[0].b, ax[1].b)
        # u that holds a current i constant in the per-axis model: u = (1 - a)/b · i.
        self._hold = ((1.0 - ax[0].a) / ax[0].b, (1.0 - ax[1].a) / ax[1].b)
        self._l_i = (ax[0].observer_gain, ax[1].observer_gain)
        self._l_delta = (ax[0].disturbance_gain, ax[1].disturbance_gain)
        self._T = (ax[0].T, ax[1].T)
        self._k_i = (float(ax[0].K[0, 0]), float(ax[1].K[0, 0]))
        self._k_u = (float(ax[0].K[0, 1]), float(ax[1].K[0, 1])) if self.delay else (0.0, 0.0)
        self._omega_cached: float | None = None
        # The machine of the per-speed model and the decoupling: the design's, or the one
        # learnt online (``use_machine``, with adaptation); the per-axis laws stay designed.
        self._decoupled: MachineParams = self.machine
        self._dt_comp, self._dt_band = dead_time_gains(design.params)
        self._drop_comp = device_drop_gain(design.params)
        # Whether the law compensates the bridge (it then needs the modulation angle).
        self.compensates = self._dt_comp != 0.0 or self._drop_comp != 0.0
        # The ADC's instant after the carrier peak (s): with a dead time every pulse is
        # centred t_d/2 late and so is the ripple's mean; the loop's designer, who knows
        # t_d, triggers the sample there (docs/current_loop.md).
        self.sample_delay = 0.5 * design.params.dead_time_comp_s
        # The compiled step (kernels.current_step: the law of native/current_law.h) reads
        # the gains and the per-speed model (filled by _model) from one struct and updates
        # the state struct in place.
        lib = kernels.library()
        self._step_c = None if lib is None else lib.pmsg_current_step
        self._law = kernels.CurrentLawParams()
        gains = self._law.gains
        for name in ("a", "b", "hold", "l_i", "l_delta", "T", "k_i", "k_u"):
            getattr(gains, name)[:] = getattr(self, "_" + name)
        gains.d_max, gains.delay = self._d_max, int(self.delay)
        gains.i_govern, gains.v_govern = self._i_govern, GOVERN_VOLTAGE
        gains.dt_comp, gains.dt_band = self._dt_comp, self._dt_band
        gains.drop_comp = self._drop_comp
        self._law_model = np.ctypeslib.as_array(kernels.model_array(self._law))
        self._state = kernels.CurrentLawState()
        self._addresses = tuple(
            kernels.void_pointer(ctypes.addressof(x)) for x in (self._law, self._state)
        )
        self._out = kernels.ffi().new("double[3]")  # d_d, d_q, saturated
        self.reset()

    def reset(self, i_dq=(0.0, 0.0), d_dq=(0.0, 0.0)) -> None:
        """Restart from currents ``i_dq`` (A) with duty ``d_dq`` being applied now."""
        self._prior = [float(i_dq[0]), float(i_dq[1])]
        self._delta = [0.0, 0.0]  # disturbance estimate (A per sample)
        self._d_applied = [float(d_dq[0]), float(d_dq[1])]
        self._comp = (0.0, 0.0)  # the dead-time compensation in the duty being applied
        self._theta = 0.0
        st = self._state
        st.comp[:] = self._comp
        st.prior[:], st.delta[:], st.d_applied[:] = self._prior, self._delta, self._d_applied
        st.saturated = 0
        self.saturated = False

    @property
    def compensation(self) -> tuple[float, float]:
        """The bridge compensation (dq duty: the dead time's and the devices' average error,
        0 without one) in the duty the last ``step`` returned: what that duty holds beyond
        the voltage the machine is meant to receive (the flux estimator takes it off)."""
        if self._step_c is None:
            return self._comp
        comp = self._state.comp
        return comp[0], comp[1]

    def use_machine(self, machine: MachineParams) -> None:
        """Predict and decouple with ``machine`` from the next step on (the machine as
        learnt online: the flux estimator's λ_m and L_q, ``Adaptation.decouple``): the
        per-speed model Φ, Γ, e and the decoupling D_u, D_x, v_0 are rebuilt for it, so
        that the per-axis laws see the dynamics they were designed for on that machine.
        The gains, the observer's and the reference governor's share stay the design's."""
        if machine != self._decoupled:
            self._decoupled = machine
            self._omega_cached = None  # the next step rebuilds the model (``_model``)

    def _model(self, omega_r: float):
        """Φ, Γ, e and the decoupling matrices at ω_r, as nested lists, and the
        compensation's edge model (ω_r, ripple_d, ripple_q, T_s/4), cached per speed."""
        if omega_r != self._omega_cached:
            m, design = self._decoupled, self.design
            if m is not design.machine:  # the learnt machine (use_machine)
                design = replace(design, machine=m)
            T_s = design.params.T_s
            Phi, Gamma, e = coupled_zoh_model(m, omega_r, T_s)
            D_u, D_x, v_0 = decoupling_matrices(design, omega_r)
            # the compensation's edge currents (current_law_model_t): ω, the dq ripple per
            # volt of a quarter period's volt-seconds (Park's 2/3 in it), T_s/4
            edges = (
                float(omega_r),
                (2.0 / 3.0) * (0.25 * T_s) / m.L_d,
                (2.0 / 3.0) * (0.25 * T_s) / m.L_q,
                0.25 * T_s,
            )
            self._cache = (*(x.tolist() for x in (Phi, Gamma, e, D_u, D_x, v_0)), edges)
            self._law_model[:] = np.concatenate(
                [*(np.ravel(x) for x in (Phi, Gamma, e, D_u, D_x, v_0)), edges]
            )
            self._omega_cached = omega_r
        return self._cache

    def step(
        self, i_dq_measured, v_dc: float, omega_r: float, i_dq_ref, theta: float = 0.0
    ) -> tuple[float, float]:
        """Duty (d_d, d_q) for the measured currents (A), bus voltage (V), speed (rad/s);
        ``theta`` (rad): the electrical angle at which the duty will be modulated (the
        middle of the interval it is applied over), used only by the dead-time
        compensation."""
        if self._step_c is None:
            self._theta = theta
            return self._step_python(i_dq_measured, v_dc, omega_r, i_dq_ref)
        if omega_r != self._omega_cached:
            self._model(omega_r)
        g, st = self._addresses
        if self.compensates:
            self._state.theta = theta
        y, ref = i_dq_measured, i_dq_ref
        out = self._out
        self._step_c(g, st, y[0], y[1], v_dc, ref[0], ref[1], out)
        self.saturated = out[2] != 0.0
        return out[0], out[1]

    def _governed(self, ref, x_f, delta, half_vdc, D_u, D_x, v_0) -> tuple[float, float]:
        """The reference governor: near the current limit (|i*| or the filtered |i| at
        least ``GOVERN_CURRENT`` I_peak), a reference whose holding voltage exceeds
        ``GOVERN_VOLTAGE`` of the modulator's circle has its q current reduced until it
        does not. Where the bus falls under a load beyond the machine's capability the
        voltage no longer holds the reference; without this the current loop saturates
        and i_d runs past I_peak (the back-EMF drives it). With it the torque yields
        first: the machine gives its current limit, the bus falls, and the undervoltage
        protection trips. Away from the current limit it acts only on a reference whose
        holding voltage exceeds ``GOVERN_BEYOND`` of the circle, and lowers its q current
        to that share: such a reference (i_d* = 0 beyond its voltage limit) otherwise
        saturates the loop so deeply that i_d runs past I_peak within a few samples."""
        i_govern = self._i_govern
        at_limit = math.hypot(x_f[0], x_f[1]) >= i_govern or math.hypot(ref[0], ref[1]) >= i_govern
        b, hold = self._b, self._hold
        lim = (GOVERN_VOLTAGE if at_limit else GOVERN_BEYOND) * self._d_max * half_vdc
        # h(ref) = M ref + n, the voltage that holds ref: p its d part with n, q its q part
        n0 = -(D_u[0][0] * (delta[0] / b[0]) + D_u[0][1] * (delta[1] / b[1]))
        n1 = -(D_u[1][0] * (delta[0] / b[0]) + D_u[1][1] * (delta[1] / b[1]))
        n0 += v_0[0]
        n1 += v_0[1]
        p0 = (D_u[0][0] * hold[0] + D_x[0][0]) * ref[0] + n0
        p1 = (D_u[1][0] * hold[0] + D_x[1][0]) * ref[0] + n1
        q0 = (D_u[0][1] * hold[1] + D_x[0][1]) * ref[1]
        q1 = (D_u[1][1] * hold[1] + D_x[1][1]) * ref[1]
        if not ((p0 + q0) * (p0 + q0) + (p1 + q1) * (p1 + q1) > lim * lim):
            return ref
        pp = p0 * p0 + p1 * p1
        pq = p0 * q0 + p1 * q1
        qq = q0 * q0 + q1 * q1
        if pp < lim * lim:  # the one root in (0, 1) of |p + s q| = lim
            return ref[0], ref[1] * ((-pq + math.sqrt(pq * pq + qq * (lim * lim - pp))) / qq)
        return ref[0], 0.0

    def _compensation_duty(
        self, i, theta: float, half_vdc: float, d=(0.0, 0.0), omega: float = 0.0
    ) -> tuple[float, float]:
        """The duty (dq) the dead time and the devices' drop take from the bridge at
        predicted currents ``i`` (A), modulation angle ``theta`` (rad), half the bus
        voltage ``half_vdc`` (V), with the duty ``d`` (dq) the compensation goes into and
        the speed ``omega`` (rad/s): per phase, from clamp(i_x / band, -1, 1) at its two
        commanded PWM edges (the current there: ``i`` turned to the edge's angle, plus the
        PWM ripple from the three legs' volt-seconds against their average, over L_d and
        L_q), what the dead time takes at each edge (t_d, or a pulse shorter than t_d
        whole) times 2 t_d/T_s, plus the two signs' mean times v_0/(v_dc/2), back to dq
        (current_law_edges and current_law_compensation_duty in current_law.h, the same
        operations)."""
        return self._compensation(self._edges(i, theta, half_vdc, omega), d, half_vdc)

    def _edges(self, i, theta: float, half_vdc: float, omega: float):
        """What both passes of the compensation share at one sample (current_law_edges):
        the phases' axes (cos, sin), the predicted currents along them and their
        derivatives in the angle, the ripple's coupling from each leg y into each phase
        x's current (A per quarter period of v_dc/2 beyond the leg's average) and ω T_s/4."""
        *_, (omega_m, ripple_d, ripple_q, quarter_t) = self._model(omega)
        co, si, r3 = math.cos(theta), math.sin(theta), 0.5 * math.sqrt(3.0)
        k_d = 2.0 * (ripple_d * half_vdc)
        k_q = 2.0 * (ripple_q * half_vdc)
        cs = (co, -0.5 * co + r3 * si, -0.5 * co - r3 * si)  # cos θ, θ ∓ 2π/3
        sn = (si, -0.5 * si - r3 * co, -0.5 * si + r3 * co)
        ix = tuple(i[0] * cs[x] - i[1] * sn[x] for x in range(3))
        di = tuple(-(i[0] * sn[x]) - i[1] * cs[x] for x in range(3))  # d i_x / d θ
        kc = [k_d * c for c in cs]
        ks = [k_q * c for c in sn]
        ripple = [[0.0] * 3 for _ in range(3)]
        for x in range(3):
            for y in range(x, 3):
                ripple[x][y] = kc[x] * cs[y] + ks[x] * sn[y]
                ripple[y][x] = ripple[x][y]
        return cs, sn, ix, di, ripple, omega_m * quarter_t

    def _compensation(self, edges, d, half_vdc: float) -> tuple[float, float]:
        """One pass of the compensation (current_law_compensation_duty with
        current_law_phase_signs) with the duty ``d`` (dq) it goes into, from ``edges``
        (``_edges``); its sums are twice their value and the gains halved, as in C."""
        cs, sn, ix, di, ripple, turn = edges
        band = self._dt_band
        # (1 ± d_x) times this is a pulse over t_d: T_s/(2 t_d) = 2/(3 dt_comp)
        per_t_d = 2.0 / (3.0 * self._dt_comp) if self._dt_comp != 0.0 else 0.0
        u_s = 1.5 * self._dt_comp  # the sample's delay t_s = t_d/2 in quarter periods
        u_d = u_s + u_s  # t_d
        per_band = 1.0 / band
        turn_s = turn * u_s
        dx, legs, share = [], [], []
        for x in range(3):  # the phase duties (within the carrier's range), each leg's edges
            dd = d[0] * cs[x] - d[1] * sn[x]
            dx.append(1.0 if dd > 1.0 else (-1.0 if dd < -1.0 else dd))
            rise = 1.0 - dx[x]
            fall = 3.0 + dx[x]
            carried = 0.0
            if ix[x] > 0.0:
                rise += u_d
            else:
                carried = u_d - rise  # the last period's falling edge, t_d late
                carried = carried if carried > 0.0 else 0.0
                fall += u_d
                fall = fall if fall < 4.0 else 4.0
                if carried >= rise:  # the low pulse at the carrier peak lost whole
                    carried = 0.0
                    rise = 0.0
            legs.append((carried, rise, fall))
            share.append(0.25 * (carried + (fall - rise) if fall > rise else carried))
        at_s = [_high_early(leg, u_s) for leg in legs]  # at the sample
        lin, off = [], []
        for x in range(3):  # phase x's ripple at u: Σ_y M_xy high_y(u) - u lin_x - off_x
            r = ripple[x]
            lin.append(r[0] * share[0] + r[1] * share[1] + r[2] * share[2])
            off.append(r[0] * at_s[0] + r[1] * at_s[1] + r[2] * at_s[2] - u_s * lin[x])
        sum_c = 0.0
        sum_s = 0.0
        drop_c = 0.0
        drop_s = 0.0
        for x in range(3):
            r = ripple[x]
            u = 1.0 - dx[x]  # the rising edge, in quarter periods after the carrier peak
            v = 4.0 - u  # the falling edge
            # the rotor's turn from each edge to the pulses' centre (θ, t_s late), and
            # from where each edge's loss is made
            d_0 = turn * (1.0 + dx[x])
            d_r = d_0 + turn_s
            d_f = d_0 - turn_s
            rise = ix[x] * (1.0 - 0.5 * d_r * d_r) - di[x] * (d_r - d_r * d_r * d_r / 6.0)
            rise += (
                r[0] * _high_early(legs[0], u)
                + r[1] * _high_early(legs[1], u)
                + r[2] * _high_early(legs[2], u)
                - u * lin[x]
                - off[x]
            )
            fall = ix[x] * (1.0 - 0.5 * d_f * d_f) + di[x] * (d_f - d_f * d_f * d_f / 6.0)
            fall += (
                r[0] * _high_late(legs[0], v)
                + r[1] * _high_late(legs[1], v)
                + r[2] * _high_late(legs[2], v)
                - v * lin[x]
                - off[x]
            )
            s_rise = rise * per_band
            s_rise = 1.0 if s_rise > 1.0 else (-1.0 if s_rise < -1.0 else s_rise)
            s_fall = fall * per_band
            s_fall = 1.0 if s_fall > 1.0 else (-1.0 if s_fall < -1.0 else s_fall)
            # what the bridge can lose at each edge: t_d, or a pulse shorter than t_d whole
            w_h = (1.0 + dx[x]) * per_t_d
            w_h = 1.0 if w_h > 1.0 else w_h
            w_l = (1.0 - dx[x]) * per_t_d
            w_l = 1.0 if w_l > 1.0 else w_l
            # what each edge loses (twice), in dq at the rotor's angle when it is lost (t_d/2
            # after the commanded edge, ω (T_s/2 - t_r) before or after the pulses' centre)
            lost_r = w_h * (1.0 + s_rise)
            lost_f = w_l * (1.0 - s_fall)
            a = (lost_r - lost_f) * (1.0 - 0.5 * d_0 * d_0)
            b = (lost_r + lost_f) * (d_0 - d_0 * d_0 * d_0 / 6.0)
            sum_c += a * cs[x] + b * sn[x]
            sum_s += a * sn[x] - b * cs[x]
            drop_c += cs[x] * (s_rise + s_fall)  # the devices' drop: the two signs (twice)
            drop_s += sn[x] * (s_rise + s_fall)
        return self._compensation_of(sum_c, sum_s, drop_c, drop_s, half_vdc)

    def _compensation_of(self, sum_c, sum_s, drop_c, drop_s, half_vdc) -> tuple[float, float]:
        """The compensation's duty (dq) from its sums (twice their value):
        current_law_compensation_of."""
        k = 0.5 * self._dt_comp
        c_d = k * sum_c
        c_q = -(k * sum_s)
        if self._drop_comp != 0.0:
            k = 0.5 * (self._drop_comp / half_vdc)
            c_d += k * drop_c
            c_q -= k * drop_s
        return c_d, c_q

    def _estimate(self, edges, d, half_vdc: float) -> tuple[float, float]:
        """The first pass (current_law_compensation_estimate): the compensation with the
        duty ``d`` being applied, for the second pass's estimate of the duty it goes
        into; each phase's sign once, at the predicted current along its axis (no ripple,
        no turn), each edge weighted by what it can lose."""
        cs, sn, ix, *_ = edges
        per_t_d = 2.0 / (3.0 * self._dt_comp) if self._dt_comp != 0.0 else 0.0
        per_band = 1.0 / self._dt_band
        dead_c = dead_s = drop_c = drop_s = 0.0
        for x in range(3):
            dd = d[0] * cs[x] - d[1] * sn[x]
            dx = 1.0 if dd > 1.0 else (-1.0 if dd < -1.0 else dd)
            sign = ix[x] * per_band
            sign = 1.0 if sign > 1.0 else (-1.0 if sign < -1.0 else sign)
            w_h = (1.0 + dx) * per_t_d
            w_h = 1.0 if w_h > 1.0 else w_h
            w_l = (1.0 - dx) * per_t_d
            w_l = 1.0 if w_l > 1.0 else w_l
            lost = w_h * (1.0 + sign) - w_l * (1.0 - sign)
            dead_c += lost * cs[x]
            dead_s += lost * sn[x]
            drop_c += cs[x] * (sign + sign)
            drop_s += sn[x] * (sign + sign)
        return self._compensation_of(dead_c, dead_s, drop_c, drop_s, half_vdc)

    def _step_python(self, i_dq_measured, v_dc: float, omega_r: float, i_dq_ref):
        """The reference of ``kernels.current_step``: ``step`` in Python on lists."""
        Phi, Gamma, e, D_u, D_x, v_0, _ = self._model(omega_r)
        half_vdc = 0.5 * max(float(v_dc), 1.0)  # guard a dead bus: no division by ~0
        y = (float(i_dq_measured[0]), float(i_dq_measured[1]))
        ref = (float(i_dq_ref[0]), float(i_dq_ref[1]))
        a, b, hold = self._a, self._b, self._hold

        # Observer update at k: filtered currents and disturbance estimate.
        innovation = (y[0] - self._prior[0], y[1] - self._prior[1])
        x_f = [self._prior[j] + self._l_i[j] * innovation[j] for j in range(2)]
        delta = [self._delta[j] + self._l_delta[j] * innovation[j] for j in range(2)]

        def predict(x, d):
            w0 = d[0] * half_vdc + e[0]
            w1 = d[1] * half_vdc + e[1]
            return [
                Phi[0][0] * x[0]
                + Phi[0][1] * x[1]
                + Gamma[0][0] * w0
                + Gamma[0][1] * w1
                + delta[0],
                Phi[1][0] * x[0]
                + Phi[1][1] * x[1]
                + Gamma[1][0] * w0
                + Gamma[1][1] * w1
                + delta[1],
            ]

        ref = self._governed(ref, x_f, delta, half_vdc, D_u, D_x, v_0)
        dead = self.compensates
        comp = (0.0, 0.0)
        if self.delay:
            # i_pred: currents when the new duty takes effect. u_prev: the (effective)
            # virtual input the applied voltage amounts to in the per-axis model, x_f → i_pred.
            d_eff = self._d_applied
            if dead:  # the duty being applied holds a compensation
                d_eff = [d_eff[0] - self._comp[0], d_eff[1] - self._comp[1]]
            i_pred = predict(x_f, d_eff)
            u_prev = [(i_pred[j] - a[j] * x_f[j]) / b[j] for j in range(2)]
            u_eff = [
                self._k_i[j] * x_f[j] + self._k_u[j] * u_prev[j] + self._T[j] * ref[j]
                for j in range(2)
            ]
        else:
            i_pred = x_f
            u_eff = [self._k_i[j] * x_f[j] + self._T[j] * ref[j] for j in range(2)]
        # The disturbance adds b·u_δ = δ to the next current: command u_eff - δ/b.
        u_cmd = [u_eff[j] - delta[j] / b[j] for j in range(2)]
        u_hold = [hold[j] * i_pred[j] - delta[j] / b[j] for j in range(2)]

        # Voltage = holding part (keeps i_pred, includes the decoupling) + dynamic part.
        du = (u_cmd[0] - u_hold[0], u_cmd[1] - u_hold[1])
        h0 = D_u[0][0] * u_hold[0] + D_u[0][1] * u_hold[1] + D_x[0][0] * i_pred[0]
        h0 += D_x[0][1] * i_pred[1] + v_0[0]
        h1 = D_u[1][0] * u_hold[0] + D_u[1][1] * u_hold[1] + D_x[1][0] * i_pred[0]
        h1 += D_x[1][1] * i_pred[1] + v_0[1]
        g0 = D_u[0][0] * du[0] + D_u[0][1] * du[1]
        g1 = D_u[1][0] * du[0] + D_u[1][1] * du[1]
        if dead:  # the holding voltage includes the dead time's and the devices' error
            # its edges are those of the duty it goes into: estimated from the one being
            # applied, then from the command with that compensation
            edges = self._edges(i_pred, self._theta, half_vdc, omega_r)
            comp = self._estimate(edges, self._d_applied, half_vdc)
            d_est = ((h0 + g0) / half_vdc + comp[0], (h1 + g1) / half_vdc + comp[1])
            comp = self._compensation(edges, d_est, half_vdc)
            h0 += comp[0] * half_vdc
            h1 += comp[1] * half_vdc
        v_limit = self._d_max * half_vdc
        alpha = _step_fraction_within_circle(h0, h1, g0, g1, v_limit)
        self.saturated = alpha < 1.0
        if alpha > 0.0:
            v_d = h0 + alpha * g0
            v_q = h1 + alpha * g1
        else:
            # Even holding needs the whole circle (the reference, or where an infeasible
            # one led, is beyond the voltage limit): apply the whole command shortened
            # radially, the nearest voltage to it. The outer loop must keep references
            # inside the voltage ellipse; here the currents cannot be held.
            v_d = h0 + g0
            v_q = h1 + g1
            magnitude = math.hypot(v_d, v_q)
            self.saturated = magnitude > v_limit
            if self.saturated:
                v_d *= v_limit / magnitude
                v_q *= v_limit / magnitude
        d_d = v_d / half_vdc
        d_q = v_q / half_vdc

        # Anti-windup: observer and delay state are driven by the duty actually applied.
        self._delta = delta
        self._d_applied = [d_d, d_q]
        self._comp = comp
        if self.delay:
            self._prior = i_pred
        else:  # the machine receives the duty less the dead time's error
            self._prior = predict(x_f, [d_d - comp[0], d_q - comp[1]])
        return d_d, d_q


def _high_early(leg, u: float) -> float:
    """How long (quarter periods) a leg high on [0, c) and [r, f) (``leg`` = c, r, f) has
    been high ``u`` quarter periods after the carrier peak, for u in [0, 2] (f ≥ 2 there):
    current_law_high_early in current_law.h."""
    c, r, _ = leg
    high = u if u < c else c
    on = u - r
    return high + on if on > 0.0 else high


def _high_late(leg, v: float) -> float:
    """The same for v in [2, 4] (c ≤ t_d < 2 there): current_law_high_late."""
    c, r, f = leg
    on = (v if v < f else f) - r
    return c + on if on > 0.0 else c


def _step_fraction_within_circle(h0: float, h1: float, g0: float, g1: float, radius: float):
    """Largest α in [0, 1] with |h + α g| ≤ radius (0 if h itself is on or outside it)."""
    hh = h0 * h0 + h1 * h1
    r2 = radius * radius
    if hh >= r2:
        return 0.0
    end0, end1 = h0 + g0, h1 + g1
    if end0 * end0 + end1 * end1 <= r2:
        return 1.0
    gg = g0 * g0 + g1 * g1
    hg = h0 * g0 + h1 * g1
    return (-hg + math.sqrt(hg * hg + gg * (r2 - hh))) / gg
