"""The exported C controller: it compiles strictly, needs nothing but libm, and in the
loop with the project's plant gives the Python controller's duties (software in the loop).

Needs a C compiler (the ``codegen`` NMPC backend needs one too); the 32-bit check needs
``gcc -m32`` (gcc-multilib) and is skipped without it.
"""

from __future__ import annotations

import ctypes
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pmsg_nmpc.cli import main
from pmsg_nmpc.export.c_library import (
    SOLVER_EXTRA_FLAGS,
    STRICT_FLAGS,
    compile_shared,
    export_c,
)
from pmsg_nmpc.export.sil import (
    CStepper,
    python_reference,
    run_stepwise,
    simulate_c,
    steady_start,
)
from pmsg_nmpc.metrics import compute_metrics
from pmsg_nmpc.scenario import load_scenario

CC = shutil.which("cc") or shutil.which("gcc")
pytestmark = pytest.mark.skipif(CC is None, reason="needs a C compiler (cc or gcc)")
SCENARIOS = Path(__file__).parent.parent / "src/pmsg_nmpc/scenarios"
CASES = ("case1", "case2")
# Metrics that are wall times, not properties of the trajectory.
TIMING_METRICS = ("outer_solve_us", "outer_deadline_misses", "wall_time_s")


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> dict:
    """case → (exported folder, double library, float library)."""
    libs = {}
    for case in CASES:
        d = tmp_path_factory.mktemp(case)
        export_c(load_scenario(case), d, example=case == "case1")
        libs[case] = (
            d,
            compile_shared(d, d / "libctrl.so"),
            compile_shared(d, d / "libctrl_float.so", precision="float"),
        )
    return libs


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
def test_sil_duties_match_python(built, case, model) -> None:
    """Whole runs (with the load steps) through the unchanged simulator: the C duties are
    the Python controller's at every sample. Tolerance 1e-9: the two compute the same
    operations in double (the solver is the same generated code); what differs is the
    order of a few sums, the matrix exponential (scipy's Padé vs a Taylor series,
    both to rounding) and the NMPC's cold-start guess, washed out in the pre-roll
    (measured ≤ 5e-12)."""
    sc = load_scenario(case).with_options(model=model)
    py = python_reference(sc)
    c = simulate_c(sc, built[case][1])
    # The comparison is only valid without fallbacks (Python's second one is the static
    # optimum, C's is hold): both runs must have none.
    assert sum(s.fallback for s in py.outer_stats) == 0
    assert sum(s.fallback for s in c.outer_stats) == 0
    assert py.data.shape == c.data.shape and not c.ended_early
    for col in ("d_d", "d_q"):
        assert np.max(np.abs(py[col] - c[col])) <= 1e-9, col
    assert [s.iterations for s in py.outer_stats] == [s.iterations for s in c.outer_stats]
    assert_same_metrics(
        compute_metrics(py, sc.plant_machine, sc.plant_bus),
        compute_metrics(c, sc.plant_machine, sc.plant_bus),
    )


def test_sil_with_the_currents_transient(tmp_path) -> None:
    """The prediction of the currents' transient (``current_lag``, with the tuned
    weights) in C: the NLP takes last period's references, which the C keeps as the
    Python does; duties to 1e-9 as in the SIL test (measured 1.3e-12), equal iterations.
    Case 1: on case 2 the step back from 81 kW parts the two SQP paths (5 and 7
    iterations to the same solution, duties within 3.4e-10), from inputs that differ by
    the matrix exponential's rounding; the iterations are then not comparable."""
    from dataclasses import replace

    from pmsg_nmpc.control.nmpc.formulation import TUNED
    from pmsg_nmpc.system import current_loop_lag

    sc = load_scenario("case1")
    weights = {k: v for k, v in TUNED.items() if k != "input_reference"}  # not in C
    sc = replace(sc, nmpc=replace(sc.nmpc, current_lag=current_loop_lag(sc), **weights))
    d = tmp_path / "lib"
    export_c(sc, d, example=False)
    c = simulate_c(sc, compile_shared(d, d / "libctrl.so"))
    py = python_reference(sc)
    assert sum(s.fallback for s in py.outer_stats) == 0
    assert sum(s.fallback for s in c.outer_stats) == 0
    for col in ("d_d", "d_q"):
        assert np.max(np.abs(py[col] - c[col])) <= 1e-9, col
    assert [s.iterations for s in py.outer_stats] == [s.iterations for s in c.outer_stats]


