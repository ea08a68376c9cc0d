"""The NMPC of Section IV (eq. NMPCprob) as one CasADi NLP shared by every backend.

State x = (v_dc, e_int), input u = (i_d*, i_q*), disturbance d = i_L held over the
horizon, electrical speed ω_r measured. Prediction model: the reduced model eq. (overalldc)
with the energy-consistent DC side of docs/model.md (``reduced_bus_derivative``, the same
function the reduced closed loop integrates), discretised by forward Euler at T_s:

    v_{k+1} = v_k + T_s f_v(v_k, u_k, i_L, ω_r),   e_{k+1} = e_k + T_s (v* - v_k).

Cost: Σ_{k<N} (x_k - x_ref)ᵀ Q (x_k - x_ref) + (u_k - u°)ᵀ R (u_k - u°)
+ (x_N - x_ref)ᵀ Q (x_N - x_ref) plus the slack penalty; x_ref = (v*, 0). u° = 0 is the
paper's (``input_reference = "zero"``: R asks for small currents, and the integral state
has to make up for the bias that puts on the steady state); "static_optimum" puts u° at
the static optimum of the measured load, the smallest currents that deliver it, so that R
shapes the transient and no longer biases the steady state. "static_optimum_energy" is
that with R_d scaled by what a watt through the d current stores in the inductances
against the q current (``d_weight_share``): where the d current is the cheaper way to
the new power, the plan may take it there.

The currents' transient (``current_lag`` > 0; the paper's model has none): when the
references step from u_{k-1} to u_k (u_{-1}: the references the NMPC gave last period,
which the current loop has reached within a few of its samples), the bus also pays the
energy the inductances store, (3/4)(L_d i_d² + L_q i_q²), and the power the current loop
delivers late, τ (P(u_k) - P(u_{k-1})) with τ the loop's lag (the area between a unit
reference step and its response). Both are taken from v_{k+1}, and the bus low point
inside the period they cause, v_k - E_k / (C v_k), is penalised below v* like a sample
(Q_v), so that the plan does not buy a fast recovery with a deeper first dip.

Constraints, k = 0..N-1: current circle |u_k|² ≤ I_peak² and voltage ellipse
κ² ((ω L_q u_2)² + (ω (L_d u_1 + λ_m))²) ≤ (x_{1,k}/2)² (the paper's, r_s neglected, with
κ = 1; at k = 0 x_{1,0} is the measured v_dc). κ is the ratio of the voltage the machine
really needs to the model's (``control/voltage_scale.py``, with ``learn_voltage``).
The bus bounds V_min ≤ x_{1,k} ≤ V_max, k = 1..N (the terminal state included), are
soft, with one row per stage: with the band's centre c = (V_min + V_max)/2 and
half-width h = (V_max - V_min)/2, the bounds are (x_{1,k} - c)² ≤ h², softened to
((x_{1,k} - c)² - h²) / (2h) ≤ s_k, s_k ≥ 0, with the exact (linear) plus quadratic
penalty ρ₁ s_k + ρ₂ s_k². The row's gradient is ±1 at the bounds, so for a violation δ_k
the tight slack is s_k = δ_k + δ_k²/(2h) ≈ δ_k. The NLP is feasible from any measured
state, and whenever the hard-bounded problem is feasible (with bound multipliers below
ρ₁) its solution is unchanged, s = 0.

Multiple shooting, variables ordered stage by stage (u_0 | s_1 x_1 u_1 | ... | s_N x_N),
constraints likewise, so the KKT matrices are banded and the shift of a solution by one
stage is a fixed permutation. x_0 is not a variable: the measured state enters through
the parameter vector p = (v_dc, e_int, i_L, ω_r, κ, i_d*_{-1}, i_q*_{-1}, i_d°, i_q°), the
only thing that changes from call to call. The circle and the ellipse are scaled to be
O(1) (divided by I_peak² and (v*/2)²).

With ``adapt`` the machine's magnet flux and q inductance are parameters too,
p = (..., i_q°, λ_m, L_q) (eleven): the prediction (the power to the bus, the currents'
transient) and the voltage ellipse use the values the flux estimator has learnt
(``control/flux_estimator.py``), L_d and r_s stay the model's. Without it the NLP is
the paper's, the nine parameters above, the machine's data as constants.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, replace
from typing import Any, NamedTuple

import casadi as ca
import numpy as np

from pmsg_nmpc.params import BusParams, MachineParams, ParameterError, is_number
from pmsg_nmpc.plant.bus import reduced_bus_derivative, steady_power_to_bus

BACKENDS = ("codegen", "sqp", "ipopt", "embedded")
# Length of the NLP's parameter vector: the paper's, and with ``adapt`` (λ_m, L_q added).
N_PARAMS = 9
N_PARAMS_ADAPT = 11
# The tuning fields that shape the NLP (the others choose how and how long it is solved).
_NLP_FIELDS = (
    "T_s", "N", "Q_diag", "R_diag", "slack_linear", "slack_quadratic", "voltage_margin",
    "current_lag", "input_reference",
)  # fmt: skip
WARM_STARTS = ("shift", "previous")
INPUT_REFERENCES = ("zero", "static_optimum", "static_optimum_energy")
# With input_reference "static_optimum_energy": R_d is scaled by min(1, ρ)^D_WEIGHT_POWER
# (ρ: the energy a watt stores through i_d over through i_q, ``d_weight_share``), and by
# no less than D_WEIGHT_FLOOR, so that the NLP keeps a curvature in i_d at no load.
# The cube is the comparison's choice (benchmarks/adaptive_robustness.py: with the square,
# case 1 lost its L_d -20 % and (L_d +15 %, lambda_m +15 %) plants on the dip).
D_WEIGHT_POWER = 3
D_WEIGHT_FLOOR = 0.01
# ... and only while the bus is short of energy: the share is whole at v_dc ≤ v*, none
# (R_d itself) from v_dc ≥ (1 + D_WEIGHT_SURPLUS) v*, linear in between. With a surplus
# a free i_d took the currents to field strengthening to cut the power (i_d +92 A after
# case 2's load drop, a drawn plant of sweeps/adaptive_robustness.toml run without the
# current loop's integral action: the bus went to 723 V). Not "u° delivers more than the
# references in force": without a load sensor the feed-forward has moved them to the
# estimate's power by the next step, and the share was lost there (27 of 40 plants won
# instead of 30 in benchmarks/adaptive_robustness.py --load-unmeasured).
D_WEIGHT_SURPLUS = 0.01
# Longest horizon: the NLP grows with N (N = 100 already takes milliseconds per solve,
# twenty times the paper's N = 10 and far beyond the 0.5 ms period).
MAX_HORIZON = 100
# The deadline of the controller run in real time (a share of T_s), what the real-time
# benchmarks measure; simulations run without one (``NmpcParams.deadline_share``).
REAL_TIME_DEADLINE_SHARE = 0.5


@dataclass(frozen=True)
class NmpcParams:
    """Tuning of the NMPC outer loop; defaults are the paper's (Table II).

    The bus bounds V_dc-min, V_dc-max and the reference v* come from ``BusParams``, the
    current limit and the machine data from ``MachineParams``.

    Parameters
    ----------
    T_s : float
        Sampling and discretisation period T_s-o (s).
    N : int
        Prediction horizon (steps).
    Q_diag : tuple of float
        State weights (Q_v in 1/V², Q_e in 1/(V·s)²): Q = diag(Q_v, Q_e).
    R_diag : tuple of float
        Input weights (1/A²): R = diag(R_d, R_q). Proposition 3 needs R_d = R_q.
    slack_linear : float
        Linear (exact) penalty ρ₁ on the bus-bound slacks (1/V).
    slack_quadratic : float
        Quadratic penalty ρ₂ on the bus-bound slacks (1/V²).
    backend : str
        "codegen" (generated C, the default; falls back to "sqp" with a warning where no
        C compiler is found), "sqp" (CasADi sqpmethod + qrqp) or "ipopt" (reference).
    warm_start : str
        Starting point (primal and dual) of each solve: the previous solution either
        "previous" (as it is) or "shift" (moved one stage earlier, the last stage
        repeated); both replace x_0 by the measurement. "previous" is the default: the
        plan's tail (no terminal cost) is not stationary, so the unshifted solution is
        the closer guess and saves one SQP iteration (docs/nmpc.md).
    time_budget : float or None
        Wall time (s) a solve may take; a solve that takes longer is treated as failed
        and the fallback is applied. None: no budget.
    deadline_share : float
        The codegen solver's deadline as a share of T_s (0 ≤ share ≤ 1; 0.5: 250 µs at
        the paper's T_s; 0: none, the default): it stops iterating before an SQP (or QP)
        iteration that would end past it and returns its latest iterate (docs/nmpc.md,
        "Bounded solve time"). Off by default because where it binds a simulation
        depends on the speed and the load of the computer that runs it (measured: two
        runs of case 1 differed by 2 % of a duty): simulations, sweeps and tests must
        give the same numbers everywhere. Turn it on (0.5) to run the controller in
        real time on this computer or to measure its real-time behaviour
        (``pmsg-nmpc bench nmpc``, ``benchmarks/outer_step_times.py``). The CasADi-called
        backends cannot be interrupted; ``max_iter`` bounds them.
    early_tol : float
        Largest primal infeasibility (unscaled, as ``tol``) of an iterate returned early
        whose first input is applied (pulled back into the current circle and the
        voltage ellipse if outside them); beyond it the static optimum of the measured
        load is applied, and the next solve continues from the iterate.
    max_iter : int
        Iteration limit of the SQP backends.
    tol : float
        Primal and dual infeasibility tolerance of the SQP backends (unscaled KKT
        residuals of the NLP above); 1e-6 leaves u within ~1e-5 A of IPOPT's.
    ipopt_tol : float
        IPOPT's tolerance (the reference is solved tightly).
    voltage_margin : float
        Share of the voltage circle the plan leaves unused (dimensionless): the ellipse
        is planned within (1 - margin) v_dc/2. 0 is the paper's; a margin keeps the
        references feasible for a real machine that needs more voltage than the model
        (a higher flux linkage, a lower L_d: docs/robustness.md), at the price of more
        flux-weakening current where the voltage limit binds.
    learn_voltage : bool
        Plan on the voltage ellipse of the machine as measured: the ratio κ of the
        voltage the current loop applies to the voltage the model needs for the measured
        currents (``VoltageScale``), instead of κ = 1 (the paper's). With the current
        loop's integral action it holds the bus with 20 % errors of λ_m, L_d or L_q where
        the voltage limit binds (docs/robustness.md).
    input_reference : str
        What R weighs the inputs against: "zero" (the paper's: u_kᵀ R u_k),
        "static_optimum" ((u_k - u°)ᵀ R (u_k - u°) with u° the static optimum of the
        measured load, ``OptimumTable``; where it has none, u° = 0) or
        "static_optimum_energy" (the same with R_d scaled by ``d_weight_share``: lower
        where a watt through the d current stores less energy in the inductances than
        through the q current; ``nmpc-tuned`` with ``adapt``, not the ``embedded``
        backend).
    current_lag : float
        Lag τ of the current loop (s): the area between a unit reference step and the
        current's response. > 0 predicts the currents' transient between periods (the
        inductances' energy and the lag, module docstring); 0, the paper's model: the
        currents are at their references at once. ``system.current_loop_lag`` measures
        it for a design; the ``nmpc-tuned`` controller sets it so.
    adapt : bool
        Predict with the machine as learnt online: the flux estimator's λ_m and L_q
        (``control/flux_estimator.py``, fed by the board every inner sample) become
        parameters of the NLP, and the static optimum u° and the fallbacks are those of
        the learnt machine. False (the paper's): the model's constants.
    voltage_reserve : float or None
        Share of v_dc/2 the static optimum u° leaves unused where the voltage ellipse
        binds (dimensionless, in [0, 0.5)): u° is the optimum on the ellipse of
        (1 - reserve) v_dc, or on the full ellipse where that one cannot deliver the
        load. The plan may still use the whole ellipse (the NLP is unchanged): the
        reserve is where the steady state rests, so that on a load decrease the current
        loop has voltage to move the currents with. None: the preset's, 0 but for
        ``nmpc-tuned`` with ``adapt`` (``TUNED_ADAPT``); 0: none. Used only with
        ``input_reference`` at the static optimum.
    """

    T_s: float = 0.5e-3
    N: int = 10
    Q_diag: tuple[float, float] = (0.1, 9000.0)
    R_diag: tuple[float, float] = (0.1, 0.1)
    slack_linear: float = 1e4
    slack_quadratic: float = 1e2
    backend: str = "codegen"
    warm_start: str = "previous"
    time_budget: float | None = None
    deadline_share: float = 0.0
    early_tol: float = 0.1
    max_iter: int = 20
    tol: float = 1e-6
    ipopt_tol: float = 1e-10
    voltage_margin: float = 0.0
    learn_voltage: bool = False
    current_lag: float = 0.0
    input_reference: str = "zero"
    adapt: bool = False
    voltage_reserve: float | None = None

    def __post_init__(self) -> None:
        def bad(name: str, rule: str) -> ParameterError:
            return ParameterError(f"{name} = {getattr(self, name)!r}: must be {rule}")

        def positive(x: object) -> bool:
            return is_number(x) and x > 0

        for name in ("T_s", "slack_linear", "slack_quadratic", "tol", "ipopt_tol", "early_tol"):
            if not positive(getattr(self, name)):
                raise bad(name, "a positive number")
        for name, largest in (("N", MAX_HORIZON), ("max_iter", 1000)):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool)):
                raise bad(name, "an integer")
            if not 1 <= value <= largest:
                raise bad(name, f"in [1, {largest}]")
        for name in ("Q_diag", "R_diag"):
            value = getattr(self, name)
            if isinstance(value, list):  # from TOML; stored as a tuple (hashable, frozen)
                value = tuple(value)
                object.__setattr__(self, name, value)
            if not (isinstance(value, tuple) and len(value) == 2 and all(map(positive, value))):
                raise bad(name, "a pair of positive numbers")
        if self.backend not in BACKENDS:
            raise bad("backend", f"one of {', '.join(BACKENDS)}")
        if self.warm_start not in WARM_STARTS:
            raise bad("warm_start", f"one of {', '.join(WARM_STARTS)}")
        if not (is_number(self.voltage_margin) and 0.0 <= self.voltage_margin < 0.5):
            raise bad("voltage_margin", "in [0, 0.5)")
        if not (is_number(self.current_lag) and 0.0 <= self.current_lag < self.T_s):
            raise bad("current_lag", "in [0, T_s) (s; 0: the paper's instant currents)")
        if self.input_reference not in INPUT_REFERENCES:
            raise bad("input_reference", f"one of {', '.join(INPUT_REFERENCES)}")
        if not isinstance(self.learn_voltage, bool):
            raise bad("learn_voltage", "true or false")
        if not isinstance(self.adapt, bool):
            raise bad("adapt", "true or false")
        reserve = self.voltage_reserve
        if reserve is not None and not (is_number(reserve) and 0.0 <= reserve < 0.5):
            raise bad("voltage_reserve", "None or in [0, 0.5)")
        if self.input_reference == "static_optimum_energy" and self.backend == "embedded":
            raise ParameterError(
                'input_reference = "static_optimum_energy": the embedded backend weighs '
                'the inputs with a constant R ("zero" or "static_optimum")'
            )
        if self.adapt and self.backend == "embedded":
            raise ParameterError(
                "adapt = true: the embedded backend solves the paper's NLP (nine "
                "parameters, the machine's data as constants); use codegen, sqp or ipopt"
            )
        if not (is_number(self.deadline_share) and 0.0 <= self.deadline_share <= 1.0):
            raise bad("deadline_share", "in [0, 1] (0: no deadline)")
        if self.time_budget is not None and not positive(self.time_budget):
            raise bad("time_budget", "None or a positive number (s)")


@dataclass(frozen=True)
class NmpcProblem:
    """The NLP of the NMPC, its bounds and its layout.

    Attributes
    ----------
    nlp : dict
        CasADi NLP {"x", "p", "f", "g"} (SX); p = (v_dc, e_int, i_L, ω_r, κ, i_d*_{-1},
        i_q*_{-1}, i_d°, i_q°): the nine parameters of the module docstring (with
        ``adapt``, eleven: λ_m and L_q follow).
    lbw, ubw, lbg, ubg : numpy.ndarray
        Variable and constraint bounds (constant: only p changes between calls).
    idx_x : numpy.ndarray
        (N, 2) indices of x_1..x_N = (v_dc, e_int) in the variable vector (x_0 is the
        measurement, not a variable).
    idx_u : numpy.ndarray
        (N, 2) indices of u_k = (i_d, i_q).
    idx_s : numpy.ndarray
        (N,) indices of the slacks s_1..s_N.
    idx_ellipse : numpy.ndarray
        (N,) indices of the voltage-ellipse rows in the constraint vector.
    shift_w, shift_g : numpy.ndarray
        Permutations that shift a solution (or its multipliers) by one stage, the last
        stage repeated: ``w_next_guess = w[shift_w]``.
    data : dict
        The problem data the NLP was built from (machine, bus and the tuning fields that
        shape the NLP); with the solver options it keys the compiled-solver cache.
    """

    nlp: dict
    lbw: np.ndarray
    ubw: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray
    idx_x: np.ndarray
    idx_u: np.ndarray
    idx_s: np.ndarray
    idx_ellipse: np.ndarray
    shift_w: np.ndarray
    shift_g: np.ndarray
    data: dict

    @property
    def n_w(self) -> int:
        return self.lbw.size

    @property
    def n_g(self) -> int:
        return self.lbg.size

    def initial_guess(self, v_dc: float, e_int: float, u: tuple[float, float]) -> np.ndarray:
        """Cold-start variables: the measured state at every stage, u at every stage."""
        w = np.zeros(self.n_w)
        w[self.idx_x[:, 0]] = v_dc
        w[self.idx_x[:, 1]] = e_int
        w[self.idx_u[:, 0]] = u[0]
        w[self.idx_u[:, 1]] = u[1]
        return w


def build_problem(machine: MachineParams, bus: BusParams, params: NmpcParams) -> NmpcProblem:
    """Build the NLP of eq. (NMPCprob) for a machine, a bus and a tuning."""
    N, T_s = params.N, params.T_s
    q_v, q_e = params.Q_diag
    r_d, r_q = params.R_diag
    p = ca.SX.sym("p", N_PARAMS_ADAPT if params.adapt else N_PARAMS)
    # The machine the prediction uses: its data, or with ``adapt`` the learnt λ_m and L_q
    # (the symbols p[9], p[10]); the model functions read only these attributes.
    m: Any = machine
    if params.adapt:
        m = LearntMachine(machine.L_d, p[10], p[9], machine.r_s, machine.i_peak)
    v_meas, e_meas, i_load, omega_r, kappa = p[0], p[1], p[2], p[3], p[4]
    u_before = ca.vertcat(p[5], p[6])
    u_rest = ca.vertcat(p[7], p[8])  # R weighs u - u_rest
    r_d_rest: Any = r_d  # R_d about u_rest: constant but with "static_optimum_energy"
    if params.input_reference == "static_optimum_energy":
        r_d_rest = r_d * d_weight_share(u_rest, u_before, omega_r, m, v_meas, bus.v_ref)

    w: list[ca.SX] = []
    lbw: list[float] = []
    ubw: list[float] = []
    g: list[ca.SX] = []
    lbg: list[float] = []
    ubg: list[float] = []
    idx_x, idx_u, idx_s = [], [], []
    # constraint indices by kind, one entry per stage, for the shift
    g_kinds: dict[str, list[list[int]]] = {k: [] for k in ("circle", "ellipse", "dyn", "bus")}

    def add_var(sym: ca.SX, lo: float, hi: float) -> list[int]:
        start = sum(v.numel() for v in w)
        w.append(sym)
        lbw.extend([lo] * sym.numel())
        ubw.extend([hi] * sym.numel())
        return list(range(start, start + sym.numel()))

    def add_con(expr: ca.SX, lo: float, hi: float) -> list[int]:
        start = len(lbg)
        g.append(expr)
        lbg.extend([lo] * expr.numel())
        ubg.extend([hi] * expr.numel())
        return list(range(start, start + expr.numel()))

    def stage_cost(x: ca.SX) -> ca.SX:
        return q_v * (x[0] - bus.v_ref) ** 2 + q_e * x[1] ** 2

    inf = math.inf
    circle_scale = 1.0 / m.i_peak**2
    ellipse_scale = 1.0 / (0.5 * bus.v_ref) ** 2
    centre, half_width = 0.5 * (bus.v_min + bus.v_max), 0.5 * (bus.v_max - bus.v_min)
    cost: ca.SX = ca.SX(0)
    x = ca.vertcat(v_meas, e_meas)  # x_0: the measurement
    for k in range(N):
        u = ca.SX.sym(f"u_{k}", 2)
        iu = add_var(u, -inf, inf)
        idx_u.append(iu)
        cost += stage_cost(x) + r_d_rest * (u[0] - u_rest[0]) ** 2 + r_q * (u[1] - u_rest[1]) ** 2
        circle = (u[0] ** 2 + u[1] ** 2) * circle_scale
        ellipse = (
            (kappa * omega_r * m.L_q * u[1]) ** 2
            + (kappa * omega_r * (m.L_d * u[0] + m.lambda_m)) ** 2
            - ((1.0 - params.voltage_margin) * 0.5 * x[0]) ** 2
        ) * ellipse_scale
        ic = add_con(circle, -inf, 1.0)
        ie = add_con(ellipse, -inf, 0.0)
        dv = reduced_bus_derivative(x[0], u[0], u[1], omega_r, i_load, m, bus)
        if params.current_lag > 0:
            drop = current_step_energy(u_before, u, omega_r, m, params.current_lag) / (
                bus.C * x[0]
            )  # V
            dv = dv - drop / T_s
            cost += q_v * ca.fmin(x[0] - drop - bus.v_ref, 0.0) ** 2  # the low point
        u_before = u
        x_next = ca.vertcat(x[0] + T_s * dv, x[1] + T_s * (bus.v_ref - x[0]))

        s = ca.SX.sym(f"s_{k + 1}")
        i_s = add_var(s, 0.0, inf)
        x = ca.SX.sym(f"x_{k + 1}", 2)
        ix = add_var(x, -inf, inf)
        idx_s.extend(i_s)
        idx_x.append(ix)
        i_dyn = add_con(x - x_next, 0.0, 0.0)
        # one row for both bounds (see the module docstring), in V like the violation
        outside = ((x[0] - centre) ** 2 - half_width**2) / (2.0 * half_width)
        i_bus = add_con(outside - s, -inf, 0.0)
        for kind, rows in zip(g_kinds, (ic, ie, i_dyn, i_bus), strict=True):
            g_kinds[kind].append(rows)
        cost += params.slack_linear * s + params.slack_quadratic * s**2
    cost += stage_cost(x)

    nlp = {"x": ca.vertcat(*w), "p": p, "f": cost, "g": ca.vertcat(*g)}
    data = {
        "machine": asdict(machine),
        "bus": asdict(bus),
        "nmpc": {name: getattr(params, name) for name in _NLP_FIELDS},
    }
    if params.adapt:  # named only when on: the paper's NLP keeps its cache key
        data["nmpc"]["adapt"] = True
    return NmpcProblem(
        nlp=nlp,
        lbw=np.array(lbw, dtype=float),
        ubw=np.array(ubw, dtype=float),
        lbg=np.array(lbg, dtype=float),
        ubg=np.array(ubg, dtype=float),
        idx_x=np.array(idx_x, dtype=np.intp),
        idx_u=np.array(idx_u, dtype=np.intp),
        idx_s=np.array(idx_s, dtype=np.intp),
        idx_ellipse=np.array(g_kinds["ellipse"], dtype=np.intp).ravel(),
        shift_w=_shift_permutation(len(lbw), [idx_x, idx_u, [[i] for i in idx_s]]),
        shift_g=_shift_permutation(len(lbg), list(g_kinds.values())),
        data=data,
    )


class LearntMachine(NamedTuple):
    """The machine data the prediction model reads (H, V·s, Ω, A), any of them a CasADi
    symbol: with ``adapt``, L_q and λ_m are the NLP's parameters."""

    L_d: Any
    L_q: Any
    lambda_m: Any
    r_s: Any
    i_peak: float


# The tuned preset (``tuned_params``; the search behind it: studies/nmpc_tuning.py,
# docs/comparison.md): it predicts the currents' transient, with the lag of the current
# loop it runs on, and weighs the inputs about the static optimum of the measured load.
TUNED: dict[str, Any] = {
    "Q_diag": (3.0, 9e4),
    "R_diag": (3.0, 3.0),
    "input_reference": "static_optimum",
}


# What the tuned preset changes with ``adapt`` (docs/nmpc.md, docs/robustness.md,
# benchmarks/adaptive_robustness.py). With the machine learnt, the static optimum u°
# sits on the plant's real voltage limit, and from there the current loop has no voltage
# to take the currents off it when the load falls (case 2's 81 -> 34 kW drop overshot
# 43-49 V, against 30-36 V for a PI whose wrong model happened to leave headroom):
# resting 8 % inside the ellipse costs 7.7 A at case 2's 81 kW (229.2 A against
# 221.5 A) and takes 8-18 V off that overshoot. And with the model right, the integral
# has only what is not learnt to make up (L_d, r_s): Q_e 1.5 times the fixed preset's
# ends the levels nearer v* (within 0.05 V on both models, where 9·10⁴ left two of case
# 2's L_d plants 0.06-0.07 V off on the switching model).
#
# And R_d scaled by the d current's stored energy per watt against the q current's
# ("static_optimum_energy", d_weight_share): on a load increase at 7000 rpm a watt
# through i_d stores a third of what it stores through i_q, and the plan with R_d = R_q
# stepped i_q past u° (case 1, L_d -20 %: (-94.9, -179.6) A for a point that settles at
# (-93.2, -177.2) A), the energy the bus paid for in its dip; with R_d ≈ 0.12 it takes
# (-115.6, -175.1) A: dip 6.83 -> 6.42 V, settled 0.38 -> 0.23 ms. At 8000 rpm's 81 kW,
# deep in flux weakening, a watt stores more through i_d, and R_d stays R_q.
TUNED_ADAPT: dict[str, Any] = {
    "voltage_reserve": 0.08,
    "Q_diag": (3.0, 1.35e5),
    "input_reference": "static_optimum_energy",
}


def tuned_params(params: NmpcParams, current_lag: float) -> NmpcParams:
    """``params`` with the tuned preset and the current loop's lag (s); with ``adapt``
    ``TUNED_ADAPT`` on top (its ``voltage_reserve`` only where ``params`` leaves it to
    the preset: None)."""
    preset = dict(TUNED)
    if params.adapt:
        preset.update(TUNED_ADAPT)
        if params.voltage_reserve is not None:
            del preset["voltage_reserve"]
    return replace(params, current_lag=current_lag, **preset)


def d_weight_share(u_rest, u_before, omega_r, m: MachineParams, v_dc, v_ref: float):
    """The share of R_d that weighs i_d about u° with "static_optimum_energy", for u°
    ``u_rest`` and the references in force ``u_before`` (A, each (i_d, i_q)):
    min(1, ρ)^D_WEIGHT_POWER, at least D_WEIGHT_FLOOR, ρ the larger at the two points of

        ρ = (∂E/∂i_d / ∂P/∂i_d) / (∂E/∂i_q / ∂P/∂i_q)
          = L_d |i_d| |∂P/∂i_q| / (L_q |i_q| |∂P/∂i_d|),

    the energy E = (3/4)(L_d i_d² + L_q i_q²) the inductances store per watt of power to
    the bus P (``steady_power_to_bus``) through i_d over that through i_q. ρ < 1: the d
    current reaches a new power for less stored energy, which the bus pays in its first
    dip, so R (which only shapes the transient about u°) lets the plan take it there.
    The larger of the two points: a load decrease from a point deep in flux weakening
    keeps the whole R_d. And the share applies while the bus, measured v_dc (V), is
    short of energy: it fades to 1 (R_d itself) as v_dc rises from v_ref to
    (1 + D_WEIGHT_SURPLUS) v_ref (V). Any argument but v_ref may be a CasADi symbol;
    pure."""
    i_d, i_q = ca.SX.sym("i_d"), ca.SX.sym("i_q")
    power = steady_power_to_bus(i_d, i_q, omega_r, m)
    grad = ca.gradient(power, ca.vertcat(i_d, i_q))
    ratios = []
    for point in (u_rest, u_before):
        g = ca.substitute(grad, ca.vertcat(i_d, i_q), ca.vertcat(point[0], point[1]))
        energy_d = m.L_d * ca.fabs(point[0]) * ca.fabs(g[1])
        energy_q = m.L_q * ca.fabs(point[1]) * ca.fabs(g[0])
        ratios.append(energy_d / (energy_q + 1e-12))  # 0 at no load: the floor
    share = ca.fmax(ca.fmin(ca.fmax(*ratios), 1.0) ** D_WEIGHT_POWER, D_WEIGHT_FLOOR)
    surplus = ca.fmin(ca.fmax((v_dc - v_ref) / (D_WEIGHT_SURPLUS * v_ref), 0.0), 1.0)
    return share + (1.0 - share) * surplus


def current_step_energy(u_before, u, omega_r, m: MachineParams, lag: float):
    """Energy (J) the bus does not receive, beyond the reduced model's, when the current
    references step from u_before to u (A) at the start of a period: the energy the
    inductances store, (3/4)(L_d i_d² + L_q i_q²) (amplitude-invariant dq), plus the
    power the current loop delivers late, lag · (P(u) - P(u_before)) with P the power
    to the bus and ``lag`` (s) the area between a unit reference step and its response.
    Negative when the currents fall (the inductances give their energy back)."""

    stored = 0.75 * (
        m.L_d * (u[0] ** 2 - u_before[0] ** 2) + m.L_q * (u[1] ** 2 - u_before[1] ** 2)
    )
    return stored + lag * (
        steady_power_to_bus(u[0], u[1], omega_r, m)
        - steady_power_to_bus(u_before[0], u_before[1], omega_r, m)
    )


def _shift_permutation(n: int, kinds: list[list[list[int]]]) -> np.ndarray:
    """Indices that move every block of each kind one stage earlier, the last repeated.

    ``kinds`` holds, per kind, the index lists of its blocks stage by stage.
    """
    perm = np.arange(n)
    for blocks in kinds:
        for cur, nxt in zip(blocks[:-1], blocks[1:], strict=False):
            perm[cur] = nxt
    return perm
