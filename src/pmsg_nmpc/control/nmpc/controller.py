"""The NMPC outer voltage loop: ``Nmpc.step(v_dc, i_L, omega_r)``.

The controller owns its integral state e_int, integrated after each step by forward
Euler, e_int += T_s (v* - v_dc), as in its prediction model. Every step solves the NLP of
``formulation.py`` from the measured v_dc and that e_int, warm-started
with the previous solution (``NmpcParams.warm_start``; cold start: the measured state and the
static optimum at every stage), and applies the first input u_0.

Construction loads the solver and solves once (and, for the codegen backend, measures
an SQP iteration to seed its deadline), so the first control step costs what any
other does. With ``warm_start = "previous"`` a step after a solution hands the solver
only the four parameters (the solution stays in the backend's buffers).

Real-time bound (codegen backend): the solver stops before an SQP or QP iteration that
would end past ``deadline_share`` · T_s, and at ``max_iter``, and returns its latest
iterate (``OuterStats.early_return``), real-time-iteration style: the next step's solve
continues from it. Its u_0 is applied if the iterate's primal infeasibility is within
``early_tol`` (pulled back towards the static optimum of the measured load into the
current circle and the voltage ellipse at the measured v_dc if outside them); else the
static optimum of the measured load is applied (a fallback: the solver has not caught up
with an event, and the plan made before it is the wrong answer).

Always an answer. A solve counts as failed when the solver neither converges nor stops
early, its result is not finite, it raises, or it takes longer than ``time_budget``.
Then the controller applies, in this order (and counts a fallback):

1. the shifted previous plan: the input the last successful plan scheduled for now
   (u_j, j steps after that plan, while j < N);
2. else the static optimum (eq. optstatic with r_s, in real time:
   ``optimum_table.OptimumTable``) for the measured load P = v_dc i_L + v_dc²/R and the
   measured v_dc; if that power is not deliverable, the deliverable maximum;
3. else (inputs not finite, speed not positive) the last applied references, or zero
   currents before any were applied.

No exception escapes ``step`` for a numerical failure.

Adaptation (``NmpcParams.adapt``, with an estimator given by ``use_estimates``: the
board's ``control.flux_estimator.Adaptation``): every step reads the learnt λ_m and L_q
and puts them into the NLP's parameters; the static optimum u°, the fallbacks and the
limits an early iterate is checked against are those of the learnt machine (the model's
data with the learnt λ_m and L_q; its optimum table rebuilt when they have moved by
more than ``flux_estimator.RELEARN`` since the last build).
"""

from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from pmsg_nmpc.control.flux_estimator import relearnt
from pmsg_nmpc.control.nmpc.backends import (
    SolveOutcome,
    SolverBackend,
    WarmStart,
    make_backend,
)
from pmsg_nmpc.control.nmpc.codegen import CodegenError, SolverPatchError
from pmsg_nmpc.control.nmpc.formulation import NmpcParams, NmpcProblem, build_problem
from pmsg_nmpc.control.optimum_table import optimum_table
from pmsg_nmpc.control.outer import OuterStats
from pmsg_nmpc.control.voltage_scale import VoltageScale
from pmsg_nmpc.params import BusParams, MachineParams, ParameterError

if TYPE_CHECKING:
    from pmsg_nmpc.control.flux_estimator import Adaptation
    from pmsg_nmpc.control.load_observer import LoadFeedforward

# The NLP's parameter vector p = (v_dc, e_int, i_L, ω_r, κ, i_d*₋₁, i_q*₋₁, i_d°, i_q°)
# (formulation.py).
NlpParams = tuple[float, ...]

