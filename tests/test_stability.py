"""The stability analysis: linearisation against the simulation it linearises.

The full matrix (the paper's four load levels × nmpc, nmpc-tuned, pi-mtpa; the boundary
with two filters and two capacitors) is in docs/stability.md, made by
benchmarks/stability.py; here a representative subset, each a few seconds.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from pmsg_nmpc.analysis import ac_sweep
from pmsg_nmpc.analysis.linearise import (
    BusLoad,
    linearise,
    loop_gain,
    modes,
    nmpc_step_jacobian,
    outer_step_fd,
    output_impedance,
)
from pmsg_nmpc.analysis.stability import (
    LoadLevel,
    agreement,
    input_impedance,
    load_levels,
    margins,
    stability_boundary,
)
from pmsg_nmpc.errors import ParameterError
from pmsg_nmpc.plant.loads import LcInputFilter
from pmsg_nmpc.sim.scenario import load_scenario

V_REF, BLEEDER = 540.0, 540.0**2 / 10e3


@pytest.fixture(scope="module")
def case1():
    return load_scenario("case1")


def source(bus_power_kw: float) -> BusLoad:
    """The source alone at a paper load level: its steady current, no conductance."""
    return BusLoad(current_A=(1e3 * bus_power_kw - BLEEDER) / V_REF)


# 1 dB and 5° from 1 Hz to 500 Hz: the required agreement on the averaged model. The
# prediction and the sweep define the same quantity (the harmonic transfer function's
# fundamental at the inner samples), so what is left is the sweep's residual transient,
# the solver's tolerance and the distortion of the injection's finite amplitude.
@pytest.mark.parametrize(
    "controller, kw, rpm",
    [("nmpc", 43.5, 7000.0), ("nmpc-tuned", 62.25, 7000.0), ("pi-mtpa", 81.0, 8000.0)],
)
def test_output_impedance_prediction_matches_the_ac_sweep(case1, controller, kw, rpm):
    load = source(kw)
    model = linearise(ac_sweep.steady_state(case1, controller, load, rpm))
    settings = ac_sweep.SweepSettings(f_lo=1.0, f_hi=500.0, n=24)
    tones, measured = ac_sweep.impedance_sweep(case1, controller, load, rpm, settings)
    assert tones[0] == 1.0 and tones[-1] >= 480.0
    dB, deg = agreement(measured, output_impedance(model, tones))
    assert dB <= 1.0 and deg <= 5.0, (dB, deg)


def test_the_lowest_tones_are_swept_apart_from_the_intermodulation_of_the_others(case1):
    """The tuned NMPC at 81 kW: its gain has kinks at the point (the low-point penalty,
    the voltage ellipse's rows), so the odd-order intermodulation of the higher tones
    lands on the lowest tones' bins, where Z_out is smallest. The default sweep (33
    tones to 2 kHz) in one run misses the model by more than the required 1 dB below
    500 Hz; with the tones below 20 Hz in a run of their own it meets it."""
    load = source(81.0)
    model = linearise(ac_sweep.steady_state(case1, "nmpc-tuned", load, 8000.0))
    worst = {}
    for split in (0.0, 20.0):
        settings = ac_sweep.SweepSettings(split_Hz=split)
        tones, measured = ac_sweep.impedance_sweep(case1, "nmpc-tuned", load, 8000.0, settings)
        band = tones <= 500.0
        worst[split] = agreement(measured[band], output_impedance(model, tones[band]))
    assert worst[0.0][0] > 1.0
    assert worst[20.0][0] <= 1.0 and worst[20.0][1] <= 5.0, worst


# The switching model below 300 Hz, the required 1 dB and 5° (the default sweep, 33 tones
# to 2 kHz, as docs/stability.md measures it): linearised at the switching loop's own
# steady state (mV and tens of mA from the averaged one, which is most of what a sweep
# measures where Z_out is a fraction of a mΩ), the plant's one-period map averaged over
# the rotor angle, and the tuned NMPC's gain averaged over the inputs the ripple makes it
# visit.
@pytest.mark.parametrize("controller", ["pi-mtpa", "nmpc-tuned"])
def test_switching_model_sweep_matches_the_linearisation_of_the_switching_loop(case1, controller):
    switching = case1.with_options(model="switching")
    load = source(43.5)
    model = linearise(ac_sweep.steady_state(switching, controller, load, 7000.0))
    tones, measured = ac_sweep.impedance_sweep(
        switching, controller, load, 7000.0, ac_sweep.SweepSettings()
    )
    band = tones <= 300.0
    dB, deg = agreement(measured[band], output_impedance(model, tones[band]))
    assert dB <= 1.0 and deg <= 5.0, (dB, deg)


def test_loop_gain_prediction_matches_the_ac_sweep_with_the_load_on_the_bus(case1):
    load = BusLoad(power_W=62.25e3 - BLEEDER)
    model = linearise(ac_sweep.steady_state(case1, "nmpc", load, 7000.0))
    settings = ac_sweep.SweepSettings(
        f_lo=1.0, f_hi=900.0, n=20, amplitude=ac_sweep.LOOP_GAIN_AMPLITUDE_V
    )
    tones, measured = ac_sweep.loop_gain_sweep(case1, "nmpc", load, 7000.0, settings)
    assert tones[-1] < 1000.0  # the loop gain at the outer sampler: up to its Nyquist
    dB, deg = agreement(measured, loop_gain(model, tones))
    assert dB <= 1.0 and deg <= 5.0, (dB, deg)
    # crossing 0 dB: the margins' crossover is where the sweep crosses too
    m = margins(tones, measured)
    assert 50.0 < m.crossover_Hz < 500.0 and m.phase_margin_deg > 30.0


# Steps of the finite differences (v_dc V, i_L A, e_int V·s, i_d*_-1 A, i_q*_-1 A).
FD_STEPS = np.array([0.05, 0.05, 1e-4, 0.1, 0.1])


@pytest.mark.parametrize("controller", ["nmpc", "nmpc-tuned"])
def test_nmpc_gain_from_the_kkt_system_matches_finite_differences_of_its_step(case1, controller):
    """The required 1e-4 (relative to the largest entry), at 43.5 kW. Differences of the
    controller's own step (its solver, tolerance 1e-6, warm-started) with steps h of
    0.05 V, 0.05 A, 1e-4 V·s, 0.1 A and 2h, combined as 2 D(2h) - D(h): the tuned NMPC's
    kink lies a few µV beside the steady state the loop reaches (the solver's tolerance
    leaves it there), which puts an error (K₋ - K₊) d / 2h into a central difference
    (measured: 2.4e-4 at h, 1.2e-4 at 2h); the combination cancels it, and the NLP's
    curvature and the solver's residual over the step are below 1e-5 of the gains."""
    load = source(43.5)
    op = ac_sweep.steady_state(case1, controller, load, 7000.0)
    outer, v, i_L = op.board.outer, op.v_dc, load.current_A
    kkt = nmpc_step_jacobian(outer, v, i_L, op.omega_r)[:2]
    d1, d2 = (outer_step_fd(outer, v, i_L, op.omega_r, k * FD_STEPS)[:2] for k in (1.0, 2.0))
    scale = np.max(np.abs(kkt))
    assert np.max(np.abs(kkt - (2.0 * d2 - d1))) <= 1e-4 * scale
    assert kkt[0, 0] != 0.0 and kkt[1, 2] != 0.0  # v_dc and e_int do move the first input


