"""Gates off: the bridge as a three-phase diode rectifier, in both plant models."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from pmsg_nmpc.frames import abc_to_dq0, dq0_to_abc
from pmsg_nmpc.params import BusParams, bmw_i3
from pmsg_nmpc.plant.averaged import AveragedPlant
from pmsg_nmpc.plant.machine import steady_state_duty
from pmsg_nmpc.plant.switching import SwitchingPlant

M = bmw_i3()
OMEGA = M.omega_r(7000.0)  # 4398 rad/s, 700 Hz
F_E = OMEGA / (2.0 * math.pi)
T = 25e-6
E_NAT = math.sqrt(3.0) * OMEGA * M.lambda_m  # 293.29 V: peak line-to-line back-EMF
NO_BLEED = BusParams(R=1e15)  # droop v/(RC) = 3e-7 V/s: no bleeder draw to speak of
N_PERIOD = round(1.0 / F_E / T)  # 57 intervals per electrical period


def no_load(v: float) -> float:
    return 0.0


def run(plant, x, n, load=no_load, theta=0.1, omega=OMEGA, gates_on=False):
    """Samples (n, 3) of the plant over n intervals of T."""
    out = np.empty((n, 3))
    x = np.asarray(x, dtype=float)
    for k in range(n):
        x = plant.advance(x, (0.3, 0.4), theta, omega, load, T, gates_on=gates_on)
        theta += omega * T
        out[k] = x
    return out


def phase_currents(samples, theta0=0.1, omega=OMEGA):
    theta = theta0 + omega * T * np.arange(1, len(samples) + 1)
    zero = np.zeros(len(samples))
    return dq0_to_abc(np.stack([samples[:, 1], samples[:, 2], zero], axis=-1), theta)


# ----------------------------------------------------------------- natural voltage
@pytest.mark.parametrize("plant_cls", [AveragedPlant, SwitchingPlant])
def test_conduction_threshold_is_the_peak_line_to_line_emf(plant_cls):
    # Current flows only while the line-to-line back-EMF exceeds v_dc: 10 mV above
    # √3 ω λ_m nothing flows over two electrical periods (currents exactly zero, the bus
    # unchanged but for the 3e-7 V/s droop), 10 mV below a short pulse (a few µs) flows
    # at every envelope peak: 12 peaks in the window (6 per period), so the bus rises in
    # 12 intervals, 13 or 14 if a pulse straddles a sample, and falls (droop) in the
    # other ≈ 100. 10 mV (3e-5 relative) pins the threshold far
    # tighter than the event search could blur it (the envelope peaks θ = kπ/3 are
    # checked exactly).
    plant = plant_cls(M, NO_BLEED)
    above = run(plant, [E_NAT + 0.01, 0.0, 0.0], 2 * N_PERIOD)
    assert np.all(above[:, 1:] == 0.0)
    assert np.all(np.abs(above[:, 0] - (E_NAT + 0.01)) < 1e-9)
    below = run(plant, [E_NAT - 0.01, 0.0, 0.0], 2 * N_PERIOD)
    v = np.concatenate([[E_NAT - 0.01], below[:, 0]])
    assert 12 <= np.count_nonzero(np.diff(v) > 0.0) <= 14
    assert np.all(below[:, 0] <= E_NAT + 1e-9)  # a 10 mV deficit charges, never overshoots


def test_slow_start_up_charges_to_the_natural_voltage_from_below():
    # Start-up: the machine spins up from 0 to 7000 rpm in 10 ms with the bus at 0 V and
    # no load. (The first, low-speed inrush does overshoot the then tiny envelope, by
    # ≈ 10 V, but the envelope soon outgrows it.) At speed the bus stays below √3 ω λ_m
    # and the deficit shrinks like 1/(number of pulses), since each pulse delivers a
    # charge ∝ deficit²: after 10 ms at speed it is measured at 1.5 V (0.5 %). Target
    # 1 %, and the current per pulse has died out: below 1 A in the last period, against
    # ≈ 400 A of short-circuit current λ_m/L_d.
    plant = AveragedPlant(M, NO_BLEED)
    x = np.zeros(3)
    theta = 0.0
    n_ramp = 400
    for k in range(n_ramp + 400):
        w = OMEGA * min(1.0, (k + 0.5) / n_ramp)
        x = plant.advance(x, (0.0, 0.0), theta, w, no_load, T, gates_on=False)
        theta += w * T
        if k >= n_ramp:
            assert x[0] < E_NAT
        if k >= n_ramp + 400 - N_PERIOD:
            assert np.hypot(x[1], x[2]) < 1.0
    assert 0.0 < E_NAT - x[0] < 0.01 * E_NAT


def abc_resistive_diode_reference(v0, t_end, theta0, bus, r_on=1e-5, r_off=1e5):
    """Independent model: every diode a resistor r_on forward, r_off reverse; the
    terminal voltages solved from the phase currents (a monotone piecewise-linear
    relation), the machine's dq equations fed with K(θ) v_abc; stiff, so Radau."""

    def g(u):
        return u / r_on if u > 0.0 else u / r_off

    def terminal(i_out, v):
        # g(u - v/2) - g(-u - v/2) = i_out, increasing in u, linear between ±v/2
        def f(u):
            return g(u - 0.5 * v) - g(-u - 0.5 * v)

        lo, hi = -0.5 * v, 0.5 * v
        if i_out <= f(lo):
            return lo + (i_out - f(lo)) / (f(lo) - f(lo - 1.0))
        if i_out <= f(hi):
            return lo + (i_out - f(lo)) * (hi - lo) / (f(hi) - f(lo))
        return hi + (i_out - f(hi)) / (f(hi + 1.0) - f(hi))

    def rhs(t, s):
        v, i_d, i_q = s
        theta = theta0 + OMEGA * t
        i_abc = dq0_to_abc([i_d, i_q, 0.0], theta)
        u = [terminal(-i, v) for i in i_abc]
        v_dq = abc_to_dq0(u, theta)
        i_up = sum(g(ux - 0.5 * v) for ux in u)
        i_low = sum(g(-ux - 0.5 * v) for ux in u)
        return [
            (0.5 * (i_up + i_low) - v / bus.R) / bus.C,
            (-M.r_s * i_d + OMEGA * M.L_q * i_q + v_dq[0]) / M.L_d,
            (-M.r_s * i_q - OMEGA * M.L_d * i_d - OMEGA * M.lambda_m + v_dq[1]) / M.L_q,
        ]

    sol = solve_ivp(
        rhs, (0.0, t_end), [v0, 0.0, 0.0], method="Radau", rtol=1e-8, atol=1e-6, max_step=5e-6
    )
    return sol.y[:, -1]


