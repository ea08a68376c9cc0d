"""Drive protection: trip levels, the overcurrent filter, undervoltage arming, restart."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest

from pmsg_nmpc import BusParams, bmw_i3, compute_metrics, load_scenario, run_scenario
from pmsg_nmpc.control.protection import Protection, ProtectionParams
from pmsg_nmpc.errors import ParameterError

MACHINE, BUS, T_S = bmw_i3(), BusParams(), 25e-6
OK_I = (100.0, -50.0, -50.0)


def test_levels_follow_the_machine_and_the_bus():
    p = Protection(ProtectionParams(), MACHINE, BUS, T_S)
    assert (p.i_max, p.v_high, p.v_low) == pytest.approx((500.0, 770.5, 294.0))


@pytest.mark.parametrize(
    "i_abc, v_dc, cause",
    [((0.0, 501.0, -501.0), 540.0, "overcurrent"), (OK_I, 771.0, "overvoltage")],
)
def test_a_sample_beyond_a_level_trips(i_abc, v_dc, cause):
    p = Protection(ProtectionParams(), MACHINE, BUS, T_S)
    assert p.update(0.0, OK_I, 540.0)
    assert not p.update(1e-3, i_abc, v_dc)
    assert [(t.t_s, t.cause) for t in p.trips] == [(1e-3, cause)]
    assert not p.update(2e-3, OK_I, 540.0)  # stays off: no restart configured


def test_undervoltage_is_armed_once_the_bus_is_up():
    p = Protection(ProtectionParams(), MACHINE, BUS, T_S)
    assert p.update(0.0, OK_I, 290.0)  # a bus still starting up (below 294 V): no trip
    assert p.update(1e-3, OK_I, 420.0)  # up: armed
    assert not p.update(2e-3, OK_I, 293.0)
    assert p.trips[0].cause == "undervoltage"


def test_the_overcurrent_filter_rides_through_a_spike():
    # τ = 100 µs: one 25 µs sample at 600 A lifts the filtered value by 600 (1 - e^-0.25)
    # ≈ 133 A from zero, far below 500 A; a sustained 600 A trips after
    # ln(600 / 100) / (T_s / τ) ≈ 7.2 samples.
    p = Protection(ProtectionParams(overcurrent_filter_s=100e-6), MACHINE, BUS, T_S)
    assert p.update(0.0, (600.0, -300.0, -300.0), 540.0)
    assert p.update(T_S, (0.0, 0.0, 0.0), 540.0)
    p.reset()
    n = next(k for k in range(100) if not p.update(k * T_S, (600.0, -300.0, -300.0), 540.0))
    assert n == math.ceil(math.log(600.0 / 100.0) / (T_S / 100e-6)) - 1


def test_restart_after_the_hold_off_once_signals_are_back():
    p = Protection(ProtectionParams(restart_after_s=2e-3), MACHINE, BUS, T_S)
    p.update(0.0, OK_I, 540.0)
    assert not p.update(1e-3, OK_I, 800.0)  # overvoltage
    assert not p.update(3.5e-3, OK_I, 780.0)  # hold-off over, still too high
    assert p.update(4e-3, OK_I, 600.0)  # back inside: restart
    assert p.trips[0].restarted_s == 4e-3


def test_disabled_protection_never_trips_and_bad_params_are_refused():
    p = Protection(ProtectionParams(enabled=False), MACHINE, BUS, T_S)
    assert p.update(0.0, (900.0, 0.0, -900.0), 900.0) and not p.trips
    for bad in (
        {"overcurrent_factor": 0.9},
        {"undervoltage_factor": 1.0},
        {"overcurrent_filter_s": -1.0},
        {"restart_after_s": 0.0},
        {"enabled": "yes"},
    ):
        with pytest.raises(ParameterError, match=next(iter(bad))):
            ProtectionParams(**bad)


def test_a_tripped_drive_restarts_and_regulates_again():
    # pi-id0 cannot hold i_d = 0 within the voltage limit at 81 kW, 8000 rpm, and on a
    # plant whose L_q is 30 % above the controller's the current loop's governor works
    # from the wrong model: the currents run past 500 A and the drive trips on
    # overcurrent. The 81 kW pulse lasts
    # 1 ms; 2 ms after the trip, with every signal back inside its limits, the drive
    # restarts (controllers reset) and brings the bus back to 540 V at 34 kW (within
    # 10 mV by the end, 47 ms after the restart: the energy PI's tail; 1.6 mV measured).
    from pmsg_nmpc.plant.loads import ConstantPowerLoad, LoadProfile

    base = load_scenario("case2")
    low, high = (ConstantPowerLoad.from_bus_power(p, base.bus) for p in (34e3, 81e3))
    sc = base.with_options(
        controller="pi-id0",
        load=LoadProfile(((0.0, low), (0.04, high), (0.041, low))),
        duration=0.09,
        protection=ProtectionParams(restart_after_s=2e-3),
    )
    sc = replace(sc, plant_machine_changes=(("L_q", "+30%"),))
    r = run_scenario(sc)
    m = compute_metrics(r, sc.plant_machine, sc.plant_bus)
    trip = m["trips"][0]
    assert trip["cause"] == "overcurrent" and trip["value"] > 500.0
    assert 0.04 < trip["t_s"] < 0.041
    assert trip["restarted_s"] == pytest.approx(trip["t_s"] + 2e-3, abs=T_S)
    off = (r["t"] >= trip["t_s"] + T_S) & (r["t"] < trip["restarted_s"])
    assert (r["gates_on"][off] == 0.0).all() and r["gates_on"][-1] == 1.0
    assert m["events"][1]["settling_time_ms"] is not None  # back within ±1 % at 34 kW
    assert abs(r["v_dc"][-1] - 540.0) < 0.01


@pytest.mark.parametrize("bad", ["i_abc", "v_dc", "omega_r", "theta"])
def test_a_measurement_that_is_not_a_number_turns_the_gates_off(bad):
    # A failed sensor or ADC read: the board trips on it (cause "measurement") and puts
    # out zero duty with the gates off, never a NaN duty with the gates on.
    from pmsg_nmpc.control.board import StartState
    from pmsg_nmpc.plant.machine import steady_state_duty
    from pmsg_nmpc.plant.sensors import Measurement
    from pmsg_nmpc.sim.build import make_board

    sc = load_scenario("case1")
    board = make_board(sc)
    omega, i_dq = sc.machine.omega_r(7000.0), (-60.0, -130.0)
    d = steady_state_duty(*i_dq, omega, 540.0, sc.machine)
    board.start(StartState(0.0, 540.0, i_dq, d, i_dq))
    good = Measurement(i_dq, 540.0, 80.0, 0.0, omega, (-60.0, 142.6, -82.6))
    assert board.step(good).gates_on
    for _ in range(board.ratio - 1):  # to the next outer sample, where the speed is held
        board.step(good)
    values = {"i_abc": (math.nan, 142.6, -82.6), "v_dc": math.nan}
    values |= {"omega_r": math.inf, "theta": math.nan}
    out = board.step(good._replace(**{bad: values[bad]}))
    assert not out.gates_on and out.d_dq == (0.0, 0.0)
    assert [t.cause for t in board.trips] == ["measurement"]
    assert not math.isfinite(board.trips[0].value)
