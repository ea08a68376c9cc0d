"""The saturated plant's own static optimum (its capability) and its magnets' temperature.

``plant.saturation.max_deliverable_power_saturated`` is what the robustness Monte Carlo
judges a drawn saturated plant's capability by (benchmarks/adaptive_monte_carlo.py).
Checked two ways: in the linear limit of the saturation model (no saturation terms,
a_d0 = 1/L_d, a_q0 = 1/L_q, ψ_f = λ_m) against ``max_deliverable_power`` of the linear
machine, an independent method (a current-plane grid polished by SLSQP), to 1e-9
relative (measured ≤ 2e-12: both reach the same corner of the two limits); and on the
shipped BMW i3 fit against random feasible currents, each with its flux solved by
``plant.saturation.fluxes`` (scalar Newton): none may deliver more than the optimum
found (1e-9 relative: rounding).
"""

from __future__ import annotations

import math
from importlib.resources import files

import numpy as np
import pytest

from pmsg_nmpc.control.optimal import max_deliverable_power
from pmsg_nmpc.params import MachineParams, ParameterError, bmw_i3
from pmsg_nmpc.plant.saturation import SaturationParams, fluxes, max_deliverable_power_saturated
from pmsg_nmpc.sim.build import make_plant
from pmsg_nmpc.sim.scenario import load_scenario

I3 = bmw_i3()


def linear(m: MachineParams) -> SaturationParams:
    return SaturationParams(
        psi_f=m.lambda_m, a_d0=1.0 / m.L_d, a_dd=0.0, a_q0=1.0 / m.L_q, a_qq=0.0, a_dq=0.0
    )


@pytest.mark.parametrize(
    "machine",
    [I3, MachineParams(0.3e-3, 0.6e-3, 0.05, 10e-3, 8, 300.0, 12000.0, 200.0, 100e3)],
    ids=["bmw-i3", "small-flux"],
)
def test_linear_limit_is_the_linear_machines_capability(machine):
    rng = np.random.default_rng(5)
    for _ in range(8):
        speed = float(rng.uniform(1000.0, machine.n_max_rpm))
        v_dc = float(rng.uniform(420.0, 670.0))
        found, _, _ = max_deliverable_power_saturated(
            linear(machine), machine.r_s, machine.i_peak, machine.omega_r(speed), v_dc
        )
        reference = max_deliverable_power(machine, speed, v_dc, include_rs=True)
        assert found == pytest.approx(reference, rel=1e-9), (speed, v_dc)


@pytest.mark.parametrize(("speed", "v_dc"), [(8000.0, 540.0), (8000.0, 480.0), (3000.0, 540.0)])
def test_no_feasible_current_delivers_more_on_the_saturated_machine(speed, v_dc):
    p, w = SaturationParams(), I3.omega_r(speed)
    best, i_d, i_q = max_deliverable_power_saturated(p, I3.r_s, I3.i_peak, w, v_dc)
    psi = fluxes(i_d, i_q, p)
    assert math.hypot(i_d, i_q) <= I3.i_peak * (1 + 1e-9)
    assert w * math.hypot(*psi) <= 0.5 * v_dc * (1 + 1e-9)
    power = -1.5 * w * (psi[0] * i_q - psi[1] * i_d) - 1.5 * I3.r_s * (i_d**2 + i_q**2)
    assert power == pytest.approx(best, rel=1e-9)
    rng = np.random.default_rng(11)
    worst = -math.inf
    for _ in range(1500):
        # generating currents in the circle, denser near its edge where the optimum is
        r = I3.i_peak * math.sqrt(rng.uniform(0.5, 1.0))
        a = rng.uniform(-math.pi, 0.0)
        c_d, c_q = r * math.cos(a), r * math.sin(a)
        f = fluxes(c_d, c_q, p)
        if w * math.hypot(*f) > 0.5 * v_dc:
            continue
        worst = max(worst, -1.5 * w * (f[0] * c_q - f[1] * c_d) - 1.5 * I3.r_s * (c_d**2 + c_q**2))
    assert worst <= best * (1 + 1e-9)
    assert worst >= 0.97 * best  # the samples did reach the neighbourhood of the optimum


def test_the_saturated_plant_takes_its_magnets_temperature(tmp_path):
    text = (files("pmsg_nmpc.sim") / "scenarios" / "case2.toml").read_text()
    f = tmp_path / "hot.toml"
    f.write_text(
        text + "\n[plant.saturation]\n[plant.temperature]\nmagnet_C = 120.0\nwinding_C = 70.0\n"
    )
    sc = load_scenario(f)
    assert sc.plant_saturation == SaturationParams()  # as written: the 20 °C data
    hot = sc.plant_magnetics
    assert hot is not None
    # -0.12 %/K over 100 K (plant.temperature's default α_Br)
    assert hot.psi_f == pytest.approx(0.0385 * (1 - 0.0012 * 100.0), rel=1e-12)
    assert sc.plant_machine.r_s == pytest.approx(5.3e-3 * (1 + 0.00393 * 50.0), rel=1e-12)
    plant = make_plant(sc)
    assert plant.saturation == hot and plant.machine.r_s == sc.plant_machine.r_s
    switching = make_plant(sc.with_options(model="switching"))
    assert switching.saturation == hot
    profile = "magnet_C = [[0, 20], [1, 80]]\n"
    f.write_text(text + "\n[plant.saturation]\n[plant.temperature]\n" + profile)
    with pytest.raises(ParameterError, match="profile"):
        load_scenario(f)
