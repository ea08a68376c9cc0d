"""``[nmpc] adapt`` in the exported C: the flux estimator of ``control/flux_estimator.py``
in ``ctrl.c``, its estimates in the NMPC's problem data (λ_m, L_q: the adaptive NLP's two
parameters) and in the current loop's per-speed model. With ``CTRL_ADAPT_EVERY_SAMPLE``
(the estimator in every fast step, as the Python board runs it) the C board is the Python
board (``export.board.reference_board``, whose NMPC then runs the same solver with the
learnt λ_m and L_q in its data) to 1e-9 on a plant that is not the model, on the
switching model with a dead time, and through the shipped warm-up; as exported (the
estimator in the slow period, the current loop's model renewed at a period's start) it
is within the bound that delay explains. The export compiles strictly for every target
the other C does.

And adaptation with a dead time (Python): the estimator takes the dead time's average
error off the duty, so the learnt flux stays within 2 % of the plant's with a 3 µs dead
time on the switching model.
"""

from __future__ import annotations

import ctypes
import shutil
import subprocess
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from pmsg_nmpc.control.board import BoardOutput, StartState
from pmsg_nmpc.control.nmpc.formulation import TUNED, TUNED_ADAPT
from pmsg_nmpc.errors import ParameterError
from pmsg_nmpc.export.board import CBoard, reference_board
from pmsg_nmpc.export.c_library import STRICT_FLAGS, compile_shared, export_c
from pmsg_nmpc.plant.loads import ConstantPowerLoad, LoadProfile
from pmsg_nmpc.plant.sensors import Measurement
from pmsg_nmpc.plant.temperature import magnet_flux
from pmsg_nmpc.sim.build import current_loop_lag, make_board, run_with
from pmsg_nmpc.sim.scenario import Scenario, SpeedProfile, load_scenario

CC = shutil.which("cc") or shutil.which("gcc")
pytestmark = pytest.mark.skipif(CC is None, reason="needs a C compiler (cc or gcc)")
# A hot, saturated machine: the plant's λ_m and L_q each 15 % off the controller's model.
MISMATCH = (("lambda_m", "-15%"), ("L_q", "+15%"))


def adaptive_case2(model: str = "averaged", dead_time: float = 0.0) -> Scenario:
    """case 2 with ``[nmpc] adapt`` on the mismatched plant; with a dead time, the current
    loop compensating it (which the estimator then takes off the duty)."""
    sc = load_scenario("case2").with_options(model=model)
    sc = replace(sc, nmpc=replace(sc.nmpc, adapt=True), plant_machine_changes=MISMATCH)
    if dead_time:
        loop = replace(sc.current_loop, dead_time_comp_s=dead_time)
        sc = replace(sc, dead_time=dead_time, current_loop=loop)
    return sc


def exportable_warm_up() -> Scenario:
    """``faults/warm_up`` as the C has it: the NMPC with the adaptive tuned preset's weights
    and ``current_lag`` (the export's NMPC is ``nmpc``), its inputs weighed about 0 instead
    of the static optimum (``input_reference`` and the ``voltage_reserve`` that goes with
    it, which the C does not have)."""
    sc = load_scenario("faults/warm_up")
    preset = {**TUNED, **TUNED_ADAPT}
    weights = {k: v for k, v in preset.items() if k not in ("input_reference", "voltage_reserve")}
    nmpc = replace(sc.nmpc, current_lag=current_loop_lag(sc), **weights)
    return replace(sc, controller="nmpc", nmpc=nmpc)


# The estimator in every fast step, the Python board's timing (ctrl.h).
EVERY_SAMPLE = "-DCTRL_ADAPT_EVERY_SAMPLE=1"


@pytest.fixture(scope="module")
def libraries(tmp_path_factory):
    """(scenario's controller, extra flags) → its double library (-O0, which computes what
    -O2 does on x86-64: no FMA contraction under -std=c99)."""
    built: dict = {}

    def get(sc: Scenario, *extra: str) -> Path:
        key = (sc.machine, sc.bus, sc.nmpc, sc.current_loop, sc.protection, extra)
        if key not in built:
            d = tmp_path_factory.mktemp("adapt")
            export_c(sc, d, example=False)
            built[key] = compile_shared(d, d / "libctrl.so", extra=("-O0", *extra))
        return built[key]

    return get


