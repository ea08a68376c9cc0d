"""Switching plant (two-level bridge, sine PWM): exact edges, accuracy, physics, metrics."""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import pmsg_nmpc.native.kernels as kernels
from pmsg_nmpc.frames import abc_to_dq0, dq0_to_abc
from pmsg_nmpc.params import BusParams, ParameterError, bmw_i3
from pmsg_nmpc.plant.averaged import AveragedPlant
from pmsg_nmpc.plant.bus import averaged_bridge_current
from pmsg_nmpc.plant.machine import copper_loss, electrical_power, steady_state_voltage
from pmsg_nmpc.plant.switching import SwitchingPlant
from pmsg_nmpc.sim.metrics import current_ripple_pp, phase_current_thd

MACHINE = bmw_i3()
SPEED_RPM = 7000.0
OMEGA = MACHINE.omega_r(SPEED_RPM)  # 4398 rad/s, f_e = 700 Hz
F_E = OMEGA / (2.0 * math.pi)
T_SW = 25e-6
# Case-1 static optima (paper, Section V) at 43.5 kW and 62.25 kW.
CASE1_POINTS = [(-62.0, -135.3), (-93.5, -174.9)]
# The fixed-duty open loop with the default 1 mF bus is unstable even in the averaged
# model (eigenvalues ≈ +39 ± j4594 1/s for a resistive or constant-current load), so it
# has no steady state to compare; with 10 mF it is stable (slowest mode ≈ -30 1/s).
OPEN_LOOP_BUS = BusParams(C=10e-3)


def fixed_duties(i_d, i_q, v_dc=540.0):
    """Duties that hold (i_d, i_q) at steady state: d_dq = 2 v_dq / v_dc."""
    v_d, v_q = steady_state_voltage(i_d, i_q, OMEGA, MACHINE)
    return 2.0 * v_d / v_dc, 2.0 * v_q / v_dc


def matching_resistance(i_d, i_q, bus, v_dc=540.0):
    """Load resistance (Ω) that takes the averaged bridge current at v_dc, less the bleeder."""
    d_d, d_q = fixed_duties(i_d, i_q, v_dc)
    i_bridge = averaged_bridge_current(d_d, d_q, i_d, i_q)
    return v_dc / (i_bridge - v_dc / bus.R)


@cache
def open_loop_samples(i_d, i_q, f_sw=40e3, duration=0.15, bus=OPEN_LOOP_BUS):
    """Sampled states of the switching plant with fixed duties, started at the averaged
    steady state (v_dc = 540 V, currents at the optimum)."""
    plant = SwitchingPlant(MACHINE, bus, f_sw=f_sw)
    duties = fixed_duties(i_d, i_q)
    r_load = matching_resistance(i_d, i_q, bus)

    def load(v):
        return v / r_load

    T = 1.0 / f_sw
    x = np.array([540.0, i_d, i_q])
    theta = 0.3
    n = round(duration / T)
    out = np.empty((n, 3))
    for k in range(n):
        x = plant.advance(x, duties, theta, OMEGA, load, T)
        theta += OMEGA * T
        out[k] = x
    return out


def test_averaged_reference_is_at_rest():
    # The comparison below needs the averaged plant to sit exactly at (540 V, i_d, i_q).
    for i_d, i_q in CASE1_POINTS:
        r_load = matching_resistance(i_d, i_q, OPEN_LOOP_BUS)
        x = np.array([540.0, i_d, i_q])
        plant = AveragedPlant(MACHINE, OPEN_LOOP_BUS)
        for _ in range(40):
            x = plant.advance(
                x, fixed_duties(i_d, i_q), 0.0, OMEGA, lambda v, r=r_load: v / r, T_SW
            )
        np.testing.assert_allclose(x, [540.0, i_d, i_q], atol=1e-9)


