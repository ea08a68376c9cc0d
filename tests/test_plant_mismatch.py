"""A plant that is not the model: ``[plant.machine]`` / ``[plant.bus]``.

Every controller is designed from the nominal machine and bus; only the plant changes.
"""

from __future__ import annotations

import pytest

from pmsg_nmpc import compute_metrics, load_scenario, optimal_currents, run_scenario
from pmsg_nmpc.errors import ParameterError
from pmsg_nmpc.scenario import _scenario_from, apply_changes

CASE1 = load_scenario("case1")


def test_changes_are_absolute_or_relative_and_checked():
    m = CASE1.machine
    changed = apply_changes(m, (("L_q", "+20%"), ("r_s", 6e-3), ("lambda_m", "-5 %")), "x")
    assert changed.L_q == pytest.approx(1.2 * m.L_q, rel=1e-15)
    assert changed.r_s == 6e-3 and changed.lambda_m == pytest.approx(0.95 * m.lambda_m)
    assert changed.L_d == m.L_d
    for bad, word in (
        ((("L_x", 1.0),), "unknown key L_x"),
        ((("L_q", "20"),), r"\+20%"),
        ((("L_q", "-100%"),), "L_q"),  # a zero inductance
        ((("C", float("nan")),), "finite"),
    ):
        with pytest.raises(ParameterError, match=word):
            apply_changes(CASE1.bus if bad[0][0] == "C" else m, bad, "[plant]")


def test_the_plant_gets_the_changes_and_the_controllers_do_not():
    sc = CASE1.with_options(plant_machine_changes=(("L_q", "+20%"),))
    assert sc.plant_machine.L_q == pytest.approx(1.2 * sc.machine.L_q)
    assert sc.machine == CASE1.machine  # what the controllers are designed from
    from pmsg_nmpc.system import make_current_loop, make_plant

    assert make_plant(sc).machine == sc.plant_machine
    assert make_current_loop(sc).machine == sc.machine


def test_toml_tables_and_their_errors():
    import tomllib
    from importlib import resources

    text = (resources.files("pmsg_nmpc.scenarios") / "case1.toml").read_text()
    data = tomllib.loads(text + '\n[plant.machine]\nL_q = "+20%"\n[plant.bus]\nC = 0.8e-3\n')
    sc = _scenario_from(data, "x.toml")
    assert sc.plant_bus.C == 0.8e-3 and sc.plant_machine.L_q == pytest.approx(0.306e-3)
    data["plant"]["sensors"] = {}
    with pytest.raises(ParameterError, match=r"\[plant\] holds only"):
        _scenario_from(data, "x.toml")


# ±20 % on each parameter of case 1: the bus stays inside [420, 670] V, settles within
# ±1 % after the step, and the integral state brings v_dc back to 540 V. Tolerance on
# the level ends: 0.01 V (the integral's slow tail; the nominal run ends within 1e-3 V).
# The steady-state current pays for the wrong model: within 1 A of the plant's optimum.
CHANGES = [
    (table, key, change)
    for table, key in [("machine", k) for k in ("L_d", "L_q", "lambda_m", "r_s")] + [("bus", "C")]
    for change in ("-20%", "+20%")
]


@pytest.mark.parametrize("table, key, change", CHANGES)
def test_case1_holds_the_bus_with_a_20_percent_wrong_model(table, key, change):
    field = "plant_machine_changes" if table == "machine" else "plant_bus_changes"
    sc = CASE1.with_options(**{field: ((key, change),)})
    m = compute_metrics(run_scenario(sc), sc.plant_machine, sc.plant_bus)
    assert not m["regulation_lost"]
    assert m["v_dc_min_V"] >= 420.0 and m["v_dc_max_V"] <= 670.0
    assert all(e["settling_time_ms"] is not None for e in m["events"])
    for level in m["levels"]:
        assert abs(level["v_dc_end_V"] - sc.bus.v_ref) < 0.01
        load = sc.load.at(level["t_start_s"])
        power = 540.0 * load.current(540.0) + 540.0**2 / sc.plant_bus.R
        opt = optimal_currents(sc.plant_machine, 7000.0, power, level["v_dc_end_V"], True)
        assert 0.0 - 1e-3 <= level["i_abs_ss_A"] - opt.i_abs < 1.0


# Case 2 at 81 kW sits on the voltage ellipse: a plant needing more voltage than the
# model (λ_m +20 %, L_d −20 %) loses the bus with the paper's controller; the current
# loop's integral action keeps it inside [420, 670] V (docs/robustness.md).
@pytest.mark.parametrize("key, change", [("lambda_m", "+20%"), ("L_d", "-20%")])
def test_case2_needs_the_current_loop_integrator_with_a_wrong_model(key, change):
    from dataclasses import replace

    base = load_scenario("case2").with_options(plant_machine_changes=((key, change),))
    outcomes = {}
    for integral in (False, True):
        sc = base.with_options(current_loop=replace(base.current_loop, integral_action=integral))
        outcomes[integral] = compute_metrics(run_scenario(sc), sc.plant_machine, sc.plant_bus)
    assert outcomes[False]["regulation_lost"]
    held = outcomes[True]
    assert not held["regulation_lost"] and not held["trips"]
    assert held["v_dc_min_V"] >= 420.0 and held["v_dc_max_V"] <= 670.0


def test_the_voltage_margin_keeps_the_plan_inside_the_smaller_ellipse():
    import numpy as np

    from pmsg_nmpc.control.nmpc import Nmpc, NmpcParams

    sc = load_scenario("case2")
    w = sc.machine.omega_r(8000.0)
    i_load = 81e3 / 540.0 - 540.0 / sc.bus.R
    for margin in (0.0, 0.1):
        # a cold start at 81 kW, converged (without the deadline: ≈ 200 µs here)
        nmpc = Nmpc(sc.machine, sc.bus, NmpcParams(voltage_margin=margin, deadline_share=0.0))
        nmpc.step(540.0, i_load, w)
        u, x = nmpc.plan.u, nmpc.plan.x
        m = sc.machine
        v_abs = w * np.hypot(m.L_q * u[:, 1], m.L_d * u[:, 0] + m.lambda_m)
        # SQP tolerance 1e-6 on the scaled rows: 1e-3 V
        assert np.all(v_abs <= (1.0 - margin) * 0.5 * x[:-1, 0] + 1e-3)
        assert v_abs.max() >= (1.0 - margin) * 0.5 * 540.0 - 1.0  # it binds at 81 kW
    with pytest.raises(ParameterError, match="voltage_margin"):
        NmpcParams(voltage_margin=0.5)


def test_an_unmeasured_load_step_costs_at_least_one_outer_period_of_sag():
    # With the load measured, the NMPC acts on a step at the sample it happens. Without a
    # sensor nothing can act before the next outer sample: the 34.7 A step of case 1
    # drains ΔI·T_o/C = 17.4 V in that period alone (the bus current balance, exact up to
    # the bleeder's change), more than the whole measured-load dip (12.4 V).
    measured = load_scenario("case1")
    observed = measured.with_options(load_measured=False)
    dips = {}
    for name, sc in (("measured", measured), ("observed", observed)):
        m = compute_metrics(run_scenario(sc), sc.machine, sc.bus)
        dips[name] = m["events"][0]["v_dc_dev_max_V"]
    step = (62.25e3 - 43.5e3) / 540.0
    bound = step * measured.nmpc.T_s / measured.bus.C
    assert dips["measured"] < bound < dips["observed"]
