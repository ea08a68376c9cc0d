"""Reduced (slow) model: the bus with the currents at their references (eq. vdcsimp).

With the fast currents at steady state the bridge delivers -P_e - copper loss to the DC
node (DESIGN.md, sign resolved), so

    C dv_dc/dt = -v_dc/R - i_L + 3/(2 v_dc) (-r_s (i_d² + i_q²) + ω_r (L_q - L_d) i_q i_d
                                              - ω_r λ_m i_q)

It is the NMPC's prediction model and the plant of the outer-loop tests.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pmsg_nmpc.params import BusParams, MachineParams
from pmsg_nmpc.plant.averaged import rk4
from pmsg_nmpc.plant.loads import LoadProfile
from pmsg_nmpc.plant.machine import copper_loss, electrical_power


def reduced_bus_derivative(v_dc, i_d, i_q, omega_r, i_load, machine: MachineParams, bus: BusParams):
    """dv_dc/dt (V/s) of the reduced model."""
    p_to_bus = -electrical_power(i_d, i_q, omega_r, machine) - copper_loss(i_d, i_q, machine)
    return (p_to_bus / v_dc - v_dc / bus.R - i_load) / bus.C


@dataclass(frozen=True)
class ReducedLoopResult:
    """Trajectory of an outer controller on the reduced model, one row per outer sample.

    t (s), v_dc (V), e_int (V·s), i_d_ref and i_q_ref (A), i_load (A), and the
    controller's stats object of every step.
    """

    t: np.ndarray
    v_dc: np.ndarray
    e_int: np.ndarray
    i_d_ref: np.ndarray
    i_q_ref: np.ndarray
    i_load: np.ndarray
    stats: tuple


def run_reduced_loop(
    controller,
    machine: MachineParams,
    bus: BusParams,
    speed_rpm: float,
    load: LoadProfile,
    duration: float,
    T_s: float = 0.5e-3,
    v_dc0: float | None = None,
    substeps: int = 20,
) -> ReducedLoopResult:
    """Close the loop of an outer controller around the reduced model.

    The controller's ``step(v_dc, e_int, i_L, omega_r) -> (i_d_ref, i_q_ref, stats)`` is
    called every T_s (s); its references are applied at once (the inner loop is taken as
    instantaneous) and held while the bus is integrated with ``substeps`` RK4 steps.
    e_int is integrated by forward Euler, as in the NMPC model.
    """
    omega_r = machine.omega_r(speed_rpm)
    n = int(round(duration / T_s))
    v = bus.v_ref if v_dc0 is None else v_dc0
    e_int = 0.0
    rows = np.zeros((n, 6))
    stats = []
    for k in range(n):
        t = k * T_s
        seg = load.at(t)
        i_load = seg.current(v)
        i_d, i_q, st = controller.step(v, e_int, i_load, omega_r)
        rows[k] = (t, v, e_int, i_d, i_q, i_load)
        stats.append(st)

        def f(x, i_d=i_d, i_q=i_q, seg=seg):
            return reduced_bus_derivative(x, i_d, i_q, omega_r, seg.current(x), machine, bus)

        e_int += T_s * (bus.v_ref - v)
        v = rk4(f, v, T_s, substeps)
    return ReducedLoopResult(*rows.T, stats=tuple(stats))