@pytest.mark.parametrize("i_d, i_q", CASE1_POINTS)
def test_open_loop_steady_state_matches_averaged(i_d, i_q):
    # Target: sampled dq currents within 0.5 A and v_dc within 0.5 V of the
    # averaged model at steady state. After 0.15 s (≈ 5 time constants of the slowest
    # mode) the last 20 ms (14 electrical periods) are taken, every sample checked.
    samples = open_loop_samples(i_d, i_q)
    tail = samples[-800:]
    deviation = np.abs(tail - [540.0, i_d, i_q]).max(axis=0)
    assert deviation[0] < 0.5
    assert deviation[1] < 0.5
    assert deviation[2] < 0.5
    # Steady state: the residual oscillation inside the window is small against the gap.
    assert np.ptp(tail[:, 1]) < 0.05


def test_switching_converges_to_averaged_with_frequency():
    # The gap to the averaged model is a second-order effect of the rotation during a
    # period (the centred pulse of width w averages a rotating vector with sinc(ω w/2)):
    # doubling f_sw must divide it by 4 (±10 %).
    i_d, i_q = CASE1_POINTS[0]
    gap_40k = open_loop_samples(i_d, i_q)[-800:, 1].mean() - i_d
    gap_80k = open_loop_samples(i_d, i_q, f_sw=80e3)[-1600:, 1].mean() - i_d
    assert abs(gap_40k) > 0.02  # the effect exists at all, else the ratio means nothing
    assert 3.6 < gap_40k / gap_80k < 4.4


def record_periods(plant, x, duties_seq, theta, omega, load, t0=0.0):
    """Advance over len(duties_seq) periods while recording; return (x_end, record)."""
    T = plant.period
    plant.start_recording(t0)
    for duties in duties_seq:
        x = plant.advance(x, duties, theta, omega, load, T)
        theta += omega * T
    return x, plant.stop_recording()


def carrier(t, T):
    """Symmetric triangular carrier: +1 at the period start and end, -1 at mid-period."""
    tau = np.mod(t, T) / T
    return np.where(tau < 0.5, 1.0 - 4.0 * tau, 4.0 * tau - 3.0)


# Duties over several periods, one over-modulating (a leg clamps for the whole period).
DUTY_SEQUENCE = [(0.55, 0.53), (0.60, 0.50), (-0.2, 0.9), (0.95, 0.6), (0.1, -0.3)]


def test_switch_states_follow_carrier_comparison():
    # Each interval's switch states equal (d_x > carrier) at its midpoint, with
    # d_abc = K⁻¹(θ_mid)(d_d, d_q, 0) from frames.dq0_to_abc and θ_mid the mid-period angle;
    # and every recorded switching instant is a carrier crossing of some leg (exact edges).
    plant = SwitchingPlant(MACHINE, BusParams())
    theta0 = 1.1
    _, rec = record_periods(
        plant, np.array([540.0, -60.0, -130.0]), DUTY_SEQUENCE, theta0, OMEGA, lambda v: 50.0
    )
    wf = rec.waveform
    T = plant.period
    k_period = np.minimum(np.floor(wf.t / T + 1e-9).astype(int), len(DUTY_SEQUENCE) - 1)
    theta_mid = theta0 + OMEGA * T * (k_period + 0.5)
    duty_dq0 = np.array([(*DUTY_SEQUENCE[k], 0.0) for k in k_period])
    d_abc = dq0_to_abc(duty_dq0, theta_mid)
    t_mid = 0.5 * (wf.t[:-1] + wf.t[1:])
    c_mid = carrier(t_mid, T)
    states = np.stack([wf.s_a, wf.s_b, wf.s_c], axis=1)[:-1]
    np.testing.assert_array_equal(states, (d_abc[:-1] > c_mid[:, None]).astype(int))
    c_edge = carrier(wf.t, T)
    at_peak = np.abs(wf.t / T - np.round(wf.t / T)) < 1e-9
    crossing = np.min(np.abs(d_abc - c_edge[:, None]), axis=1)
    assert np.all(crossing[~at_peak] < 1e-9)
    assert d_abc.max() > 1.0  # the sequence does exercise a clamped leg


