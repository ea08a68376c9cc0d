"""The two-level bridge with every gate off: a three-phase diode rectifier.

Shared by both plant models (``gates_on=False``); there is no PWM to average, so the
averaged and the switching plant integrate the same physics with the same code.

Conduction rule (i_x in motor convention, positive into the machine terminal):

* upper diode of phase x: conducts while current flows *out of* the machine terminal into
  the DC+ rail, i_x < 0; the terminal is then at +v_dc/2 against the DC midpoint;
* lower diode: conducts while current flows from the DC- rail *into* the machine, i_x > 0;
  the terminal is then at -v_dc/2;
* both blocked: i_x = 0 and the terminal voltage is whatever the machine sets, which must
  lie between the rails (v_q,n ≤ v_x,n ≤ v_p,n against the floating neutral, with p the
  phase on DC+ and q the phase on DC-).

A conduction mode is a tuple S = (S_a, S_b, S_c), S_x = +1 (upper diode), -1 (lower diode)
or 0 (blocked). With an isolated neutral (Σ i_x = 0) there are three kinds:

* none conducting: all currents zero; current starts when the largest line-to-line
  back-EMF, e_x - e_y with e_x = -ω_r λ_m sin θ_x, exceeds v_dc;
* two conducting, p on DC+ and q on DC-: i_p = -j, i_q = +j with j ≥ 0 the current into
  the DC+ rail; the line-to-line voltage equation with the angle-dependent inductances
  (the amplitude-invariant dq model is the abc machine with L(θ)) gives

      (L_d w_d² + L_q w_q²) dj/dt = -(2/3) v_dc - (4/3) r_s j
                                    - 2 ω_r (L_d - L_q) w_d w_q j - ω_r λ_m w_q,

  with (w_d, w_q) = K(θ)(u_q - u_p) the dq image of the current direction (it turns at
  -ω_r in the rotor frame). The mode ends when j reaches 0 or when the floating phase's
  terminal voltage, from the full dq voltage equation, reaches a rail;
* three conducting (commutation overlap, or any state with three non-zero currents, e.g.
  right after a gate trip): every terminal clamped at S_x v_dc/2, the machine sees
  v_dq = (v_dc/2) K(θ) S exactly as under PWM; a phase leaves when its current reaches 0.

The capacitor node receives i_bridge = -Σ_{S_x=+1} i_x (the current out of the machine
into DC+, equal to the current from DC- into the machine), so C dv_dc/dt = i_bridge -
v_dc/R - i_L; the bridge is lossless and v_dc i_bridge equals the machine's terminal power
out, -(3/2)(v_d i_d + v_q i_q).

Integration: classical RK4 on the reduced state of the mode (v_dc; v_dc and j; v_dc, i_d,
i_q) with a fixed grid of steps h ≤ ``max_step``, the angle advancing inside every stage.
After each step the mode's event functions are checked (a conducting diode's current
margin -S_x i_x, the floating phase's distances to both rails, and with no current the
margin v_dc - max line-to-line EMF, also evaluated at the envelope peaks θ = kπ/3 inside
the step so a brief conduction near a peak is not missed). A sign change is located by
regula falsi (Illinois) on the RK4 solution from the step start to a bracket of
``EVENT_TIME_TOL`` (10 fs); the mode changes there and integration resumes to the next
grid point. A current that reaches zero is set exactly to zero (error ≈ |di/dt| · 10 fs, a
few nA). The bracket is that narrow so that the result depends continuously on the start
state: with 1 ps, two runs whose states differed by 1e-12 could part by a few µA at one
event (the zeroing error moves with the bracket), which a comparison of two controllers
on the same plant through a trip then sees. Not detected: a floating phase touching a rail
and leaving it again within one step (a grazing contact; conduction of that length
carries a negligible charge).

Neglected: diode forward drop and on-resistance, reverse recovery, junction and stray
capacitances (a blocked terminal follows the machine instantly), and a negative bus
voltage (v_dc ≥ 0 is assumed; below zero both diodes of a leg would conduct).
"""

