"""The FMI 2.0 co-simulation FMU of the controller: FMPy finds nothing to object to, and
as a board in the project's simulator (``export.board.FmuBoard``) it is the Python board
and the ctypes-loaded C library.

Needs FMPy (the ``test`` extra) and a C compiler; x86-64 Linux (the FMU's binary).
"""

from __future__ import annotations

import platform
import shutil
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest

fmpy = pytest.importorskip("fmpy")
from fmpy.model_description import read_model_description  # noqa: E402
from fmpy.validation import validate_fmu  # noqa: E402

from pmsg_nmpc.cli import main  # noqa: E402
from pmsg_nmpc.export.board import CBoard, FmuBoard, reference_board  # noqa: E402
from pmsg_nmpc.export.c_library import compile_shared, export_c  # noqa: E402
from pmsg_nmpc.export.fmu import export_fmu  # noqa: E402
from pmsg_nmpc.sim.build import run_with  # noqa: E402
from pmsg_nmpc.sim.scenario import load_scenario  # noqa: E402

pytestmark = [
    pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None,
                       reason="needs a C compiler (cc or gcc)"),
    pytest.mark.skipif(not (sys.platform.startswith("linux") and platform.machine() == "x86_64"),
                       reason="the FMU carries a linux64 binary"),
]  # fmt: skip


@pytest.fixture(scope="module")
def case1_fmu(tmp_path_factory) -> Path:
    return export_fmu(load_scenario("case1"), tmp_path_factory.mktemp("fmu") / "case1.fmu")


def test_fmu_validates_and_has_its_parts(case1_fmu) -> None:
    assert validate_fmu(str(case1_fmu)) == []
    names = set(zipfile.ZipFile(case1_fmu).namelist())
    assert {"modelDescription.xml", "binaries/linux64/pmsg_nmpc_controller.so"} <= names
    for source in ("ctrl.c", "ctrl.h", "ctrl_params.h", "embedded_nmpc.c", "embedded_nmpc.h",
                   "current_law.h", "fmu.c", "fmi2Functions.h", "fmi2FunctionTypes.h",
                   "fmi2TypesPlatform.h"):  # fmt: skip
        assert f"sources/{source}" in names
    md = read_model_description(str(case1_fmu))
    assert md.fmiVersion == "2.0" and md.coSimulation is not None
    assert float(md.defaultExperiment.stepSize) == 25e-6
    start = {v.name: v.start for v in md.modelVariables if v.causality == "parameter"}
    assert start["v_dc0"] == "540.0" and start["nmpc_warm"] == "0"


def run_fmu(sc, fmu_path: Path):
    board = FmuBoard(fmu_path, sc)
    try:
        return run_with(sc, board)
    finally:
        board.close()


def test_fmu_board_is_the_python_board(case1_fmu) -> None:
    """Case 1 with its load step on the averaged model, the same simulation with the
    Python board and with the FMU (FMPy's FMI 2.0 slave, one 25 µs doStep per sample,
    started through its parameters after the NMPC's pre-roll): the duties to 1e-9, the
    same SQP iterations at every NMPC step, no fallback (as the C board's test)."""
    sc = load_scenario("case1")
    py, fmu = run_with(sc, reference_board(sc)), run_fmu(sc, case1_fmu)
    assert py.data.shape == fmu.data.shape and not fmu.ended_early
    for col in ("d_d", "d_q"):
        assert np.max(np.abs(py[col] - fmu[col])) <= 1e-9, col
    assert [s.iterations for s in py.outer_stats] == [s.iterations for s in fmu.outer_stats]
    assert not any(s.fallback for s in fmu.outer_stats) and not fmu.trips
    # the run is a real closed loop through the 40 ms load step: the bus dips and recovers
    t, v = fmu["t"], fmu["v_dc"]
    assert v[t > 0.04].min() < 535.0 and abs(v[-1] - 540.0) < 1.0


def test_fmu_trips_as_the_c_library(case1_fmu, tmp_path) -> None:
    """Case 1 stepping to 145 kW (beyond the machine at 7000 rpm) on a plant whose L_q
    is 30 % above the controller's: the FMU and the C
    library of the same controller through ctypes trip on overcurrent at the same
    sample with the same value, the same duties before (the same C code compiled with
    the same flags: measured equal) and 0 after."""
    from dataclasses import replace

    from pmsg_nmpc.plant.loads import LoadProfile

    sc = load_scenario("case1")
    first = sc.load.segments[0]
    step = replace(first[1], power=145e3 - sc.plant_bus.v_ref**2 / sc.plant_bus.R)
    sc = replace(
        sc,
        load=LoadProfile((first, (0.04, step))),
        duration=0.05,
        plant_machine_changes=(("L_q", "+30%"),),
    )
    d = tmp_path / "lib"
    export_c(sc, d, example=False)
    c = run_with(sc, CBoard(compile_shared(d, d / "libctrl.so"), sc))
    fmu = run_fmu(sc, case1_fmu)
    assert [(t.t_s, t.cause, t.value) for t in fmu.trips] == [
        (t.t_s, t.cause, t.value) for t in c.trips
    ]
    assert [t.cause for t in fmu.trips] == ["overcurrent"]
    assert fmu.data.shape == c.data.shape
    assert np.max(np.abs(fmu["d_q"] - c["d_q"])) <= 1e-9
    assert np.all(fmu["d_q"][fmu["t"] >= fmu.trips[0].t_s] == 0.0)