def reference_rhs(t, x, s_abc, theta0, omega, bus, load):
    """Independent right-hand side in numpy from the Park transform of the frames module."""
    v, i_d, i_q = x
    theta = theta0 + omega * t
    v_abc = (2.0 * np.asarray(s_abc) - 1.0) * v / 2.0
    v_d, v_q, _ = abc_to_dq0(v_abc, theta)
    i_abc = dq0_to_abc([i_d, i_q, 0.0], theta)
    i_bridge = -float(np.dot(s_abc, i_abc))
    m = MACHINE
    di_d = (-m.r_s * i_d + omega * m.L_q * i_q + v_d) / m.L_d
    di_q = (-m.r_s * i_q - omega * m.L_d * i_d - omega * m.lambda_m + v_q) / m.L_q
    dv = (i_bridge - v / bus.R - load(v)) / bus.C
    return [dv, di_d, di_q]


def test_integration_matches_adaptive_reference():
    # Between the switching instants the plant's RK4 (step ≤ T/4) must agree with an
    # adaptive 8th-order integration (rtol 1e-11) of an independently written model over
    # five periods: to 1e-6 A and 1e-6 V (the RK4 error estimate is ~1e-7).
    bus = BusParams()
    theta0 = 0.4

    def load(v):
        return v / 6.7

    x0 = np.array([540.0, -62.0, -135.3])
    plant = SwitchingPlant(MACHINE, bus)
    x_end, rec = record_periods(plant, x0, DUTY_SEQUENCE, theta0, OMEGA, load)
    wf = rec.waveform
    x = x0.copy()
    for k in range(len(wf.t) - 1):
        s_abc = (wf.s_a[k], wf.s_b[k], wf.s_c[k])
        sol = solve_ivp(
            reference_rhs,
            (wf.t[k], wf.t[k + 1]),
            x,
            method="DOP853",
            rtol=1e-11,
            atol=1e-9,
            args=(s_abc, theta0, OMEGA, bus, load),
        )
        x = sol.y[:, -1]
        # The plant's recorded state at each switching instant is checked, not only the end.
        np.testing.assert_allclose([wf.v_dc[k + 1], wf.i_d[k + 1], wf.i_q[k + 1]], x, atol=1e-6)
    np.testing.assert_allclose(x_end, x, atol=1e-6)


def test_halving_the_step_changes_nothing_measurable():
    # 10 ms (400 periods) with steps ≤ T/4 and ≤ T/8: the difference is the default step's
    # error; it must stay below 1e-6 A, 1e-6 V, far below the 0.5 A comparison tolerance.
    bus = BusParams()
    duties = fixed_duties(-62.0, -135.3)
    r_load = matching_resistance(-62.0, -135.3, bus)
    ends = []
    for step in (T_SW / 4, T_SW / 8):
        plant = SwitchingPlant(MACHINE, bus, max_step=step)
        x = np.array([540.0, -62.0, -135.3])
        theta = 0.0
        for _ in range(400):
            x = plant.advance(x, duties, theta, OMEGA, lambda v: v / r_load, T_SW)
            theta += OMEGA * T_SW
        ends.append(x)
    np.testing.assert_allclose(ends[0], ends[1], atol=1e-6)


def piecewise_linear_product(t, f, g):
    """∫ f g dt, exact when f and g are straight between samples."""
    dt = np.diff(t)
    f0, f1, g0, g1 = f[:-1], f[1:], g[:-1], g[1:]
    return float(np.sum(dt * ((f0 * g0 + f1 * g1) / 3.0 + (f0 * g1 + f1 * g0) / 6.0)))


