"""``export-c``: the whole controller of a scenario as a standalone C99 library.

The library is written from the designed Python objects, not from their control flow:
the current loop's per-axis gains, observer gains and model (``CurrentLoopDesign``), the
NMPC's NLP data and layout (``formulation.build_problem``) for the board's solver
``embedded_nmpc.c`` (the ``embedded`` backend's C, the same file), and the protection's
trip levels. ``templates/`` holds the hand-written C (``ctrl.h``, ``ctrl.c``, ``main.c``,
``Makefile``), beside ``current_law.h`` and ``embedded_nmpc.[ch]`` of
``pmsg_nmpc.native`` (one C source each, which the simulator and the ``embedded``
backend compile too); ``ctrl_params.h`` is generated here with every parameter as
``static const`` data. ``board.CBoard`` runs the compiled library in the project's
simulator in place of the Python board (whose NMPC then uses the ``embedded`` backend).

What the C controller does not have is refused with the reason (``ExportError``): an
outer controller other than the NMPC. Where it differs from
the Python controller (docs/deployment.md): the NMPC's cold start and its last fallback,
which in Python use the static optimum (a nonlinear solve with scipy); with
``[nmpc] adapt`` the C has the flux estimator (``ctrl_params.h``'s ``CTRL_EST_*``) and
its estimates in the NMPC's problem data and the current loop's model, but not the
learnt machine's static optimum.
"""

from __future__ import annotations

import math
import re
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass, fields, replace
from importlib import resources
from pathlib import Path

import numpy as np

from pmsg_nmpc.control.current_loop import CurrentLoopParams
from pmsg_nmpc.control.current_loop.controller import (
    GOVERN_CURRENT,
    GOVERN_VOLTAGE,
    dead_time_gains,
    device_drop_gain,
)
from pmsg_nmpc.control.flux_estimator import RELEARN, FluxEstimatorParams
from pmsg_nmpc.control.load_observer import LoadObserver
from pmsg_nmpc.control.nmpc.embedded import HEADER_NAME, SOURCE_NAME, solver_params, source_text
from pmsg_nmpc.control.nmpc.formulation import NmpcParams, NmpcProblem, build_problem
from pmsg_nmpc.control.protection import ProtectionParams
from pmsg_nmpc.control.voltage_scale import KAPPA_RANGE
from pmsg_nmpc.control.voltage_scale import TIME_CONSTANT_S as VS_TIME_CONSTANT_S
from pmsg_nmpc.errors import PmsgNmpcError
from pmsg_nmpc.native import find_compiler
from pmsg_nmpc.sim.build import design_current_loop
from pmsg_nmpc.sim.scenario import Scenario

# The files a firmware project needs (export_c also writes the host example: main.c, the
# Makefile and example_input.csv).
SOURCES = ("ctrl.h", "current_law.h", "ctrl_params.h", "ctrl.c", HEADER_NAME, SOURCE_NAME)
# The C files compiled into the library.
C_FILES = ("ctrl.c", SOURCE_NAME)
# The current law: shipped as it is from the native package (kernels.c includes it too).
LAW_HEADER = "current_law.h"
# Warning flags every file passes, the solver's too.
STRICT_FLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror")
OPT_FLAGS = ("-O2",)


class ExportError(PmsgNmpcError):
    """The scenario cannot be exported, or the output cannot be written."""


@dataclass(frozen=True)
class ExportedLibrary:
    """An exported library: its folder and the files written there."""

    directory: Path
    files: tuple[Path, ...]


# The tuning fields the C controller implements (ctrl_params.h bakes them or they choose
# how the NLP is built or solved the same way). A field added to the Python controller
# later is refused when it is not at its default, until the export implements it.
_KNOWN_FIELDS = {
    NmpcParams: {
        "T_s", "N", "Q_diag", "R_diag", "slack_linear", "slack_quadratic", "backend",
        "warm_start", "time_budget", "max_iter", "tol", "ipopt_tol", "voltage_margin",
        "learn_voltage", "current_lag", "adapt",
        # The host-clock deadline: the exported solver has no host clock and is bounded
        # by the iteration cap (and ctrl.c's optional CTRL_NOW_US budget) instead.
        "deadline_share",
        "early_tol",
    },
    CurrentLoopParams: {
        "T_s", "delay", "pole_radius", "pole_center", "gain_bound", "integral_action",
        "current_noise_std", "process_noise_std", "disturbance_noise_std", "decoupling",
        "d_max", "dead_time_comp_s", "dead_time_comp_band_A", "device_drop_comp_V",
    },
    ProtectionParams: {
        "enabled", "overcurrent_factor", "overcurrent_filter_s", "overvoltage_factor",
        "undervoltage_factor", "restart_after_s",
    },
}  # fmt: skip


