"""Linearisation of the whole closed loop at an operating point, lifted to one outer period.

The closed loop is the board of ``sim.build.make_board`` (the current loop with its
one-sample delay, the outer controller every ``ratio`` inner samples, its references held
in between) around the plant advanced over each inner interval with the duty held. Its
state at the start of an inner sample k is

    z = (x, c, r, o)

with x the plant's state (v_dc, i_d, i_q; with a filtered load also the filter's current
and voltage), c the current loop's (its observer's prior î(k|k-1), its disturbance
estimate, and the duty computed at k-1 that the PWM applies over [k, k+1]), r the
references the current loop is given (held between outer samples) and o the outer
controller's (the NMPC's e_int and its last references; a PI's energy integral).

Each block is linearised on the code the simulator runs: the plant's ``advance`` and the
current loop's ``_step_python`` by central differences, the outer controller by its own
gains (the PIs, central differences of their step) or, for the NMPC, the sensitivity of its
first move to its parameters from the NLP's KKT system at the converged solution
(``nmpc_sensitivity``). Composed over one inner sample they give z_{k+1} = A_j z_k +
B_j w_k, j = k mod ratio, with w = (i_inj, e): a current drawn from the bus terminals
(seen by the load-current sensor) and a perturbation of the v_dc the outer controller
reads. The product Φ = A_{ratio-1} ... A_0 over one outer period (the lifted,
time-invariant model sampled at the outer instants) gives the eigenvalues; the periodic
matrices give the frequency responses (``frequency_response``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from pmsg_nmpc.control.baselines import PiBaseline
from pmsg_nmpc.control.board import DriveController
from pmsg_nmpc.control.current_loop import CurrentController
from pmsg_nmpc.control.nmpc.controller import Nmpc
from pmsg_nmpc.errors import ParameterError
from pmsg_nmpc.params import BusParams, MachineParams
from pmsg_nmpc.plant.averaged import AveragedPlant, averaged_derivative
from pmsg_nmpc.plant.loads import ConstantPowerLoad, LcInputFilter
from pmsg_nmpc.plant.rk4 import rk4
from pmsg_nmpc.plant.switching import SwitchingPlant

# Relative step of the central differences (of max(|value|, 1)): the blocks are smooth
# at an operating point inside the limits, their values O(1)–O(10³); the truncation
# error (h²) and the rounding error (ε/h ≈ 2e-11) are both below 1e-9 of the entries.
FD_STEP = 1e-5

STATE_GROUPS = ("bus", "current loop", "integrator")

# The switching plant's one-period map depends on the rotor angle (where the bridge's
# pulses fall against the phase currents); the outer loop sees it over many periods, so
# its Jacobian is the mean over this many angles of one electrical period (24 against
# 48: Z_out the same to 0.002 dB and 0.01° from 1 Hz to 2 kHz, the PI at 43.5 and 81 kW).
SWITCHING_ANGLES = 24


# --- the load the bus carries, as the linearisation and the time-domain runs see it ---


@dataclass(frozen=True)
class BusLoad:
    """The load on the bus: a constant current ``current_A`` (A, the source alone: no
    incremental conductance), or a constant power ``power_W`` (W) at the bus or behind
    an LC input filter ``input_filter``."""

    current_A: float = 0.0
    power_W: float | None = None
    input_filter: LcInputFilter | None = None

    @property
    def n_states(self) -> int:
        return 2 if self.input_filter is not None else 0

    def equilibrium(self, v_dc: float) -> np.ndarray:
        """The filter's (i_f, v_f) in steady state on a bus at v_dc (V); empty without one."""
        f = self.input_filter
        if f is None:
            return np.zeros(0)
        assert self.power_W is not None
        disc = v_dc * v_dc - 4.0 * f.R * self.power_W
        if disc < 0:
            raise ParameterError(
                f"the filter's resistance {f.R} Ω cannot pass {self.power_W / 1e3:g} kW "
                f"from {v_dc:g} V"
            )
        v_f = 0.5 * (v_dc + math.sqrt(disc))
        return np.array([self.power_W / v_f, v_f])

    def terminal_current(self, x: np.ndarray, i_inj: float = 0.0) -> float:
        """The current (A) drawn at the bus terminals, what the load sensor measures."""
        if self.input_filter is not None:
            return float(x[3]) + i_inj
        if self.power_W is not None:
            return self.power_W / float(x[0]) + i_inj
        return self.current_A + i_inj

    def dc_current(self, v_dc: float) -> float:
        """Terminal current (A) in steady state at v_dc (V)."""
        if self.input_filter is not None:
            return float(self.equilibrium(v_dc)[0])
        if self.power_W is not None:
            return self.power_W / v_dc
        return self.current_A


