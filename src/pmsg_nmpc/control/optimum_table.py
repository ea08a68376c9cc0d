"""The static optimum (eq. optstatic) in real time: tables built once per machine, Newton.

:func:`pmsg_nmpc.control.optimal.optimal_currents` finds the global optimum by a 1-D grid
search (milliseconds). A controller needs it every 0.5 ms, so this module uses the
problem's structure instead, which the tests check against that search:

- Voltage and power scale with the electrical speed ω: with the flux radius
  ψ = v_dc / (2ω), the ellipse is (L_d i_d + λ_m)² + (L_q i_q)² ≤ ψ², and the power
  delivered to the DC node is 1.5 ω (T(i) - c |i|²), with T(i) = -i_q (λ_m + (L_d - L_q)
  i_d) and c = r_s / ω. So the geometry depends on ψ alone and the copper loss on c.
- Inside the ellipse the minimum-current point for a power is on the MTPA curve (the
  copper loss is proportional to |i|², so it does not move the curve, only where on it):
  i_d(I) = -2 ΔL I² / (λ_m + √(λ_m² + 8 ΔL² I²)), ΔL = L_q - L_d, |i_q| = √(I² - i_d²).
- Where the MTPA point leaves the ellipse, the optimum is on the ellipse,
  L_d i_d + λ_m = ψ cos θ, L_q i_q = -ψ sin θ, between θ = 0 and the end of the
  flux-weakening arc: the maximum of T on the ellipse (cos θ in closed form) or, if the
  current circle cuts the arc before it, the crossing (a quadratic in cos θ). The power
  grows along that arc, so one bracketed root in θ gives the point; beyond the arc's end
  the power is not deliverable and the end point is the answer (the saturation).

The tables (built once per machine with numpy and kept per process,
:func:`optimum_table`) give Newton's starting points only: the MTPA current as a function
of T, and θ over (ψ, t), t = √(1 - σ) with σ the position of T between the start and the
end of the arc (θ is smooth in t where the power is maximal, where it is not in T). Each
call then takes a few safeguarded Newton steps on the exact equations, so the answer is
the optimum to ≈ 1e-9 A wherever the starting point is, and the tables cannot make it
wrong, only slower.

The arc table is solved by vectorised Newton (``_arc_table``, about six passes over its
257 × 65 entries) from a quadratic model of T about the arc's end: a build takes
≈ 4 ms instead of the ≈ 27 ms of sixty bisections per entry (``_arc_table_bisection``,
kept as the reference it is tested against). It matters to an adapting controller, which
rebuilds its table whenever the learnt machine moves (benchmarks/optimum_table_build.py,
docs/benchmarks.md).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from pmsg_nmpc.params import MachineParams

_N_TAU = 257  # MTPA guess table: current over T, uniform
_N_PSI = 257  # arc guess table: flux radii, uniform
_N_T = 65  # arc guess table: t = √(1 - σ), uniform over [0, 1]
# Newton stops when its step is below this (A; on the arc θ·I_peak): the convergence is
# quadratic, so the error left is of the order of the square of the last step.
_TOL_A = 1e-6
_MAX_NEWTON = 30


@dataclass(frozen=True)
class TableOptimum:
    """A real-time static optimum: currents (A), the power they deliver (W), whether the
    requested power was cut to the deliverable maximum, and whether the ellipse binds."""

    i_d: float
    i_q: float
    power: float
    limited: bool
    voltage_bound: bool


class OptimumTable:
    """The static optimum of one machine at any (power, v_dc, ω_r), in real time.

    Build it with :func:`optimum_table` (once per machine and process). ``solve`` is pure
    Python on floats (no numpy per call).
    """

    def __init__(self, machine: MachineParams) -> None:
        m = machine
        self.machine = m
        self._lam, self._ld, self._lq = m.lambda_m, m.L_d, m.L_q
        self._dl = m.L_q - m.L_d
        self._imax = m.i_peak
        # MTPA guess table: I over T (r_s = 0), uniform in T.
        current = np.linspace(0.0, m.i_peak, 4097)
        tau = _mtpa_torque(m, current)
        self._tau_top = float(tau[-1])
        self._dtau = self._tau_top / (_N_TAU - 1)
        self._i_of_tau = np.interp(np.linspace(0.0, self._tau_top, _N_TAU), tau, current).tolist()
        # Arc guess table over ψ (where the ellipse can bind) and t.
        self._psi_lo = max(m.lambda_m - m.L_d * m.i_peak, 1e-6 * m.lambda_m)
        self._psi_hi = _psi_mtpa_free(m)
        psi = np.linspace(self._psi_lo, self._psi_hi, _N_PSI)
        self._dpsi = (self._psi_hi - self._psi_lo) / (_N_PSI - 1)
        theta_a = _arc_start(m, psi)
        theta_end = _arc_end(m, psi)
        self._theta_a = theta_a.tolist()
        self._theta = _arc_table(m, psi, theta_a, theta_end).tolist()

    # --- exact pieces, on floats ---

    def mtpa_point(self, current: float) -> tuple[float, float]:
        """(i_d, i_q) (A) on the MTPA curve at |i| = current (A), generating (i_q ≤ 0)."""
        lam, dl = self._lam, self._dl
        root = math.sqrt(lam * lam + 8.0 * dl * dl * current * current)
        i_d = -2.0 * dl * current * current / (lam + root)
        return i_d, -math.sqrt(max(current * current - i_d * i_d, 0.0))

    def ellipse_point(self, psi: float, theta: float) -> tuple[float, float]:
        """(i_d, i_q) (A) on the voltage ellipse of flux radius ψ (V·s) at angle θ (rad)."""
        return (psi * math.cos(theta) - self._lam) / self._ld, -psi * math.sin(theta) / self._lq

    def arc_end(self, psi: float) -> float:
        """θ (rad) where the flux-weakening arc of the ellipse ψ ends: the maximum of T
        on the ellipse, or the current circle's crossing if that comes first."""
        ld, lq, lam, imax = self._ld, self._lq, self._lam, self._imax
        a = lam * lq / ld
        b = self._dl * psi / ld
        cos_m = -2.0 * b / (a + math.sqrt(a * a + 8.0 * b * b))
        i_d, i_q = self.ellipse_point(psi, math.acos(cos_m))
        if i_d * i_d + i_q * i_q <= imax * imax:
            return math.acos(cos_m)
        # |i|² = I² on the ellipse: a2 c² + a1 c + a0 = 0 in c = cos θ; the root on the
        # arc is the smaller one, written without cancellation.
        a2 = psi * psi * (1.0 / (ld * ld) - 1.0 / (lq * lq))
        a1 = -2.0 * psi * lam / (ld * ld)
        a0 = lam * lam / (ld * ld) + psi * psi / (lq * lq) - imax * imax
        disc = max(a1 * a1 - 4.0 * a2 * a0, 0.0)
        cos_c = 2.0 * a0 / (-a1 + math.sqrt(disc))
        return math.acos(min(max(cos_c, -1.0), 1.0))

    def solve(self, power: float, v_dc: float, omega_r: float, r_s: float) -> TableOptimum | None:
        """The minimum-current point delivering ``power`` (W) to the DC node at v_dc (V)
        and ω_r (rad/s) with stator resistance r_s (Ω); just the deliverable maximum if
        ``power`` is beyond it. None if nothing is deliverable (the back-emf is beyond
        the ellipse's reach). Requires power > 0, v_dc > 0, ω_r > 0."""
        lam, ld, lq, imax = self._lam, self._ld, self._lq, self._imax
        psi = 0.5 * v_dc / omega_r
        if psi <= self._psi_lo:
            return None
        c = r_s / omega_r
        target = power / (1.5 * omega_r)  # T - c |i|² to reach
        # MTPA: G(I) = T_mtpa(I) - c I² - target, increasing; Newton from the table.
        x = target / self._dtau
        j = int(x)
        if j >= _N_TAU - 1:
            current = imax
        else:
            f = x - j
            current = self._i_of_tau[j] + f * (self._i_of_tau[j + 1] - self._i_of_tau[j])
        current = min(max(current, 0.0), imax)
        limited = False
        for _ in range(_MAX_NEWTON):
            g, slope = self._mtpa_residual(current, c, target)
            if not slope > 0.0:  # the copper loss outgrows the power (near standstill)
                return _exact(self.machine, power, v_dc, omega_r, r_s)
            new = min(max(current - g / slope, 0.0), imax)
            if new == imax and current == imax:
                limited = g < 0.0  # even I_peak does not deliver it
                break
            if abs(new - current) < _TOL_A:
                current = new
                break
            current = new
        i_d, i_q = self.mtpa_point(current)
        inside = (ld * i_d + lam) ** 2 + (lq * i_q) ** 2 <= psi * psi
        if inside:
            if limited:
                delivered = 1.5 * omega_r * (self._mtpa_residual(current, c, 0.0)[0])
                if delivered <= 0.0:
                    return None
                return TableOptimum(i_d, i_q, delivered, True, False)
            return TableOptimum(i_d, i_q, power, False, False)
        # On the ellipse: F(θ) = T(θ) - c |i(θ)|² - target on [0, θ_end], F(0) < 0.
        theta_end = self.arc_end(psi)
        f_end = self._arc_residual(psi, theta_end, c, target)[0]
        if f_end < 0.0 and c > 0.0:
            # Short of the end: beyond the power's maximum (the copper loss can put it
            # just before the end), or between it and the end; only then is it needed.
            theta_end = self._arc_top(psi, c, theta_end)
            f_end = self._arc_residual(psi, theta_end, c, target)[0]
        if f_end <= 0.0:
            delivered = 1.5 * omega_r * (f_end + target)
            if delivered <= 0.0:
                return None
            i_d, i_q = self.ellipse_point(psi, theta_end)
            return TableOptimum(i_d, i_q, delivered, True, True)
        theta = self._arc_guess(psi, theta_end, target + c * current * current)
        lo, hi = 0.0, theta_end
        for _ in range(_MAX_NEWTON):
            f, slope = self._arc_residual(psi, theta, c, target)
            if f < 0.0:
                lo = theta
            else:
                hi = theta
            new = theta - f / slope if slope > 0.0 else 0.5 * (lo + hi)
            if not lo < new < hi:
                new = 0.5 * (lo + hi)  # Newton left the bracket: bisect
            if abs(new - theta) * imax < _TOL_A or hi - lo < 1e-15:
                theta = new
                break
            theta = new
        i_d, i_q = self.ellipse_point(psi, theta)
        return TableOptimum(i_d, i_q, power, False, True)

    def _mtpa_residual(self, current: float, c: float, target: float) -> tuple[float, float]:
        """G(I) = T_mtpa(I) - c I² - target along the MTPA curve, and dG/dI (the
        envelope theorem: dT_mtpa/dI is the radial derivative of T)."""
        lam, dl = self._lam, self._dl
        i_d, i_q = self.mtpa_point(current)
        g = -i_q * (lam - dl * i_d) - c * current * current - target
        if current <= 0.0:
            return g, lam
        return g, -i_q * (lam - 2.0 * dl * i_d) / current - 2.0 * c * current

    def _arc_residual(
        self, psi: float, theta: float, c: float, target: float
    ) -> tuple[float, float]:
        """F(θ) = T - c |i|² - target on the ellipse, and dF/dθ."""
        ld, lq, lam, dl = self._ld, self._lq, self._lam, self._dl
        cs, sn = math.cos(theta), math.sin(theta)
        i_d = (psi * cs - lam) / ld
        i_q = -psi * sn / lq
        torque = -i_q * (lam - dl * i_d)
        # dT/dθ with di_d/dθ = -ψ sin θ / L_d, di_q/dθ = -ψ cos θ / L_q
        di_d, di_q = -psi * sn / ld, -psi * cs / lq
        d_torque = -di_q * (lam - dl * i_d) + i_q * dl * di_d
        f = torque - c * (i_d * i_d + i_q * i_q) - target
        return f, d_torque - 2.0 * c * (i_d * di_d + i_q * di_q)

    def _arc_top(self, psi: float, c: float, theta_end: float) -> float:
        """Where the power 1.5 ω (T - c |i|²) is largest on the arc [0, θ_end]: θ_end
        unless the copper loss moves the maximum before it (dF/dθ < 0 there), then the
        root of dF/dθ (regula falsi, Illinois)."""
        hi = theta_end
        d_hi = self._arc_residual(psi, hi, c, 0.0)[1]
        if d_hi >= 0.0:
            return theta_end
        step = 1e-3 * theta_end
        lo = hi - step
        d_lo = self._arc_residual(psi, lo, c, 0.0)[1]
        while d_lo <= 0.0 and lo > 0.0:  # widen until dF/dθ > 0 (F' > 0 near θ = 0)
            hi, d_hi = lo, d_lo
            step *= 4.0
            lo = max(hi - step, 0.0)
            d_lo = self._arc_residual(psi, lo, c, 0.0)[1]
        side = 0
        mid = hi
        for _ in range(_MAX_NEWTON):
            mid = hi - d_hi * (hi - lo) / (d_hi - d_lo)
            d_mid = self._arc_residual(psi, mid, c, 0.0)[1]
            if d_mid > 0.0:
                lo, d_lo = mid, d_mid
                if side == -1:
                    d_hi *= 0.5
                side = -1
            else:
                hi, d_hi = mid, d_mid
                if side == 1:
                    d_lo *= 0.5
                side = 1
            if (hi - lo) * self._imax < _TOL_A:
                break
        return mid

    def _arc_guess(self, psi: float, theta_end: float, torque: float) -> float:
        """Starting θ from the table (bilinear in ψ and t)."""
        x = (psi - self._psi_lo) / self._dpsi
        j = min(int(x), _N_PSI - 2)
        fp = min(x - j, 1.0)
        theta_a = self._theta_a[j] + fp * (self._theta_a[j + 1] - self._theta_a[j])
        t_a = _ellipse_torque_f(self, psi, theta_a)
        t_end = _ellipse_torque_f(self, psi, theta_end)
        span = t_end - t_a
        sigma = (torque - t_a) / span if span > 0.0 else 1.0
        t = math.sqrt(min(max(1.0 - sigma, 0.0), 1.0)) * (_N_T - 1)
        k = min(int(t), _N_T - 2)
        ft = t - k
        row0, row1 = self._theta[j], self._theta[j + 1]
        g0 = row0[k] + ft * (row0[k + 1] - row0[k])
        g1 = row1[k] + ft * (row1[k + 1] - row1[k])
        return min(max(g0 + fp * (g1 - g0), 0.0), theta_end)


