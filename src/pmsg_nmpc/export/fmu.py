"""``export-fmu``: the exported C controller as an FMI 2.0 co-simulation FMU.

The FMU is a zip of ``modelDescription.xml``, ``binaries/linux64/<id>.so`` (compiled
here) and ``sources/`` (the C library of ``c_library``, the wrapper ``fmu.c`` and the
FMI 2.0 headers, BSD-2-licensed, vendored from FMPy with their notice), so a tool on
another platform can build it from source. Inputs: the measured signals; outputs: the
duties and references; a communication step of 25 µs (a whole multiple is accepted, the
inputs then held).
"""

from __future__ import annotations

import hashlib
import platform
import sys
import tempfile
import uuid
import zipfile
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from xml.sax.saxutils import escape

from pmsg_nmpc.export.c_library import (
    OPT_FLAGS,
    SOURCES,
    STRICT_FLAGS,
    ExportError,
    check_exportable,
    export_c,
    run_compiler,
)
from pmsg_nmpc.native import find_compiler
from pmsg_nmpc.sim.scenario import Scenario

MODEL_IDENTIFIER = "pmsg_nmpc_controller"
FMI_HEADERS = ("fmi2Functions.h", "fmi2FunctionTypes.h", "fmi2TypesPlatform.h")
# Force-included in the binary's files: the oldest symbol versions (glibc >= 2.17).
GLIBC_HEADER = "fmu_glibc.h"
# The newest glibc symbol version the binary may need.
OLDEST_GLIBC = (2, 17)


@dataclass(frozen=True)
class FmuVariable:
    """One variable of the FMU (value reference, FMI type, causality, unit, description)."""

    name: str
    vr: int
    kind: str  # "Real" or "Integer"
    causality: str  # "input", "output" or "parameter"
    unit: str
    description: str


# The value references are those of templates/fmu.c.
VARIABLES = (
    FmuVariable("i_a", 0, "Real", "input", "A", "phase current a"),
    FmuVariable("i_b", 1, "Real", "input", "A", "phase current b"),
    FmuVariable("i_c", 2, "Real", "input", "A", "phase current c"),
    FmuVariable("theta", 3, "Real", "input", "rad", "electrical angle"),
    FmuVariable("omega_r", 4, "Real", "input", "rad/s", "electrical speed"),
    FmuVariable("v_dc", 5, "Real", "input", "V", "bus voltage"),
    FmuVariable("i_load", 6, "Real", "input", "A", "DC load current"),
    FmuVariable("d_a", 10, "Real", "output", "1", "phase-a duty in [-1, 1], from the step's end"),
    FmuVariable("d_b", 11, "Real", "output", "1", "phase-b duty in [-1, 1], from the step's end"),
    FmuVariable("d_c", 12, "Real", "output", "1", "phase-c duty in [-1, 1], from the step's end"),
    FmuVariable("d_d", 13, "Real", "output", "1", "d-axis duty from the step's end on"),
    FmuVariable("d_q", 14, "Real", "output", "1", "q-axis duty from the step's end on"),
    FmuVariable("i_d_ref", 15, "Real", "output", "A", "d-current reference in use"),
    FmuVariable("i_q_ref", 16, "Real", "output", "A", "q-current reference in use"),
    FmuVariable("d_d_applied", 17, "Real", "output", "1", "d-axis duty applied over the step"),
    FmuVariable("d_q_applied", 18, "Real", "output", "1", "q-axis duty applied over the step"),
    FmuVariable("i_load_used", 19, "Real", "output", "A", "load current the NMPC uses"),
    FmuVariable("e_int", 20, "Real", "output", "V.s", "NMPC integral state after its last step"),
    FmuVariable("trip_value", 21, "Real", "output", "", "the value that tripped: A, V, rad/s, rad"),
    FmuVariable("i_d0", 30, "Real", "parameter", "A", "start: d current"),
    FmuVariable("i_q0", 31, "Real", "parameter", "A", "start: q current"),
    FmuVariable("d_d0", 32, "Real", "parameter", "1", "start: d duty being applied"),
    FmuVariable("d_q0", 33, "Real", "parameter", "1", "start: q duty being applied"),
    FmuVariable("i_d_ref0", 34, "Real", "parameter", "A", "start: d reference in force"),
    FmuVariable("i_q_ref0", 35, "Real", "parameter", "A", "start: q reference in force"),
    FmuVariable("e_int0", 36, "Real", "parameter", "V.s", "start: NMPC integral state"),
    FmuVariable("v_dc0", 37, "Real", "parameter", "V", "start: bus voltage"),
    FmuVariable("gates_on", 0, "Integer", "output", "", "0 after a protection trip"),
    FmuVariable("nmpc_fallbacks", 1, "Integer", "output", "", "NMPC steps not solved"),
    FmuVariable("nmpc_iterations", 2, "Integer", "output", "", "SQP iterations, last solve"),
    FmuVariable("nmpc_ran", 3, "Integer", "output", "", "1 if the NMPC ran in the step"),
    FmuVariable("nmpc_status", 4, "Integer", "output", "", "last NMPC step: CTRL_STATUS_*"),
    FmuVariable("nmpc_applied", 5, "Integer", "output", "", "last NMPC step: CTRL_APPLIED_*"),
    FmuVariable("trip_cause", 6, "Integer", "output", "", "CTRL_TRIP_* of the trip, 0: none"),
    FmuVariable(
        "nmpc_warm", 10, "Integer", "parameter", "", "start: 1 keeps the NMPC's pre-roll, 0: e_int0"
    ),
    FmuVariable(
        "steady", 11, "Integer", "parameter", "", "start: 1 observer at the steady load, 0: 0 A"
    ),
)


