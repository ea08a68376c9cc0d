"""The NMPC against the PI baselines on the paper's cases.

Each comparison runs the full closed loop (inner current loop + plant) once per
controller; the module-scoped fixtures run each scenario and model once.
"""

from __future__ import annotations

import csv
import json
import math

import pytest
from typer.testing import CliRunner

from pmsg_nmpc.analysis.compare import parse_controllers, run_comparison, write_outputs
from pmsg_nmpc.cli import app
from pmsg_nmpc.control.baselines import id0_current, id0_deliverable_power
from pmsg_nmpc.control.optimal import optimal_currents
from pmsg_nmpc.params import ParameterError
from pmsg_nmpc.plant.loads import ConstantPowerLoad, LoadProfile
from pmsg_nmpc.sim.scenario import load_scenario

MODELS = ("averaged", "switching")


def rows(comparison) -> dict:
    return {r.controller: r for r in comparison.rows}


@pytest.fixture(scope="module", params=MODELS)
def case1(request):
    return run_comparison(load_scenario("case1").with_options(model=request.param))


@pytest.fixture(scope="module", params=MODELS)
def case2(request):
    return run_comparison(load_scenario("case2").with_options(model=request.param))


def test_case1_nmpc_uses_less_current_than_id0(case1):
    sc = load_scenario("case1")
    r = rows(case1)
    nmpc, id0 = r["nmpc"], r["pi-id0"]
    assert not nmpc.regulation_lost
    # At 43.5 kW both hold the bus in steady state: the ratio of |i| is the analytic
    # one (optimum / i_d = 0), within the switching ripple's share (0.5 %).
    w = sc.machine.omega_r(7000)
    analytic_low = optimal_currents(sc.machine, 7000, 43.5e3, 540.0, include_rs=True).i_abs / abs(
        id0_current(sc.machine, w, 43.5e3)
    )
    assert nmpc.i_abs_ss_A[0] / id0.i_abs_ss_A[0] == pytest.approx(analytic_low, rel=5e-3)
    # At 62.25 kW the i_d = 0 currents need |v| = 1.2 v_dc/2 (docs/comparison.md): the
    # inner loop saturates (|d| reaches 1) and pi-id0 never settles (a limit cycle of
    # ±30 V, the saturation flux-weakening by accident), so it has no steady-state |i|
    # to compare at this level: the 0.806 ratio is a steady state only where the
    # voltage limit is not modelled (tests/test_baselines.py). Over the whole run it
    # still dissipates more than the NMPC.
    assert id0_deliverable_power(sc.machine, 7000, 540.0)[0] < 62.25e3
    assert id0.d_abs_max == pytest.approx(1.0, abs=1e-6)
    assert id0.settling_time_ms[0] is None
    assert nmpc.settling_time_ms[0] is not None
    assert nmpc.copper_loss_J < id0.copper_loss_J


def test_case1_pi_mtpa_reaches_the_nmpc_steady_state(case1):
    sc = load_scenario("case1")
    r = rows(case1)
    for level, power in enumerate((43.5e3, 62.25e3)):
        opt = optimal_currents(sc.machine, 7000, power, sc.bus.v_ref, include_rs=True)
        for name in ("nmpc", "pi-mtpa"):
            assert r[name].i_abs_ss_A[level] == pytest.approx(opt.i_abs, abs=0.5)
        assert abs(r["nmpc"].i_abs_ss_A[level] - r["pi-mtpa"].i_abs_ss_A[level]) < 0.5
    # Transients differ but both recover: each dips and settles to ±1 % within 10 ms
    # (the paper's figure for its NMPC).
    for name in ("nmpc", "pi-mtpa"):
        assert 0.0 < r[name].v_dc_dev_max_V[0] < 0.05 * sc.bus.v_ref
        assert r[name].settling_time_ms[0] is not None
        assert r[name].settling_time_ms[0] < 10.0


