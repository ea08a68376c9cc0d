"""``[nmpc] adapt``: the NMPC predicting with the machine the board's flux estimator learns.

The board feeds the estimator (control/flux_estimator.py, ``Adaptation``) every sample
with what it measures and applies; the NMPC reads the estimate every outer step. Checked
here: the estimates against the plant's true local values in closed loop (2 %, the
target; where λ_m and L_d are not separable, the flux ψ_d they sum to), a run whose
excitation is too poor (below the estimator's speed) where the estimates stay frozen
at the model's, that adaptation helps on a mismatched plant, that the NLP with the
model's own values is the paper's, and the refusals (embedded backend, an unmodelled
dead time).
"""

from __future__ import annotations

import dataclasses
import math
import re
from importlib.resources import files

import casadi as ca
import numpy as np
import pytest

from pmsg_nmpc import compute_metrics, load_scenario
from pmsg_nmpc.control.flux_estimator import Adaptation, FluxEstimatorParams
from pmsg_nmpc.control.nmpc.formulation import NmpcParams, build_problem
from pmsg_nmpc.errors import ParameterError
from pmsg_nmpc.params import bmw_i3
from pmsg_nmpc.plant.saturation import SaturationParams, fluxes
from pmsg_nmpc.sim.build import make_board, run_with
from pmsg_nmpc.sim.scenario import Scenario


def _adaptive(sc: Scenario, changes=(), adapt: bool = True, integral: bool = True) -> Scenario:
    """The scenario on a plant with ``changes``, the NMPC adapting (and the current loop
    with integral action: without it the currents settle off their references on a
    mismatched machine, whatever the outer controller plans)."""
    return dataclasses.replace(
        sc,
        plant_machine_changes=tuple(changes),
        nmpc=dataclasses.replace(sc.nmpc, adapt=adapt),
        current_loop=dataclasses.replace(sc.current_loop, integral_action=integral),
    )


def _run(sc: Scenario, controller: str = "nmpc-tuned"):
    board = make_board(sc, controller)
    return run_with(sc, board), board.outer


@pytest.mark.parametrize(
    "changes",
    [
        (("L_q", "+15%"), ("lambda_m", "-15%")),
        (("L_q", "-15%"), ("lambda_m", "+15%")),
        (("lambda_m", "-12%"), ("r_s", "+47%")),  # the hot machine: magnets 120 °C, winding 140 °C
    ],
)
def test_the_learnt_machine_is_the_plant(changes):
    # Closed loop, case 1, the tuned NMPC adapting: at the run's end (the last level's
    # steady state) the estimates are the plant's λ_m and L_q to 2 % (the target;
    # the model's r_s is used, so a hotter winding costs r_s·i/ω of the flux).
    sc = _adaptive(load_scenario("case1"), changes)
    result, outer = _run(sc)
    lam, L_q = outer.adaptation.estimate
    plant = sc.plant_machine
    assert lam == pytest.approx(plant.lambda_m, rel=0.02)
    assert L_q == pytest.approx(plant.L_q, rel=0.02)
    assert abs(lam / sc.machine.lambda_m - 1.0) > 0.05  # it did learn


def test_with_a_wrong_L_d_the_learnt_flux_is_the_plant_s():
    # L_d −15 % and λ_m +15 %: λ_m and L_d are not separable at one operating point, the
    # flux linkage ψ_d = L_d i_d + λ_m they sum to is; it is the plant's to 2 %, and the
    # learnt λ_m is the model's L_d reading of it (ψ_d − L_d,model i_d).
    sc = _adaptive(load_scenario("case1"), (("L_d", "-15%"), ("lambda_m", "+15%")))
    result, outer = _run(sc)
    est = outer.adaptation.estimator
    plant = sc.plant_machine
    i_d = float(result["i_d"][-1])
    assert est.psi is not None
    assert est.psi[0] == pytest.approx(plant.L_d * i_d + plant.lambda_m, rel=0.02)
    assert est.lambda_m == pytest.approx(est.psi[0] - sc.machine.L_d * i_d, rel=1e-3)


