"""Benchmark of the NMPC backends (and do-mpc + IPOPT) on one closed loop.

The loop: the reduced model as plant (``run_reduced_loop``), 7000 rpm, a constant-power
load of 43.5 kW stepping to 62.25 kW halfway (powers are the total DC power at v_ref,
bleeder included). The plant is driven by the ``ipopt`` reference and its measurements
are recorded; every other backend then replays the *same* measurements, warm-started
from its own previous solution, so the solvers face identical problems and |Δu| against
IPOPT is the solver difference.

do-mpc (optional extra ``[bench]``) gets the same discrete model, cost and constraints.
Its v_dc bounds are hard (do-mpc's soft constraints are formulated differently); they are
set on the stages and, since do-mpc does not apply ``bounds`` to the terminal state, as
terminal bounds too. In this loop the plans' tails reach V_min; the exact penalty of our
formulation keeps the slacks at zero there, so both problems have the same solution.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, replace

import numpy as np

from pmsg_nmpc.control.nmpc.controller import Nmpc
from pmsg_nmpc.control.nmpc.formulation import NmpcParams
from pmsg_nmpc.params import BusParams, MachineParams, bmw_i3
from pmsg_nmpc.plant.loads import ConstantPowerLoad, LoadProfile
from pmsg_nmpc.plant.reduced import reduced_bus_derivative, run_reduced_loop


@dataclass(frozen=True)
class BackendTiming:
    """Timing and accuracy of one backend over the benchmark loop.

    Attributes
    ----------
    backend : str
        Backend name ("ipopt", "sqp", "codegen", "do-mpc").
    median_us, p99_us, max_us : float
        Solve time per step (µs): median, 99th percentile, maximum.
    iterations_median, iterations_max : float
        Solver iterations per step.
    max_du_A : float
        Largest |u - u_ipopt|_∞ over the run (A).
    failures : int
        Steps whose solve did not succeed.
    """

    backend: str
    median_us: float
    p99_us: float
    max_us: float
    iterations_median: float
    iterations_max: int
    max_du_A: float
    failures: int


class DoMpcController:
    """The same NMPC built with do-mpc (discrete model, IPOPT), with the ``step`` face."""

    name = "do-mpc"

    def __init__(self, machine: MachineParams, bus: BusParams, params: NmpcParams) -> None:
        import do_mpc  # optional: the [bench] extra

        m = machine
        model = do_mpc.model.Model("discrete")
        v = model.set_variable("_x", "v_dc")
        e = model.set_variable("_x", "e_int")
        i_d = model.set_variable("_u", "i_d")
        i_q = model.set_variable("_u", "i_q")
        i_load = model.set_variable("_tvp", "i_L")
        omega_r = model.set_variable("_tvp", "omega_r")
        dv = reduced_bus_derivative(v, i_d, i_q, omega_r, i_load, m, bus)
        model.set_rhs("v_dc", v + params.T_s * dv)
        model.set_rhs("e_int", e + params.T_s * (bus.v_ref - v))
        model.setup()

        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = params.N
        mpc.settings.t_step = params.T_s
        mpc.settings.store_full_solution = False
        mpc.settings.use_terminal_bounds = True
        mpc.settings.nlpsol_opts = {
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.tol": params.ipopt_tol,
            "ipopt.constr_viol_tol": params.ipopt_tol,
            "print_time": False,
        }
        mpc.settings.supress_ipopt_output()
        q_v, q_e = params.Q_diag
        r_d, r_q = params.R_diag
        state_cost = q_v * (v - bus.v_ref) ** 2 + q_e * e**2
        mpc.set_objective(mterm=state_cost, lterm=state_cost + r_d * i_d**2 + r_q * i_q**2)
        mpc.set_rterm(i_d=0.0, i_q=0.0)
        mpc.set_nl_cons("circle", (i_d**2 + i_q**2) / m.i_peak**2, ub=1.0)
        ellipse = (omega_r * m.L_q * i_q) ** 2 + (omega_r * (m.L_d * i_d + m.lambda_m)) ** 2
        mpc.set_nl_cons("ellipse", (ellipse - (0.5 * v) ** 2) / (0.5 * bus.v_ref) ** 2, ub=0.0)
        for bound, value in (("lower", bus.v_min), ("upper", bus.v_max)):
            mpc.bounds[bound, "_x", "v_dc"] = value
            mpc.terminal_bounds[bound, "v_dc"] = value
        template = mpc.get_tvp_template()
        self._template = template

        def tvp_fun(_t: float):
            return template

        mpc.set_tvp_fun(tvp_fun)
        mpc.setup()
        self._mpc = mpc
        self._started = False

    def solve(self, v_dc: float, e_int: float, i_L: float, omega_r: float):
        """(i_d, i_q, solve time µs, iterations, success) at the measured state."""
        import time

        for k in range(len(self._template["_tvp"])):
            self._template["_tvp", k, "i_L"] = i_L
            self._template["_tvp", k, "omega_r"] = omega_r
        x0 = np.array([[v_dc], [e_int]])
        if not self._started:
            self._mpc.x0 = x0
            self._mpc.set_initial_guess()
            self._started = True
        t0 = time.perf_counter_ns()
        u = self._mpc.make_step(x0)
        t1 = time.perf_counter_ns()
        stats = self._mpc.solver_stats
        return (
            float(u[0, 0]),
            float(u[1, 0]),
            (t1 - t0) * 1e-3,
            int(stats.get("iter_count", -1)),
            bool(stats.get("success", False)),
        )


class _Recorder:
    """Passes the steps to a controller and records the measurements and its answers."""

    def __init__(self, controller: Nmpc) -> None:
        self.controller = controller
        self.measurements: list[tuple[float, float, float, float]] = []
        self.rows: list[tuple[float, float, float, int, bool]] = []

    def step(self, v_dc: float, e_int: float, i_L: float, omega_r: float):
        i_d, i_q, st = self.controller.step(v_dc, e_int, i_L, omega_r)
        self.measurements.append((v_dc, e_int, i_L, omega_r))
        self.rows.append((i_d, i_q, st.solve_time_us, st.iterations, not st.fallback))
        return i_d, i_q, st


def _replay(ctrl: object, measurements: list) -> list[tuple[float, float, float, int, bool]]:
    rows = []
    for meas in measurements:
        if isinstance(ctrl, Nmpc):
            i_d, i_q, st = ctrl.step(*meas)
            rows.append((i_d, i_q, st.solve_time_us, st.iterations, not st.fallback))
        else:
            rows.append(ctrl.solve(*meas))  # type: ignore[attr-defined]
    return rows


def benchmark_nmpc(
    steps: int = 40,
    machine: MachineParams | None = None,
    bus: BusParams | None = None,
    params: NmpcParams | None = None,
    include_do_mpc: bool = True,
    speed_rpm: float = 7000.0,
    powers: tuple[float, float] = (43.5e3, 62.25e3),
) -> list[BackendTiming]:
    """Run the benchmark loop (``steps`` outer steps, the load step at steps // 2).

    Returns one ``BackendTiming`` per backend: ipopt, sqp, codegen (its actual backend
    name is kept: without a compiler it is a second "sqp"), and do-mpc when importable
    and ``include_do_mpc``.
    """
    machine = machine or bmw_i3()
    bus = bus or BusParams()
    params = params or NmpcParams()
    reference = Nmpc(machine, bus, replace(params, backend="ipopt"))
    others: dict[str, object] = {}
    for name in ("sqp", "codegen"):
        ctrl = Nmpc(machine, bus, replace(params, backend=name))
        label = name if ctrl.backend_name == name else f"{name}->{ctrl.backend_name}"
        others[label] = ctrl
    if include_do_mpc:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # do-mpc warns about its optional features
                others["do-mpc"] = DoMpcController(machine, bus, params)
        except ImportError:
            pass
    bleeder = bus.v_ref**2 / bus.R
    before, after = (ConstantPowerLoad(p - bleeder) for p in powers)
    t_step = (steps // 2) * params.T_s
    load = LoadProfile.step(before, after, t_step)
    recorder = _Recorder(reference)
    run_reduced_loop(recorder, machine, bus, speed_rpm, load, steps * params.T_s, T_s=params.T_s)
    # Each backend replays the recorded measurements on its own (its warm-start chain
    # intact, its caches not evicted by the other solvers between its calls).
    records = {"ipopt": recorder.rows}
    records.update({name: _replay(ctrl, recorder.measurements) for name, ctrl in others.items()})
    ref = np.array([r[:2] for r in recorder.rows])
    results = []
    for name, rows in records.items():
        u = np.array([r[:2] for r in rows])
        t = np.array([r[2] for r in rows])
        it = np.array([r[3] for r in rows])
        ok = np.array([r[4] for r in rows])
        du = np.abs(u - ref).max() if len(rows) else math.nan
        results.append(
            BackendTiming(
                backend=name,
                median_us=float(np.median(t)),
                p99_us=float(np.percentile(t, 99)),
                max_us=float(t.max()),
                iterations_median=float(np.median(it)),
                iterations_max=int(it.max()),
                max_du_A=float(du),
                failures=int((~ok).sum()),
            )
        )
    return results


def median_ratio(results: list[BackendTiming], numerator: str, denominator: str) -> float:
    """Ratio of two backends' median solve times (NaN if one is missing)."""
    by_name = {r.backend: r.median_us for r in results}
    if numerator not in by_name or denominator not in by_name:
        return math.nan
    return by_name[numerator] / by_name[denominator]
