"""A saturated machine: the algebraic saturation model, with the stator flux as the state.

The machine's magnetics are the currents as functions of the flux linkages (the
algebraic model of Hinkkanen et al., "A general magnetic-saturation model for
synchronous reluctance machines", IEEE Trans. Ind. Appl. 54(3), 2018, the model
motulator's saturated synchronous machine is written for), with the magnets as a
constant current source i_f on the d axis (as motulator's PM-SyRM examples model them):

    i_d = (a_d0 + a_dd |ψ_d|^S + a_dq/(V+2) |ψ_d|^U |ψ_q|^(V+2)) ψ_d − i_f
    i_q = (a_q0 + a_qq |ψ_q|^T + a_dq/(U+2) |ψ_d|^(U+2) |ψ_q|^V) ψ_q

They are the gradient of one magnetic energy function of the flux,
W(ψ) = a_d0 ψ_d²/2 + a_dd |ψ_d|^(S+2)/(S+2) + a_q0 ψ_q²/2 + a_qq |ψ_q|^(T+2)/(T+2)
+ a_dq |ψ_d|^(U+2) |ψ_q|^(V+2)/((U+2)(V+2)) − i_f ψ_d, so the model is physically
consistent by construction: ∂i_d/∂ψ_q = ∂i_q/∂ψ_d, hence ∂ψ_d/∂i_q = ∂ψ_q/∂i_d.
i_f is the current that gives the no-load flux ψ_d(0, 0) = psi_f.

The shipped parameters (``SaturationParams()``) are fitted to what is published of the
BMW i3 machine, Table I of the paper (L_d = 0.090 mH, L_q = 0.255 mH, λ_m = 0.0385 V·s),
as incremental inductances at the paper's four operating points, and to two assumed
saturation levels at I_peak (``fit_table_i``, docs/saturation.md): no flux-map numbers
of this machine were at hand.

The machine equations in the rotor frame (motor convention), flux as the state:
dψ_d/dt = v_d − r_s i_d + ω ψ_q, dψ_q/dt = v_q − r_s i_q − ω ψ_d.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from pmsg_nmpc.params import BusParams, MachineParams, ParameterError
from pmsg_nmpc.plant.bus import averaged_bridge_current, bus_voltage_derivative
from pmsg_nmpc.plant.diode_bridge import DEFAULT_MAX_STEP, DiodeBridge
from pmsg_nmpc.plant.flux_map import FluxMap, MapMagnetics
from pmsg_nmpc.plant.rk4 import rk4
from pmsg_nmpc.plant.switching import SwitchingPlant, device_drop_dq

# The paper's operating points (A): the static optima of case 1 (7000 rpm, 43.5 and
# 62.25 kW) and case 2 (8000 rpm, 34 and 81 kW), `pmsg-nmpc optimal`.
OPERATING_POINTS = ((-62.0, -135.31), (-93.59, -174.92), (-37.57, -100.88), (-125.24, -181.58))
# Table I (H, H, V·s) and I_peak (A).
TABLE_I = (0.090e-3, 0.255e-3, 0.0385)
I_PEAK = 400.0
# The assumed saturation at I_peak on the q axis (no published numbers): the incremental
# L_q at (0, -I_peak) is this share of Table I's, and the magnet flux ψ_d there this
# share of λ_m (cross-saturation).
ASSUMED_LQ_AT_PEAK = 0.70
ASSUMED_PSI_D_AT_PEAK = 0.90


@dataclass(frozen=True)
class SaturationParams:
    """The algebraic saturation model's parameters (``[plant.saturation]``).

    Parameters
    ----------
    psi_f : float
        No-load d-axis flux linkage (V·s): ψ_d at zero current.
    a_d0, a_q0 : float
        Inverse inductances at zero flux (1/H).
    a_dd, a_qq, a_dq : float
        Self- and cross-saturation coefficients (A/(V·s)^(S+1), A/(V·s)^(T+1),
        A/(V·s)^(U+V+3)).
    S, T, U, V : float
        Their exponents (-), S, T ≥ 0 and U, V ≥ 0.
    """

    psi_f: float = 0.0385
    a_d0: float = 10403.41
    a_dd: float = 6.90269e7
    S: float = 4.0
    a_q0: float = 3526.144
    a_qq: float = 69489.47
    T: float = 2.0
    a_dq: float = 8.41003e6
    U: float = 1.0
    V: float = 0.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ParameterError(f"{f.name} = {value!r}: must be a finite number")
        for name in ("psi_f", "a_d0", "a_q0"):
            if getattr(self, name) <= 0.0:
                raise ParameterError(f"{name} = {getattr(self, name)!r}: must be positive")
        for name in ("a_dd", "a_qq", "a_dq", "S", "T", "U", "V"):
            if getattr(self, name) < 0.0:
                raise ParameterError(f"{name} = {getattr(self, name)!r}: must be ≥ 0")

    @property
    def i_f(self) -> float:
        """The magnets' equivalent d-axis current (A): i_d(ψ_f, 0) = 0."""
        return (self.a_d0 + self.a_dd * self.psi_f**self.S) * self.psi_f