def test_on_the_saturated_plant_the_learnt_fluxes_are_the_local_ones():
    # The saturated BMW i3 (20 °C): the estimator's flux at the operating point is the
    # plant's ψ(i) there to 2 %; its λ_m and L_q are the linear model's (secant) reading.
    sc = dataclasses.replace(_adaptive(load_scenario("case1")), plant_saturation=SaturationParams())
    result, outer = _run(sc)
    est = outer.adaptation.estimator
    psi_true = fluxes(float(result["i_d"][-1]), float(result["i_q"][-1]), SaturationParams())
    assert est.psi is not None
    assert est.psi[0] == pytest.approx(psi_true[0], rel=0.02)
    assert est.psi[1] == pytest.approx(psi_true[1], rel=0.02)


def test_below_the_estimator_s_speed_the_estimate_stays_frozen(tmp_path):
    # 600 rpm, 1 → 1.5 kW: ω = 377 rad/s, below omega_min (500 rad/s): the excitation is
    # too poor (the flux is v/ω from a back-EMF of 15 V), nothing is learnt although the
    # plant's magnets have 15 % less flux; the NMPC predicts with the model's values all
    # along and the bus is held.
    m = bmw_i3()
    assert m.omega_r(600.0) < FluxEstimatorParams().omega_min
    sc = load_scenario("case1")
    head = (files("pmsg_nmpc.sim") / "scenarios" / "case1.toml").read_text().split("[speed]")[0]
    f = tmp_path / "slow.toml"
    f.write_text(
        re.sub(r"duration_s = .*", "duration_s = 0.04", head)
        + "[speed]\nspeed_rpm = 600.0\n"
        + '[[load]]\nt_s = 0.0\ntype = "constant_power"\nbus_power_kw = 1.0\n'
        + '[[load]]\nt_s = 0.02\ntype = "constant_power"\nbus_power_kw = 1.5\n'
    )
    slow = _adaptive(load_scenario(f), (("lambda_m", "-15%"),))
    result, outer = _run(slow)
    assert outer.adaptation.estimate == (sc.machine.lambda_m, sc.machine.L_q)
    assert outer.adaptation.estimator.psi is None  # not one sample updated it
    metrics = compute_metrics(result, slow.plant_machine, slow.plant_bus)
    assert metrics["regulation"]["held"]
    # Frozen at the model's values, the adaptive NLP is the fixed one of the same tuning
    # (the preset's with adapt, TUNED_ADAPT, run as plain nmpc): the same run to the
    # solver's rounding (1e-6 V; measured 1e-12 V).
    same = dataclasses.replace(outer.params, adapt=False)
    fixed, _ = _run(dataclasses.replace(slow, nmpc=same), "nmpc")
    np.testing.assert_allclose(result["v_dc"], fixed["v_dc"], rtol=0, atol=1e-6)


def test_adaptation_helps_on_a_mismatched_plant():
    # Case 2 on a plant with L_q +15 % and λ_m −15 % (a hot, differently built machine):
    # without adaptation the tuned preset settles each event in 15–19 ms (its static
    # optimum is the wrong model's); adapting, each within 5 ms, faster than pi-mtpa
    # (9.5, 11.2 ms), and every level ends within 0.1 V of v_ref (the 0.05 V target
    # is measured in docs/robustness.md).
    sc = load_scenario("case2")
    changes = (("L_q", "+15%"), ("lambda_m", "-15%"))
    fixed = _adaptive(sc, changes, adapt=False, integral=False)
    learnt = _adaptive(sc, changes)
    settle = {}
    for name, scenario, controller in (
        ("fixed", fixed, "nmpc-tuned"),
        ("learnt", learnt, "nmpc-tuned"),
        ("pi", fixed, "pi-mtpa"),
    ):
        result, _ = _run(scenario, controller)
        metrics = compute_metrics(result, scenario.plant_machine, scenario.plant_bus)
        settle[name] = [e["settling_time_ms"] for e in metrics["events"]]
        if name == "learnt":
            assert metrics["i_abs_max_A"] <= 1.05 * sc.machine.i_peak
            assert all(abs(lv["v_dc_end_V"] - sc.bus.v_ref) < 0.1 for lv in metrics["levels"])
    assert all(s is not None and s < 5.0 for s in settle["learnt"]), settle
    for k in range(2):
        assert settle["learnt"][k] < settle["fixed"][k]
        assert settle["learnt"][k] < settle["pi"][k]