def filter_derivative(i_f: float, v_f: float, v_dc: float, power: float, f: LcInputFilter):
    """d/dt (i_f, v_f) of an LC input filter feeding a constant-power load (A/s, V/s):
    L di_f/dt = v_dc - R i_f - v_f, C dv_f/dt = i_f - i_P(v_f), with i_P the
    ``ConstantPowerLoad``'s current (P/v_f above its knee, resistive below)."""
    return (v_dc - f.R * i_f - v_f) / f.L, (i_f - ConstantPowerLoad(power).current(v_f)) / f.C


def advance_with_load(
    x: np.ndarray,
    d_dq: tuple[float, float],
    omega_r: float,
    load: BusLoad,
    i_inj: float,
    dt: float,
    machine: MachineParams,
    bus: BusParams,
    substeps: int = 2,
) -> np.ndarray:
    """The averaged plant with the load's states, advanced by RK4 over dt (s) with the
    duty and the injected terminal current i_inj (A) held: the reference the
    linearisation differentiates (the same RK4 as ``AveragedPlant``)."""
    f = load.input_filter
    if f is None:

        def g(s: np.ndarray) -> np.ndarray:
            return averaged_derivative(
                s, d_dq, omega_r, load.terminal_current(s, i_inj), machine, bus
            )

        return rk4(g, np.asarray(x, dtype=float), dt, substeps)
    assert load.power_W is not None
    power = load.power_W

    def h(s: np.ndarray) -> np.ndarray:
        d3 = averaged_derivative(s[:3], d_dq, omega_r, s[3] + i_inj, machine, bus)
        di, dv = filter_derivative(s[3], s[4], s[0], power, f)
        return np.array([d3[0], d3[1], d3[2], di, dv])

    return rk4(h, np.asarray(x, dtype=float), dt, substeps)


# --- the operating point ---


@dataclass
class OperatingPoint:
    """A closed-loop steady state: the plant's state ``x`` at the start of an outer
    sample, the board there (its current loop and outer controller in the state they
    reached), the electrical speed (rad/s) and the load; ``plant`` the plant model the
    loop settled on (None: the averaged plant of ``machine`` and ``bus``); ``visits`` the
    outer controller's inputs over the last outer samples of a run on the switching plant
    (rows v_dc, i_L, its state; ``outer_linear``)."""

    x: np.ndarray
    board: DriveController
    omega_r: float
    load: BusLoad
    machine: MachineParams
    bus: BusParams
    plant: AveragedPlant | SwitchingPlant | None = None
    visits: np.ndarray | None = None

    @property
    def v_dc(self) -> float:
        return float(self.x[0])


def _central(
    f: Callable[[np.ndarray], np.ndarray], u: np.ndarray, steps: np.ndarray | None = None
) -> np.ndarray:
    """Jacobian of f at u by central differences, steps ``steps`` or FD_STEP · max(|u_i|, 1)."""
    u = np.asarray(u, dtype=float)
    cols = []
    for i in range(u.size):
        h = FD_STEP * max(abs(u[i]), 1.0) if steps is None else float(steps[i])
        up, dn = u.copy(), u.copy()
        up[i] += h
        dn[i] -= h
        cols.append((np.asarray(f(up)) - np.asarray(f(dn))) / (2.0 * h))
    return np.column_stack(cols)


# --- the blocks ---


def current_loop_state(cl: CurrentController) -> np.ndarray:
    """The current loop's state where its step keeps it: the compiled step's struct when
    it runs compiled, else the Python attributes of ``_step_python``."""
    if cl._step_c is not None:
        st = cl._state
        return np.array([*st.prior[:2], *st.delta[:2], *st.d_applied[:2]], dtype=float)
    return np.array([*cl._prior, *cl._delta, *cl._d_applied], dtype=float)


def _python_state(cl: CurrentController) -> np.ndarray:
    return np.array([*cl._prior, *cl._delta, *cl._d_applied], dtype=float)


def _setcurrent_loop_state(cl: CurrentController, s: np.ndarray) -> None:
    cl._prior = [float(s[0]), float(s[1])]
    cl._delta = [float(s[2]), float(s[3])]
    cl._d_applied = [float(s[4]), float(s[5])]


@dataclass(frozen=True)
class OuterLinear:
    """The outer controller linearised: (r', o') = F_v v + F_i i_L + F_o o, with r the
    references (2) and o its state; ``state_names`` name o's entries."""

    F_v: np.ndarray
    F_i: np.ndarray
    F_o: np.ndarray
    state_names: tuple[str, ...]