def _exact(
    machine: MachineParams, power: float, v_dc: float, omega_r: float, r_s: float
) -> TableOptimum | None:
    """The global search, where the table's method does not apply."""
    from dataclasses import replace

    from pmsg_nmpc.control.optimal import deliverable_optimum

    m = machine if r_s == machine.r_s else replace(machine, r_s=r_s)
    found = deliverable_optimum(m, m.speed_rpm(omega_r), power, v_dc, include_rs=True)
    if found is None:
        return None
    point, delivered = found
    return TableOptimum(
        point.i_d, point.i_q, delivered, delivered != power, point.binding == "voltage"
    )


def _ellipse_torque_f(table: OptimumTable, psi: float, theta: float) -> float:
    i_d, i_q = table.ellipse_point(psi, theta)
    return -i_q * (table._lam - table._dl * i_d)


def _mtpa_torque(m: MachineParams, current: np.ndarray) -> np.ndarray:
    """T (V·s·A) along the MTPA curve at |i| = current (A)."""
    dl = m.L_q - m.L_d
    i_d = -2.0 * dl * current**2 / (m.lambda_m + np.sqrt(m.lambda_m**2 + 8.0 * dl**2 * current**2))
    i_q = -np.sqrt(np.maximum(current**2 - i_d**2, 0.0))
    return -i_q * (m.lambda_m - dl * i_d)