def check_exportable(scenario: Scenario) -> None:
    """``ExportError`` naming what the C controller does not implement, if anything."""
    for params in (scenario.nmpc, scenario.current_loop, scenario.protection):
        default = type(params)()
        for f in fields(params):
            known = f.name in _KNOWN_FIELDS[type(params)]
            if not known and getattr(params, f.name) != getattr(default, f.name):
                raise ExportError(
                    f"{type(params).__name__}.{f.name}: not implemented in the C "
                    "controller (only its default can be exported)"
                )
    if scenario.controller != "nmpc":
        raise ExportError(
            f"controller = {scenario.controller!r}: only the NMPC outer controller is "
            'exported (for the tuned preset: controller = "nmpc" with its [nmpc] Q_diag, '
            "R_diag and current_lag, docs/nmpc.md)"
        )


def export_c(scenario: Scenario, out: Path, example: bool = True) -> ExportedLibrary:
    """Write the C library of ``scenario``'s controller into the folder ``out``; with
    ``example``, also ``example_input.csv`` for main.c (a Python run of the scenario)."""
    check_exportable(scenario)
    out = Path(out)
    _check_writable(out)
    problem = build_problem(scenario.machine, scenario.bus, scenario.nmpc)
    values = _template_values(scenario, problem)
    written = []
    for name in ("ctrl.h", "ctrl.c", "main.c", "Makefile"):
        text = _fill(_template(name), values)
        written.append(_write(out / name, text))
    law = resources.files("pmsg_nmpc.native").joinpath(LAW_HEADER).read_text()
    written.append(_write(out / LAW_HEADER, law))
    written.append(_write(out / "ctrl_params.h", params_header(scenario, problem)))
    written.append(_write(out / HEADER_NAME, solver_header(scenario.nmpc.N)))
    written.append(_write(out / SOURCE_NAME, source_text(SOURCE_NAME)))
    if example:
        written.append(_write(out / "example_input.csv", example_input(scenario)))
    return ExportedLibrary(out, tuple(written))


def solver_header(N: int) -> str:
    """embedded_nmpc.h with the exported horizon as its default ENMPC_N (so that every
    file compiled with it agrees without a -D flag)."""
    text = source_text(HEADER_NAME)
    default = "#define ENMPC_N 10\n"
    if default not in text:
        raise ExportError("embedded_nmpc.h: the default horizon line changed")
    return text.replace(default, f"#define ENMPC_N {int(N)}\n")


def _template(name: str) -> str:
    return resources.files("pmsg_nmpc.export").joinpath("templates", name).read_text()


def _fill(text: str, values: dict[str, str]) -> str:
    for key, value in values.items():
        text = text.replace(f"@{key}@", value)
    left = re.findall(r"@[A-Z_0-9]+@", text)
    if left:
        raise AssertionError(f"template placeholders left: {sorted(set(left))}")
    return text


def _template_values(scenario: Scenario, problem: NmpcProblem) -> dict:
    cl, nmpc = scenario.current_loop, scenario.nmpc
    return {
        "SCENARIO": scenario.name,
        "T_S_FAST": c_double(cl.T_s),
        "T_S_SLOW": c_double(nmpc.T_s),
        "SLOW_RATIO": str(round(nmpc.T_s / cl.T_s)),
        "DELAY": str(cl.delay),
        "LOAD_MEASURED": str(int(scenario.load_measured)),
        "LEARN_VOLTAGE": str(int(nmpc.learn_voltage)),
        "ADAPT": str(int(nmpc.adapt)),
        "N": str(nmpc.N),
        "NW": str(problem.n_w),
        "NG": str(problem.n_g),
        "STRICT_FLAGS": " ".join(STRICT_FLAGS),
        "OPT_FLAGS": " ".join(OPT_FLAGS),
    }