def currents(psi_d: float, psi_q: float, p: SaturationParams) -> tuple[float, float]:
    """(i_d, i_q) (A) at the flux linkages (ψ_d, ψ_q) (V·s)."""
    ad, aq = abs(psi_d), abs(psi_q)
    g_d = p.a_d0 + p.a_dd * ad**p.S + p.a_dq / (p.V + 2.0) * ad**p.U * aq ** (p.V + 2.0)
    g_q = p.a_q0 + p.a_qq * aq**p.T + p.a_dq / (p.U + 2.0) * ad ** (p.U + 2.0) * aq**p.V
    return g_d * psi_d - p.i_f, g_q * psi_q


def current_jacobian(psi_d: float, psi_q: float, p: SaturationParams) -> np.ndarray:
    """∂(i_d, i_q)/∂(ψ_d, ψ_q) (1/H), the inverse incremental inductance matrix; it is
    symmetric (the Hessian of the energy function)."""
    ad, aq = abs(psi_d), abs(psi_q)
    dd = p.a_d0 + (p.S + 1.0) * p.a_dd * ad**p.S
    dd += (p.U + 1.0) * p.a_dq / (p.V + 2.0) * ad**p.U * aq ** (p.V + 2.0)
    qq = p.a_q0 + (p.T + 1.0) * p.a_qq * aq**p.T
    qq += (p.V + 1.0) * p.a_dq / (p.U + 2.0) * ad ** (p.U + 2.0) * aq**p.V
    dq = p.a_dq * ad**p.U * psi_d * aq**p.V * psi_q
    return np.array([[dd, dq], [dq, qq]])


def fluxes(
    i_d: float, i_q: float, p: SaturationParams, guess: tuple[float, float] | None = None
) -> tuple[float, float]:
    """(ψ_d, ψ_q) (V·s) that carry the currents (i_d, i_q) (A): Newton's method on
    ``currents`` from ``guess`` (default the unsaturated flux), to 1e-9 A."""
    if guess is None:
        guess = (p.psi_f + i_d / p.a_d0, i_q / p.a_q0)
    x = np.array(guess, dtype=float)
    for _ in range(60):
        r = np.subtract(currents(x[0], x[1], p), (i_d, i_q))
        if abs(r[0]) <= 1e-9 and abs(r[1]) <= 1e-9:
            return float(x[0]), float(x[1])
        step = np.linalg.solve(current_jacobian(x[0], x[1], p), r)
        x = x - step
    raise ParameterError(
        f"the saturation model finds no flux for i = ({i_d:g}, {i_q:g}) A (Newton did not "
        "converge): the currents are beyond the model's range"
    )


def incremental_inductances(i_d: float, i_q: float, p: SaturationParams) -> np.ndarray:
    """∂(ψ_d, ψ_q)/∂(i_d, i_q) (H) at the currents (i_d, i_q) (A): [[L_dd, L_dq], [L_qd,
    L_qq]], symmetric as the model is."""
    psi = fluxes(i_d, i_q, p)
    return np.linalg.inv(current_jacobian(psi[0], psi[1], p))


