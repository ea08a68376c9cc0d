"""Static optimum against an independent brute-force search along the power curve.

The brute force parametrises the power curve by the current angle φ (i = r e^{jφ}): for
each φ the power balance is a quadratic in r, solved in closed form; |i| is then minimised
over a dense φ grid (10⁶ points, Δφ ≈ 6e-6 rad, i.e. ≈ 2.5e-3 A of arc at 400 A), subject
to both limits. The solver under test parametrises by i_d instead, so the two share no code.
Tolerance 0.05 A (the target), far above the brute-force resolution.
"""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from pmsg_nmpc.cli import app
from pmsg_nmpc.control.optimal import (
    InfeasibleOperatingPoint,
    max_deliverable_power,
    optimal_currents,
)
from pmsg_nmpc.params import bmw_i3
from pmsg_nmpc.plant.machine import copper_loss, electrical_power

M = bmw_i3()
PHI = np.linspace(-np.pi, np.pi, 1_000_001)


def brute_force(speed_rpm, power, v_dc, include_rs):
    """Minimum-|i| feasible point of the power curve, or None."""
    w = M.omega_r(speed_rpm)
    c, s = np.cos(PHI), np.sin(PHI)
    r_s = M.r_s if include_rs else 0.0
    # 1.5 ω (λ r s + (Ld-Lq) r² c s) + 1.5 r_s r² + P = 0  →  a r² + b r + P = 0
    a = 1.5 * (w * (M.L_d - M.L_q) * c * s + r_s)
    b = 1.5 * w * M.lambda_m * s
    best = None
    with np.errstate(invalid="ignore", divide="ignore"):
        q = -0.5 * (b + np.copysign(np.sqrt(b**2 - 4 * a * power), b))
        for r in (q / a, power / q):  # the cancellation-free pair of roots
            ok = np.isfinite(r) & (r > 0) & (r <= M.i_peak)
            i_d, i_q = r * c, r * s
            v2 = (w * M.L_q * i_q) ** 2 + (w * (M.L_d * i_d + M.lambda_m)) ** 2
            ok &= v2 <= (v_dc / 2) ** 2
            if ok.any():
                k = np.flatnonzero(ok)[np.argmin(r[ok])]
                if best is None or r[k] < np.hypot(*best):
                    best = (i_d[k], i_q[k])
    return best


POINTS = [
    (n, p)
    for n in (1000, 2500, 4000, 5500, 7000, 8000, 9500, 11400)
    for p in (5e3, 20e3, 43.5e3, 62.25e3, 81e3, 125e3)
]


@pytest.mark.parametrize("include_rs", [False, True])
def test_agrees_with_brute_force(include_rs):
    bindings = set()
    feasible = infeasible = 0
    for speed, power in POINTS:
        ref = brute_force(speed, power, 540.0, include_rs)
        if ref is None:
            with pytest.raises(InfeasibleOperatingPoint):
                optimal_currents(M, speed, power, 540.0, include_rs)
            infeasible += 1
            continue
        o = optimal_currents(M, speed, power, 540.0, include_rs)
        assert abs(o.i_d - ref[0]) < 0.05 and abs(o.i_q - ref[1]) < 0.05, (speed, power)
        # and the answer satisfies its own constraints
        w = M.omega_r(speed)
        p_bus = -electrical_power(o.i_d, o.i_q, w, M)
        if include_rs:
            p_bus -= copper_loss(o.i_d, o.i_q, M)
        assert p_bus == pytest.approx(power, rel=1e-8)
        assert o.i_abs <= M.i_peak + 1e-9 and o.v_abs <= 270.0 + 1e-6
        bindings.add(o.binding)
        feasible += 1
    assert feasible >= 20 and infeasible >= 3
    assert bindings == {"none", "voltage"}


@pytest.mark.parametrize("speed", [1000, 3000, 5000])
def test_current_limited_points(speed):
    """At the largest power of a low speed the optimum sits on the current circle.

    With the exact power equality the current limit binds only there (below it the
    minimum-|i| point lies inside the circle; above it no point is feasible). The
    reference is the maximum of the power on the circle by a dense angle search.
    """
    w = M.omega_r(speed)
    i_d, i_q = M.i_peak * np.cos(PHI), M.i_peak * np.sin(PHI)
    p = -electrical_power(i_d, i_q, w, M)
    k = np.argmax(p)
    p_max = max_deliverable_power(M, speed, 540.0)
    assert p_max == pytest.approx(p[k], rel=1e-9)
    o = optimal_currents(M, speed, p_max * (1 - 1e-9), 540.0)
    assert o.binding == "current"
    assert abs(o.i_d - i_d[k]) < 0.05 and abs(o.i_q - i_q[k]) < 0.05
    with pytest.raises(InfeasibleOperatingPoint) as err:
        optimal_currents(M, speed, p_max * 1.001, 540.0)
    assert f"{p_max / 1e3:.2f} kW" in str(err.value)


def test_paper_case_values():
    """Section V: 43.5 kW → (-62, -135.3) A and 62.25 kW → (-93.5, -174.9) A at 7000 rpm.

    The paper prints one decimal; 0.1 A is its rounding (our -93.59 A rounds to -93.6).
    """
    a = optimal_currents(M, 7000, 43.5e3, 540.0)
    b = optimal_currents(M, 7000, 62.25e3, 540.0)
    assert (a.i_d, a.i_q) == pytest.approx((-62.0, -135.3), abs=0.1)
    assert (b.i_d, b.i_q) == pytest.approx((-93.5, -174.9), abs=0.1)
    assert a.binding == b.binding == "none"
    assert optimal_currents(M, 8000, 81e3, 540.0).binding == "voltage"


def test_cli_json_and_infeasible():
    res = CliRunner().invoke(app, ["optimal", "--speed-rpm", "8000", "--power-kw", "81", "--json"])
    assert res.exit_code == 0
    out = json.loads(res.stdout)
    assert out["binding"] == "voltage" and out["i_abs_A"] == pytest.approx(
        np.hypot(out["i_d_A"], out["i_q_A"])
    )
    res = CliRunner().invoke(app, ["optimal", "--speed-rpm", "1000", "--power-kw", "125"])
    assert res.exit_code == 2
    assert len(res.stderr.strip().splitlines()) == 1 and "largest deliverable" in res.stderr


def test_cli_map(tmp_path):
    res = CliRunner().invoke(
        app,
        ["map", "--points", "4", "--speed-rpm-range", "1000", "11400", "--out", str(tmp_path)],
    )
    assert res.exit_code == 0, res.output
    rows = (tmp_path / "map.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 16 and rows[0].startswith("speed_rpm,power_kw,i_d_A")
    assert "infeasible" in (tmp_path / "map.csv").read_text()
    assert (tmp_path / "map.png").stat().st_size > 10_000