def compensated_timing(name: str, t_d: float) -> str:
    """What the description of variable ``name`` adds with the dead time ``t_d`` (s)
    compensated: the law assumes what ``sim.loop`` does (docs/deployment.md, "The FMU"),
    the currents and the bus sampled t_d/2 after the carrier peak, the angle at the peak,
    and the duty applied over the next carrier period, whose pulses the dead time centres
    t_d/2 late (the law's modulation angle allows for it)."""
    half = f"t_d/2 = {0.5 * t_d * 1e6:g} us"
    if name in ("i_a", "i_b", "i_c", "v_dc", "i_load"):
        return f", sampled {half} after the PWM carrier's peak"
    if name == "theta":
        return ", at the PWM carrier's peak"
    if name in ("d_a", "d_b", "d_c", "d_d", "d_q"):
        return f": apply it over the next carrier period (its angle allows for the {half} shift)"
    return ""


def export_fmu(scenario: Scenario, out: Path) -> Path:
    """Write the FMU of ``scenario``'s controller to the file ``out`` (.fmu)."""
    check_exportable(scenario)
    if scenario.current_loop.delay != 1:
        raise ExportError(
            "current_loop delay = 0: the FMU's outputs act from the end of its step, the "
            "one-sample delay; export-c supports delay 0"
        )
    out = Path(out)
    if out.suffix != ".fmu":
        raise ExportError(f"--out {out}: the file name must end in .fmu")
    if not sys.platform.startswith("linux") or platform.machine() not in ("x86_64", "AMD64"):
        raise ExportError("export-fmu builds the linux64 binary: run it on x86-64 Linux")
    staged = out.with_name(out.name + ".tmp")  # renamed to out once whole
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        staged.write_bytes(b"")
    except OSError as exc:
        raise ExportError(f"--out {out}: cannot write there ({exc.strerror or exc})") from None
    try:
        with tempfile.TemporaryDirectory(prefix="pmsg-nmpc-fmu-") as tmp_name:
            tmp = Path(tmp_name)
            sources = tmp / "sources"
            export_c(scenario, sources, example=False)
            for name in ("main.c", "Makefile"):
                (sources / name).unlink()
            digest = hashlib.sha256()
            for name in SOURCES:
                digest.update((sources / name).read_bytes())
            guid = "{" + str(uuid.uuid5(uuid.NAMESPACE_URL, digest.hexdigest())) + "}"
            wrapper = _template("fmu.c").replace("@GUID@", guid)
            # repr of a finite float is a C double literal (it has a "." or an exponent)
            wrapper = wrapper.replace("@V_REF@", repr(float(scenario.bus.v_ref)))
            (sources / "fmu.c").write_text(wrapper)
            for name in FMI_HEADERS:
                (sources / name).write_text(_template(f"fmi2/{name}"))
            (sources / GLIBC_HEADER).write_text(_template(GLIBC_HEADER))
            binary = tmp / "binaries" / "linux64" / f"{MODEL_IDENTIFIER}.so"
            binary.parent.mkdir(parents=True)
            _compile(sources, binary)
            (tmp / "modelDescription.xml").write_text(model_description(scenario, guid))
            with zipfile.ZipFile(staged, "w", zipfile.ZIP_DEFLATED) as z:
                z.write(tmp / "modelDescription.xml", "modelDescription.xml")
                z.write(binary, f"binaries/linux64/{binary.name}")
                for path in sorted(sources.iterdir()):
                    z.write(path, f"sources/{path.name}")
            staged.replace(out)
    except BaseException:
        staged.unlink(missing_ok=True)
        raise
    return out