# The saturated plants' magnetics: the algebraic model's parameters or a flux map
# (``plant.flux_map``, docs/saturation.md).
Magnetics = SaturationParams | FluxMap


def magnetics_functions(
    saturation: Magnetics,
) -> tuple[Callable[[float, float], tuple[float, float]], Callable[..., tuple[float, float]]]:
    """(currents of the flux (ψ_d, ψ_q) -> (i_d, i_q), fluxes of the currents (i_d, i_q,
    guess=...) -> (ψ_d, ψ_q)) of a plant's magnetics: the algebraic model's functions, or
    a flux map's (with the warm start of one plant's ``MapMagnetics``)."""
    if isinstance(saturation, FluxMap):
        m = MapMagnetics(saturation)
        return m.currents, m.fluxes
    return functools.partial(currents, p=saturation), functools.partial(fluxes, p=saturation)


def saturated_derivative(
    s, d_dq, omega_r: float, i_load: float, machine: MachineParams, bus: BusParams,
    p: SaturationParams,
) -> np.ndarray:  # fmt: skip
    """d/dt of (v_dc, ψ_d, ψ_q) (V/s, V, V) of the averaged bridge and the saturated
    machine (its r_s from ``machine``)."""
    return _derivative(s, d_dq, omega_r, i_load, machine, bus, functools.partial(currents, p=p))


def _derivative(
    s, d_dq, omega_r: float, i_load: float, machine: MachineParams, bus: BusParams,
    currents_of: Callable[[float, float], tuple[float, float]],
) -> np.ndarray:  # fmt: skip
    v_dc, psi_d, psi_q = s
    d_d, d_q = d_dq
    i_d, i_q = currents_of(psi_d, psi_q)
    dpsi_d = 0.5 * d_d * v_dc - machine.r_s * i_d + omega_r * psi_q
    dpsi_q = 0.5 * d_q * v_dc - machine.r_s * i_q - omega_r * psi_d
    dv = bus_voltage_derivative(v_dc, averaged_bridge_current(d_d, d_q, i_d, i_q), i_load, bus)
    return np.array([dv, dpsi_d, dpsi_q])


class SaturatedAveragedPlant:
    """The averaged plant with the saturated machine: the flux linkages are the state.

    Its face is every plant's (``advance`` on x = (v_dc, i_d, i_q)): it keeps the flux
    of the state it returned, so a step from that state starts from that flux; from any
    other state the flux is solved from the currents. RK4, 2 substeps per interval, in
    Python (no compiled kernel). ``machine`` gives r_s (and to the simulator, which uses
    it for its pre-roll, the linear model); the magnetics are ``saturation``'s (the
    algebraic model's parameters or a ``FluxMap``). With the gates off the diode bridge
    runs on the linear ``machine`` (not saturated).
    """

    substeps = 2

    def __init__(self, machine: MachineParams, bus: BusParams, saturation: Magnetics):
        self.machine = machine
        self.bus = bus
        self.saturation = saturation
        self._currents, self._fluxes = magnetics_functions(saturation)
        self._last: tuple[tuple[float, float], tuple[float, float]] | None = None

    def flux_of(self, i_d: float, i_q: float) -> tuple[float, float]:
        """The flux linkages (V·s) of the currents (A): the kept ones if they are the
        last returned state's."""
        last = self._last
        if last is not None and last[0] == (i_d, i_q):
            return last[1]
        return self._fluxes(i_d, i_q, guess=None if last is None else last[1])

    def advance(
        self,
        x: np.ndarray,
        d_dq: tuple[float, float],
        theta: float,
        omega_r: float,
        load_current: Callable[[float], float],
        dt: float,
        gates_on: bool = True,
    ) -> np.ndarray:
        """State (v_dc, i_d, i_q) after dt (s) with the duties d_dq held."""
        if not gates_on:
            self._last = None
            bridge = DiodeBridge(self.machine, self.bus, DEFAULT_MAX_STEP)
            return np.array(bridge.advance(x, theta, omega_r, load_current, dt))
        v_dc, i_d, i_q = float(x[0]), float(x[1]), float(x[2])
        psi = self.flux_of(i_d, i_q)
        currents_of, machine, bus = self._currents, self.machine, self.bus

        def f(s: np.ndarray) -> np.ndarray:
            return _derivative(s, d_dq, omega_r, load_current(s[0]), machine, bus, currents_of)

        s = rk4(f, np.array([v_dc, psi[0], psi[1]]), dt, self.substeps)
        i_end = currents_of(float(s[1]), float(s[2]))
        self._last = (i_end, (float(s[1]), float(s[2])))
        return np.array([float(s[0]), i_end[0], i_end[1]])