def test_inrush_at_speed_overcharges_the_bus_then_blocks():
    # Connecting an empty 1 mF bus to the machine already at 7000 rpm: the machine
    # inductance and C resonate, the inrush overcharges the bus well above √3 ω λ_m
    # (to 349.5 V), and from then on every diode blocks (currents exactly zero). An
    # independent model with resistive diodes (10 µΩ / 100 kΩ, scipy Radau) ends 0.03 V
    # lower (its forward resistance and leakage); target 0.1 V.
    bus = BusParams(C=1e-3, R=1e15)
    n = 240  # 6 ms
    samples = run(AveragedPlant(M, bus), [0.0, 0.0, 0.0], n)
    v_end = samples[-1, 0]
    assert v_end > 1.1 * E_NAT
    assert np.all(samples[-2 * N_PERIOD :, 1:] == 0.0)
    reference = abc_resistive_diode_reference(0.0, n * T, 0.1, bus)
    assert abs(reference[0] - v_end) < 0.1
    assert np.hypot(reference[1], reference[2]) < 0.01  # blocked there too (leakage)


# ------------------------------------------------------------ below: loaded rectifier
@pytest.mark.parametrize("r_load", [5.0, 2.0])
def test_loaded_rectifier_energy_balance_over_whole_periods(r_load):
    # Below the natural voltage, with a resistor on the bus: after 20 electrical periods
    # the rectifier is in periodic steady state; over the next 7 whole periods the
    # generated power -P_e = power to the DC node (capacitor, bleeder, load) + copper
    # loss + change of magnetic energy, from the recorded waveform (rows at every 1.25 µs
    # step and conduction event, trapezoid quadrature, error ∝ step²). Measured residual
    # 1e-6 of the energy and < 0.1 % of the copper loss; targets 2e-5 and 1 %, so a
    # missing loss term (copper loss is 0.2–0.5 % of the power) could not pass.
    bus = BusParams()
    plant = SwitchingPlant(M, bus, max_step=T / 20)

    def load(v):
        return v / r_load

    x = run(plant, [0.95 * E_NAT, 0.0, 0.0], 20 * N_PERIOD, load)[-1]
    n = 7 * N_PERIOD
    theta = 0.1 + OMEGA * T * 20 * N_PERIOD
    plant.start_recording(0.0)
    states = run(plant, x, n, load, theta=theta)
    wf = plant.stop_recording().waveform
    t, v, i_d, i_q = wf.t, wf.v_dc, wf.i_d, wf.i_q

    def integral(f):
        return float(np.sum(np.diff(t) * 0.5 * (f[1:] + f[:-1])))

    e_in = integral(-1.5 * OMEGA * (M.lambda_m * i_q + (M.L_d - M.L_q) * i_d * i_q))
    e_cu = integral(1.5 * M.r_s * (i_d**2 + i_q**2))
    e_node = 0.5 * bus.C * (v[-1] ** 2 - v[0] ** 2) + integral(v**2) * (1 / bus.R + 1 / r_load)
    w_mag = 0.75 * (M.L_d * i_d**2 + M.L_q * i_q**2)
    residual = e_in - e_node - e_cu - (w_mag[-1] - w_mag[0])
    power = e_node / (n * T)
    assert power > 10e3  # it is delivering (14 kW at 5 Ω, 33 kW at 2 Ω)
    assert abs(residual) < 2e-5 * e_in
    assert abs(residual) < 0.01 * e_cu
    # Periodic steady state below the natural voltage: the capacitor ends the 7 periods
    # within 0.1 % of the delivered energy of where it started.
    assert np.all(states[:, 0] < E_NAT)
    assert abs(0.5 * bus.C * (v[-1] ** 2 - v[0] ** 2)) < 1e-3 * e_node
    # The recorded rail states carry the bus current: s_x = 1 marks the upper diode
    # (current out of the machine, i_x ≤ 0); Σ s_x (-i_x) v_dc carries the node's energy.
    for i_x, s_x in ((wf.i_a, wf.s_a), (wf.i_b, wf.s_b), (wf.i_c, wf.s_c)):
        assert set(np.unique(s_x)) <= {0, 1}
        assert np.all(i_x[:-1][s_x[:-1] == 1] <= 1e-6)
    i_dc = -(wf.s_a * wf.i_a + wf.s_b * wf.i_b + wf.s_c * wf.i_c)
    # The rail state changes at a row, so the left value holds on each interval.
    e_bridge = float(np.sum(np.diff(t) * 0.5 * (v[:-1] + v[1:]) * i_dc[:-1]))
    assert e_bridge == pytest.approx(e_node, rel=0.01)