def assert_c_is_python(sc: Scenario, library: Path) -> tuple:
    """The same run with both boards: duties to 1e-9 at every sample (the tolerance of
    tests/test_export_c.py: the same operations in double, the matrix exponential and a
    few sums in another order; measured ≤ 3e-14), the same SQP iterations and what was
    applied at every NMPC step, no fallback, and the same estimate at the end (1e-9
    relative)."""
    python_board, c_board = reference_board(sc), CBoard(library, sc)
    py, c = run_with(sc, python_board), run_with(sc, c_board)
    assert py.data.shape == c.data.shape and len(py.data) > 0
    # Python's second fallback, the learnt machine's static optimum, has no C counterpart
    # (docs/deployment.md): none may occur where the two are compared.
    assert "static_optimum" not in {s.applied for s in py.outer_stats}
    for col in ("d_d", "d_q"):
        assert float(np.max(np.abs(py[col] - c[col]))) <= 1e-9, col
    assert [s.iterations for s in py.outer_stats] == [s.iterations for s in c.outer_stats]
    assert [s.applied for s in py.outer_stats] == [s.applied for s in c.outer_stats]
    assert not any(s.fallback for s in c.outer_stats)
    assert python_board._adaptation is not None
    learnt = python_board._adaptation.estimate
    assert c_board.flux_estimate == pytest.approx(learnt, rel=1e-9)
    return py, c, learnt


@pytest.mark.parametrize("model", ["averaged", "switching"])
def test_adaptive_c_board_is_the_python_board_on_a_mismatched_plant(libraries, model) -> None:
    """case 2, the plant's λ_m −15 % and L_q +15 %, the estimator in every fast step: the C
    learns what Python learns (the plant's values to 0.1 %) and applies the same duties;
    without adaptation the duties are others (by more than 0.05: the estimates reach the
    NMPC and the current loop)."""
    sc = adaptive_case2(model)
    py, _, learnt = assert_c_is_python(sc, libraries(sc, EVERY_SAMPLE))
    plant = sc.plant_machine
    assert learnt == pytest.approx((plant.lambda_m, plant.L_q), rel=1e-3)
    fixed = replace(sc, nmpc=replace(sc.nmpc, adapt=False))
    other = run_with(fixed, CBoard(libraries(fixed), fixed))
    assert float(np.max(np.abs(other["d_q"] - py["d_q"]))) > 0.05


@pytest.mark.parametrize(
    "make",
    [adaptive_case2, lambda: adaptive_case2("switching"), exportable_warm_up],
    ids=["case2", "case2-switching", "warm_up"],
)
def test_the_estimator_in_the_slow_period_is_within_its_delay_of_python(libraries, make):
    """As exported (``CTRL_ADAPT_EVERY_SAMPLE`` 0): the slow period runs the estimator over
    its twenty samples before the NMPC, so the NMPC reads the estimates Python's reads, but
    the current loop's model follows a renewal at the next period's start instead of the
    sample the estimate moved (up to 19 samples, 0.475 ms, later). The bounds are that
    delay's: each renewal moves the decoupling's back-EMF by ω Δλ_m, 0.1 % of λ_m at least
    (0.17 V at 8000 rpm, 6e-4 of duty), the first, from the model's values, by the whole
    15 % (measured: duties within 3.8e-3 (case 2) and 7.1e-3 (warm-up), the bus within
    0.12 V, the currents within 0.35 A); asked: 1e-2, 0.25 V, 0.5 A and the same SQP
    iterations at every NMPC step. The C's estimate at the run's end is that of the last
    slow period, up to 19 samples behind Python's, over which the warm-up moves λ_m by
    1.4e-4: asked the same to 1e-3 (measured 3e-8 on case 2, 1.7e-4 on the warm-up)."""
    sc = make()
    python_board, c_board = reference_board(sc), CBoard(libraries(sc), sc)
    py, c = run_with(sc, python_board), run_with(sc, c_board)
    assert py.data.shape == c.data.shape
    assert max(float(np.max(np.abs(py[x] - c[x]))) for x in ("d_d", "d_q")) <= 1e-2
    assert float(np.max(np.abs(py["v_dc"] - c["v_dc"]))) <= 0.25
    assert max(float(np.max(np.abs(py[x] - c[x]))) for x in ("i_d", "i_q")) <= 0.5
    assert [s.iterations for s in py.outer_stats] == [s.iterations for s in c.outer_stats]
    assert python_board._adaptation is not None
    assert c_board.flux_estimate == pytest.approx(python_board._adaptation.estimate, rel=1e-3)