class SaturatedSwitchingPlant(SwitchingPlant):
    """The switching plant (two-level bridge, sine PWM, dead time) with the saturated
    machine: between switching instants the flux linkages are integrated (RK4, steps
    ≤ ``max_step``) instead of the currents. In Python only (the compiled period is the
    linear machine's): a run takes about 5 times the averaged saturated plant's. The
    flux is kept from one interval to the next as in ``SaturatedAveragedPlant``; with the
    gates off the diode bridge runs on the linear ``machine``."""

    def __init__(
        self,
        machine: MachineParams,
        bus: BusParams,
        saturation: Magnetics,
        f_sw: float = 40e3,
        dead_time: float = 0.0,
        *,
        max_step: float | None = None,
        device_drop: float = 0.0,
        device_resistance: float = 0.0,
    ) -> None:
        super().__init__(
            machine,
            bus,
            f_sw,
            dead_time,
            max_step=max_step,
            device_drop=device_drop,
            device_resistance=device_resistance,
        )
        self.saturation = saturation
        self._currents, self._fluxes = magnetics_functions(saturation)
        self._advance_c = None  # the compiled kernel integrates the linear machine
        self._last: tuple[tuple[float, float], tuple[float, float]] | None = None

    def _advance_gates_off(self, x, theta, omega_r, load_current, T, rec):  # type: ignore[no-untyped-def]
        self._last = None
        return super()._advance_gates_off(x, theta, omega_r, load_current, T, rec)

    def _integrate(
        self,
        v: float,
        i_d: float,
        i_q: float,
        theta0: float,
        omega: float,
        t0: float,
        t1: float,
        S_alpha: float,
        S_beta: float,
        load_current: Callable[[float], float],
    ) -> tuple[float, float, float]:
        """RK4 of (v_dc, ψ_d, ψ_q) over [t0, t1] with the switch vector held; returns
        (v_dc, i_d, i_q) at t1."""
        currents_of, r_s, inv_C, inv_R = self._currents, self._r_s, self._inv_C, self._inv_R
        v_0 = self.device_drop  # the devices' drop (plant.switching); r_on is in r_s
        last = self._last
        if last is not None and last[0] == (i_d, i_q):
            psi_d, psi_q = last[1]
        else:
            psi_d, psi_q = self._fluxes(i_d, i_q, guess=None if last is None else last[1])
        span = t1 - t0
        n = max(1, math.ceil(span / self.max_step - 1e-9))
        h = span / n

        def f(t: float, vv: float, pd: float, pq: float) -> tuple[float, float, float]:
            angle = theta0 + omega * t
            c, s = math.cos(angle), math.sin(angle)
            S_d = S_alpha * c + S_beta * s
            S_q = S_beta * c - S_alpha * s
            cd, cq = currents_of(pd, pq)
            dv = (-0.75 * (S_d * cd + S_q * cq) - vv * inv_R - load_current(vv)) * inv_C
            if v_0 != 0.0:
                e_d, e_q = device_drop_dq(v_0, cd, cq, c, s)
                return (
                    dv,
                    0.5 * vv * S_d - r_s * cd + omega * pq - e_d,
                    0.5 * vv * S_q - r_s * cq - omega * pd - e_q,
                )
            return (
                dv,
                0.5 * vv * S_d - r_s * cd + omega * pq,
                0.5 * vv * S_q - r_s * cq - omega * pd,
            )

        t = t0
        for _ in range(n):
            k1 = f(t, v, psi_d, psi_q)
            k2 = f(
                t + 0.5 * h, v + 0.5 * h * k1[0], psi_d + 0.5 * h * k1[1], psi_q + 0.5 * h * k1[2]
            )
            k3 = f(
                t + 0.5 * h, v + 0.5 * h * k2[0], psi_d + 0.5 * h * k2[1], psi_q + 0.5 * h * k2[2]
            )
            k4 = f(t + h, v + h * k3[0], psi_d + h * k3[1], psi_q + h * k3[2])
            v += h / 6.0 * (k1[0] + 2.0 * (k2[0] + k3[0]) + k4[0])
            psi_d += h / 6.0 * (k1[1] + 2.0 * (k2[1] + k3[1]) + k4[1])
            psi_q += h / 6.0 * (k1[2] + 2.0 * (k2[2] + k3[2]) + k4[2])
            t += h
        i_end = currents_of(psi_d, psi_q)
        self._last = (i_end, (psi_d, psi_q))
        return v, i_end[0], i_end[1]