def test_gates_off_step_refinement_changes_nothing_measurable():
    # The fixed-step RK4 with located events: a 4× finer step changes the state after
    # 10 loaded electrical periods by < 1e-5 V / A (measured ≈ 1e-7).
    def load(v):
        return v / 5.0

    coarse = run(AveragedPlant(M, BusParams()), [0.95 * E_NAT, 0.0, 0.0], 10 * N_PERIOD, load)
    fine_plant = AveragedPlant(M, BusParams())
    fine_plant.gates_off_max_step = T / 16
    fine = run(fine_plant, [0.95 * E_NAT, 0.0, 0.0], 10 * N_PERIOD, load)
    assert np.abs(coarse - fine).max() < 1e-5
    assert np.abs(coarse[-N_PERIOD:, 1:]).max() > 10.0  # currents are flowing


# --------------------------------------------------------------- above: discharge only
def test_above_the_natural_voltage_nothing_flows_and_the_bus_discharges():
    # v_dc 10 % above √3 ω λ_m, a 50 Ω load and the 10 kΩ bleeder: every current is
    # exactly zero and the bus follows v0 exp(-t/(R_par C)) to RK4 accuracy (1e-9).
    bus = BusParams()
    v0 = 1.1 * E_NAT
    samples = run(SwitchingPlant(M, bus), [v0, 0.0, 0.0], 2 * N_PERIOD, lambda v: v / 50.0)
    assert np.all(samples[:, 1:] == 0.0)
    r_par = 1.0 / (1.0 / bus.R + 1.0 / 50.0)
    t = T * np.arange(1, len(samples) + 1)
    np.testing.assert_allclose(samples[:, 0], v0 * np.exp(-t / (r_par * bus.C)), rtol=1e-9)