@pytest.mark.parametrize(
    "name",
    [
        "faults/weak_bus_collapse",
        "faults/speed_ramp_into_flux_weakening",
        "faults/unmeasured_load",
        "faults/mismatch_voltage_limit_learnt",
    ],
)
def test_sil_fault_scenarios(tmp_path, name) -> None:
    """A weak bus collapsing under its load into the undervoltage trip, a speed ramp
    into flux weakening (the current loop's model recomputed at every new speed), a load
    without a sensor (the load observer and its feed-forward), and the learnt voltage
    requirement on the voltage limit: the C trips at the same sample for the same cause,
    applies the same fallbacks, its load estimate and duties are the Python's to 1e-9
    (tolerance as in the SIL test; measured ≤ 4e-12)."""
    sc = load_scenario(name)
    d = tmp_path / "lib"
    export_c(sc, d, example=False)
    c = simulate_c(sc, compile_shared(d, d / "libctrl.so"))
    py = python_reference(sc)
    # Python's second fallback (static optimum) has no C counterpart: none may occur.
    assert "static_optimum" not in {s.applied for s in py.outer_stats}
    assert [s.applied for s in py.outer_stats] == [s.applied for s in c.outer_stats]
    assert [(t.t_s, t.cause) for t in py.trips] == [(t.t_s, t.cause) for t in c.trips]
    assert py.data.shape == c.data.shape
    # i_load_ctrl is the observer's estimate without a sensor; with one it is the plant's
    # load current, which after a trip the gates-off diode bridge makes sensitive to
    # 1e-13 differences (measured 1e-6 A after a trip, the duties being 0 in both).
    cols = ("d_d", "d_q") if sc.load_measured else ("d_d", "d_q", "i_load_ctrl")
    for col in cols:
        assert np.max(np.abs(py[col] - c[col])) <= 1e-9, col
    if "weak_bus" in name:
        assert [t.cause for t in c.trips] == ["undervoltage"]


@pytest.mark.parametrize("case", CASES)
def test_float_build_stays_close_to_double(built, case) -> None:
    """-DCTRL_FLOAT=float (current loop and protection in single precision, the NMPC in
    double): the documented tolerance is bus within 0.5 V and currents within 0.5 A of
    the double build at every sample (measured: about 1e-4 of either)."""
    sc = load_scenario(case)
    double = simulate_c(sc, built[case][1])
    single = simulate_c(sc, built[case][2])
    assert sum(s.fallback for s in single.outer_stats) == 0
    assert double.data.shape == single.data.shape
    assert np.max(np.abs(double["v_dc"] - single["v_dc"])) <= 0.5
    for col in ("i_d", "i_q"):
        assert np.max(np.abs(double[col] - single[col])) <= 0.5
    # and single precision does change the result (the build is really float)
    assert np.max(np.abs(double["d_q"] - single["d_q"])) > 1e-9


class SplitStepper(CStepper):
    """ctrl_step_fast every sample and ctrl_step_slow every 20th, in a chosen order."""

    def __init__(self, library, scenario, slow_first: bool) -> None:
        super().__init__(library, scenario)
        ptr = ctypes.c_void_p
        self.c.lib.ctrl_step_fast.argtypes = [ptr, ptr, ptr]
        self.c.lib.ctrl_step_slow.argtypes = [ptr, ptr]
        self.slow_first = slow_first
        self.k = 0

    def step(self, i_abc, theta, omega_r, v_dc, i_load):
        m = self.meas
        m.i_abc[0], m.i_abc[1], m.i_abc[2] = i_abc
        m.theta, m.omega_r, m.v_dc, m.i_load = theta, omega_r, v_dc, i_load
        lib, state = self.c.lib, self.c.state
        slow = self.k % round(self.c.T_s_slow / self.c.T_s_fast) == 0
        if slow and self.slow_first:
            lib.ctrl_step_slow(state, self._meas_ptr)
        lib.ctrl_step_fast(state, self._meas_ptr, self._out_ptr)
        if slow and not self.slow_first:  # the lower-priority task finishes after the ISR
            lib.ctrl_step_slow(state, self._meas_ptr)
        self.k += 1
        return float(self.out.d_dq[0]), float(self.out.d_dq[1])


def test_split_fast_and_slow_steps(built) -> None:
    """ctrl_step_slow then ctrl_step_fast on the same sample is ctrl_step (exactly: the
    same operations); with the slow step finishing after the fast one (its references
    used from the next sample, the two-priority layout) the loop still regulates case 1
    through its load step: back within ±1 % of 540 V by the end, no fallback."""
    sc = load_scenario("case1")
    lib = built["case1"][1]
    start = steady_start(sc, lib)
    whole_rows, whole = run_stepwise(sc, CStepper(lib, sc), start, 0.06)
    same_rows, same = run_stepwise(sc, SplitStepper(lib, sc, slow_first=True), start, 0.06)
    assert np.array_equal(whole, same) and np.array_equal(whole_rows, same_rows)
    late = SplitStepper(lib, sc, slow_first=False)
    late_rows, late_duties = run_stepwise(sc, late, start, 0.06)
    assert late.fallbacks == 0
    assert not np.array_equal(late_duties, whole)  # the references do arrive later
    t, v = late_rows[:, 0], late_rows[:, 1]
    assert np.all(np.abs(v[t > 0.055] - 540.0) <= 5.4)


