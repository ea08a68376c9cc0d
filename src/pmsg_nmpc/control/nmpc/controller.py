"""The NMPC outer voltage loop: ``Nmpc.step(v_dc, i_L, omega_r)``.

The controller owns its integral state e_int, integrated after each step by forward
Euler, e_int += T_s (v* - v_dc), as in its prediction model. Every step solves the NLP of
``formulation.py`` from the measured v_dc and that e_int, warm-started
with the previous solution (``NmpcParams.warm_start``; cold start: the measured state and the
static optimum at every stage), and applies the first input u_0.

Always an answer. A solve counts as failed when the solver does not report convergence,
its result is not finite, it raises, or it takes longer than ``time_budget``. Then the
controller applies, in this order (and counts a fallback):

1. the shifted previous plan: the input the last successful plan scheduled for now
   (u_j, j steps after that plan, while j < N);
2. else the static optimum (eq. optstatic with r_s, ``optimal_currents(...,
   include_rs=True)``) for the measured load P = v_dc i_L + v_dc²/R and the measured
   v_dc; if that power is not deliverable, the optimum just below the largest
   deliverable power (``deliverable_optimum``);
3. else (inputs not finite, speed not positive) the last applied references, or zero
   currents before any were applied.

No exception escapes ``step`` for a numerical failure.
"""

from __future__ import annotations

import functools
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
from pmsg_nmpc.control.optimal import deliverable_optimum
from pmsg_nmpc.control.outer import OuterStats
from pmsg_nmpc.control.voltage_scale import VoltageScale
from pmsg_nmpc.params import BusParams, MachineParams