def test_the_adaptive_nlp_with_the_model_s_values_is_the_paper_s():
    # The NLP with λ_m and L_q as parameters, given the model's values, is the NLP with
    # them as constants: cost and constraints agree at random points (to rounding).
    m, bus = bmw_i3(), load_scenario("case1").bus
    params = NmpcParams(current_lag=6.66e-5, input_reference="static_optimum")
    plain = build_problem(m, bus, params)
    adapt = build_problem(m, bus, dataclasses.replace(params, adapt=True))
    assert adapt.nlp["p"].numel() == 11 and plain.nlp["p"].numel() == 9
    f_plain = ca.Function("f", [plain.nlp["x"], plain.nlp["p"]], [plain.nlp["f"], plain.nlp["g"]])
    f_adapt = ca.Function("f", [adapt.nlp["x"], adapt.nlp["p"]], [adapt.nlp["f"], adapt.nlp["g"]])
    rng = np.random.default_rng(1)
    omega = m.omega_r(7000.0)
    for _ in range(5):
        w = rng.uniform(-200.0, 200.0, plain.n_w) + 540.0 * (rng.random(plain.n_w) > 0.5)
        p = [540.0, 0.01, 80.0, omega, 1.0, -60.0, -130.0, -62.0, -135.0]
        a, b = f_plain(w, p), f_adapt(w, [*p, m.lambda_m, m.L_q])
        assert float(a[0]) == pytest.approx(float(b[0]), rel=1e-12)
        np.testing.assert_allclose(np.asarray(a[1]), np.asarray(b[1]), rtol=1e-12, atol=1e-12)
    assert "adapt" not in plain.data["nmpc"]  # the paper's NLP keeps its solver cache key


def test_what_adaptation_does_not_take_is_refused():
    with pytest.raises(ParameterError, match="embedded"):
        NmpcParams(adapt=True, backend="embedded")
    with pytest.raises(ParameterError, match="adapt"):
        NmpcParams(adapt=1)  # type: ignore[arg-type]
    sc = load_scenario("case1").with_options(model="switching")
    # a dead time the current loop does not model: the estimator cannot take its error off
    with pytest.raises(ParameterError, match="dead_time_comp_s"):
        dataclasses.replace(sc, dead_time=2e-6, nmpc=dataclasses.replace(sc.nmpc, adapt=True))


def test_a_restart_keeps_what_was_learnt_and_a_bad_sample_is_ignored():
    # The board's face of the estimator: a plant with 10 % less magnet flux at 7000 rpm,
    # steady currents; a non-finite sample changes nothing, a restart (after a trip)
    # keeps the estimate and starts the filters again, a reset goes back to the model.
    m = bmw_i3()
    adaptation = Adaptation(m, 25e-6)
    omega, i = m.omega_r(7000.0), (-30.0, -100.0)
    psi = (m.L_d * i[0] + 0.9 * m.lambda_m, m.L_q * i[1])
    v = (m.r_s * i[0] - omega * psi[1], m.r_s * i[1] + omega * psi[0])
    v_dc = 540.0
    d = (2.0 * v[0] / v_dc, 2.0 * v[1] / v_dc)
    for _ in range(2000):
        adaptation.update(i, v_dc, d, omega)
    learnt = adaptation.estimate
    assert learnt[0] == pytest.approx(0.9 * m.lambda_m, rel=1e-9)
    adaptation.update((math.nan, i[1]), v_dc, d, omega)
    adaptation.update(i, math.inf, d, omega)
    assert adaptation.estimate == learnt and adaptation.estimator.excited
    adaptation.restart()
    assert adaptation.estimate == learnt
    adaptation.update(i, v_dc, d, omega)  # the first sample after it fills the filters
    assert adaptation.estimate == pytest.approx(learnt, rel=1e-9)
    adaptation.reset()
    assert adaptation.estimate == (m.lambda_m, m.L_q)


