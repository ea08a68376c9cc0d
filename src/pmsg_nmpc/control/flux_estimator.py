"""An online estimator of the machine's flux linkages at the operating point.

What the NMPC and the static optimum need of the machine, locally, are its flux
linkages at the operating point: ψ_d = L_d i_d + λ_m and ψ_q = L_q i_q in the linear
model. In the rotor frame (motor convention) the voltage equations are

    v_d = r_s i_d + dψ_d/dt − ω ψ_q,    v_q = r_s i_q + dψ_q/dt + ω ψ_d,

so wherever the currents are steady (dψ/dt = 0) and the speed is not small,

    ψ_d = (v_q − r_s i_q)/ω,    ψ_q = −(v_d − r_s i_d)/ω,

from the measured currents and speed and the voltage applied over the sample (the duty
times v_dc/2, less the bridge's average error where the current loop compensates it: the
voltage the machine receives). The estimator low-pass filters v − r_s i, i and ω
(``time_constant_s``) and updates its estimates only while excited: |ω| ≥ ``omega_min``
and the currents steady (two filters of different time constants agree within
``steady_A``). Otherwise it holds them (frozen). From the flux:

- λ_m = ψ_d − L_d i_d, with L_d the model's: at one operating point λ_m and L_d are not
  separable (only their sum ψ_d is observed); a second operating point with another
  i_d would separate them, which the estimator does not attempt;
- L_q = ψ_q / i_q, observable only where |i_q| ≥ ``i_q_min`` (otherwise held).

Estimates are bounded to ``bound`` (a share) around the model's values. It runs beside
a simulation (``estimate_run``), in a caller's loop (``update``), or on the board
(``Adaptation``, with ``[nmpc] adapt``): the board feeds it every inner sample with
what it has (the measured currents and v_dc, the duty applied over the interval that
ended at the sample, the held speed, the angle) and the NMPC reads
``Adaptation.estimate`` at every outer step.

With a dead time t_d the bridge takes from each phase, against its current's sign, about
t_d/T_s of v_dc (43 V at 3 µs and 40 kHz, a quarter of the back-EMF at 7000 rpm): the duty
is not the voltage. Where the current loop compensates it (``dead_time_comp_s``, and the
devices' drops, ``device_drop_comp_V``), the duty it returns holds that compensation, its
own model of the error; ``Adaptation`` takes it off the duty applied (the loop's
``compensation`` of that duty), so the estimator sees the voltage the machine received.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Protocol

from pmsg_nmpc.params import MachineParams, ParameterError

# What uses the learnt machine (the NMPC's optimum table, the PI's allocation, the current
# loop's decoupling) renews it when its λ_m or L_q has moved by more than this share
# since the last renewal (``Adaptation.relearnt``): 0.1 % of λ_m moves the optimum by
# ≈ 0.1 A and is 0.3 V of back-EMF at 8000 rpm; a renewal of an optimum table costs ≈ 10 ms.
RELEARN = 1e-3


class LearntMachineUser(Protocol):
    """What takes the learnt machine, ``CurrentController``: ``use_machine``; and what the
    estimator reads of it: its ``delay`` (0 or 1 samples between a measurement and its
    duty) and the ``compensation`` (dq duty) in the duty its last step returned."""

    delay: int

    def use_machine(self, machine: MachineParams) -> None: ...

    @property
    def compensation(self) -> tuple[float, float]: ...


@dataclass(frozen=True)
class FluxEstimatorParams:
    """The estimator's tuning.

    Parameters
    ----------
    time_constant_s : float
        Time constant of the low-pass filters of v − r_s i, i and ω (s).
    omega_min : float
        Smallest electrical speed at which it estimates (rad/s).
    steady_A : float
        The currents count as steady when the filtered currents with time constants
        ``time_constant_s`` and a quarter of it agree within this (A).
    i_q_min : float
        Smallest |i_q| at which L_q is estimated (A).
    bound : float
        Estimates are held within (1 ± bound) times the model's value (-).
    """

    time_constant_s: float = 2e-3
    omega_min: float = 500.0
    steady_A: float = 1.0
    i_q_min: float = 20.0
    bound: float = 0.4

    def __post_init__(self) -> None:
        for name in ("time_constant_s", "omega_min", "steady_A", "i_q_min"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ParameterError(f"{name} = {value!r}: must be positive")
        if not (math.isfinite(self.bound) and 0.0 < self.bound < 1.0):
            raise ParameterError(f"bound = {self.bound!r}: must be in (0, 1)")


class FluxEstimator:
    """``update(i_dq, v_dq, omega_r, T_s)`` every sample; ``lambda_m``, ``L_q``, ``psi``
    (the filtered flux estimate at the operating point, or None before the first excited
    sample) and ``excited`` (whether the last sample updated them)."""

    def __init__(self, machine: MachineParams, params: FluxEstimatorParams | None = None):
        self.machine = machine
        self.params = params or FluxEstimatorParams()
        self.reset()

    def reset(self) -> None:
        m = self.machine
        self.lambda_m = m.lambda_m
        self.L_q = m.L_q
        self.psi: tuple[float, float] | None = None
        self.excited = False
        self._filtered: list[float] | None = None  # e_d, e_q, i_d, i_q, ω (slow)
        self._fast: tuple[float, float] | None = None  # i_d, i_q (fast)

    def update(self, i_dq, v_dq, omega_r: float, T_s: float) -> bool:
        """One sample: measured currents (A), the voltage applied over the sample (V),
        the electrical speed (rad/s), the sample period (s). True if it updated."""
        p, r_s = self.params, self.machine.r_s
        i_d, i_q = float(i_dq[0]), float(i_dq[1])
        sample = [float(v_dq[0]) - r_s * i_d, float(v_dq[1]) - r_s * i_q, i_d, i_q, omega_r]
        if self._filtered is None or self._fast is None:
            self._filtered, self._fast = sample, (i_d, i_q)
        else:
            a = T_s / (p.time_constant_s + T_s)
            b = min(4.0 * a, 1.0)
            self._filtered = [f + a * (x - f) for f, x in zip(self._filtered, sample, strict=True)]
            self._fast = (self._fast[0] + b * (i_d - self._fast[0]),
                          self._fast[1] + b * (i_q - self._fast[1]))  # fmt: skip
        e_d, e_q, f_d, f_q, omega = self._filtered
        steady = abs(self._fast[0] - f_d) <= p.steady_A and abs(self._fast[1] - f_q) <= p.steady_A
        self.excited = steady and abs(omega) >= p.omega_min
        if not self.excited:
            return False
        psi_d, psi_q = e_q / omega, -e_d / omega
        self.psi = (psi_d, psi_q)
        m, k = self.machine, p.bound
        self.lambda_m = _clamp(psi_d - m.L_d * f_d, m.lambda_m, k)
        if abs(f_q) >= p.i_q_min:
            self.L_q = _clamp(psi_q / f_q, m.L_q, k)
        return True


def relearnt(
    estimate: tuple[float, float], given: MachineParams, model: MachineParams
) -> MachineParams | None:
    """``model`` with the learnt (λ_m, L_q) of ``estimate`` if either has moved by more
    than ``RELEARN`` from ``given`` (the machine its user last renewed to), else None."""
    lam, L_q = estimate
    if abs(lam - given.lambda_m) > RELEARN * given.lambda_m or (
        abs(L_q - given.L_q) > RELEARN * given.L_q
    ):
        return replace(model, lambda_m=lam, L_q=L_q)
    return None


def _clamp(value: float, nominal: float, bound: float) -> float:
    low, high = (1.0 - bound) * nominal, (1.0 + bound) * nominal
    return min(max(value, low), high)


def estimate_run(
    data, machine: MachineParams, T_s: float, params: FluxEstimatorParams | None = None
) -> FluxEstimator:
    """The estimator run over a simulation's records (``SimResult``-like: columns
    i_d_meas, i_q_meas, v_dc_meas, d_d, d_q, speed_rpm, gates_on), as it would run on
    the board: causal, with the measured currents and v_dc and the duty applied over each
    sample (no dead-time compensation subtracted: for runs without one)."""
    est = FluxEstimator(machine, params)
    columns = [data[c] for c in ("i_d_meas", "i_q_meas", "v_dc_meas", "d_d", "d_q",
                                 "speed_rpm", "gates_on")]  # fmt: skip
    for i_d, i_q, v_dc, d_d, d_q, rpm, gates in zip(*columns, strict=True):
        if gates < 0.5:
            continue
        half = 0.5 * float(v_dc)
        est.update((i_d, i_q), (d_d * half, d_q * half), machine.omega_r(float(rpm)), T_s)
    return est


class Adaptation:
    """The estimator as the board runs it (``[nmpc] adapt``): ``update(i_dq, v_dc, d_dq,
    omega_r)`` every inner sample ``T_s`` (s) with the measured currents (A) and v_dc
    (V), the duty applied over the interval that ended at this sample (sine PWM: the
    voltage is d v_dc/2) and the electrical speed (rad/s), before the current loop's step
    of the sample; ``estimate`` is the learnt (λ_m in V·s, L_q in H) the NMPC predicts
    with. The board calls it only while the gates are on.

    With the current loop given (``decouple``), the compensation that duty holds (the
    dead time's and the devices' average error, as the loop models it) is taken off it:
    with the one-sample delay the compensation of the duty the loop returned two steps
    before, else one."""

    def __init__(
        self, machine: MachineParams, T_s: float, params: FluxEstimatorParams | None = None
    ) -> None:
        self.estimator = FluxEstimator(machine, params)
        self.T_s = float(T_s)
        # the loop's compensation in the duty it returned last (read at the last update):
        # with the delay, that of the duty applied over the interval ending at the next
        self._comp_next = (0.0, 0.0)
        self._loop: LearntMachineUser | None = None
        self._given = machine  # the machine last given to the current loop

    def decouple(self, loop: LearntMachineUser) -> None:
        """Give ``loop`` (the current controller) the learnt machine for its per-speed
        model and decoupling: the model's λ_m and L_q replaced by the estimates whenever
        either has moved by more than ``RELEARN`` from what it was last given (the
        first time at once: the model's values)."""
        self._loop = loop
        self._give(self.estimator.machine)

    @property
    def estimate(self) -> tuple[float, float]:
        return self.estimator.lambda_m, self.estimator.L_q

    def reset(self) -> None:
        """Back to the model's values (a board's start)."""
        self.estimator.reset()
        self._comp_next = (0.0, 0.0)
        self._give(self.estimator.machine)

    def _give(self, machine: MachineParams) -> None:
        self._given = machine
        if self._loop is not None:
            self._loop.use_machine(machine)

    def _renew_loop(self) -> None:
        learnt = relearnt(self.estimate, self._given, self.estimator.machine)
        if learnt is not None:
            self._give(learnt)

    def restart(self) -> None:
        """After a trip: the machine is the one learnt, the filters start again (what
        they held is from before the gates went off)."""
        est = self.estimator
        learnt = (est.lambda_m, est.L_q, est.psi)
        est.reset()
        est.lambda_m, est.L_q, est.psi = learnt
        self._comp_next = (0.0, 0.0)  # the loop restarts from a duty without one

    def update(
        self, i_dq: tuple[float, float], v_dc: float, d_dq: tuple[float, float], omega_r: float
    ) -> None:
        comp = (0.0, 0.0)
        loop = self._loop
        if loop is not None:  # the compensation held in d_dq (0 without one)
            comp = loop.compensation
            if loop.delay:
                comp, self._comp_next = self._comp_next, comp
        half = 0.5 * v_dc
        if not math.isfinite(half * omega_r + i_dq[0] + i_dq[1] + d_dq[0] + d_dq[1]):
            return  # a non-finite sample would poison the filters: nothing learnt
        d_d, d_q = d_dq[0] - comp[0], d_dq[1] - comp[1]  # the voltage the machine received
        updated = self.estimator.update(i_dq, (d_d * half, d_q * half), omega_r, self.T_s)
        if updated and self._loop is not None:
            self._renew_loop()
