"""IPMSM in the rotor frame, motor (consumer) sign convention: generating means i_q < 0.

Pure functions of scalars or arrays. ω_r is the electrical speed (rad/s).
"""

from __future__ import annotations

import numpy as np

from pmsg_nmpc.params import MachineParams


def current_derivative(i_d, i_q, v_d, v_q, omega_r, m: MachineParams):
    """d/dt (i_d, i_q) (A/s), eq. (2) of the paper.

    L_d di_d/dt = -r_s i_d + ω_r L_q i_q + v_d
    L_q di_q/dt = -r_s i_q - ω_r L_d i_d - ω_r λ_m + v_q
    """
    di_d = (-m.r_s * i_d + omega_r * m.L_q * i_q + v_d) / m.L_d
    di_q = (-m.r_s * i_q - omega_r * m.L_d * i_d - omega_r * m.lambda_m + v_q) / m.L_q
    return di_d, di_q


def steady_state_voltage(i_d, i_q, omega_r, m: MachineParams):
    """Stator voltage (V) that holds (i_d, i_q) constant: eq. (2) with zero derivatives.

    (The paper's eq. (inputsimp) prints the opposite sign; this is the one consistent
    with eq. (2).)
    """
    v_d = m.r_s * i_d - omega_r * m.L_q * i_q
    v_q = m.r_s * i_q + omega_r * m.L_d * i_d + omega_r * m.lambda_m
    return v_d, v_q


def steady_state_duty(i_d, i_q, omega_r, v_dc, m: MachineParams):
    """Duty (d_d, d_q) that holds (i_d, i_q) (A) at ω_r (rad/s) on a bus at v_dc (V).

    Sine PWM: v_dq = d_dq v_dc / 2.
    """
    v_d, v_q = steady_state_voltage(i_d, i_q, omega_r, m)
    return 2.0 * v_d / v_dc, 2.0 * v_q / v_dc


def voltage_magnitude(i_d, i_q, omega_r, m: MachineParams):
    """Steady-state stator-voltage magnitude |v_dq| (V) with r_s neglected.

    The left side of the paper's voltage ellipse, ω_r √((L_q i_q)² + (L_d i_d + λ_m)²).
    """
    return omega_r * np.hypot(m.L_q * i_q, m.L_d * i_d + m.lambda_m)


def electrical_power(i_d, i_q, omega_r, m: MachineParams):
    """Air-gap power P_e = (3/2) ω_r (λ_m i_q + (L_d - L_q) i_d i_q) (W); < 0 generating."""
    return 1.5 * omega_r * (m.lambda_m * i_q + (m.L_d - m.L_q) * i_d * i_q)


def torque(i_d, i_q, m: MachineParams):
    """Electromagnetic torque T_e = (3/2) p (λ_m i_q + (L_d - L_q) i_d i_q) (N·m)."""
    return 1.5 * m.pole_pairs * (m.lambda_m * i_q + (m.L_d - m.L_q) * i_d * i_q)


def copper_loss(i_d, i_q, m: MachineParams):
    """Stator copper loss (3/2) r_s (i_d² + i_q²) (W), amplitude-invariant dq."""
    return 1.5 * m.r_s * (i_d**2 + i_q**2)


def terminal_power(i_d, i_q, v_d, v_q):
    """Power drawn by the machine terminals from the bridge, (3/2)(v_d i_d + v_q i_q) (W).

    Positive when motoring; when generating it is negative and the bridge delivers
    -terminal_power to the DC node.
    """
    return 1.5 * (v_d * i_d + v_q * i_q)
