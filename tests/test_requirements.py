"""Requirements and the verdict: each check against a run whose numbers are known."""

from __future__ import annotations

import pytest

from pmsg_nmpc import compute_metrics, load_scenario, run_scenario
from pmsg_nmpc.errors import ParameterError
from pmsg_nmpc.sim.requirements import Requirements, evaluate


@pytest.fixture(scope="module")
def case1():
    sc = load_scenario("case1")
    r = run_scenario(sc)
    return sc, r, compute_metrics(r, sc.plant_machine, sc.plant_bus)


def checks_of(case1, **requirements):
    sc, r, m = case1
    return {c.name: c for c in evaluate(r, m, Requirements(**requirements), sc.machine, sc.bus)}


def test_the_defaults_hold_on_the_paper_case(case1):
    checks = checks_of(case1)
    assert list(checks) == ["bus bounds", "current", "no trip", "regulation"]
    assert all(c.passed for c in checks.values())
    sc, r, m = case1
    # the margins are the run's own numbers: distance of the lowest v_dc to 420 V, of
    # the largest |i_dq| to 1.05 I_peak
    assert checks["bus bounds"].margin == pytest.approx(m["v_dc_min_V"] - 420.0)
    assert checks["current"].margin == pytest.approx(420.0 - m["i_abs_max_A"])


def test_the_envelope_fails_where_the_dip_leaves_it(case1):
    sc, r, m = case1
    dip = m["events"][0]["v_dc_dev_max_V"]  # 12.4 V below v_ref after the 40 ms step
    tight = checks_of(case1, envelope_lower_V=[[0.0, dip - 1.0]])["transient envelope"]
    assert not tight.passed and tight.margin == pytest.approx(-1.0, abs=1e-6)
    assert 0.040 < tight.at_s < 0.045
    loose = checks_of(case1, envelope_lower_V=[[0.0, dip + 2.0], [10.0, 5.4]])
    assert loose["transient envelope"].passed


def test_settling_current_ripple_and_band(case1):
    sc, r, m = case1
    settle = m["events"][0]["settling_time_ms"]
    assert checks_of(case1, settling_time_ms=settle + 0.1)["settling time"].passed
    slow = checks_of(case1, settling_time_ms=settle - 0.1)["settling time"]
    assert not slow.passed and slow.margin == pytest.approx(-0.1)
    peak = m["i_abs_max_A"]
    assert not checks_of(case1, current_max_factor=0.99 * peak / 400.0)["current"].passed
    assert not checks_of(case1, ripple_pp_V=1e-6)["ripple"].passed
    assert checks_of(case1, ripple_pp_V=5.0)["ripple"].passed


def test_a_bus_swinging_inside_its_bounds_has_not_held_regulation():
    # pi-id0 on case 2 swings 488–661 V during the 81 kW pulse, beyond what i_d = 0 can
    # deliver at 8000 rpm: inside [420, 670] V, but no regulation; the reason says so,
    # and when.
    sc = load_scenario("case2")
    r = run_scenario(sc, "pi-id0")
    m = compute_metrics(r, sc.plant_machine, sc.plant_bus)
    checks = {c.name: c for c in evaluate(r, m, sc.requirements, sc.machine, sc.bus)}
    assert checks["bus bounds"].passed and not checks["regulation"].passed
    assert "sustained oscillation" in checks["regulation"].detail
    assert 0.075 <= checks["regulation"].at_s < 0.080  # the last 5 ms of the pulse


def test_pi_id0_beyond_its_voltage_limit_keeps_the_current_within_i_peak():
    # The 81 kW pulse at 8000 rpm asks i_q* ≈ -281 A at i_d* = 0, 1.5 times the voltage
    # the bus gives; the current loop's reference governor lowers i_q* to where its
    # holding voltage is 1.2 of the circle, so the saturated loop no longer drives i_d
    # past I_peak (522.8 A and an overcurrent trip without it). The verdict: the current
    # held (397.3 A measured, ≤ 1.05 I_peak with the gates on), no trip, regulation lost.
    import numpy as np

    sc = load_scenario("case2")
    r = run_scenario(sc, "pi-id0")
    m = compute_metrics(r, sc.plant_machine, sc.plant_bus)
    on = r["gates_on"] > 0.5
    assert on.all() and not r.trips
    assert np.hypot(r["i_d"], r["i_q"]).max() <= 1.05 * sc.machine.i_peak
    checks = {c.name: c for c in evaluate(r, m, sc.requirements, sc.machine, sc.bus)}
    assert [name for name, c in checks.items() if not c.passed] == ["regulation"]


