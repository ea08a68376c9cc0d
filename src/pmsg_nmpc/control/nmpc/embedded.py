"""The ``embedded`` backend: the board's NMPC solver (``native/embedded_nmpc.c``) on the host.

The same C file the exported controller compiles for a Cortex-M (``export-c``), built here
with the system compiler into the cache folder and called through ctypes: a condensed
(single-shooting) SQP with a Gauss-Newton Hessian and a dense dual active-set QP of 3N
variables, no heap, a fixed iteration bound (docs/nmpc.md, "The embedded solver"). It
solves the NLP of ``formulation.build_problem`` (the same KKT point as the CasADi
backends) and reads and writes the NLP's layout, so the controller's warm starts,
shifts and fallbacks work on its solutions unchanged.

``EmbeddedSolver`` is the bare library (one work memory per instance); ``EmbeddedBackend``
is the backend face of ``backends.py`` (``solve(start, p) -> SolveOutcome``).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import math
import subprocess
import time
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from pmsg_nmpc.control.nmpc.backends import SolveOutcome, WarmStart, two_sets
from pmsg_nmpc.control.nmpc.codegen import CodegenError
from pmsg_nmpc.control.nmpc.formulation import NmpcParams, NmpcProblem
from pmsg_nmpc.native import build_once, cache_dir, child_setup, compiler_version, find_compiler

SOURCE_NAME = "embedded_nmpc.c"
HEADER_NAME = "embedded_nmpc.h"
CFLAGS = ("-std=c99", "-O3", "-fPIC", "-shared")
# Active-set changes one QP may make (a QP of 3N variables and 4N rows needs about as many
# as rows become active; the bound only stops a cycling QP).
MAX_QP_ITER_PER_STAGE = 8
# Real-time iterations: the Gauss-Newton Hessian and its factor are computed every this
# many calls (and after a large step), the QP's vectors and rows at every call.
HESSIAN_EVERY = 4

# enmpc_stats_t.status
CONVERGED, MAX_ITER, QP_FAILED, NOT_FINITE = 0, 1, 2, 3
STATUS_TEXT = {
    CONVERGED: "Solve_Succeeded",
    MAX_ITER: "Early_Return_Max_Iter",
    QP_FAILED: "QP_Failed",
    NOT_FINITE: "Not_Finite",
}

PARAM_FIELDS = (
    "T_s", "C", "R_bus", "v_ref", "q_v", "q_e", "r_d", "r_q", "rho1", "rho2", "margin",
    "lag", "L_d", "L_q", "lambda_m", "r_s", "i_peak", "v_centre", "v_half", "tol_pr",
    "tol_du",
)  # fmt: skip


def _real(precision: str) -> Any:
    return ctypes.c_double if precision == "double" else ctypes.c_float


@functools.cache
def _structs(precision: str) -> tuple[type[ctypes.Structure], type[ctypes.Structure]]:
    real = _real(precision)

    class Params(ctypes.Structure):
        _fields_ = [(name, real) for name in PARAM_FIELDS] + [
            ("max_iter", ctypes.c_int),
            ("max_qp_iter", ctypes.c_int),
            ("rti", ctypes.c_int),
            ("hessian_every", ctypes.c_int),
        ]

    class Stats(ctypes.Structure):
        _fields_ = [
            ("status", ctypes.c_int),
            ("iterations", ctypes.c_int),
            ("qp_iterations", ctypes.c_int),
            ("pr_inf", real),
            ("du_inf", real),
            ("objective", real),
            ("limited", ctypes.c_int),
            ("gauss_newton", ctypes.c_int),
            ("qp_cut", ctypes.c_int),
        ]

    return Params, Stats


def solver_params(problem_data: dict, params: NmpcParams, rti: bool = True) -> dict[str, float]:
    """The values of ``enmpc_params_t`` for a problem (``NmpcProblem.data``) and a tuning;
    ``rti``: one QP per call (the board's scheme), else SQP iterations to ``tol``."""
    m, bus = problem_data["machine"], problem_data["bus"]
    return {
        "T_s": params.T_s,
        "C": bus["C"],
        "R_bus": bus["R"],
        "v_ref": bus["v_ref"],
        "q_v": params.Q_diag[0],
        "q_e": params.Q_diag[1],
        "r_d": params.R_diag[0],
        "r_q": params.R_diag[1],
        "rho1": params.slack_linear,
        "rho2": params.slack_quadratic,
        "margin": params.voltage_margin,
        "lag": params.current_lag,
        "L_d": m["L_d"],
        "L_q": m["L_q"],
        "lambda_m": m["lambda_m"],
        "r_s": m["r_s"],
        "i_peak": m["i_peak"],
        "v_centre": 0.5 * (bus["v_min"] + bus["v_max"]),
        "v_half": 0.5 * (bus["v_max"] - bus["v_min"]),
        "tol_pr": params.tol,
        "tol_du": params.tol,
        "max_iter": params.max_iter,
        "max_qp_iter": MAX_QP_ITER_PER_STAGE * params.N,
        "rti": int(rti),
        "hessian_every": HESSIAN_EVERY,
    }


def source_text(name: str) -> str:
    """The text of ``embedded_nmpc.c`` or ``embedded_nmpc.h`` (shipped with the package)."""
    return resources.files("pmsg_nmpc.native").joinpath(name).read_text()


def check_layout(problem: NmpcProblem) -> None:
    """``CodegenError`` unless the NLP's layout is the one the C code reads and writes
    (variables u_k | s_k+1 x_k+1 and rows circle, ellipse, dynamics, bus, per stage)."""
    N = problem.idx_u.shape[0]
    stage = 5 * np.arange(N)
    ok = (
        problem.n_w == 5 * N
        and problem.n_g == 5 * N
        and np.array_equal(problem.idx_u, np.stack([stage, stage + 1], axis=1))
        and np.array_equal(problem.idx_s, stage + 2)
        and np.array_equal(problem.idx_x, np.stack([stage + 3, stage + 4], axis=1))
        and np.array_equal(problem.idx_ellipse, stage + 1)
        and np.all(problem.ubg[stage] == 1.0)
        and np.all(problem.ubg[stage + 4] == 0.0)
    )
    if not ok:
        raise CodegenError("the NLP's layout is not the one embedded_nmpc.c reads")


def compiled_library(N: int, precision: str = "double") -> Path:
    """The shared library of the embedded solver for horizon N, built once per source,
    compiler and flags into the cache folder."""
    compiler = find_compiler()
    if compiler is None:
        raise CodegenError("no C compiler found ($CC, cc, gcc)")
    source, header = source_text(SOURCE_NAME), source_text(HEADER_NAME)
    flags = (*CFLAGS, f"-DENMPC_N={N}", f"-DENMPC_REAL={precision}")
    blob = "\0".join([source, header, compiler, compiler_version(compiler), *flags])
    key = hashlib.sha256(blob.encode()).hexdigest()[:32]
    directory = cache_dir()

    def compile_in(tmp: Path) -> Path:
        (tmp / SOURCE_NAME).write_text(source)
        (tmp / HEADER_NAME).write_text(header)
        so = tmp / "enmpc.so"
        proc = subprocess.run(
            [compiler, *flags, str(tmp / SOURCE_NAME), "-o", str(so), "-lm"],
            capture_output=True,
            text=True,
            check=False,
            preexec_fn=child_setup(),
        )
        if proc.returncode != 0:
            raise CodegenError(f"{compiler} failed: {proc.stderr.strip()[:2000]}")
        return so

    try:
        return build_once(directory / f"enmpc_{key}.so", compile_in)
    except OSError as exc:
        raise CodegenError(f"cannot build the embedded solver in {directory}: {exc}") from exc


class EmbeddedSolver:
    """The compiled embedded solver with its parameters, work memory and two output sets
    (the NLP's layout: w, lam_w, lam_g), as numpy arrays the C code reads and writes.

    A call starts from ``inputs`` or from an output set (``warm_from``) and writes the
    other, so the kept solution survives a failed call."""

    def __init__(
        self,
        problem: NmpcProblem,
        params: NmpcParams,
        precision: str = "double",
        rti: bool = True,
    ):
        check_layout(problem)
        N = params.N
        lib = ctypes.CDLL(str(compiled_library(N, precision)))
        Params, Stats = _structs(precision)
        layout = (ctypes.c_long * 4)()
        lib.enmpc_layout(layout)
        if layout[0] != ctypes.sizeof(Params) or layout[3] != N:
            raise CodegenError(f"embedded solver layout {tuple(layout)} is not the binding's")
        dtype = np.float64 if precision == "double" else np.float32
        self.precision = precision
        self.params = Params(**solver_params(problem.data, params, rti))
        self.stats = Stats()
        self._work = (ctypes.c_char * layout[1])()
        n_w, n_g = problem.n_w, problem.n_g
        self.p = np.zeros(9, dtype=dtype)
        self.inputs = [np.zeros(n_w, dtype), np.zeros(n_w, dtype), np.zeros(n_g, dtype)]
        self.outputs = [
            [np.zeros(n_w, dtype), np.zeros(n_w, dtype), np.zeros(n_g, dtype)] for _ in range(2)
        ]
        ptr = ctypes.c_void_p
        fn = lib.enmpc_solve
        fn.argtypes = [ptr] * 10
        fn.restype = ctypes.c_int
        self._fn = fn
        head = (ctypes.addressof(self.params), self.p.ctypes.data)
        tail = (ctypes.addressof(self._work), ctypes.addressof(self.stats))
        out = [tuple(a.ctypes.data for a in o) for o in self.outputs]
        cold = tuple(a.ctypes.data for a in self.inputs)
        self._args = {
            (into, warm): (*head, *(cold if warm is None else out[warm]), *out[into], *tail)
            for into in (0, 1)
            for warm in (None, 1 - into)
        }
        self._lib = lib

    def __call__(self, into: int = 0, warm_from: int | None = None) -> tuple[int, float]:
        """Solve into output set ``into`` from ``inputs`` or output set ``warm_from``:
        (status, wall time in µs)."""
        args = self._args[(into, warm_from)]
        t0 = time.perf_counter_ns()
        status = self._fn(*args)
        return status, (time.perf_counter_ns() - t0) * 1e-3


class EmbeddedBackend:
    """The embedded solver behind the backend face (``backends.SolverBackend``).

    ``success`` when it converged to ``tol``; at the iteration bound it returns its latest
    iterate as an early return (``early`` = 2, the controller applies its u_0 if it is
    within ``early_tol``, pulled into the limits); a failed QP or a non-finite value is a
    failed solve (the controller's fallbacks)."""

    name = "embedded"

    def __init__(self, problem: NmpcProblem, params: NmpcParams, rti: bool = True) -> None:
        self._c = EmbeddedSolver(problem, params, rti=rti)
        self._in = self._c.inputs
        self._p: Any = self._c.p.data
        self._sets = [tuple(o) for o in self._c.outputs]
        self._u_views: list[Any] = [o[0].data for o in self._c.outputs]
        self._stats = self._c.stats
        self._kept: int | None = None
        self._last = 0

    def accept(self, outcome: SolveOutcome) -> None:
        self._kept = self._last

    def solve(self, start: WarmStart | None, p: Sequence[float]) -> SolveOutcome:
        into, warm_from = two_sets(self._kept, start, self._in)
        self._last = into
        pv = self._p
        pv[0], pv[1], pv[2], pv[3], pv[4], pv[5], pv[6], pv[7], pv[8] = p
        status, elapsed_us = self._c(into, warm_from)
        st = self._stats
        x = self._u_views[into]
        w, lam_w, lam_g = self._sets[into]
        early = 2 if status == MAX_ITER else 0
        return SolveOutcome(
            w,
            lam_w,
            lam_g,
            st.iterations,
            STATUS_TEXT.get(status, f"status {status}"),
            status == CONVERGED,
            elapsed_us,
            (x[0], x[1]),
            st.objective if status != NOT_FINITE else math.nan,
            early,
            st.pr_inf,
        )