def test_gate_trip_at_an_operating_point_freewheels_the_currents_into_the_bus():
    # Tripping at 540 V (above the 293 V natural voltage) from the 43.5 kW case-1 point:
    # the currents are forced to zero through the diodes against the bus, which takes
    # the magnetic energy and what the machine generates meanwhile; after that nothing
    # flows. 540 V across ≈ 0.1–0.3 mH kills 150 A in well under a millisecond.
    bus = BusParams()
    i_d, i_q = -62.0, -135.3
    samples = run(SwitchingPlant(M, bus), [540.0, i_d, i_q], 40)  # 1 ms
    zero = np.flatnonzero(np.all(samples[:, 1:] == 0.0, axis=1))
    assert zero.size and zero[0] < 20  # within 0.5 ms
    assert np.all(samples[zero[0] :, 1:] == 0.0)  # and stays blocked
    assert samples[zero[0], 0] > 540.0  # the bus was charged by the trip


# ------------------------------------------------------------- the two plants agree
def test_averaged_and_switching_plants_agree_exactly_gates_off():
    # Same code, same steps: identical states (==), inrush and a loaded case, with the
    # switching plant recording or not (recording must not change the result).
    def load(v):
        return v / 5.0

    for x0, ld in (([0.0, 0.0, 0.0], no_load), ([0.95 * E_NAT, 0.0, 0.0], load)):
        a = run(AveragedPlant(M, BusParams()), x0, 3 * N_PERIOD, ld)
        s = run(SwitchingPlant(M, BusParams()), x0, 3 * N_PERIOD, ld)
        recording = SwitchingPlant(M, BusParams())
        recording.start_recording(0.0)
        r = run(recording, x0, 3 * N_PERIOD, ld)
        recording.stop_recording()
        assert np.array_equal(a, s)
        assert np.array_equal(a, r)
        assert np.abs(a[:, 1:]).max() > 10.0  # something flowed


# ----------------------------------------------------------------- PWM is unchanged
def test_gates_on_is_bit_identical_to_omitting_the_keyword():
    d = steady_state_duty(-62.0, -135.3, OMEGA, 540.0, M)
    x0 = np.array([540.0, -62.0, -135.3])
    for plant in (AveragedPlant(M, BusParams()), SwitchingPlant(M, BusParams())):
        x_default = x_explicit = x0
        theta = 0.3
        for _ in range(5):
            x_default = plant.advance(x_default, d, theta, OMEGA, lambda v: v / 10.0, T)
            x_explicit = plant.advance(
                x_explicit, d, theta, OMEGA, lambda v: v / 10.0, T, gates_on=True
            )
            theta += OMEGA * T
            assert np.array_equal(x_default, x_explicit)
        # and the duties matter under PWM but not gates off
        off_1 = plant.advance(x0, d, 0.3, OMEGA, no_load, T, gates_on=False)
        off_2 = plant.advance(x0, (0.0, 0.0), 0.3, OMEGA, no_load, T, gates_on=False)
        assert np.array_equal(off_1, off_2)
        assert not np.array_equal(off_1, plant.advance(x0, d, 0.3, OMEGA, no_load, T))
