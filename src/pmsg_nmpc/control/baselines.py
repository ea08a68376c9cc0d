"""Baseline outer loops: a PI on the stored bus energy with two current allocations.

Both baselines share one loop and differ only in how a power reference becomes dq current
references, so that a comparison measures the allocation (and the NMPC's prediction), not
two differently tuned regulators:

- ``pi-id0``: i_d* = 0 and i_q* from the power balance — the conventional scheme;
- ``pi-mtpa``: the static optimum of eq. (optstatic) (MTPA inside the limits, the
  voltage-limited optimum beyond) with the copper loss, in real time
  (:mod:`pmsg_nmpc.control.optimum_table`);
- ``pi-mtpa-exact``: the same optimum by the global search :func:`optimal_currents`
  every step (milliseconds: for studies; the two agree within 1e-5 A).

The loop regulates the stored energy W = ½ C v_dc², whose dynamics are linear in the
delivered power whatever the operating point, dW/dt = P - v_dc²/R - v_dc i_L, including a
constant-power load (a negative resistance for v_dc, a constant for W). With the power
tracked instantly the closed loop of the PI P = K_p e_W + K_i ∫ e_W dt is
s² + K_p s + K_i, so the tuning rule from a bandwidth ω_b and a damping ζ is

    K_p = 2 ζ ω_b  (1/s),    K_i = ω_b²  (1/s²),

valid while ω_b T_s ≪ 1 (the sampling adds about half a sample of delay). The measured
load power v_dc i_L and the bleeder's v_dc²/R may be fed forward (on by default for both).

Limits: the power reference lies in [0, P_max]. 0 because the rectifier only generates
(an overvoltage is discharged by the load and the bleeder); P_max is what the allocation
can deliver — the current circle for ``pi-id0``, the circle and the voltage ellipse for
``pi-mtpa``. Anti-windup: while the output is saturated the integrator only moves in the
direction that leaves the limit (conditional integration), and its share of the output is
clamped to the limit, so that no wound-up integral is left when the demand returns.

Adaptation (``PiParams.adapt``, ``[pi] adapt``): the allocation is that of the machine as
learnt online (the board's flux estimator, ``control.flux_estimator.Adaptation``, the one
``[nmpc] adapt`` gives the NMPC): at every step the learnt λ_m and L_q are read, and the
allocation is rebuilt for them (``pi-mtpa``: its optimum table) when either has moved by
more than ``flux_estimator.RELEARN`` since the last rebuild. The energy PI itself is
unchanged.

Motor sign convention: generating means i_q < 0; "power" is the positive power delivered
to the DC node.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Protocol

from pmsg_nmpc.control.flux_estimator import relearnt
from pmsg_nmpc.control.optimal import deliverable_optimum
from pmsg_nmpc.control.optimum_table import optimum_table
from pmsg_nmpc.control.outer import OuterStats
from pmsg_nmpc.params import BusParams, MachineParams, ParameterError, is_number
from pmsg_nmpc.plant.machine import voltage_magnitude

if TYPE_CHECKING:
    from pmsg_nmpc.control.flux_estimator import Adaptation


@dataclass(frozen=True)
class PiParams:
    """Tuning of the baselines' energy PI.

    Parameters
    ----------
    bandwidth : float
        Closed-loop natural frequency ω_b of the energy loop (rad/s); K_i = ω_b².
    damping : float
        Closed-loop damping ζ (-); K_p = 2 ζ ω_b.
    load_feedforward : bool
        Feed the measured load power v_dc i_L and the bleeder's v_dc²/R forward.
    anti_windup : bool
        Conditional integration and clamping while saturated. Off only to show windup.
    adapt : bool
        Allocate with the machine as learnt online (the board's flux estimator's λ_m and
        L_q) instead of the model's; off by default.
    """

    bandwidth: float = 300.0
    damping: float = 1.0
    load_feedforward: bool = True
    anti_windup: bool = True
    adapt: bool = False

    def __post_init__(self) -> None:
        for name in ("bandwidth", "damping"):
            value = getattr(self, name)
            if not (is_number(value) and value > 0):
                raise ParameterError(f"{name} = {value!r}: must be a positive number")
        if not isinstance(self.adapt, bool):
            raise ParameterError(f"adapt = {self.adapt!r}: must be true or false")

    @property
    def k_p(self) -> float:
        """Proportional gain on the energy error (W/J = 1/s)."""
        return 2.0 * self.damping * self.bandwidth

    @property
    def k_i(self) -> float:
        """Integral gain on the integrated energy error (W/(J·s) = 1/s²)."""
        return self.bandwidth**2


@dataclass(frozen=True)
class CurrentAllocation:
    """dq current references for a power, and the power they deliver.

    Attributes
    ----------
    i_d, i_q : float
        Current references (A), motor convention.
    power : float
        Power delivered to the DC node by them (W); below the request when limited.
    limited : bool
        True if the requested power was cut to the deliverable maximum.
    beyond_voltage_limit : bool
        True if the currents need a stator voltage above v_dc/2 (ellipse, r_s neglected).
    solves : int
        Static-optimum solves spent.
    """

    i_d: float
    i_q: float
    power: float
    limited: bool
    beyond_voltage_limit: bool = False
    solves: int = 0


class PowerToCurrents(Protocol):
    """Turns a power reference (W) into dq current references at v_dc (V) and ω_r (rad/s);
    ``machine`` is the machine it allocates for, ``with_machine`` the same allocation for
    another (the learnt one, with ``adapt``)."""

    machine: MachineParams

    def currents(self, power: float, v_dc: float, omega_r: float) -> CurrentAllocation: ...

    def with_machine(self, machine: MachineParams) -> PowerToCurrents: ...


def id0_power(machine: MachineParams, omega_r: float, i_q: float) -> float:
    """Power (W) delivered to the DC node with i_d = 0: -P_e minus the copper loss."""
    m = machine
    return -1.5 * omega_r * m.lambda_m * i_q - 1.5 * m.r_s * i_q**2


def id0_current(machine: MachineParams, omega_r: float, power: float) -> float:
    """i_q (A) that delivers ``power`` (W) to the DC node with i_d = 0.

    The smaller root of 1.5 r_s i_q² + 1.5 ω_r λ_m i_q + power = 0, written so that it
    holds for r_s = 0 too.
    """
    a = 1.5 * machine.r_s
    b = 1.5 * omega_r * machine.lambda_m
    disc = b * b - 4.0 * a * power
    if disc < 0:
        raise ParameterError(f"{power} W is beyond the i_d = 0 maximum at ω_r = {omega_r} rad/s")
    return -2.0 * power / (b + math.sqrt(disc))


def id0_deliverable_power(
    machine: MachineParams, speed_rpm: float, v_dc: float
) -> tuple[float, str]:
    """Largest power (W) deliverable to the DC node with i_d = 0, and the binding limit.

    With i_d = 0 the voltage ellipse (ω_r L_q i_q)² + (ω_r λ_m)² ≤ (v_dc/2)² bounds
    |i_q| ≤ √((v_dc/2)² - (ω_r λ_m)²) / (ω_r L_q), and the circle bounds |i_q| ≤ I_peak;
    the power grows with |i_q| (up to ω_r λ_m / (2 r_s), far beyond both). Returns
    (power, "voltage" | "current"); (0, "voltage") if the back-emf alone exceeds v_dc/2.
    """
    m = machine
    w = m.omega_r(speed_rpm)
    headroom = (0.5 * v_dc) ** 2 - (w * m.lambda_m) ** 2
    if headroom <= 0:
        return 0.0, "voltage"
    i_q_voltage = math.sqrt(headroom) / (w * m.L_q)
    if i_q_voltage < m.i_peak:
        return id0_power(m, w, -i_q_voltage), "voltage"
    return id0_power(m, w, -m.i_peak), "current"


@dataclass(frozen=True)
class Id0Allocation:
    """i_d* = 0, i_q* from the power balance, within the current circle |i_q| ≤ I_peak."""

    machine: MachineParams

    def currents(self, power: float, v_dc: float, omega_r: float) -> CurrentAllocation:
        m = self.machine
        p_max = id0_power(m, omega_r, -m.i_peak)
        limited = power > p_max
        power = min(power, p_max)
        i_q = -m.i_peak if limited else id0_current(m, omega_r, power)
        beyond = voltage_magnitude(0.0, i_q, omega_r, m) > 0.5 * v_dc
        return CurrentAllocation(0.0, i_q, power, limited, beyond)

    def with_machine(self, machine: MachineParams) -> Id0Allocation:
        return Id0Allocation(machine)


@lru_cache(maxsize=4096)
def _deliverable_optimum(
    machine: MachineParams, speed_rpm: float, power: float, v_dc: float, include_rs: bool
):
    # A steady state asks the same point every sample; the solve costs milliseconds.
    return deliverable_optimum(machine, speed_rpm, power, v_dc, include_rs)


class MtpaAllocation:
    """The static optimum (eq. optstatic, copper loss included) at the measured v_dc, in
    real time: :class:`~pmsg_nmpc.control.optimum_table.OptimumTable` (tables built once
    per machine, then a few Newton steps on the exact equations; ≈ 10 µs a call).

    Beyond the deliverable maximum the power is cut to it.
    """

    def __init__(self, machine: MachineParams, include_rs: bool = True) -> None:
        self.machine = machine
        self.include_rs = include_rs
        self._r_s = machine.r_s if include_rs else 0.0
        self._table = optimum_table(machine)

    def currents(self, power: float, v_dc: float, omega_r: float) -> CurrentAllocation:
        if power <= 0.0 or not (v_dc > 0.0 and omega_r > 0.0):
            return CurrentAllocation(0.0, 0.0, 0.0, power != 0.0)
        found = self._table.solve(float(power), float(v_dc), float(omega_r), self._r_s)
        if found is None:  # nothing deliverable (e.g. v_dc collapsed below the back-emf)
            return CurrentAllocation(0.0, 0.0, 0.0, True)
        return CurrentAllocation(found.i_d, found.i_q, found.power, found.limited)

    def with_machine(self, machine: MachineParams) -> MtpaAllocation:
        return MtpaAllocation(machine, self.include_rs)


@dataclass(frozen=True)
class ExactMtpaAllocation:
    """The static optimum by the global search of :func:`optimal_currents` every step
    (milliseconds a solve: for studies, not real time). Beyond the deliverable maximum
    the power is cut to just below it (:func:`deliverable_optimum`).
    """

    machine: MachineParams
    include_rs: bool = True

    def currents(self, power: float, v_dc: float, omega_r: float) -> CurrentAllocation:
        m = self.machine
        if power <= 0.0:
            return CurrentAllocation(0.0, 0.0, 0.0, power < 0.0)
        found = _deliverable_optimum(m, m.speed_rpm(omega_r), power, v_dc, self.include_rs)
        if found is None:  # nothing deliverable (e.g. v_dc collapsed below the back-emf)
            return CurrentAllocation(0.0, 0.0, 0.0, True, solves=1)
        point, delivered = found
        return CurrentAllocation(point.i_d, point.i_q, delivered, delivered != power, solves=1)

    def with_machine(self, machine: MachineParams) -> ExactMtpaAllocation:
        return ExactMtpaAllocation(machine, self.include_rs)


class PiBaseline:
    """PI on the stored bus energy, with a power-to-currents allocation.

    Outer-controller face: ``step(v_dc, i_L, omega_r) -> (i_d_ref, i_q_ref, stats)``,
    called every ``T_s``. The controller owns its integral of the energy error, so that it
    can stop it while saturated.

    Parameters
    ----------
    name : str
        Label ("pi-id0", "pi-mtpa", "pi-mtpa-exact").
    allocation : PowerToCurrents
        Power-to-currents map; its limits set the saturation.
    bus : BusParams
        Bus (C (F), R (Ω), v_ref (V)).
    params : PiParams
        Tuning.
    T_s : float
        Sampling period (s).
    """

    def __init__(
        self,
        name: str,
        allocation: PowerToCurrents,
        bus: BusParams,
        params: PiParams | None = None,
        T_s: float = 0.5e-3,
    ) -> None:
        if not T_s > 0:
            raise ParameterError(f"T_s = {T_s!r}: must be positive (s)")
        self.name = name
        self.allocation = allocation
        self.bus = bus
        self.params = PiParams() if params is None else params
        self.T_s = T_s
        self.model = allocation.machine  # the designer's machine; the learnt one is relative to it
        self.adaptation: Adaptation | None = None
        self.reset()

    def use_estimates(self, adaptation: Adaptation) -> None:
        """Allocate with the λ_m and L_q of ``adaptation`` (its ``estimate``), read at every
        step; needs ``PiParams.adapt``."""
        if not self.params.adapt:
            raise ParameterError("use_estimates needs PiParams.adapt = True")
        self.adaptation = adaptation

    def _relearn(self, adaptation: Adaptation) -> None:
        """Rebuild the allocation for the learnt machine when its λ_m or L_q has moved by
        more than ``flux_estimator.RELEARN`` from the one allocated for."""
        learnt = relearnt(adaptation.estimate, self.allocation.machine, self.model)
        if learnt is not None:
            self.allocation = self.allocation.with_machine(learnt)

    def reset(self) -> None:
        """Zero the integral."""
        self._integral = 0.0  # ∫ e_W dt (J·s)

    def step(self, v_dc: float, i_L: float, omega_r: float) -> tuple[float, float, OuterStats]:
        """References (A) for the next sample from v_dc (V), i_L (A) and ω_r (rad/s)."""
        t0 = time.perf_counter()
        if self.adaptation is not None:
            self._relearn(self.adaptation)
        bus, pi = self.bus, self.params
        e_energy = 0.5 * bus.C * (bus.v_ref**2 - v_dc**2)  # J
        p_ff = v_dc * i_L + v_dc**2 / bus.R if pi.load_feedforward else 0.0
        p_request = p_ff + pi.k_p * e_energy + pi.k_i * self._integral
        alloc = self.allocation.currents(max(p_request, 0.0), v_dc, omega_r)
        high = alloc.limited and p_request > 0.0
        low = p_request < 0.0
        if not pi.anti_windup or not (high and e_energy > 0 or low and e_energy < 0):
            self._integral += self.T_s * e_energy
        # The integral alone may not ask beyond the limit; it is not pushed past zero,
        # though, when the feed-forward alone is beyond it (it would undershoot later).
        if pi.anti_windup and high:
            self._integral = min(self._integral, max((alloc.power - p_ff) / pi.k_i, 0.0))
        elif pi.anti_windup and low:
            self._integral = max(self._integral, min(-p_ff / pi.k_i, 0.0))
        if alloc.limited or low:
            status = "saturated"
        elif alloc.beyond_voltage_limit:
            status = "beyond-voltage-limit"
        else:
            status = "ok"
        stats = OuterStats(
            solve_time_us=(time.perf_counter() - t0) * 1e6,
            iterations=alloc.solves,
            status=status,
            power_ref=alloc.power,
        )
        return alloc.i_d, alloc.i_q, stats
