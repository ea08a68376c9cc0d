"""Static optimum of the generator (eq. optstatic), solved globally.

    min  i_d² + i_q²
    s.t. power balance  (see below)
         i_d² + i_q² ≤ I_peak²                                  (current circle)
         (ω_r L_q i_q)² + (ω_r L_d i_d + ω_r λ_m)² ≤ (v_dc/2)²  (voltage ellipse)

Power balance: with ``include_rs=False`` it is the paper's P_e = -power (r_s neglected);
with ``include_rs=True`` the power delivered to the DC node after copper loss,
-P_e - (3/2) r_s |i|² = power. The voltage ellipse is the paper's (r_s neglected) in both
modes, as in the NMPC, so that the NMPC's steady state equals this optimum (Prop. 3).

The problem is nonconvex (the equality is a hyperbola, or a conic with r_s): a local NLP
started at one point can land on the wrong branch. We solve it globally as a
one-dimensional problem: for each i_d the power balance gives i_q in closed form (one root,
or the two roots of a quadratic with r_s); a dense grid over i_d ∈ [-I_peak, I_peak] on
every branch brackets every local minimum of |i|² and every point where a constraint
starts to bind, and each bracket is refined by bisection to machine precision: a
minimum as the zero of d|i|²/di_d (closed form along the branch), a constraint's edge as
the zero of its slack. The best candidate is the global optimum, up to features narrower
than the grid step (I_peak / 2000), which this smooth problem has not.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from pmsg_nmpc.errors import InfeasibleOperatingPoint, ParameterError
from pmsg_nmpc.params import MachineParams, is_number
from pmsg_nmpc.plant.machine import voltage_magnitude

_GRID = 4001  # i_d grid points over [-I_peak, I_peak]: step I_peak/2000 (0.2 A for 400 A)
_TOL = 1e-6  # relative slack (of the limit) under which a constraint counts as binding


@dataclass(frozen=True)
class OptimalPoint:
    """Minimum-current operating point.

    Attributes
    ----------
    i_d, i_q : float
        dq currents (A), motor convention (i_q < 0 generating).
    i_abs : float
        Current magnitude |i_dq| = phase-current peak (A).
    v_abs : float
        Stator-voltage magnitude |v_dq| (V) from the steady-state model with r_s
        neglected (the ellipse's left side).
    binding : str
        "none", "voltage" or "current": the limit that binds ("voltage" also when both do).
    """

    i_d: float
    i_q: float
    i_abs: float
    v_abs: float
    binding: str


@dataclass(frozen=True)
class _Problem:
    m: MachineParams
    omega_r: float
    power: float
    v_dc: float
    include_rs: bool

    @property
    def r(self) -> float:
        return self.m.r_s if self.include_rs else 0.0

    def i_q_branches(self, i_d: np.ndarray) -> list[np.ndarray]:
        """i_q on each branch of the power balance (NaN where the branch has no point).

        a i_q² + b i_q + c = 0 with a = 1.5 r, b = 1.5 ω (λ + (L_d - L_q) i_d),
        c = 1.5 r i_d² + power. With r = 0 the single root is -c/b.
        """
        a = 1.5 * self.r
        b = 1.5 * self.omega_r * (self.m.lambda_m + (self.m.L_d - self.m.L_q) * i_d)
        c = 1.5 * self.r * i_d**2 + self.power
        with np.errstate(divide="ignore", invalid="ignore"):
            if a == 0.0:
                return [np.where(b != 0.0, -c / b, np.nan)]
            disc = b**2 - 4.0 * a * c
            sq = np.sqrt(np.where(disc >= 0.0, disc, np.nan))
            big = (-b - np.copysign(sq, b)) / (2.0 * a)  # numerically stable pair
            small = c / (a * big)
            return [small, big]

    def i_q_on(self, branch: int, i_d: float) -> float:
        return float(self.i_q_branches(np.array([i_d]))[branch][0])

    def objective_slope(self, branch: int, i_d: float) -> float:
        """d(i_d² + i_q²)/di_d / 2 along the branch: i_d + i_q di_q/di_d, with di_q/di_d
        from differentiating the power balance, -(b' i_q + c') / (2 a i_q + b)."""
        i_q = self.i_q_on(branch, i_d)
        a = 1.5 * self.r
        b = 1.5 * self.omega_r * (self.m.lambda_m + (self.m.L_d - self.m.L_q) * i_d)
        db = 1.5 * self.omega_r * (self.m.L_d - self.m.L_q)
        dc = 3.0 * self.r * i_d
        return i_d - i_q * (db * i_q + dc) / (2.0 * a * i_q + b)

    def current_slack(self, i_d, i_q):
        """I_peak² - |i|² (A²); ≥ 0 inside the circle."""
        return self.m.i_peak**2 - (i_d**2 + i_q**2)

    def voltage_slack(self, i_d, i_q):
        """(v_dc/2)² - |v|² (V²); ≥ 0 inside the ellipse."""
        w = self.omega_r
        return (0.5 * self.v_dc) ** 2 - (
            (w * self.m.L_q * i_q) ** 2 + (w * (self.m.L_d * i_d + self.m.lambda_m)) ** 2
        )


def _bisect(below: Callable[[float], bool], lo: float, hi: float) -> float:
    """The end ``lo`` of a bracket [lo, hi] (either order) on which ``below`` turns from
    True to False, halved down to adjacent floats."""
    while True:
        mid = 0.5 * (lo + hi)
        if mid in (lo, hi):
            return lo
        if below(mid):
            lo = mid
        else:
            hi = mid


def _candidates(problem: _Problem, grid: np.ndarray) -> list[tuple[float, float]]:
    """All local minima of |i|² on the feasible part of every branch over an i_d grid."""
    found: list[tuple[float, float]] = []
    for branch, i_q in enumerate(problem.i_q_branches(grid)):
        obj = grid**2 + i_q**2
        feasible = (problem.current_slack(grid, i_q) >= 0) & (problem.voltage_slack(grid, i_q) >= 0)
        feasible &= np.isfinite(i_q)

        def iq(x: float, branch: int = branch) -> float:
            return problem.i_q_on(branch, x)

        def falling(x: float, branch: int = branch) -> bool:
            return problem.objective_slope(branch, x) < 0

        for j in np.flatnonzero(feasible):
            left_ok = j > 0 and feasible[j - 1]
            right_ok = j < len(grid) - 1 and feasible[j + 1]
            # Interior local minimum of |i|² along the branch.
            if left_ok and right_ok and obj[j] <= obj[j - 1] and obj[j] <= obj[j + 1]:
                # |i|² falls, then rises: the zero of its slope, from below
                x = _bisect(falling, float(grid[j - 1]), float(grid[j + 1]))
                found.append((x, iq(x)))
            # Edges of the feasible set: a constraint starts to bind between j and j±1.
            for k, ok in ((j - 1, left_ok), (j + 1, right_ok)):
                if ok or not 0 <= k < len(grid) or not np.isfinite(i_q[k]):
                    found.append((float(grid[j]), float(i_q[j])))
                    continue
                for slack in (problem.current_slack, problem.voltage_slack):
                    if slack(grid[k], i_q[k]) < 0:
                        # the last feasible point towards k (a NaN slack counts as not)
                        def inside(x: float, slack: Callable[..., float] = slack) -> bool:
                            return bool(slack(x, iq(x)) >= 0)

                        x = _bisect(inside, float(grid[j]), float(grid[k]))
                        y = iq(x)
                        # Keep only if the other constraint holds there too.
                        if (
                            problem.current_slack(x, y) >= -1e-6
                            and problem.voltage_slack(x, y) >= -1e-3
                        ):
                            found.append((float(x), float(y)))
    return found


def max_deliverable_power(
    machine: MachineParams, speed_rpm: float, v_dc: float, include_rs: bool = False
) -> float:
    """Largest power (W) deliverable to the DC node within the current and voltage limits."""
    check_operating_inputs(machine, speed_rpm, v_dc)
    return _max_power_point(machine, speed_rpm, v_dc, include_rs)[0]


def check_operating_inputs(
    machine: MachineParams, speed_rpm: float, v_dc: float, power: float = 0.0
) -> None:
    """ParameterError unless 0 < speed ≤ n_max (rpm), v_dc > 0 (V) and the power (W) are
    finite numbers."""
    # (1 + 1e-9): a speed of exactly n_max survives the round trip through ω_r.
    if not (is_number(speed_rpm) and 0 < speed_rpm <= machine.n_max_rpm * (1 + 1e-9)):
        raise ParameterError(
            f"speed_rpm = {speed_rpm!r}: must be in (0, {machine.n_max_rpm:g}] rpm "
            "(the machine's n_max_rpm)"
        )
    if not (is_number(v_dc) and v_dc > 0):
        raise ParameterError(f"v_dc = {v_dc!r}: must be a positive finite number (V)")
    if not is_number(power):
        raise ParameterError(f"power = {power!r}: must be a finite number (W)")


def _max_power_point(
    machine: MachineParams, speed_rpm: float, v_dc: float, include_rs: bool
) -> tuple[float, float, float]:
    """(largest deliverable power (W), i_d, i_q at it).

    The delivered power is maximised over the feasible set E (circle ∩ ellipse). E is
    sampled densely in polar coordinates (radius and angle, boundary included) and the best
    sample is polished with a local constrained solve (SLSQP) started from it.
    """
    from scipy.optimize import minimize  # ≈ 0.4 s to import: only when used

    m = machine
    w = m.omega_r(speed_rpm)
    r = m.r_s if include_rs else 0.0
    radius = np.linspace(0.0, m.i_peak, 401)[:, None]
    angle = np.linspace(-np.pi, np.pi, 1441)[None, :]
    i_d = radius * np.cos(angle)
    i_q = radius * np.sin(angle)
    problem = _Problem(m, w, 0.0, v_dc, include_rs)

    def delivered(i_d, i_q):
        return -1.5 * w * (m.lambda_m * i_q + (m.L_d - m.L_q) * i_d * i_q) - 1.5 * r * (
            i_d**2 + i_q**2
        )

    ok = (problem.voltage_slack(i_d, i_q) >= 0) & (problem.current_slack(i_d, i_q) >= -1e-9)
    if not ok.any():
        return 0.0, 0.0, 0.0
    values = np.where(ok, delivered(i_d, i_q), -np.inf)
    j = np.unravel_index(np.argmax(values), values.shape)
    best = (float(values[j]), float(i_d[j]), float(i_q[j]))
    # Polish the best sample with a local constrained solve started from it.
    res = minimize(
        lambda z: -delivered(z[0], z[1]) / 1e3,
        x0=[float(i_d[j]), float(i_q[j])],
        method="SLSQP",
        constraints=[
            {"type": "ineq", "fun": lambda z: problem.current_slack(z[0], z[1]) / m.i_peak**2},
            {"type": "ineq", "fun": lambda z: problem.voltage_slack(z[0], z[1]) / v_dc**2},
        ],
        options={"ftol": 1e-12, "maxiter": 200},
    )
    z = res.x
    if problem.current_slack(*z) >= -1e-6 and problem.voltage_slack(*z) >= -1e-3:
        best = max(best, (float(delivered(*z)), float(z[0]), float(z[1])))
    return best


def optimal_currents(
    machine: MachineParams,
    speed_rpm: float,
    power: float,
    v_dc: float,
    include_rs: bool = False,
) -> OptimalPoint:
    """Minimum-current dq currents that deliver ``power`` to the DC bus (eq. optstatic).

    Parameters
    ----------
    machine : MachineParams
        The machine.
    speed_rpm : float
        Mechanical speed (rpm), > 0.
    power : float
        Positive power delivered to the DC node (W).
    v_dc : float
        Bus voltage (V) that sets the voltage ellipse (v_dc/2 peak phase voltage).
    include_rs : bool
        If True the power is what reaches the DC node after the copper loss.

    Raises
    ------
    ParameterError
        If the speed is not in (0, n_max], v_dc not positive or a value not finite.
    InfeasibleOperatingPoint
        If no point of the power curve lies in the current circle and the voltage
        ellipse; its message states the largest deliverable power.
    """
    check_operating_inputs(machine, speed_rpm, v_dc, power)
    m = machine
    w = m.omega_r(speed_rpm)
    problem = _Problem(m, w, float(power), float(v_dc), include_rs)
    found = _candidates(problem, np.linspace(-m.i_peak, m.i_peak, _GRID))
    if not found:
        # Just below the largest power the feasible arc can be narrower than the grid
        # step: search again finely around the point where that maximum is reached.
        p_max, i_d_max, _ = _max_power_point(m, speed_rpm, v_dc, include_rs)
        if power <= p_max:
            step = 2 * m.i_peak / (_GRID - 1)
            found = _candidates(problem, np.linspace(i_d_max - 2 * step, i_d_max + 2 * step, _GRID))
    if not found:
        raise InfeasibleOperatingPoint(speed_rpm, power, v_dc, p_max)
    i_d, i_q = min(found, key=lambda c: c[0] ** 2 + c[1] ** 2)
    if problem.voltage_slack(i_d, i_q) <= _TOL * (0.5 * v_dc) ** 2:
        binding = "voltage"
    elif problem.current_slack(i_d, i_q) <= _TOL * m.i_peak**2:
        binding = "current"
    else:
        binding = "none"
    return OptimalPoint(
        i_d=i_d,
        i_q=i_q,
        i_abs=math.hypot(i_d, i_q),
        v_abs=float(voltage_magnitude(i_d, i_q, w, m)),
        binding=binding,
    )


# Relative back-offs from the largest deliverable power, tried in turn: just below it
# the feasible arc of the power curve shrinks to a point the solver's grid may miss.
_BACKOFFS = (1e-9, 1e-7, 1e-5, 1e-3)


def deliverable_optimum(
    machine: MachineParams,
    speed_rpm: float,
    power: float,
    v_dc: float,
    include_rs: bool = True,
) -> tuple[OptimalPoint, float] | None:
    """The optimum for ``power`` (W), or just below the largest deliverable power.

    Returns (point, delivered power (W)): the power itself when it can be delivered,
    else the largest deliverable power backed off by 1e-9 relative (more if needed).
    None when nothing is deliverable (e.g. v_dc below the back-emf). The one policy of
    the NMPC's static-optimum fallback and the ``pi-mtpa`` allocation.
    """
    try:
        return optimal_currents(machine, speed_rpm, power, v_dc, include_rs), power
    except InfeasibleOperatingPoint as exc:
        p_max = exc.max_power
    for backoff in _BACKOFFS:
        target = p_max * (1.0 - backoff)
        try:
            return optimal_currents(machine, speed_rpm, target, v_dc, include_rs), target
        except InfeasibleOperatingPoint:
            continue
    return None
