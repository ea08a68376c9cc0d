"""The bridge's device conduction drops (``device_drop_V``, ``device_resistance_ohm``) on
the switching model, and their compensation in the current loop
(``[current_loop] device_drop_comp_V``)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from pmsg_nmpc import load_scenario, run_scenario
from pmsg_nmpc.control.current_loop import CurrentController, CurrentLoopParams
from pmsg_nmpc.control.current_loop.controller import device_drop_gain
from pmsg_nmpc.frames import abc_to_dq0, dq0_to_abc
from pmsg_nmpc.native import kernels
from pmsg_nmpc.params import BusParams, ParameterError, bmw_i3
from pmsg_nmpc.plant.switching import DEVICE_KNEE_A, SwitchingPlant
from pmsg_nmpc.sim.build import design_current_loop

MACHINE = bmw_i3()
OMEGA = MACHINE.omega_r(7000.0)
T_SW = 25e-6
# Of the order of a 750 V automotive IGBT module's conduction data (v_ce0 / v_f0 about
# 0.8-1.0 V, slope resistance 1-2 mΩ): values for the tests, not a device's data sheet.
V_0, R_ON = 0.9, 1.5e-3
DUTIES = [(-0.30, 0.55), (-0.32, 0.57), (-0.28, 0.60), (-0.35, 0.50), (-0.30, 0.55)] * 4


def reference_rhs(t, x, s_abc, theta0, omega, bus, load):
    """The plant with drops written independently in the abc frame: each pole at
    S_x v_dc/2 less its device's drop, the machine's dq voltages by the frames module."""
    v, i_d, i_q = x
    theta = theta0 + omega * t
    i_abc = dq0_to_abc([i_d, i_q, 0.0], theta)
    drop = V_0 * np.tanh(i_abc / DEVICE_KNEE_A) + R_ON * i_abc
    v_abc = (2.0 * np.asarray(s_abc) - 1.0) * v / 2.0 - drop
    v_d, v_q, _ = abc_to_dq0(v_abc, theta)
    m = MACHINE
    di_d = (-m.r_s * i_d + omega * m.L_q * i_q + v_d) / m.L_d
    di_q = (-m.r_s * i_q - omega * m.L_d * i_d - omega * m.lambda_m + v_q) / m.L_q
    dv = (-float(np.dot(s_abc, i_abc)) - v / bus.R - load(v)) / bus.C
    return [dv, di_d, di_q]


def periods(plant, x0, theta0, load, record=False):
    x = np.array(x0, dtype=float)
    theta = theta0
    if record:
        plant.start_recording(0.0)
    for d in DUTIES:
        x = plant.advance(x, d, theta, OMEGA, load, T_SW)
        theta += OMEGA * T_SW
    return x, (plant.stop_recording() if record else None)


def test_the_drops_match_an_independent_abc_model():
    # 20 carrier periods from case 1's first operating point, every switching interval
    # integrated by scipy (DOP853, rtol 1e-11) from the plant's recorded switch states.
    # Tolerance 0.05 A / 0.05 V: the tanh's 1 A knee is passed within one RK4 step (6.25 µs)
    # at each zero crossing, which costs the plant ≈ 0.007 A per crossing (0.014 A
    # measured here; 4.5e-4 A with 16 times smaller steps); the drops themselves move
    # i_d by ≈ 12 A over these periods, checked so that the test sees them.
    bus = BusParams()
    theta0 = 0.4

    def load(v):
        return v / 6.7

    x0 = (540.0, -62.0, -135.3)
    plant = SwitchingPlant(MACHINE, bus, device_drop=V_0, device_resistance=R_ON)
    end, rec = periods(plant, x0, theta0, load, record=True)
    wf = rec.waveform
    x = np.array(x0)
    for k in range(len(wf.t) - 1):
        s_abc = (wf.s_a[k], wf.s_b[k], wf.s_c[k])
        x = solve_ivp(
            reference_rhs,
            (wf.t[k], wf.t[k + 1]),
            x,
            method="DOP853",
            rtol=1e-11,
            atol=1e-9,
            args=(s_abc, theta0, OMEGA, bus, load),
        ).y[:, -1]
    np.testing.assert_allclose(end, x, atol=0.05)
    ideal, _ = periods(SwitchingPlant(MACHINE, bus), x0, theta0, load)
    assert abs(end[1] - ideal[1]) > 5.0


@pytest.mark.skipif(kernels.library() is None, reason="no C compiler")
@pytest.mark.parametrize("dead_time", [0.0, 3e-6])
def test_the_compiled_period_is_its_python_reference_with_drops(dead_time):
    def load(v):
        return v / 6.7

    plants = [
        SwitchingPlant(
            MACHINE, BusParams(), dead_time=dead_time, device_drop=V_0, device_resistance=R_ON
        )
        for _ in range(2)
    ]
    plants[0]._advance_c = None  # the Python reference
    assert plants[1]._advance_c is not None
    a, _ = periods(plants[0], (540.0, -62.0, -135.3), 0.4, load)
    b, _ = periods(plants[1], (540.0, -62.0, -135.3), 0.4, load)
    np.testing.assert_array_equal(a, b)  # the same operations in the same order


@pytest.mark.parametrize("key", ["device_drop", "device_resistance"])
def test_drops_are_refused_where_they_would_do_nothing_or_are_negative(key):
    with pytest.raises(ParameterError, match=f"{key}_"):
        load_scenario("case1").with_options(**{key: 1e-3})  # averaged model
    with pytest.raises(ParameterError, match=key):
        load_scenario("faults/dead_time_3us").with_options(**{key: -1.0})
    with pytest.raises(ParameterError, match="device_drop_comp_V"):
        CurrentLoopParams(device_drop_comp_V=math.nan)
    sc = load_scenario("case1")
    with pytest.raises(ParameterError, match="device_drop_comp_V"):
        dataclasses.replace(
            sc, current_loop=dataclasses.replace(sc.current_loop, device_drop_comp_V=1.0)
        )


def test_the_compensation_adds_the_drop_over_half_the_bus():
    # drop_comp = (2/3) v_0; per phase v_0/(v_dc/2) of duty, on top of the dead time's.
    assert device_drop_gain(CurrentLoopParams(device_drop_comp_V=0.9)) == 0.6
    both = CurrentController(
        design_current_loop(
            MACHINE, CurrentLoopParams(dead_time_comp_s=3e-6, device_drop_comp_V=0.9)
        )
    )
    dead = CurrentController(design_current_loop(MACHINE, CurrentLoopParams(dead_time_comp_s=3e-6)))
    i, theta, half_vdc = (-60.0, -160.0), 0.3, 270.0
    c_both = both._compensation_duty(i, theta, half_vdc)
    c_dead = dead._compensation_duty(i, theta, half_vdc)
    scale = (2.0 * 3e-6 / 25e-6 + 0.9 / half_vdc) / (2.0 * 3e-6 / 25e-6)
    assert c_both == pytest.approx(tuple(scale * c for c in c_dead), rel=1e-12)


@pytest.mark.skipif(kernels.library() is None, reason="no C compiler")
@pytest.mark.parametrize(
    "params",
    [
        CurrentLoopParams(device_drop_comp_V=0.9),
        CurrentLoopParams(dead_time_comp_s=3e-6, device_drop_comp_V=1.2, integral_action=True),
    ],
)
def test_the_c_law_compensates_the_drop_as_its_python_reference(monkeypatch, params):
    design = design_current_loop(MACHINE, params)
    monkeypatch.setenv("PMSG_NMPC_COMPILED", "0")
    reference = CurrentController(design)
    monkeypatch.setenv("PMSG_NMPC_COMPILED", "1")
    fast = CurrentController(design)
    assert reference._step_c is None and fast._step_c is not None
    rng = np.random.default_rng(5)
    for k in range(300):
        scale = 8.0 if k % 3 == 0 else 200.0  # inside the blend band and far outside it
        i_dq = tuple(rng.uniform(-scale, scale, 2))
        ref = tuple(np.add(i_dq, rng.uniform(-5, 5, 2)))
        v_dc = float(rng.choice([300.0, 540.0, 700.0]))
        omega = float(rng.choice([1000.0, 4398.0]))
        theta = float(rng.uniform(0.0, 2.0 * math.pi))
        a = reference.step(i_dq, v_dc, omega, ref, theta)
        b = fast.step(i_dq, v_dc, omega, ref, theta)
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12)


def _steady_error(comp_V: float) -> tuple[float, float]:
    """Mean i - i* (A) over 30-35 ms of case 1's first level (43.5 kW, 7000 rpm) on the
    switching model with the drops, no dead time."""
    sc = load_scenario("faults/dead_time_3us").with_options(
        duration=0.035, dead_time=0.0, device_drop=V_0, device_resistance=R_ON
    )
    sc = dataclasses.replace(
        sc, current_loop=dataclasses.replace(sc.current_loop, device_drop_comp_V=comp_V)
    )
    r = run_scenario(sc, "nmpc")
    w = (r["t"] >= 0.030) & (r["t"] < 0.035)
    return (
        float(np.mean(r["i_d"][w] - r["i_d_ref"][w])),
        float(np.mean(r["i_q"][w] - r["i_q_ref"][w])),
    )


def test_the_compensated_drop_leaves_a_fraction_of_its_error():
    # Uncompensated the drops leave ≈ (0.6, 0.3) A; compensated (v_0 only: r_on is a
    # resistance the design does not know) ≈ (0.16, 0.07) A, docs/current_loop.md. Held:
    # the d error falls at least threefold and both stay within the 1 A goal.
    before = _steady_error(0.0)
    after = _steady_error(V_0)
    assert before[0] > 0.4
    assert abs(after[0]) < before[0] / 3.0 and abs(after[1]) < 0.2
    assert abs(after[0]) < 1.0 and abs(after[1]) < 1.0


@pytest.mark.skipif(kernels.find_compiler() is None, reason="needs a C compiler")
def test_the_exported_c_board_compensates_the_drop_as_the_python_board(tmp_path):
    # The gain the exporter bakes (drop_comp) and the law the C board compiles: the same
    # duties as the Python board at every sample, to 1e-9 (tests/test_export_c.py's
    # tolerance, for the same reasons), with the drop and the dead time compensated.
    from pmsg_nmpc.export.board import CBoard, reference_board
    from pmsg_nmpc.export.c_library import compile_shared, export_c
    from pmsg_nmpc.sim.build import run_with

    sc = load_scenario("faults/dead_time_3us").with_options(
        duration=0.01, device_drop=V_0, device_resistance=R_ON
    )
    sc = dataclasses.replace(
        sc,
        current_loop=dataclasses.replace(
            sc.current_loop, dead_time_comp_s=3e-6, device_drop_comp_V=V_0
        ),
    )
    export_c(sc, tmp_path, example=False)
    assert ".drop_comp = " in (tmp_path / "ctrl_params.h").read_text()
    library = compile_shared(tmp_path, tmp_path / "libctrl.so", extra=("-O0",))
    py, c = run_with(sc, reference_board(sc)), run_with(sc, CBoard(library, sc))
    assert py.data.shape == c.data.shape and len(py.data) > 0
    for column in ("d_d", "d_q"):
        assert float(np.max(np.abs(py[column] - c[column]))) <= 1e-9
    # and the drop's compensation is in those duties
    off = dataclasses.replace(
        sc, current_loop=dataclasses.replace(sc.current_loop, device_drop_comp_V=0.0)
    )
    plain = run_with(off, reference_board(off))
    assert float(np.max(np.abs(plain["d_d"] - py["d_d"]))) > 1e-3
