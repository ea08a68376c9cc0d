"""The fault library shipped in ``scenarios/faults/``: each scenario and what must happen.

Every scenario obeys the rule of the library: a run that went beyond 1.25 · I_peak or
left [V_dc-min, V_dc-max] says so — the protection tripped (and the trip is reported) or
the metrics report lost regulation; nothing passes silently. With the NMPC as outer loop
the current loop keeps |i_dq| ≤ 1.05 · I_peak, the modulator's saturation included.
Then each scenario has its own expected outcome below.
"""

from __future__ import annotations

import json
from functools import cache
from importlib.resources import files

import numpy as np
import pytest

from pmsg_nmpc import compute_metrics, load_scenario, run_scenario
from pmsg_nmpc.sim.requirements import evaluate
from pmsg_nmpc.sim.scenario import shipped_faults

I_PEAK, V_MIN, V_MAX = 400.0, 420.0, 670.0


@cache
def outcome(name: str) -> dict:
    """The metrics of a shipped fault, with ``i_abs_gates_on_max_A``: the largest
    |i_dq| while the gates were on (the controller's current; after a trip the diodes
    conduct whatever the back-EMF drives through them)."""
    sc = load_scenario(f"faults/{name}")
    result = run_scenario(sc)
    on = result["gates_on"] > 0.5
    i_abs = np.hypot(result["i_d"], result["i_q"])
    m = compute_metrics(result, sc.plant_machine, sc.plant_bus)
    return m | {"i_abs_gates_on_max_A": float(i_abs[on].max()) if on.any() else 0.0}


def causes(m: dict) -> list[str]:
    return [trip["cause"] for trip in m["trips"]]


def test_the_library_has_every_fault():
    assert len(shipped_faults()) >= 14


@pytest.mark.parametrize("name", [n.removeprefix("faults/") for n in shipped_faults()])
def test_nothing_passes_silently(name):
    m = outcome(name)
    beyond = m["i_abs_max_A"] > 1.25 * I_PEAK
    # (a start-up begins below V_dc-min: its own test checks the bus once it is up)
    starts_low = load_scenario(f"faults/{name}").initial_state == "discharged"
    outside = (m["v_dc_min_V"] < V_MIN and not starts_low) or m["v_dc_max_V"] > V_MAX
    if beyond or outside:
        assert m["trips"] or m["regulation_lost"], m
    # The NMPC's references stay in the circle; the controller's current goes beyond it
    # only where the bus collapses under the inner loop (overload), and then the drive
    # trips on overcurrent.
    if m["i_abs_gates_on_max_A"] > 1.05 * I_PEAK:
        assert "overcurrent" in causes(m), m


# Recoverable faults: the bus stays inside its bounds, no trip, every event settles
# within ±1 % (the bound in ms is the window to the next event or the end).
RECOVERED = {
    "load_rejection_62kw": 40.0,
    "load_rejection_110kw": 40.0,
    "speed_ramp_into_flux_weakening": None,
    "mismatch_minus_20pct": 60.0,
    "mismatch_plus_20pct": 60.0,
    "mismatch_voltage_limit_learnt": 40.0,
    "sensor_noise_12bit": 10.0,
    "current_sensor_offset": 10.0,
    "unmeasured_load": 15.0,
    "dead_time_3us": 10.0,
    "external_source": 40.0,
}


@pytest.mark.parametrize("name", sorted(RECOVERED))
def test_recoverable_faults_keep_the_bus(name):
    m = outcome(name)
    assert not m["trips"] and not m["ended_early"]  # regulation: the verdict test below
    assert m["v_dc_min_V"] >= V_MIN and m["v_dc_max_V"] <= V_MAX
    for event in m["events"]:
        assert event["settling_time_ms"] is not None
        assert event["settling_time_ms"] <= RECOVERED[name]
    # no solver failure (a static optimum applied when the solver's deadline stopped it
    # far from a solution is the real-time answer to an event on a slow machine)
    assert m["outer_fallbacks"] == m["outer_early_fallbacks"]


# Faults the drive cannot ride through: the protection trips with the expected cause.
TRIPPED = {
    # 160 kW > the 142 kW the machine gives; 1 Ω: 540 A, more than the machine can feed.
    # The NMPC holds its references at the current limit while the bus sags; where the
    # voltage no longer holds them the current loop's governor lowers i_q*, the current
    # stays at I_peak and the bus falls to the undervoltage level.
    "overload_beyond_capability": "undervoltage",
    "weak_bus_collapse": "undervoltage",  # a constant-power load on 100 µF
    "short_circuit_load": "undervoltage",
    "speed_falling_under_load": "undervoltage",  # 60 kW is beyond reach below ≈ 2500 rpm
}