def fit_table_i() -> SaturationParams:
    """The parameters fitted to Table I (least squares, scipy): incremental L_d and L_q at
    the four ``OPERATING_POINTS`` against Table I's, with ψ_d(0, 0) = λ_m and the two
    assumed saturation levels at (0, −I_peak); exponents S, T, U, V = 4, 2, 1, 0. The
    shipped defaults are its result rounded to 5-6 digits."""
    from scipy.optimize import least_squares

    L_d, L_q, lam = TABLE_I
    psi_q_peak = L_q * I_PEAK

    def params(z) -> SaturationParams:
        return SaturationParams(
            psi_f=lam,
            a_d0=z[0] / L_d,
            a_dd=z[1] / L_d / lam**4,
            a_q0=z[2] / L_q,
            a_qq=z[3] / L_q / psi_q_peak**2,
            a_dq=z[4] / L_d / (lam * psi_q_peak**2),
        )

    def residuals(z) -> list[float]:
        p = params(z)
        r = []
        for op in OPERATING_POINTS:
            L = incremental_inductances(op[0], op[1], p)
            r += [(L[0, 0] - L_d) / L_d, (L[1, 1] - L_q) / L_q]
        r.append((incremental_inductances(0.0, -I_PEAK, p)[1, 1] - ASSUMED_LQ_AT_PEAK * L_q) / L_q)
        r.append((fluxes(0.0, -I_PEAK, p)[0] - ASSUMED_PSI_D_AT_PEAK * lam) / lam)
        return r

    z0 = [1.0, 0.2, 1.0, 0.3, 0.1]
    solution = least_squares(residuals, z0, bounds=([0.1, 0, 0.1, 0, 0], [10, 10, 10, 10, 10]))
    return params(solution.x)


