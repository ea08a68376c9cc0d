"""Switching plant: two-level three-phase bridge with sine PWM + machine (dq) + DC bus.

One call of :meth:`SwitchingPlant.advance` covers one carrier period T = 1/f_sw that starts
and ends at a peak of the symmetric triangular carrier (the sample instants). Inside it:

* the dq duty is turned into abc at the angle of the middle of the period,
  d_abc = K⁻¹(θ + ω_r T/2) (d_d, d_q, 0): the usual one-half-period delay compensation, since
  the volt-seconds of a centred symmetric pulse act, to first order in ω_r T, at mid-period;
* leg x is high (+v_dc/2 against the DC midpoint) while d_x > carrier, i.e. during
  [(1 - d_x) T/4, T - (1 - d_x) T/4]; |d_x| ≥ 1 holds the leg for the whole period;
* the switching instants are computed exactly from the duties (no time grid); between them
  the switch states s_x ∈ {0, 1} are constant, the stator voltage is a fixed space vector in
  the stationary frame, and the state (v_dc, i_d, i_q) is integrated with classical RK4 in the
  rotor frame with the angle advancing as θ + ω_r t (step ≤ T/4, see below);
* the bridge draws Σ s_x i_x = (3/4)(S_d i_d + S_q i_q) from the DC node (S_x = 2 s_x - 1,
  S_dq = K(θ) S_abc), i.e. it delivers i_bridge = -Σ s_x i_x into the capacitor, with i_x in
  motor convention; the machine sees v_dq = (v_dc/2) S_dq. Replacing S_dq by d_dq gives the
  averaged model exactly, and the instantaneous bridge power v_dc Σ s_x i_x equals the
  terminal power (3/2)(v_d i_d + v_q i_q): the bridge is lossless.

Integration error: within a switching interval the right-hand side is smooth and its
fastest rates are the rotation ω_r ≤ 7.2e3 rad/s (11400 rpm) and the L–C exchange
(≈ 3e3 rad/s with 1 mF); with steps h ≤ T/4 = 6.25 µs, λh ≤ 0.045 and RK4's local error is
≈ (λh)^5/120 ≈ 1.5e-9 relative. tests/test_switching.py checks this against halved steps and
against an adaptive reference (scipy, rtol 1e-10).

Optional dead time t_d: at a commanded edge the complementary switch turns on t_d later;
during the gap the phase current picks the diode, so a rising edge is delayed when the
phase current (motor convention) is positive and a falling edge when it is negative. The
current sign is taken at the commanded edge. A falling edge delayed past the end of the
period (t_on < t_d, a low pulse at the carrier peak shorter than 2 t_d) falls in the next
period, as in a real bridge: the plant keeps it (``carried``, its only state between
calls) and the leg starts that period high, unless a new command supersedes it (the
leg's rising edge comes first: the low pulse is lost whole). Current clamping at zero
during the gap (discontinuous conduction) is not modelled.

Sampling inside the period (``sample_delay`` t_s, default 0): the state at t_s after the
carrier peak is kept in ``sample`` (an event in the period's edge list that switches
nothing), for a board whose ADC is triggered there (with a dead time every pulse is
centred t_d/2 late, and so is the ripple's mean: a board that compensates the dead time
samples t_d/2 after the peak, docs/switching.md). With t_s = 0 ``sample`` is the state
passed in.

Optional device conduction drops (``device_drop``, ``device_resistance``): whichever of a
leg's transistor and diode conducts, its pole voltage is S_x v_dc/2 − v_0 tanh(i_x/I_k)
− r_on i_x (motor-convention i_x: a transistor conducting towards the machine, or a
diode from it, loses v_0 + r_on|i_x| either way; the same v_0 and r_on for both devices,
a simplification). The tanh with I_k = ``DEVICE_KNEE_A`` = 1 A stands in for the knee of a
real device's forward characteristic and keeps the right-hand side smooth for RK4
(a sign function would put a jump inside the steps at every zero crossing). In dq the
drop is −K(θ)(v_0 tanh(i_abc/I_k)) at each RK4 stage's own angle, and r_on adds to r_s.
The DC side is unchanged (the bridge still draws Σ s_x i_x), so the devices dissipate
the difference. The gates-off diode bridge (``plant.diode_bridge``) stays ideal.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

import pmsg_nmpc.native.kernels as kernels
from pmsg_nmpc.errors import WiringError
from pmsg_nmpc.frames import dq0_to_abc
from pmsg_nmpc.params import BusParams, MachineParams, ParameterError, is_number
from pmsg_nmpc.plant.diode_bridge import DiodeBridge, Mode

_SQRT3_2 = math.sqrt(3.0) / 2.0
_INV_SQRT3 = 1.0 / math.sqrt(3.0)
DEVICE_KNEE_A = 1.0  # A, the current over which a device's drop rises to 76 % of v_0 (tanh)
SAMPLE = 3  # the leg index of the sample event in a period's edge list (legs are 0, 1, 2)


def device_drop_dq(v_0: float, i_d: float, i_q: float, c: float, s: float) -> tuple[float, float]:
    """The devices' conduction drop in dq (V) at the electrical angle with cosine ``c``
    and sine ``s``: each phase loses v_0 tanh(i_x / DEVICE_KNEE_A), back to dq by the
    amplitude-invariant Park (the on-resistance is not here: it adds to r_s)."""
    c_b = -0.5 * c + _SQRT3_2 * s  # cos(θ - 2π/3)
    s_b = -0.5 * s - _SQRT3_2 * c  # sin(θ - 2π/3)
    c_c = -0.5 * c - _SQRT3_2 * s  # cos(θ + 2π/3)
    s_c = -0.5 * s + _SQRT3_2 * c  # sin(θ + 2π/3)
    e_a = v_0 * math.tanh((i_d * c - i_q * s) / DEVICE_KNEE_A)
    e_b = v_0 * math.tanh((i_d * c_b - i_q * s_b) / DEVICE_KNEE_A)
    e_c = v_0 * math.tanh((i_d * c_c - i_q * s_c) / DEVICE_KNEE_A)
    e_d = (2.0 / 3.0) * (e_a * c + e_b * c_b + e_c * c_c)
    e_q = -((2.0 / 3.0) * (e_a * s + e_b * s_b + e_c * s_c))
    return e_d, e_q


@dataclass(frozen=True)
class SwitchingWaveform:
    """Every switching interval of a recording window, one row per interval start.

    Row k holds the state at time ``t[k]`` and the switch states in force from ``t[k]``
    to ``t[k+1]``; the last row closes the record (state at the end of the window, switch
    states repeated from the previous row). Between rows the switch states are constant.

    Attributes
    ----------
    t : ndarray
        Time (s).
    theta : ndarray
        Electrical rotor angle (rad).
    v_dc : ndarray
        Bus voltage (V).
    i_a, i_b, i_c : ndarray
        Phase currents, motor convention (A).
    i_d, i_q : ndarray
        dq currents (A).
    s_a, s_b, s_c : ndarray of int
        Switch states: 1 when the leg is at +v_dc/2 (upper switch or diode conducting),
        0 when at -v_dc/2.
    """

    t: np.ndarray
    theta: np.ndarray
    v_dc: np.ndarray
    i_a: np.ndarray
    i_b: np.ndarray
    i_c: np.ndarray
    i_d: np.ndarray
    i_q: np.ndarray
    s_a: np.ndarray
    s_b: np.ndarray
    s_c: np.ndarray

    def columns(self) -> dict[str, np.ndarray]:
        """Columns for a CSV file, names with units."""
        return {
            "t_s": self.t,
            "i_a_A": self.i_a,
            "i_b_A": self.i_b,
            "i_c_A": self.i_c,
            "v_dc_V": self.v_dc,
            "s_a": self.s_a,
            "s_b": self.s_b,
            "s_c": self.s_c,
            "i_d_A": self.i_d,
            "i_q_A": self.i_q,
            "theta_rad": self.theta,
        }


@dataclass(frozen=True)
class PeriodRipple:
    """Peak-to-peak of the dq currents inside each carrier period of a recording window.

    The extremes are taken over the switching instants (the currents are nearly linear
    between them, so the true extremes lie there to within the curvature of the
    back-EMF, ≈ 0.1 A).

    Attributes
    ----------
    t : ndarray
        Start time of each carrier period (s).
    i_d_pp, i_q_pp : ndarray
        Peak-to-peak of i_d and i_q within the period (A).
    """

    t: np.ndarray
    i_d_pp: np.ndarray
    i_q_pp: np.ndarray


@dataclass(frozen=True)
class SwitchingRecord:
    """What :meth:`SwitchingPlant.stop_recording` returns: waveform and ripple data."""

    waveform: SwitchingWaveform
    ripple: PeriodRipple


class SwitchingPlant:
    """Two-level bridge with sine PWM (symmetric triangular carrier), machine and DC bus.

    Parameters
    ----------
    machine : MachineParams
        The machine.
    bus : BusParams
        The DC bus.
    f_sw : float
        Switching (carrier) frequency (Hz); one :meth:`advance` covers one period 1/f_sw.
    dead_time : float
        Dead time between complementary switches (s), 0 ≤ t_d < 1/(4 f_sw).
    max_step : float or None
        Largest RK4 step inside a switching interval (s); default a quarter period.
    device_drop : float
        Conduction drop v_0 of a transistor or a diode (V), ≥ 0 (module docstring).
    device_resistance : float
        On-resistance r_on of a transistor or a diode (Ω), ≥ 0.

    Attributes
    ----------
    carried : list of float
        Per leg, the time (s) into the next period at which a falling edge the dead time
        delayed past the last period's end falls, -1 for none: the plant's only state
        from one :meth:`advance` to the next (cleared with the gates off).
    sample : ndarray
        (v_dc, i_d, i_q) at ``sample_delay`` after the start of the last period
        :meth:`advance` integrated (its start with the gates off or t_s = 0).
    """

    def __init__(
        self,
        machine: MachineParams,
        bus: BusParams,
        f_sw: float = 40e3,
        dead_time: float = 0.0,
        *,
        max_step: float | None = None,
        device_drop: float = 0.0,
        device_resistance: float = 0.0,
    ) -> None:
        if not (is_number(f_sw) and f_sw > 0):
            raise ParameterError(f"f_sw = {f_sw!r}: must be a positive number (Hz)")
        period = 1.0 / f_sw
        if not (is_number(dead_time) and 0.0 <= dead_time < 0.25 * period):
            raise ParameterError(
                f"dead_time = {dead_time!r}: must be in [0, {0.25 * period:g}) s"
                " (a quarter carrier period)"
            )
        if max_step is None:
            max_step = 0.25 * period
        if not (is_number(max_step) and max_step > 0):
            raise ParameterError(f"max_step = {max_step!r}: must be a positive number (s)")
        for name, value, unit in (
            ("device_drop", device_drop, "V"),
            ("device_resistance", device_resistance, "Ω"),
        ):
            if not (is_number(value) and value >= 0.0):
                raise ParameterError(f"{name} = {value!r}: must be a number ≥ 0 ({unit})")
        self.machine = machine
        self.bus = bus
        self.f_sw = float(f_sw)
        self.period = period
        self.dead_time = float(dead_time)
        self.max_step = float(max_step)
        self.device_drop = float(device_drop)
        self.device_resistance = float(device_resistance)
        # Precomputed constants of the derivative (plain floats: the loop is pure Python).
        self._inv_L_d = 1.0 / machine.L_d
        self._inv_L_q = 1.0 / machine.L_q
        self._L_d = machine.L_d
        self._L_q = machine.L_q
        self._r_s = machine.r_s + self.device_resistance  # r_on is in series, every state
        self._lambda_m = machine.lambda_m
        self._inv_C = 1.0 / bus.C
        self._inv_R = 1.0 / bus.R
        self._recording: _Recorder | None = None
        # The compiled period (kernels.c, pmsg_switching_advance): its constants, the
        # state it updates and the switching events it reports.
        lib = kernels.library()
        self._advance_c = None if lib is None else lib.pmsg_switching_advance
        self._constants = np.array(
            [self._inv_L_d, self._inv_L_q, self._r_s, self._L_q, self._L_d, self._lambda_m,
             self._inv_C, self._inv_R, self.period, self.dead_time, self.max_step,
             self.device_drop, 0.0]
        )  # fmt: skip
        # Per leg, the time into the next period at which a falling edge the dead time
        # delayed past this period's end falls (s; -1: none); x[3:6] of the kernel.
        self.carried = [-1.0, -1.0, -1.0]
        self.sample = np.zeros(3)
        self._x = np.zeros(9)  # v_dc, i_d, i_q, carried (3), the sample (3)
        self._events = np.zeros((kernels.MAX_EVENTS, 8))
        self._addresses = tuple(
            kernels.double_pointer(a.ctypes.data) for a in (self._constants, self._x)
        )
        self._events_address = kernels.double_pointer(self._events.ctypes.data)

    @property
    def sample_delay(self) -> float:
        """t_s (s): the instant after each period's start at which ``sample`` is taken,
        0 ≤ t_s < T/4 (default 0: the carrier peak)."""
        return float(self._constants[12])

    @sample_delay.setter
    def sample_delay(self, t_s: float) -> None:
        if not (is_number(t_s) and 0.0 <= t_s < 0.25 * self.period):
            raise ParameterError(
                f"sample_delay = {t_s!r}: must be in [0, {0.25 * self.period:g}) s"
                " (a quarter carrier period)"
            )
        self._constants[12] = float(t_s)

    # ----------------------------------------------------------------- recording
    @property
    def recording(self) -> bool:
        """True between :meth:`start_recording` and :meth:`stop_recording`."""
        return self._recording is not None

    def start_recording(
        self, t_start: float, windows: Sequence[tuple[float, float]] | None = None
    ) -> None:
        """Keep every switching interval from now on; ``t_start`` (s) is the current time.

        The plant's clock then advances by one period per :meth:`advance`. With
        ``windows`` ((start, end) in s), only the carrier periods that overlap one of
        them are kept (whole periods: the record's rows in [start, end] are those of a
        full recording), so the memory is that of the windows, not of the run.
        """
        self._recording = _Recorder(float(t_start), windows)

    def stop_recording(self) -> SwitchingRecord:
        """End the recording window and return its waveform and per-period ripple."""
        if self._recording is None:
            raise WiringError("stop_recording: recording was not started")
        rec, self._recording = self._recording, None
        return rec.result()

    # ------------------------------------------------------------------- advance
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
        """State (v_dc, i_d, i_q) at the end of one carrier period.

        Parameters
        ----------
        x : array_like
            (v_dc, i_d, i_q) at the carrier peak that starts the period (V, A, A).
        d_dq : (float, float)
            dq modulation indices applied during the period.
        theta : float
            Electrical rotor angle at the start of the period (rad).
        omega_r : float
            Electrical speed (rad/s), constant over the period.
        load_current : callable
            i_L (A) as a function of v_dc (V).
        dt : float
            Must be one carrier period 1/f_sw (s).
        gates_on : bool
            False: all six switches off, the duties ignored; the bridge is a diode
            rectifier (``plant.diode_bridge``, steps ≤ ``max_step``). While recording,
            s_x = 1 marks a phase on DC+ through its upper diode and s_x = 0 one on DC-
            or blocked (then i_x = 0).
        """
        T = self.period
        if abs(dt - T) > 1e-9 * T:
            raise ParameterError(
                f"dt = {dt!r}: the switching plant advances one carrier period, 1/f_sw = {T!r} s"
            )
        rec = self._period_recorder()
        if not gates_on:
            self.carried = [-1.0, -1.0, -1.0]  # every switch off: no edge to finish
            self.sample = np.array(x[:3], dtype=float)
            return self._advance_gates_off(x, theta, omega_r, load_current, T, rec)
        compiled = self._advance_c
        load = kernels.kernel_load(load_current) if compiled is not None else None
        if compiled is not None and load is not None:
            return self._advance_compiled(
                compiled, x, d_dq, float(theta), float(omega_r), load, rec
            )
        v = float(x[0])
        i_d = float(x[1])
        i_q = float(x[2])
        self.sample = np.array([v, i_d, i_q])
        d_d = float(d_dq[0])
        d_q = float(d_dq[1])
        theta = float(theta)
        omega = float(omega_r)

        # d_abc = K⁻¹(θ_mid)(d_d, d_q, 0), written out on scalars (same as frames.dq0_to_abc).
        theta_mid = theta + 0.5 * omega * T
        c = math.cos(theta_mid)
        s = math.sin(theta_mid)
        c_b = -0.5 * c + _SQRT3_2 * s  # cos(θ - 2π/3)
        s_b = -0.5 * s - _SQRT3_2 * c  # sin(θ - 2π/3)
        c_c = -0.5 * c - _SQRT3_2 * s  # cos(θ + 2π/3)
        s_c = -0.5 * s + _SQRT3_2 * c  # sin(θ + 2π/3)
        duties = (d_d * c - d_q * s, d_d * c_b - d_q * s_b, d_d * c_c - d_q * s_c)

        # Leg states S_x = ±1 at the period start and the commanded edges (time, leg, S).
        legs = [-1, -1, -1]
        edges = []
        quarter = 0.25 * T
        for k in range(3):
            dk = duties[k]
            if dk >= 1.0:
                legs[k] = 1
            elif dk > -1.0:
                t_on = (1.0 - dk) * quarter
                edges.append((t_on, k, 1))
                edges.append((T - t_on, k, -1))
        t_sample = float(self._constants[12])
        if t_sample > 0.0:
            edges.append((t_sample, SAMPLE, 0))  # the sample: an event that switches nothing
        edges.sort()

        dead = self.dead_time
        delayed: list[tuple[float, int, int]] = []  # (time, leg, S) edges held by dead time
        carried = self.carried
        self.carried = [-1.0, -1.0, -1.0]
        for k in range(3):
            # The previous period's last falling edge, still held: the leg starts high and
            # falls then, unless it is commanded high from the start (d_x ≥ 1: that
            # command supersedes it).
            if carried[k] >= 0.0 and legs[k] < 0:
                legs[k] = 1
                delayed.append((carried[k], k, -1))
        delayed.sort()

        if rec is not None:
            rec.begin_period(theta, omega, v, i_d, i_q, legs)

        t = 0.0
        n_edges = len(edges)
        j = 0
        while True:
            # Next event: the earlier of the next commanded edge and the next delayed one.
            if j < n_edges:
                t_next, leg, target = edges[j]
                from_delayed = False
            else:
                t_next, leg, target = T, -1, 0
                from_delayed = False
            if delayed and delayed[0][0] < t_next:
                t_next, leg, target = delayed[0]
                from_delayed = True
            if t_next >= T:
                t_next = T
                leg = -1
            if t_next > t:
                S_a, S_b, S_c = legs
                S_alpha = (2.0 * S_a - S_b - S_c) / 3.0
                S_beta = (S_b - S_c) * _INV_SQRT3
                v, i_d, i_q = self._integrate(
                    v, i_d, i_q, theta, omega, t, t_next, S_alpha, S_beta, load_current
                )
                t = t_next
            if leg < 0:
                break
            if leg == SAMPLE:
                self.sample = np.array([v, i_d, i_q])
                j += 1
                continue
            if from_delayed:
                delayed.pop(0)
                legs[leg] = target
            else:
                j += 1
                if dead > 0.0:
                    # A newer command supersedes an edge still held by the dead time.
                    delayed = [e for e in delayed if e[1] != leg]
                    i_x = _phase_current(i_d, i_q, theta + omega * t, leg)
                    against_current = (target > 0 and i_x > 0.0) or (target < 0 and i_x < 0.0)
                    if against_current:
                        if t + dead < T:
                            delayed.append((t + dead, leg, target))
                            delayed.sort()
                        else:  # a falling edge past the period's end: the next one's
                            self.carried[leg] = t + dead - T
                        continue
                legs[leg] = target
            if rec is not None:
                rec.add(t, theta + omega * t, v, i_d, i_q, legs)
        if rec is not None:
            rec.end_period(T, theta + omega * T, v, i_d, i_q)
        return np.array([v, i_d, i_q])

    def _period_recorder(self) -> _Recorder | None:
        """The recorder if it keeps the period that starts now, else None (and a recorder
        that skips it moves its clock on by one period)."""
        rec = self._recording
        if rec is not None and not rec.wants(self.period):
            rec.t_period += self.period
            return None
        return rec

    def _advance_compiled(self, compiled, x, d_dq, theta, omega, load, rec) -> np.ndarray:
        """``advance`` under PWM by the compiled kernel (the code above is its reference);
        the recorder gets the same calls from the events the kernel reports."""
        constants, state = self._addresses
        self._x[:3] = x
        self._x[3:6] = self.carried
        n = compiled(constants, state, d_dq[0], d_dq[1], theta, omega, *load, self._events_address)
        self.carried = self._x[3:6].tolist()
        self.sample = self._x[6:9].copy()
        if rec is not None:
            rows = self._events[:n].tolist()
            _, _, v, i_d, i_q, *legs = rows[0]
            rec.begin_period(theta, omega, v, i_d, i_q, [int(s) for s in legs])
            for t, angle, v, i_d, i_q, s_a, s_b, s_c in rows[1:]:
                rec.add(t, angle, v, i_d, i_q, (int(s_a), int(s_b), int(s_c)))
            rec.end_period(self.period, theta + omega * self.period, *self._x[:3].tolist())
        return self._x[:3].copy()

    def _advance_gates_off(
        self,
        x: np.ndarray,
        theta: float,
        omega_r: float,
        load_current: Callable[[float], float],
        T: float,
        rec: _Recorder | None,
    ) -> np.ndarray:
        """One carrier period with every gate off (diode rectifier)."""
        theta = float(theta)
        omega = float(omega_r)
        bridge = DiodeBridge(self.machine, self.bus, self.max_step)
        if rec is None:
            return np.array(bridge.advance(x, theta, omega, load_current, T))

        def observe(t: float, mode: Mode, v: float, i_d: float, i_q: float) -> None:
            if t == 0.0:
                rec.begin_period(theta, omega, v, i_d, i_q, mode)
            else:
                rec.add(t, theta + omega * t, v, i_d, i_q, mode)

        v, i_d, i_q = bridge.advance(x, theta, omega, load_current, T, observe)
        rec.end_period(T, theta + omega * T, v, i_d, i_q)
        return np.array([v, i_d, i_q])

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
        """RK4 over [t0, t1] with the stationary-frame switch vector (S_alpha, S_beta) held.

        S_dq(t) = R(-θ(t)) S_αβ: v_dq = (v_dc/2) S_dq less the devices' drop
        (``device_drop_dq`` at each stage's angle; the zero vector conducts too), the
        bridge draws (3/4) S_dq·i_dq.
        """
        inv_L_d = self._inv_L_d
        inv_L_q = self._inv_L_q
        r_s = self._r_s
        wLq = omega * self._L_q
        wLd = omega * self._L_d
        w_lam = omega * self._lambda_m
        inv_C = self._inv_C
        inv_R = self._inv_R
        v_0 = self.device_drop
        span = t1 - t0
        n = max(1, math.ceil(span / self.max_step - 1e-9))
        h = span / n
        half = 0.5 * h
        sixth = h / 6.0
        active = S_alpha != 0.0 or S_beta != 0.0
        if not active and v_0 == 0.0:
            # Zero vector without drops: no stator voltage and no DC current; same RK4
            # without trig.
            for _ in range(n):
                k1v = -(v * inv_R + load_current(v)) * inv_C
                k1d = (-r_s * i_d + wLq * i_q) * inv_L_d
                k1q = (-r_s * i_q - wLd * i_d - w_lam) * inv_L_q
                v2 = v + half * k1v
                d2 = i_d + half * k1d
                q2 = i_q + half * k1q
                k2v = -(v2 * inv_R + load_current(v2)) * inv_C
                k2d = (-r_s * d2 + wLq * q2) * inv_L_d
                k2q = (-r_s * q2 - wLd * d2 - w_lam) * inv_L_q
                v3 = v + half * k2v
                d3 = i_d + half * k2d
                q3 = i_q + half * k2q
                k3v = -(v3 * inv_R + load_current(v3)) * inv_C
                k3d = (-r_s * d3 + wLq * q3) * inv_L_d
                k3q = (-r_s * q3 - wLd * d3 - w_lam) * inv_L_q
                v4 = v + h * k3v
                d4 = i_d + h * k3d
                q4 = i_q + h * k3q
                k4v = -(v4 * inv_R + load_current(v4)) * inv_C
                k4d = (-r_s * d4 + wLq * q4) * inv_L_d
                k4q = (-r_s * q4 - wLd * d4 - w_lam) * inv_L_q
                v += sixth * (k1v + 2.0 * (k2v + k3v) + k4v)
                i_d += sixth * (k1d + 2.0 * (k2d + k3d) + k4d)
                i_q += sixth * (k1q + 2.0 * (k2q + k3q) + k4q)
            return v, i_d, i_q

        cos = math.cos
        sin = math.sin
        # e: the devices' drop (device_drop_dq) at each stage, 0 without one (a
        # subtraction of 0.0 changes no bit)
        e_d = e_q = 0.0
        angle = theta0 + omega * t0
        c0 = cos(angle)
        s0 = sin(angle)
        for _ in range(n):
            cm = cos(angle + omega * half)
            sm = sin(angle + omega * half)
            angle += omega * h
            c1 = cos(angle)
            s1 = sin(angle)
            # S_dq at the start, middle and end of the step.
            Sd0 = S_alpha * c0 + S_beta * s0
            Sq0 = S_beta * c0 - S_alpha * s0
            Sdm = S_alpha * cm + S_beta * sm
            Sqm = S_beta * cm - S_alpha * sm
            Sd1 = S_alpha * c1 + S_beta * s1
            Sq1 = S_beta * c1 - S_alpha * s1

            if v_0 != 0.0:
                e_d, e_q = device_drop_dq(v_0, i_d, i_q, c0, s0)
            k1v = (-0.75 * (Sd0 * i_d + Sq0 * i_q) - v * inv_R - load_current(v)) * inv_C
            k1d = (-r_s * i_d + wLq * i_q + 0.5 * v * Sd0 - e_d) * inv_L_d
            k1q = (-r_s * i_q - wLd * i_d - w_lam + 0.5 * v * Sq0 - e_q) * inv_L_q
            v2 = v + half * k1v
            d2 = i_d + half * k1d
            q2 = i_q + half * k1q
            if v_0 != 0.0:
                e_d, e_q = device_drop_dq(v_0, d2, q2, cm, sm)
            k2v = (-0.75 * (Sdm * d2 + Sqm * q2) - v2 * inv_R - load_current(v2)) * inv_C
            k2d = (-r_s * d2 + wLq * q2 + 0.5 * v2 * Sdm - e_d) * inv_L_d
            k2q = (-r_s * q2 - wLd * d2 - w_lam + 0.5 * v2 * Sqm - e_q) * inv_L_q
            v3 = v + half * k2v
            d3 = i_d + half * k2d
            q3 = i_q + half * k2q
            if v_0 != 0.0:
                e_d, e_q = device_drop_dq(v_0, d3, q3, cm, sm)
            k3v = (-0.75 * (Sdm * d3 + Sqm * q3) - v3 * inv_R - load_current(v3)) * inv_C
            k3d = (-r_s * d3 + wLq * q3 + 0.5 * v3 * Sdm - e_d) * inv_L_d
            k3q = (-r_s * q3 - wLd * d3 - w_lam + 0.5 * v3 * Sqm - e_q) * inv_L_q
            v4 = v + h * k3v
            d4 = i_d + h * k3d
            q4 = i_q + h * k3q
            if v_0 != 0.0:
                e_d, e_q = device_drop_dq(v_0, d4, q4, c1, s1)
            k4v = (-0.75 * (Sd1 * d4 + Sq1 * q4) - v4 * inv_R - load_current(v4)) * inv_C
            k4d = (-r_s * d4 + wLq * q4 + 0.5 * v4 * Sd1 - e_d) * inv_L_d
            k4q = (-r_s * q4 - wLd * d4 - w_lam + 0.5 * v4 * Sq1 - e_q) * inv_L_q
            v += sixth * (k1v + 2.0 * (k2v + k3v) + k4v)
            i_d += sixth * (k1d + 2.0 * (k2d + k3d) + k4d)
            i_q += sixth * (k1q + 2.0 * (k2q + k3q) + k4q)
            c0 = c1
            s0 = s1
        return v, i_d, i_q


def _phase_current(i_d: float, i_q: float, angle: float, leg: int) -> float:
    """Phase current i_x = i_d cos θ_x - i_q sin θ_x (A) of leg 0, 1, 2 = a, b, c."""
    shifted = angle - leg * (2.0 * math.pi / 3.0) if leg < 2 else angle + 2.0 * math.pi / 3.0
    return i_d * math.cos(shifted) - i_q * math.sin(shifted)


class _Recorder:
    """Collects switching intervals and per-period dq extremes while recording is on."""

    def __init__(self, t_start: float, windows: Sequence[tuple[float, float]] | None) -> None:
        self.t_period = t_start
        self.windows = None if windows is None else [(float(a), float(b)) for a, b in windows]
        self.rows: list[tuple[float, float, float, float, float, int, int, int]] = []
        self.period_t: list[float] = []
        self.d_pp: list[float] = []
        self.q_pp: list[float] = []
        self._d: list[float] = []
        self._q: list[float] = []
        self._last_legs = (0, 0, 0)

    def wants(self, T: float) -> bool:
        """Does the period [t_period, t_period + T] overlap a window (closed ends)?"""
        if self.windows is None:
            return True
        t = self.t_period
        return any(a - T <= t <= b for a, b in self.windows)

    def begin_period(self, theta, omega, v, i_d, i_q, legs) -> None:
        self._d = [i_d]
        self._q = [i_q]
        self.add(0.0, theta, v, i_d, i_q, legs, extremes=False)

    def add(self, t, theta, v, i_d, i_q, legs, extremes=True) -> None:
        s = ((legs[0] + 1) // 2, (legs[1] + 1) // 2, (legs[2] + 1) // 2)
        row = (self.t_period + t, theta, v, i_d, i_q, *s)
        if self.rows and self.rows[-1][0] == row[0]:
            self.rows[-1] = row  # legs switching at the same instant: one interval
        else:
            self.rows.append(row)
        self._last_legs = s
        if extremes:
            self._d.append(i_d)
            self._q.append(i_q)

    def end_period(self, T, theta, v, i_d, i_q) -> None:
        self._d.append(i_d)
        self._q.append(i_q)
        self.period_t.append(self.t_period)
        self.d_pp.append(max(self._d) - min(self._d))
        self.q_pp.append(max(self._q) - min(self._q))
        self.t_period += T
        self._end = (self.t_period, theta, v, i_d, i_q, *self._last_legs)

    def result(self) -> SwitchingRecord:
        rows = list(self.rows)
        if self.period_t:
            rows.append(self._end)
        data = np.array(rows, dtype=float).reshape(-1, 8)
        t, theta, v, i_d, i_q = data[:, :5].T
        i_abc = dq0_to_abc(np.column_stack([i_d, i_q, np.zeros_like(i_d)]), theta)
        i_abc_a, i_abc_b, i_abc_c = i_abc.T
        switches = data[:, 5:].astype(int)
        waveform = SwitchingWaveform(
            t=t,
            theta=theta,
            v_dc=v,
            i_a=i_abc_a,
            i_b=i_abc_b,
            i_c=i_abc_c,
            i_d=i_d,
            i_q=i_q,
            s_a=switches[:, 0],
            s_b=switches[:, 1],
            s_c=switches[:, 2],
        )
        ripple = PeriodRipple(
            t=np.array(self.period_t), i_d_pp=np.array(self.d_pp), i_q_pp=np.array(self.q_pp)
        )
        return SwitchingRecord(waveform=waveform, ripple=ripple)
