"""Inner current loop (Section III of the paper), discrete time at T_s = 25 µs.

Structure, per sample k with the measured currents i(k):

1. Observer (steady-state Kalman filter per axis) → î(k|k), and the one-sample
   prediction p = î(k+1|k) from the voltage actually applied during [k, k+1].
2. Per-axis output-regulation law on the decoupled, delayed model
   u(k) = K ξ(k) + T i*, with ξ = (î(k|k), u(k-1)[, z(k)]): the delay state u(k-1) is
   the virtual input the applied voltage amounts to, so the controller, not the
   simulator, carries the delay.
3. Decoupling: v = D_u(ω) u + D_x(ω) p + ω λ_m e_q. With ``decoupling="discrete"``
   (default) D_u, D_x are chosen from the exact ZOH model so that the currents obey the
   per-axis models exactly at any speed; to first order in T_s they equal eq. (ctrlmods)
   (D_u = I, D_x p = (-ω L_q p_q, ω L_d p_d)), which ``decoupling="continuous"`` uses as
   printed. The continuous form leaves a cross-coupling of the order of
   (ω T_s / 2)(L_q/L_d) ≈ 25 % at 11400 rpm (the input matrix rotates within a sample);
   see docs/current_loop.md.
4. Modulation d = 2 v / v_dc with the measured v_dc, limited to the circle |d| ≤ d_max;
   the observer and the delay state are then driven by the limited (applied) voltage,
   which is the anti-windup; the optional integrator is frozen while limited.

Design (``design_current_loop``) runs once: LMI disk pole placement (cvxpy) and the
regulator equations; the controller's ``step`` uses plain floats and cached 2×2 matrices.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import expm, solve_discrete_are

from pmsg_nmpc.control.output_regulation import RegulatorSolution, solve_regulator_equations
from pmsg_nmpc.control.sdp_tuning import DiskPlacement, disk_pole_placement
from pmsg_nmpc.params import BusParams, MachineParams, ParameterError
from pmsg_nmpc.plant.averaged import AveragedPlant
from pmsg_nmpc.plant.machine import steady_state_voltage

DECOUPLING_MODES = ("discrete", "continuous")


@dataclass(frozen=True)
class CurrentLoopParams:
    """Parameters of the inner current loop design.

    Parameters
    ----------
    T_s : float
        Sampling period (s); one duty update per carrier period (25 µs, Table II).
    delay : int
        Computational delay in samples: 1 (default) means the duty computed at sample k
        is applied during [k+1, k+2]; 0 means it is applied at once.
    pole_radius : float
        Radius of the z-plane disk that must hold every closed-loop pole (dimensionless).
    pole_center : float
        Centre of that disk on the real axis (dimensionless).
    gain_bound : float
        Bound on ‖K‖₂ of the normalised per-axis gain (dimensionless: currents in A,
        the delay state as the current change it causes in one sample, A).
    integral_action : bool
        Add, per axis, an estimate of a constant input disturbance to the observer and
        subtract it from the command: an integrator of the prediction error (internal
        model of constants) that removes steady-state error under parameter mismatch
        without changing the nominal reference response.
    current_noise_std : float
        Standard deviation of the current measurement noise (A), observer model.
    process_noise_std : float
        Standard deviation of the per-sample model error of the currents (A), observer
        model; larger values make the observer trust the measurement more.
    disturbance_noise_std : float
        Standard deviation of the per-sample change of the constant-disturbance
        estimate, expressed as the current change the disturbance causes in one sample
        (A); sets how fast the integral action acts (used only with integral_action).
    decoupling : str
        ``"discrete"`` (exact ZOH decoupling, default) or ``"continuous"`` (eq. ctrlmods
        evaluated with the predicted currents).
    d_max : float
        Radius of the modulation-index circle |d_dq| ≤ d_max (linear sine PWM: 1).
    """

    T_s: float = 25e-6
    delay: int = 1
    pole_radius: float = 0.4
    pole_center: float = 0.0
    gain_bound: float = 5.0
    integral_action: bool = False
    current_noise_std: float = 0.5
    process_noise_std: float = 2.0
    disturbance_noise_std: float = 0.3
    decoupling: str = "discrete"
    d_max: float = 1.0

    def __post_init__(self) -> None:
        def require(ok: bool, name: str, rule: str) -> None:
            if not ok:
                raise ParameterError(f"{name} = {getattr(self, name)!r}: must be {rule}")

        require(self.T_s > 0 and math.isfinite(self.T_s), "T_s", "positive (s)")
        require(self.delay in (0, 1) and not isinstance(self.delay, bool), "delay", "0 or 1")
        require(0 < self.pole_radius < 1, "pole_radius", "in (0, 1)")
        require(
            abs(self.pole_center) + self.pole_radius <= 1, "pole_center", "inside the unit disk"
        )
        require(self.gain_bound > 0, "gain_bound", "positive")
        require(self.current_noise_std > 0, "current_noise_std", "positive (A)")
        require(self.process_noise_std > 0, "process_noise_std", "positive (A)")
        require(self.disturbance_noise_std > 0, "disturbance_noise_std", "positive (A)")
        require(self.decoupling in DECOUPLING_MODES, "decoupling", f"one of {DECOUPLING_MODES}")
        require(0 < self.d_max <= 1.0 + 1e-12, "d_max", "in (0, 1]")


@dataclass(frozen=True)
class AxisDesign:
    """Design of one axis (d or q) on its decoupled, delayed discrete model.

    Parameters
    ----------
    axis : str
        ``"d"`` or ``"q"``.
    a, b : float
        Per-axis ZOH model i(k+1) = a i(k) + b u(k) (dimensionless; A/V).
    A, B, C, Q, S : numpy.ndarray
        Design model x(k+1) = A x + B u, e = C x + Q i*, exosystem i*(k+1) = S i*; the
        state is (i, u_prev) with delay 1 (A, V) and (i) with delay 0.
    K : numpy.ndarray
        Feedback gain row (V/A for the current, V/V for u_prev).
    T : float
        Feed-forward gain of the reference (V/A).
    regulator : RegulatorSolution
        (Π, T) solving the regulator equations for this K.
    placement : DiskPlacement
        SDP result on the normalised model (gain, Lyapunov certificate, poles).
    closed_loop_poles : numpy.ndarray
        Eigenvalues of A + B K.
    spectral_radius : float
        Largest closed-loop pole modulus.
    observer_gain : float
        Steady-state Kalman filter gain on the current (dimensionless).
    disturbance_gain : float
        Filter gain of the disturbance estimate (A of one-sample current change per A
        of innovation); 0 without integral action.
    observer_poles : numpy.ndarray
        Eigenvalues of the one-step prediction-error dynamics A_o (I - L C).
    """

    axis: str
    a: float
    b: float
    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    Q: np.ndarray
    S: np.ndarray
    K: np.ndarray
    T: float
    regulator: RegulatorSolution
    placement: DiskPlacement
    closed_loop_poles: np.ndarray
    spectral_radius: float
    observer_gain: float
    disturbance_gain: float
    observer_poles: np.ndarray


@dataclass(frozen=True)
class CurrentLoopDesign:
    """Everything the design produced; the controller is built from it.

    Parameters
    ----------
    machine : MachineParams
        The model the design (and the controller's decoupling and observer) uses.
    params : CurrentLoopParams
        Design parameters.
    d, q : AxisDesign
        Per-axis designs.
    spectral_radius : float
        Largest closed-loop pole modulus over both axes (nominal, any speed with
        discrete decoupling).
    """

    machine: MachineParams
    params: CurrentLoopParams
    d: AxisDesign
    q: AxisDesign
    spectral_radius: float = field(init=False)

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "spectral_radius", max(self.d.spectral_radius, self.q.spectral_radius)
        )


def axis_zoh_model(r_s: float, inductance: float, T_s: float) -> tuple[float, float]:
    """ZOH discretisation (a, b) of L di/dt = -r_s i + u: i(k+1) = a i(k) + b u(k)."""
    a = math.exp(-r_s * T_s / inductance)
    b = (1.0 - a) / r_s if r_s > 0 else T_s / inductance
    return a, b


def axis_design_model(a: float, b: float, delay: int):
    """Design matrices (A, B) of one axis and the scaling D that normalises the state.

    Delay 1: x = (i(k), u(k-1)), i(k+1) = a i(k) + b u(k-1), u_prev(k+1) = u(k).
    Normalised x_n = D x and w = b u: u_prev counts as the current change it causes.
    """
    if delay == 1:
        return np.array([[a, b], [0.0, 0.0]]), np.array([[0.0], [1.0]]), np.diag([1.0, b])
    return np.array([[a]]), np.array([[b]]), np.eye(1)


def _observer_gains(a: float, params: CurrentLoopParams):
    """Steady-state Kalman filter gains (current, disturbance) from the DARE.

    Model per axis: i(k+1) = a i + (b u) + δ + w, δ(k+1) = δ + w_δ, y = i + n, with δ
    the one-sample current change a constant input disturbance causes (A).
    """
    r = np.array([[params.current_noise_std**2]])
    if params.integral_action:
        A_o = np.array([[a, 1.0], [0.0, 1.0]])
        Q_o = np.diag([params.process_noise_std**2, params.disturbance_noise_std**2])
    else:
        A_o = np.array([[a]])
        Q_o = np.array([[params.process_noise_std**2]])
    C_o = np.zeros((1, A_o.shape[0]))
    C_o[0, 0] = 1.0
    P = solve_discrete_are(A_o.T, C_o.T, Q_o, r)
    L = P @ C_o.T / (C_o @ P @ C_o.T + r)[0, 0]
    poles = np.linalg.eigvals(A_o @ (np.eye(A_o.shape[0]) - L @ C_o))
    l_i = float(L[0, 0])
    l_delta = float(L[1, 0]) if params.integral_action else 0.0
    return l_i, l_delta, poles


def _design_axis(axis: str, r_s: float, inductance: float, params: CurrentLoopParams) -> AxisDesign:
    a, b = axis_zoh_model(r_s, inductance, params.T_s)
    A, B, D = axis_design_model(a, b, params.delay)
    # In normalised coordinates both axes look alike (a ≈ 1) and the gain bound means
    # the same for both inductances.
    A_n = D @ A @ np.linalg.inv(D)
    B_n = D @ B / b
    placement = disk_pole_placement(
        A_n, B_n, params.pole_center, params.pole_radius, params.gain_bound
    )
    K = placement.K @ D / b
    C = np.zeros((1, A.shape[0]))
    C[0, 0] = -1.0  # e = i* - i
    Q = np.array([[1.0]])
    S = np.array([[1.0]])  # constant reference in discrete time
    regulator = solve_regulator_equations(A, B, C, Q, S, K)
    poles = np.linalg.eigvals(A + B @ K)
    l_i, l_delta, observer_poles = _observer_gains(a, params)
    return AxisDesign(
        axis=axis,
        a=a,
        b=b,
        A=A,
        B=B,
        C=C,
        Q=Q,
        S=S,
        K=K,
        T=float(regulator.T[0, 0]),
        regulator=regulator,
        placement=placement,
        closed_loop_poles=poles,
        spectral_radius=float(np.max(np.abs(poles))),
        observer_gain=l_i,
        disturbance_gain=l_delta,
        observer_poles=observer_poles,
    )


def design_current_loop(
    machine: MachineParams, params: CurrentLoopParams | None = None
) -> CurrentLoopDesign:
    """Design the inner current loop for ``machine`` (once; speed enters only at run time).

    With discrete decoupling the per-axis models are exact at every speed, so one design
    serves 0–n_max; the speed-dependent decoupling matrices are computed by the
    controller (and cached per speed).
    """
    params = params or CurrentLoopParams()
    return CurrentLoopDesign(
        machine=machine,
        params=params,
        d=_design_axis("d", machine.r_s, machine.L_d, params),
        q=_design_axis("q", machine.r_s, machine.L_q, params),
    )


def coupled_zoh_model(machine: MachineParams, omega_r: float, T_s: float):
    """Exact ZOH model of the dq currents: i(k+1) = Φ i(k) + Γ (v(k) + e).

    e = (0, -ω_r λ_m) (V) is the back-EMF seen as a voltage; returns (Φ, Γ, e).
    """
    m = machine
    A_c = np.array(
        [
            [-m.r_s / m.L_d, omega_r * m.L_q / m.L_d],
            [-omega_r * m.L_d / m.L_q, -m.r_s / m.L_q],
        ]
    )
    B_c = np.diag([1.0 / m.L_d, 1.0 / m.L_q])
    M = np.zeros((4, 4))
    M[:2, :2] = A_c * T_s
    M[:2, 2:] = B_c * T_s
    E = expm(M)
    return E[:2, :2], E[:2, 2:], np.array([0.0, -omega_r * m.lambda_m])


def decoupling_matrices(design: CurrentLoopDesign, omega_r: float):
    """(D_u, D_x, v_0) of the decoupling v = D_u u + D_x p + v_0 at speed ω_r.

    ``discrete``: with Φ, Γ of the coupled model and Φ₀ = diag(a_d, a_q),
    Γ₀ = diag(b_d, b_q), D_u = Γ⁻¹ Γ₀ and D_x = Γ⁻¹ (Φ₀ - Φ), so that
    Φ p + Γ (v + e) = Φ₀ p + Γ₀ u exactly. ``continuous``: eq. (ctrlmods).
    v_0 = -e = (0, ω_r λ_m) in both.
    """
    m = design.machine
    v_0 = np.array([0.0, omega_r * m.lambda_m])
    if design.params.decoupling == "continuous":
        D_x = np.array([[0.0, -omega_r * m.L_q], [omega_r * m.L_d, 0.0]])
        return np.eye(2), D_x, v_0
    Phi, Gamma, _ = coupled_zoh_model(m, omega_r, design.params.T_s)
    Gamma_inv = np.linalg.inv(Gamma)
    Phi_0 = np.diag([design.d.a, design.q.a])
    Gamma_0 = np.diag([design.d.b, design.q.b])
    return Gamma_inv @ Gamma_0, Gamma_inv @ (Phi_0 - Phi), v_0


class CurrentController:
    """Discrete current controller: ``step(i_dq_measured, v_dc, omega_r, i_dq_ref) -> (d_d, d_q)``.

    Call every T_s with the samples of that instant. With ``delay == 1`` the caller
    applies the returned duty during the next interval; the controller assumes the duty
    it returned on the previous call is the one applied now (``reset`` sets the first).
    After each step, ``saturated`` tells whether the duty was limited.
    """

    def __init__(self, design: CurrentLoopDesign, machine: MachineParams | None = None) -> None:
        if machine is not None and machine != design.machine:
            raise ParameterError("machine differs from the one the design was made for")
        self.design = design
        self.machine = design.machine
        self.delay = design.params.delay
        ax = (design.d, design.q)
        self._d_max = design.params.d_max
        self._a = (ax[0].a, ax[1].a)
        self._b = (ax[0].b, ax[1].b)
        # u that holds a current i constant in the per-axis model: u = (1 - a)/b · i.
        self._hold = ((1.0 - ax[0].a) / ax[0].b, (1.0 - ax[1].a) / ax[1].b)
        self._l_i = (ax[0].observer_gain, ax[1].observer_gain)
        self._l_delta = (ax[0].disturbance_gain, ax[1].disturbance_gain)
        self._T = (ax[0].T, ax[1].T)
        self._k_i = (float(ax[0].K[0, 0]), float(ax[1].K[0, 0]))
        self._k_u = (float(ax[0].K[0, 1]), float(ax[1].K[0, 1])) if self.delay else (0.0, 0.0)
        self._omega_cached: float | None = None
        self.reset()

    def reset(self, i_dq=(0.0, 0.0), d_dq=(0.0, 0.0)) -> None:
        """Restart from currents ``i_dq`` (A) with duty ``d_dq`` being applied now."""
        self._prior = [float(i_dq[0]), float(i_dq[1])]
        self._delta = [0.0, 0.0]  # disturbance estimate (A per sample)
        self._d_applied = [float(d_dq[0]), float(d_dq[1])]
        self.saturated = False

    def _model(self, omega_r: float):
        """Φ, Γ, e and the decoupling matrices at ω_r, as nested lists (cached per speed)."""
        if omega_r != self._omega_cached:
            Phi, Gamma, e = coupled_zoh_model(self.machine, omega_r, self.design.params.T_s)
            D_u, D_x, v_0 = decoupling_matrices(self.design, omega_r)
            self._cache = tuple(x.tolist() for x in (Phi, Gamma, e, D_u, D_x, v_0))
            self._omega_cached = omega_r
        return self._cache

    def step(self, i_dq_measured, v_dc: float, omega_r: float, i_dq_ref) -> tuple[float, float]:
        """Duty (d_d, d_q) for the measured currents (A), bus voltage (V), speed (rad/s)."""
        Phi, Gamma, e, D_u, D_x, v_0 = self._model(omega_r)
        half_vdc = 0.5 * max(float(v_dc), 1.0)  # guard a dead bus: no division by ~0
        y = (float(i_dq_measured[0]), float(i_dq_measured[1]))
        ref = (float(i_dq_ref[0]), float(i_dq_ref[1]))
        a, b, hold = self._a, self._b, self._hold

        # Observer update at k: filtered currents and disturbance estimate.
        innovation = (y[0] - self._prior[0], y[1] - self._prior[1])
        x_f = [self._prior[j] + self._l_i[j] * innovation[j] for j in range(2)]
        delta = [self._delta[j] + self._l_delta[j] * innovation[j] for j in range(2)]

        def predict(x, d):
            w0 = d[0] * half_vdc + e[0]
            w1 = d[1] * half_vdc + e[1]
            return [
                Phi[0][0] * x[0]
                + Phi[0][1] * x[1]
                + Gamma[0][0] * w0
                + Gamma[0][1] * w1
                + delta[0],
                Phi[1][0] * x[0]
                + Phi[1][1] * x[1]
                + Gamma[1][0] * w0
                + Gamma[1][1] * w1
                + delta[1],
            ]

        if self.delay:
            # p: currents when the new duty takes effect. u_prev: the (effective) virtual
            # input the applied voltage amounts to in the per-axis model, from x_f to p.
            p = predict(x_f, self._d_applied)
            u_prev = [(p[j] - a[j] * x_f[j]) / b[j] for j in range(2)]
            u_eff = [
                self._k_i[j] * x_f[j] + self._k_u[j] * u_prev[j] + self._T[j] * ref[j]
                for j in range(2)
            ]
        else:
            p = x_f
            u_eff = [self._k_i[j] * x_f[j] + self._T[j] * ref[j] for j in range(2)]
        # The disturbance adds b·u_δ = δ to the next current: command u_eff - δ/b.
        u_cmd = [u_eff[j] - delta[j] / b[j] for j in range(2)]
        u_hold = [hold[j] * p[j] - delta[j] / b[j] for j in range(2)]

        # Voltage = holding part (keeps p, includes the decoupling) + dynamic part.
        du = (u_cmd[0] - u_hold[0], u_cmd[1] - u_hold[1])
        h0 = D_u[0][0] * u_hold[0] + D_u[0][1] * u_hold[1] + D_x[0][0] * p[0]
        h0 += D_x[0][1] * p[1] + v_0[0]
        h1 = D_u[1][0] * u_hold[0] + D_u[1][1] * u_hold[1] + D_x[1][0] * p[0]
        h1 += D_x[1][1] * p[1] + v_0[1]
        g0 = D_u[0][0] * du[0] + D_u[0][1] * du[1]
        g1 = D_u[1][0] * du[0] + D_u[1][1] * du[1]
        v_limit = self._d_max * half_vdc
        alpha = _step_fraction_within_circle(h0, h1, g0, g1, v_limit)
        self.saturated = alpha < 1.0
        if alpha > 0.0:
            v_d = h0 + alpha * g0
            v_q = h1 + alpha * g1
        else:
            # Even holding needs the whole circle (the reference, or where an infeasible
            # one led, is beyond the voltage limit): apply the whole command shortened
            # radially, the nearest voltage to it. The outer loop must keep references
            # inside the voltage ellipse; here the currents cannot be held.
            v_d = h0 + g0
            v_q = h1 + g1
            magnitude = math.hypot(v_d, v_q)
            self.saturated = magnitude > v_limit
            if self.saturated:
                v_d *= v_limit / magnitude
                v_q *= v_limit / magnitude
        d_d = v_d / half_vdc
        d_q = v_q / half_vdc

        # Anti-windup: observer and delay state are driven by the duty actually applied.
        self._delta = delta
        self._d_applied = [d_d, d_q]
        self._prior = p if self.delay else predict(x_f, self._d_applied)
        return d_d, d_q


def _step_fraction_within_circle(h0: float, h1: float, g0: float, g1: float, radius: float):
    """Largest α in [0, 1] with |h + α g| ≤ radius (0 if h itself is on or outside it)."""
    hh = h0 * h0 + h1 * h1
    r2 = radius * radius
    if hh >= r2:
        return 0.0
    end0, end1 = h0 + g0, h1 + g1
    if end0 * end0 + end1 * end1 <= r2:
        return 1.0
    gg = g0 * g0 + g1 * g1
    hg = h0 * g0 + h1 * g1
    return (-hg + math.sqrt(hg * hg + gg * (r2 - hh))) / gg


def steady_state_duty(machine: MachineParams, i_dq, omega_r: float, v_dc: float):
    """Duty (d_d, d_q) that holds i_dq (A) at ω_r (rad/s) on a bus at v_dc (V)."""
    v_d, v_q = steady_state_voltage(i_dq[0], i_dq[1], omega_r, machine)
    return 2.0 * v_d / v_dc, 2.0 * v_q / v_dc


# --- reference-step test on the averaged plant --------------------------------------


@dataclass(frozen=True)
class StepResponse:
    """A single-axis reference step on the averaged plant at fixed v_dc.

    Sample 0 is the instant the reference changes (the controller sees it at once).

    Parameters
    ----------
    axis : str
        Axis whose reference steps (``"d"`` or ``"q"``).
    i_start, i_end : tuple of float
        References before and after the step (A).
    speed_rpm : float
        Mechanical speed (rpm).
    i_d, i_q : numpy.ndarray
        Currents at the sampling instants from the step on (A).
    d_d, d_q : numpy.ndarray
        Duties applied during each interval from the step on.
    settling_samples : int
        First sample from which the stepped current stays within 2 % of the step of its
        final reference.
    overshoot_pct : float
        Largest excursion beyond the final reference in the direction of the step (% of
        the step; 0 if none).
    cross_coupling_pct : float
        Largest deviation of the other current from its (constant) reference (% of step).
    steady_state_error : float
        Final reference minus current of the stepped axis at the last sample (A).
    other_steady_state_error : float
        The same for the other axis (A).
    peak_duty : float
        Largest |d_dq| applied.
    """

    axis: str
    i_start: tuple[float, float]
    i_end: tuple[float, float]
    speed_rpm: float
    i_d: np.ndarray
    i_q: np.ndarray
    d_d: np.ndarray
    d_q: np.ndarray
    settling_samples: int
    overshoot_pct: float
    cross_coupling_pct: float
    steady_state_error: float
    other_steady_state_error: float
    peak_duty: float


def settling_samples(response: np.ndarray, final: float, step: float, band: float = 0.02) -> int:
    """First index from which |response - final| ≤ band·|step| holds to the end."""
    outside = np.nonzero(np.abs(response - final) > band * abs(step))[0]
    return 0 if outside.size == 0 else int(outside[-1] + 1)


def simulate_current_loop(
    controller: CurrentController,
    speed_rpm: float,
    references,
    i_start,
    *,
    v_dc: float = 540.0,
    plant_machine: MachineParams | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Run the controller on the averaged plant at fixed v_dc, one row of references per sample.

    The plant (``plant_machine``, default the controller's model) starts at the steady
    state of ``i_start`` (A) and the controller is reset there. v_dc (V) is held by a
    very large bus capacitance and reset every sample. The duty returned at sample k is
    applied during [k + delay, k + delay + 1], as the simulator does. Returns the
    currents at the sampling instants (N, 2) (A) and the duties applied during each
    interval (N, 2).
    """
    references = np.asarray(references, dtype=float)
    machine = controller.machine
    plant_machine = plant_machine or machine
    omega_r = machine.omega_r(speed_rpm)
    T_s = controller.design.params.T_s
    plant = AveragedPlant(plant_machine, BusParams(C=1e6))
    d0 = steady_state_duty(plant_machine, i_start, omega_r, v_dc)
    x = np.array([v_dc, float(i_start[0]), float(i_start[1])])
    controller.reset(i_dq=(x[1], x[2]), d_dq=d0)
    pending = d0  # duty applied during the current interval when delay = 1

    def no_load(_v: float) -> float:
        return 0.0

    currents = np.zeros((len(references), 2))
    duties = np.zeros((len(references), 2))
    for k, ref in enumerate(references):
        x[0] = v_dc
        d_new = controller.step((x[1], x[2]), v_dc, omega_r, ref)
        applied = pending if controller.delay else d_new
        pending = d_new
        currents[k] = x[1:]
        duties[k] = applied
        x = plant.advance(x, applied, 0.0, omega_r, no_load, T_s)
    return currents, duties


def reference_step_test(
    controller: CurrentController,
    speed_rpm: float,
    i_start,
    i_end,
    *,
    v_dc: float = 540.0,
    plant_machine: MachineParams | None = None,
    samples_before: int = 200,
    samples_after: int = 200,
) -> StepResponse:
    """Step one current reference on the averaged plant at fixed v_dc and measure it.

    ``samples_before`` samples at ``i_start`` first, so that any steady-state error of
    a mismatched plant is already there; then ``samples_after`` samples at ``i_end``.
    See ``simulate_current_loop`` for the set-up.
    """
    i_start = (float(i_start[0]), float(i_start[1]))
    i_end = (float(i_end[0]), float(i_end[1]))
    steps = (i_end[0] - i_start[0], i_end[1] - i_start[1])
    if (steps[0] != 0.0) == (steps[1] != 0.0):
        raise ValueError("exactly one of the two references must step")
    axis_index = 0 if steps[0] != 0.0 else 1
    other = 1 - axis_index
    references = [i_start] * samples_before + [i_end] * samples_after
    currents, duties = simulate_current_loop(
        controller, speed_rpm, references, i_start, v_dc=v_dc, plant_machine=plant_machine
    )
    currents = currents[samples_before:]
    duties = duties[samples_before:]
    stepped = currents[:, axis_index]
    final = i_end[axis_index]
    step = steps[axis_index]
    beyond = (stepped - final) * math.copysign(1.0, step)
    return StepResponse(
        axis="dq"[axis_index],
        i_start=i_start,
        i_end=i_end,
        speed_rpm=float(speed_rpm),
        i_d=currents[:, 0].copy(),
        i_q=currents[:, 1].copy(),
        d_d=duties[:, 0].copy(),
        d_q=duties[:, 1].copy(),
        settling_samples=settling_samples(stepped, final, step),
        overshoot_pct=float(max(0.0, np.max(beyond)) / abs(step) * 100.0),
        cross_coupling_pct=float(
            np.max(np.abs(currents[:, other] - i_end[other])) / abs(step) * 100.0
        ),
        steady_state_error=float(final - stepped[-1]),
        other_steady_state_error=float(i_end[other] - currents[-1, other]),
        peak_duty=float(np.max(np.hypot(duties[:, 0], duties[:, 1]))),
    )


def steady_state_error(
    controller: CurrentController,
    speed_rpm: float,
    i_ref,
    plant_machine: MachineParams,
    *,
    v_dc: float = 540.0,
    samples: int = 400,
) -> tuple[float, float]:
    """Reference minus current (A, A) after holding ``i_ref`` for ``samples`` samples.

    The plant starts at its own steady state of ``i_ref``; the controller (its model)
    then drives it to wherever its model mismatch leaves it.
    """
    currents, _ = simulate_current_loop(
        controller, speed_rpm, [i_ref] * samples, i_ref, v_dc=v_dc, plant_machine=plant_machine
    )
    return float(i_ref[0] - currents[-1, 0]), float(i_ref[1] - currents[-1, 1])


PAPER_STEP_POINTS = ((-62.0, -135.3), (-93.5, -174.9))
"""Case 1 optimal currents at 43.5 kW and 62.25 kW, 7000 rpm (A)."""


def step_test_points(
    machine: MachineParams,
    speed_rpm: float,
    v_dc: float = 540.0,
    shifted_margin: float = 0.8,
    points=PAPER_STEP_POINTS,
):
    """Two operating points (A, B) for the reference-step tests at ``speed_rpm``.

    The paper's case-1 currents where they, and the two single-axis corners between
    them, can be held with |v| ≤ v_dc/2 inside the current circle. Otherwise (at 11400
    rpm and 540 V they need |v| ≈ 340–385 V > 270 V) the same steps B - A, shifted to the
    nearest place (more negative i_d, smaller |i_q|: flux weakening) where every corner
    needs at most ``shifted_margin`` · v_dc/2, leaving headroom for the transient.
    """
    (a_d, a_q), (b_d, b_q) = points
    omega_r = machine.omega_r(speed_rpm)

    def feasible(sd: float, sq: float, limit: float) -> bool:
        corners = ((a_d, a_q), (b_d, b_q), (b_d, a_q), (a_d, b_q))
        for i_d, i_q in corners:
            i_d, i_q = i_d + sd, i_q + sq
            v_d, v_q = steady_state_voltage(i_d, i_q, omega_r, machine)
            if math.hypot(v_d, v_q) > limit or math.hypot(i_d, i_q) > machine.i_peak:
                return False
        return True

    if feasible(0.0, 0.0, v_dc / 2):
        return (a_d, a_q), (b_d, b_q)
    shifts = [
        (float(sd), float(sq))
        for sd in np.arange(0.0, -machine.i_peak, -2.5)
        for sq in np.arange(0.0, -max(a_q, b_q), 2.5)
    ]
    for sd, sq in sorted(shifts, key=lambda s: math.hypot(*s)):
        if feasible(sd, sq, shifted_margin * v_dc / 2):
            return (a_d + sd, a_q + sq), (b_d + sd, b_q + sq)
    raise ParameterError(
        f"no operating points for the step test within the voltage limit at {speed_rpm} rpm"
    )


@dataclass(frozen=True)
class StepTestSummary:
    """Worst case over the four single-axis steps between two operating points.

    Parameters
    ----------
    speed_rpm : float
        Mechanical speed (rpm).
    point_a, point_b : tuple of float
        Operating points (A).
    settling_samples_d, settling_samples_q : int
        Worst 2 % settling (samples) of d steps and of q steps.
    overshoot_pct_d, overshoot_pct_q : float
        Worst overshoot (% of step).
    cross_coupling_pct_d, cross_coupling_pct_q : float
        Worst deviation of the q (resp. d) current during d (resp. q) steps (% of step).
    responses : tuple of StepResponse
        The four responses.
    """

    speed_rpm: float
    point_a: tuple[float, float]
    point_b: tuple[float, float]
    settling_samples_d: int
    settling_samples_q: int
    overshoot_pct_d: float
    overshoot_pct_q: float
    cross_coupling_pct_d: float
    cross_coupling_pct_q: float
    responses: tuple[StepResponse, ...]


def step_test_suite(
    controller: CurrentController,
    speed_rpm: float,
    v_dc: float = 540.0,
    plant_machine: MachineParams | None = None,
    points=None,
) -> StepTestSummary:
    """d steps (i_q at A's value) and q steps (i_d at A's value), A → B and B → A."""
    a, b = points or step_test_points(controller.machine, speed_rpm, v_dc)
    cases = [
        ((a[0], a[1]), (b[0], a[1])),
        ((b[0], a[1]), (a[0], a[1])),
        ((a[0], a[1]), (a[0], b[1])),
        ((a[0], b[1]), (a[0], a[1])),
    ]
    responses = tuple(
        reference_step_test(controller, speed_rpm, s, e, v_dc=v_dc, plant_machine=plant_machine)
        for s, e in cases
    )
    by_axis = {ax: [r for r in responses if r.axis == ax] for ax in "dq"}
    return StepTestSummary(
        speed_rpm=float(speed_rpm),
        point_a=tuple(a),
        point_b=tuple(b),
        settling_samples_d=max(r.settling_samples for r in by_axis["d"]),
        settling_samples_q=max(r.settling_samples for r in by_axis["q"]),
        overshoot_pct_d=max(r.overshoot_pct for r in by_axis["d"]),
        overshoot_pct_q=max(r.overshoot_pct for r in by_axis["q"]),
        cross_coupling_pct_d=max(r.cross_coupling_pct for r in by_axis["d"]),
        cross_coupling_pct_q=max(r.cross_coupling_pct for r in by_axis["q"]),
        responses=responses,
    )


def _complex_list(values) -> list[list[float]]:
    return [[float(np.real(z)), float(np.imag(z))] for z in values]


def tuning_report(
    machine: MachineParams,
    speed_rpm: float,
    params: CurrentLoopParams | None = None,
    v_dc: float = 540.0,
) -> dict:
    """Design the loop and step-test it at ``speed_rpm``; a JSON-ready summary (SI units).

    Gains are physical: K_d, K_q = [k_i (V/A), k_u (V/V)] with delay 1; poles are
    [real, imag] pairs. The step test is ``step_test_suite`` at fixed v_dc.
    """
    design = design_current_loop(machine, params)
    summary = step_test_suite(CurrentController(design), speed_rpm, v_dc=v_dc)
    return {
        "speed_rpm": float(speed_rpm),
        "v_dc_V": float(v_dc),
        "T_s_s": design.params.T_s,
        "delay_samples": design.params.delay,
        "decoupling": design.params.decoupling,
        "integral_action": design.params.integral_action,
        "pole_region": {"center": design.params.pole_center, "radius": design.params.pole_radius},
        "K_d": design.d.K[0].tolist(),
        "K_q": design.q.K[0].tolist(),
        "T_d": design.d.T,
        "T_q": design.q.T,
        "poles_d": _complex_list(design.d.closed_loop_poles),
        "poles_q": _complex_list(design.q.closed_loop_poles),
        "spectral_radius": design.spectral_radius,
        "observer_gain_d": design.d.observer_gain,
        "observer_gain_q": design.q.observer_gain,
        "regulator_residual": max(design.d.regulator.residual, design.q.regulator.residual),
        "step_point_a_A": list(summary.point_a),
        "step_point_b_A": list(summary.point_b),
        "settling_samples_d": summary.settling_samples_d,
        "settling_samples_q": summary.settling_samples_q,
        "overshoot_pct_d": summary.overshoot_pct_d,
        "overshoot_pct_q": summary.overshoot_pct_q,
        "cross_coupling_pct_d": summary.cross_coupling_pct_d,
        "cross_coupling_pct_q": summary.cross_coupling_pct_q,
        "peak_duty": max(r.peak_duty for r in summary.responses),
    }
