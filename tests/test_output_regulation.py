"""Regulator (Francis) equations: residuals, the paper's per-axis forms, unsolvable cases."""

import numpy as np
import pytest

from pmsg_nmpc.control.current_loop.output_regulation import (
    RegulatorEquationsError,
    regulator_residual,
    solve_regulator_equations,
)
from pmsg_nmpc.params import bmw_i3


@pytest.mark.parametrize("axis", ["d", "q"])
def test_paper_continuous_axis_equations_hold_and_give_zero_error(axis):
    # Paper: x' = -r_s/L x + u/L, constant reference (S = 0), e = -x + x*.
    m = bmw_i3()
    L = m.L_d if axis == "d" else m.L_q
    A, B = np.array([[-m.r_s / L]]), np.array([[1.0 / L]])
    C, Q, S = np.array([[-1.0]]), np.array([[1.0]]), np.array([[0.0]])
    K = np.array([[-2000.0 * L]])  # any stabilising gain: pole at -2000 rad/s - r_s/L
    sol = solve_regulator_equations(A, B, C, Q, S, K)
    assert regulator_residual(A, B, C, Q, S, K, sol.Pi, sol.T) <= 1e-9
    assert sol.unique
    # The closed loop x' = (A + B K) x + B T x* must settle at x = x* (zero error).
    x_ss = -np.linalg.solve(A + B @ K, B @ sol.T)
    assert x_ss[0, 0] == pytest.approx(1.0, abs=1e-12)
    # Steady input holds the current against the resistance: u = r_s i*.
    assert sol.U[0, 0] == pytest.approx(m.r_s, rel=1e-12)


def test_general_mimo_with_oscillating_exosystem():
    # 4 states, 2 inputs, a sinusoidal exosystem (rotation) and a disturbance input P.
    rng = np.random.default_rng(7)
    A = rng.normal(size=(4, 4))
    B = rng.normal(size=(4, 2))
    C = rng.normal(size=(2, 4))
    w = 0.3
    S = np.array([[np.cos(w), -np.sin(w)], [np.sin(w), np.cos(w)]])
    Q = rng.normal(size=(2, 2))
    P = rng.normal(size=(4, 2))
    K = rng.normal(size=(2, 4))
    sol = solve_regulator_equations(A, B, C, Q, S, K, P=P)
    assert sol.residual <= 1e-9
    assert regulator_residual(A, B, C, Q, S, K, sol.Pi, sol.T, P) <= 1e-9


def test_no_dc_gain_is_refused():
    # u does not reach the state (B = 0): no input can hold x = x*.
    with pytest.raises(RegulatorEquationsError, match="no solution"):
        solve_regulator_equations([[-1.0]], [[0.0]], [[-1.0]], [[1.0]], [[0.0]], [[0.0]])


def test_transmission_zero_at_exosystem_eigenvalue_is_refused():
    # Discrete plant with a differentiator-like zero at z = 1 cannot hold a constant.
    A = np.array([[0.5, 0.0], [1.0, 0.0]])
    B = np.array([[1.0], [0.0]])
    C = np.array([[1.0, -1.0]])  # output x1(k) - x1(k-1): zero at z = 1
    with pytest.raises(RegulatorEquationsError):
        solve_regulator_equations(A, B, C, [[-1.0]], [[1.0]], [[0.0, 0.0]])


def test_shape_mismatch_is_a_clear_error():
    with pytest.raises(RegulatorEquationsError, match="K has shape"):
        solve_regulator_equations([[1.0]], [[1.0]], [[-1.0]], [[1.0]], [[1.0]], [[1.0, 2.0]])