def outer_state(outer: object) -> np.ndarray:
    """The outer controller's state: the NMPC's (e_int, i_d*_-1, i_q*_-1), a PI's
    energy integral."""
    if isinstance(outer, Nmpc):
        return np.array([outer.e_int, *outer._last_u], dtype=float)
    if isinstance(outer, PiBaseline):
        return np.array([outer._integral], dtype=float)
    raise ParameterError(f"the stability analysis does not know the outer controller {outer!r}")


def set_outer_state(outer: object, s: np.ndarray) -> None:
    if isinstance(outer, Nmpc):
        outer.e_int = float(s[0])
        outer._last_u = (float(s[1]), float(s[2]))
    elif isinstance(outer, PiBaseline):
        outer._integral = float(s[0])
    else:
        raise ParameterError(f"the stability analysis does not know the outer controller {outer!r}")


def outer_step_fd(
    outer: object, v_dc: float, i_L: float, omega_r: float, steps: np.ndarray | None = None
) -> np.ndarray:
    """∂(r', o')/∂(v_dc, i_L, o) of the controller's own ``step`` by central differences
    (the state restored after each call; ``steps`` per input, default ``FD_STEP``
    relative); (2 + n_o) × (2 + n_o)."""
    s0 = outer_state(outer)

    def f(u: np.ndarray) -> np.ndarray:
        set_outer_state(outer, u[2:])
        i_d, i_q, _ = outer.step(float(u[0]), float(u[1]), omega_r)  # type: ignore[attr-defined]
        return np.array([i_d, i_q, *outer_state(outer)])

    try:
        return _central(f, np.concatenate([[v_dc, i_L], s0]), steps)
    finally:
        set_outer_state(outer, s0)


def outer_linear(
    outer: object,
    v_dc: float,
    i_L: float,
    omega_r: float,
    nmpc_side: str = "mean",
    visits: np.ndarray | None = None,
) -> OuterLinear:
    """The outer controller's local feedback at (v_dc, i_L, its state): the NMPC's from
    the KKT sensitivity of its first move (``nmpc_sensitivity``), a PI's from its step.

    ``visits`` (rows v_dc, i_L, outer state: the inputs the controller read in a settled
    run on the switching plant) gives, for an NMPC with a kink at its steady state (the
    tuned one's low-point penalty), the mean of its local gains at those inputs: the
    switching ripple at the outer samples (±2 mV at 43.5 kW, ±5 mV at 81 kW) moves it
    across the kink every few samples, a dither far larger than a sweep's tones, so the
    gain a small signal meets is the average of the branches it visits (docs/stability.md)."""
    if isinstance(outer, Nmpc):
        if visits is not None and outer.params.current_lag > 0:
            J = _visited_nmpc_gain(outer, visits, omega_r)
        else:
            J = nmpc_step_jacobian(outer, v_dc, i_L, omega_r, side=nmpc_side)
        names: tuple[str, ...] = ("e_int", "i_d_ref_prev", "i_q_ref_prev")
    elif isinstance(outer, PiBaseline):
        J = outer_step_fd(outer, v_dc, i_L, omega_r)
        names = ("energy_integral",)
    else:
        raise ParameterError(f"the stability analysis does not know the outer controller {outer!r}")
    return OuterLinear(J[:, 0], J[:, 1], J[:, 2:], names)


def _visited_nmpc_gain(controller: Nmpc, visits: np.ndarray, omega_r: float) -> np.ndarray:
    """The mean of the NMPC's step Jacobian (its KKT sensitivity at each point) over the
    visited inputs (rows v_dc, i_L, e_int, i_d*_-1, i_q*_-1); the state restored."""
    saved = outer_state(controller)
    try:
        gains = []
        for row in np.asarray(visits, dtype=float):
            set_outer_state(controller, row[2:])
            gains.append(
                nmpc_step_jacobian(controller, float(row[0]), float(row[1]), omega_r, side="point")
            )
        return np.mean(gains, axis=0)
    finally:
        set_outer_state(controller, saved)


# --- the NMPC's sensitivity from its KKT system ---

# A row or bound is active where its multiplier exceeds this share of the largest.
ACTIVE_SHARE = 1e-6


@dataclass(frozen=True)
class NmpcSensitivity:
    """d u_0 / d p at the converged solution (2 × 9: p the NLP's nine parameters), the
    solution's u_0 (A), the number of active inequality rows and the smallest active
    multiplier (strict complementarity: the sensitivity is that of a smooth solution)."""

    du0_dp: np.ndarray
    u0: tuple[float, float]
    n_active: int
    smallest_active_multiplier: float