from __future__ import annotations

import math
from collections.abc import Callable

from pmsg_nmpc.params import BusParams, MachineParams

Mode = tuple[int, int, int]
"""Conduction state (S_a, S_b, S_c): +1 upper diode, -1 lower diode, 0 blocked."""

Observer = Callable[[float, Mode, float, float, float], None]
"""Called as observer(t, mode, v_dc, i_d, i_q) at the points of the integration."""

DEFAULT_MAX_STEP = 6.25e-6
"""Largest RK4 step (s) of the gates-off integration (a quarter of 25 µs)."""

EVENT_TIME_TOL = 1e-14
"""Width (s) of the bracket to which a conduction event is located (it costs a few more
Illinois iterations per event than 1e-12 did)."""

_CURRENT_ZERO_REL = 1e-9  # |i_x| ≤ this × max|i| counts as zero when a call starts
_MAX_EVENTS = 200  # per call; far above the physical count (≈ 1 per 25 µs)
_MAX_SETTLE = 8
_SQRT3 = math.sqrt(3.0)
_INV_SQRT3 = 1.0 / _SQRT3
_PI_3 = math.pi / 3.0
# θ_x = θ + shift_x; cos θ_x = c·_CS[x] - s·_SS[x], sin θ_x = s·_CS[x] + c·_SS[x].
_CS = (1.0, -0.5, -0.5)
_SS = (0.0, -_SQRT3 / 2.0, _SQRT3 / 2.0)
_NONE: Mode = (0, 0, 0)


def _clarke(S: Mode) -> tuple[float, float]:
    """Stationary-frame image (α, β) of the abc pattern S (amplitude invariant)."""
    a, b, c = S
    return (2.0 * a - b - c) / 3.0, (b - c) * _INV_SQRT3