def _mtpa_flux2(m: MachineParams, current: np.ndarray) -> np.ndarray:
    """(L_d i_d + λ_m)² + (L_q i_q)² (V²s²) along the MTPA curve."""
    dl = m.L_q - m.L_d
    i_d = -2.0 * dl * current**2 / (m.lambda_m + np.sqrt(m.lambda_m**2 + 8.0 * dl**2 * current**2))
    i_q2 = np.maximum(current**2 - i_d**2, 0.0)
    return (m.L_d * i_d + m.lambda_m) ** 2 + m.L_q**2 * i_q2


def _psi_mtpa_free(m: MachineParams) -> float:
    """Flux radius above which the whole MTPA curve (to I_peak) is inside the ellipse."""
    current = np.linspace(0.0, m.i_peak, 4097)
    return float(np.sqrt(_mtpa_flux2(m, current).max())) * (1.0 + 1e-9)


def _arc_start(m: MachineParams, psi: np.ndarray) -> np.ndarray:
    """θ (rad) where the MTPA curve leaves the ellipse ψ (0 if the back-emf λ_m ≥ ψ)."""
    lo = np.zeros_like(psi)
    hi = np.full_like(psi, m.i_peak)
    for _ in range(60):  # bisection on |i| along the MTPA curve
        mid = 0.5 * (lo + hi)
        inside = _mtpa_flux2(m, mid) <= psi**2
        lo = np.where(inside, mid, lo)
        hi = np.where(inside, hi, mid)
    current = 0.5 * (lo + hi)
    dl = m.L_q - m.L_d
    i_d = -2.0 * dl * current**2 / (m.lambda_m + np.sqrt(m.lambda_m**2 + 8.0 * dl**2 * current**2))
    i_q = -np.sqrt(np.maximum(current**2 - i_d**2, 0.0))
    theta = np.arctan2(-m.L_q * i_q, m.L_d * i_d + m.lambda_m)
    return np.where(psi > m.lambda_m, theta, 0.0)