def nmpc_sensitivity(controller: Nmpc, p: tuple[float, ...]) -> NmpcSensitivity:
    """The sensitivity of the NMPC's first move to its parameters p, from the KKT system.

    The NLP is solved tightly (IPOPT, tolerance 1e-12, from the controller's last plan);
    its active set (equality rows; inequality rows and variable bounds with a multiplier
    above 1e-6 of the largest) fixes the KKT matrix [H Aᵀ; A 0], H the Lagrangian's
    Hessian, A the active rows' Jacobian; d(w, λ)/dp solves it with the right-hand side
    −(∂²L/∂w∂p, ∂g_A/∂p). CasADi differentiates the NLP's expressions.
    """
    import casadi as ca

    pb = controller.problem
    solver, kkt = _kkt_functions(pb)
    plan = controller.plan
    w0 = pb.initial_guess(p[0], p[1], controller._last_u)
    if plan is not None and plan.age == 0:
        w0[pb.idx_x.ravel()] = plan.x[1:].ravel()
        w0[pb.idx_u.ravel()] = plan.u.ravel()
        w0[pb.idx_s] = plan.slack
    sol = solver(x0=w0, p=ca.DM(list(p)), lbx=pb.lbw, ubx=pb.ubw, lbg=pb.lbg, ubg=pb.ubg)
    w = np.asarray(sol["x"]).ravel()
    lam_g = np.asarray(sol["lam_g"]).ravel()
    lam_w = np.asarray(sol["lam_x"]).ravel()
    H, Hp, G, Gp = (np.asarray(m) for m in kkt(w, list(p), lam_g))
    scale = max(float(np.max(np.abs(lam_g), initial=0.0)), float(np.max(np.abs(lam_w))), 1.0)
    equality = pb.lbg == pb.ubg
    active_g = equality | (np.abs(lam_g) > ACTIVE_SHARE * scale)
    active_w = np.abs(lam_w) > ACTIVE_SHARE * scale
    E = np.eye(pb.n_w)[active_w]
    A = np.vstack([G[active_g], E])
    Ap = np.vstack([Gp[active_g], np.zeros((E.shape[0], len(p)))])
    n_a = A.shape[0]
    K = np.block([[H, A.T], [A, np.zeros((n_a, n_a))]])
    rhs = -np.vstack([Hp, Ap])
    try:
        dsol = np.linalg.solve(K, rhs)
    except np.linalg.LinAlgError:  # a degenerate active set (a row weakly active)
        dsol = np.linalg.lstsq(K, rhs, rcond=None)[0]
    i_u = pb.idx_u[0]
    multipliers = np.concatenate([np.abs(lam_g[active_g & ~equality]), np.abs(lam_w[active_w])])
    return NmpcSensitivity(
        du0_dp=dsol[i_u, :],
        u0=(float(w[i_u[0]]), float(w[i_u[1]])),
        n_active=int(np.sum(active_g & ~equality) + np.sum(active_w)),
        smallest_active_multiplier=float(np.min(multipliers, initial=math.inf)),
    )


_KKT: dict[int, tuple[object, object, object]] = {}


def _kkt_functions(pb):
    """A tight IPOPT and the KKT matrices' function of the problem (one per process)."""
    import casadi as ca

    key = id(pb)
    if key not in _KKT:
        opts = {
            "ipopt.tol": 1e-12,
            "ipopt.constr_viol_tol": 1e-12,
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.max_iter": 500,
            "print_time": False,
        }
        nlp = pb.nlp
        solver = ca.nlpsol("stability_kkt", "ipopt", nlp, opts)
        wsym, psym, lsym = nlp["x"], nlp["p"], ca.SX.sym("lam", pb.n_g)
        lag = nlp["f"] + ca.dot(lsym, nlp["g"])
        H = ca.hessian(lag, wsym)[0]
        Hp = ca.jacobian(ca.gradient(lag, wsym), psym)
        G, Gp = ca.jacobian(nlp["g"], wsym), ca.jacobian(nlp["g"], psym)
        kkt = ca.Function("stability_kkt_matrices", [wsym, psym, lsym], [H, Hp, G, Gp])
        _KKT[key] = (pb, solver, kkt)  # the problem kept alive: its id stays its own
    return _KKT[key][1], _KKT[key][2]


def nmpc_parameters(controller: Nmpc, v_dc: float, i_L: float, omega_r: float, state: np.ndarray):
    """The NLP's parameter vector the controller's step builds from its inputs and state
    (the static optimum u° of the measured load with ``input_reference`` "static_optimum")."""
    kappa = controller.voltage_scale.value if controller.voltage_scale is not None else 1.0
    p = (v_dc, float(state[0]), i_L, omega_r, kappa, float(state[1]), float(state[2]), 0.0, 0.0)
    if controller._rest_at_optimum:
        point = controller._static_point(p)
        if point is not None:
            p = (*p[:7], point[0], point[1])
    return p


