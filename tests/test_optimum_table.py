"""The real-time static optimum (tables + Newton) against the global search.

The reference is :func:`optimal_currents` / :func:`deliverable_optimum`, a grid search
refined to machine precision. The requirement is 0.5 A over the feasible envelope. Away
from the point where the ellipse starts to bind both agree to ≈ 1e-6 A; next to it the
reference can pick an edge candidate a little away from the true optimum (there the
minimum is flat: 0.01 A of position for 4e-7 A of |i|, seen), so the tests also ask the
table's point to be feasible, to deliver the power and to need no more current than the
reference's (1e-6 A: both are solved to about that).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from pmsg_nmpc.control.baselines import ExactMtpaAllocation, MtpaAllocation
from pmsg_nmpc.control.optimal import deliverable_optimum, max_deliverable_power
from pmsg_nmpc.control.optimum_table import optimum_table
from pmsg_nmpc.params import BusParams, MachineParams, bmw_i3

MACHINE = bmw_i3()
BUS = BusParams()
TOL_A = 0.5  # the requirement (module docstring)
TOL_I = 1e-6  # A: the table's |i| may not exceed the reference's by more


def random_points(machine: MachineParams, n: int, seed: int):
    """(speed (rpm), v_dc (V), power (W), p_max (W)) over the envelope: speed 500 rpm to
    n_max, v_dc within the bus bounds, power up to 5 % beyond the deliverable maximum (so
    that the saturation is sampled too)."""
    rng = np.random.default_rng(seed)
    points = []
    while len(points) < n:
        speed = float(rng.uniform(500.0, machine.n_max_rpm))
        v_dc = float(rng.uniform(BUS.v_min, BUS.v_max))
        p_max = max_deliverable_power(machine, speed, v_dc, include_rs=True)
        if p_max <= 0.0:
            continue
        points.append((speed, v_dc, float(rng.uniform(1e-3, 1.05)) * p_max, p_max))
    return points


@pytest.mark.parametrize(
    "machine",
    [
        MACHINE,
        # a machine whose ellipse centre is inside the current circle (λ_m / L_d < I_peak:
        # flux weakening to any speed), another arc end
        MachineParams(0.3e-3, 0.6e-3, 0.05, 10e-3, 8, 300.0, 12000.0, 200.0, 100e3),
    ],
    ids=["bmw-i3", "small-flux"],
)
def test_table_matches_the_global_search_over_the_envelope(machine):
    table = optimum_table(machine)
    kinds = set()
    worst = 0.0
    for speed, v_dc, power, p_max in random_points(machine, 120, seed=3):
        exact = deliverable_optimum(machine, speed, power, v_dc, include_rs=True)
        fast = table.solve(power, v_dc, machine.omega_r(speed), machine.r_s)
        assert exact is not None and fast is not None
        point, delivered = exact
        error = math.hypot(point.i_d - fast.i_d, point.i_q - fast.i_q)
        assert error < TOL_A, (speed, v_dc, power / p_max, point, fast)
        worst = max(worst, error)
        w = machine.omega_r(speed)
        i2 = fast.i_d**2 + fast.i_q**2
        if not fast.limited:  # (limited: the reference backs off below the maximum)
            assert math.sqrt(i2) <= point.i_abs + TOL_I
        assert i2 <= machine.i_peak**2 * (1 + 1e-9)
        flux2 = (machine.L_d * fast.i_d + machine.lambda_m) ** 2 + (machine.L_q * fast.i_q) ** 2
        assert flux2 <= (0.5 * v_dc / w) ** 2 * (1 + 1e-9)
        p_e = 1.5 * w * (machine.lambda_m + (machine.L_d - machine.L_q) * fast.i_d) * fast.i_q
        # the power to the last Newton step (1e-6 A): ≈ 1e-9 relative, 1e-7 near the top
        assert -p_e - 1.5 * machine.r_s * i2 == pytest.approx(fast.power, rel=1e-7)
        # beyond the maximum both deliver it (the reference backs off by ≤ 1e-5 relative)
        assert fast.power == pytest.approx(delivered, rel=1e-5)
        assert fast.limited == (power > p_max * (1 + 1e-9))
        kinds.add((fast.limited, fast.voltage_bound))
    assert kinds == {(False, False), (False, True), (True, False), (True, True)}, kinds
    assert worst < 0.05  # measured 0.011 A (bmw-i3), at the edge candidate above


def test_nothing_deliverable_when_the_back_emf_is_beyond_reach():
    # v_dc/2 below the back-emf minus what the whole current circle can weaken it by
    omega_r = MACHINE.omega_r(MACHINE.n_max_rpm)
    v_dc = 2.0 * omega_r * (MACHINE.lambda_m - MACHINE.L_d * MACHINE.i_peak) * 0.99
    assert optimum_table(MACHINE).solve(10e3, v_dc, omega_r, MACHINE.r_s) is None
    out = MtpaAllocation(MACHINE).currents(10e3, v_dc, omega_r)
    assert (out.i_d, out.i_q, out.power, out.limited) == (0.0, 0.0, 0.0, True)


def test_real_time_and_exact_allocations_agree():
    fast, exact = MtpaAllocation(MACHINE), ExactMtpaAllocation(MACHINE)
    for speed, v_dc, power, _ in random_points(MACHINE, 10, seed=11):
        omega_r = MACHINE.omega_r(speed)
        a, b = fast.currents(power, v_dc, omega_r), exact.currents(power, v_dc, omega_r)
        assert math.hypot(a.i_d - b.i_d, a.i_q - b.i_q) < TOL_A
        assert a.limited == b.limited
        assert a.solves == 0 and b.solves == 1