def c_double(x: float) -> str:
    """A C literal that parses to exactly the double ``x`` (repr round-trips)."""
    x = float(x)
    if math.isinf(x):
        return "HUGE_VAL" if x > 0 else "-HUGE_VAL"
    if not math.isfinite(x):
        raise ValueError(f"not a finite number: {x}")
    text = repr(x)
    return text if any(c in text for c in ".e") else text + ".0"


def params_header(scenario: Scenario, problem: NmpcProblem) -> str:
    """ctrl_params.h: every parameter of the designed controller as static const data."""
    design = design_current_loop(scenario.machine, scenario.current_loop)
    m, bus, nmpc, prot = scenario.machine, scenario.bus, scenario.nmpc, scenario.protection
    ax = (design.d, design.q)
    delay = design.params.delay
    k_u = [float(a.K[0, 1]) for a in ax] if delay else [0.0, 0.0]
    tau = prot.overcurrent_filter_s
    alpha = 1.0 if tau == 0.0 else 1.0 - math.exp(-scenario.current_loop.T_s / tau)
    budget = nmpc.time_budget
    vs_alpha = -math.expm1(-scenario.current_loop.T_s / VS_TIME_CONSTANT_S)
    observer = LoadObserver(bus, replace(scenario.load_observer, T_s=scenario.current_loop.T_s))
    lines = [
        f"/* ctrl_params.h: the designed controller of scenario {scenario.name!r} (generated",
        " * by `pmsg-nmpc export-c`; do not edit: export again). SI units. */",
        "#ifndef CTRL_PARAMS_H",
        "#define CTRL_PARAMS_H",
        "#include <math.h>",
        "",
        "/* Machine model the controller was designed for. */",
        _scalar("double", "CTRL_L_D", m.L_d, "H"),
        _scalar("double", "CTRL_L_Q", m.L_q, "H"),
        _scalar("double", "CTRL_LAMBDA_M", m.lambda_m, "V s, PM flux linkage"),
        _scalar("double", "CTRL_R_S", m.r_s, "Ohm"),
        _scalar("double", "CTRL_I_PEAK", m.i_peak, "A, phase-current peak limit"),
        "/* Bus. */",
        _scalar("double", "CTRL_V_REF", bus.v_ref, "V, bus reference v*"),
        _scalar("double", "CTRL_BUS_R", bus.R, "Ohm, bleeder resistance"),
        "",
        "/* Current loop: per-axis (d, q) model i(k+1) = a i(k) + b u(k-1), gains, observer:",
        " * the gains of the law of current_law.h. */",
        _law_gains(
            "CTRL_LAW_GAINS",
            {
                "a": ([a.a for a in ax], "-"),
                "b": ([a.b for a in ax], "A/V"),
                "hold": ([(1.0 - a.a) / a.b for a in ax], "V/A, (1-a)/b"),
                "l_i": ([a.observer_gain for a in ax], "-, observer"),
                "l_delta": ([a.disturbance_gain for a in ax], "-"),
                "T": ([a.T for a in ax], "V/A, reference feed-forward"),
                "k_i": ([float(a.K[0, 0]) for a in ax], "V/A"),
                "k_u": (k_u, "V/V, on the delay state"),
            },
            design.params.d_max,
            (GOVERN_CURRENT * design.machine.i_peak, GOVERN_VOLTAGE),
            delay,
            dead_time_gains(design.params),
            device_drop_gain(design.params),
        ),
        _array("double", "CTRL_MODEL_A0", [a.a for a in ax], "-, a in double for the model"),
        _array("double", "CTRL_MODEL_B0", [a.b for a in ax], "A/V, b in double for the model"),
        _scalar(
            "int",
            "CTRL_DECOUPLING_DISCRETE",
            int(design.params.decoupling == "discrete"),
            "1: exact ZOH decoupling, 0: eq. (ctrlmods)",
        ),
        _scalar("double", "CTRL_SQRT3_2", math.sqrt(3.0) / 2.0, "-"),
        "",
        "/* The learnt voltage requirement kappa (VoltageScale), with CTRL_LEARN_VOLTAGE. */",
        _scalar("double", "CTRL_VS_ALPHA", vs_alpha, "-, first-order step per fast sample"),
        _scalar("double", "CTRL_VS_MIN", KAPPA_RANGE[0], "-, kappa's range"),
        _scalar("double", "CTRL_VS_MAX", KAPPA_RANGE[1], "-"),
        "",
        *(_estimator_params(scenario) if nmpc.adapt else []),
        "/* NMPC: solver settings, the NLP's bounds and layout (formulation.build_problem). */",
        _scalar("double", "CTRL_NMPC_TOL", nmpc.tol, "primal and dual infeasibility"),
        _scalar("int", "CTRL_NMPC_MAX_ITER", nmpc.max_iter, "SQP iterations"),
        _scalar(
            "double",
            "CTRL_NMPC_TIME_BUDGET_US",
            0.0 if budget is None else budget * 1e6,
            "us, 0: none; enforced only with CTRL_NOW_US",
        ),
        _scalar("int", "CTRL_WARM_SHIFT", int(nmpc.warm_start == "shift"), "1: shifted warm start"),
        _scalar(
            "double", "CTRL_NMPC_EARLY_TOL", nmpc.early_tol, "row violation of an iterate applied"
        ),
        _solver_params("CTRL_ENMPC_PARAMS", solver_params(problem.data, nmpc)),
        _array("double", "CTRL_LBW", problem.lbw, "variable lower bounds"),
        _array("double", "CTRL_UBW", problem.ubw, "variable upper bounds"),
        _array("double", "CTRL_LBG", problem.lbg, "constraint lower bounds"),
        _array("double", "CTRL_UBG", problem.ubg, "constraint upper bounds"),
        _int_matrix("CTRL_IDX_X", problem.idx_x, "indices of x_1..x_N = (v_dc, e_int)"),
        _int_matrix("CTRL_IDX_U", problem.idx_u, "indices of u_0..u_N-1 = (i_d, i_q)"),
        _int_array("CTRL_SHIFT_W", problem.shift_w, "one-stage shift of the variables"),
        _int_array("CTRL_SHIFT_G", problem.shift_g, "one-stage shift of the constraints"),
        "",
        "/* Load observer (used without a load-current sensor): bus model and Kalman gains. */",
        _scalar("ctrl_real", "CTRL_OBS_BUS_A", observer.a, "-, v_k+1 = a v_k + b (i_bridge - i_L)"),
        _scalar("ctrl_real", "CTRL_OBS_BUS_B", observer.b, "V/A"),
        _scalar("ctrl_real", "CTRL_OBS_GAIN_V", observer.gain[0], "-"),
        _scalar("ctrl_real", "CTRL_OBS_GAIN_I", observer.gain[1], "A/V"),
        "",
        "/* Protection (trips on the measured phase currents and v_dc). */",
        _scalar("int", "CTRL_PROT_ENABLED", int(prot.enabled), "0: never trips"),
        _scalar("ctrl_real", "CTRL_PROT_I_MAX", prot.overcurrent_factor * m.i_peak, "A"),
        _scalar("ctrl_real", "CTRL_PROT_ALPHA", alpha, "-, overcurrent filter per sample"),
        _scalar("ctrl_real", "CTRL_PROT_V_HIGH", prot.overvoltage_factor * bus.v_max, "V"),
        _scalar("ctrl_real", "CTRL_PROT_V_LOW", prot.undervoltage_factor * bus.v_min, "V"),
        _scalar("ctrl_real", "CTRL_PROT_V_ARM", bus.v_min, "V, undervoltage armed above"),
        _scalar("int", "CTRL_PROT_RESTARTS", int(prot.restart_after_s is not None), "1: restarts"),
        _scalar("double", "CTRL_PROT_RESTART_S", prot.restart_after_s or 0.0, "s, hold-off"),
        "",
        "#endif /* CTRL_PARAMS_H */",
        "",
    ]
    return "\n".join(lines)


