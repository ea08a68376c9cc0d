"""Load-current observer: an estimate of i_L from the bus voltage when i_L is not measured.

A steady-state Kalman filter on the state (v_dc, i_L) of the bus equation

    C dv_dc/dt = i_bridge - v_dc/R - i_L,        di_L/dt = w   (random walk),

discretised exactly (zero-order hold) at the inner period T_s and driven by the bridge
current a controller can compute from what it knows: the measured dq currents and the duty
applied over the interval, i_bridge = -(3/4)(d_d i_d + d_q i_q)
(``plant.bus.averaged_bridge_current``). The bleeder v_dc/R is known from the bus data.
The gains are computed once (``scipy.linalg.solve_discrete_are``); ``update`` is plain
float arithmetic, called once per inner sample. See docs/load_observer.md.

Tuning rule (the continuous-time limit of the filter, ω_o T_s ≪ 1). With measurement
noise σ_v on v_dc, a random walk of intensity q on i_L and a bridge-current error σ_b per
sample, the filter's error dynamics are s² + 2ζω_o s + ω_o² with

    ω_o² = q / (C σ_v √T_s),      ζ = √(2 + (ω_b/ω_o)²) / 2,   ω_b = σ_b / (C σ_v),

so the random-walk intensity that gives a chosen bandwidth ω_o is q = ω_o² C σ_v √T_s, and
the estimate follows a load step like ω_o² / (s² + 2ζω_o s + ω_o²): 63 % after
t_63 ≈ 1.75/ω_o for ζ = 1/√2.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from pmsg_nmpc.params import BusParams, MachineParams, ParameterError, is_number

# The bridge current is computed with |d| ≤ 1 (linear sine PWM): the current-sensor noise
# enters it with at most this gain, (3/4)|d| σ_i ≤ (3/4) σ_i.
_BRIDGE_GAIN = 0.75


@dataclass(frozen=True)
class LoadObserverParams:
    """Tuning of the load-current observer.

    The engineer sets the two sensor noises (from the data sheets or a recording at
    standstill) and the bandwidth; the filter's random-walk intensity of i_L follows from
    them, q = ω_o² C σ_v √T_s (A/√s), so that the steady-state Kalman filter has natural
    frequency ``bandwidth``. Its damping is ζ = √(2 + (ω_b/ω_o)²)/2 with
    ω_b = (3/4) σ_i / (C σ_v): 1/√2 when the current noise is negligible, more with it.

    Recommended: t_63 ≈ 1.75/ω_o at most half the outer period T_o, ω_o ≥ 3.5/T_o
    (7000 rad/s for 0.5 ms), and ω_o T_s ≤ 0.2 (8000 rad/s for 25 µs). The estimate acts
    at every inner sample through ``LoadFeedforward``, so until it has seen a load step
    the bus drains unopposed: the faster the better, up to the noise, whose rms grows
    like ω_o^(3/2) and reaches the q current amplified by v_dc/(∂P/∂i_q) (≈ 13 A per A
    in case 1); at ω_o T_s ≤ 0.2 the discrete filter keeps the tuning rule within 1 %.
    Default 8000 rad/s: t_63 = 0.21 ms and ≈ 2.1 A rms predicted error on the BMW i3 bus
    (C = 1 mF) with the default noises (docs/load_observer.md).

    Parameters
    ----------
    bandwidth : float
        Natural frequency ω_o of the estimation-error dynamics (rad/s), positive, with
        ω_o T_s ≤ 0.5.
    sigma_v : float
        Rms noise of the measured bus voltage per sample (V), positive.
    sigma_i : float
        Rms noise of each measured dq current per sample (A), non-negative. It enters the
        bus model as process noise on v_dc: a bridge-current error of rms (3/4) σ_i per
        sample (|d| ≤ 1).
    T_s : float
        Sampling period of ``update`` (s), the inner period; positive.
    """

    bandwidth: float = 8000.0
    sigma_v: float = 0.5
    sigma_i: float = 0.5
    T_s: float = 25e-6

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not is_number(value):
                raise ParameterError(f"{f.name} = {value!r}: must be a finite number")
        if self.T_s <= 0:
            raise ParameterError(f"T_s = {self.T_s!r}: must be positive (s)")
        if self.sigma_v <= 0:
            raise ParameterError(f"sigma_v = {self.sigma_v!r}: must be positive (V)")
        if self.sigma_i < 0:
            raise ParameterError(f"sigma_i = {self.sigma_i!r}: must be non-negative (A)")
        if not 0 < self.bandwidth * self.T_s <= 0.5:
            raise ParameterError(
                f"bandwidth = {self.bandwidth!r}: must be positive and at most "
                f"0.5/T_s = {0.5 / self.T_s:g} rad/s"
            )

    def random_walk_intensity(self, C: float) -> float:
        """Random-walk intensity q of i_L (A/√s) that gives ``bandwidth`` on a bus of
        capacitance C (F): q = ω_o² C σ_v √T_s."""
        return self.bandwidth**2 * C * self.sigma_v * math.sqrt(self.T_s)


class LoadFeedforward:
    """The load estimate fed forward into the 25 µs current reference between outer steps.

    The outer controller acts on the estimate only at its own samples (every 0.5 ms); a
    load step just after one would drain the bus unopposed for a whole outer period
    (34.7 A · 0.5 ms / 1 mF = 17.4 V in case 1). So at every inner sample the change of
    the estimate since the last outer step, Δî_L, is turned into the q current that
    delivers the extra power v_dc Δî_L to the bus, to first order about the outer
    controller's reference (air-gap power, copper loss neglected):

        Δi_q = v_dc Δî_L / (∂P_bus/∂i_q),   ∂P_bus/∂i_q = -(3/2) ω_r (λ_m + (L_d - L_q) i_d),

    and the reference given to the current loop is (i_d*, i_q* + Δi_q), kept inside the
    current circle |i| ≤ I_peak. At the next outer step Δî_L is zero again and the outer
    controller plans from the new estimate. Built from the machine the controllers
    believe in.

    An outer controller may give a direction instead (``use_direction``, the adaptive
    tuned NMPC: the change of its static optimum per watt at its last step, A/W): a load
    increase is then fed forward along it, (i_d*, i_q*) + v_dc Δî_L (∂i_d°/∂P, ∂i_q°/∂P),
    within the current circle, so that the currents go towards the new load's optimum
    and the outer controller's next step has little left to move (in q alone, its step
    in d after the period cost the bus up to 2.6 V more dip in case 1). A decrease stays
    in q: reducing |i_q| first frees voltage where the ellipse binds, and along the
    optimum (i_d towards zero) it would need more (case 2's 81 -> 34 kW drop overshot
    35-48 V so, against 27-38 V).
    """

    def __init__(self, machine: MachineParams) -> None:
        self.machine = machine
        self.reset()

    def reset(self) -> None:
        """Nothing to feed forward until the next outer step."""
        self._i_L = math.nan
        self._gain = 0.0  # ∂i_q/∂P_bus (A/W); 0: no feed-forward
        self._direction: tuple[float, float] | None = None  # (A/W), use_direction

    def use_direction(self, direction: tuple[float, float] | None) -> None:
        """Feed a load increase forward along ``direction`` (A/W, d and q; finite), or
        in q alone (None), from now until it is given another."""
        finite = direction is not None and math.isfinite(direction[0] + direction[1])
        self._direction = direction if finite else None

    def latch(self, i_L_estimate: float, i_d_ref: float, omega_r: float) -> None:
        """At an outer step: the estimate it used (A), its i_d reference (A) and ω_r (rad/s)."""
        m = self.machine
        slope = -1.5 * omega_r * (m.lambda_m + (m.L_d - m.L_q) * i_d_ref)
        # Near standstill (or a non-finite input) the slope says nothing: no feed-forward.
        finite = math.isfinite(slope) and math.isfinite(i_L_estimate)
        self._gain = 1.0 / slope if finite and abs(slope) > 1e-6 else 0.0
        self._i_L = i_L_estimate

    def reference(
        self, i_ref: tuple[float, float], i_L_estimate: float, v_dc: float
    ) -> tuple[float, float]:
        """The current reference (A) for this inner sample, from the outer controller's."""
        i_d, i_q = i_ref
        rise = v_dc * (i_L_estimate - self._i_L)  # W; NaN before the first latch
        if self._direction is not None and rise > 0.0:
            d = (i_d + self._direction[0] * rise, i_q + self._direction[1] * rise)
            scale = self.machine.i_peak / max(math.hypot(*d), self.machine.i_peak)
            return d[0] * scale, d[1] * scale
        extra = self._gain * v_dc * (i_L_estimate - self._i_L)
        if not (self._gain and math.isfinite(extra)):
            return i_ref
        room = math.sqrt(max(self.machine.i_peak**2 - i_d * i_d, 0.0))
        return i_d, min(max(i_q + extra, -room), room)