def test_the_current_loop_decouples_with_the_learnt_machine():
    # Case 2 on L_q +15 %, λ_m −15 %, the tuned NMPC adapting, the current loop without
    # its integral action: with the model's decoupling the currents settled 11 A off
    # their references in d (docs/saturation.md); decoupled with the learnt machine the
    # per-axis models hold on the plant, and the currents end on their references
    # within 0.1 A (measured 0.01 A; the bound is the estimate's 0.1 % renewal step
    # times the back-EMF over the loop's gain, well above rounding, far below 11 A).
    sc = _adaptive(load_scenario("case2"), (("L_q", "+15%"), ("lambda_m", "-15%")), integral=False)
    board = make_board(sc, "nmpc-tuned")
    result = run_with(sc, board)
    loop, est = board.current_loop, board._adaptation.estimate
    assert loop._decoupled.lambda_m == pytest.approx(est[0], rel=1e-3)
    assert loop._decoupled.L_q == pytest.approx(est[1], rel=1e-3)
    assert loop._decoupled.L_d == sc.machine.L_d
    for axis in ("d", "q"):
        assert abs(result[f"i_{axis}_ref"][-1] - result[f"i_{axis}"][-1]) < 0.1


def test_given_the_model_s_machine_the_current_loop_is_unchanged():
    # use_machine with the design's own machine (what Adaptation.decouple gives first)
    # leaves every duty as it was, bit for bit: the default stays the paper's loop.
    from pmsg_nmpc.sim.build import make_current_loop

    sc = load_scenario("case1")
    a, b = make_current_loop(sc), make_current_loop(sc)
    b.use_machine(dataclasses.replace(sc.machine))
    omega = sc.machine.omega_r(7000.0)
    rng = np.random.default_rng(3)
    for _ in range(50):
        i = tuple(rng.uniform(-200.0, 0.0, 2))
        ref = tuple(rng.uniform(-200.0, 0.0, 2))
        assert a.step(i, 540.0, omega, ref) == b.step(i, 540.0, omega, ref)
    b.use_machine(dataclasses.replace(sc.machine, lambda_m=0.9 * sc.machine.lambda_m))
    assert a.step(i, 540.0, omega, ref) != b.step(i, 540.0, omega, ref)


def test_the_monte_carlo_draws_the_same_plants_with_and_without_adaptation():
    # sweeps/adaptive_robustness.toml (docs/robustness.md): 50 draws per case, each
    # plant the same in the four runs of its draw (adapt, integral action off/on), the
    # magnets within 20–120 °C and each parameter within ±20 %.
    from pathlib import Path

    from pmsg_nmpc.sweep.run import plan
    from pmsg_nmpc.sweep.spec import load_sweep

    spec = Path(__file__).parents[1] / "sweeps" / "adaptive_robustness.toml"
    points, runs = plan(load_sweep(spec))
    assert len(points) == len(runs) == 400
    plants: dict[tuple, set] = {}
    for p in points:
        sc = p.scenario
        assert 20.0 <= sc.plant_temperature.magnet_C <= 120.0
        for name in ("L_d", "L_q", "r_s"):
            ratio = getattr(sc.plant_machine, name) / getattr(sc.machine, name)
            assert 0.8 <= ratio <= 1.2
        key = (p.params["base"], p.params["sample"] if "sample" in p.params else p.index % 50)
        plants.setdefault(key, set()).add((sc.plant_machine, sc.plant_bus))
        assert sc.controller == "nmpc-tuned"
    assert len(plants) == 100 and all(len(v) == 1 for v in plants.values())


def test_the_monte_carlo_s_capability_class(tmp_path):
    # benchmarks/adaptive_monte_carlo.py counts a draw as beyond capability when a load
    # level exceeds what the plant's own static optimum delivers: the shipped overload
    # (160 kW at 7000 rpm, 142.4 kW deliverable) is beyond, case 2 within; at 140 kW
    # case 2's nominal plant (147.8 kW deliverable at 8000 rpm) is within, the plant with
    # 20 % less magnet flux (136.8 kW) beyond.
    import importlib.util
    from pathlib import Path

    path = Path(__file__).parents[1] / "benchmarks" / "adaptive_monte_carlo.py"
    spec = importlib.util.spec_from_file_location("adaptive_monte_carlo", path)
    assert spec is not None and spec.loader is not None
    mc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mc)
    assert not mc.within_capability(load_scenario("faults/overload_beyond_capability"))
    case2 = load_scenario("case2")
    assert mc.within_capability(case2)
    weak = dataclasses.replace(case2, plant_machine_changes=(("lambda_m", "-20%"),))
    assert mc.within_capability(weak)
    text = (files("pmsg_nmpc.sim") / "scenarios" / "case2.toml").read_text()
    assert "bus_power_kw = 81.0" in text
    f = tmp_path / "heavy.toml"
    f.write_text(text.replace("bus_power_kw = 81.0", "bus_power_kw = 140.0"))
    heavy = dataclasses.replace(load_scenario(f), plant_machine_changes=(("lambda_m", "-20%"),))
    assert mc.within_capability(dataclasses.replace(heavy, plant_machine_changes=()))
    assert not mc.within_capability(heavy)