@pytest.mark.parametrize("name", sorted(TRIPPED))
def test_faults_beyond_reach_trip_and_say_why(name):
    m = outcome(name)
    assert causes(m)[:1] == [TRIPPED[name]]
    assert m["regulation_lost"] and m["regulation"]["reason"]


# The verdict of every fault against the requirements its file declares: each holds.
FAILED_CHECKS: dict[str, list[str]] = {}


@pytest.mark.parametrize("name", [n.removeprefix("faults/") for n in shipped_faults()])
def test_every_fault_declares_requirements_and_gets_its_verdict(name):
    text = (files("pmsg_nmpc.sim") / "scenarios" / "faults" / f"{name}.toml").read_text()
    assert "[requirements]" in text
    sc = load_scenario(f"faults/{name}")
    r = run_scenario(sc)
    m = compute_metrics(r, sc.plant_machine, sc.plant_bus)
    checks = evaluate(r, m, sc.requirements, sc.plant_machine, sc.plant_bus)
    assert [c.name for c in checks if not c.passed] == FAILED_CHECKS.get(name, [])
    if name in TRIPPED:
        assert "expected trip" in [c.name for c in checks if c.passed]


@pytest.mark.parametrize("name", ["overload_beyond_capability", "short_circuit_load"])
def test_beyond_capability_the_current_stays_at_its_limit_and_the_verdict_says_why(name):
    # Within 1.05 I_peak while the gates are on (the reference governor: 394.9 and
    # 397.9 A measured), the bus falls to the undervoltage trip, and the verdict names
    # the level the machine cannot deliver with the most it can.
    from pmsg_nmpc.sim.build import max_deliverable_power
    from pmsg_nmpc.sim.requirements import beyond_capability

    m = outcome(name)
    assert m["i_abs_gates_on_max_A"] <= 1.05 * I_PEAK
    assert causes(m) == ["undervoltage"]
    sc = load_scenario(f"faults/{name}")
    most = max_deliverable_power(sc.plant_machine, 7000.0, 540.0, include_rs=True)
    (line,) = beyond_capability(sc)
    assert line.startswith("load beyond capability") and f"at most {most / 1e3:.1f} kW" in line
    assert beyond_capability(load_scenario("case1")) == []


def test_a_bus_too_small_for_the_nmpc_leaves_its_bounds_without_a_trip():
    # 50 µF: the 0.5 ms NMPC lets the bus fall to ≈ 352 V at the 62.25 kW step (below
    # V_dc-min: regulation lost, with the reason); the reference governor keeps the
    # current loop out of deep saturation, so the bus comes back within 10 ms without a
    # trip and the current stays far from I_peak (274.5 A measured).
    m = outcome("small_capacitor_50uF")
    assert not m["trips"] and not m["ended_early"]
    assert 340.0 < m["v_dc_min_V"] < V_MIN and m["v_dc_max_V"] <= V_MAX
    assert m["regulation_lost"] and "left [420, 670] V" in m["regulation"]["reason"]
    assert m["events"][0]["settling_time_ms"] <= 10.0
    assert m["i_abs_gates_on_max_A"] <= 0.75 * I_PEAK


@pytest.mark.parametrize("controller", ["nmpc", "nmpc-tuned", "pi-mtpa", "pi-id0"])
def test_a_cpl_past_its_knee_keeps_the_current_at_its_limit(controller):
    # 160 kW (the machine gives at most 142.4 kW at 7000 rpm) from a constant-power load
    # whose knee is at 500 V: with every controller the bus falls under the knee; the
    # current stays within 1.05 I_peak while the gates are on, and the run either sits
    # under the knee for the rest of the run (≥ 10 ms, no trip: measured 39.8 ms, bus
    # 365 V at its lowest, 399.0 A, with the NMPC) or trips on undervoltage (pi-id0,
    # whose i_d = 0 delivers far less); the verdict names the level beyond capability.
    from pmsg_nmpc.sim.requirements import beyond_capability

    sc = load_scenario("faults/cpl_past_the_knee")
    r = run_scenario(sc, controller)
    m = compute_metrics(r, sc.plant_machine, sc.plant_bus)
    on = r["gates_on"] > 0.5
    i_abs = np.hypot(r["i_d"], r["i_q"])
    assert i_abs[on].max() <= 1.05 * I_PEAK
    knee = sc.load.segments[-1][1].v_knee
    below = on & (r["v_dc"] < knee)
    if m["trips"]:
        assert causes(m) == ["undervoltage"]
    else:
        assert below.sum() * sc.current_loop.T_s >= 0.010
        assert r["v_dc"].min() > 0.7 * V_MIN  # above the undervoltage trip
    (line,) = beyond_capability(sc)
    assert line.startswith("load beyond capability: 160.0 kW")
    checks = evaluate(r, m, sc.requirements, sc.plant_machine, sc.plant_bus)
    failed = [c.name for c in checks if not c.passed]
    assert failed == (["no trip"] if m["trips"] else [])