@pytest.mark.parametrize("i_d, i_q", CASE1_POINTS)
def test_energy_balance_over_whole_electrical_periods(i_d, i_q):
    # Energy in (generated electrical power -P_e) = energy to the DC node (capacitor,
    # bleeder and load) + copper loss + change of magnetic energy, over 7 electrical
    # periods (10 ms = 400 carrier periods at 700 Hz), from the recorded waveform with
    # quadrature exact for piecewise-linear signals. Target: within 0.5 %. Copper
    # loss is only ≈ 0.4 % of the power, so the residual must also be below 5 % of it, or
    # a missing loss term would pass unnoticed.
    bus = OPEN_LOOP_BUS
    r_load = matching_resistance(i_d, i_q, bus)

    def load(v):
        return v / r_load

    duties = fixed_duties(i_d, i_q)
    plant = SwitchingPlant(MACHINE, bus)
    n = round(7 / F_E / T_SW)
    assert abs(n * T_SW * F_E - 7) < 1e-9
    _, rec = record_periods(
        plant, np.array([540.0, i_d, i_q]), [duties] * n, 0.0, OMEGA, load, t0=0.0
    )
    wf = rec.waveform
    t, one = wf.t, np.ones_like(wf.t)
    m = MACHINE
    e_in = (
        -1.5
        * OMEGA
        * (
            m.lambda_m * piecewise_linear_product(t, wf.i_q, one)
            + (m.L_d - m.L_q) * piecewise_linear_product(t, wf.i_d, wf.i_q)
        )
    )
    e_cu = (
        1.5
        * m.r_s
        * (
            piecewise_linear_product(t, wf.i_d, wf.i_d)
            + piecewise_linear_product(t, wf.i_q, wf.i_q)
        )
    )
    v = wf.v_dc
    e_node = 0.5 * bus.C * (v[-1] ** 2 - v[0] ** 2) + (
        1.0 / bus.R + 1.0 / r_load
    ) * piecewise_linear_product(t, v, v)
    w_mag = 0.75 * (m.L_d * wf.i_d**2 + m.L_q * wf.i_q**2)
    residual = e_in - e_node - e_cu - (w_mag[-1] - w_mag[0])
    assert e_in > 0.99 * (-electrical_power(i_d, i_q, OMEGA, m)) * 0.01  # it is generating
    assert abs(residual) < 0.005 * e_in
    assert abs(residual) < 0.05 * e_cu
    assert e_cu == pytest.approx(copper_loss(i_d, i_q, m) * 0.01, rel=0.01)

    # The bridge's own DC current, Σ s_x i_x from the recorded switch states, carries the
    # same energy to the node (0.1 %: phase currents are curved between samples).
    dt = np.diff(t)
    e_bridge = 0.0
    for i_x, s_x in ((wf.i_a, wf.s_a), (wf.i_b, wf.s_b), (wf.i_c, wf.s_c)):
        v0, v1, i0, i1 = v[:-1], v[1:], i_x[:-1], i_x[1:]
        e_bridge -= float(
            np.sum(s_x[:-1] * dt * ((v0 * i0 + v1 * i1) / 3.0 + (v0 * i1 + v1 * i0) / 6.0))
        )
    assert e_bridge == pytest.approx(e_node, rel=1e-3)


def test_ripple_scales_inversely_with_switching_frequency():
    # Between samples the current moves by (voltage / L) × (interval), so at the same
    # duties the peak-to-peak ripple halves when f_sw doubles (within 5 %).
    i_d, i_q = CASE1_POINTS[0]
    duties = fixed_duties(i_d, i_q)
    ripple = []
    for f_sw in (40e3, 80e3):
        plant = SwitchingPlant(MACHINE, BusParams(C=1.0), f_sw=f_sw)
        n = round(1 / F_E * f_sw)  # one electrical period
        _, rec = record_periods(
            plant, np.array([540.0, i_d, i_q]), [duties] * n, 0.0, OMEGA, lambda v: 0.0
        )
        ripple.append(current_ripple_pp(rec.ripple.i_d_pp, rec.ripple.i_q_pp))
    (d40, q40), (d80, q80) = ripple
    assert d40 > 1.0 and q40 > 1.0  # a ripple of several amperes exists
    assert d40 / d80 == pytest.approx(2.0, rel=0.05)
    assert q40 / q80 == pytest.approx(2.0, rel=0.05)