def _estimator_params(scenario: Scenario) -> list[str]:
    """The flux estimator's tuning as ctrl_real constants (with ``[nmpc] adapt``): the
    numbers ``FluxEstimator`` computes with (its filters' steps, thresholds and bounds),
    each the same double."""
    m, T_s, est = scenario.machine, scenario.current_loop.T_s, FluxEstimatorParams()
    a = T_s / (est.time_constant_s + T_s)
    k = est.bound
    return [
        "/* The flux estimator (FluxEstimator, Adaptation), with CTRL_ADAPT. */",
        _scalar("ctrl_real", "CTRL_EST_A", a, "-, slow filters' step per fast sample"),
        _scalar("ctrl_real", "CTRL_EST_B", min(4.0 * a, 1.0), "-, fast filters' step"),
        _scalar("ctrl_real", "CTRL_EST_STEADY_A", est.steady_A, "A, steady currents"),
        _scalar("ctrl_real", "CTRL_EST_OMEGA_MIN", est.omega_min, "rad/s, excited above"),
        _scalar("ctrl_real", "CTRL_EST_I_Q_MIN", est.i_q_min, "A, L_q learnt above"),
        _scalar("ctrl_real", "CTRL_EST_R_S", m.r_s, "Ohm, the model's"),
        _scalar("ctrl_real", "CTRL_EST_L_D", m.L_d, "H, the model's"),
        _scalar("ctrl_real", "CTRL_EST_LAMBDA_M_LO", (1.0 - k) * m.lambda_m, "V s, bounds"),
        _scalar("ctrl_real", "CTRL_EST_LAMBDA_M_HI", (1.0 + k) * m.lambda_m, "V s"),
        _scalar("ctrl_real", "CTRL_EST_L_Q_LO", (1.0 - k) * m.L_q, "H"),
        _scalar("ctrl_real", "CTRL_EST_L_Q_HI", (1.0 + k) * m.L_q, "H"),
        _scalar("ctrl_real", "CTRL_RELEARN", RELEARN, "-, the users' renewal threshold"),
        "",
    ]