def test_bad_requirements_are_refused_in_one_line():
    for bad in (
        {"envelope_upper_V": [[1.0, 5.0]]},  # does not start at 0 ms
        {"envelope_upper_V": [[0.0, 5.0], [0.0, 3.0]]},
        {"envelope_lower_V": [[0.0, -1.0]]},
        {"settling_time_ms": -1.0},
        {"trip_cause": "overheat"},
        {"current_max_factor": 0.0},
    ):
        with pytest.raises(ParameterError):
            Requirements(**bad)


def test_a_scenario_file_carries_its_requirements(tmp_path):
    from importlib.resources import files

    text = (files("pmsg_nmpc.sim") / "scenarios" / "case1.toml").read_text()
    f = tmp_path / "spec.toml"
    f.write_text(
        text + "\n[requirements]\nenvelope_lower_V = [[0.0, 5.0]]\nsettling_time_ms = 20.0\n"
    )
    sc = load_scenario(str(f))
    assert sc.requirements.envelope_lower_V == ((0.0, 5.0),)
    f.write_text(text + "\n[requirements]\nsettle_ms = 20.0\n")
    with pytest.raises(ParameterError, match="settle_ms"):
        load_scenario(str(f))


def test_the_envelope_on_the_samples_and_on_the_bus_figure(case1, tmp_path):
    """envelope_bounds is the polyline after each event (NaN before the first), the same
    one the check uses; the bus figure draws it."""
    import matplotlib

    matplotlib.use("Agg")
    import numpy as np

    from pmsg_nmpc.io import figures
    from pmsg_nmpc.sim.requirements import envelope_bounds

    sc, r, m = case1
    req = Requirements(
        envelope_upper_V=((0.0, 30.0), (10.0, 10.0)), envelope_lower_V=((0.0, 20.0),)
    )
    upper, lower = envelope_bounds(req, r, sc.bus.v_ref)
    t = r["t"]
    before = t < 0.04
    assert np.isnan(upper[before]).all() and np.isnan(lower[before]).all()
    k = int(np.searchsorted(t, 0.045))  # 5 ms after the event: halfway down the upper line
    assert upper[k] == pytest.approx(540.0 + 20.0) and lower[k] == pytest.approx(520.0)
    assert upper[-1] == pytest.approx(550.0)  # the last value held
    drawn = {}
    real_plot = matplotlib.axes.Axes.plot

    def spy(ax, *args, **kwargs):
        if kwargs.get("label") == "envelope":
            drawn["upper"] = np.asarray(args[1])
        return real_plot(ax, *args, **kwargs)

    matplotlib.axes.Axes.plot = spy
    try:
        figures.plot_dq_and_bus(r, sc.bus, tmp_path / "f.png", "case 1", req)
    finally:
        matplotlib.axes.Axes.plot = real_plot
    np.testing.assert_array_equal(drawn["upper"], upper)
    assert (tmp_path / "f.png").stat().st_size > 10_000


@pytest.mark.parametrize(
    "name",
    ["limits/edge_step_11000rpm", "limits/pulsed_load_small_c", "limits/ramp_into_flux_weakening"],
)
def test_the_limit_cases_meet_what_they_declare(name, tmp_path):
    """Each limit case states what it must show (the bus within its bounds and regulated,
    no trip, |i| ≤ 1.05 I_peak), the NMPC meets it, and `simulate` exits 0."""
    from importlib.resources import files

    from typer.testing import CliRunner

    from pmsg_nmpc.cli import app

    text = (files("pmsg_nmpc.sim") / "scenarios" / f"{name}.toml").read_text()
    assert "[requirements]" in text
    sc = load_scenario(name)
    r = run_scenario(sc)
    checks = evaluate(
        r, compute_metrics(r, sc.plant_machine, sc.plant_bus), sc.requirements,
        sc.plant_machine, sc.plant_bus,
    )  # fmt: skip
    assert [c.name for c in checks] == ["bus bounds", "current", "no trip", "regulation"]
    assert all(c.passed for c in checks), [c for c in checks if not c.passed]
    res = CliRunner().invoke(
        app, ["simulate", name, "--out", str(tmp_path / "o"), "--no-plots", "--no-report"]
    )
    assert res.exit_code == 0, res.output
