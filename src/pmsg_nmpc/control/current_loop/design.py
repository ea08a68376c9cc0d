"""Design of the inner current loop: per-axis models, SDP gains, regulator equations,
observer gains and the speed-dependent decoupling (runs once per machine).

Per axis, the decoupled and delayed ZOH model i(k+1) = a i(k) + b u(k-1) is placed by an
LMI disk pole placement (``sdp_tuning``, cvxpy), its reference gain comes from the
regulator (Francis) equations (``output_regulation``) and its observer gain from a
steady-state Kalman filter. With ``decoupling="discrete"`` the speed-dependent
decoupling matrices make the coupled dq model obey the per-axis models exactly at any
speed, so one design serves 0–n_max.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pmsg_nmpc.control.current_loop.output_regulation import (
    RegulatorSolution,
    solve_regulator_equations,
)
from pmsg_nmpc.control.current_loop.sdp_tuning import DiskPlacement, disk_pole_placement
from pmsg_nmpc.params import MachineParams, ParameterError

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
    dead_time_comp_s : float
        Dead time the current loop compensates (s), 0 (default): none. The law adds the
        average error voltage of a bridge with this dead time, (4/π)(t_d/T_s) v_dc along
        the predicted current (docs/current_loop.md); the carrier period is T_s.
    dead_time_comp_band_A : float
        Current magnitude (A) below which the compensation falls linearly to zero: near
        zero current the ripple makes the sign of the phase currents, and so the error,
        uncertain.
    device_drop_comp_V : float
        Conduction drop v_0 of the bridge's devices the law compensates (V), 0 (default):
        none. Each phase's duty gains v_0/(v_dc/2) along the same clamp of its current
        as the dead-time compensation (docs/current_loop.md).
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
    dead_time_comp_s: float = 0.0
    dead_time_comp_band_A: float = 10.0
    device_drop_comp_V: float = 0.0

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
        require(
            0.0 <= self.dead_time_comp_s < 0.25 * self.T_s,
            "dead_time_comp_s",
            "in [0, T_s/4) (s)",
        )
        require(self.dead_time_comp_band_A > 0, "dead_time_comp_band_A", "positive (A)")
        require(
            math.isfinite(self.device_drop_comp_V) and self.device_drop_comp_V >= 0.0,
            "device_drop_comp_V",
            "≥ 0 (V)",
        )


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
    from scipy.linalg import solve_discrete_are  # design time only (≈ 0.25 s to import)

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

    The design is kept on disk (``pmsg_nmpc.native.disk_cache``) under a hash of the machine,
    the parameters, the design's source and the versions of the libraries it uses: a
    design made once is read back (≈ 1 ms) without importing cvxpy.
    """
    from pmsg_nmpc.native.disk_cache import cached

    params = params or CurrentLoopParams()
    here = Path(__file__).parent
    return cached(
        "current_loop",
        (machine, params),
        lambda: _compute_design(machine, params),
        sources=[here / n for n in ("design.py", "sdp_tuning.py", "output_regulation.py")],
        libraries=("numpy", "scipy", "cvxpy", "clarabel", "scs"),
    )


def _compute_design(machine: MachineParams, params: CurrentLoopParams) -> CurrentLoopDesign:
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
    E = _expm(M)
    return E[:2, :2], E[:2, 2:], np.array([0.0, -omega_r * m.lambda_m])


def _expm(M: np.ndarray) -> np.ndarray:
    """Matrix exponential by scaling and squaring of a Taylor series, for the small
    matrices of one sample (‖M‖₁ ≲ 1 at 25 µs): after scaling to ‖M‖₁ ≤ 1/2, 20 terms
    leave a truncation error below 0.5²¹/21! ≈ 1e-26, under double rounding, so the
    result is scipy.linalg.expm's to rounding (tests/test_current_loop.py). Written out
    because importing scipy.linalg costs ≈ 0.25 s and a controller needs this at every
    new speed."""
    norm = float(np.max(np.sum(np.abs(M), axis=0)))
    squarings = max(0, math.ceil(math.log2(norm / 0.5))) if norm > 0.5 else 0
    A = M / 2.0**squarings
    term = np.eye(len(M))
    E = term.copy()
    for k in range(1, 21):
        term = term @ A / k
        E = E + term
    for _ in range(squarings):
        E = E @ E
    return E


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
