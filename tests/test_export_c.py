"""The exported C controller: it compiles strictly (for a bare-metal target too), needs
nothing but libm, and as a board in the project's simulator it is the Python board: the
two swapped in the same ``system.run_with`` apply the same duties.

Needs a C compiler (the ``codegen`` NMPC backend needs one too); the 32-bit check needs
``gcc -m32`` (gcc-multilib) and the bare-metal one ``arm-none-eabi-gcc`` with newlib;
each is skipped without it.
"""

from __future__ import annotations

import ctypes
import math
import os
import re
import shutil
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pmsg_nmpc.cli import main
from pmsg_nmpc.control.board import StartState
from pmsg_nmpc.control.protection import Protection, ProtectionParams
from pmsg_nmpc.export.board import CBoard, reference_board
from pmsg_nmpc.export.c_library import (
    C_FILES,
    STRICT_FLAGS,
    compile_shared,
    export_c,
)
from pmsg_nmpc.frames import dq_to_abc
from pmsg_nmpc.native import kernels
from pmsg_nmpc.plant.loads import ConstantPowerLoad, LoadProfile
from pmsg_nmpc.plant.machine import steady_state_duty
from pmsg_nmpc.plant.sensors import Measurement
from pmsg_nmpc.sim.build import current_loop_lag, run_with
from pmsg_nmpc.sim.metrics import compute_metrics
from pmsg_nmpc.sim.scenario import Scenario, SpeedProfile, load_scenario

CC = shutil.which("cc") or shutil.which("gcc")
pytestmark = pytest.mark.skipif(CC is None, reason="needs a C compiler (cc or gcc)")
SCENARIOS = Path(__file__).parent.parent / "src/pmsg_nmpc/sim/scenarios"
CASES = ("case1", "case2")
# Metrics that are wall times, not properties of the trajectory.
TIMING_METRICS = ("outer_solve_us", "outer_deadline_misses", "wall_time_s")


def controller(sc: Scenario) -> tuple:
    """What an export depends on (c_library): the designed controller, not the loads,
    speed, sensors or plant it runs with. case1 and case2 have the same one."""
    return (sc.machine, sc.bus, sc.nmpc, sc.current_loop, sc.protection, sc.load_observer,
            sc.load_measured, sc.controller)  # fmt: skip


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> dict:
    """case1's export (with its example input) and its double and float libraries, built
    with the shipped flags (-O2: compile_shared compiles the solver once for both)."""
    d = tmp_path_factory.mktemp("case1")
    export_c(load_scenario("case1"), d)
    return {
        "dir": d,
        "double": compile_shared(d, d / "libctrl.so"),
        "float": compile_shared(d, d / "libctrl_float.so", precision="float"),
    }


@pytest.fixture(scope="module")
def library(built, tmp_path_factory):
    """scenario → the double library of its controller: case1's when it is case1's, else
    a new export compiled at -O0, which builds in a fraction of the time and, on x86-64,
    computes the same numbers as -O2 (no FMA contraction under -std=c99, no reordering of
    floating-point sums without -ffast-math; measured: case 1 bit for bit)."""
    libraries = {controller(load_scenario("case1")): built["double"]}

    def get(sc: Scenario) -> Path:
        key = controller(sc)
        if key not in libraries:
            d = tmp_path_factory.mktemp(sc.name)
            export_c(sc, d, example=False)
            libraries[key] = compile_shared(d, d / "libctrl.so", extra=("-O0",))
        return libraries[key]

    return get


def both(sc: Scenario, library: Path):
    """The same run with the Python board the C mirrors and with the C board."""
    return run_with(sc, reference_board(sc)), run_with(sc, CBoard(library, sc))


def largest_difference(py, c, cols=("d_d", "d_q")) -> float:
    return max(float(np.max(np.abs(py[col] - c[col]))) for col in cols)


