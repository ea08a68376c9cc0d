"""The FMI 2.0 co-simulation FMU of the controller: FMPy finds nothing to object to, and
the project's plant driven by the FMU gives the ctypes-loaded C library's run.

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
from fmpy.fmi2 import FMU2Slave  # noqa: E402
from fmpy.model_description import read_model_description  # noqa: E402
from fmpy.validation import validate_fmu  # noqa: E402

from pmsg_nmpc.cli import main  # noqa: E402
from pmsg_nmpc.export.c_library import compile_shared, export_c  # noqa: E402
from pmsg_nmpc.export.fmu import export_fmu  # noqa: E402
from pmsg_nmpc.export.sil import CStepper, run_stepwise, steady_start  # noqa: E402
from pmsg_nmpc.scenario import load_scenario  # noqa: E402

pytestmark = [
    pytest.mark.skipif(shutil.which("cc") is None and shutil.which("gcc") is None,
                       reason="needs a C compiler (cc or gcc)"),
    pytest.mark.skipif(not (sys.platform.startswith("linux") and platform.machine() == "x86_64"),
                       reason="the FMU carries a linux64 binary"),
]  # fmt: skip


class FmuStepper:
    """The FMU through FMPy's FMI 2.0 slave, with CStepper's face."""

    def __init__(self, path: Path, unzipdir: Path) -> None:
        md = read_model_description(str(path))
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.inputs = [self.vr[n] for n in ("i_a", "i_b", "i_c", "theta", "omega_r", "v_dc",
                                            "i_load")]  # fmt: skip
        self.outputs = [self.vr["d_d"], self.vr["d_q"]]
        self.fmu = FMU2Slave(
            guid=md.guid,
            unzipDirectory=str(unzipdir),
            modelIdentifier=md.coSimulation.modelIdentifier,
            instanceName="controller",
        )
        self.step_size = float(md.defaultExperiment.stepSize)
        self.t = 0.0

    def start(self, start) -> None:
        f = self.fmu
        f.instantiate()
        f.setupExperiment(startTime=0.0)
        f.enterInitializationMode()
        names = ("i_d0", "i_q0", "d_d0", "d_q0", "e_int0", "v_dc0", "i_load0")
        values = [*start.i_dq, *start.d_dq, start.e_int, start.v_dc, start.i_load]
        f.setReal([self.vr[n] for n in names], values)
        f.exitInitializationMode()

    def step(self, i_abc, theta, omega_r, v_dc, i_load):
        self.fmu.setReal(self.inputs, [*i_abc, theta, omega_r, v_dc, i_load])
        self.fmu.doStep(currentCommunicationPoint=self.t, communicationStepSize=self.step_size)
        self.t += self.step_size
        d_d, d_q = self.fmu.getReal(self.outputs)
        return d_d, d_q

    @property
    def fallbacks(self) -> int:
        return int(self.fmu.getInteger([self.vr["nmpc_fallbacks"]])[0])

    def close(self) -> None:
        self.fmu.terminate()
        self.fmu.freeInstance()


@pytest.fixture(scope="module")
def case1_fmu(tmp_path_factory) -> Path:
    return export_fmu(load_scenario("case1"), tmp_path_factory.mktemp("fmu") / "case1.fmu")


def test_fmu_validates_and_has_its_parts(case1_fmu) -> None:
    assert validate_fmu(str(case1_fmu)) == []
    names = set(zipfile.ZipFile(case1_fmu).namelist())
    assert {"modelDescription.xml", "binaries/linux64/pmsg_nmpc_controller.so"} <= names
    for source in ("ctrl.c", "ctrl.h", "ctrl_params.h", "nmpc_solver.c", "fmu.c",
                   "fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h"):  # fmt: skip
        assert f"sources/{source}" in names
    md = read_model_description(str(case1_fmu))
    assert md.fmiVersion == "2.0" and md.coSimulation is not None
    assert float(md.defaultExperiment.stepSize) == 25e-6


def test_fmu_in_the_loop_matches_the_c_library(case1_fmu, tmp_path) -> None:
    """Case 1 with its load step (shortened to 60 ms) on the averaged model: the plant
    driven by the FMU (FMPy, 25 µs steps) and by the same C library through ctypes,
    from the same start. Tolerance 1e-9 on the duties, as the SIL test (the two are the
    same C code compiled with the same flags; measured: equal)."""
    sc = load_scenario("case1")
    lib_dir = tmp_path / "lib"
    export_c(sc, lib_dir, example=False)
    lib = compile_shared(lib_dir, lib_dir / "libctrl.so")
    start = steady_start(sc, lib)
    c = CStepper(lib, sc)
    c_rows, c_duties = run_stepwise(sc, c, start, 0.06)
    unzipdir = tmp_path / "unzipped"
    zipfile.ZipFile(case1_fmu).extractall(unzipdir)
    fmu = FmuStepper(case1_fmu, unzipdir)
    try:
        f_rows, f_duties = run_stepwise(sc, fmu, start, 0.06)
        assert fmu.fallbacks == 0
    finally:
        fmu.close()
    assert c.fallbacks == 0
    assert np.max(np.abs(c_duties - f_duties)) <= 1e-9
    assert np.max(np.abs(c_rows - f_rows)) <= 1e-9
    # the run is a real closed loop through the 40 ms load step: the bus dips and recovers
    t, v = c_rows[:, 0], c_rows[:, 1]
    assert v[t > 0.04].min() < 535.0 and abs(v[-1] - 540.0) < 1.0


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
    case1 = Path(__file__).parent.parent / "src/pmsg_nmpc/scenarios/case1.toml"
    (tmp_path / "delay0.toml").write_text(case1.read_text() + "\n[current_loop]\ndelay = 0\n")
    code, err = run_cli([a.format(tmp=tmp_path) for a in args], capsys, monkeypatch)
    lines = [line for line in err.splitlines() if line.strip()]
    assert code == 2 and len(lines) == 1 and lines[0].startswith("error: "), err
    for word in words:
        assert word in lines[0], err