# Parameter step (of the scale of each input: 1 mV, 1 mA, 1 µV·s, 1 mA) at which the
# one-sided sensitivities are taken: far above the solver's 1e-12, far below the signals.
_ONE_SIDED = np.array([1e-3, 1e-3, 1e-6, 1e-3, 1e-3])


def nmpc_step_jacobian(
    controller: Nmpc,
    v_dc: float,
    i_L: float,
    omega_r: float,
    spread: list | None = None,
    side: str = "mean",
) -> np.ndarray:
    """∂(r', o')/∂(v_dc, i_L, o) of the NMPC's step, o = (e_int, i_d*_-1, i_q*_-1), from the
    KKT sensitivity of u_0; r' = u_0, e_int' = e_int + T_s (v* - v_dc), (i_d*, i_q*)_-1' = u_0.

    Each input's column is the mean of the KKT sensitivities at the parameters moved a
    little either way along that input (``_ONE_SIDED``): where the NLP is smooth that is
    the sensitivity at the point (to 1e-9), and where it is not — the tuned NMPC's
    penalty of the bus low point below v*, min(·, 0)², has its kink exactly at the steady
    state — it is the mean of the two one-sided gains, the describing function of a
    sinusoid about the point (what a sweep measures) and what central differences of the
    controller's step give. ``spread`` (if a list) gets the largest relative difference
    between the two sides. The static optimum u° (a parameter with ``input_reference``
    "static_optimum") is differentiated through the controller's own table by central
    differences.

    Without the low-point penalty (``current_lag`` 0: the paper's NMPC) "mean" is the
    sensitivity at the point ("point"), one solve. ``side`` "below" or "above" takes
    every column from the one side of such a kink
    where the measured v_dc is a little below (above) its steady value: the branch a
    load step up (down) follows."""
    state = outer_state(controller)
    inputs = np.array([v_dc, i_L, *state])

    def params(u: np.ndarray) -> np.ndarray:
        return np.array(nmpc_parameters(controller, float(u[0]), float(u[1]), omega_r, u[2:]))

    dp = _central(params, inputs)  # 9 × 5
    du = np.zeros((2, 5))
    worst = 0.0
    if side == "mean" and controller.params.current_lag == 0.0:
        side = "point"  # no low-point penalty: nothing in the NLP has a kink at the point
    if side == "point":
        du = nmpc_sensitivity(controller, tuple(params(inputs))).du0_dp @ dp
    elif side in ("below", "above"):
        moved = inputs.copy()
        moved[0] += (-1.0 if side == "below" else 1.0) * _ONE_SIDED[0]
        du = nmpc_sensitivity(controller, tuple(params(moved))).du0_dp @ dp
    elif side != "mean":
        raise ParameterError(f"side = {side!r}: must be mean, point, below or above")
    for i in range(5 if side == "mean" else 0):
        sides = []
        for sign in (1.0, -1.0):
            moved = inputs.copy()
            moved[i] += sign * _ONE_SIDED[i]
            sides.append(nmpc_sensitivity(controller, tuple(params(moved))).du0_dp @ dp[:, i])
        du[:, i] = 0.5 * (sides[0] + sides[1])
        size = max(float(np.max(np.abs(du[:, i]))), 1e-12)
        worst = max(worst, float(np.max(np.abs(sides[0] - sides[1]))) / size)
    if spread is not None:
        spread.append(worst)
    J = np.zeros((5, 5))
    J[0:2] = du
    J[2, 0], J[2, 2] = -controller.T_s, 1.0
    J[3:5] = du
    return J


# --- the closed loop, sample by sample ---


@dataclass(frozen=True)
class ClosedLoopModel:
    """The linearised closed loop over one outer period: z_{k+1} = A[j] z_k + B[j] w_k,
    j = 0 .. ratio-1 (j = 0 the outer sample), w = (i_inj (A), e (V)); v_dc = z[0].

    ``groups`` gives each state's group ("bus", "current loop", "integrator"), ``names``
    its name; ``T_s`` the inner and ``T_s_outer`` the outer period (s)."""

    A: np.ndarray  # (ratio, n, n)
    B: np.ndarray  # (ratio, n, 2)
    names: tuple[str, ...]
    groups: tuple[str, ...]
    T_s: float
    T_s_outer: float
    point: dict = field(default_factory=dict)

    @property
    def ratio(self) -> int:
        return self.A.shape[0]

    @property
    def n(self) -> int:
        return self.A.shape[1]

    def lifted(self) -> tuple[np.ndarray, np.ndarray]:
        """Φ (n × n) over one outer period from an outer sample, and Γ_e (n): the response
        to e held at the outer sample (e is read there only)."""
        Phi = np.eye(self.n)
        gamma = np.zeros(self.n)
        for j in range(self.ratio):
            gamma = self.A[j] @ gamma + (self.B[j][:, 1] if j == 0 else 0.0)
            Phi = self.A[j] @ Phi
        return Phi, gamma