def test_adaptive_c_board_through_the_warm_up(libraries) -> None:
    """``faults/warm_up`` (magnets and winding 20 → 120 °C over 0.4 s, four load steps),
    exported: the C follows the drifting machine as Python does; the learnt λ_m at the end
    is within 2 % of the plant's at the run's end (120 °C; measured −0.07 %: the 2 ms
    filter lags the drift by about 0.5 K)."""
    sc = exportable_warm_up()
    _, _, learnt = assert_c_is_python(sc, libraries(sc, EVERY_SAMPLE))
    temperature = sc.plant_temperature
    assert temperature is not None
    hot = magnet_flux(sc.machine.lambda_m, 120.0, temperature.alpha_Br_per_K)
    assert learnt[0] == pytest.approx(hot, rel=0.02)
    assert learnt[0] < 0.95 * sc.machine.lambda_m  # it has learnt the drift


def test_adaptive_c_board_with_a_dead_time(libraries) -> None:
    """The switching model with a 3 µs dead time, compensated: the C's estimator takes the
    law's compensation off the duty applied, the one it held, as Python's does."""
    sc = adaptive_case2("switching", dead_time=3e-6)
    assert_c_is_python(sc, libraries(sc, EVERY_SAMPLE))


def test_trips_and_restarts_with_adaptation_agree(libraries) -> None:
    """Case 2's controller adapting at 10 000 rpm under a 4 ms pulse of 170 kW, beyond the
    machine, with restarts after 2 ms (``tests/test_export_c.py``'s restarting runs): the
    drive trips on undervoltage and restarts seventeen times; a restart keeps what was
    learnt and starts the filters again in C as in Python: the same trips and restarts at
    the same samples, duties to 1e-9 (measured 2.8e-11). (Of the four runs there, two more
    agree to 3e-11; the 180 kW one parts 0.1 ms before its first trip: the beyond-capability
    transient turns the two boards' 1e-14 into different samples where the estimator's
    steadiness test, |fast − slow| ≤ 1 A, holds.)"""
    c2 = load_scenario("case2")
    segments = ((0.0, 50.0), (0.03, 170.0), (0.034, 50.0))
    load = LoadProfile(
        tuple((t, ConstantPowerLoad.from_bus_power(1e3 * kw, c2.bus)) for t, kw in segments)
    )
    sc = replace(
        adaptive_case2(),
        speed=SpeedProfile(((0.0, 10000.0),)),
        load=load,
        duration=0.07,
        protection=replace(c2.protection, restart_after_s=2e-3),
    )
    lib = libraries(sc, EVERY_SAMPLE)
    py, c = run_with(sc, reference_board(sc)), run_with(sc, CBoard(lib, sc))
    assert len(py.trips) > 10
    assert [(t.t_s, t.cause, t.restarted_s) for t in py.trips] == [
        (t.t_s, t.cause, t.restarted_s) for t in c.trips
    ]
    assert max(float(np.max(np.abs(py[x] - c[x]))) for x in ("d_d", "d_q")) <= 1e-9


def test_float_build_of_the_adaptive_export_stays_close_to_double(libraries, tmp_path) -> None:
    """-DCTRL_FLOAT=float (the estimator in float too): the bus within 0.5 V and the
    currents within 0.5 A of the double build at every sample (the float tolerance of
    tests/test_export_c.py), and the same estimate to 1e-4 relative (float's filters)."""
    sc = adaptive_case2()
    d = libraries(sc).parent
    single = CBoard(compile_shared(d, tmp_path / "libf.so", precision="float"), sc)
    double = CBoard(libraries(sc), sc)
    a, b = run_with(sc, double), run_with(sc, single)
    assert float(np.max(np.abs(a["v_dc"] - b["v_dc"]))) < 0.5
    for col in ("i_d", "i_q"):
        assert float(np.max(np.abs(a[col] - b[col]))) < 0.5
    assert single.flux_estimate == pytest.approx(double.flux_estimate, rel=1e-4)


class SplitBoard(CBoard):
    """The C board in the two-priority layout (docs/deployment.md): ``ctrl_step_fast``
    every sample, ``ctrl_step_slow`` at every NMPC sample after it, as a lower-priority
    task that finishes after the interrupt."""

    def __init__(self, library: Path, scenario: Scenario) -> None:
        super().__init__(library, scenario)
        self.lib.ctrl_step_fast.argtypes = [ctypes.c_void_p] * 3
        self.lib.ctrl_step_slow.argtypes = [ctypes.c_void_p] * 2
        self.ratio = round(self.T_s_outer / self.T_s)

    def start(self, state: StartState) -> None:
        super().start(state)
        self.n = round(state.t_s / self.T_s)

    def step(self, m: Measurement) -> BoardOutput:
        self.load(m)
        slow = self.n % self.ratio == 0
        self.n += 1
        self.lib.ctrl_step_fast(self.state, self.meas_ref, self.out_ref)
        if slow:
            self.lib.ctrl_step_slow(self.state, self.meas_ref)
        return self.output(slow, 0.0)