# --- the tuned preset with adapt: the voltage reserve, the integral's restart, the
# references in force under the load feed-forward (docs/robustness.md) ---


def test_with_adapt_the_tuned_preset_rests_inside_the_voltage_limit():
    # u° of case 2's 81 kW (8000 rpm, on the ellipse): with the preset's reserve it lies
    # on the ellipse of 0.92 v_dc (to the table's Newton tolerance, 1e-6 relative),
    # and costs at most 4 % more current than the full ellipse's optimum (measured
    # 3.5 %: 229.2 A against 221.5 A). Where the reserve's ellipse cannot deliver the
    # load, or near the current limit, u° is the full ellipse's optimum, bit for bit.
    # Without adapt the preset has no reserve: the fixed preset's u° is unchanged.
    from pmsg_nmpc.control.nmpc.controller import Nmpc
    from pmsg_nmpc.control.nmpc.formulation import TUNED, TUNED_ADAPT, tuned_params

    sc = load_scenario("case2")
    m, bus = sc.machine, sc.bus
    lag = 6.66e-5
    adaptive = tuned_params(NmpcParams(adapt=True), lag)
    assert adaptive.voltage_reserve == TUNED_ADAPT["voltage_reserve"] == 0.08
    assert adaptive.Q_diag == TUNED_ADAPT["Q_diag"]
    fixed = tuned_params(NmpcParams(), lag)
    assert fixed.voltage_reserve is None and fixed.Q_diag == TUNED["Q_diag"]
    mine = tuned_params(NmpcParams(adapt=True, voltage_reserve=0.03), lag)
    assert mine.voltage_reserve == 0.03  # a reserve of the scenario's own is kept
    with pytest.raises(ParameterError, match="voltage_reserve"):
        NmpcParams(voltage_reserve=0.5)
    omega, v_dc = m.omega_r(8000.0), bus.v_ref
    rested = Nmpc(m, bus, adaptive)
    full = Nmpc(m, bus, dataclasses.replace(adaptive, voltage_reserve=0.0))

    def point(nmpc, power):
        i_load = (power - v_dc**2 / bus.R) / v_dc
        return nmpc._static_point((v_dc, 0.0, i_load, omega))

    i_d, i_q, bound = point(rested, 81e3)
    radius = math.hypot(m.L_q * i_q, m.L_d * i_d + m.lambda_m) * omega
    assert radius == pytest.approx(0.92 * 0.5 * v_dc, rel=1e-6)
    assert not bound  # inside the NLP's ellipse
    d_full, q_full, bound_full = point(full, 81e3)
    assert bound_full
    assert math.hypot(d_full, q_full) < math.hypot(i_d, i_q) <= 1.04 * math.hypot(d_full, q_full)
    # Near the current limit the reserve fades out: none where the full optimum takes
    # 0.9 I_peak or more (145 kW: 391.7 A), half of it at 0.8 I_peak (120 kW: 320.6 A,
    # so between the two ellipses).
    assert point(rested, 145e3) == point(full, 145e3)
    d_120, q_120, _ = point(rested, 120e3)
    radius = math.hypot(m.L_q * q_120, m.L_d * d_120 + m.lambda_m) * omega / (0.5 * v_dc)
    assert 0.92 < radius < 0.975
    assert point(rested, 34e3) == point(full, 34e3)  # inside both: MTPA


def _drop_overshoot_and_end(sc: Scenario):
    result, _ = _run(sc)
    metrics = compute_metrics(result, sc.plant_machine, sc.plant_bus)
    t, v = np.asarray(result["t"]), np.asarray(result["v_dc"])
    ends = []
    for lv in metrics["levels"]:  # the benchmark's end error: the last 1 ms's mean
        window = (t > lv["t_end_s"] - 1e-3) & (t <= lv["t_end_s"])
        ends.append(abs(float(np.mean(v[window])) - sc.bus.v_ref))
    return metrics["events"][1]["v_dc_dev_max_V"], max(ends), metrics