def _template(name: str) -> str:
    return resources.files("pmsg_nmpc.export").joinpath("templates", name).read_text()


def _compile(sources: Path, binary: Path) -> None:
    compiler = find_compiler()
    if compiler is None:
        raise ExportError("no C compiler found ($CC, cc, gcc)")
    objects = []
    for name, flags in (
        ("ctrl.c", STRICT_FLAGS),
        ("embedded_nmpc.c", STRICT_FLAGS),
        ("fmu.c", STRICT_FLAGS),
    ):
        obj = binary.parent / f"{Path(name).stem}.o"
        source = str(sources / name)
        compat = ("-include", str(sources / GLIBC_HEADER))  # loads on glibc >= 2.17
        run_compiler([compiler, *flags, *OPT_FLAGS, "-fPIC", *compat, "-c", source, "-o", str(obj)])
        objects.append(obj)
    run_compiler([compiler, "-shared", *map(str, objects), "-o", str(binary), "-lm"])
    for path in objects:
        path.unlink()


def model_description(scenario: Scenario, guid: str) -> str:
    """modelDescription.xml of the FMU (FMI 2.0, co-simulation, fixed step)."""
    T_s = scenario.current_loop.T_s
    t_d = scenario.current_loop.dead_time_comp_s
    units = sorted({v.unit for v in VARIABLES if v.unit})
    rows = []
    for v in VARIABLES:
        if t_d > 0.0:  # where a master samples, and the pulses it then modulates
            v = replace(v, description=v.description + compensated_timing(v.name, t_d))
        if v.name == "i_load" and not scenario.load_measured:
            v = replace(v, description="DC load current: not used, the load observer estimates it")
        # fmu.c's defaults: 0, and the bus at v_ref
        value = repr(scenario.bus.v_ref) if v.name == "v_dc0" else "0.0"
        value = "0" if v.kind == "Integer" else value
        if v.causality == "input":
            attrs, start = 'variability="continuous"', f' start="{value}"'
        elif v.causality == "output":
            attrs, start = 'variability="discrete" initial="calculated"', ""
        else:
            attrs, start = 'variability="fixed" initial="exact"', f' start="{value}"'
        unit = f' unit="{escape(v.unit)}"' if v.unit and v.kind == "Real" else ""
        body = f"<{v.kind}{start}{unit}/>"
        rows.append(
            f'    <ScalarVariable name="{v.name}" valueReference="{v.vr}" '
            f'causality="{v.causality}" {attrs} description="{escape(v.description)}">\n'
            f"      {body}\n    </ScalarVariable>"
        )
    outputs = [i + 1 for i, v in enumerate(VARIABLES) if v.causality == "output"]
    unknowns = "\n".join(f'      <Unknown index="{i}"/>' for i in outputs)
    unit_defs = "\n".join(f'    <Unit name="{escape(u)}"/>' for u in units)
    sources = "\n".join(
        f'      <File name="{name}"/>' for name in ("ctrl.c", "embedded_nmpc.c", "fmu.c")
    )
    description = escape(f"pmsg-nmpc controller of scenario {scenario.name}")
    return f"""<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="{escape(scenario.name)}_controller"
  guid="{guid}" description="{description}" generationTool="pmsg-nmpc export-fmu"
  variableNamingConvention="flat" numberOfEventIndicators="0">
  <CoSimulation modelIdentifier="{MODEL_IDENTIFIER}" canHandleVariableCommunicationStepSize="false"
    canBeInstantiatedOnlyOncePerProcess="true" canNotUseMemoryManagementFunctions="false">
    <SourceFiles>
{sources}
    </SourceFiles>
  </CoSimulation>
  <UnitDefinitions>
{unit_defs}
  </UnitDefinitions>
  <DefaultExperiment startTime="0.0" stopTime="{scenario.duration!r}" stepSize="{T_s!r}"/>
  <ModelVariables>
{chr(10).join(rows)}
  </ModelVariables>
  <ModelStructure>
    <Outputs>
{unknowns}
    </Outputs>
    <InitialUnknowns>
{unknowns}
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
"""
