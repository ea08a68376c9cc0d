"""Averaged plant: energy balance, steady state at the optimum, loads."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from pmsg_nmpc.control.optimal import optimal_currents
from pmsg_nmpc.params import BusParams, ParameterError, bmw_i3
from pmsg_nmpc.plant.averaged import AveragedPlant, averaged_derivative
from pmsg_nmpc.plant.bus import averaged_bridge_current
from pmsg_nmpc.plant.loads import (
    ConstantCurrentLoad,
    ConstantPowerLoad,
    LoadProfile,
    ResistiveLoad,
)
from pmsg_nmpc.plant.machine import (
    copper_loss,
    electrical_power,
    steady_state_voltage,
    terminal_power,
    torque,
)

M, BUS = bmw_i3(), BusParams()


@given(
    st.floats(100, 800),
    st.floats(-1, 1),
    st.floats(-1, 1),
    st.floats(-400, 400),
    st.floats(-400, 400),
)
def test_bridge_power_equals_dc_node_power(v_dc, d_d, d_q, i_d, i_q):
    # Lossless bridge: (3/2)(v_d i_d + v_q i_q) drawn on the AC side = -v_dc i_bridge.
    p_ac = terminal_power(i_d, i_q, 0.5 * d_d * v_dc, 0.5 * d_q * v_dc)
    p_dc = v_dc * averaged_bridge_current(d_d, d_q, i_d, i_q)
    assert p_ac == pytest.approx(-p_dc, rel=1e-12, abs=1e-9)


@pytest.mark.parametrize(("speed", "power"), [(7000, 43.5e3), (7000, 62.25e3), (8000, 81e3)])
def test_steady_state_at_optimum(speed, power):
    """At the optimum currents with the matching duties all derivatives vanish."""
    w = M.omega_r(speed)
    o = optimal_currents(M, speed, power, BUS.v_ref, include_rs=True)
    v_d, v_q = steady_state_voltage(o.i_d, o.i_q, w, M)
    d = (2 * v_d / BUS.v_ref, 2 * v_q / BUS.v_ref)
    p_bus = -electrical_power(o.i_d, o.i_q, w, M) - copper_loss(o.i_d, o.i_q, M)
    assert p_bus == pytest.approx(power, rel=1e-9)
    i_load = p_bus / BUS.v_ref - BUS.v_ref / BUS.R  # what the load takes at steady state
    dx = averaged_derivative((BUS.v_ref, o.i_d, o.i_q), d, w, i_load, M, BUS)
    # Scale: 1e-6 of the natural rates (v_dc/RC ~ 5e4 V/s, |v|/L ~ 1e6 A/s).
    assert abs(dx[0]) < 1e-6 * BUS.v_ref / (BUS.R * BUS.C)
    assert np.all(np.abs(dx[1:]) < 1e-6 * BUS.v_ref / M.L_d)
    # Energy: P_e (< 0) = -(DC-node power + copper loss); torque ties to power.
    p_e = electrical_power(o.i_d, o.i_q, w, M)
    assert -p_e == pytest.approx(v_dc_power(d, o) + copper_loss(o.i_d, o.i_q, M), rel=1e-9)
    assert torque(o.i_d, o.i_q, M) * w / M.pole_pairs == pytest.approx(p_e, rel=1e-12)


def v_dc_power(d, o):
    return BUS.v_ref * averaged_bridge_current(d[0], d[1], o.i_d, o.i_q)


def test_advance_energy_balance_over_a_transient():
    """Integrated: ΔE_C = ∫(-terminal power - v²/R - v i_L) dt to RK4 accuracy."""
    plant = AveragedPlant(M, BUS)
    w = M.omega_r(7000)
    x = np.array([540.0, -50.0, -120.0])
    d = (-0.7, 0.75)
    load = ConstantPowerLoad(40e3)
    dt, n = 25e-6, 200
    e0 = 0.5 * BUS.C * x[0] ** 2
    energy_in = 0.0
    for _ in range(n):
        x_new = plant.advance(x, d, 0.0, w, load.current, dt)

        # trapezoid on the sample grid, accurate to the relative level checked below
        def p_net(s):
            return (
                -terminal_power(s[1], s[2], 0.5 * d[0] * s[0], 0.5 * d[1] * s[0])
                - s[0] ** 2 / BUS.R
                - s[0] * load.current(s[0])
            )

        energy_in += 0.5 * dt * (p_net(x) + p_net(x_new))
        x = x_new
    e1 = 0.5 * BUS.C * x[0] ** 2
    # trapezoid error ~ dt² — 1 % of the ~20 J exchanged is a generous but meaningful bound
    assert e1 - e0 == pytest.approx(energy_in, rel=1e-2)


def test_loads():
    assert ResistiveLoad(10.0).current(540.0) == pytest.approx(54.0)
    assert ConstantCurrentLoad(3.0).current(100.0) == 3.0
    cpl = ConstantPowerLoad(54e3, v_knee=200.0)
    assert cpl.current(540.0) == pytest.approx(100.0)
    # continuous at the knee and finite (→ 0) as v_dc → 0
    assert cpl.current(200.0 - 1e-9) == pytest.approx(cpl.current(200.0), rel=1e-8)
    assert cpl.current(0.0) == 0.0 and np.isfinite(cpl.current(1e-12))
    with pytest.raises(ParameterError):
        ResistiveLoad(0.0)


def test_profiles():
    a, b = ConstantPowerLoad(34e3), ConstantPowerLoad(81e3)
    p = LoadProfile.pulse(a, b, 0.04, 0.08)
    assert [p.at(t) for t in (0.0, 0.039, 0.04, 0.079, 0.08, 1.0)] == [a, a, b, b, a, a]
    assert p.event_times == (0.04, 0.08)
    assert LoadProfile.step(a, b, 0.04).current(0.05, 540.0) == pytest.approx(81e3 / 540)
    with pytest.raises(ParameterError, match="increase"):
        LoadProfile(((0.0, a), (0.05, b), (0.05, a)))
    with pytest.raises(ParameterError, match="first segment"):
        LoadProfile(((0.1, a),))
