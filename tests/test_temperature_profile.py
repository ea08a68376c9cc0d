"""``[plant.temperature]`` with a profile over the run: a warm-up within one simulation.

Checked here: the profile's interpolation and its refusals; a profile that stays at one
temperature is the constant temperature's run bit for bit; the plant's λ_m and r_s follow
the profile along a run; and on a short warm-up the adaptive NMPC's learnt λ_m follows
the plant's to 2 % (the estimator's target) while the bus is held.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from pmsg_nmpc import compute_metrics, load_scenario
from pmsg_nmpc.errors import ParameterError
from pmsg_nmpc.params import bmw_i3
from pmsg_nmpc.plant.temperature import TemperatureParams, machine_at, magnet_flux
from pmsg_nmpc.sim.build import make_board, make_plant, run_scenario, run_with


def test_a_profile_is_linear_between_its_points_and_held_outside():
    t = TemperatureParams(magnet_C=[[0.1, 20.0], [0.3, 120.0]], winding_C=[[0.0, 40.0]])
    assert t.is_profile and not TemperatureParams(magnet_C=80.0).is_profile
    assert t.magnet_C == ((0.1, 20.0), (0.3, 120.0))  # stored as tuples (hashable)
    for time, expected in ((-1.0, 20.0), (0.1, 20.0), (0.2, 70.0), (0.25, 95.0), (9.0, 120.0)):
        assert t.at(time).magnet_C == pytest.approx(expected, abs=1e-12)
        assert t.at(time).winding_C == 40.0
    m = bmw_i3()
    assert machine_at(m, t, 0.2).lambda_m == pytest.approx(magnet_flux(m.lambda_m, 70.0))
    assert machine_at(m, t).lambda_m == m.lambda_m  # at t = 0: 20 °C


@pytest.mark.parametrize(
    "profile, match",
    [
        ([[0.2, 20.0], [0.1, 120.0]], "non-decreasing"),
        ([[0.0, 20.0], [0.1, 250.0]], "must be in"),
        ([[0.0, 20.0, 1.0]], "list of"),
        ([], "non-decreasing"),
    ],
)
def test_bad_profiles_are_refused(profile, match):
    with pytest.raises(ParameterError, match=match):
        TemperatureParams(magnet_C=profile)


def test_a_profile_only_on_the_averaged_model():
    sc = load_scenario("faults/warm_up")
    with pytest.raises(ParameterError, match="only the averaged model"):
        sc.with_options(model="switching")


def test_a_profile_at_one_temperature_is_the_constant_run():
    # faults/hot_machine (magnets 120 °C, winding 140 °C) and the same temperatures as
    # a profile that does not move: the plant is the same at every step, so the run is
    # the same to the last bit.
    hot = load_scenario("faults/hot_machine")
    hot = dataclasses.replace(hot, duration=0.06)
    flat = dataclasses.replace(
        hot,
        plant_temperature=TemperatureParams(
            magnet_C=[[0.0, 120.0], [1.0, 120.0]], winding_C=[[0.0, 140.0], [1.0, 140.0]]
        ),
    )
    a, b = run_scenario(hot), run_scenario(flat)
    np.testing.assert_array_equal(a["v_dc"], b["v_dc"])
    np.testing.assert_array_equal(a["i_q"], b["i_q"])


def test_the_plant_follows_the_profile():
    sc = load_scenario("faults/warm_up")
    plant = make_plant(sc)
    T_s = sc.current_loop.T_s
    x = np.array([540.0, -40.0, -100.0])
    t_start = plant.t  # the pre-roll before t = 0
    assert t_start < 0.0 and plant.machine.lambda_m == sc.machine.lambda_m
    n = round((0.2 - t_start) / T_s)
    for _ in range(n):
        x = plant.advance(x, (0.0, 0.0), 0.0, 800.0, lambda v: 0.0, T_s)
    expected = machine_at(sc.machine, sc.plant_temperature, 0.2 - 0.5 * T_s)
    # renewed every 0.01 K: λ_m within 0.01 K · 0.12 %/K of the profile's
    assert plant.machine.lambda_m == pytest.approx(expected.lambda_m, rel=2e-5)
    assert plant.machine.r_s == pytest.approx(expected.r_s, rel=1e-4)
    assert plant.plant._constants[3] == plant.machine.lambda_m  # what the kernel reads


def test_on_a_warm_up_the_learnt_flux_follows_the_plant():
    # The first 0.15 s of faults/warm_up with the profile compressed into them (magnets
    # 20 → 120 °C, 0.67 K/ms), one load step: the tuned NMPC adapting holds the bus
    # and settles within 15 ms, and at the end its λ_m is the plant's to 2 %, though
    # the plant lost 12 % of it during the run.
    sc = load_scenario("faults/warm_up")
    ramp = [[0.0, 20.0], [0.15, 120.0]]
    sc = dataclasses.replace(
        sc,
        duration=0.15,
        plant_temperature=TemperatureParams(magnet_C=ramp, winding_C=ramp),
    )
    board = make_board(sc)
    result = run_with(sc, board)
    metrics = compute_metrics(result, sc.plant_machine, sc.plant_bus)
    assert metrics["regulation"]["held"] and not metrics["trips"]
    assert all(e["settling_time_ms"] is not None for e in metrics["events"])
    assert all(e["settling_time_ms"] <= 15.0 for e in metrics["events"])
    lam_end = machine_at(sc.machine, sc.plant_temperature, sc.duration).lambda_m
    assert lam_end == pytest.approx(0.88 * sc.machine.lambda_m, rel=1e-9)
    assert board.outer.adaptation.estimate[0] == pytest.approx(lam_end, rel=0.02)