def test_the_reserve_takes_the_currents_off_the_limit_on_a_load_drop():
    # Case 2 with 20 % less magnet flux, the tuned NMPC adapting: resting on the plant's
    # real voltage limit at 81 kW, its 81 -> 34 kW drop overshot 42.8 V (the currents
    # had no voltage to leave the limit with); with the preset's 8 % reserve 28.1 V
    # (measured), below the 32.6 V of the best PI there. Asserted: at least 10 V less
    # (the measured gap is 14.7 V; the bus capacitor's 1 mF makes 1 V ≈ 0.55 J), every
    # level ending within the benchmark's 0.05 V, |i| within 1.05 I_peak.
    sc = _adaptive(load_scenario("case2"), (("lambda_m", "-20%"),))
    rested, end, metrics = _drop_overshoot_and_end(sc)
    on_limit, _, _ = _drop_overshoot_and_end(
        dataclasses.replace(sc, nmpc=dataclasses.replace(sc.nmpc, voltage_reserve=0.0))
    )
    assert rested < on_limit - 10.0, (rested, on_limit)
    assert end <= 0.05
    assert metrics["i_abs_max_A"] <= 1.05 * sc.machine.i_peak


class _Estimates:
    """An estimator's face for the NMPC: the model's values, learning or frozen."""

    def __init__(self, machine, excited: bool) -> None:
        self.estimate = (machine.lambda_m, machine.L_q)
        self.estimator = dataclasses.make_dataclass("E", [("excited", bool)])(excited)


def test_the_integral_restarts_when_the_estimator_learns_again():
    # With adapt and u° at the static optimum, e_int starts again from 0 at the first
    # step the estimator learns after a freeze (the currents steady at a new operating
    # point: what e_int holds then is the event's own dip integrated), and only then:
    # not while it learns on, not while frozen, not at the estimator's first learning
    # after a start. The fixed preset (no adapt) never restarts.
    from pmsg_nmpc.control.nmpc.controller import Nmpc
    from pmsg_nmpc.control.nmpc.formulation import tuned_params

    sc = load_scenario("case1")
    m, bus = sc.machine, sc.bus
    nmpc = Nmpc(m, bus, tuned_params(NmpcParams(adapt=True), 6.66e-5))
    est = _Estimates(m, excited=True)
    nmpc.use_estimates(est)  # type: ignore[arg-type]
    omega, i_load = m.omega_r(7000.0), 43.5e3 / 540.0
    e_before = []
    for excited in (True, True, False, False, True, True):
        est.estimator.excited = excited
        nmpc.e_int = 1e-3  # as after a dip
        nmpc.step(530.0, i_load, omega)
        e_before.append(nmpc.e_int)
    # a restart leaves only this step's own integration, T_s (v* - v_dc) = 5e-3 V·s
    restarted = [abs(e - 0.5e-3 * 10.0) < 1e-12 for e in e_before]
    assert restarted == [False, False, False, False, True, False]


def test_under_the_load_observer_the_transient_starts_from_the_references_in_force():
    # No load-current sensor (the observer and its feed-forward, case 1, λ_m 20 % low).
    # Between outer steps the feed-forward has already moved the references; the
    # adaptive preset's transient model starts from those, and its first step after the
    # load step no longer asks for the energy of a current step already made: dip
    # 19.7 V from the last step's own references, 18.8 V from the ones in force, the
    # feed-forward in q alone (measured). And it gives the feed-forward the slope of its
    # static optimum, along which a load increase goes (d and q): 16.1 V (measured).
    # Asserted: at least 0.5 V and 1.5 V less.
    from pmsg_nmpc.control.nmpc.controller import Nmpc

    base = dataclasses.replace(load_scenario("case1"), load_measured=False)
    sc = _adaptive(base, (("lambda_m", "-20%"),))

    def dip(board) -> float:
        metrics = compute_metrics(run_with(sc, board), sc.plant_machine, sc.plant_bus)
        return metrics["events"][0]["v_dc_dev_max_V"]

    board = make_board(sc, "nmpc-tuned")
    assert board.outer.feedforward is board.load_feedforward is not None
    along = dip(board)
    in_q = make_board(sc, "nmpc-tuned")
    in_q.outer._optimum_slope = lambda p, point: None  # the feed-forward in q alone
    in_force = dip(in_q)
    own = make_board(sc, "nmpc-tuned")
    own.outer.feedforward = None  # the last step's own references, as before
    before = dip(own)
    assert in_force < before - 0.5, (in_force, before)
    assert along < in_force - 1.5, (along, in_force)
    paper = make_board(base, "nmpc")  # u° = 0: the paper's NMPC keeps its feed-forward
    assert isinstance(paper.outer, Nmpc) and paper.outer.feedforward is None