def test_case2_only_id0_fails_to_regulate(case2):
    sc = load_scenario("case2")
    r = rows(case2)
    # pi-id0 cannot produce 81 kW within v_dc/2 at 8000 rpm (≈ 42.5 kW at most with
    # i_d = 0): its references saturate the inner loop (|d| = 1) and it stops regulating
    # during the pulse — a limit cycle far outside ±1 % (or out of the bounds: then the
    # run says when). It recovers at 34 kW, which it can deliver.
    assert id0_deliverable_power(sc.machine, 8000, 540.0)[0] < 81e3
    id0 = r["pi-id0"]
    assert id0.d_abs_max == pytest.approx(1.0, abs=1e-6)
    assert id0.settling_time_ms[0] is None
    assert id0.v_dc_dev_max_V[0] > 0.1 * sc.bus.v_ref
    if id0.regulation_lost:
        assert 0.04 <= id0.regulation_lost_at_s < 0.08
    else:
        assert id0.settling_time_ms[1] is not None
    # The NMPC and pi-mtpa flux-weaken (i_d < 0) onto the voltage ellipse and hold it.
    opt = optimal_currents(sc.machine, 8000, 81e3, sc.bus.v_ref, include_rs=True)
    assert opt.binding == "voltage"
    for name in ("nmpc", "pi-mtpa"):
        row = r[name]
        assert not row.regulation_lost
        assert sc.bus.v_min < row.v_dc_min_V and row.v_dc_max_V < sc.bus.v_max
        assert row.i_abs_ss_A[1] == pytest.approx(opt.i_abs, abs=0.5)
        assert row.d_abs_max == pytest.approx(1.0, abs=0.02)  # at the voltage limit


def test_losing_regulation_ends_cleanly_and_the_others_run(tmp_path):
    # 200 kW at 7000 rpm is beyond every controller (≈ 142 kW deliverable): both
    # baselines lose the bus and trip; the gates off, the bus discharges to the run's end;
    # each row says so, and the next controller runs.
    base = load_scenario("case1")
    overload = ConstantPowerLoad(200e3)
    scenario = base.with_options(
        load=LoadProfile.step(base.load.segments[0][1], overload, 0.01), duration=0.03
    )
    comparison = run_comparison(scenario, ("pi-id0", "pi-mtpa"))
    for row in comparison.rows:
        assert row.error is None
        assert row.regulation_lost and row.trips and not row.ended_early
        assert 0.01 <= row.regulation_lost_at_s < 0.03
        assert row.v_dc_min_V < scenario.bus.v_min  # the 200 kW level was never held
        assert row.settling_time_ms[0] is None
    write_outputs(comparison, tmp_path)
    data = json.loads((tmp_path / "comparison.json").read_text())
    assert [c["regulation_lost"] for c in data["controllers"]] == [True, True]


def test_cli_writes_the_comparison_files(tmp_path):
    result = CliRunner().invoke(
        app, ["compare", "case1", "--out", str(tmp_path), "--controllers", "pi-mtpa,pi-id0"]
    )
    # pi-id0 swings 491–672 V on case 1, just past V_dc-max: regulation lost
    assert result.exit_code == 1, result.output
    assert "requirement failed: pi-id0: regulation: lost: v_dc left" in result.output
    assert "requirement failed: pi-mtpa" not in result.output
    report_only = CliRunner().invoke(
        app,
        ["compare", "case1", "--out", str(tmp_path / "r"), "--controllers", "pi-id0"]
        + ["--report-only"],
    )
    assert report_only.exit_code == 0, report_only.output
    for name in ("comparison.csv", "comparison.json", "comparison_v_dc.png"):
        assert (tmp_path / name).stat().st_size > 0
    assert (tmp_path / "comparison_currents.png").stat().st_size > 0
    data = json.loads((tmp_path / "comparison.json").read_text())
    keys = {
        "controller", "i_abs_ss_A", "i_rms_A", "copper_loss_J", "v_dc_min_V", "v_dc_max_V",
        "settling_time_ms", "d_abs_max", "regulation_lost",
    }  # fmt: skip
    assert [c["controller"] for c in data["controllers"]] == ["pi-mtpa", "pi-id0"]
    for c in data["controllers"]:
        assert keys <= set(c)
        assert len(c["i_abs_ss_A"]) == len(data["level_power_kW"]) == 2
        assert len(c["settling_time_ms"]) == len(data["event_times_s"]) == 1
    with (tmp_path / "comparison.csv").open() as fh:
        table = list(csv.DictReader(fh))
    assert [row["controller"] for row in table] == ["pi-mtpa", "pi-id0"]
    # i_rms_A is the phase-current RMS: |i| / √2 in a steady state
    mtpa = data["controllers"][0]
    assert mtpa["i_rms_A"] < max(mtpa["i_abs_ss_A"]) / math.sqrt(2.0)
    assert "pi-mtpa" in result.output


def test_cli_rejects_unknown_controllers_and_models(tmp_path):
    runner = CliRunner()
    bad = runner.invoke(app, ["compare", "case1", "--out", str(tmp_path), "--controllers", "pid"])
    assert bad.exit_code == 2
    assert "pid" in bad.output
    bad = runner.invoke(app, ["compare", "case1", "--out", str(tmp_path), "--model", "spice"])
    assert bad.exit_code == 2
    assert not (tmp_path / "comparison.csv").exists()
    with pytest.raises(ParameterError, match="twice"):
        parse_controllers("nmpc,nmpc")