def _ellipse_torque(m: MachineParams, psi, theta):
    i_d = (psi * np.cos(theta) - m.lambda_m) / m.L_d
    i_q = -psi * np.sin(theta) / m.L_q
    return -i_q * (m.lambda_m - (m.L_q - m.L_d) * i_d)


def _ellipse_torque_slope(m: MachineParams, psi, theta):
    """(T, dT/dθ) on the ellipse ψ at θ (the derivatives of ``_arc_residual``)."""
    dl = m.L_q - m.L_d
    cs, sn = np.cos(theta), np.sin(theta)
    i_d = (psi * cs - m.lambda_m) / m.L_d
    i_q = -psi * sn / m.L_q
    back = m.lambda_m - dl * i_d
    return -i_q * back, psi * cs / m.L_q * back - i_q * dl * psi * sn / m.L_d


def _arc_end(m: MachineParams, psi: np.ndarray) -> np.ndarray:
    """``OptimumTable.arc_end`` over an array of flux radii (the same expressions)."""
    ld, lq, lam = m.L_d, m.L_q, m.lambda_m
    a = lam * lq / ld
    b = (lq - ld) * psi / ld
    theta_m = np.arccos(-2.0 * b / (a + np.sqrt(a * a + 8.0 * b * b)))
    i_d = (psi * np.cos(theta_m) - lam) / ld
    i_q = -psi * np.sin(theta_m) / lq
    a2 = psi * psi * (1.0 / (ld * ld) - 1.0 / (lq * lq))
    a1 = -2.0 * psi * lam / (ld * ld)
    a0 = lam * lam / (ld * ld) + psi * psi / (lq * lq) - m.i_peak**2
    disc = np.maximum(a1 * a1 - 4.0 * a2 * a0, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        cos_c = 2.0 * a0 / (-a1 + np.sqrt(disc))
    theta_c = np.arccos(np.clip(np.nan_to_num(cos_c, nan=1.0), -1.0, 1.0))
    return np.where(i_d * i_d + i_q * i_q <= m.i_peak**2, theta_m, theta_c)


def _arc_targets(m: MachineParams, psi, theta_a, theta_end) -> np.ndarray:
    """The torques the arc table is solved for, over (ψ, t): T_a + σ (T_end - T_a),
    σ = 1 - t², t uniform over [0, 1]."""
    t = np.linspace(0.0, 1.0, _N_T)
    sigma = 1.0 - t**2
    t_a = _ellipse_torque(m, psi, theta_a)
    t_end = _ellipse_torque(m, psi, theta_end)
    return t_a[:, None] + sigma[None, :] * (t_end - t_a)[:, None]


def _arc_table_bisection(m: MachineParams, psi, theta_a, theta_end) -> np.ndarray:
    """θ over (ψ, t) by 60 bisections on [θ_a, θ_end] (T increases along the arc): the
    reference the Newton build (``_arc_table``) is tested and measured against."""
    target = _arc_targets(m, psi, theta_a, theta_end)
    lo = np.broadcast_to(theta_a[:, None], target.shape).copy()
    hi = np.broadcast_to(theta_end[:, None], target.shape).copy()
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = _ellipse_torque(m, psi[:, None], mid) < target
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    return 0.5 * (lo + hi)


# The Newton build of the arc table stops when no entry moved by more than this (rad):
# the convergence is quadratic, so what is left after such a step is rounding (where T
# is flattest, next to its maximum, a converged entry still jitters by ≈ 1e-14 rad).
_TABLE_STEP_RAD = 1e-12
_TABLE_NEWTON = 40


def _arc_table(m: MachineParams, psi, theta_a, theta_end) -> np.ndarray:
    """θ over (ψ, t), the roots of T(θ) = target on [θ_a, θ_end]: vectorised Newton with
    the bracket kept (a step that leaves it bisects), about six passes instead of the
    reference's sixty bisections (``_arc_table_bisection``).

    The start is the root of a quadratic model of T about the arc's end in u = θ_end - θ,
    T ≈ T_end - s u - q u², with s = dT/dθ at θ_end (0 at the torque's maximum, > 0 where
    the current circle ends the arc first) and q making it pass through (θ_a, T_a): it
    gives u ∝ t near the maximum, the behaviour the table's t coordinate is chosen for.
    """
    psi2 = psi[:, None]
    target = _arc_targets(m, psi, theta_a, theta_end)
    t_a, _ = _ellipse_torque_slope(m, psi, theta_a)
    t_end, s_end = _ellipse_torque_slope(m, psi, theta_end)
    u_a = theta_end - theta_a
    span = t_end - t_a
    slope = np.maximum(s_end, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        curve = np.maximum((span - slope * u_a) / (u_a * u_a), 0.0)
        rise = (t_end[:, None] - target).clip(min=0.0)  # s u + q u² to reach
        root = slope[:, None] + np.sqrt(slope[:, None] ** 2 + 4.0 * curve[:, None] * rise)
        u = np.where(root > 0.0, 2.0 * rise / root, 0.0)
    u = np.nan_to_num(u, nan=0.0).clip(0.0, u_a[:, None])
    theta = theta_end[:, None] - u
    # t = 0 and t = 1 are the arc's ends themselves (there F = 0 exactly, so they stay;
    # a Newton step towards a root at the bracket's end would only bisect to it)
    theta[:, 0], theta[:, -1] = theta_end, theta_a
    lo = np.broadcast_to(theta_a[:, None], target.shape).copy()
    hi = np.broadcast_to(theta_end[:, None], target.shape).copy()
    for _ in range(_TABLE_NEWTON):
        torque, d_torque = _ellipse_torque_slope(m, psi2, theta)
        f = torque - target
        low = f < 0.0
        lo = np.where(low, theta, lo)
        hi = np.where(low, hi, theta)
        with np.errstate(divide="ignore", invalid="ignore"):
            new = theta - f / d_torque
        new = np.where((new >= lo) & (new <= hi), new, 0.5 * (lo + hi))
        new = np.where(f == 0.0, theta, new)
        step = float(np.max(np.abs(new - theta)))
        theta = new
        if step <= _TABLE_STEP_RAD:
            break
    return theta


@functools.lru_cache(maxsize=32)
def optimum_table(machine: MachineParams) -> OptimumTable:
    """The machine's :class:`OptimumTable`, built once per machine and process."""
    return OptimumTable(machine)