def max_deliverable_power_saturated(
    saturation: Magnetics, r_s: float, i_peak: float, omega_r: float, v_dc: float
) -> tuple[float, float, float]:
    """(largest power (W) deliverable to the DC node, i_d, i_q (A) at it) of the saturated
    machine, its own static optimum's limits with its flux map: the current circle
    |i| ≤ I_peak and the voltage circle ω_r |ψ(i)| ≤ v_dc/2 (r_s neglected in the voltage,
    as in ``control.optimal``'s ellipse), the copper loss taken from the power,
    P = -1.5 ω_r (ψ_d i_q - ψ_q i_d) - 1.5 r_s |i|².

    The maximum is on a limit: along the current circle (the flux of each current by
    vectorised Newton on the model's explicit i(ψ)) within the voltage circle, or along
    the voltage circle (a circle in the flux plane: the currents explicit) within the
    current circle, or where they cross; each is searched on 2001 points and refined by
    zooms of ±2 cells on the best feasible one. (Inside both limits the power has a
    maximum only where the copper loss outweighs it, near standstill: a grid of the flux
    plane gives that one, unrefined.) In the linear limit it is
    ``control.optimal.max_deliverable_power`` (``tests/test_saturated_capability.py``).
    With a flux map the flux of a current is read off the map and the currents of a flux
    found by its vectorised Newton."""
    # The model's functions are written for floats; numpy arrays pass through them
    # elementwise (abs, powers, products), which is how they are used here.
    currents_of: Any = currents
    jacobian_of: Any = current_jacobian
    p: Any = saturation
    w = float(omega_r)
    if not (w > 0.0 and v_dc > 0.0 and i_peak > 0.0):
        raise ParameterError("omega_r, v_dc and i_peak must be positive")
    psi_max = 0.5 * v_dc / w

    def flux(i_d: np.ndarray, i_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        psi_d, psi_q = p.psi_f + i_d / p.a_d0, i_q / p.a_q0  # the unsaturated flux
        for _ in range(60):
            c_d, c_q = currents_of(psi_d, psi_q, p)
            r_d, r_q = c_d - i_d, c_q - i_q
            if max(np.abs(r_d).max(), np.abs(r_q).max()) <= 1e-9:
                break
            jac = jacobian_of(psi_d, psi_q, p)
            det = jac[0][0] * jac[1][1] - jac[0][1] * jac[1][0]
            psi_d = psi_d - (jac[1][1] * r_d - jac[0][1] * r_q) / det
            psi_q = psi_q - (jac[0][0] * r_q - jac[1][0] * r_d) / det
        return psi_d, psi_q

    if isinstance(p, FluxMap):  # explicit ψ(i), Newton for i(ψ)
        flux = p.flux_array

        def map_currents(psi_d: np.ndarray, psi_q: np.ndarray, _: Any) -> Any:
            return p.currents_array(psi_d, psi_q)

        currents_of = map_currents

    def on_current_circle(beta: np.ndarray):
        i_d, i_q = i_peak * np.cos(beta), i_peak * np.sin(beta)
        psi_d, psi_q = flux(i_d, i_q)
        return psi_d, psi_q, i_d, i_q, psi_d**2 + psi_q**2 <= psi_max**2

    def on_voltage_circle(phi: np.ndarray):
        psi_d, psi_q = psi_max * np.cos(phi), psi_max * np.sin(phi)
        i_d, i_q = currents_of(psi_d, psi_q, p)
        return psi_d, psi_q, i_d, i_q, i_d**2 + i_q**2 <= i_peak**2

    def best(curve, x: np.ndarray) -> tuple[float, float, float, float]:
        psi_d, psi_q, i_d, i_q, ok = curve(x)
        value = -1.5 * w * (psi_d * i_q - psi_q * i_d) - 1.5 * r_s * (i_d**2 + i_q**2)
        value = np.where(ok, value, -np.inf)
        j = int(np.argmax(value))
        return float(value[j]), float(i_d[j]), float(i_q[j]), float(x[j])

    found = []
    for curve in (on_current_circle, on_voltage_circle):
        step = 2.0 * np.pi / 2000
        top = best(curve, np.linspace(-np.pi, np.pi, 2001))
        for _ in range(12):  # each window ±2 cells of the last, in 41 points
            if not np.isfinite(top[0]):
                break
            top = best(curve, top[3] + step * np.linspace(-2.0, 2.0, 41))
            step *= 0.1
        found.append(top[:3])
    radius = np.linspace(0.0, psi_max, 201)[:, None]
    angle = np.linspace(-np.pi, np.pi, 721)[None, :]
    psi_d, psi_q = radius * np.cos(angle), radius * np.sin(angle)
    i_d, i_q = currents_of(psi_d, psi_q, p)
    value = -1.5 * w * (psi_d * i_q - psi_q * i_d) - 1.5 * r_s * (i_d**2 + i_q**2)
    value = np.where(i_d**2 + i_q**2 <= i_peak**2, value, -np.inf)
    j = np.unravel_index(np.argmax(value), value.shape)
    found.append((float(value[j]), float(i_d[j]), float(i_q[j])))
    top3 = max(found)
    if not np.isfinite(top3[0]):
        return 0.0, 0.0, 0.0
    return top3