class LoadObserver:
    """Steady-state Kalman filter estimating the load current i_L (A) from v_dc.

    Call ``update(v_dc_measured, i_dq_measured, d_dq_applied)`` once per inner sample t_k
    with the samples of v_dc and of the dq currents taken at t_k and the duty applied over
    [t_k, t_k + T_s]; then ``i_L`` is the estimate at t_k, from the samples up to t_k.
    The prediction over [t_k, t_{k+1}] is made at the next call, when both end currents
    are known: the bridge current over the interval is taken as
    -(3/4) d_k·(i_k + i_{k+1})/2 (trapezoid; exact for currents linear in time).

    A sample with a non-finite value does not poison the estimate: a non-finite v_dc is
    not used for a correction, and non-finite currents or duties leave the bridge current
    of the previous interval in place. ``skipped`` counts such samples.

    Parameters
    ----------
    bus : BusParams
        C and R of the bus (v_ref and the bounds are not used).
    params : LoadObserverParams
        Tuning; defaults if omitted.

    Attributes
    ----------
    a, b : float
        Discrete bus model v_{k+1} = a v_k + b (i_bridge - i_L), a = exp(-T_s/(RC))
        (dimensionless), b = R (1 - a) ≈ T_s/C (V/A).
    gain : tuple[float, float]
        Kalman gains (K_v, K_i) of the correction x̂ += K (v_measured - v̂⁻): K_v
        dimensionless, K_i in A/V (negative: a bus above its prediction means less load).
    q : float
        Random-walk intensity of i_L the filter assumes (A/√s).
    covariance : numpy.ndarray
        Steady-state error covariance of the estimate after a correction, 2 × 2 in
        (V², V·A, A²).
    i_L_std : float
        Predicted rms error of the estimate of i_L (A) under the assumed noises,
        √covariance[1, 1].
    poles : numpy.ndarray
        Eigenvalues of the error dynamics (I - K H) A (per sample).
    natural_frequency, damping : float
        ω_o (rad/s) and ζ of those poles mapped to continuous time, s = ln(z)/T_s
        (ω_o = √(s₁ s₂), ζ = -(s₁ + s₂)/(2 ω_o)).
    time_constant : float
        Envelope time constant of the slowest error pole, -T_s / ln|z| (s).
    t63 : float
        Time (s) the estimate takes to reach 63 % of a step of the load current, from
        the filter's own step response (linear interpolation between samples).
    ramp_lag : float
        Lag (s) behind a load that changes steadily: a load current rising at
        di_L/dt (A/s) is estimated di_L/dt · ramp_lag too low once the transient has
        died out (the filter is offset-free: the error vanishes with di_L/dt). It is
        T_s Σ_j e_i(j), the area between a unit step and the filter's step response;
        ≈ 2ζ/ω_o.
    skipped : int
        Samples with non-finite values since the last ``reset``.
    """

    def __init__(self, bus: BusParams, params: LoadObserverParams | None = None) -> None:
        self.bus = bus
        self.params = params if params is not None else LoadObserverParams()
        p = self.params
        T, R, C = p.T_s, bus.R, bus.C
        self.a = math.exp(-T / (R * C))
        self.b = R * -math.expm1(-T / (R * C))
        self.q = p.random_walk_intensity(C)
        A = np.array([[self.a, -self.b], [0.0, 1.0]])
        H = np.array([[1.0, 0.0]])
        sigma_b = _BRIDGE_GAIN * p.sigma_i
        Q = np.diag([(self.b * sigma_b) ** 2, self.q**2 * T])
        Rm = np.array([[p.sigma_v**2]])
        from scipy.linalg import solve_discrete_are  # ≈ 0.25 s to import: only with an observer

        P_prior = solve_discrete_are(A.T, H.T, Q, Rm)
        K = P_prior @ H.T / float((H @ P_prior @ H.T + Rm)[0, 0])
        self.gain = (float(K[0, 0]), float(K[1, 0]))
        self.covariance = (np.eye(2) - K @ H) @ P_prior
        self.i_L_std = math.sqrt(float(self.covariance[1, 1]))
        F = (np.eye(2) - K @ H) @ A
        self.poles = np.linalg.eigvals(F)
        s = np.log(self.poles.astype(complex)) / T
        self.natural_frequency = math.sqrt(abs(complex(s[0] * s[1])))
        self.damping = -float((s[0] + s[1]).real) / (2.0 * self.natural_frequency)
        self.time_constant = -T / math.log(float(np.max(np.abs(self.poles))))
        self.t63 = self._step_time(F, 1.0 - math.exp(-1.0))
        self.ramp_lag = T * float(np.linalg.solve(np.eye(2) - F, [0.0, 1.0])[1])
        self._k_v, self._k_i = self.gain
        self.reset(bus.v_ref)

    def _step_time(self, F: np.ndarray, level: float) -> float:
        """Time (s) at which the estimate first reaches ``level`` of a unit load step.

        The step happens at a sample: the error (v, i_L) after that sample's correction is
        (0, 1); it then evolves by F each sample and the estimate is 1 - e_i.
        """
        e = np.array([0.0, 1.0])
        previous = 0.0
        for k in range(1, 100_000):
            e = F @ e
            y = 1.0 - float(e[1])
            if y >= level:
                return (k - 1 + (level - previous) / (y - previous)) * self.params.T_s
            previous = y
        raise ParameterError("the observer does not reach 63 % of a load step")  # pragma: no cover

    def reset(self, v_dc: float, i_L: float = 0.0) -> None:
        """Start again from the bus voltage v_dc (V) and the load current i_L (A)."""
        if not (is_number(v_dc) and is_number(i_L)):
            raise ParameterError(f"reset(v_dc = {v_dc!r}, i_L = {i_L!r}): must be finite numbers")
        self._v = float(v_dc)
        self._i = float(i_L)
        self._started = False  # no previous sample: the first update only corrects
        self._i_d = self._i_q = self._d_d = self._d_q = 0.0
        self._i_bridge = 0.0
        self.skipped = 0

    def update(
        self,
        v_dc_measured: float,
        i_dq_measured: tuple[float, float],
        d_dq_applied: tuple[float, float],
    ) -> None:
        """Take the samples at t_k: v_dc (V), the dq currents (A) and the duty applied over
        [t_k, t_k + T_s] (dimensionless)."""
        i_d, i_q = i_dq_measured
        d_d, d_q = d_dq_applied
        # x - x == 0 is False exactly for NaN and ±inf: a cheap finiteness test.
        good = i_d - i_d == 0.0 and i_q - i_q == 0.0 and d_d - d_d == 0.0 and d_q - d_q == 0.0
        if self._started:
            if good:  # the interval [t_{k-1}, t_k]: its duty and both end currents
                self._i_bridge = -0.375 * (
                    self._d_d * (self._i_d + i_d) + self._d_q * (self._i_q + i_q)
                )
            self._v = self.a * self._v + self.b * (self._i_bridge - self._i)
        if good:
            self._i_d, self._i_q, self._d_d, self._d_q = i_d, i_q, d_d, d_q
            self._started = True
        innovation = v_dc_measured - self._v
        if innovation - innovation == 0.0:
            self._v += self._k_v * innovation
            self._i += self._k_i * innovation
        else:
            good = False
        if not good:
            self.skipped += 1

    @property
    def i_L(self) -> float:
        """Estimated load current (A) at the last sample."""
        return self._i

    @property
    def v_dc(self) -> float:
        """Filtered bus voltage (V) at the last sample."""
        return self._v