def _fitted_poles(case1, controller, load, rpm, step):
    r = ac_sweep.step_response(case1, controller, load, rpm, step, 0.08, t_step=0.005)
    t, v = r[:, 0], r[:, 1]
    idx = np.arange(int(np.searchsorted(t, 0.005 - 1e-9)), len(t), 20)  # outer samples
    ts, vs = t[idx], v[idx]
    tail = float(np.mean(v[(t > 0.025) & (t < 0.045)] - V_REF))
    return ac_sweep.fit_modes(ts[1:101], (vs[1:] - vs[-1])[:100], 3), tail


# 10 %: the required bound. The fit sees only the simulated response (a matrix pencil of order
# three on v_dc at the outer samples after a 1 A step). The tuned NMPC's gain has two
# branches (the kink of its low-point penalty at the steady state): a step's slow tail
# follows the branch of the side of v* it lies on (a step up overshoots: above).
@pytest.mark.parametrize(
    "controller, step, side",
    [("nmpc", 1.0, "mean"), ("pi-mtpa", 1.0, "mean"), ("nmpc-tuned", 1.0, "above"),
     ("nmpc-tuned", -1.0, "below")],
)  # fmt: skip
def test_slowest_eigenvalue_matches_the_decay_fitted_to_a_small_step(case1, controller, step, side):
    load = source(43.5)
    op = ac_sweep.steady_state(case1, controller, load, 7000.0)
    slowest = modes(linearise(op, nmpc_side=side))[0]
    fitted, tail = _fitted_poles(case1, controller, load, 7000.0, step)
    if side != "mean":
        assert (tail > 0) == (side == "above")
    near = fitted[np.argmin(np.abs(fitted - slowest.s))]
    assert abs(near.real - slowest.s.real) <= 0.1 * abs(slowest.s.real)
    if slowest.damping < 0.999:  # an oscillation: its frequency too
        assert abs(abs(near.imag) - abs(slowest.s.imag)) <= 0.1 * abs(slowest.s)


