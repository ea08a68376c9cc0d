"""Dead-time compensation in the current loop (``[current_loop] dead_time_comp_s``).

The law adds the bridge's dead-time error per phase, t_d/T_s of v_dc against the sign of
the phase current at each of its two PWM edges (blended linearly to zero within
``dead_time_comp_band_A``; the current there predicted with the rotation and the PWM
ripple), and the board samples t_d/2 after the carrier peak, where the ripple's mean
lies with the dead time. Checked here: the C law (current_law.h) against its Python
reference with the compensation on, the compensation's size and blend, the edge currents
against the switching plant's, the sample against the period means, and the closed loop
on the switching model, where it must remove the steady-state current error the dead
time causes.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from pmsg_nmpc import load_scenario, run_scenario
from pmsg_nmpc.control.current_loop import CurrentController, CurrentLoopParams
from pmsg_nmpc.control.current_loop.controller import dead_time_gains
from pmsg_nmpc.native import kernels
from pmsg_nmpc.params import ParameterError, bmw_i3
from pmsg_nmpc.sim.build import design_current_loop


def test_the_compensation_is_the_average_error_of_the_dead_time():
    # A phase loses t_d/T_s of v_dc against its current's sign: 2 t_d/T_s of duty (over
    # v_dc/2); the law's gain holds Park's 2/3 as well.
    comp, band = dead_time_gains(CurrentLoopParams(dead_time_comp_s=3e-6))
    assert comp == pytest.approx(2.0 / 3.0 * 2.0 * 3e-6 / 25e-6, rel=1e-15)
    assert band == 10.0
    assert dead_time_gains(CurrentLoopParams()) == (0.0, 10.0)  # off by default
    controller = CurrentController(
        design_current_loop(bmw_i3(), CurrentLoopParams(dead_time_comp_s=3e-6))
    )
    per_phase = 2.0 * 3e-6 / 25e-6
    i = (-60.0, -160.0)
    # Without the PWM ripple (it scales with the bus voltage: a bus of 2 nV here) and at
    # standstill the law is the sign of each phase current, the same at both edges.
    half_vdc = 1e-9
    # At one angle, far from every zero crossing: the dq transform of ±per_phase, the
    # signs of the phase currents i_x = i_d cos θ_x − i_q sin θ_x.
    theta = 0.3
    angles = (theta, theta - 2 * math.pi / 3, theta + 2 * math.pi / 3)
    signs = [math.copysign(1.0, i[0] * math.cos(a) - i[1] * math.sin(a)) for a in angles]
    expected = (
        2 / 3 * per_phase * sum(s * math.cos(a) for s, a in zip(signs, angles, strict=True)),
        -2 / 3 * per_phase * sum(s * math.sin(a) for s, a in zip(signs, angles, strict=True)),
    )
    assert controller._compensation_duty(i, theta, half_vdc) == pytest.approx(expected, rel=1e-12)
    # Over a turn of the rotor its mean is the square waves' fundamental, 4/π of the
    # phase's error, along the current (the dq average error; the 6th harmonic averages
    # out): to 1e-3 with 3600 angles (the band's rounding of the corners, 10 A of 170 A).
    mean = np.mean(
        [controller._compensation_duty(i, t, half_vdc) for t in np.linspace(0, 2 * math.pi, 3600)],
        axis=0,
    )
    unit = np.divide(i, math.hypot(*i))
    assert float(np.dot(mean, unit)) == pytest.approx(4 / math.pi * per_phase, rel=2e-3)
    assert abs(float(unit[0] * mean[1] - unit[1] * mean[0])) < 1e-3 * per_phase
    # Within the band in every phase: linear, per_phase · i / band at any angle.
    for t in (0.0, 1.0, 4.0):
        c = controller._compensation_duty((3.0, -4.0), t, half_vdc)
        assert c == pytest.approx((per_phase * 0.3, -per_phase * 0.4), rel=1e-12)
    assert controller._compensation_duty((0.0, 0.0), 2.0, half_vdc) == (0.0, 0.0)


@pytest.mark.parametrize("bad", [-1e-6, 6.25e-6, math.nan])
def test_a_dead_time_beyond_a_quarter_period_is_refused(bad):
    with pytest.raises(ParameterError, match="dead_time_comp_s"):
        CurrentLoopParams(dead_time_comp_s=bad)
    with pytest.raises(ParameterError, match="dead_time_comp_band_A"):
        CurrentLoopParams(dead_time_comp_band_A=0.0)


@pytest.mark.skipif(kernels.library() is None, reason="no C compiler")
@pytest.mark.parametrize(
    "params",
    [
        CurrentLoopParams(dead_time_comp_s=3e-6),
        CurrentLoopParams(dead_time_comp_s=4e-6, integral_action=True),
        CurrentLoopParams(dead_time_comp_s=2e-6, delay=0),
    ],
)
def test_the_c_law_compensates_as_its_python_reference(monkeypatch, params):
    design = design_current_loop(bmw_i3(), params)
    monkeypatch.setenv("PMSG_NMPC_COMPILED", "0")
    reference = CurrentController(design)
    monkeypatch.setenv("PMSG_NMPC_COMPILED", "1")
    fast = CurrentController(design)
    assert reference._step_c is None and fast._step_c is not None
    rng = np.random.default_rng(2)
    saturated = 0
    for k in range(300):
        # currents inside the blend band (every 3rd sample) and far outside it
        scale = 8.0 if k % 3 == 0 else 200.0
        i_dq = tuple(rng.uniform(-scale, scale, 2))
        far = rng.uniform() < 0.3
        ref = tuple(rng.uniform(-500, 500, 2) if far else np.add(i_dq, rng.uniform(-5, 5, 2)))
        v_dc = float(rng.choice([300.0, 540.0, 700.0]))
        omega = float(rng.choice([0.0, 1000.0, 4398.0]))
        theta = float(rng.uniform(0.0, 2.0 * math.pi))
        a = reference.step(i_dq, v_dc, omega, ref, theta)
        b = fast.step(i_dq, v_dc, omega, ref, theta)
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12)
        assert fast.saturated == reference.saturated
        saturated += reference.saturated
    assert 0 < saturated < 300


def _steady_error(
    name: str, controller: str, comp: float, window=(-5e-3, 0.0), **changes
) -> tuple[float, float]:
    """Mean i_d - i_d*, i_q - i_q* (A) over ``window`` (s; negative: from the run's end)."""
    sc = load_scenario(name).with_options(**changes)
    sc = dataclasses.replace(
        sc, current_loop=dataclasses.replace(sc.current_loop, dead_time_comp_s=comp)
    )
    r = run_scenario(sc, controller)
    t, end = r["t"], r["t"][-1]
    a, b = (end + window[0], end + 1.0) if window[0] < 0 else window
    w = (t >= a) & (t < b)
    return (
        float(np.mean(r["i_d"][w] - r["i_d_ref"][w])),
        float(np.mean(r["i_q"][w] - r["i_q_ref"][w])),
    )


# The goal: the currents within 1 A of their references in steady state (the mean over
# 5 ms: the 6th harmonic of the error the compensation leaves, ±3-6 A of i_d, averages
# out), measured as in docs/current_loop.md.


@pytest.mark.parametrize("controller", ["nmpc", "pi-mtpa"])
@pytest.mark.parametrize(
    ("t_d", "windows"),
    [(t_d, ((0.035, 0.04), (-5e-3, 0.0))) for t_d in (1e-6, 2e-6, 3e-6)],
)
def test_a_compensated_1_to_3us_dead_time_leaves_no_steady_error(controller, t_d, windows):
    # case 1 on the switching model (43.5 kW before 40 ms, 62.25 kW at the end), both
    # levels (at 62.25 kW 2 µs and 3 µs leave 0.41 and 0.37 A on d as measured,
    # docs/current_loop.md: the margin is 0.59 A). Uncompensated 1 µs leaves ≈ 11 A on d
    # and 6 A on q, 3 µs three times that.
    name = "faults/dead_time_3us"
    before = _steady_error(name, controller, 0.0, dead_time=t_d)
    assert before[0] > 5.0e6 * t_d and before[1] > 3.0e6 * t_d
    for window in windows:
        after = _steady_error(name, controller, t_d, window, dead_time=t_d)
        assert abs(after[0]) < 1.0 and abs(after[1]) < 1.0, (window, after)


@pytest.mark.parametrize("controller", ["nmpc", "nmpc-tuned", "pi-mtpa"])
def test_a_compensated_4us_dead_time_leaves_no_steady_error(controller):
    # The shipped ramp-down (4 µs, 9000 → 5000 rpm, 43.5 kW): ≈ 36 A (d) and 26 A (q) off
    # uncompensated; compensated within 1 A.
    name = "faults/dead_time_4us_ramp_down"
    before = _steady_error(name, controller, 0.0)
    after = _steady_error(name, controller, 4e-6)
    assert before[0] > 25.0 and before[1] > 20.0
    assert abs(after[0]) < 1.0 and abs(after[1]) < 1.0


def test_the_sample_lies_at_the_ripple_centre():
    # With dead_time_comp_s the board samples t_d/2 after the carrier peak: every pulse is
    # centred t_d/2 late, and so is the ripple's mean. The carrier peak's samples were
    # (2.3-2.5, 0.55-0.73) A above the carrier periods' mean currents at 3 µs; here
    # within 0.5 A on d and q (measured 0.15-0.32 A; with no dead time 0.3 A: the
    # rotation within a period), the mean of each period integrated over its switching
    # intervals (straight lines between them) against the recorded sample.
    sc = load_scenario("faults/dead_time_3us").with_options(duration=0.02)
    sc = dataclasses.replace(
        sc, current_loop=dataclasses.replace(sc.current_loop, dead_time_comp_s=3e-6)
    )
    r = run_scenario(sc, "nmpc")
    wf, T = r.switching.waveform, sc.current_loop.T_s
    starts = r["t"][(r["t"] >= wf.t[0]) & (r["t"] < wf.t[-1] - T)]
    assert len(starts) > 100
    for name in ("i_d", "i_q"):
        y, offsets = getattr(wf, name), []
        for t0 in starts:
            w = (wf.t >= t0 - 1e-12) & (wf.t <= t0 + T + 1e-12)
            mean = np.trapezoid(y[w], wf.t[w]) / T
            offsets.append(float(r[name][np.searchsorted(r["t"], t0 - 1e-12)]) - mean)
        assert abs(np.mean(offsets)) < 0.5, (name, np.mean(offsets))


def test_the_law_predicts_what_the_dead_time_takes_at_the_edges():
    # The compensation from the law's prediction of the phase currents at the commanded
    # edges (the rotation, the PWM ripple from L_d, L_q, ω, the pulses t_d/2 late) against
    # the one from the switching plant's true currents there, each edge weighted by what
    # the bridge can lose (t_d, or a pulse shorter than t_d whole) and taken into dq at
    # the rotor's angle where it is lost: one period of a 3 µs
    # bridge from the 62.25 kW point at 7000 rpm and from one at |d| = 0.93, the law
    # given the sample at t_d/2, at 180 angles each. Over the turn (what the loop's steady
    # state sees) the mean is within 0.03 of a phase's duty loss on each axis (measured
    # 0.015), where the sign at the modulation angle alone is 0.13-0.22 off; and the rms
    # (0.04-0.10) is below half of the sign's (0.15-0.24): a single angle may still miss
    # a sign near the band's edge (up to 0.47).
    from pmsg_nmpc.plant.machine import steady_state_voltage
    from pmsg_nmpc.plant.switching import SwitchingPlant

    machine, t_d, T = bmw_i3(), 3e-6, 25e-6
    law = CurrentController(design_current_loop(machine, CurrentLoopParams(dead_time_comp_s=t_d)))
    per_phase, band, omega = 2.0 * t_d / T, 10.0, machine.omega_r(7000.0)
    bus = dataclasses.replace(load_scenario("case1").bus, C=10.0)
    for i_dq in ((-93.5, -174.9), (0.0, -160.0)):
        v = steady_state_voltage(*i_dq, omega, machine)
        d = (2.0 * v[0] / 540.0, 2.0 * v[1] / 540.0)
        plant = SwitchingPlant(machine, bus, dead_time=t_d)
        plant.sample_delay = 0.5 * t_d
        errors: dict[str, list] = {"new": [], "old": []}
        for theta in np.linspace(0.0, 2.0 * math.pi, 180, endpoint=False):
            plant.carried = [-1.0, -1.0, -1.0]
            plant.start_recording(0.0)
            plant.advance(np.array([540.0, *i_dq]), d, theta, omega, lambda v: 0.0, T)
            wf = plant.stop_recording().waveform
            mid = theta + 0.5 * omega * T
            true = np.zeros(2)
            for x, i_x in enumerate((wf.i_a, wf.i_b, wf.i_c)):
                a = mid - x * 2.0 * math.pi / 3.0
                d_x = d[0] * math.cos(a) - d[1] * math.sin(a)
                t_r = (1.0 - d_x) * T / 4.0
                rise, fall = (np.interp(t, wf.t, i_x) / band for t in (t_r, T - t_r))
                w_h, w_l = (min(1.0, (1.0 + s * d_x) * T / (2.0 * t_d)) for s in (1, -1))
                lost_r = 0.5 * w_h * (1 + np.clip(rise, -1, 1))
                lost_f = -0.5 * w_l * (1 - np.clip(fall, -1, 1))
                # each in dq at the rotor's angle where it is lost, t_d/2 after its edge
                for lost, t in ((lost_r, t_r), (lost_f, T - t_r)):
                    b = a + omega * (t + 0.5 * t_d - 0.5 * T)
                    true += lost * np.array([math.cos(b), -math.sin(b)])
            true *= 2.0 / 3.0 * per_phase
            new = law._compensation_duty(plant.sample[1:], mid + 0.5 * omega * t_d, 270.0, d, omega)
            old = law._compensation_duty(i_dq, mid, 270.0)  # ω = 0, d = 0: no ripple
            errors["new"].append(np.subtract(new, true) / per_phase)
            errors["old"].append(np.subtract(old, true) / per_phase)
        new_e, old_e = np.array(errors["new"]), np.array(errors["old"])
        assert np.all(np.abs(new_e.mean(axis=0)) < 0.03), new_e.mean(axis=0)
        assert np.max(np.abs(old_e.mean(axis=0))) > 0.1, old_e.mean(axis=0)
        rms_new, rms_old = (np.sqrt(np.mean(e**2, axis=0)) for e in (new_e, old_e))
        assert np.all(rms_new < 0.5 * rms_old), (rms_new, rms_old)


def test_compensating_on_the_averaged_model_is_refused():
    with pytest.raises(ParameterError, match="dead_time_comp_s"):
        load_scenario("faults/dead_time_4us_ramp_down").with_options(
            model="averaged", dead_time=0.0
        )


@pytest.mark.skipif(kernels.find_compiler() is None, reason="needs a C compiler")
def test_the_exported_c_board_compensates_as_the_python_board(tmp_path):
    # The gains the exporter bakes (dt_comp, dt_band) and the law the C board compiles:
    # the same duties as the Python board at every sample of the compensated ramp-down,
    # to 1e-9 (the tolerance of tests/test_export_c.py, for the same reasons).
    from pmsg_nmpc.export.board import CBoard, reference_board
    from pmsg_nmpc.export.c_library import compile_shared, export_c
    from pmsg_nmpc.sim.build import run_with

    sc = load_scenario("faults/dead_time_4us_ramp_down").with_options(duration=0.015)
    assert sc.current_loop.dead_time_comp_s == 4e-6
    export_c(sc, tmp_path, example=False)
    assert ".dt_comp = " in (tmp_path / "ctrl_params.h").read_text()
    library = compile_shared(tmp_path, tmp_path / "libctrl.so", extra=("-O0",))
    py, c = run_with(sc, reference_board(sc)), run_with(sc, CBoard(library, sc))
    assert py.data.shape == c.data.shape and len(py.data) > 0
    for column in ("d_d", "d_q"):
        assert float(np.max(np.abs(py[column] - c[column]))) <= 1e-9
    # and the compensation is in those duties: without it they differ by far more
    off = dataclasses.replace(
        sc, current_loop=dataclasses.replace(sc.current_loop, dead_time_comp_s=0.0)
    )
    plain = run_with(off, reference_board(off))
    assert float(np.max(np.abs(plain["d_q"] - py["d_q"]))) > 0.05