@pytest.mark.parametrize("name", ["dead_time_3us", "short_circuit_load"])
def test_simulate_exits_as_the_verdict_says(name, tmp_path):
    from typer.testing import CliRunner

    from pmsg_nmpc.cli import app

    res = CliRunner().invoke(
        app, ["simulate", f"faults/{name}", "--out", str(tmp_path / "o"), "--no-plots"]
    )
    verdict = json.loads((tmp_path / "o" / "metrics.json").read_text())["verdict"]
    assert res.exit_code == (0 if verdict["passed"] else 1), res.output
    failing = [c["name"] for c in verdict["checks"] if not c["passed"]]
    assert failing == FAILED_CHECKS.get(name, [])
    for check in failing:  # named on stderr, one line each
        assert f"requirement failed: {check}:" in res.output


def test_discharged_start_reaches_the_reference():
    # From the diode-charged bus (√3 ω λ_m = 293 V at 7000 rpm) with a 5 kW load: within
    # ±1 % of 540 V in ≤ 50 ms, without exceeding I_peak or V_dc-max, and then the
    # 43.5 kW step settles.
    sc = load_scenario("faults/discharged_start")
    r = run_scenario(sc)
    m = compute_metrics(r, sc.plant_machine, sc.plant_bus)
    v, t = r["v_dc"], r["t"]
    assert v[0] == pytest.approx(293.29, abs=0.01)
    before_step = t < 0.06
    outside = abs(v[before_step] - 540.0) > 5.4
    reached = t[before_step][outside.nonzero()[0][-1] + 1]
    assert reached <= 0.05
    up = t >= reached
    assert v[up].min() >= V_MIN  # once up, the bus stays up (the 43.5 kW step included)
    assert m["i_abs_max_A"] <= I_PEAK * (1 + 1e-9) and m["v_dc_max_V"] <= V_MAX
    assert not m["trips"] and not m["regulation_lost"]
    assert m["events"][0]["settling_time_ms"] <= 10.0


def test_cli_lists_the_library_and_runs_a_fault(tmp_path):
    from typer.testing import CliRunner

    from pmsg_nmpc.cli import app

    listing = CliRunner().invoke(app, ["faults"])
    assert listing.exit_code == 0 and "faults/short_circuit_load" in listing.output
    out = tmp_path / "sc"
    res = CliRunner().invoke(app, ["simulate", "faults/short_circuit_load", "--out", str(out)])
    assert res.exit_code == 0, res.output  # the trip it must show, and no other failure
    assert "undervoltage at" in res.output  # the trip in the printed table
    assert "load beyond capability" in res.output
    assert (out / "power_torque_speed.png").stat().st_size > 10_000


def test_a_discharged_start_into_the_full_load_keeps_the_current_at_its_limit():
    # The diode-charged bus (293 V) with the 43.5 kW load connected from the start (no
    # lockout): the NMPC's references sit on the current circle while the bus is low,
    # and the current loop's governor keeps |i_dq| within I_peak (it reached 429 A
    # without it); the bus still comes up and holds.
    from dataclasses import replace

    from pmsg_nmpc.plant.loads import ConstantPowerLoad, LoadProfile

    sc = load_scenario("faults/discharged_start")
    full = ConstantPowerLoad.from_bus_power(43.5e3, sc.bus)
    sc = replace(sc, load=LoadProfile(((0.0, full),)), duration=0.06)
    r = run_scenario(sc)
    m = compute_metrics(r, sc.plant_machine, sc.plant_bus)
    assert m["i_abs_max_A"] <= 1.05 * I_PEAK and not m["trips"]
    assert abs(r["v_dc"][-1] - 540.0) < 0.01 * 540.0