def _solver_params(name: str, values: dict[str, float]) -> str:
    """The solver's problem data as a static const ``enmpc_params_t`` (embedded_nmpc.h)."""
    lines = [f"static const enmpc_params_t {name} = {{"]
    for field, value in values.items():
        text = str(int(value)) if isinstance(value, int) else f"(enmpc_real){c_double(value)}"
        lines.append(f"  .{field} = {text},")
    lines.append("};")
    return "\n".join(lines)


def _scalar(ctype: str, name: str, value: float, unit: str) -> str:
    text = str(int(value)) if ctype == "int" else c_double(value)
    return f"static const {ctype} {name} = {text}; /* {unit} */"


def _array(ctype: str, name: str, values: Sequence[float] | np.ndarray, unit: str) -> str:
    items = [c_double(v) for v in values]
    return f"static const {ctype} {name}[{len(items)}] = /* {unit} */\n" + _wrap(items) + ";"


def _law_gains(
    name: str,
    axes: dict[str, tuple[Sequence[float], str]],
    d_max: float,
    govern: tuple[float, float],
    delay: int,
    dead_time: tuple[float, float],
    drop_comp: float,
) -> str:
    """The current law's gains as a static const ``current_law_gains_t`` (current_law.h);
    ``axes``: field → (its d and q values, unit); ``govern``: the reference governor's
    i_govern (A) and v_govern (-); ``dead_time``: the compensation's dt_comp (-) and
    dt_band (A); ``drop_comp``: the device-drop compensation's gain (V)."""
    lines = [f"static const current_law_gains_t {name} = {{"]
    for field, (values, unit) in axes.items():
        items = ", ".join(c_double(v) for v in values)
        lines.append(f"  .{field} = {{{items}}}, /* {unit} */")
    lines.append(f"  .d_max = {c_double(d_max)}, /* -, modulation circle */")
    lines.append(f"  .i_govern = {c_double(govern[0])}, /* A, the reference governor acts */")
    lines.append(f"  .v_govern = {c_double(govern[1])}, /* -, its share of the circle */")
    lines.append(f"  .dt_comp = {c_double(dead_time[0])}, /* -, dead-time compensation */")
    lines.append(f"  .dt_band = {c_double(dead_time[1])}, /* A, its blend to zero */")
    lines.append(f"  .drop_comp = {c_double(drop_comp)}, /* V, device-drop compensation */")
    lines.append(f"  .delay = {int(delay)}}}; /* 1: the duty acts one sample later */")
    return "\n".join(lines)


