"""The compiled kernels against their Python references: whole closed loops and single
controller steps."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

import pmsg_nmpc.native.kernels as kernels
from pmsg_nmpc.control.current_loop import CurrentController, CurrentLoopParams
from pmsg_nmpc.params import BusParams, bmw_i3
from pmsg_nmpc.plant.averaged import AveragedPlant
from pmsg_nmpc.plant.loads import (
    ConstantCurrentLoad,
    ConstantPowerLoad,
    LoadProfile,
    ResistiveLoad,
)
from pmsg_nmpc.sim.build import make_board, run_scenario
from pmsg_nmpc.sim.loop import run_reduced_loop
from pmsg_nmpc.sim.scenario import load_scenario

# Without a C compiler both sides would run the Python code: nothing to compare.
pytestmark = pytest.mark.skipif(kernels.library() is None, reason="no C compiler")

# The kernels do the reference's floating-point operations in the same order, so the
# trajectories should agree to rounding; 1e-9 relative (of max(|x|, 1) per column) is the
# bound the project promises, far below the 9 significant digits the files keep.
RTOL = 1e-9


def _run(monkeypatch, scenario, compiled: bool):
    monkeypatch.setenv("PMSG_NMPC_COMPILED", "1" if compiled else "0")
    return run_scenario(scenario)


def _assert_same_run(fast, reference):
    assert fast.data.shape == reference.data.shape
    scale = np.maximum(np.abs(reference.data), 1.0)
    both_nan = np.isnan(fast.data) & np.isnan(reference.data)
    err = np.where(both_nan, 0.0, np.abs(fast.data - reference.data) / scale)
    assert np.nanmax(err) <= RTOL and not np.isnan(err).any()
    assert fast.trips == reference.trips
    assert fast.regulation_lost_at == reference.regulation_lost_at
    assert (fast.switching is None) == (reference.switching is None)
    # Every switching interval and the ripple; atol 1e-9 (s, rad, V, A) for the values
    # that cross zero, where a relative bound means nothing.
    if reference.switching is not None:
        for part in ("waveform", "ripple"):
            a, b = getattr(fast.switching, part), getattr(reference.switching, part)
            for name, column in vars(b).items():
                np.testing.assert_allclose(getattr(a, name), column, rtol=RTOL, atol=1e-9)


@pytest.mark.parametrize(
    ("name", "changes"),
    [
        ("case1", {}),
        ("case2", {"duration": 0.06}),
        # speed change (the per-speed model), flux weakening (duty limited)
        ("faults/speed_ramp_into_flux_weakening", {"duration": 0.05}),
        # noisy sensors, an estimated load current
        ("faults/sensor_noise_12bit", {"duration": 0.03}),
        ("faults/unmeasured_load", {"duration": 0.03}),
        # a resistive short: protection trips, gates off (the diode-bridge path)
        ("faults/short_circuit_load", {"duration": 0.03}),
        ("case1", {"model": "switching", "duration": 0.03}),
        ("faults/dead_time_3us", {"model": "switching", "duration": 0.02}),
        ("faults/short_circuit_load", {"model": "switching", "duration": 0.02}),
    ],
)
def test_closed_loop_matches_the_python_reference(monkeypatch, name, changes):
    scenario = load_scenario(name).with_options(**changes)
    reference = _run(monkeypatch, scenario, compiled=False)
    fast = _run(monkeypatch, scenario, compiled=True)
    _assert_same_run(fast, reference)


@pytest.mark.parametrize(
    "params",
    [
        CurrentLoopParams(),
        CurrentLoopParams(integral_action=True),
        CurrentLoopParams(delay=0),
        CurrentLoopParams(decoupling="continuous", d_max=0.9),
    ],
)
def test_controller_step_matches_the_python_reference(monkeypatch, params):
    from pmsg_nmpc.sim.build import design_current_loop

    machine = bmw_i3()
    design = design_current_loop(machine, params)
    monkeypatch.setenv("PMSG_NMPC_COMPILED", "0")
    reference = CurrentController(design)
    monkeypatch.setenv("PMSG_NMPC_COMPILED", "1")
    fast = CurrentController(design)
    rng = np.random.default_rng(1)
    saturated = 0
    for _ in range(300):
        # References far from the currents reach the voltage limit (alpha < 1 and the
        # radial-shortening branch), near ones do not; low v_dc hits the dead-bus guard.
        i_dq = tuple(rng.uniform(-200, 200, 2))
        far = rng.uniform() < 0.3
        ref = tuple(rng.uniform(-500, 500, 2) if far else np.add(i_dq, rng.uniform(-5, 5, 2)))
        v_dc = float(rng.choice([0.5, 300.0, 540.0, 700.0]))
        omega = float(rng.choice([0.0, 1000.0, 4398.0, 7000.0]))
        a = reference.step(i_dq, v_dc, omega, ref)
        b = fast.step(i_dq, v_dc, omega, ref)
        np.testing.assert_allclose(b, a, rtol=RTOL, atol=1e-12)
        assert fast.saturated == reference.saturated
        saturated += reference.saturated
    assert 0 < saturated < 300  # both branches of the voltage limit were compared


def test_the_law_structs_are_laid_out_as_in_c():
    """The ctypes structs CurrentController fills are current_law.h's (the library's load
    checks it too); the model is one block of doubles, Φ first."""
    layout = kernels.ffi().new("long[4]")
    kernels.library().pmsg_current_law_layout(layout)
    assert tuple(layout) == kernels._LAYOUT
    params = kernels.CurrentLawParams()
    kernels.model_array(params)[:] = range(kernels.N_MODEL)
    model = params.model
    assert (model.phi[1][0], model.gamma[0][0], model.e[1], model.v_0[1]) == (2, 4, 9, 19)


@pytest.mark.parametrize(
    "load",
    [ConstantPowerLoad(43.5e3), ConstantPowerLoad(43.5e3, v_knee=600.0), ResistiveLoad(5.0),
     ConstantCurrentLoad(80.0)],
)  # fmt: skip
def test_plant_step_matches_the_python_reference(monkeypatch, load):
    machine, bus = bmw_i3(), BusParams()
    monkeypatch.setenv("PMSG_NMPC_COMPILED", "0")
    reference = AveragedPlant(machine, bus)
    monkeypatch.setenv("PMSG_NMPC_COMPILED", "1")
    fast = AveragedPlant(machine, bus)
    x = np.array([540.0, -62.0, -135.3])
    for k in range(200):
        d = (0.3 * np.cos(k), -0.8 + 0.1 * np.sin(k))
        a = reference.advance(x, d, 0.0, 4398.0, load.current, 25e-6)
        b = fast.advance(x, d, 0.0, 4398.0, load.current, 25e-6)
        np.testing.assert_allclose(b, a, rtol=RTOL)
        x = a


def test_kernels_know_exactly_the_loads_of_plant_loads():
    # The kernels name the load classes rather than import them (native/ needs only the
    # standard library): each is recognised, a subclass (which may change ``current``)
    # and any other callable are not.
    assert kernels.kernel_load(ConstantPowerLoad(43.5e3, v_knee=300.0).current) == (
        kernels.LOAD_POWER,
        43.5e3,
        300.0,
    )
    assert kernels.kernel_load(ResistiveLoad(5.0).current) == (kernels.LOAD_RESISTIVE, 5.0, 0.0)
    assert kernels.kernel_load(ConstantCurrentLoad(80.0).current) == (
        kernels.LOAD_CURRENT,
        80.0,
        0.0,
    )

    class Doubled(ResistiveLoad):
        def current(self, v_dc: float) -> float:
            return 2.0 * super().current(v_dc)

    assert kernels.kernel_load(Doubled(5.0).current) is None
    assert kernels.kernel_load(lambda v_dc: 10.0) is None


def test_csv_writer_writes_numpys_text(tmp_path):
    """write_csv's compiled formatter against numpy.savetxt: byte for byte."""
    from pmsg_nmpc.io.result_files import write_csv

    rng = np.random.default_rng(2)
    n = 60_000
    values = np.concatenate(
        [
            10 ** rng.uniform(-300, 300, n) * rng.choice([-1, 1], n),  # every exponent
            10 ** rng.uniform(-6, 10, n),  # the fixed/exponent switch of %g
            rng.integers(-(10**12), 10**12, n).astype(float),
            np.round(rng.uniform(-1000, 1000, n), 3),  # short decimals
            # ties and near-ties of the 9th digit, boundaries, specials
            [0.0, -0.0, np.inf, -np.inf, np.nan, -np.nan, 0.5, 2.5, 1e-5, 1e-4, 999999999.5,
             999999998.5, 123456789.5, 1e9, 1e8, 99999999.95, 1.0000000005, 5e-324,
             1.7976931348623157e308, 0.1, 540.0, -62.0000001, 1.00000000500000001],
        ]
    )  # fmt: skip
    table = np.resize(values, (len(values) // 7, 7))
    write_csv(tmp_path / "fast.csv", {f"c{k}": table[:, k] for k in range(7)})
    np.savetxt(
        tmp_path / "numpy.csv", table, delimiter=",", fmt="%.9g", comments="",
        header=",".join(f"c{k}" for k in range(7)),
    )  # fmt: skip
    assert (tmp_path / "fast.csv").read_bytes() == (tmp_path / "numpy.csv").read_bytes()


def test_csv_writer_refuses_ragged_columns(tmp_path):
    from pmsg_nmpc.io.result_files import write_csv

    with pytest.raises(ValueError, match="equal length"):
        write_csv(tmp_path / "x.csv", {"a": np.zeros(3), "b": np.zeros(2)})


def test_the_c_declarations_are_parsed_once_per_machine(tmp_path):
    """The first process with an empty cache writes the parsed declarations as a module;
    a later one loads the kernels without cffi's C parser (≈ 25 ms of CPU a process)."""
    probe = (
        "import sys; import pmsg_nmpc.native.kernels as k; lib = k.library(); "
        "out = k.ffi().new('long[4]'); lib.pmsg_current_law_layout(out); "
        "print(tuple(out) == k._LAYOUT, 'pycparser' in sys.modules)"
    )
    env = {**os.environ, "PMSG_NMPC_CACHE": str(tmp_path)}
    runs = [
        subprocess.run([sys.executable, "-c", probe], env=env, capture_output=True, text=True)
        for _ in range(2)
    ]
    assert [r.stdout.split() for r in runs] == [["True", "True"], ["True", "False"]], runs
    assert all(r.stderr == "" for r in runs), [r.stderr for r in runs]
    assert len(list(tmp_path.glob("pmsg_nmpc_kernels_ffi_*.py"))) == 1


@pytest.mark.parametrize(
    "load",
    [ConstantPowerLoad(60e3), ConstantPowerLoad(30e3, v_knee=600.0), ResistiveLoad(6.0)],
    ids=["power", "below-knee", "resistive"],
)
@pytest.mark.parametrize("controller", ["nmpc", "pi-mtpa"])
def test_the_reduced_loop_bus_matches_the_python_reference(monkeypatch, controller, load):
    """run_reduced_loop (the pre-roll) with the bus over each outer period in C and in
    Python: the same trajectory (to RTOL; measured bit for bit)."""
    sc = load_scenario("case1")
    runs = []
    for compiled in (True, False):
        monkeypatch.setenv("PMSG_NMPC_COMPILED", "1" if compiled else "0")
        board = make_board(sc, controller)
        runs.append(
            run_reduced_loop(
                board.preroll_outer(), sc.machine, sc.bus, 7000.0, LoadProfile.constant(load), 0.05
            )  # fmt: skip
        )
    fast, reference = runs
    for name in ("v_dc", "i_d_ref", "i_q_ref", "i_load"):
        a, b = getattr(fast, name), getattr(reference, name)
        assert np.max(np.abs(a - b)) <= RTOL * max(np.max(np.abs(b)), 1.0), name
    assert fast.v_dc_end == pytest.approx(reference.v_dc_end, rel=RTOL)


def test_a_collapsing_reduced_bus_ends_as_in_python(monkeypatch):
    """A constant current beyond the machine's reach at 1000 rpm: the bus collapses at
    the same outer sample with the compiled step and without, v_dc_end NaN."""
    sc = load_scenario("case1")
    runs = []
    for compiled in (True, False):
        monkeypatch.setenv("PMSG_NMPC_COMPILED", "1" if compiled else "0")
        board = make_board(sc, "pi-mtpa")
        load = LoadProfile.constant(ConstantCurrentLoad(400.0))
        runs.append(run_reduced_loop(board.preroll_outer(), sc.machine, sc.bus, 1000.0, load, 0.2))
    fast, reference = runs
    assert np.isnan(fast.v_dc_end) and np.isnan(reference.v_dc_end)
    assert len(fast.v_dc) == len(reference.v_dc)
    assert np.array_equal(fast.v_dc, reference.v_dc)
