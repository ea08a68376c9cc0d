"""The NMPC outer voltage loop: ``Nmpc.step(v_dc, e_int, i_L, omega_r)``.

Every step solves the NLP of ``formulation.py`` from the measured state, warm-started
with the previous solution (``NmpcParams.warm_start``; cold start: the measured state and the
static optimum at every stage), and applies the first input u_0.

Always an answer. A solve counts as failed when the solver does not report convergence,
its result is not finite, it raises, or it takes longer than ``time_budget``. Then the
controller applies, in this order (and counts a fallback):

1. the shifted previous plan: the input the last successful plan scheduled for now
   (u_j, j steps after that plan, while j < N);
2. else the static optimum (eq. optstatic with r_s, ``optimal_currents(...,
   include_rs=True)``) for the measured load P = v_dc i_L + v_dc²/R and the measured
   v_dc; if that power is not deliverable, the optimum at 99.9 % of the largest
   deliverable power;
3. else (inputs not finite, speed not positive) the last applied references, or zero
   currents before any were applied.

No exception escapes ``step`` for a numerical failure.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

from pmsg_nmpc.control.nmpc.backends import (
    SolveOutcome,
    SolverBackend,
    WarmStart,
    make_backend,
)
from pmsg_nmpc.control.nmpc.codegen import CodegenError
from pmsg_nmpc.control.nmpc.formulation import NmpcParams, NmpcProblem, build_problem
from pmsg_nmpc.control.optimal import InfeasibleOperatingPoint, optimal_currents
from pmsg_nmpc.params import BusParams, MachineParams


class NmpcBackendWarning(RuntimeWarning):
    """The requested backend is not available; another one is used."""


@dataclass(frozen=True)
class NmpcSolveStats:
    """Statistics of one NMPC step.

    Attributes
    ----------
    solve_time_us : float
        Wall time of the solver call only (µs); 0 when no solve ran.
    iterations : int
        Solver iterations (-1 when no solve ran).
    status : str
        Solver return status ("Solve_Succeeded" on success), or why the step failed.
    fallback : bool
        True when the applied references are not the solver's u_0.
    applied : str
        What was applied: "solution", "shifted_plan", "static_optimum" or "hold".
    """

    solve_time_us: float
    iterations: int
    status: str
    fallback: bool
    applied: str = "solution"


@dataclass(frozen=True)
class NmpcPlan:
    """The predicted trajectory of the last successful solve.

    Attributes
    ----------
    x : numpy.ndarray
        (N+1, 2) predicted states (v_dc in V, e_int in V·s), x[0] the measurement.
    u : numpy.ndarray
        (N, 2) planned current references (i_d, i_q) in A.
    slack : numpy.ndarray
        (N,) bus-bound slacks s_1..s_N (V), zero inside [v_min, v_max]; for a plan
        that leaves the bounds by δ_k, s_k = δ_k + δ_k²/(v_max - v_min) ≈ δ_k.
    age : int
        Steps since the plan was computed (> 0 while fallbacks consume it).
    """

    x: np.ndarray
    u: np.ndarray
    slack: np.ndarray
    age: int


class Nmpc:
    """NMPC of the DC-bus voltage choosing the current references (i_d*, i_q*).

    Parameters
    ----------
    machine : MachineParams
        Machine data (inductances, flux, r_s, current limit).
    bus : BusParams
        Bus data (C, R, v_ref and the bounds v_min, v_max).
    params : NmpcParams
        Tuning and backend.

    Attributes
    ----------
    T_s : float
        Sampling period (s) at which ``step`` must be called.
    backend_name : str
        The backend in use ("codegen" falls back to "sqp" without a C compiler).
    fallback_count : int
        Steps since construction (or ``reset``) whose references were not a solution.
    """

    def __init__(
        self, machine: MachineParams, bus: BusParams, params: NmpcParams | None = None
    ) -> None:
        self.machine = machine
        self.bus = bus
        self.params = params if params is not None else NmpcParams()
        self.T_s = self.params.T_s
        self.problem: NmpcProblem = build_problem(machine, bus, self.params)
        self.backend: SolverBackend = _backend_with_fallback(self.problem, self.params)
        self.backend_name = self.backend.name
        self.reset()

    def reset(self) -> None:
        """Forget the warm start, the plan, the last references and the fallback count."""
        self._start: WarmStart | None = None
        self._plan_x0 = np.zeros(2)  # the state x_0 the plan in self._start starts from
        self._plan_age = 0  # steps since the plan in self._start was computed
        self._last_u: tuple[float, float] = (0.0, 0.0)
        self.fallback_count = 0

    def step(
        self, v_dc: float, e_int: float, i_L: float, omega_r: float
    ) -> tuple[float, float, NmpcSolveStats]:
        """Current references (A) for the measured bus voltage v_dc (V), integral state
        e_int (V·s), load current i_L (A) and electrical speed omega_r (rad/s)."""
        p = np.array([v_dc, e_int, i_L, omega_r], dtype=float)
        outcome: SolveOutcome | None = None
        try:
            if not np.isfinite(p).all():
                raise ValueError(f"measurement not finite: {p.tolist()}")
            start = self._warm_start(p)
            outcome = self.backend.solve(start, p)
            failure = self._failure(outcome)
        except (ArithmeticError, ValueError, RuntimeError) as exc:
            failure = f"{type(exc).__name__}: {exc}"
        if failure is None:
            assert outcome is not None
            self._start = WarmStart(outcome.w, outcome.lam_w, outcome.lam_g)
            self._plan_x0 = p[:2].copy()
            self._plan_age = 0
            u = outcome.w[self.problem.idx_u[0]]
            return self._apply(float(u[0]), float(u[1]), outcome, outcome.status, "solution")
        self.fallback_count += 1
        return self._fallback(p, outcome, failure)

    @property
    def plan(self) -> NmpcPlan | None:
        """The last successful plan (shifted by ``age`` stages), or None."""
        if self._start is None:
            return None
        pb, w = self.problem, self._start.w
        x = np.vstack([self._plan_x0, w[pb.idx_x]])
        return NmpcPlan(x, w[pb.idx_u].copy(), w[pb.idx_s].copy(), self._plan_age)

    # --- internals ---

    def _warm_start(self, p: np.ndarray) -> WarmStart:
        pb = self.problem
        if self._start is None or self._plan_age >= self.params.N:
            u = self._static_optimum(p) or self._last_u
            w = pb.initial_guess(p[0], p[1], u)
            return WarmStart(w, np.zeros(pb.n_w), np.zeros(pb.n_g))
        s = self._start
        if self.params.warm_start == "shift":
            w, lam_w, lam_g = s.w[pb.shift_w], s.lam_w[pb.shift_w], s.lam_g[pb.shift_g]
        else:
            w, lam_w, lam_g = s.w, s.lam_w, s.lam_g
        return WarmStart(w, lam_w, lam_g)

    def _failure(self, out: SolveOutcome) -> str | None:
        if not out.success:
            return out.status
        if not np.isfinite(out.w).all():
            return "solution not finite"
        budget = self.params.time_budget
        if budget is not None and out.solve_time_us > budget * 1e6:
            return f"time budget exceeded ({out.solve_time_us:.1f} µs > {budget * 1e6:g} µs)"
        return None

    def _fallback(
        self, p: np.ndarray, outcome: SolveOutcome | None, failure: str
    ) -> tuple[float, float, NmpcSolveStats]:
        pb = self.problem
        if self._start is not None and self._plan_age + 1 < self.params.N:
            # Age the stored plan by one stage: its u_0 is now the old plan's u_{age}.
            s = self._start
            self._plan_x0 = s.w[pb.idx_x[0]].copy()  # the predicted x_1 is now x_0
            self._start = WarmStart(s.w[pb.shift_w], s.lam_w[pb.shift_w], s.lam_g[pb.shift_g])
            self._plan_age += 1
            u = self._start.w[pb.idx_u[0]]
            return self._apply(float(u[0]), float(u[1]), outcome, failure, "shifted_plan")
        self._start = None  # the plan is exhausted: cold start next time
        optimum = self._static_optimum(p)
        if optimum is not None:
            return self._apply(*optimum, outcome, failure, "static_optimum")
        return self._apply(*self._last_u, outcome, failure, "hold")

    def _static_optimum(self, p: np.ndarray) -> tuple[float, float] | None:
        v_dc, _, i_load, omega_r = (float(x) for x in p)
        if not (np.isfinite(p).all() and omega_r > 0 and v_dc > 0):
            return None
        speed_rpm = omega_r / self.machine.pole_pairs * 60.0 / (2.0 * math.pi)
        power = v_dc * i_load + v_dc**2 / self.bus.R
        try:
            try:
                opt = optimal_currents(self.machine, speed_rpm, power, v_dc, include_rs=True)
            except InfeasibleOperatingPoint as exc:
                reachable = 0.999 * exc.max_power
                opt = optimal_currents(self.machine, speed_rpm, reachable, v_dc, include_rs=True)
        except (ArithmeticError, ValueError):
            return None
        return opt.i_d, opt.i_q

    def _apply(
        self,
        i_d: float,
        i_q: float,
        outcome: SolveOutcome | None,
        status: str,
        applied: str,
    ) -> tuple[float, float, NmpcSolveStats]:
        self._last_u = (i_d, i_q)
        stats = NmpcSolveStats(
            solve_time_us=outcome.solve_time_us if outcome is not None else 0.0,
            iterations=outcome.iterations if outcome is not None else -1,
            status=status,
            fallback=applied != "solution",
            applied=applied,
        )
        return i_d, i_q, stats


def _backend_with_fallback(problem: NmpcProblem, params: NmpcParams) -> SolverBackend:
    """The requested backend; "codegen" that cannot be built becomes "sqp" with a warning."""
    if params.backend != "codegen":
        return make_backend(params.backend, problem, params)
    try:
        return make_backend("codegen", problem, params)
    except CodegenError as exc:
        warnings.warn(
            f"NMPC backend 'codegen' unavailable ({exc}); using 'sqp' (slower)",
            NmpcBackendWarning,
            stacklevel=3,
        )
        return make_backend("sqp", problem, params)