def assert_boards_agree(py, c, cols=("d_d", "d_q")) -> None:
    """The same samples, duties to 1e-9, the same NMPC steps (iterations, what was
    applied) and the same trips. Tolerance 1e-9: the two compute the same operations in
    double (the solver is the same generated code); what differs is the order of a few
    sums, the matrix exponential (scipy's Padé vs a Taylor series, both to rounding) and
    the NMPC's cold start, washed out in the pre-roll (measured ≤ 5e-11)."""
    # Python's second fallback (the static optimum) has no C counterpart: none may occur.
    assert "static_optimum" not in {s.applied for s in py.outer_stats}
    assert py.data.shape == c.data.shape and len(py.data) > 0
    assert largest_difference(py, c, cols) <= 1e-9
    assert [s.iterations for s in py.outer_stats] == [s.iterations for s in c.outer_stats]
    assert [s.applied for s in py.outer_stats] == [s.applied for s in c.outer_stats]
    assert [(t.t_s, t.cause) for t in py.trips] == [(t.t_s, t.cause) for t in c.trips]


def assert_same_metrics(a, b, where: str = "") -> None:
    """Equal to 1e-9 relative (numbers), exactly (everything else)."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            if key not in TIMING_METRICS:
                assert_same_metrics(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, list):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same_metrics(x, y, f"{where}[{i}]")
    elif isinstance(a, float) and isinstance(b, float):
        assert math.isclose(a, b, rel_tol=1e-9, abs_tol=1e-9), (where, a, b)
    else:
        assert a == b, (where, a, b)


@pytest.mark.parametrize("model", ["averaged", "switching"])
@pytest.mark.parametrize("case", CASES)
def test_c_board_is_the_python_board(library, case, model) -> None:
    """Whole runs (with the load steps) of the same simulation, the board swapped: the C
    applies the Python board's duties at every sample, with the same SQP iterations at
    every NMPC step, no fallback, and every metric the same."""
    sc = load_scenario(case).with_options(model=model)
    py, c = both(sc, library(sc))
    assert_boards_agree(py, c)
    assert not any(s.fallback for s in c.outer_stats) and not c.ended_early
    assert_same_metrics(
        compute_metrics(py, sc.plant_machine, sc.plant_bus),
        compute_metrics(c, sc.plant_machine, sc.plant_bus),
    )


def overcurrent(sc: Scenario) -> Scenario:
    """case 1 stepping at 40 ms to 145 kW at v_ref, more than the machine gives at
    7000 rpm (142 kW), on a plant whose L_q is 30 % above the controller's: the current
    loop's governor, working from the wrong model, cannot hold the current and it runs
    past 1.25 I_peak."""
    first = sc.load.segments[0]
    step = replace(first[1], power=145e3 - sc.plant_bus.v_ref**2 / sc.plant_bus.R)
    return replace(
        sc, load=LoadProfile((first, (0.04, step))), plant_machine_changes=(("L_q", "+30%"),)
    )


def overvoltage(sc: Scenario) -> Scenario:
    """The 62 kW load rejection at 11000 rpm on a 100 µF bus (a tenth of the shipped
    one): the energy the machine and its inductances still deliver after the load is
    gone lifts the bus past 1.15 V_dc-max. (The shipped ``faults/small_capacitor_50uF``
    no longer trips: the current loop's reference governor keeps its loop out of deep
    saturation.)"""
    return replace(sc, bus=replace(sc.bus, C=100e-6))


@pytest.mark.parametrize(
    ("make", "cause"),
    [
        (lambda: overcurrent(load_scenario("case1")), "overcurrent"),
        (lambda: load_scenario("faults/speed_falling_under_load"), "undervoltage"),
        (lambda: overvoltage(load_scenario("faults/load_rejection_62kw")), "overvoltage"),
    ],
    ids=["overcurrent", "undervoltage", "overvoltage"],
)
def test_trips_agree(library, make, cause) -> None:
    """Runs that trip, each on another level: the C board trips at the Python board's
    sample for the same cause, after the same NMPC steps (the overcurrent run through
    shifted-plan fallbacks) and duties; both then hold the gates off, duty 0 (none of
    these restarts: see test_trips_and_restarts_agree)."""
    sc = make()
    py, c = both(sc, library(sc))
    assert_boards_agree(py, c)
    assert [t.cause for t in c.trips] == [cause]
    after = c["t"] >= c.trips[0].t_s
    assert np.all(c["gates_on"][after] == 0.0) and np.all(c["d_q"][after] == 0.0)


def test_load_observer_and_learnt_voltage(library) -> None:
    """Without a load sensor (the load observer from its steady start, and its
    feed-forward between NMPC steps) and with the learnt voltage requirement κ on the
    voltage limit (case 2 at 81 kW, the plant's L_d 20 % low, integral action): duties
    and the load estimate are the Python board's to 1e-9 (measured ≤ 1e-11)."""
    sc = replace(load_scenario("faults/mismatch_voltage_limit_learnt"), load_measured=False)
    py, c = both(sc, library(sc))
    assert_boards_agree(py, c, cols=("d_d", "d_q", "i_load_ctrl"))


def test_own_machine_with_the_currents_transient(tmp_path, library) -> None:
    """A scenario with its own machine (other L_q, λ_m, I_peak) and the NMPC that predicts
    the currents' transient (the tuned weights and ``current_lag``; the NLP takes last
    period's references, which the C keeps as the Python does) exports, compiles and is
    the Python board on both models (measured ≤ 2e-14).

    Case 1's loads: on case 2 the step back from 81 kW parts the two SQP paths (5 and 7
    iterations to the same solution, duties within 3.4e-10) from inputs that differ by
    the matrix exponential's rounding."""
    from pmsg_nmpc.control.nmpc.formulation import TUNED

    text = (SCENARIOS / "case1.toml").read_text()
    for old, new in (
        ("L_q = 0.255e-3", "L_q = 0.200e-3"),
        ("i_peak = 400.0", "i_peak = 450.0"),
        ("lambda_m = 0.0385", "lambda_m = 0.0400"),
        ("duration_s = 0.1", "duration_s = 0.05"),
    ):
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / "my_machine_case.toml"
    path.write_text(text)
    sc = load_scenario(path)
    weights = {k: v for k, v in TUNED.items() if k != "input_reference"}  # not in C
    sc = replace(sc, nmpc=replace(sc.nmpc, current_lag=current_loop_lag(sc), **weights))
    lib = library(sc)
    assert "static const double CTRL_L_Q = 0.0002;" in (lib.parent / "ctrl_params.h").read_text()
    for model in ("averaged", "switching"):
        assert_boards_agree(*both(sc.with_options(model=model), lib))


# Runs that trip and restart (restart_after_s = 2 ms): case 2's controller at 9000 and
# 10000 rpm, a load pulse beyond the machine (kW before, in and after; its length, s):
# the bus falls, the drive trips on undervoltage, the diodes recharge the bus above the
# undervoltage level (the back-EMF is above it at these speeds) and the drive restarts,
# once or twice.
RESTARTING = {
    "10000rpm_170kW_4ms": (10000.0, 50.0, 170.0, 4e-3),
    "10000rpm_180kW_3ms": (10000.0, 40.0, 180.0, 3e-3),
    "9000rpm_150kW_5ms": (9000.0, 40.0, 150.0, 5e-3),
    "9000rpm_150kW_4ms": (9000.0, 50.0, 150.0, 4e-3),
}


@pytest.mark.parametrize("name", sorted(RESTARTING))
def test_trips_and_restarts_agree(library, name) -> None:
    """The C protection restarts as the Python one: the same trips at the same samples,
    restarted at the same samples, and through the restarts (every block reset, the
    current loop from the duty that holds the measured currents in the controller's
    model) the same duties and NMPC steps. Where the NMPC's first solves after a restart
    stop at different iterates (its cold start is the static optimum in Python and the
    measured state in C, docs/deployment.md) the runs part: e.g. the 50 µF bus's
    overvoltage trip and restart."""
    rpm, base, peak, length = RESTARTING[name]
    c2 = load_scenario("case2")
    segments = ((0.0, base), (0.03, peak), (0.03 + length, base))
    load = LoadProfile(
        tuple((t, ConstantPowerLoad.from_bus_power(1e3 * kw, c2.bus)) for t, kw in segments)
    )
    sc = replace(
        c2,
        speed=SpeedProfile(((0.0, rpm),)),
        load=load,
        duration=0.07,
        protection=replace(c2.protection, restart_after_s=2e-3),
    )
    py, c = both(sc, library(sc))
    assert_boards_agree(py, c)
    assert py.trips and all(t.restarted_s is not None for t in py.trips[:1])
    assert [t.restarted_s for t in py.trips] == [t.restarted_s for t in c.trips]


@pytest.mark.parametrize("case", CASES)
def test_float_build_stays_close_to_double(built, case) -> None:
    """-DCTRL_FLOAT=float: the current loop, the protection and the NMPC's solver in
    single precision. Against the double build, the targets: every duty within 1e-3, each
    load event's extreme bus voltage within 0.2 V and its settling time within 0.1 ms
    (measured: 4e-5 of a duty, 2e-4 V, the same settling sample)."""
    sc = load_scenario(case)
    double = run_with(sc, CBoard(built["double"], sc))
    single = run_with(sc, CBoard(built["float"], sc))
    assert not any(s.fallback for s in single.outer_stats)
    assert double.data.shape == single.data.shape
    for col in ("d_d", "d_q"):
        assert np.max(np.abs(double[col] - single[col])) <= 1e-3
    events = [
        compute_metrics(r, sc.plant_machine, sc.plant_bus)["events"] for r in (double, single)
    ]
    assert len(events[0]) == len(events[1]) > 0
    for a, b in zip(*events, strict=True):
        assert abs(a["v_dc_extreme_V"] - b["v_dc_extreme_V"]) <= 0.2
        assert abs(a["settling_time_ms"] - b["settling_time_ms"]) <= 0.1
    # and single precision does change the result (the build is really float)
    assert np.max(np.abs(double["d_q"] - single["d_q"])) > 1e-9


class SplitBoard(CBoard):
    """The C board with ctrl_step_fast every sample and ctrl_step_slow at every NMPC
    sample, the slow step before the fast one (on the same sample) or after it (the
    two-priority layout: the references arrive one sample later)."""

    def __init__(self, library: Path, scenario: Scenario, slow_first: bool) -> None:
        super().__init__(library, scenario)
        ptr = ctypes.c_void_p
        self.lib.ctrl_step_fast.argtypes = [ptr, ptr, ptr]
        self.lib.ctrl_step_slow.argtypes = [ptr, ptr]
        self.slow_first = slow_first
        self.ratio = round(self.T_s_outer / self.T_s)

    def start(self, state: StartState) -> None:
        super().start(state)
        self.n = round(state.t_s / self.T_s)

    def step(self, m: Measurement):
        self.load(m)
        slow = self.n % self.ratio == 0
        self.n += 1
        if slow and self.slow_first:
            self.lib.ctrl_step_slow(self.state, self.meas_ref)
        self.lib.ctrl_step_fast(self.state, self.meas_ref, self.out_ref)
        if slow and not self.slow_first:  # the lower-priority task finishes after the ISR
            self.lib.ctrl_step_slow(self.state, self.meas_ref)
        return self.output(slow, 0.0)


def test_split_fast_and_slow_steps(built) -> None:
    """ctrl_step_slow then ctrl_step_fast on the same sample is ctrl_step (exactly: the
    same operations); with the slow step finishing after the fast one the loop still
    regulates case 1 through its load step: back within ±1 % of 540 V by the end, no
    fallback."""
    sc, lib = load_scenario("case1"), built["double"]
    whole = run_with(sc, CBoard(lib, sc))
    same = run_with(sc, SplitBoard(lib, sc, slow_first=True))
    assert np.array_equal(whole.data, same.data, equal_nan=True)
    late = run_with(sc, SplitBoard(lib, sc, slow_first=False))
    assert not any(s.fallback for s in late.outer_stats)
    assert not np.array_equal(late["d_q"], whole["d_q"])  # the references do arrive later
    assert np.all(np.abs(late["v_dc"][late["t"] > 0.09] - 540.0) <= 5.4)


def steady_measurement(sc: Scenario) -> tuple[StartState, Measurement]:
    """case 1's first operating point (roughly: i_q for the power, i_d = 0) as a start
    state and its measurement at θ = 0."""
    omega = sc.machine.omega_r(sc.speed.rpm(0.0))
    i_dq = (0.0, -43.5e3 / (1.5 * omega * sc.machine.lambda_m))
    d_dq = steady_state_duty(*i_dq, omega, 540.0, sc.machine)
    m = Measurement(i_dq, 540.0, 80.0, 0.0, omega, dq_to_abc(*i_dq, 0.0))
    return StartState(0.0, 540.0, i_dq, d_dq, i_dq, steady=True), m


@pytest.mark.parametrize(
    ("field", "value"),
    [("i_abc", math.nan), ("v_dc", math.nan), ("omega_r", math.nan), ("omega_r", math.inf),
     ("theta", math.nan)],
)  # fmt: skip
@pytest.mark.parametrize("precision", ["double", "float"])
def test_a_measurement_that_is_not_a_number_trips_the_c(built, precision, field, value) -> None:
    """A NaN phase current or v_dc (the protection's inputs), a NaN or infinite held
    speed, a NaN angle: the gates go off with every duty 0 (not NaN duties with the
    gates on), cause "measurement". The speed is held per NMPC period: a bad one between
    its samples is not used, and does not trip."""
    sc = load_scenario("case1")
    start, good = steady_measurement(sc)
    bad = good._replace(**{field: (value, 0.0, 0.0) if field == "i_abc" else value})
    board = CBoard(built[precision], sc)
    board.start(start)
    for _ in range(5):
        assert board.step(good).gates_on
    if field == "omega_r":  # between the NMPC's samples: not used
        assert board.step(bad).gates_on
        for _ in range(14):
            board.step(good)
    out = board.step(bad)
    assert not out.gates_on and out.d_dq == (0.0, 0.0)
    assert [tuple(board.out.d_dq), tuple(board.out.d_abc)] == [(0.0, 0.0), (0.0, 0.0, 0.0)]
    assert [t.cause for t in board.trips] == ["measurement"]
    assert not math.isfinite(board.trips[0].value)
    out = board.step(good)  # no restart
    assert not out.gates_on and out.d_dq == (0.0, 0.0)


@pytest.mark.parametrize(
    ("i_abc", "v_dc"),
    [((math.nan, 0.0, 0.0), 540.0), ((0.0, math.inf, 0.0), 540.0), ((0.0, 0.0, 0.0), math.nan)],
)
def test_a_measurement_that_is_not_a_number_trips_python(i_abc, v_dc) -> None:
    """Python's protection does as the C's: cause "measurement", the value that is not
    finite; the sample stays out of the overcurrent filter, so the drive restarts once
    the signals are numbers again and its overcurrent level still trips."""
    sc = load_scenario("case1")
    params = ProtectionParams(restart_after_s=1e-3)
    p = Protection(params, sc.machine, sc.bus, sc.current_loop.T_s)
    assert p.update(0.0, (100.0, -50.0, -50.0), 540.0)
    assert not p.update(1e-4, i_abc, v_dc)
    assert [t.cause for t in p.trips] == ["measurement"]
    assert not math.isfinite(p.trips[0].value)
    assert p.update(2e-3, (100.0, -50.0, -50.0), 540.0)  # restarted
    assert not p.update(3e-3, (600.0, -300.0, -300.0), 540.0)
    assert p.trips[-1].cause == "overcurrent"


def test_the_library_compiles_for_bare_metal(built, tmp_path) -> None:
    """ctrl.c includes <math.h>, not <tgmath.h> (newlib's <complex.h> lacks ccosl and
    csinl); with arm-none-eabi-gcc and newlib, for a Cortex-M7 with its double-precision
    FPU in double and for a Cortex-M4F (single-precision FPU) in float, every file
    compiles with the strict flags (-Werror, no exception), the solver's included."""
    d = built["dir"]
    for name in C_FILES:
        code = re.sub(r"/\*.*?\*/", "", (d / name).read_text(), flags=re.S)
        includes = set(re.findall(r"#include <([^>]+)>", code))
        assert includes <= {"math.h", "string.h"}, includes
    arm = shutil.which("arm-none-eabi-gcc")
    if arm is None:
        if os.environ.get("CI"):
            pytest.fail("CI must install gcc-arm-none-eabi and libnewlib-arm-none-eabi")
        pytest.skip("needs arm-none-eabi-gcc (Debian: gcc-arm-none-eabi libnewlib-arm-none-eabi)")
    m7 = ("-mcpu=cortex-m7", "-mthumb", "-mfpu=fpv5-d16", "-mfloat-abi=hard")
    m4f = ("-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard")
    for target, precision in ((m7, "double"), (m4f, "float"), (m7, "float")):
        for source in C_FILES:
            proc = subprocess.run(
                [arm, *STRICT_FLAGS, f"-DCTRL_FLOAT={precision}", "-O2", *target, "-c",
                 str(d / source), "-o", str(tmp_path / "arm.o")],
                capture_output=True, text=True,
            )  # fmt: skip
            assert proc.returncode == 0, proc.stderr


def test_library_needs_only_libm_and_no_heap(built) -> None:
    """The objects call nothing but libm and memset/memcpy/memmove: no malloc, no printf (the
    objects compile_shared built, with the shipped flags)."""
    nm = shutil.which("nm")
    if nm is None:
        pytest.skip("needs nm (binutils)")
    d = built["dir"]
    allowed = {
        "memset", "memcpy", "memmove", "sqrt", "sqrtf", "fabs", "fabsf", "hypot", "hypotf", "cos",
        "cosf", "sin", "sinf", "sincos", "sincosf", "ldexp", "exp", "log", "floor", "ceil",
        "fmax", "fmin", "pow", "round", "trunc",
        # the solver and the controller reference each other
        "enmpc_solve", "enmpc_applicable", "enmpc_limit",
        "_GLOBAL_OFFSET_TABLE_",  # the linker's, in position-independent code (-fPIC)
    }  # fmt: skip
    objects = [
        d / f"{lib}_{Path(c).stem}.o" for lib in ("libctrl", "libctrl_float") for c in C_FILES
    ]
    for obj in objects:
        undefined = subprocess.run([nm, "-u", str(obj)], capture_output=True, text=True)
        names = {line.split()[-1] for line in undefined.stdout.splitlines() if line.strip()}
        assert names <= allowed, names - allowed


def test_solver_compiles_clean_with_pedantic_warnings(built) -> None:
    """The exported solver passes the strict flags with -pedantic, -Wshadow, -Wconversion
    and -Wdouble-promotion on top (no implicit precision change: the float build
    computes in float), in both precisions."""
    d = built["dir"]
    extra = ("-pedantic", "-Wshadow", "-Wconversion", "-Wdouble-promotion")
    for precision in ("double", "float"):
        proc = subprocess.run(
            [CC, *STRICT_FLAGS, *extra, f"-DCTRL_FLOAT={precision}", "-fsyntax-only",
             str(d / "embedded_nmpc.c")],
            capture_output=True, text=True,
        )  # fmt: skip
        assert proc.returncode == 0, proc.stderr


def test_32_bit_build(built, tmp_path) -> None:
    """The library compiles and links with -m32 (a 32-bit target); its replay of the
    recorded run gives the recorded duties."""
    probe = tmp_path / "probe.c"
    probe.write_text("int main(void) { return 0; }\n")
    if subprocess.run([CC, "-m32", str(probe), "-o", str(tmp_path / "probe")]).returncode:
        pytest.skip("no 32-bit compiler: gcc -m32 needs gcc-multilib")
    d = built["dir"]
    objects = []
    for source in (*C_FILES, "main.c"):
        obj = tmp_path / (source + ".o")
        subprocess.run(
            [CC, "-m32", *STRICT_FLAGS, "-O2", "-c", str(d / source), "-o", str(obj)],
            check=True,
        )
        objects.append(str(obj))
    subprocess.run([CC, "-m32", *objects, "-lm", "-o", str(tmp_path / "ctrl_main32")], check=True)
    run = subprocess.run(
        [str(tmp_path / "ctrl_main32"), str(d / "example_input.csv")],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert replay_difference(run.stdout) <= 1e-9


def replay_difference(stdout: str) -> float:
    match = re.search(r"second half of the file: ([0-9.e+-]+)\)", stdout)
    assert match, stdout
    return float(match.group(1))


def test_makefile_and_example_replay(built, tmp_path) -> None:
    """`make` builds the library and main.c (here with OPT=-O0, quicker; the fixture
    builds the same sources with the shipped -O2); the replay of the recorded Python run
    starts from a state the recording does not hold (the NMPC's warm start) and so
    differs at first, by ~1e-8; over the second half of the file the duties applied are
    the recorded ones to 1e-9 (the tolerance of the board test)."""
    if shutil.which("make") is None:
        pytest.skip("needs make")
    d = tmp_path / "lib"
    shutil.copytree(built["dir"], d, ignore=shutil.ignore_patterns("*.o", "*.so"))
    subprocess.run(["make", "-s", "OPT=-O0"], cwd=d, check=True, capture_output=True)
    run = subprocess.run(
        ["./ctrl_main", "example_input.csv", "duties.csv"],
        cwd=d, capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert "0 NMPC fallbacks, gates on" in run.stdout
    assert replay_difference(run.stdout) <= 1e-9
    duties = np.loadtxt(d / "duties.csv", delimiter=",", skiprows=1)
    assert duties.shape == (4000, 10)
    # the abc duties are the dq duty at the middle of the period it acts in, |d| ≤ 1
    assert np.all(np.abs(duties[:, 1:4]) <= 1.0 + 1e-12)


# --- bad input: one line, exit 2 ---


def run_cli(args, capsys, monkeypatch) -> tuple[int, str]:
    monkeypatch.setattr(sys, "argv", ["pmsg-nmpc", *map(str, args)])
    with pytest.raises(SystemExit) as end:
        main()
    return end.value.code, capsys.readouterr().err


def assert_one_line_error(result, *words: str) -> None:
    code, err = result
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    for word in words:
        assert word in lines[0], err


def test_unknown_scenario(tmp_path, capsys, monkeypatch) -> None:
    result = run_cli(["export-c", "case9", "--out", tmp_path / "x"], capsys, monkeypatch)
    assert_one_line_error(result, "case9")


def test_unwritable_out(tmp_path, capsys, monkeypatch) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("")
    result = run_cli(["export-c", "case1", "--out", blocker / "sub"], capsys, monkeypatch)
    assert_one_line_error(result, "--out", "cannot write")


@pytest.mark.parametrize(
    ("change", "words"),
    [
        (('controller = "nmpc"', 'controller = "pi-id0"'), ("pi-id0", "only the NMPC")),
        (('controller = "nmpc"', 'controller = "nmpc-tuned"'), ("nmpc-tuned", "current_lag")),
        (
            ("[[load]]", '[nmpc]\ninput_reference = "static_optimum"\n\n[[load]]'),
            ("input_reference", "not implemented"),
        ),
    ],
)
def test_configuration_that_cannot_be_exported(tmp_path, capsys, monkeypatch, change, words):
    text = (SCENARIOS / "case1.toml").read_text()
    assert change[0] in text
    path = tmp_path / "sc.toml"
    path.write_text(text.replace(change[0], change[1], 1))
    result = run_cli(["export-c", path, "--out", tmp_path / "out"], capsys, monkeypatch)
    assert_one_line_error(result, *words)


def test_export_c_command_writes_the_library(tmp_path, capsys, monkeypatch) -> None:
    monkeypatch.setattr(sys, "argv", ["pmsg-nmpc", "export-c", "case2", "--out", str(tmp_path)])
    with pytest.raises(SystemExit) as end:
        main()
    assert end.value.code in (0, None)
    for name in ("ctrl.h", "ctrl.c", "ctrl_params.h", "embedded_nmpc.c", "main.c", "Makefile"):
        assert (tmp_path / name).is_file()
    # The current law is shipped as the file the simulator's kernels compile.
    law = (tmp_path / "current_law.h").read_bytes()
    assert law == (Path(kernels.__file__).parent / "current_law.h").read_bytes()


def test_a_tuning_field_the_export_does_not_know_is_refused(monkeypatch) -> None:
    """A field of the Python controller's tuning that the C does not implement (as a
    field added later would be; here one made unknown) cannot be exported unless it is
    at its default."""
    from dataclasses import replace

    from pmsg_nmpc.control.nmpc.formulation import NmpcParams
    from pmsg_nmpc.export import ExportError, c_library, check_exportable

    known = dict(c_library._KNOWN_FIELDS)
    known[NmpcParams] = known[NmpcParams] - {"voltage_margin"}
    monkeypatch.setattr(c_library, "_KNOWN_FIELDS", known)
    sc = load_scenario("case1")
    check_exportable(sc)  # at its default: fine
    changed = replace(sc, nmpc=replace(sc.nmpc, voltage_margin=0.05))
    with pytest.raises(ExportError, match="NmpcParams.voltage_margin: not implemented"):
        check_exportable(changed)