def test_boundary_of_a_filtered_cpl_holds_in_simulation_at_95_and_105_percent(case1):
    f = LcInputFilter(50e-6, 100e-6, 0.1)
    level = LoadLevel(0.0, BusLoad(power_W=40e3, input_filter=f), 7000.0)
    b = stability_boundary(case1, "nmpc", level)
    assert b.limited_by == "stability" and 0.2 * b.capability_W < b.power_W < b.capability_W
    assert b.magnitude_below < 1.0 < b.magnitude_above

    def run(power):
        """Climb to ``power`` from 60 % of the boundary, 1 % of it every 2 ms, hold 0.1 s:
        the swing (half of max - min of v_dc) over the first and last 25 ms at ``power``,
        and whether the bus left [v_min, v_max]."""
        steps = np.arange(0.6 * b.power_W, power, 0.01 * b.power_W)
        schedule = [(0.002 * k, BusLoad(power_W=p, input_filter=f)) for k, p in enumerate(steps)]
        t_top = 0.002 * len(schedule)
        schedule.append((t_top, BusLoad(power_W=power, input_filter=f)))
        r = ac_sweep.run_with_schedule(case1, "nmpc", schedule, 7000.0, t_top + 0.1)
        t, v = r[:, 0], r[:, 1]

        def swing(mask):
            return 0.5 * (v[mask].max() - v[mask].min())

        lost = bool(np.any(v < case1.bus.v_min) or t[-1] < t_top + 0.099)
        return swing((t >= t_top) & (t < t_top + 0.025)), swing(t >= t[-1] - 0.025), lost

    first, last, lost = run(0.95 * b.power_W)
    assert not lost and last < 0.1 * first  # settles
    first, last, lost = run(1.05 * b.power_W)
    assert lost or last > 10.0 * first  # grows


