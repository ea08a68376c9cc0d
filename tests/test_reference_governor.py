"""The current loop's reference governor beyond the voltage limit (``GOVERN_BEYOND``):
where it acts, what it leaves alone, and its two laws (Python and C) agreeing."""

from __future__ import annotations

import math

import numpy as np
import pytest

import pmsg_nmpc.control.current_loop.controller as controller
import pmsg_nmpc.native.kernels as kernels
from pmsg_nmpc.control.current_loop import CurrentController, CurrentLoopParams
from pmsg_nmpc.params import bmw_i3
from pmsg_nmpc.sim.build import design_current_loop, run_scenario
from pmsg_nmpc.sim.scenario import load_scenario

pytestmark = pytest.mark.skipif(kernels.library() is None, reason="no C compiler")

# The compiled law and its Python reference do the same operations in the same order:
# they agree to rounding, 1e-9 relative of max(|x|, 1) per column (as tests/test_kernels.py).
RTOL = 1e-9


def _run(monkeypatch, scenario, controller_name: str, compiled: bool):
    monkeypatch.setenv("PMSG_NMPC_COMPILED", "1" if compiled else "0")
    return run_scenario(scenario, controller_name)


def _max_relative_difference(a, b) -> float:
    assert a.data.shape == b.data.shape
    scale = np.maximum(np.abs(b.data), 1.0)
    both_nan = np.isnan(a.data) & np.isnan(b.data)
    return float(np.nanmax(np.where(both_nan, 0.0, np.abs(a.data - b.data) / scale)))


@pytest.mark.parametrize("name", ["case1", "case2"])
@pytest.mark.parametrize("controller_name", ["nmpc", "nmpc-tuned", "pi-mtpa"])
def test_the_paper_cases_do_not_move(monkeypatch, name, controller_name):
    # The shipped (compiled) law against the Python law without the governor's action
    # beyond the voltage limit: the paper's cases never ask 1.2 of the circle (case 2's
    # references reach 1.03 of it while the bus dips), so they are the same runs.
    sc = load_scenario(name)
    shipped = _run(monkeypatch, sc, controller_name, compiled=True)
    monkeypatch.setattr(controller, "GOVERN_BEYOND", math.inf)
    without = _run(monkeypatch, sc, controller_name, compiled=False)
    assert _max_relative_difference(shipped, without) <= RTOL
    assert shipped.trips == without.trips == ()


def test_pi_id0_at_81_kw_is_held_and_both_laws_agree(monkeypatch):
    # Where the governor acts (pi-id0 asks 1.5 of the circle at the 81 kW step): the
    # compiled law is its Python reference; without the action the saturated loop drives
    # |i| past 1.25 I_peak and the protection trips (522.8 A at 40.45 ms measured).
    sc = load_scenario("case2").with_options(duration=0.06)
    fast = _run(monkeypatch, sc, "pi-id0", compiled=True)
    reference = _run(monkeypatch, sc, "pi-id0", compiled=False)
    assert _max_relative_difference(fast, reference) <= RTOL
    assert fast.trips == reference.trips == ()
    i_peak = sc.machine.i_peak
    assert np.hypot(fast["i_d"], fast["i_q"]).max() <= 1.05 * i_peak
    monkeypatch.setattr(controller, "GOVERN_BEYOND", math.inf)
    without = _run(monkeypatch, sc, "pi-id0", compiled=False)
    assert [t.cause for t in without.trips] == ["overcurrent"]
    assert np.hypot(without["i_d"], without["i_q"]).max() > 1.25 * i_peak


def _holding_voltage(machine, omega, i_d, i_q) -> float:
    """|v| (V) that holds (i_d, i_q) constant: the machine's steady state (the exact
    discrete model holds a constant current with the continuous steady-state voltage)."""
    m = machine
    v_d = m.r_s * i_d - omega * m.L_q * i_q
    v_q = m.r_s * i_q + omega * (m.L_d * i_d + m.lambda_m)
    return math.hypot(v_d, v_q)


def test_a_reference_far_beyond_the_voltage_limit_is_lowered_to_1_2_of_the_circle():
    machine = bmw_i3()
    ctrl = CurrentController(design_current_loop(machine, CurrentLoopParams()))
    omega = machine.omega_r(8000.0)
    _, _, _, D_u, D_x, v_0, _ = ctrl._model(omega)
    half_vdc = 270.0
    circle = ctrl._d_max * half_vdc
    x_f, delta = (0.0, -117.5), (0.0, 0.0)  # far below the current limit
    # i_d = 0 at 81 kW: 1.5 of the circle; lowered to 1.2 of it, i_d kept
    ref = ctrl._governed((0.0, -281.2), x_f, delta, half_vdc, D_u, D_x, v_0)
    assert _holding_voltage(machine, omega, 0.0, -281.2) > 1.45 * circle
    assert ref[0] == 0.0 and -281.2 < ref[1] < -117.5
    assert _holding_voltage(machine, omega, *ref) == pytest.approx(1.2 * circle, rel=1e-9)
    # 1.1 of the circle, still below the current limit: left as it is
    i_q = -(math.sqrt((1.1 * circle) ** 2 - (omega * machine.lambda_m) ** 2)) / (
        omega * machine.L_q
    )
    assert ctrl._governed((0.0, i_q), x_f, delta, half_vdc, D_u, D_x, v_0) == (0.0, i_q)