def test_the_fixed_tuned_preset_under_the_load_observer_beats_the_pi():
    # faults/unmeasured_load (case 1 on the model's machine, no load-current sensor): the
    # tuned preset without adapt takes the same hook (references in force, the optimum's
    # slope): dip 17.1 -> 15.2 V, settling 1.13 -> 1.48 ms, against pi-mtpa's 16.7 V,
    # 1.75 ms (measured). Asserted: 1 V less than without the hook, and a smaller dip and
    # a faster settling than pi-mtpa's.
    sc = load_scenario("faults/unmeasured_load")

    def event(board) -> dict:
        metrics = compute_metrics(run_with(sc, board), sc.plant_machine, sc.plant_bus)
        return metrics["events"][0]

    board = make_board(sc, "nmpc-tuned")
    assert board.outer.feedforward is board.load_feedforward is not None
    hooked = event(board)
    plain_board = make_board(sc, "nmpc-tuned")
    plain_board.outer.feedforward = None
    plain_board.outer._optimum_slope = lambda p, point: None
    plain = event(plain_board)
    pi = event(make_board(sc, "pi-mtpa"))
    assert hooked["v_dc_dev_max_V"] < plain["v_dc_dev_max_V"] - 1.0, (hooked, plain)
    assert hooked["v_dc_dev_max_V"] < pi["v_dc_dev_max_V"], (hooked, pi)
    assert hooked["settling_time_ms"] < pi["settling_time_ms"], (hooked, pi)


def test_the_feed_forward_along_a_direction():
    # LoadFeedforward.use_direction: a load increase along the direction (A/W), within
    # the current circle; a decrease in q alone, as without a direction (exactly).
    from pmsg_nmpc.control.load_observer import LoadFeedforward

    m = bmw_i3()
    omega, v_dc, ref = m.omega_r(7000.0), 540.0, (-60.0, -130.0)
    along, plain = LoadFeedforward(m), LoadFeedforward(m)
    for ff in (along, plain):
        ff.latch(80.0, ref[0], omega)
    along.use_direction((-1e-3, -2e-3))
    d_rise = along.reference(ref, 80.0 + 10.0 / v_dc, v_dc)  # 10 W more
    assert d_rise == pytest.approx((-60.01, -130.02), abs=1e-12)
    assert along.reference(ref, 70.0, v_dc) == plain.reference(ref, 70.0, v_dc)
    far = along.reference(ref, 80.0 + 1e6 / v_dc, v_dc)  # beyond the circle
    assert math.hypot(*far) == pytest.approx(m.i_peak, rel=1e-12)
    along.use_direction((math.nan, 0.0))  # not finite: in q alone
    assert along.reference(ref, 90.0, v_dc) == plain.reference(ref, 90.0, v_dc)


# --- the d weight with adapt: R_d scaled by the d current's stored energy per watt ---