def linearise(op: OperatingPoint, nmpc_side: str = "mean") -> ClosedLoopModel:
    """The closed loop linearised at ``op`` (module docstring); ``nmpc_side`` chooses the
    NMPC's gain where its NLP has a kink (``nmpc_step_jacobian``)."""
    board, load, m, omega = op.board, op.load, op.machine, op.omega_r
    if board.load_observer is not None or board.load_feedforward is not None:
        raise ParameterError(
            "the stability analysis linearises a board with a measured load current "
            "(load_measured = true): the load observer is not linearised"
        )
    if board.voltage_scale is not None:
        raise ParameterError("the stability analysis does not linearise learn_voltage (κ)")
    if board.delay != 1:
        raise ParameterError("the stability analysis linearises the current loop with delay 1")
    cl = board.current_loop
    assert isinstance(cl, CurrentController)
    T_s, ratio = board.T_s, board.ratio
    x0 = np.asarray(op.x, dtype=float)
    n_x = x0.size
    c0 = current_loop_state(cl)
    r0 = np.array(board._i_ref, dtype=float)
    o0 = outer_state(board.outer)
    n_o = o0.size
    v0 = float(x0[0])
    i_L0 = load.terminal_current(x0)
    # Blocks
    outer = outer_linear(board.outer, v0, i_L0, omega, nmpc_side, op.visits)
    set_outer_state(board.outer, o0)
    Jc = current_loop_jacobian(cl, omega, c0, x0, r0)

    plant = _plant_map(op, T_s)

    Jp = _central(plant, np.concatenate([x0, c0[4:6], [0.0]]))  # n_x × (n_x + 3)

    def measured(u: np.ndarray) -> np.ndarray:
        return np.array([load.terminal_current(u[:n_x], float(u[n_x]))])

    Jl = _central(measured, np.concatenate([x0, [0.0]]))  # 1 × (n_x + 1)

    ix = slice(0, n_x)
    ic = slice(n_x, n_x + 6)
    ir = slice(n_x + 6, n_x + 8)
    io = slice(n_x + 8, n_x + 8 + n_o)
    n = n_x + 8 + n_o
    A = np.zeros((ratio, n, n))
    B = np.zeros((ratio, n, 2))
    for j in range(ratio):
        Aj = np.zeros((n, n))
        Bj = np.zeros((n, 2))
        # references (and the outer state) after the outer step, as linear maps of (z, w)
        R_z = np.zeros((2, n))
        R_w = np.zeros((2, 2))
        if j == 0:
            # measured v (+ e) and measured load current
            dv_z = np.zeros(n)
            dv_z[0] = 1.0
            dv_w = np.array([0.0, 1.0])
            di_z = np.zeros(n)
            di_z[ix] = Jl[0, :n_x]
            di_w = np.array([Jl[0, n_x], 0.0])
            F_o_full = np.zeros((2 + n_o, n))
            F_o_full[:, io] = outer.F_o
            out_z = np.outer(outer.F_v, dv_z) + np.outer(outer.F_i, di_z) + F_o_full
            out_w = np.outer(outer.F_v, dv_w) + np.outer(outer.F_i, di_w)
            R_z, R_w = out_z[:2], out_w[:2]
            Aj[io] = out_z[2:]
            Bj[io] = out_w[2:]
        else:
            R_z[:, ir] = np.eye(2)
            Aj[io, io] = np.eye(n_o)
        Aj[ir] = R_z
        Bj[ir] = R_w
        # current loop: c' = Cs c + Ci i_meas + Cv v + Cr r_used
        Cs, Ci, Cv, Cr = Jc[:, :6], Jc[:, 6:8], Jc[:, 8], Jc[:, 9:11]
        Aj[ic, ic] += Cs
        Aj[ic, 1:3] += Ci
        Aj[ic, 0] += Cv
        Aj[ic] += Cr @ R_z
        Bj[ic] += Cr @ R_w
        # plant: x' = Px x + Pd d_old + Pw i_inj, d_old = c[4:6]
        Px, Pd, Pw = Jp[:, :n_x], Jp[:, n_x : n_x + 2], Jp[:, n_x + 2]
        Aj[ix, ix] += Px
        Aj[ix, n_x + 4 : n_x + 6] += Pd
        Bj[ix, 0] += Pw
        A[j], B[j] = Aj, Bj
    x_names = ["v_dc", "i_d", "i_q"] + (["i_filter", "v_filter"] if n_x == 5 else [])
    names = (
        *x_names,
        "cl_prior_d", "cl_prior_q", "cl_delta_d", "cl_delta_q", "cl_duty_d", "cl_duty_q",
        "i_d_ref", "i_q_ref", *outer.state_names,
    )  # fmt: skip
    groups = (
        "bus",
        "current loop",
        "current loop",
        *(["bus", "bus"] if n_x == 5 else []),
        *["current loop"] * 6,
        "integrator",
        "integrator",
        *["integrator"] * n_o,
    )
    point = {
        "v_dc_V": v0,
        "i_d_A": float(x0[1]),
        "i_q_A": float(x0[2]),
        "i_load_A": i_L0,
        "omega_r_rad_s": omega,
        "speed_rpm": m.speed_rpm(omega),
        "duty": [float(c0[4]), float(c0[5])],
        "T_s_outer_s": board.T_s_outer,
    }
    keep = _moving_states(A, B)
    A, B = A[:, keep][:, :, keep], B[:, keep]
    names = tuple(nm for nm, k in zip(names, keep, strict=True) if k)
    groups = tuple(g for g, k in zip(groups, keep, strict=True) if k)
    return ClosedLoopModel(A, B, names, groups, T_s, board.T_s_outer, point)


