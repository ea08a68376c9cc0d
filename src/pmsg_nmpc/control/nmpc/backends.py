"""Solvers of the NMPC's NLP behind one face: ``solve(start, p) -> SolveOutcome``.

- ``IpoptBackend``: CasADi + IPOPT to a tight tolerance, the reference.
- ``SqpBackend``: CasADi sqpmethod with qrqp and the exact Hessian, warm-started with the
  primal and dual guess (the controller passes the shifted previous solution).
- ``CodegenBackend``: the same sqpmethod generated as C, compiled and cached
  (``codegen.py``), called through ctypes on preallocated buffers, with a deadline.

``solve(None, p)`` starts from the last solution the controller kept (``accept``), the
controller's every-step path: the codegen backend then copies nothing but the nine
parameters. ``p`` is the NLP's parameter vector (v_dc, e_int, i_L, ω_r, κ, i_d*₋₁,
i_q*₋₁, i_d°, i_q°): the state x_0, the load current, the speed, the voltage scale, the
last period's references and the input reference u° (formulation.py); with ``adapt``
the learnt λ_m and L_q follow.

Solve time is the wall time around the solver call only (for the CasADi-called backends
it includes CasADi's argument conversion, which is part of calling them from Python).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from typing import Any, NamedTuple, Protocol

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
EARLY_DEADLINE = "Early_Return_Deadline"
EARLY_ITERATIONS = "Early_Return_Max_Iter"

# Statuses and outcomes are NamedTuples, not frozen dataclasses: built every step, and a
# frozen dataclass costs ≈ 1.3 µs more to construct (measured), a quarter of the step's
# Python budget.


class WarmStart(NamedTuple):
    """Primal and dual starting point of a solve (arrays of the NLP's layout)."""

    w: np.ndarray
    lam_w: np.ndarray
    lam_g: np.ndarray


class SolveOutcome(NamedTuple):
    """What a backend returns: solution, multipliers and solver statistics.

    ``w``, ``lam_w`` and ``lam_g`` may be the backend's own buffers: valid until the
    second solve after this one (copy them to keep them longer). ``u0`` is the first
    input (i_d, i_q) (A); ``objective`` the cost at ``w`` (NaN anywhere in w makes it NaN).
    ``solve_time_us`` is the wall time (µs) of the solver call; ``status`` the solver's
    return status; ``success`` whether it converged to its tolerance; ``early`` > 0 when
    it stopped before, at the deadline (1) or the iteration cap (2), with its latest
    iterate (status EARLY_DEADLINE or EARLY_ITERATIONS).
    """

    w: np.ndarray
    lam_w: np.ndarray
    lam_g: np.ndarray
    iterations: int
    status: str
    success: bool
    solve_time_us: float
    u0: tuple[float, float] = (math.nan, math.nan)
    objective: float = math.nan
    early: int = 0
    pr_inf: float = math.nan


class SolverBackend(Protocol):
    name: str

    def solve(self, start: WarmStart | None, p: Sequence[float]) -> SolveOutcome: ...

    def accept(self, outcome: SolveOutcome) -> None: ...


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
        self._u0 = (int(problem.idx_u[0, 0]), int(problem.idx_u[0, 1]))
        self._kept: SolveOutcome | None = None

    def accept(self, outcome: SolveOutcome) -> None:
        self._kept = outcome

    def solve(self, start: WarmStart | None, p: Sequence[float]) -> SolveOutcome:
        if start is None:
            if self._kept is None:
                raise ValueError("no kept solution to start from")
            start = WarmStart(self._kept.w, self._kept.lam_w, self._kept.lam_g)
        args = dict(self._bounds, x0=start.w, p=ca.DM(list(p)))
        if self.warm_duals:
            args.update(lam_x0=start.lam_w, lam_g0=start.lam_g)
        t0 = time.perf_counter_ns()
        sol = self.solver(**args)  # type: ignore[call-overload]
        t1 = time.perf_counter_ns()
        stats = self.solver.stats()
        w = np.asarray(sol["x"]).ravel()
        return SolveOutcome(
            w=w,
            lam_w=np.asarray(sol["lam_x"]).ravel(),
            lam_g=np.asarray(sol["lam_g"]).ravel(),
            iterations=int(stats.get("iter_count", -1)),
            status=str(stats.get("return_status", "unknown")),
            success=bool(stats.get("success", False)),
            solve_time_us=(t1 - t0) * 1e-3,
            u0=(float(w[self._u0[0]]), float(w[self._u0[1]])),
            objective=float(sol["f"]),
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

    Bounded solve time: the C code stops iterating before an SQP iteration that would end
    past ``deadline_s`` (``set_deadline``; the longest iteration of the call so far, at
    least the estimate, predicts the next one), inside a QP at the deadline itself, and
    at ``max_iter``, and returns its latest iterate (``SolveOutcome.early``).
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
        self._c = CompiledSolver(
            library,
            problem.n_w,
            problem.n_g,
            problem.nlp["p"].numel(),
            (problem.lbw, problem.ubw, problem.lbg, problem.ubg),
        )
        self.library = library
        inp = self._c.inputs
        self._x0, self._lam_x0, self._lam_g0 = inp[0], inp[6], inp[7]
        # memoryviews of the buffers: item reads and writes as Python floats, no arrays
        self._p: Any = inp[1].data
        self._n_p = int(problem.nlp["p"].numel())
        out = self._c.outputs
        self._sets = [(o[0], o[3], o[4]) for o in out]  # (x, lam_x, lam_g) of each set
        self._x_views: list[Any] = [o[0].data for o in out]
        self._f_views: list[Any] = [o[1].data for o in out]
        self._u0 = (int(problem.idx_u[0, 0]), int(problem.idx_u[0, 1]))
        self._stats = self._c._stats
        self._kept: int | None = None  # output set holding the kept solution
        self._last = 0  # output set the last solve wrote

    def set_deadline(self, deadline_s: float, iteration_s: float) -> None:
        """Wall-time bound of a solve (s; ≤ 0: none) and a first estimate of one SQP
        iteration (s) (``CompiledSolver.set_deadline``)."""
        self._c.set_deadline(deadline_s, iteration_s)

    def accept(self, outcome: SolveOutcome) -> None:
        # the outcome is the last solve's (its arrays are the buffers of set self._last)
        self._kept = self._last

    def solve(self, start: WarmStart | None, p: Sequence[float]) -> SolveOutcome:
        into, warm_from = two_sets(self._kept, start, (self._x0, self._lam_x0, self._lam_g0))
        self._last = into
        pv = self._p
        if self._n_p == 9:  # the paper's NLP: one unpacking, the fastest copy
            pv[0], pv[1], pv[2], pv[3], pv[4], pv[5], pv[6], pv[7], pv[8] = p
        else:  # with ``adapt``: the learnt λ_m and L_q follow
            for i, value in enumerate(p):
                pv[i] = value
        rc, elapsed_us = self._c(into, warm_from)
        st = self._stats
        iterations, early, pr_inf, du_inf = st.iterations, st.early, st.pr_inf, st.du_inf
        x = self._x_views[into]
        u0 = (x[self._u0[0]], x[self._u0[1]])
        objective = self._f_views[into][0]
        if rc != 0:
            status, success = f"Evaluation_Failed (code {rc})", False
        elif pr_inf < self._tol and du_inf < self._tol:
            status, success = SUCCESS, True
        elif early:
            # stopped early: the controller decides whether its first input may be applied
            status, success = (EARLY_DEADLINE if early == 1 else EARLY_ITERATIONS), False
        else:
            status, success = "Search_Direction_Becomes_Too_Small", False
        if not math.isfinite(pr_inf + du_inf):
            success = False
        w, lam_w, lam_g = self._sets[into]
        return SolveOutcome(
            w, lam_w, lam_g, iterations, status, success, elapsed_us, u0, objective, early, pr_inf
        )


def two_sets(
    kept: int | None, start: WarmStart | None, inputs: Sequence[Any]
) -> tuple[int, int | None]:
    """A compiled solver's two output sets, one holding the kept solution: the set a solve
    writes (``into``, never the kept one) and where it starts, ``start`` written into
    ``inputs`` (w, lam_w, lam_g) or, when ``start`` is None, the kept set (``warm_from``)."""
    if start is None:
        if kept is None:
            raise ValueError("no kept solution to start from")
        warm_from: int | None = kept
    else:
        warm_from = None
        inputs[0][:] = start.w
        inputs[1][:] = start.lam_w
        inputs[2][:] = start.lam_g
    return (1 if kept == 0 else 0), warm_from


def make_backend(name: str, problem: NmpcProblem, params: NmpcParams) -> SolverBackend:
    """The backend called ``name``; ``CodegenError`` if "codegen" cannot be built."""
    if name == "embedded":  # imported here: it imports this module's types
        from pmsg_nmpc.control.nmpc.embedded import EmbeddedBackend

        return EmbeddedBackend(problem, params)
    classes: dict[str, Callable[[NmpcProblem, NmpcParams], SolverBackend]] = {
        "ipopt": IpoptBackend,
        "sqp": SqpBackend,
        "codegen": CodegenBackend,
    }
    return classes[name](problem, params)