class DiodeBridge:
    """Gates-off bridge + machine + DC bus, advanced over an interval.

    Parameters
    ----------
    machine : MachineParams
        The machine.
    bus : BusParams
        The DC bus.
    max_step : float
        Largest RK4 step (s); the interval is cut into equal steps no longer than this.
    """

    def __init__(
        self, machine: MachineParams, bus: BusParams, max_step: float = DEFAULT_MAX_STEP
    ) -> None:
        self.machine = machine
        self.bus = bus
        self.max_step = float(max_step)

    def advance(
        self,
        x,
        theta: float,
        omega_r: float,
        load_current: Callable[[float], float],
        dt: float,
        observer: Observer | None = None,
    ) -> tuple[float, float, float]:
        """State (v_dc, i_d, i_q) after dt (s) with all six switches off.

        The conduction mode is read from the state: a phase whose current is zero (to
        1e-9 of the largest) is blocked, the others conduct through the diode their
        current's sign selects. ``observer``, if given, sees the state at t = 0 and
        after every step and conduction event strictly inside (0, dt).
        """
        m = self.machine
        L_d = m.L_d
        L_q = m.L_q
        r_s = m.r_s
        inv_C = 1.0 / self.bus.C
        inv_R = 1.0 / self.bus.R
        w = float(omega_r)
        th0 = float(theta)
        wLd = w * L_d
        wLq = w * L_q
        wlam = w * m.lambda_m
        sal2 = 2.0 * w * (L_d - L_q)
        cos = math.cos
        sin = math.sin
        iL = load_current

        # ---------------------------------------------------------- per-mode pieces
        def pair_of(S: Mode) -> tuple[int, int, int]:
            p = S.index(1)
            q = S.index(-1)
            return p, q, 3 - p - q

        def direction(S: Mode, c: float, s: float) -> tuple[float, float]:
            """(w_d, w_q) = K(θ)(u_q - u_p) for the pair of S."""
            p, q, _ = pair_of(S)
            wa = [0.0, 0.0, 0.0]
            wa[p] = -1.0
            wa[q] = 1.0
            al = (2.0 * wa[0] - wa[1] - wa[2]) / 3.0
            be = (wa[1] - wa[2]) * _INV_SQRT3
            return al * c + be * s, be * c - al * s

        def deriv(S: Mode, t: float, y: tuple[float, ...]) -> tuple[float, ...]:
            if len(y) == 1:
                v = y[0]
                return (-(v * inv_R + iL(v)) * inv_C,)
            ang = th0 + w * t
            c = cos(ang)
            s = sin(ang)
            if len(y) == 2:
                v, j = y
                wd, wq = direction(S, c, s)
                dj = (-(2.0 / 3.0) * v - (4.0 / 3.0) * r_s * j - sal2 * wd * wq * j - wlam * wq) / (
                    L_d * wd * wd + L_q * wq * wq
                )
                return ((j - v * inv_R - iL(v)) * inv_C, dj)
            v, i_d, i_q = y
            sa, sb = _clarke(S)
            Sd = sa * c + sb * s
            Sq = sb * c - sa * s
            return (
                (-0.75 * (Sd * i_d + Sq * i_q) - v * inv_R - iL(v)) * inv_C,
                (-r_s * i_d + wLq * i_q + 0.5 * v * Sd) / L_d,
                (-r_s * i_q - wLd * i_d - wlam + 0.5 * v * Sq) / L_q,
            )

        def rk4(S: Mode, t: float, y: tuple[float, ...], h: float) -> tuple[float, ...]:
            k1 = deriv(S, t, y)
            k2 = deriv(S, t + 0.5 * h, tuple(a + 0.5 * h * b for a, b in zip(y, k1, strict=True)))
            k3 = deriv(S, t + 0.5 * h, tuple(a + 0.5 * h * b for a, b in zip(y, k2, strict=True)))
            k4 = deriv(S, t + h, tuple(a + h * b for a, b in zip(y, k3, strict=True)))
            return tuple(
                a + h / 6.0 * (b1 + 2.0 * (b2 + b3) + b4)
                for a, b1, b2, b3, b4 in zip(y, k1, k2, k3, k4, strict=True)
            )

        def to_dq(S: Mode, t: float, y: tuple[float, ...]) -> tuple[float, float, float]:
            if len(y) == 1:
                return y[0], 0.0, 0.0
            if len(y) == 2:
                ang = th0 + w * t
                wd, wq = direction(S, cos(ang), sin(ang))
                return y[0], y[1] * wd, y[1] * wq
            return y[0], y[1], y[2]

        def phase_currents(t: float, i_d: float, i_q: float) -> list[float]:
            ang = th0 + w * t
            c = cos(ang)
            s = sin(ang)
            return [
                i_d * (c * _CS[k] - s * _SS[k]) - i_q * (s * _CS[k] + c * _SS[k]) for k in range(3)
            ]

        def emf_pair(t: float) -> tuple[float, int, int]:
            """Largest line-to-line back-EMF (V) and its phases (max, min)."""
            ang = th0 + w * t
            c = cos(ang)
            s = sin(ang)
            e = [-wlam * (s * _CS[k] + c * _SS[k]) for k in range(3)]
            hi = max(range(3), key=e.__getitem__)
            lo = min(range(3), key=e.__getitem__)
            return e[hi] - e[lo], hi, lo

        def pair_voltages(S: Mode, t: float, y: tuple[float, ...]) -> tuple[float, float]:
            """Floating phase's distances to the rails, (v_p - v_z, v_z - v_q) (V)."""
            ang = th0 + w * t
            c = cos(ang)
            s = sin(ang)
            p, q, z = pair_of(S)
            j = y[1]
            wd, wq = direction(S, c, s)
            dj = deriv(S, t, y)[1]
            i_d = j * wd
            i_q = j * wq
            v_d = r_s * i_d + L_d * (dj * wd + j * w * wq) - wLq * i_q
            v_q = r_s * i_q + L_q * (dj * wq - j * w * wd) + wLd * i_d + wlam

            def vn(k: int) -> float:
                return v_d * (c * _CS[k] - s * _SS[k]) - v_q * (s * _CS[k] + c * _SS[k])

            v_z = vn(z)
            return vn(p) - v_z, v_z - vn(q)

        def components(S: Mode, t: float, y: tuple[float, ...]) -> tuple[float, ...]:
            """Event functions of the mode, all ≥ 0 while it is consistent."""
            if len(y) == 1:
                return (y[0] - emf_pair(t)[0],)
            if len(y) == 2:
                return (y[1], *pair_voltages(S, t, y))
            i = phase_currents(t, y[1], y[2])
            return tuple(-S[k] * i[k] for k in range(3))

        def enter_pair(S: Mode, t: float, y: tuple[float, ...]) -> tuple[Mode, tuple[float, ...]]:
            """From three conducting with the zero-current phase of S blocked."""
            i = phase_currents(t, y[1], y[2])
            if S.count(1) == 1 and S.count(-1) == 1:
                p, q, _ = pair_of(S)
                return S, (y[0], 0.5 * (i[q] - i[p]))
            return _NONE, (y[0],)

        def transition(
            S: Mode, t: float, y: tuple[float, ...], comps: tuple[float, ...]
        ) -> tuple[Mode, tuple[float, ...]]:
            k = min(range(len(comps)), key=comps.__getitem__)
            if len(y) == 1:
                _, hi, lo = emf_pair(t)
                S_new = [0, 0, 0]
                S_new[hi] = 1
                S_new[lo] = -1
                return (S_new[0], S_new[1], S_new[2]), (y[0], 0.0)
            if len(y) == 2:
                if k == 0:
                    return _NONE, (y[0],)
                _, _, z = pair_of(S)
                S_new = list(S)
                S_new[z] = 1 if k == 1 else -1
                return (S_new[0], S_new[1], S_new[2]), to_dq(S, t, y)
            S_new = list(S)
            S_new[k] = 0
            return enter_pair((S_new[0], S_new[1], S_new[2]), t, y)

        def settle(S: Mode, t: float, y: tuple[float, ...]) -> tuple[Mode, tuple[float, ...]]:
            """Change the mode until it is consistent at t (a bounded number of times)."""
            for _ in range(_MAX_SETTLE):
                comps = components(S, t, y)
                if len(y) == 1:
                    if comps[0] < 0.0:
                        S, y = transition(S, t, y, comps)
                        continue
                    return S, y
                if len(y) == 2:
                    if y[1] <= 0.0 and deriv(S, t, y)[1] < 0.0:
                        return _NONE, (y[0],)
                    if min(comps[1:]) < 0.0:
                        S, y = transition(S, t, y, (math.inf, *comps[1:]))
                        continue
                    return S, y
                # Three conducting: a phase at zero current must be heading into conduction.
                i = phase_currents(t, y[1], y[2])
                tol = _CURRENT_ZERO_REL * max(abs(a) for a in i)
                _, di_d, di_q = deriv(S, t, y)
                ang = th0 + w * t
                c = cos(ang)
                s = sin(ang)
                rate_scale = 1e-9 * (abs(y[0]) + abs(wlam)) / min(L_d, L_q)
                blocked = None
                for k in range(3):
                    if abs(i[k]) <= tol:
                        ck = c * _CS[k] - s * _SS[k]
                        sk = s * _CS[k] + c * _SS[k]
                        di_k = di_d * ck - di_q * sk - w * (y[1] * sk + y[2] * ck)
                        if -S[k] * di_k < -rate_scale:
                            blocked = k
                            break
                if blocked is None:
                    return S, y
                S_new = list(S)
                S_new[blocked] = 0
                S, y = enter_pair((S_new[0], S_new[1], S_new[2]), t, y)
            return S, y

        def locate(
            S: Mode,
            t: float,
            y: tuple[float, ...],
            tb: float,
            yb: tuple[float, ...],
            gb: float,
        ) -> tuple[float, tuple[float, ...], tuple[float, ...]]:
            """Earliest sign change of min(components) in (t, tb]: Illinois on RK4 from t.

            Returns the right end of the final bracket (where the minimum is ≤ 0), its
            state and its event functions.
            """
            ga = min(components(S, t, y))
            ta = t
            comps_b = components(S, tb, yb)
            side = 0
            for _ in range(200):
                if tb - ta <= EVENT_TIME_TOL:
                    break
                if ga > 0.0:
                    tm = tb - gb * (tb - ta) / (gb - ga)
                    if not (ta < tm < tb):
                        tm = 0.5 * (ta + tb)
                else:
                    tm = 0.5 * (ta + tb)
                ym = rk4(S, t, y, tm - t)
                comps_m = components(S, tm, ym)
                gm = min(comps_m)
                if gm > 0.0:
                    ta, ga = tm, gm
                    if side == 1:
                        gb *= 0.5
                    side = 1
                else:
                    tb, yb, gb, comps_b = tm, ym, gm, comps_m
                    if gm == 0.0:
                        break
                    if side == -1 and ga > 0.0:
                        ga *= 0.5
                    side = -1
            return tb, yb, comps_b

        def envelope_peaks(t0: float, t1: float) -> list[float]:
            """Times in (t0, t1) where the line-to-line EMF envelope peaks (θ = kπ/3)."""
            if w == 0.0:
                return []
            a0 = (th0 + w * t0) / _PI_3
            a1 = (th0 + w * t1) / _PI_3
            lo, hi = (a0, a1) if a0 < a1 else (a1, a0)
            ks = range(math.floor(lo) + 1, math.ceil(hi))
            times = [(k * _PI_3 - th0) / w for k in ks]
            return sorted(tp for tp in times if t0 < tp < t1)

        # ------------------------------------------------------------ initial mode
        v0 = float(x[0])
        i_d0 = float(x[1])
        i_q0 = float(x[2])
        i0 = phase_currents(0.0, i_d0, i_q0)
        tol0 = _CURRENT_ZERO_REL * max(abs(a) for a in i0)
        S0 = tuple(0 if abs(a) <= tol0 else (1 if a < 0.0 else -1) for a in i0)
        S: Mode = (S0[0], S0[1], S0[2])
        y: tuple[float, ...]
        n_on = 3 - S.count(0)
        if n_on == 3:
            y = (v0, i_d0, i_q0)
        elif n_on == 2 and S.count(1) == 1:
            p, q, _ = pair_of(S)
            y = (v0, 0.5 * (i0[q] - i0[p]))
        else:
            S, y = _NONE, (v0,)
        S, y = settle(S, 0.0, y)
        if observer is not None:
            observer(0.0, S, *to_dq(S, 0.0, y))

        # ------------------------------------------------------------- integration
        n = max(1, math.ceil(dt / self.max_step - 1e-9))
        h = dt / n
        t = 0.0
        events = 0
        for step in range(1, n + 1):
            t_grid = dt if step == n else step * h
            while t < t_grid:
                y1 = rk4(S, t, y, t_grid - t)
                bracket = None
                if len(y) == 1:
                    for tp in envelope_peaks(t, t_grid):
                        yp = rk4(S, t, y, tp - t)
                        gp = min(components(S, tp, yp))
                        if gp < 0.0:
                            bracket = (tp, yp, gp)
                            break
                if bracket is None:
                    g1 = min(components(S, t_grid, y1))
                    if g1 < 0.0:
                        bracket = (t_grid, y1, g1)
                if bracket is None:
                    t, y = t_grid, y1
                    if observer is not None and t < dt:
                        observer(t, S, *to_dq(S, t, y))
                    break
                events += 1
                if events > _MAX_EVENTS:
                    raise RuntimeError(
                        f"diode bridge: more than {_MAX_EVENTS} conduction events in {dt!r} s"
                    )
                t, y, comps = locate(S, t, y, *bracket)
                S, y = transition(S, t, y, comps)
                S, y = settle(S, t, y)
                if observer is not None and t < dt:
                    observer(t, S, *to_dq(S, t, y))
        return to_dq(S, dt, y)