def test_a_kick_from_the_steady_state_grows_inside_the_window_and_settles_below_it(case1):
    """The paper's NMPC with the F2 filter (100 µH, 330 µF, 0.05 Ω) on the 1 mF bus at
    7000 rpm: its boundary (83.6 kW, the first crossing) opens a window where its plan
    meets the voltage limit. From the steady state at each power, a 0.1 % step of the
    power for one outer period: at 83.7 kW (model σ > 0) the swing grows over 0.1 s, at
    79.4 kW (95 % of the boundary, σ < 0) it falls tenfold."""
    f = LcInputFilter(100e-6, 330e-6, 0.05)

    def kicked(power):
        load = BusLoad(power_W=power, input_filter=f)
        op = ac_sweep.steady_state(case1, "nmpc", load, 7000.0)
        growing = modes(linearise(op))[0].magnitude > 1.0
        kick = BusLoad(power_W=1.001 * power, input_filter=f)
        r = ac_sweep.run_from(op, case1, [(0.0, load), (0.005, kick), (0.0055, load)], 0.1055)
        t, v = r[:, 0], r[:, 1]

        def swing(mask):
            return 0.5 * (v[mask].max() - v[mask].min())

        return growing, swing((t >= 0.0055) & (t < 0.0305)), swing(t >= t[-1] - 0.025)

    growing, first, last = kicked(83.7e3)
    assert growing and last > first
    growing, first, last = kicked(79.4e3)
    assert not growing and last < 0.1 * first


def test_the_papers_nmpc_has_an_unstable_window_where_its_plan_meets_the_voltage_limit(case1):
    """A constant-power load directly on the bus at 7000 rpm: at 85 kW (where the
    voltage ellipse starts to bind within the NMPC's horizon) the linearised loop has an
    eigenvalue outside the unit circle and the simulation keeps oscillating (a limit
    cycle: the active set changes with the swing); at 82 kW and 88 kW, and with the PI at
    85 kW, both say stable. The swing is half of max - min of v_dc over 25 ms."""

    def check(controller, kw):
        load = BusLoad(power_W=1e3 * kw)
        magnitude = modes(linearise(ac_sweep.steady_state(case1, controller, load, 7000.0)))[0]
        schedule = [(0.0, BusLoad(power_W=0.99e3 * kw)), (0.005, load)]
        r = ac_sweep.run_with_schedule(case1, controller, schedule, 7000.0, 0.2)
        t, v = r[:, 0], r[:, 1]
        late = v[t >= 0.175]
        return magnitude.magnitude, 0.5 * (late.max() - late.min())

    m, swing = check("nmpc", 85.0)
    assert m > 1.0 and swing > 0.1
    for controller, kw in (("nmpc", 82.0), ("nmpc", 88.0), ("pi-mtpa", 85.0)):
        m, swing = check(controller, kw)
        assert m < 1.0 and swing < 0.01, (controller, kw, m, swing)


def test_load_levels_of_a_pulse_are_its_distinct_loads():
    levels = load_levels(load_scenario("case2"))
    assert [lv.load.power_W for lv in levels] == pytest.approx([34e3 - BLEEDER, 81e3 - BLEEDER])
    assert all(lv.speed_rpm == 8000.0 for lv in levels)


def test_input_impedance_of_a_filtered_cpl():
    f = LcInputFilter(100e-6, 200e-6, 0.05)
    load = BusLoad(power_W=30e3, input_filter=f)
    freqs = np.array([0.01, 1125.0, 1e6])
    z = input_impedance(load, V_REF, freqs)
    v_f = load.equilibrium(V_REF)[1]
    assert z[0].real == pytest.approx(f.R - v_f**2 / 30e3, rel=1e-6)  # DC: R + the CPL's −v²/P
    assert abs(z[2]) == pytest.approx(2 * math.pi * 1e6 * f.L, rel=1e-3)  # the inductor
    direct = input_impedance(BusLoad(power_W=30e3), V_REF, freqs)
    assert np.allclose(direct, -(V_REF**2) / 30e3)
    assert np.all(np.isinf(input_impedance(BusLoad(current_A=10.0), V_REF, freqs)))