def test_a_compensated_fmu_samples_as_the_c_board(tmp_path) -> None:
    """With the dead time compensated (the 4 µs ramp down, cut to 10 ms) the FMU board
    samples t_d/2 after the carrier peak and the simulator integrates each period with
    the duty the FMU left for it (its outputs d_d, d_q: ``FmuBoard.d_next``), as with the
    C board: the same C compiled with the same flags, so the duties to 1e-9 (measured:
    equal). The model description tells a master where to sample. Sampled at the carrier
    peak instead, the FMU's duties leave the C board's by far more than that."""
    sc = load_scenario("faults/dead_time_4us_ramp_down").with_options(duration=0.01)
    assert sc.current_loop.dead_time_comp_s == 4e-6
    fmu_path = export_fmu(sc, tmp_path / "comp.fmu")
    assert validate_fmu(str(fmu_path)) == []
    about = {v.name: v.description for v in read_model_description(str(fmu_path)).modelVariables}
    assert "sampled t_d/2 = 2 us after the PWM carrier's peak" in about["i_a"]
    assert "next carrier period" in about["d_q"]
    export_c(sc, tmp_path / "lib", example=False)
    c = run_with(sc, CBoard(compile_shared(tmp_path / "lib", tmp_path / "libctrl.so"), sc))
    board = FmuBoard(fmu_path, sc)
    assert board.sample_delay == 2e-6
    try:
        fmu = run_with(sc, board)
        board.sample_delay = 0.0  # the FMU board as it was: sampled at the carrier peak
        at_peak = run_with(sc, board)
    finally:
        board.close()
    assert fmu.data.shape == c.data.shape and len(fmu.data) == 400 and not fmu.ended_early
    for col in ("d_d", "d_q"):
        assert np.max(np.abs(fmu[col] - c[col])) <= 1e-9, col
    assert fmu.trips == c.trips == ()
    assert np.max(np.abs(at_peak["d_d"] - c["d_d"])) > 0.05


def run_cli(args, capsys, monkeypatch) -> tuple[int, str]:
    monkeypatch.setattr(sys, "argv", ["pmsg-nmpc", *map(str, args)])
    with pytest.raises(SystemExit) as end:
        main()
    return end.value.code, capsys.readouterr().err


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["export-fmu", "nosuch", "--out", "{tmp}/a.fmu"], ("nosuch",)),
        (["export-fmu", "case1", "--out", "{tmp}/a.zip"], (".fmu",)),
        (["export-fmu", "case1", "--out", "{tmp}/file/a.fmu"], ("cannot write",)),
        (["export-fmu", "{tmp}/delay0.toml", "--out", "{tmp}/a.fmu"], ("delay = 0",)),
    ],
)
def test_bad_input(tmp_path, capsys, monkeypatch, args, words) -> None:
    (tmp_path / "file").write_text("")
    case1 = Path(__file__).parent.parent / "src/pmsg_nmpc/sim/scenarios/case1.toml"
    (tmp_path / "delay0.toml").write_text(case1.read_text() + "\n[current_loop]\ndelay = 0\n")
    code, err = run_cli([a.format(tmp=tmp_path) for a in args], capsys, monkeypatch)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
    for word in words:
        assert word in lines[0], err


def test_fmu_binary_loads_on_glibc_2_17(case1_fmu, tmp_path) -> None:
    """The Linux binary needs no glibc symbol version newer than 2.17 (RHEL 7, Ubuntu
    14.04 and later load it): objdump -T lists every versioned symbol it imports."""
    import re
    import shutil
    import subprocess

    from pmsg_nmpc.export.fmu import OLDEST_GLIBC

    objdump = shutil.which("objdump")
    if objdump is None:
        pytest.skip("needs objdump (binutils)")
    with zipfile.ZipFile(case1_fmu) as z:
        binary = z.extract("binaries/linux64/pmsg_nmpc_controller.so", tmp_path)
    table = subprocess.run([objdump, "-T", binary], capture_output=True, text=True, check=True)
    versions = {
        tuple(int(x) for x in v.split(".")) for v in re.findall(r"GLIBC_([0-9.]+)", table.stdout)
    }
    assert versions and max(versions) <= OLDEST_GLIBC, sorted(versions)
    assert "hypot" in table.stdout  # the symbol the pinning is about is there