def test_library_needs_only_libm_and_no_heap(built, tmp_path) -> None:
    """The objects call nothing but libm and memset/memcpy: no malloc, no printf."""
    nm = shutil.which("nm")
    if nm is None:
        pytest.skip("needs nm (binutils)")
    d = built["case1"][0]
    allowed = {
        "memset", "memcpy", "sqrt", "sqrtf", "fabs", "fabsf", "hypot", "hypotf", "cos",
        "cosf", "sin", "sinf", "sincos", "sincosf", "ldexp", "exp", "log", "floor", "ceil",
        "fmax", "fmin", "pow", "round", "trunc",
        # the solver and the controller reference each other
        "ctrl_nmpc_sqp", "pmsg_nmpc_stats",
    }  # fmt: skip
    for source, flags in (("ctrl.c", STRICT_FLAGS), ("nmpc_solver.c", SOLVER_EXTRA_FLAGS)):
        obj = tmp_path / (source + ".o")
        subprocess.run(
            [CC, *STRICT_FLAGS, *flags, "-O2", "-c", str(d / source), "-o", str(obj)], check=True
        )
        undefined = subprocess.run([nm, "-u", str(obj)], capture_output=True, text=True)
        names = {line.split()[-1] for line in undefined.stdout.splitlines() if line.strip()}
        assert names <= allowed, names - allowed


def test_generated_solver_warns_only_about_unused_parameters(built, tmp_path) -> None:
    """The CasADi file passes -std=c99 -Wall -Wextra -Werror once -Wunused-parameter is
    off (docs/deployment.md); the hand-written files pass with every flag (compile_shared
    compiles them so)."""
    d = built["case1"][0]
    proc = subprocess.run(
        [CC, *STRICT_FLAGS, "-Wno-error", "-O2", "-c", str(d / "nmpc_solver.c"), "-o",
         str(tmp_path / "s.o")],
        capture_output=True, text=True, check=True,
    )  # fmt: skip
    kinds = set(re.findall(r"\[(-W[a-z0-9-]+)\]", proc.stderr))
    assert kinds <= {"-Wunused-parameter"}, kinds


def test_32_bit_build(built, tmp_path) -> None:
    """The library compiles and links with -m32 (a 32-bit target)."""
    probe = tmp_path / "probe.c"
    probe.write_text("int main(void) { return 0; }\n")
    if subprocess.run([CC, "-m32", str(probe), "-o", str(tmp_path / "probe")]).returncode:
        pytest.skip("no 32-bit compiler: gcc -m32 needs gcc-multilib")
    d = built["case1"][0]
    objects = []
    for source, extra in (("ctrl.c", ()), ("nmpc_solver.c", SOLVER_EXTRA_FLAGS), ("main.c", ())):
        obj = tmp_path / (source + ".o")
        subprocess.run(
            [CC, "-m32", *STRICT_FLAGS, *extra, "-O2", "-c", str(d / source), "-o", str(obj)],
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
    """`make` builds the library and main.c; the replay of the recorded Python run starts
    from a state the recording does not hold (observer, NMPC warm start) and so differs
    at first, by ~1e-8; over the second half of the file the duties are the recorded
    ones to 1e-9 (the same tolerance as the SIL test)."""
    if shutil.which("make") is None:
        pytest.skip("needs make")
    d = tmp_path / "lib"
    shutil.copytree(built["case1"][0], d)
    subprocess.run(["make", "-s"], cwd=d, check=True, capture_output=True)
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


def test_user_machine_file(tmp_path) -> None:
    """A scenario with its own machine (another inductance ratio, flux and limit) exports,
    compiles and matches the Python controller in the loop (shortened run, load step
    included; tolerance as in the SIL test)."""
    text = (SCENARIOS / "case1.toml").read_text()
    for old, new in (
        ("L_q = 0.255e-3", "L_q = 0.200e-3"),
        ("i_peak = 400.0", "i_peak = 450.0"),
        ("lambda_m = 0.0385", "lambda_m = 0.0400"),
        ("duration_s = 0.1", "duration_s = 0.05"),
    ):
        text = text.replace(old, new)
    assert "L_q = 0.200e-3" in text and "duration_s = 0.05" in text
    path = tmp_path / "my_machine_case.toml"
    path.write_text(text)
    sc = load_scenario(path)
    d = tmp_path / "lib"
    export_c(sc, d, example=False)
    assert "static const double CTRL_L_Q = 0.0002;" in (d / "ctrl_params.h").read_text()
    c = simulate_c(sc, compile_shared(d, d / "libctrl.so"))
    py = python_reference(sc)
    assert sum(s.fallback for s in py.outer_stats) == sum(s.fallback for s in c.outer_stats) == 0
    assert np.max(np.abs(py["d_q"] - c["d_q"])) <= 1e-9
    assert np.max(np.abs(py["d_d"] - c["d_d"])) <= 1e-9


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
        (("[[load]]", "[protection]\nrestart_after_s = 0.01\n\n[[load]]"), ("restart",)),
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
    for name in ("ctrl.h", "ctrl.c", "ctrl_params.h", "nmpc_solver.c", "main.c", "Makefile"):
        assert (tmp_path / name).is_file()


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