def test_margins_of_an_integrator_with_a_delay():
    """L = ω_c e^{-jωτ}/(jω): crossover at ω_c, phase margin 90° − ω_c τ, gain margin
    where ωτ = π/2: −20 log10(ω_c τ 2/π)."""
    wc, tau = 2 * math.pi * 100.0, 1e-3
    f = np.geomspace(1.0, 1000.0, 4000)
    w = 2 * math.pi * f
    m = margins(f, wc * np.exp(-1j * w * tau) / (1j * w))
    assert m.crossover_Hz == pytest.approx(100.0, rel=1e-3)
    assert m.phase_margin_deg == pytest.approx(90.0 - math.degrees(wc * tau), abs=0.05)
    assert m.gain_margin_Hz == pytest.approx(250.0, rel=1e-3)
    assert m.gain_margin_dB == pytest.approx(-20 * math.log10(wc * tau * 2 / math.pi), abs=0.01)


def test_sweep_tones_are_odd_and_off_each_others_aliases():
    tones = ac_sweep.sweep_tones(1.0, 2000.0, 40, 1.0, 2000.0)
    k = tones.astype(int)
    assert np.all(k % 2 == 1) and k[0] == 1 and k[-1] >= 2000
    for a in k:
        aliases = {abs(2000 * n - a) for n in range(0, 4)} | {2000 * n + a for n in range(1, 4)}
        assert not (aliases - {a}) & set(k)


def test_the_lifted_model_groups_its_modes(case1):
    model = linearise(ac_sweep.steady_state(case1, "nmpc", source(43.5), 7000.0))
    md = modes(model)
    assert model.ratio == 20 and model.n == len(model.names)
    assert {m.group for m in md} == {"bus", "current loop", "integrator"}
    assert md[0].group == "integrator" and 0.0 < md[0].magnitude < 1.0


def test_a_board_with_a_load_observer_is_refused(case1):
    sc = case1.with_options(load_measured=False)
    with pytest.raises(ParameterError, match="load observer"):
        linearise(ac_sweep.steady_state(sc, "nmpc", source(43.5), 7000.0))


def test_scenario_filter_keys(tmp_path):
    with open(_case1_path()) as fh:
        text = fh.read().replace(
            "bus_power_kw = 43.5\n",
            "bus_power_kw = 43.5\nfilter_L_uH = 50.0\nfilter_C_uF = 100.0\n",
        )
    path = tmp_path / "filtered.toml"
    path.write_text(text)
    seg = load_scenario(path).load.at(0.0)
    f = seg.input_filter
    assert pytest.approx((50e-6, 100e-6, 0.0), rel=1e-12) == (f.L, f.C, f.R)
    path.write_text(text.replace("filter_C_uF = 100.0\n", ""))
    with pytest.raises(ParameterError, match="filter_L_uH and filter_C_uF"):
        load_scenario(path)
    path.write_text(text.replace("filter_C_uF = 100.0", "filter_C_uF = -1.0"))
    with pytest.raises(ParameterError, match="filter C"):
        load_scenario(path)


def _case1_path():
    from importlib.resources import files

    return str(files("pmsg_nmpc.sim.scenarios") / "case1.toml")


def test_stability_command_writes_a_whole_result_folder(tmp_path):
    from typer.testing import CliRunner

    from pmsg_nmpc.cli import app

    out = tmp_path / "st"
    result = CliRunner().invoke(
        app, ["stability", "case1", "--out", str(out), "--frequencies", "1", "1500", "12"]
    )
    assert result.exit_code == 0, result.output
    names = {p.name for p in out.iterdir()}
    assert {"stability.json", "impedance.csv", "loop_gain.csv", "modes.csv"} <= names
    assert {"stability_zout.png", "stability_poles.png", "manifest.json"} <= names
    assert "report.html" in names  # written by default, and listed in the manifest
    manifest = json.loads((out / "manifest.json").read_text())
    assert "report.html" in {f["name"] for f in manifest["files"]}
    data = json.loads((out / "stability.json").read_text())
    assert [lv["load"]["power_W"] for lv in data["levels"]] == pytest.approx(
        [43.5e3 - BLEEDER, 62.25e3 - BLEEDER]
    )
    assert all(lv["stable"] for lv in data["levels"])
    edge = data["levels"][0]["boundary"]
    assert edge["limited_by"] in ("stability", "capability") and edge["scan_step_W"] > 0
    assert edge == data["levels"][1]["boundary"]  # one speed, no filter: one boundary