def _int_array(name: str, values: np.ndarray, what: str) -> str:
    items = [str(int(v)) for v in values]
    return f"static const int {name}[{len(items)}] = /* {what} */\n" + _wrap(items) + ";"


def _int_matrix(name: str, values: np.ndarray, what: str) -> str:
    rows = ["{" + ", ".join(str(int(v)) for v in row) + "}" for row in values]
    shape = f"[{values.shape[0]}][{values.shape[1]}]"
    return f"static const int {name}{shape} = /* {what} */\n" + _wrap(rows) + ";"


def _wrap(items: list[str], width: int = 88) -> str:
    lines, line = [], "  {"
    for i, item in enumerate(items):
        piece = item + (", " if i < len(items) - 1 else "")
        if len(line) + len(piece) > width:
            lines.append(line.rstrip())
            line = "   "
        line += piece
    lines.append(line + "}")
    return "\n".join(lines)


def example_input(scenario: Scenario) -> str:
    """A recorded input for main.c: the measurements of the Python closed loop of the
    scenario (averaged model) and the duties its board applied (the board the C
    mirrors, ``board.reference_board``)."""
    from pmsg_nmpc.export.board import reference_board
    from pmsg_nmpc.frames import dq_to_abc
    from pmsg_nmpc.sim.build import run_with

    averaged = scenario.with_options(model="averaged")
    result = run_with(averaged, reference_board(averaged))
    m, bus, T_s = scenario.machine, scenario.bus, scenario.nmpc.T_s
    # e_int before the first step: the recorded e_int is the state after it.
    e_int0 = result["e_int"][0] - T_s * (bus.v_ref - result["v_dc_meas"][0])
    rows = [
        f"#e_int0={float(e_int0)!r}",
        "t,i_a,i_b,i_c,theta,omega_r,v_dc,i_load,d_d,d_q",
    ]
    for r in range(len(result.data)):
        i_abc = dq_to_abc(result["i_d_meas"][r], result["i_q_meas"][r], result["theta"][r])
        omega = m.omega_r(float(result["speed_rpm"][r]))
        values = (
            result["t"][r], *i_abc, result["theta"][r], omega, result["v_dc_meas"][r],
            result["i_load_ctrl"][r], result["d_d"][r], result["d_q"][r],
        )  # fmt: skip
        rows.append(",".join(repr(float(v)) for v in values))
    return "\n".join(rows) + "\n"


def _check_writable(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise ExportError(f"--out {out}: cannot write there ({exc.strerror or exc})") from None


def _write(path: Path, text: str) -> Path:
    try:
        path.write_text(text)
    except OSError as exc:
        raise ExportError(f"cannot write {path}: {exc.strerror or exc}") from None
    return path


def compile_shared(
    directory: Path, output: Path, precision: str = "double", extra: Sequence[str] = ()
) -> Path:
    """Compile the exported sources of ``directory`` into the shared library ``output``
    (with the flags of the Makefile); ``precision`` "float" builds -DCTRL_FLOAT=float
    (the current loop, the protection and the NMPC's solver in float)."""
    compiler = find_compiler()
    if compiler is None:
        raise ExportError("no C compiler found ($CC, cc, gcc)")
    defines = ["-DCTRL_FLOAT=float"] if precision == "float" else []
    objects = []
    for name in C_FILES:
        obj = output.parent / f"{output.stem}_{Path(name).stem}.o"
        run_compiler(
            [compiler, *STRICT_FLAGS, *OPT_FLAGS, "-fPIC", *defines, *extra, "-c",
             str(directory / name), "-o", str(obj)]
        )  # fmt: skip
        objects.append(str(obj))
    run_compiler([compiler, "-shared", *extra, *objects, "-o", str(output), "-lm"])
    return output


def run_compiler(command: list[str]) -> None:
    proc = subprocess.run(command, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise ExportError(f"{' '.join(command)} failed: {proc.stderr.strip()[:2000]}")