def _plant_map(op: OperatingPoint, T_s: float) -> Callable[[np.ndarray], np.ndarray]:
    """The plant over one inner interval as a function of u = (x, held duty, i_inj): the
    averaged plant's RK4 (``advance_with_load``), or the switching plant's one carrier
    period averaged over ``SWITCHING_ANGLES`` rotor angles (its own steady state differs
    from the averaged one, and where the integrators make Z_out a fraction of a mΩ that
    difference is most of what a sweep on it measures: docs/stability.md)."""
    load, n_x = op.load, op.x.size
    if op.plant is None or isinstance(op.plant, AveragedPlant):

        def averaged(u: np.ndarray) -> np.ndarray:
            d = (float(u[n_x]), float(u[n_x + 1]))
            return advance_with_load(
                u[:n_x], d, op.omega_r, load, u[n_x + 2], T_s, op.machine, op.bus
            )

        return averaged
    if type(op.plant) is not SwitchingPlant or load.input_filter is not None:
        raise ParameterError(
            "the stability analysis linearises the averaged plant, or the switching plant "
            "(without saturation) with the load at the bus terminals"
        )
    sw = op.plant
    angles = 2.0 * math.pi * np.arange(SWITCHING_ANGLES) / SWITCHING_ANGLES

    def switching(u: np.ndarray) -> np.ndarray:
        d = (float(u[n_x]), float(u[n_x + 1]))
        i_inj = float(u[n_x + 2])

        def current(v: float) -> float:
            return load.terminal_current(np.array([v]), i_inj)

        x = np.asarray(u[:n_x], dtype=float)
        ends = [sw.advance(x, d, th, op.omega_r, current, T_s) for th in angles]
        return np.mean(np.asarray(ends, dtype=float), axis=0)

    return switching


