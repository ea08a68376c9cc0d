"""The optimum table's Newton build against the full bisection build it replaced.

``OptimumTable`` solves its arc table (θ over ψ and t) by vectorised Newton from a
quadratic model of the torque (``_arc_table``); the build it replaced bisected every
entry sixty times (``_arc_table_bisection``, kept as the reference). The table is only
the starting point of ``solve``'s Newton steps, so what must hold is that the two tables
are the same to rounding and that ``solve`` gives the same optimum from either.

Tolerances, and why:
- entries with t > 0 (simple roots): 1e-8 rad. Both methods converge to the root to
  rounding (measured ≤ 7.3e-10 rad, on the last ψ row, where the arc is shortest and
  θ is least determined; 99 % of the entries within 1e-14 rad);
- the t = 0 column is the arc's end, where T is at its maximum (a double root): Newton
  takes the end itself, the bisection resolves it only to ≈ √ε (1e-8 relative) as T is
  flat there: 1e-7 rad (measured ≤ 2.8e-8);
- ``solve``: 1e-9 A (the precision ``solve`` claims from any start) and the same flags;
  its Newton stops at a 1e-6 A step and converges quadratically, so two starts this
  close end within rounding of each other (measured ≤ 3.2e-13 A, 290 or more of the 300
  points bit for bit).
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from pmsg_nmpc.control import optimum_table as ot
from pmsg_nmpc.params import MachineParams, bmw_i3

I3 = bmw_i3()
MACHINES = {
    "bmw-i3": I3,
    "small-flux": MachineParams(0.3e-3, 0.6e-3, 0.05, 10e-3, 8, 300.0, 12000.0, 200.0, 100e3),
    "lambda-20": replace(I3, lambda_m=0.8 * I3.lambda_m),
    "lq+20-lambda+20": replace(I3, L_q=1.2 * I3.L_q, lambda_m=1.2 * I3.lambda_m),
    "ld+20-lq-20": replace(I3, L_d=1.2 * I3.L_d, L_q=0.8 * I3.L_q),
}


def bisection_table(machine: MachineParams) -> tuple[ot.OptimumTable, np.ndarray]:
    """The table with its arc table from the full bisection build (the reference)."""
    table = ot.OptimumTable(machine)
    psi = np.linspace(table._psi_lo, table._psi_hi, ot._N_PSI)
    theta_a = ot._arc_start(machine, psi)
    theta_end = np.array([table.arc_end(float(p)) for p in psi])  # the scalar arc end
    reference = ot._arc_table_bisection(machine, psi, theta_a, theta_end)
    slow = ot.OptimumTable(machine)
    slow._theta = reference.tolist()
    return slow, reference


@pytest.mark.parametrize("name", MACHINES)
def test_newton_table_is_the_bisection_table(name):
    machine = MACHINES[name]
    fast = np.array(ot.OptimumTable(machine)._theta)
    _, reference = bisection_table(machine)
    error = np.abs(fast - reference)
    assert error[:, 1:].max() <= 1e-8, np.unravel_index(np.argmax(error[:, 1:]), error[:, 1:].shape)
    assert error[:, 0].max() <= 1e-7
    assert np.percentile(error, 99) <= 1e-12


@pytest.mark.parametrize("name", ["bmw-i3", "small-flux", "lambda-20"])
def test_solve_is_the_same_from_either_table(name):
    machine = MACHINES[name]
    fast = ot.OptimumTable(machine)
    slow, _ = bisection_table(machine)
    rng = np.random.default_rng(7)
    kinds = set()
    for _ in range(300):
        speed = float(rng.uniform(500.0, machine.n_max_rpm))
        v_dc = float(rng.uniform(420.0, 670.0))
        w = machine.omega_r(speed)
        top = fast.solve(1e9, v_dc, w, machine.r_s)  # the deliverable maximum
        if top is None:
            continue
        power = float(rng.uniform(1e-3, 1.05)) * top.power
        a = fast.solve(power, v_dc, w, machine.r_s)
        b = slow.solve(power, v_dc, w, machine.r_s)
        assert a is not None and b is not None
        assert math.hypot(a.i_d - b.i_d, a.i_q - b.i_q) <= 1e-9, (speed, v_dc, power)
        assert (a.limited, a.voltage_bound) == (b.limited, b.voltage_bound)
        assert a.power == pytest.approx(b.power, rel=1e-12)
        kinds.add((a.limited, a.voltage_bound))
    assert (False, True) in kinds and (True, True) in kinds  # the arc and beyond it


def test_vectorised_arc_end_is_the_scalar_one():
    for machine in MACHINES.values():
        table = ot.OptimumTable(machine)
        psi = np.linspace(table._psi_lo, table._psi_hi, ot._N_PSI)
        scalar = np.array([table.arc_end(float(p)) for p in psi])
        assert np.abs(ot._arc_end(machine, psi) - scalar).max() <= 1e-14