def test_the_split_renews_the_current_loop_with_the_slow_tasks_model(libraries) -> None:
    """Split, the slow task builds a renewed machine's model at the speed it holds and the
    fast step takes it at the next period's start instead of rebuilding it there (on the
    M4F the rebuild's emulated double is some 24 000 instructions in the interrupt). On
    case 2 the split learns the plant's λ_m and L_q (asked 1e-4 relative; measured 2.3e-7:
    the averaged plant at rest), never falls back and holds the bus within ±1 % of 540 V
    (5.4 V; measured 0.03 V) over the last 10 ms before each load step and the end. That
    the model it takes is the rebuild's, bit for bit, a run cannot tell (a model of the
    machine before the renewal passes it too): the test below checks it."""
    sc = adaptive_case2()
    board = SplitBoard(libraries(sc), sc)
    r = run_with(sc, board)
    assert board.flux_estimate == pytest.approx(
        (sc.plant_machine.lambda_m, sc.plant_machine.L_q), rel=1e-4
    )
    assert not any(s.fallback for s in r.outer_stats)
    for t0, t1 in ((0.03, 0.04), (0.07, 0.08), (0.11, 0.12)):
        window = (r["t"] > t0) & (r["t"] < t1)
        assert float(np.max(np.abs(r["v_dc"][window] - 540.0))) <= 5.4


RENEWAL_CHECK = r"""
#include "ctrl.c"
int main(void) {
  static ctrl_state_t s;
  ctrl_meas_t m = {{0.0f, 0.0f, 0.0f}, 0.0f, 837.0f, 540.0f, 0.0f};
  ctrl_out_t out;
  current_law_model_t taken;
  ctrl_init(&s);
  (void)ctrl_step_fast(&s, &m, &out); /* the speed held: 837 rad/s */
  s.est_lambda_m = (ctrl_real)(0.85 * CTRL_LAMBDA_M); /* moved beyond CTRL_RELEARN */
  s.est_L_q = (ctrl_real)(1.15 * CTRL_L_Q);
  ctrl_step_slow(&s, &m);   /* renews the machine and builds its model */
  if (!s.cl_pending) return 2;
  s.phase = 0;              /* the next period's start: the fast step takes it */
  (void)ctrl_step_fast(&s, &m, &out);
  if (s.cl_pending || s.cl_L_q != s.est_L_q || !s.model_valid) return 3;
  taken = s.model;
  current_model(&s, (double)s.omega_hold); /* what the fast step would have rebuilt */
  return memcmp(&taken, &s.model, sizeof taken) == 0 ? 0 : 1;
}
"""