class NmpcBackendWarning(RuntimeWarning):
    """The requested backend is not available; another one is used."""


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
    voltage_scale : VoltageScale or None
        With ``params.learn_voltage``: the estimate of κ, the ratio of the voltage the
        machine needs to the model's, read at every step (whoever runs the current loop
        updates it every inner sample). None: κ = 1.

    Attributes
    ----------
    T_s : float
        Sampling period (s) at which ``step`` must be called.
    backend_name : str
        The backend in use ("codegen" falls back to "sqp" without a C compiler).
    e_int : float
        Integral state ∫(v* - v_dc) dt (V·s) the next step starts from.
    fallback_count : int
        Steps since construction (or ``reset``) whose references were not a solution.
    """

    def __init__(
        self,
        machine: MachineParams,
        bus: BusParams,
        params: NmpcParams | None = None,
        voltage_scale: VoltageScale | None = None,
    ) -> None:
        self.machine = machine
        self.voltage_scale = voltage_scale
        self.bus = bus
        self.params = params if params is not None else NmpcParams()
        self.T_s = self.params.T_s
        self.problem: NmpcProblem = _problem(machine, bus, self.params)
        self.backend: SolverBackend = _backend_with_fallback(self.problem, self.params)
        self.backend_name = self.backend.name
        self.reset()

    def reset(self, e_int: float = 0.0) -> None:
        """Start again from the integral state ``e_int`` (V·s): forget the warm start, the
        plan, the last references and the fallback count."""
        self.e_int = float(e_int)
        self._start: WarmStart | None = None
        self._plan_x0 = np.zeros(2)  # the state x_0 the plan in self._start starts from
        self._plan_age = 0  # steps since the plan in self._start was computed
        self._last_u: tuple[float, float] = (0.0, 0.0)
        self.fallback_count = 0

    def step(self, v_dc: float, i_L: float, omega_r: float) -> tuple[float, float, OuterStats]:
        """Current references (A) for the measured bus voltage v_dc (V), load current
        i_L (A) and electrical speed omega_r (rad/s); then e_int is integrated."""
        kappa = self.voltage_scale.value if self.voltage_scale is not None else 1.0
        meas = np.array([v_dc, self.e_int, i_L, omega_r, kappa], dtype=float)  # the NLP's p
        i_d, i_q, outcome, status, applied = self._solve(meas)
        if math.isfinite(v_dc):  # a bad sample must not poison the integral state
            self.e_int += self.T_s * (self.bus.v_ref - v_dc)
        self._last_u = (i_d, i_q)
        stats = OuterStats(
            solve_time_us=outcome.solve_time_us if outcome is not None else 0.0,
            iterations=outcome.iterations if outcome is not None else -1,
            status=status,
            fallback=applied != "solution",
            applied=applied,
            e_int=self.e_int,
        )
        return i_d, i_q, stats

    def _solve(self, meas: np.ndarray) -> _Answer:
        outcome: SolveOutcome | None = None
        try:
            if not np.isfinite(meas).all():
                raise ValueError(f"measurement not finite: {meas.tolist()}")
            start = self._warm_start(meas)
            outcome = self.backend.solve(start, meas)
            failure = self._failure(outcome)
        except (ArithmeticError, ValueError, RuntimeError) as exc:
            failure = f"{type(exc).__name__}: {exc}"
        if failure is None:
            assert outcome is not None
            self._start = WarmStart(outcome.w, outcome.lam_w, outcome.lam_g)
            self._plan_x0 = meas[:2].copy()
            self._plan_age = 0
            u = outcome.w[self.problem.idx_u[0]]
            return float(u[0]), float(u[1]), outcome, outcome.status, "solution"
        self.fallback_count += 1
        return self._fallback(meas, outcome, failure)

    @property
    def plan(self) -> NmpcPlan | None:
        """The last successful plan (shifted by ``age`` stages), or None."""
        if self._start is None:
            return None
        pb, w = self.problem, self._start.w
        x = np.vstack([self._plan_x0, w[pb.idx_x]])
        return NmpcPlan(x, w[pb.idx_u].copy(), w[pb.idx_s].copy(), self._plan_age)

    # --- internals ---

    def _warm_start(self, meas: np.ndarray) -> WarmStart:
        pb = self.problem
        if self._start is None or self._plan_age >= self.params.N:
            u = self._static_optimum(meas) or self._last_u
            w = pb.initial_guess(meas[0], meas[1], u)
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

    def _fallback(self, meas: np.ndarray, outcome: SolveOutcome | None, failure: str) -> _Answer:
        pb = self.problem
        if self._start is not None and self._plan_age + 1 < self.params.N:
            # Age the stored plan by one stage: its u_0 is now the old plan's u_{age}.
            s = self._start
            self._plan_x0 = s.w[pb.idx_x[0]].copy()  # the predicted x_1 is now x_0
            self._start = WarmStart(s.w[pb.shift_w], s.lam_w[pb.shift_w], s.lam_g[pb.shift_g])
            self._plan_age += 1
            u = self._start.w[pb.idx_u[0]]
            return float(u[0]), float(u[1]), outcome, failure, "shifted_plan"
        self._start = None  # the plan is exhausted: cold start next time
        optimum = self._static_optimum(meas)
        if optimum is not None:
            return *optimum, outcome, failure, "static_optimum"
        return *self._last_u, outcome, failure, "hold"

    def _static_optimum(self, meas: np.ndarray) -> tuple[float, float] | None:
        v_dc, _, i_load, omega_r = (float(x) for x in meas[:4])
        if not (np.isfinite(meas).all() and omega_r > 0 and v_dc > 0):
            return None
        power = v_dc * i_load + v_dc**2 / self.bus.R
        try:
            found = deliverable_optimum(
                self.machine, self.machine.speed_rpm(omega_r), power, v_dc, include_rs=True
            )
        except (ArithmeticError, ValueError):
            return None
        if found is None:
            return None
        return found[0].i_d, found[0].i_q


# (i_d, i_q, the solver's outcome if it ran, status, what was applied)
_Answer = tuple[float, float, SolveOutcome | None, str, str]


@functools.lru_cache(maxsize=32)
def _problem(machine: MachineParams, bus: BusParams, params: NmpcParams) -> NmpcProblem:
    # The NLP is a pure function of frozen inputs and only read afterwards: every
    # controller of the same problem (a sweep's runs, the pre-roll of each run) shares it.
    return build_problem(machine, bus, params)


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