def test_stability_map_marks_beyond_the_capability_and_agrees_with_the_point(case1):
    from pmsg_nmpc.analysis.stability import capability_W, stability_map

    top = capability_W(case1, 7000.0)
    m = stability_map(case1, "pi-mtpa", [7000.0], [30e3, 62e3, 1.01 * top])
    assert m.magnitude.shape == (1, 3) and math.isnan(m.magnitude[0, 2])
    point = modes(linearise(ac_sweep.steady_state(case1, "pi-mtpa", BusLoad(power_W=62e3), 7000.0)))
    assert m.magnitude[0, 1] == pytest.approx(point[0].magnitude, abs=1e-4)
    assert np.all(m.magnitude[0, :2] < 1.0)


# `--model switching` writes the folder of the switching loop's linearisation: its Z_out is
# the Python API's (the CSV's nine significant digits: 1e-6 dB, 1e-5°), and not the
# averaged model's, which differs by 1.05 dB at 1 Hz for the PI at 43.5 kW (the switching
# loop's own steady state: docs/stability.md), so a command that ignored --model fails.
def test_stability_command_on_the_switching_model_writes_the_switching_linearisation(
    tmp_path, case1
):
    from typer.testing import CliRunner

    from pmsg_nmpc.cli import app

    out = tmp_path / "st"
    args = ["stability", "case1", "--model", "switching", "--sweep", "--controllers", "pi-mtpa"]
    args += ["--out", str(out), "--frequencies", "1", "1500", "12", "--no-plots", "--no-report"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    names = {p.name for p in out.iterdir()}
    assert {"stability.json", "impedance.csv", "modes.csv", "manifest.json"} <= names
    assert {"sweep_impedance.csv", "sweep_loop_gain.csv"} <= names
    data = json.loads((out / "stability.json").read_text())
    assert data["model"] == "switching"
    dB, deg = data["levels"][0]["sweep_agreement"]["z_out_1_500Hz_dB_deg"]
    assert dB <= 1.0 and deg <= 5.0, (dB, deg)  # the required agreement
    table = np.genfromtxt(out / "impedance.csv", delimiter=",", names=True)
    rows = table[table["level"] == 0]
    freqs = rows["frequency_Hz"]
    switching = case1.with_options(model="switching")
    level = load_levels(switching)[0]
    load = BusLoad(current_A=level.load.dc_current(V_REF))
    z = output_impedance(
        linearise(ac_sweep.steady_state(switching, "pi-mtpa", load, level.speed_rpm)), freqs
    )
    assert rows["z_out_mag_dB"] == pytest.approx(20 * np.log10(np.abs(z)), abs=1e-6)
    assert rows["z_out_phase_deg"] == pytest.approx(np.degrees(np.angle(z)), abs=1e-5)
    averaged = output_impedance(
        linearise(ac_sweep.steady_state(case1, "pi-mtpa", load, level.speed_rpm)), freqs[:1]
    )
    assert abs(rows["z_out_mag_dB"][0] - 20 * np.log10(abs(averaged[0]))) > 0.5


def test_the_switching_model_refuses_a_filtered_load_before_any_run():
    from dataclasses import replace

    from pmsg_nmpc.analysis.stability import analyse

    filtered = load_scenario("case1").with_options(model="switching")
    segments = tuple(
        (t, replace(seg, input_filter=LcInputFilter(100e-6, 330e-6, 0.05)))
        for t, seg in filtered.load.segments
    )
    filtered = replace(filtered, load=replace(filtered.load, segments=segments))
    with pytest.raises(ParameterError, match="input filter"):
        analyse(filtered, ["pi-mtpa"], model="switching")