def test_thd_of_known_waveforms():
    # A pure sine sampled at irregular instants has THD ≈ 0; with 20 % 5th and 10 % 7th
    # harmonics it has THD = √(0.2² + 0.1²). 3.5 fundamental periods: only 3 are used.
    rng = np.random.default_rng(1)
    f1 = 700.0
    t = np.sort(rng.uniform(0.0, 3.5 / f1, 20000))
    t[0] = 0.0
    pure = 150.0 * np.cos(2 * np.pi * f1 * t + 0.3)
    assert phase_current_thd(t, pure, f1) < 1e-3
    distorted = pure + 30.0 * np.cos(5 * 2 * np.pi * f1 * t) + 15.0 * np.sin(7 * 2 * np.pi * f1 * t)
    assert phase_current_thd(t, distorted, f1) == pytest.approx(math.hypot(0.2, 0.1), rel=1e-3)


def test_thd_of_switching_current_is_the_pwm_ripple():
    # The phase current of the switched plant differs from its sinusoidal fundamental by
    # the PWM ripple: THD × (fundamental rms) must equal the rms of i_a minus K⁻¹ of the
    # mean dq current (within 5 %: the mean dq current is not exactly the fundamental).
    i_d, i_q = CASE1_POINTS[0]
    plant = SwitchingPlant(MACHINE, BusParams(C=1.0))
    n = round(2 / F_E / T_SW)
    _, rec = record_periods(
        plant, np.array([540.0, i_d, i_q]), [fixed_duties(i_d, i_q)] * n, 0.0, OMEGA, lambda v: 0.0
    )
    wf = rec.waveform
    thd = phase_current_thd(wf.t, wf.i_a, F_E)
    mean_dq = (
        piecewise_linear_product(wf.t, wf.i_d, np.ones_like(wf.t)),
        piecewise_linear_product(wf.t, wf.i_q, np.ones_like(wf.t)),
    )
    duration = wf.t[-1] - wf.t[0]
    fundamental = dq0_to_abc([mean_dq[0] / duration, mean_dq[1] / duration, 0.0], wf.theta)
    ripple = wf.i_a - fundamental[:, 0]
    ripple_rms = math.sqrt(piecewise_linear_product(wf.t, ripple, ripple) / duration)
    fundamental_rms = math.hypot(*mean_dq) / duration / math.sqrt(2.0)
    assert 0.005 < thd < 0.2  # a PWM ripple of some amperes on ≈ 150 A
    assert thd * fundamental_rms == pytest.approx(ripple_rms, rel=0.05)
    assert phase_current_thd(wf.t, wf.i_b, F_E) == pytest.approx(thd, rel=0.05)


def test_waveform_rows_and_ripple_are_consistent():
    plant = SwitchingPlant(MACHINE, BusParams())
    assert not plant.recording
    x_end, rec = record_periods(
        plant, np.array([540.0, -62.0, -135.3]), DUTY_SEQUENCE, 0.0, OMEGA, lambda v: 50.0, t0=0.2
    )
    assert not plant.recording
    wf = rec.waveform
    T = plant.period
    assert wf.t[0] == pytest.approx(0.2) and wf.t[-1] == pytest.approx(0.2 + 5 * T)
    assert np.all(np.diff(wf.t) > 0)
    np.testing.assert_allclose([wf.v_dc[-1], wf.i_d[-1], wf.i_q[-1]], x_end)
    # Phase currents are K⁻¹ of the dq currents at the recorded angle.
    i_abc = dq0_to_abc(np.stack([wf.i_d, wf.i_q, 0 * wf.t], axis=1), wf.theta)
    np.testing.assert_allclose(np.stack([wf.i_a, wf.i_b, wf.i_c], axis=1), i_abc, atol=1e-9)
    # Up to 6 edges per period (7 intervals) with no leg clamped.
    per_period = np.bincount(((wf.t[:-1] - 0.2) / T + 1e-9).astype(int))
    assert per_period.max() <= 7
    assert len(rec.ripple.t) == 5
    assert np.all(rec.ripple.i_d_pp >= 0) and np.all(rec.ripple.i_q_pp >= 0)
    assert set(wf.columns()) >= {"t_s", "i_a_A", "i_b_A", "i_c_A", "v_dc_V", "s_a", "s_b", "s_c"}