_CALL_MARGIN_S = 5e-6  # of the deadline, for the solver call's entry and exit
# An event, for the warm start with u° (input_reference = "static_optimum"): u° moved by
# more than this share of I_peak in one period (20 A for the BMW i3; a speed ramp into
# flux weakening moves it by < 3 A a period).
_EVENT_STEP = 0.05
# The step of load power (W) over which u°'s slope is taken for the load feed-forward's
# direction (Nmpc._optimum_slope): 1 kW, 1-2 % of the paper's levels.
_SLOPE_POWER = 1e3
# The voltage reserve fades out near the current limit: whole where the full ellipse's
# optimum takes at most RESERVE_FULL of I_peak, none from RESERVE_NONE on (Nmpc._reserved).
RESERVE_FULL = 0.7
RESERVE_NONE = 0.9
# Multiplier (scaled rows) that marks a row active in the start of the QP's active set.
_ACTIVE_GUESS = 1e-2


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
        self._previous = self.params.warm_start == "previous"
        # u° at the static optimum ("static_optimum", or "static_optimum_energy")
        self._rest_at_optimum = self.params.input_reference != "zero"
        # u° rests this share of v_dc/2 inside the ellipse where it can (voltage_reserve)
        self._reserve = (self.params.voltage_reserve or 0.0) if self._rest_at_optimum else 0.0
        self._v_ref = bus.v_ref
        self._optimum = optimum_table(machine)
        # The machine the static optimum and the limits use: the model's, or with
        # ``adapt`` the learnt one (``_learnt``), from the estimator ``use_estimates`` gives.
        self._model = machine
        self._adapt = self.params.adapt
        self.adaptation: Adaptation | None = None
        self.feedforward: LoadFeedforward | None = None
        self._learning: bool = True  # reset() below
        self.reset()
        self._first_solves()
        self.reset()

    def _first_solves(self) -> None:
        """Solve a few steps at a generic operating point (half the maximum speed, a
        load step from none to a fifth of the machine's rated power): the library's
        first-call costs happen here, not at the first control step, and the codegen
        backend's deadline is set, with the SQP iteration time of the warm-started
        steps as the solver's first estimate of an iteration (it corrects it by the
        iterations it runs)."""
        omega_r = self.machine.omega_r(0.5 * self.machine.n_max_rpm)
        i_load = 0.2 * self.machine.p_max / self._v_ref
        per_iteration = []
        for k in range(5):
            _, _, st = self.step(self._v_ref, i_load if k else 0.0, omega_r)
            if k and st.iterations > 0:  # the first is a cold start
                per_iteration.append(st.solve_time_us / st.iterations)
        set_deadline = getattr(self.backend, "set_deadline", None)
        if set_deadline is not None:
            estimate = 1e-6 * float(np.median(per_iteration)) if per_iteration else 0.0
            # The C code checks its own clock; the call's entry and exit around it (the
            # ctypes call, the copy of the results: 1–3 µs measured) come on top.
            deadline = self.params.deadline_share * self.T_s
            set_deadline(max(deadline - _CALL_MARGIN_S, 0.0) if deadline > 0 else 0.0, estimate)

    def use_estimates(self, adaptation: Adaptation) -> None:
        """Predict with the λ_m and L_q of ``adaptation`` (its ``estimate``), read at
        every step; needs ``NmpcParams.adapt`` (the NLP that takes them)."""
        if not self._adapt:
            raise ParameterError("use_estimates needs NmpcParams.adapt = True")
        self.adaptation = adaptation

    def use_feedforward(self, feedforward: LoadFeedforward) -> None:
        """The board's load feed-forward (no load-current sensor): with u° at the static
        optimum (the tuned preset, with or without ``adapt``), the currents' transient is
        predicted from the references in force at the step, the feed-forward's, not from
        the last step's own; and
        every step gives the feed-forward the slope of u° per watt, along which it feeds
        a load increase forward (``LoadFeedforward.use_direction``: case 1 with λ_m 20 %
        low dipped 18.8 V with the feed-forward in q alone, 16.1 V along the slope).

        Between outer steps the feed-forward moves i_q* by the change of the load
        estimate; from the last step's references instead, the transient model counted
        that move again (case 1, λ_m 20 % low: 4.4 J it thought the first step would
        store, of which most was stored already), and the first step asked for more
        power than needed: the bus dipped 19.7 V, 18.8 V from the references in force
        (benchmarks/adaptive_robustness.py --load-unmeasured). The fixed tuned preset on
        the model's machine (faults/unmeasured_load): dip 17.1 -> 15.2 V, settling
        1.13 -> 1.48 ms, against pi-mtpa's 16.7 V and 1.75 ms. Off for the paper's
        ``nmpc`` (u° = 0), so it and the exported ``nmpc`` keep theirs."""
        if self._rest_at_optimum:
            self.feedforward = feedforward

    def _learnt(self) -> tuple[float, float]:
        """The learnt (λ_m, L_q) the NLP gets; renews the learnt machine and its optimum
        table when the estimate has moved by more than ``flux_estimator.RELEARN``.

        With u° at the static optimum, a renewal also restarts the integral state from 0:
        on an exact model the steady state needs none (u° delivers the load at v*), so
        the e_int built up to make up for the old model's error is the old model's bias,
        and kept it would take the bus tens of milliseconds to unwind (measured, without
        the restart: levels ending up to 1.6 V from v* in benchmarks/adaptive_robustness.py,
        against 0.1 V with it). The currents it was correcting to are what the new u°
        gives, so the restart is nearly bumpless.

        It restarts from 0 too when the estimator learns again after it was frozen (at
        this step and not at the last: the currents are steady at a new operating
        point, after an event), renewal or not. What e_int holds then is mostly the
        event's own dip or overshoot integrated, not a model bias, and paying it back
        keeps the bus off v* for tens of milliseconds: with r_s 20 % low, case 2's
        81 kW level ends 0.030 V above v* without this restart, 0.016 V with it
        (benchmarks/adaptive_robustness.py, the preset with ``TUNED_ADAPT``)."""
        model = self._model
        if self.adaptation is None:
            return model.lambda_m, model.L_q
        learnt = relearnt(self.adaptation.estimate, model, self.machine)
        if learnt is not None:
            model = self._model = learnt
            self._optimum = optimum_table(model)
            if self._rest_at_optimum:
                self.e_int = 0.0
        learning = bool(self.adaptation.estimator.excited)
        if self._rest_at_optimum and learning and not self._learning:
            self.e_int = 0.0
        self._learning = learning
        return model.lambda_m, model.L_q

    def reset(self, e_int: float = 0.0) -> None:
        """Start again from the integral state ``e_int`` (V·s): forget the warm start, the
        plan, the last references and the fallback count."""
        self.e_int = float(e_int)
        # the last plan (a solve's outcome, or a shifted copy of one)
        self._start: WarmStart | SolveOutcome | None = None
        self._fresh = False  # self._start is the last solve's outcome, kept by the backend
        self._plan_x0 = (0.0, 0.0)  # the state x_0 the plan in self._start starts from
        self._plan_age = 0  # steps since the plan in self._start was computed
        self._last_u: tuple[float, float] = (0.0, 0.0)
        self._rest: tuple[float, float] | None = None  # the last u° (input_reference)
        # whether the estimator was learning at the last step (adapt; True at a start,
        # so that only a freeze and its end restart e_int, not the estimator's start)
        self._learning = True
        self.fallback_count = 0

    def step(self, v_dc: float, i_L: float, omega_r: float) -> tuple[float, float, OuterStats]:
        """Current references (A) for the measured bus voltage v_dc (V), load current
        i_L (A) and electrical speed omega_r (rad/s); then e_int is integrated."""
        learnt = self._learnt() if self._adapt else ()  # (λ_m, L_q) with adapt; may reset e_int
        e_int = self.e_int
        kappa = self.voltage_scale.value if self.voltage_scale is not None else 1.0
        before = self._last_u  # the references in force, from which the currents step
        if self.feedforward is not None:
            before = self.feedforward.reference(before, i_L, v_dc)
        p = (v_dc, e_int, i_L, omega_r, kappa, *before, 0.0, 0.0, *learnt)  # NLP parameters
        point = self._static_point(p) if self._rest_at_optimum else None
        if point is not None:
            p = (*p[:7], point[0], point[1], *p[9:])
        outcome: SolveOutcome | None = None
        try:
            if not math.isfinite(v_dc + i_L + omega_r):  # inf - inf is NaN too
                raise ValueError(f"measurement not finite: {[v_dc, i_L, omega_r]}")
            start: WarmStart | None
            if point is not None and self._moved(point):
                start = self._event_start(p, point)
            else:  # after a solution, "previous" starts from it where the backend keeps it
                start = None if self._fresh else self._warm_start(p)
            outcome = self.backend.solve(start, p)
            failure = self._failure(outcome)
        except (ArithmeticError, ValueError, RuntimeError) as exc:
            failure = f"{type(exc).__name__}: {exc}"
        u = None
        if failure is None:
            assert outcome is not None
            u = outcome.u0
            if outcome.early and outcome.pr_inf > self.params.early_tol:
                failure = f"{outcome.status}: infeasibility {outcome.pr_inf:.2g}"
            elif outcome.early and not self._applicable(u, p):
                u = self._pulled_back(u, p)
                failure = None if u is not None else f"{outcome.status}: u_0 outside the limits"
        if failure is None:
            assert outcome is not None and u is not None
            self.backend.accept(outcome)
            self._start = outcome
            self._fresh = self._previous
            self._plan_x0 = (v_dc, e_int)
            self._plan_age = 0
            i_d, i_q = u
            status = outcome.status
            applied = "solution" if u is outcome.u0 else "limited_iterate"
        else:
            self.fallback_count += 1
            # An iterate returned early is still the best starting point of the next
            # solve (real-time iterations: each step continues the last), while the
            # fallback applies the plan's references.
            progress = (
                self._previous
                and outcome is not None
                and outcome.early > 0
                and math.isfinite(outcome.objective)
            )
            if progress:
                assert outcome is not None
                self.backend.accept(outcome)
            self._fresh = progress
            i_d, i_q, status, applied = self._fallback(p, failure)  # ages the plan
            optimum = self._static_optimum(p) if progress and applied != "hold" else None
            if optimum is not None:
                # Stopped early far from a solution (an event the solver has not caught
                # up with): the static optimum of the measured load, not the plan made
                # before the event.
                i_d, i_q = optimum
                applied = "static_optimum"
        if self.feedforward is not None:  # the direction of the next load increase
            self.feedforward.use_direction(self._optimum_slope(p, point))
        if v_dc == v_dc and abs(v_dc) != math.inf:  # a bad sample must not poison e_int
            self.e_int = e_int + self.T_s * (self._v_ref - v_dc)
        self._last_u = (i_d, i_q)
        if outcome is None:
            return i_d, i_q, OuterStats(0.0, -1, status, True, applied, self.e_int)
        return (
            i_d,
            i_q,
            OuterStats(
                outcome.solve_time_us,
                outcome.iterations,
                status,
                applied not in ("solution", "limited_iterate"),
                applied,
                self.e_int,
                math.nan,
                outcome.early > 0,
            ),
        )

    @property
    def plan(self) -> NmpcPlan | None:
        """The last successful plan (shifted by ``age`` stages), or None."""
        if self._start is None:
            return None
        pb, w = self.problem, self._start.w
        x = np.vstack([np.array(self._plan_x0), w[pb.idx_x]])
        return NmpcPlan(x, w[pb.idx_u].copy(), w[pb.idx_s].copy(), self._plan_age)

    # --- internals ---

    def _warm_start(self, p: NlpParams) -> WarmStart:
        pb = self.problem
        if self._start is None or self._plan_age >= self.params.N:
            u = self._static_optimum(p) or self._last_u
            w = pb.initial_guess(p[0], p[1], u)
            return WarmStart(w, np.zeros(pb.n_w), np.zeros(pb.n_g))
        s = self._start
        if self.params.warm_start == "shift":
            return WarmStart(s.w[pb.shift_w], s.lam_w[pb.shift_w], s.lam_g[pb.shift_g])
        return WarmStart(s.w, s.lam_w, s.lam_g)

    def _failure(self, out: SolveOutcome) -> str | None:
        if not (out.success or out.early):
            return out.status
        if not math.isfinite(out.objective + out.u0[0] + out.u0[1]):  # NaN in w: in f
            return "solution not finite"
        budget = self.params.time_budget
        if budget is not None and out.solve_time_us > budget * 1e6:
            return f"time budget exceeded ({out.solve_time_us:.1f} µs > {budget * 1e6:g} µs)"
        return None

    def _applicable(self, u: tuple[float, float], p: NlpParams) -> bool:
        """Whether an early iterate's first input lies in the current circle and the
        voltage ellipse at the measured v_dc (the constraints of the applied input; the
        plan's later stages may still be inconsistent). Tolerance 1e-6 relative, the
        solver's."""
        m, (i_d, i_q), v_dc, omega_r, kappa = self._model, u, p[0], p[3], p[4]
        if i_d * i_d + i_q * i_q > m.i_peak**2 * (1.0 + 1e-6):
            return False
        flux = (m.L_q * i_q) ** 2 + (m.L_d * i_d + m.lambda_m) ** 2
        reach = (1.0 - self.params.voltage_margin) * 0.5 * v_dc / omega_r
        return kappa * kappa * flux <= reach * reach * (1.0 + 1e-6)

    def _pulled_back(self, u: tuple[float, float], p: NlpParams) -> tuple[float, float] | None:
        """An early iterate's u_0 outside the limits, pulled back along the segment to the
        static optimum of the measured load (inside them; circle ∩ ellipse is convex) to
        the last point within them (bisection, 30 halvings: 1e-9 of the segment). None
        without a static optimum."""
        target = self._static_optimum(p)
        if target is None or not self._applicable(target, p):
            return None
        lo, hi = 0.0, 1.0  # lo: within the limits
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            point = (target[0] + mid * (u[0] - target[0]), target[1] + mid * (u[1] - target[1]))
            if self._applicable(point, p):
                lo = mid
            else:
                hi = mid
        return target[0] + lo * (u[0] - target[0]), target[1] + lo * (u[1] - target[1])

    def _fallback(self, p: NlpParams, failure: str) -> tuple[float, float, str, str]:
        pb = self.problem
        if self._start is not None and self._plan_age + 1 < self.params.N:
            # Age the stored plan by one stage: its u_0 is now the old plan's u_{age}.
            s = self._start
            x1 = s.w[pb.idx_x[0]]
            self._plan_x0 = (float(x1[0]), float(x1[1]))  # the predicted x_1 is now x_0
            self._start = WarmStart(s.w[pb.shift_w], s.lam_w[pb.shift_w], s.lam_g[pb.shift_g])
            self._plan_age += 1
            u = self._start.w[pb.idx_u[0]]
            return float(u[0]), float(u[1]), failure, "shifted_plan"
        self._start = None  # the plan is exhausted: cold start next time
        optimum = self._static_optimum(p)
        if optimum is not None:
            return *optimum, failure, "static_optimum"
        return *self._last_u, failure, "hold"

    def _optimum_slope(
        self, p: NlpParams, point: tuple[float, float, bool] | None
    ) -> tuple[float, float] | None:
        """The change of u° per watt of load (A/W, d and q) at this step's u° ``point``:
        a finite difference over ``_SLOPE_POWER``. None where either has no optimum."""
        if point is None or not p[0] > 0.0:
            return None
        more = self._static_point((p[0], p[1], p[2] + _SLOPE_POWER / p[0], *p[3:]))
        if more is None:
            return None
        return (more[0] - point[0]) / _SLOPE_POWER, (more[1] - point[1]) / _SLOPE_POWER

    def _static_optimum(self, p: NlpParams) -> tuple[float, float] | None:
        point = self._static_point(p)
        return None if point is None else (point[0], point[1])

    def _static_point(self, p: NlpParams) -> tuple[float, float, bool] | None:
        """The static optimum of the measured load (i_d, i_q) and whether the voltage
        ellipse binds there; None where there is none."""
        v_dc, _, i_load, omega_r = (float(x) for x in p[:4])
        if not (math.isfinite(v_dc + i_load + omega_r) and omega_r > 0 and v_dc > 0):
            return None
        power = v_dc * i_load + v_dc**2 / self.bus.R
        if not power > 0.0:
            return 0.0, 0.0, False
        found = self._optimum.solve(power, v_dc, omega_r, self.machine.r_s)
        if found is None:
            return None
        if self._reserve > 0.0:  # (inside the full ellipse, the reserve's may bind)
            rested = self._reserved(power, v_dc, omega_r, math.hypot(found.i_d, found.i_q))
            if rested is not None:
                return rested
        return found.i_d, found.i_q, found.voltage_bound

    def _reserved(
        self, power: float, v_dc: float, omega_r: float, current: float
    ) -> tuple[float, float, bool] | None:
        """u° in the voltage reserve (``voltage_reserve``), for a load whose optimum on
        the full ellipse takes ``current`` (A): the optimum on the ellipse of
        (1 - r) v_dc, r the reserve faded out linearly between ``RESERVE_FULL`` and
        ``RESERVE_NONE`` of I_peak; None where that ellipse cannot deliver the load.
        Near the current limit more i_d costs the i_q the load needs: at case 2's
        130 kW edge step (≈ 396 A) the whole reserve let the bus sag until it collapsed
        on two drawn plants the full optimum holds (sweeps/adaptive_robustness_edge.toml).
        Inside the NLP's ellipse, so that ellipse does not bind at u°."""
        share = (RESERVE_NONE * self.machine.i_peak - current) / (
            (RESERVE_NONE - RESERVE_FULL) * self.machine.i_peak
        )
        reserve = self._reserve * min(max(share, 0.0), 1.0)
        if reserve <= 0.0:
            return None
        found = self._optimum.solve(power, (1.0 - reserve) * v_dc, omega_r, self.machine.r_s)
        if found is None or found.limited:
            return None
        return found.i_d, found.i_q, False

    def _moved(self, point: tuple[float, float, bool]) -> bool:
        """Whether u° moved by more than ``_EVENT_STEP`` of I_peak since the last step (a
        load or speed event); remembers it."""
        last, self._rest = self._rest, (point[0], point[1])
        if last is None or self._start is None:
            return False
        step = math.hypot(point[0] - last[0], point[1] - last[1])
        return step > _EVENT_STEP * self.machine.i_peak

    def _event_start(self, p: NlpParams, point: tuple[float, float, bool]) -> WarmStart:
        """The start of the first solve after an event (with ``input_reference`` at the
        static optimum): u° at every stage, the measured state, the last solve's
        multipliers with the ellipse rows marked active where u° is on the ellipse and
        inactive where it is not.
        From the last plan instead, the step to 81 kW of case 2 takes 5 SQP iterations
        and 230–415 µs (its QPs add the ellipse rows one at a time); from this start
        3 iterations and 60–90 µs (measured, docs/nmpc.md)."""
        pb = self.problem
        assert self._start is not None
        w = pb.initial_guess(p[0], p[1], (point[0], point[1]))
        lam_g = np.array(self._start.lam_g, dtype=float)
        rows = pb.idx_ellipse
        lam_g[rows] = np.maximum(lam_g[rows], _ACTIVE_GUESS) if point[2] else 0.0
        return WarmStart(w, np.array(self._start.lam_w, dtype=float), lam_g)


@functools.lru_cache(maxsize=32)
def _problem(machine: MachineParams, bus: BusParams, params: NmpcParams) -> NmpcProblem:
    # The NLP is a pure function of frozen inputs and only read afterwards: every
    # controller of the same problem (a sweep's runs, the pre-roll of each run) shares it.
    return build_problem(machine, bus, params)


def _backend_with_fallback(problem: NmpcProblem, params: NmpcParams) -> SolverBackend:
    """The requested backend; "codegen" that cannot be built (no compiler, a failed build)
    becomes "sqp" with a warning. A generated solver the patch does not fit (another
    CasADi) is an error (``SolverPatchError``): the fast path is never lost silently."""
    if params.backend != "codegen":
        return make_backend(params.backend, problem, params)
    try:
        return make_backend("codegen", problem, params)
    except SolverPatchError:
        raise
    except CodegenError as exc:
        warnings.warn(
            f"NMPC backend 'codegen' unavailable ({exc}); using 'sqp' (slower)",
            NmpcBackendWarning,
            stacklevel=3,
        )
        return make_backend("sqp", problem, params)