def test_the_d_weight_follows_the_stored_energy_per_watt():
    # d_weight_share against the ratio computed here independently (the power's slopes
    # by central differences of steady_power_to_bus, to 1e-7 relative): on case 1's load
    # increase (7000 rpm, 43.5 -> 62.25 kW) a watt through i_d stores about a third of
    # what it stores through i_q, so R_d is ρ³ ≈ 0.04 of R_q; at case 2's 81 kW point
    # (8000 rpm, deep in flux weakening) a watt stores more through i_d: R_d stays R_q.
    # With the bus 1 % above v* (a surplus) R_d itself, half way at 0.5 %; with i_d = 0
    # (ρ = 0) the floor.
    from pmsg_nmpc.control.nmpc.formulation import D_WEIGHT_FLOOR, d_weight_share
    from pmsg_nmpc.plant.bus import steady_power_to_bus

    m = bmw_i3()

    def power(point, omega):
        return steady_power_to_bus(point[0], point[1], omega, m)

    def rho(point, omega):
        h = 1e-3
        slope = [
            (
                power([point[i] + h * (i == k) for i in range(2)], omega)
                - power([point[i] - h * (i == k) for i in range(2)], omega)
            )
            / (2 * h)
            for k in range(2)
        ]
        return m.L_d * abs(point[0]) * abs(slope[1]) / (m.L_q * abs(point[1]) * abs(slope[0]))

    def share(u_rest, before, omega, v_dc=540.0):
        return float(ca.evalf(d_weight_share(u_rest, before, omega, m, v_dc, 540.0)))

    case1 = m.omega_r(7000.0)
    u_rest, before = (-93.2, -177.2), (-59.8, -133.9)
    assert power(u_rest, case1) > power(before, case1) + 1e4  # a load increase
    expected = max(rho(u_rest, case1), rho(before, case1))
    assert 0.2 < expected < 0.5  # the d current is the cheaper way to more power here
    assert share(u_rest, before, case1) == pytest.approx(expected**3, rel=1e-6)
    assert share(u_rest, before, case1, 546.0) == 1.0
    half = share(u_rest, before, case1, 542.7)
    assert half == pytest.approx(0.5 * (1.0 + expected**3), rel=1e-6)
    case2 = m.omega_r(8000.0)
    assert rho((-170.0, -153.0), case2) > 1.0
    assert share((-170.0, -153.0), (-26.0, -89.0), case2) == 1.0
    assert share((0.0, -50.0), (0.0, 0.0), case1) == D_WEIGHT_FLOOR  # i_d = 0: ρ = 0
    with pytest.raises(ParameterError, match="embedded"):
        NmpcParams(input_reference="static_optimum_energy", backend="embedded")


def test_with_adapt_the_first_step_takes_the_cheaper_d_current():
    # Case 1 on a plant with L_d 20 % low (the L_d error is not learnt at one operating
    # point): with R_d = R_q about u° the adaptive preset dipped 6.83 V against the best
    # PI's 6.50 V (pi-mtpa, neither adaptation nor the current loop's integral action, the
    # best of the four in benchmarks/adaptive_robustness.py; measured). With R_d scaled
    # by the stored energy per watt the first step takes more i_d and less i_q and the
    # adaptive preset is ahead on both (measured 6.42 V, 0.23 ms against 6.50 V,
    # 0.68 ms). Asserted: a smaller dip and a faster settling than each of the four PIs,
    # and a smaller dip than the same preset with R_d = R_q.
    from pmsg_nmpc.control.nmpc import formulation

    base = load_scenario("case1")
    changes = (("L_d", "-20%"),)

    def event(sc: Scenario, controller: str) -> dict:
        result, _ = _run(sc, controller)
        return compute_metrics(result, sc.plant_machine, sc.plant_bus)["events"][0]

    adaptive = event(_adaptive(base, changes), "nmpc-tuned")
    for pi_adapt in (False, True):
        for integral in (False, True):
            sc = _adaptive(base, changes, adapt=False, integral=integral)
            sc = dataclasses.replace(sc, pi=dataclasses.replace(sc.pi, adapt=pi_adapt))
            pi = event(sc, "pi-mtpa")
            assert adaptive["v_dc_dev_max_V"] < pi["v_dc_dev_max_V"], (adaptive, pi)
            assert adaptive["settling_time_ms"] < pi["settling_time_ms"], (adaptive, pi)
    preset = dict(formulation.TUNED_ADAPT)
    try:
        formulation.TUNED_ADAPT["input_reference"] = "static_optimum"
        constant = event(_adaptive(base, changes), "nmpc-tuned")
    finally:
        formulation.TUNED_ADAPT.clear()
        formulation.TUNED_ADAPT.update(preset)
    assert adaptive["v_dc_dev_max_V"] < constant["v_dc_dev_max_V"] - 0.2, (adaptive, constant)