def test_dead_time_delays_the_edge_against_the_current():
    # With dead time t_d the rising edge comes t_d late when the phase current
    # (motor convention) is positive, the falling edge when it is negative.
    t_d = 0.5e-6
    plain = SwitchingPlant(MACHINE, BusParams())
    dead = SwitchingPlant(MACHINE, BusParams(), dead_time=t_d)
    x0 = np.array([540.0, -62.0, -135.3])
    duties = [fixed_duties(-62.0, -135.3)]
    theta = 0.7
    edges = {}
    for name, plant in (("plain", plain), ("dead", dead)):
        _, rec = record_periods(plant, x0, duties, theta, OMEGA, lambda v: 0.0)
        wf = rec.waveform
        edges[name] = {
            leg: (wf.t[1:][np.diff(s) == 1], wf.t[1:][np.diff(s) == -1])
            for leg, s in (("a", wf.s_a), ("b", wf.s_b), ("c", wf.s_c))
        }
    i_abc = dq0_to_abc([-62.0, -135.3, 0.0], theta)  # signs hold over the 25 µs period
    for leg, i_x in zip("abc", i_abc, strict=True):
        (rise0, fall0), (rise1, fall1) = edges["plain"][leg], edges["dead"][leg]
        assert len(rise0) == len(rise1) == 1 and len(fall0) == len(fall1) == 1
        expected_rise = rise0[0] + (t_d if i_x > 0 else 0.0)
        expected_fall = fall0[0] + (t_d if i_x < 0 else 0.0)
        assert rise1[0] == pytest.approx(expected_rise, abs=1e-12)
        assert fall1[0] == pytest.approx(expected_fall, abs=1e-12)


def _carried_case(t_d):
    """Two periods around the peak of phase a's duty at the 62.25 kW point (|d| = 0.87,
    i_a ≈ -175 A): its low pulse at the carrier peak between them is 2 t_on ≈ 1.6 µs."""
    i_d, i_q = CASE1_POINTS[1]
    d_d, d_q = fixed_duties(i_d, i_q)
    theta0 = -math.atan2(d_q, d_d) - OMEGA * T_SW  # d_a peaks at the periods' boundary
    t_on = []
    for k in range(2):
        mid = theta0 + OMEGA * T_SW * (k + 0.5)
        t_on.append((1.0 - (d_d * math.cos(mid) - d_q * math.sin(mid))) * T_SW / 4.0)
    plant = SwitchingPlant(MACHINE, BusParams(), dead_time=t_d)
    x0 = np.array([540.0, i_d, i_q])
    _, rec = record_periods(plant, x0, [(d_d, d_q)] * 2, theta0, OMEGA, lambda v: 0.0)
    wf = rec.waveform
    assert dq0_to_abc([i_d, i_q, 0.0], theta0 + OMEGA * T_SW)[0] < -150.0
    return wf, t_on, plant


def test_a_falling_edge_delayed_past_the_period_end_falls_in_the_next_period():
    # A negative phase current delays the falling edge by t_d; at T - t_on with t_on < t_d
    # that is past the period's end: the leg is still high at the carrier peak and falls
    # t_d - t_on into the next period, before that period's rising edge (at its t_on):
    # the low pulse loses t_d of its 2 t_on, as in a real bridge.
    t_d = 1e-6
    wf, (t_on1, t_on2), plant = _carried_case(t_d)
    assert t_on1 < t_d < t_on1 + t_on2
    fall = wf.t[1:][np.diff(wf.s_a) == -1]
    rise = wf.t[1:][np.diff(wf.s_a) == 1]
    np.testing.assert_allclose(rise, [t_on1, T_SW + t_on2], rtol=0, atol=1e-15)
    np.testing.assert_allclose(fall, [T_SW + t_d - t_on1], rtol=0, atol=1e-15)
    assert wf.s_a[wf.t == T_SW][0] == 1  # high at the sample instant between them
    # The plant keeps the last period's delayed edge for the next call, and only that
    assert plant.carried[0] >= 0.0 and plant.carried[1:] == [-1.0, -1.0]
    plant.advance(np.array([540.0, 0.0, 0.0]), (0.0, 0.0), 0.0, 0.0, lambda v: 0.0, T_SW, False)
    assert plant.carried == [-1.0, -1.0, -1.0]  # gates off: every switch off, none held