@pytest.mark.parametrize("precision", ["double", "float"])
def test_the_model_the_split_takes_is_the_rebuild_bit_for_bit(libraries, tmp_path, precision):
    """The model ``ctrl_step_slow`` builds for a renewed machine, which ``ctrl_step_fast``
    takes at the next period's start, is the one the fast step's rebuild computes for the
    same machine and speed, to the last bit (``ctrl.c``'s own functions, compiled with
    it)."""
    sc = adaptive_case2()
    d = libraries(sc).parent
    (tmp_path / "check.c").write_text(RENEWAL_CHECK)
    exe = tmp_path / "check"
    command = [CC or "cc", "-std=c99", "-O2", f"-DCTRL_FLOAT={precision}", "-I", str(d)]
    build = subprocess.run(
        [*command, str(tmp_path / "check.c"), str(d / "embedded_nmpc.c"), "-o", str(exe), "-lm"],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert build.returncode == 0, build.stderr
    assert subprocess.run([str(exe)], check=False).returncode == 0


def compilers() -> list[tuple[str, list[str]]]:
    """The strict builds every exported file passes: host double and float, -m32, and the
    two Cortex-M targets with newlib (docs/deployment.md)."""
    m7 = ["-mcpu=cortex-m7", "-mthumb", "-mfpu=fpv5-d16", "-mfloat-abi=hard"]
    m4f = ["-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard"]
    return [
        (CC or "cc", []),
        (CC or "cc", ["-DCTRL_FLOAT=float"]),
        (CC or "cc", ["-m32"]),
        ("arm-none-eabi-gcc", m7),
        ("arm-none-eabi-gcc", m7 + ["-DCTRL_FLOAT=float"]),
        ("arm-none-eabi-gcc", m4f + ["-DCTRL_FLOAT=float"]),
    ]


@pytest.mark.parametrize("every", [(), (EVERY_SAMPLE,)], ids=["slow-period", "every-sample"])
@pytest.mark.parametrize(("cc", "flags"), compilers(), ids=lambda x: " ".join(x) or "host")
def test_the_adaptive_export_compiles_strictly_for_every_target(libraries, cc, flags, every):
    sc = adaptive_case2()
    d = libraries(sc).parent
    text = (d / "ctrl_params.h").read_text()
    assert "CTRL_EST_A" in text and "#define CTRL_ADAPT 1" in (d / "ctrl.h").read_text()
    command = [cc, *STRICT_FLAGS, "-O2", *flags, *every, "-c", str(d / "ctrl.c"), "-o", "/dev/null"]
    proc = subprocess.run(command, capture_output=True, text=True, check=False)
    assert proc.returncode == 0, proc.stderr


def test_the_adaptive_firmware_on_a_cortex_m7_is_the_host_c(tmp_path) -> None:
    """PIL: the adaptive export (as exported: the estimator in the slow period) built for
    the Cortex-M7 and run under QEMU in closed loop gives the host C's duties to 1e-9
    (double on both; measured 9.5e-15 over the whole case 2) and learns its estimate;
    case 2 to its first load step and 10 ms after (a few seconds of emulation)."""
    from pmsg_nmpc.export import pil

    sc = replace(adaptive_case2(), duration=0.05)
    target = pil.TARGETS["cortex-m7"]
    on_target, _, _ = pil.run_on_target(sc, target, tmp_path)
    host_board = CBoard(compile_shared(tmp_path, tmp_path / "libctrl.so"), sc)
    host = run_with(sc, host_board)
    for col in ("d_d", "d_q"):
        assert float(np.max(np.abs(on_target[col] - host[col]))) <= 1e-9
    plant = sc.plant_machine
    assert host_board.flux_estimate == pytest.approx((plant.lambda_m, plant.L_q), rel=1e-3)


def test_the_adaptive_fmu_is_the_c_library(libraries, tmp_path) -> None:
    """export-fmu takes adaptation: the FMU (FMPy's FMI 2.0 slave) applies the C library's
    duties over the mismatched case 2 (the same ctrl.c, the same flags: measured equal)."""
    from pmsg_nmpc.export.board import FmuBoard
    from pmsg_nmpc.export.fmu import export_fmu

    sc = adaptive_case2()
    board = FmuBoard(export_fmu(sc, tmp_path / "adapt.fmu"), sc)
    try:
        fmu = run_with(sc, board)
    finally:
        board.close()
    c = run_with(sc, CBoard(libraries(sc), sc))
    for col in ("d_d", "d_q"):
        assert float(np.max(np.abs(fmu[col] - c[col]))) <= 1e-9


# --- adaptation with a dead time (the Python board) ---


def learnt_flux_error(sc: Scenario) -> tuple[float, float]:
    """The board's filtered flux estimate ψ at the run's end against the plant's ψ at the
    estimator's filtered currents (relative, d and q)."""
    board = make_board(sc)
    run_with(sc, board)
    assert board._adaptation is not None
    est = board._adaptation.estimator
    assert est._filtered is not None and est.psi is not None
    i_d, i_q = est._filtered[2], est._filtered[3]
    m = sc.plant_machine
    true = (m.L_d * i_d + m.lambda_m, m.L_q * i_q)
    return est.psi[0] / true[0] - 1.0, est.psi[1] / true[1] - 1.0


def test_the_learnt_flux_stays_within_2_percent_with_a_3us_dead_time() -> None:
    """Case 2 on the switching model with a 3 µs dead time (compensated by the current
    loop) and the mismatched plant: the learnt ψ_d and ψ_q within 2 % of the plant's
    (measured −0.37 % and −0.26 %; the target of docs/saturation.md). Without the
    correction the duty's voltage holds the dead time's 43 V and ψ_d comes out half the
    plant's (measured −51 %)."""
    sc = adaptive_case2("switching", dead_time=3e-6)
    error = learnt_flux_error(sc)
    assert max(abs(e) for e in error) < 0.02, error


def test_adaptation_with_an_uncompensated_dead_time_is_refused() -> None:
    sc = load_scenario("case2").with_options(model="switching")
    with pytest.raises(ParameterError, match="dead_time_comp_s"):
        replace(sc, dead_time=3e-6, nmpc=replace(sc.nmpc, adapt=True))
    loop = replace(sc.current_loop, dead_time_comp_s=3e-6)
    replace(sc, dead_time=3e-6, current_loop=loop, nmpc=replace(sc.nmpc, adapt=True))  # fine
