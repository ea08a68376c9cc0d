"""Solvers of the NMPC's NLP behind one face: ``solve(guess, p) -> SolveOutcome``.

- ``IpoptBackend``: CasADi + IPOPT to a tight tolerance, the reference.
- ``SqpBackend``: CasADi sqpmethod with qrqp and the exact Hessian, warm-started with the
  primal and dual guess (the controller passes the shifted previous solution).
- ``CodegenBackend``: the same sqpmethod generated as C, compiled and cached
  (``codegen.py``), called through ctypes on preallocated buffers.

Solve time is the wall time around the solver call only (for the CasADi-called backends
it includes CasADi's argument conversion, which is part of calling them from Python).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import casadi as ca
import numpy as np

from pmsg_nmpc.control.nmpc.codegen import (
    FUNCTION_NAME,
    CodegenError,
    CompiledSolver,
    cache_key,
    compiled_library,
    find_compiler,
)
from pmsg_nmpc.control.nmpc.formulation import NmpcParams, NmpcProblem

SUCCESS = "Solve_Succeeded"


@dataclass(frozen=True)
class WarmStart:
    """Primal and dual starting point of a solve (arrays of the NLP's layout)."""

    w: np.ndarray
    lam_w: np.ndarray
    lam_g: np.ndarray


@dataclass(frozen=True)
class SolveOutcome:
    """What a backend returns: solution, multipliers and solver statistics.

    ``w``, ``lam_w`` and ``lam_g`` are fresh arrays (not views of solver buffers).
    ``solve_time_us`` is the wall time (µs) of the solver call; ``status`` the solver's
    return status; ``success`` whether it reports convergence to its tolerance.
    """

    w: np.ndarray
    lam_w: np.ndarray
    lam_g: np.ndarray
    iterations: int
    status: str
    success: bool
    solve_time_us: float


class SolverBackend(Protocol):
    name: str

    def solve(self, start: WarmStart, p: np.ndarray) -> SolveOutcome: ...


def sqp_options(params: NmpcParams) -> dict:
    """sqpmethod + qrqp options shared by the ``sqp`` and ``codegen`` backends."""
    return {
        "qpsol": "qrqp",
        "qpsol_options": {
            "print_iter": False,
            "print_header": False,
            "print_info": False,
            "error_on_fail": False,
        },
        "hessian_approximation": "exact",
        "max_iter": params.max_iter,
        "tol_pr": params.tol,
        "tol_du": params.tol,
        "print_header": False,
        "print_iteration": False,
        "print_status": False,
        "print_time": False,
        "error_on_fail": False,
        "calc_lam_p": False,  # parameter sensitivities are not used; saves an evaluation
        # Full steps, no merit line search: the warm-started Newton steps are accepted
        # anyway, and sqpmethod's line search would accept a failing step after its last
        # trial too, so it only costs an evaluation per iteration (≈ 10 %, measured).
        "max_iter_ls": 0,
    }


def ipopt_options(params: NmpcParams) -> dict:
    """IPOPT options of the reference backend (tight tolerance, quiet)."""
    return {
        "ipopt.tol": params.ipopt_tol,
        "ipopt.constr_viol_tol": params.ipopt_tol,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.max_iter": 500,
        "print_time": False,
        "error_on_fail": False,
    }


class _CasadiBackend:
    """A CasADi nlpsol called from Python; bounds converted to DM once."""

    name = ""
    warm_duals = True

    def __init__(self, problem: NmpcProblem, plugin: str, options: dict) -> None:
        self.solver = ca.nlpsol(f"nmpc_{self.name}", plugin, problem.nlp, options)
        self._bounds = {
            "lbx": ca.DM(problem.lbw),
            "ubx": ca.DM(problem.ubw),
            "lbg": ca.DM(problem.lbg),
            "ubg": ca.DM(problem.ubg),
        }

    def solve(self, start: WarmStart, p: np.ndarray) -> SolveOutcome:
        args = dict(self._bounds, x0=start.w, p=p)
        if self.warm_duals:
            args.update(lam_x0=start.lam_w, lam_g0=start.lam_g)
        t0 = time.perf_counter_ns()
        sol = self.solver(**args)  # type: ignore[call-overload]
        t1 = time.perf_counter_ns()
        stats = self.solver.stats()
        return SolveOutcome(
            w=np.asarray(sol["x"]).ravel(),
            lam_w=np.asarray(sol["lam_x"]).ravel(),
            lam_g=np.asarray(sol["lam_g"]).ravel(),
            iterations=int(stats.get("iter_count", -1)),
            status=str(stats.get("return_status", "unknown")),
            success=bool(stats.get("success", False)),
            solve_time_us=(t1 - t0) * 1e-3,
        )


class IpoptBackend(_CasadiBackend):
    """IPOPT to a tight tolerance: the reference. Warm-started in the primal only
    (an interior-point method gains little from an active-set dual guess)."""

    name = "ipopt"
    warm_duals = False

    def __init__(self, problem: NmpcProblem, params: NmpcParams) -> None:
        super().__init__(problem, "ipopt", ipopt_options(params))


class SqpBackend(_CasadiBackend):
    """CasADi sqpmethod + qrqp, exact Hessian, primal-dual warm start."""

    name = "sqp"

    def __init__(self, problem: NmpcProblem, params: NmpcParams) -> None:
        super().__init__(problem, "sqpmethod", sqp_options(params))


class CodegenBackend:
    """The ``sqp`` solver generated as C, compiled once (cached), called through ctypes.

    Raises ``CodegenError`` at construction when no compiler is found, the build fails or
    every solver memory of the library is in use. Each instance owns its solver memory and
    buffers (released when it is garbage collected), so backends in different threads
    solve concurrently with the results of a serial run.
    """

    name = "codegen"

    def __init__(self, problem: NmpcProblem, params: NmpcParams) -> None:
        compiler = find_compiler()
        if compiler is None:
            raise CodegenError("no C compiler found ($CC, cc, gcc)")
        options = sqp_options(params)
        key = cache_key(problem.data, options, compiler)
        # The CasADi solver is built only when the library must be generated.
        library = compiled_library(
            lambda: ca.nlpsol(FUNCTION_NAME, "sqpmethod", problem.nlp, options), key, compiler
        )
        self._tol = params.tol
        self._max_iter = params.max_iter
        self._c = CompiledSolver(
            library,
            problem.n_w,
            problem.n_g,
            problem.nlp["p"].numel(),
            (problem.lbw, problem.ubw, problem.lbg, problem.ubg),
        )
        self.library = library
        inp, out = self._c.inputs, self._c.outputs
        self._x0, self._p, self._lam_x0, self._lam_g0 = inp[0], inp[1], inp[6], inp[7]
        self._x, self._lam_x, self._lam_g = out[0], out[3], out[4]

    def solve(self, start: WarmStart, p: np.ndarray) -> SolveOutcome:
        self._x0[:] = start.w
        self._p[:] = p
        self._lam_x0[:] = start.lam_w
        self._lam_g0[:] = start.lam_g
        rc, elapsed_us = self._c()
        iterations = self._c.iterations
        pr_inf, du_inf = self._c.infeasibility
        converged = pr_inf < self._tol and du_inf < self._tol
        if rc != 0:
            status = f"Evaluation_Failed (code {rc})"
        elif converged:
            status = SUCCESS
        elif iterations >= self._max_iter:
            status = "Maximum_Iterations_Exceeded"
        else:
            status = "Search_Direction_Becomes_Too_Small"
        success = rc == 0 and converged and math.isfinite(pr_inf + du_inf)
        return SolveOutcome(
            w=self._x.copy(),
            lam_w=self._lam_x.copy(),
            lam_g=self._lam_g.copy(),
            iterations=iterations,
            status=status,
            success=success,
            solve_time_us=elapsed_us,
        )


def make_backend(name: str, problem: NmpcProblem, params: NmpcParams) -> SolverBackend:
    """The backend called ``name``; ``CodegenError`` if "codegen" cannot be built."""
    classes: dict[str, Callable[[NmpcProblem, NmpcParams], SolverBackend]] = {
        "ipopt": IpoptBackend,
        "sqp": SqpBackend,
        "codegen": CodegenBackend,
    }
    return classes[name](problem, params)