def test_a_low_pulse_shorter_than_the_dead_time_is_lost_whole():
    # With t_d > 2 t_on the next period's rising command comes before the delayed fall
    # and supersedes it: the leg stays high through the carrier peak.
    t_d = 2e-6
    wf, (t_on1, t_on2), _ = _carried_case(t_d)
    assert t_on1 + t_on2 < t_d
    changes = wf.t[1:][np.diff(wf.s_a) != 0]
    np.testing.assert_allclose(changes, [t_on1], rtol=0, atol=1e-15)  # high from then on


@pytest.mark.skipif(kernels.library() is None, reason="no C compiler")
def test_the_compiled_period_carries_edges_as_its_python_reference():
    # High modulation (|d| = 0.87) with 3 µs: falling edges are carried in a third of the
    # periods; the compiled kernel and the Python reference agree bit for bit, records too.
    i_d, i_q = CASE1_POINTS[1]
    duties = [fixed_duties(i_d, i_q)] * 400
    plants = [SwitchingPlant(MACHINE, BusParams(), dead_time=3e-6) for _ in range(2)]
    plants[0]._advance_c = None
    assert plants[1]._advance_c is not None
    ends, records, carried = [], [], 0
    for plant in plants:
        x, theta = np.array([540.0, i_d, i_q]), 0.3
        plant.start_recording(0.0)
        for d in duties:
            x = plant.advance(x, d, theta, OMEGA, lambda v: v / 6.7, T_SW)
            theta += OMEGA * T_SW
            carried += plant is plants[0] and max(plant.carried) >= 0.0
        ends.append(x)
        records.append(plant.stop_recording())
    assert carried > 100
    np.testing.assert_array_equal(ends[0], ends[1])
    for part in ("waveform", "ripple"):
        for name, column in vars(getattr(records[0], part)).items():
            np.testing.assert_array_equal(getattr(getattr(records[1], part), name), column)


def test_the_sample_inside_the_period_is_the_state_there_in_both_kernels():
    # sample_delay t_s: the state at t_s after the period's start (an event that switches
    # nothing), the compiled kernel and the Python reference bit for bit, with carried
    # edges (3 µs, |d| = 0.87); the record has no row for it. With t_s = 0 the sample is
    # the state passed in.
    i_d, i_q = CASE1_POINTS[1]
    d = fixed_duties(i_d, i_q)
    plants = [SwitchingPlant(MACHINE, BusParams(), dead_time=3e-6) for _ in range(2)]
    plants[0]._advance_c = None
    samples, ends = [], []
    for plant in plants:
        plant.sample_delay = 1.5e-6
        x, theta, kept = np.array([540.0, i_d, i_q]), 0.3, []
        plant.start_recording(0.0)
        for _ in range(200):
            x = plant.advance(x, d, theta, OMEGA, lambda v: v / 6.7, T_SW)
            theta += OMEGA * T_SW
            kept.append(plant.sample.copy())
        record = plant.stop_recording()
        samples.append(np.array(kept))
        ends.append(x)
    np.testing.assert_array_equal(samples[0], samples[1])
    np.testing.assert_array_equal(ends[0], ends[1])
    # the sample against the record: between the rows around t_s (straight to within the
    # back-EMF's curvature and the rotation, ≈ 0.1 A over a switching interval)
    wf = record.waveform
    t_sample = np.arange(200) * T_SW + 1.5e-6
    assert not np.isin(np.round(t_sample / 1e-12), np.round(wf.t / 1e-12)).any()
    for name, column in (("i_d", 1), ("i_q", 2)):
        between = np.interp(t_sample, wf.t, getattr(wf, name))
        assert float(np.max(np.abs(between - samples[1][:, column]))) < 0.1
    plant = SwitchingPlant(MACHINE, BusParams(), dead_time=3e-6)
    x0 = np.array([540.0, i_d, i_q])
    plant.advance(x0, d, 0.3, OMEGA, lambda v: v / 6.7, T_SW)
    np.testing.assert_array_equal(plant.sample, x0)
    with pytest.raises(ParameterError, match="sample_delay"):
        plant.sample_delay = 10e-6