def _moving_states(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The states to keep: not those that never move (a row of the identity and no input
    in every sample: the current loop's disturbance estimate without integral action)
    nor those nothing reads (a zero column in every sample: the NMPC's last references
    when it does not predict the currents' transient)."""
    n = A.shape[1]
    keep = np.ones(n, dtype=bool)
    for i in range(n):
        unit = np.zeros(n)
        unit[i] = 1.0
        frozen = all(
            np.allclose(A[j, i], unit, atol=1e-12) and np.allclose(B[j, i], 0.0, atol=1e-12)
            for j in range(A.shape[0])
        )
        scale = max(float(np.max(np.abs(A))), 1.0)
        unread = all(
            np.max(np.abs(np.delete(A[j, :, i], i))) <= 1e-9 * scale for j in range(A.shape[0])
        )
        keep[i] = not (frozen or unread)
    return keep


def current_loop_jacobian(
    cl: CurrentController, omega: float, c0: np.ndarray, x0: np.ndarray, r0: np.ndarray
) -> np.ndarray:
    """∂c'/∂(c, i_meas, v_dc, r) of the current loop's step at state c0, plant state x0
    and references r0: its next state (6) against its state (6), the measured currents
    (2), v_dc (1) and the references (2); 6 × 11."""
    saved = (list(cl._prior), list(cl._delta), list(cl._d_applied))

    def f(u: np.ndarray) -> np.ndarray:
        _setcurrent_loop_state(cl, u[:6])
        cl._step_python((u[6], u[7]), u[8], omega, (u[9], u[10]))
        return _python_state(cl)

    try:
        return _central(f, np.concatenate([c0, x0[1:3], [x0[0]], r0]))
    finally:
        cl._prior, cl._delta, cl._d_applied = saved


# --- what the model says ---


@dataclass(frozen=True)
class Mode:
    """One eigenvalue of the lifted loop: z (per outer period), its continuous
    equivalent s = ln z / T_s_outer (1/s), damping ratio, frequency (Hz) and group."""

    z: complex
    s: complex
    damping: float
    frequency_Hz: float
    group: str

    @property
    def magnitude(self) -> float:
        return abs(self.z)


def modes(model: ClosedLoopModel) -> list[Mode]:
    """The lifted loop's eigenvalues, slowest first, each with the group of states that
    takes the largest share of it (participation factors |v_i w_i|)."""
    Phi, _ = model.lifted()
    lam, V = np.linalg.eig(Phi)
    W = np.linalg.inv(V)
    out = []
    for k, z in enumerate(lam):
        part = np.abs(V[:, k] * W[k, :])
        shares = {
            g: float(np.sum(part[[i for i, gi in enumerate(model.groups) if gi == g]]))
            for g in STATE_GROUPS
        }
        group = max(shares, key=lambda g: shares[g])
        if abs(z) < 1e-300:
            s = complex(-math.inf, 0.0)
        else:
            s = complex(np.log(complex(z))) / model.T_s_outer
        wn = abs(s)
        damping = -s.real / wn if wn > 0 and math.isfinite(wn) else 1.0
        out.append(Mode(complex(z), s, damping, abs(s.imag) / (2 * math.pi), group))
    out.sort(key=lambda md: -md.magnitude)
    return out


def frequency_response(
    model: ClosedLoopModel, freqs_Hz: np.ndarray, input_index: int
) -> np.ndarray:
    """The component at f of v_dc sampled every inner sample, per unit of the input
    (0: i_inj, held over each inner interval; 1: e, read at outer samples) a sinusoid at f:
    the harmonic transfer function's fundamental, what a Fourier extraction of a periodic
    steady state measures (aliases at f + m/T_s_outer fall in other bins). Complex, V/A
    or V/V."""
    A, B = model.A, model.B
    T, N, n = model.T_s, model.ratio, model.n
    out = np.zeros(len(freqs_Hz), dtype=complex)
    for q, f in enumerate(freqs_Hz):
        rot = np.exp(-2j * math.pi * f * T)
        # p_{k+1} = rot (A_k p_k + B_k w): p_N = M p_0 + r
        M = np.eye(n, dtype=complex)
        r = np.zeros(n, dtype=complex)
        for j in range(N):
            M = rot * (A[j] @ M)
            r = rot * (A[j] @ r + B[j][:, input_index])
        p0 = np.linalg.solve(np.eye(n) - M, r)
        p = p0
        acc = 0.0 + 0.0j
        for j in range(N):
            acc += p[0]
            p = rot * (A[j] @ p + B[j][:, input_index])
        out[q] = acc / N
    return out


def output_impedance(model: ClosedLoopModel, freqs_Hz: np.ndarray) -> np.ndarray:
    """Z_out(f) = -V̂_dc / Î (Ω) with I the current drawn at the bus terminals."""
    return -frequency_response(model, freqs_Hz, 0)


def loop_gain(model: ClosedLoopModel, freqs_Hz: np.ndarray) -> np.ndarray:
    """The v_dc loop's gain at the outer sampler, T(f) = -Ŷ/X̂ with the loop broken where
    the outer controller reads v_dc (x = y + e): from the lifted model's e → y (y = v_dc at
    the outer samples), G = C (z I - Φ)⁻¹ Γ_e, T = -G/(1 + G). A discrete-time quantity:
    T(f_s,o - f) is the conjugate of T(f), f_s,o = 1/T_s_outer."""
    Phi, gamma = model.lifted()
    n = model.n
    out = np.zeros(len(freqs_Hz), dtype=complex)
    for q, f in enumerate(freqs_Hz):
        z = np.exp(2j * math.pi * f * model.T_s_outer)
        G = np.linalg.solve(z * np.eye(n) - Phi, gamma)[0]
        out[q] = -G / (1.0 + G)
    return out