def test_bad_arguments_are_parameter_errors():
    plant = SwitchingPlant(MACHINE, BusParams())
    x = np.array([540.0, 0.0, 0.0])
    with pytest.raises(ParameterError, match="dt"):
        plant.advance(x, (0.0, 0.0), 0.0, OMEGA, lambda v: 0.0, 50e-6)
    with pytest.raises(ParameterError, match="f_sw"):
        SwitchingPlant(MACHINE, BusParams(), f_sw=-1.0)
    with pytest.raises(ParameterError, match="dead_time"):
        SwitchingPlant(MACHINE, BusParams(), dead_time=10e-6)
    with pytest.raises(RuntimeError):
        plant.stop_recording()


# ---------------------------------------------------------------------- closed loop targets


@cache
def closed_loop_runs(case):
    """The shipped scenario run on the switching and on the averaged model."""
    from pmsg_nmpc.sim.build import run_scenario
    from pmsg_nmpc.sim.scenario import load_scenario

    scenario = load_scenario(case)
    return scenario, {
        model: run_scenario(scenario.with_options(model=model))
        for model in ("switching", "averaged")
    }


@pytest.mark.parametrize("case", ["case1", "case2"])
def test_closed_loop_on_switching_model_meets_the_targets(case):
    # Same targets as on the averaged model: v_dc inside [v_min, v_max] throughout and
    # back within ±1 % of v_ref within 10 ms of every load event; at the end of each load
    # level (last 10 ms, every sample) the currents within 0.5 A of the static optimum
    # (with r_s, which the NMPC's model includes) and within 0.5 A / 0.5 V of the averaged
    # run; |d| ≥ 0.99 at 81 kW (case 2: the voltage limit binds).
    from pmsg_nmpc.control.optimal import optimal_currents
    from pmsg_nmpc.sim.metrics import compute_metrics, level_windows

    scenario, runs = closed_loop_runs(case)
    sw, av = runs["switching"], runs["averaged"]
    bus = scenario.bus
    assert not sw.ended_early and sw.regulation_lost_at is None
    v = sw["v_dc"]
    assert bus.v_min <= v.min() and v.max() <= bus.v_max
    metrics = compute_metrics(sw, scenario.machine, bus)
    assert len(metrics["events"]) == len(scenario.load.event_times) >= 1
    for event in metrics["events"]:
        assert event["settling_time_ms"] <= 10.0

    t = sw["t"]
    np.testing.assert_array_equal(t, av["t"])
    speed = scenario.speed.rpm(0.0)
    for start, end in level_windows(sw):
        load = scenario.load.at(start)
        p_bus = load.power + bus.v_ref**2 / bus.R  # constant-power load + bleeder
        opt = optimal_currents(scenario.machine, speed, p_bus, bus.v_ref, include_rs=True)
        window = (t >= end - 0.01) & (t < end)
        assert np.abs(sw["i_d"][window] - opt.i_d).max() < 0.5
        assert np.abs(sw["i_q"][window] - opt.i_q).max() < 0.5
        assert np.abs(sw["i_d"][window] - av["i_d"][window]).max() < 0.5
        assert np.abs(sw["i_q"][window] - av["i_q"][window]).max() < 0.5
        assert np.abs(sw["v_dc"][window] - av["v_dc"][window]).max() < 0.5
        if abs(p_bus - 81e3) < 1.0:
            d_abs = np.hypot(sw["d_d"][window], sw["d_q"][window])
            assert d_abs.max() >= 0.99
            assert opt.binding == "voltage"
