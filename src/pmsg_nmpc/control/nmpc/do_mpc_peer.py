"""The same NMPC built with do-mpc, a peer for the solver benchmark (extra ``[bench]``).

do-mpc gets the same discrete model, cost and constraints. Its v_dc bounds are hard
(do-mpc's soft constraints are formulated differently); they are set on the stages and,
since do-mpc does not apply ``bounds`` to the terminal state, as terminal bounds too. In
the benchmark loop the plans' tails reach V_min; the exact penalty of our formulation
keeps the slacks at zero there, so both problems have the same solution.
"""

from __future__ import annotations

import time

import numpy as np

from pmsg_nmpc.control.nmpc.formulation import NmpcParams
from pmsg_nmpc.control.outer import OuterStats
from pmsg_nmpc.params import BusParams, MachineParams
from pmsg_nmpc.plant.bus import reduced_bus_derivative


class DoMpcController:
    """The same NMPC built with do-mpc (discrete model, IPOPT), with the outer face.

    ``step(v_dc, i_L, omega_r)`` like every outer controller; it owns its integral state
    e_int, integrated after each step as the NMPC does.
    """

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
        self.T_s = params.T_s
        self._v_ref = bus.v_ref
        self.reset()

    def reset(self) -> None:
        """Start again from e_int = 0 with do-mpc's initial guess."""
        self.e_int = 0.0
        self._started = False

    def step(self, v_dc: float, i_L: float, omega_r: float) -> tuple[float, float, OuterStats]:
        """Current references (A) for the measured v_dc (V), i_L (A) and ω_r (rad/s)."""
        e_int = self.e_int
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
        solver = self._mpc.solver_stats
        self.e_int += self.T_s * (self._v_ref - v_dc)
        success = bool(solver.get("success", False))
        stats = OuterStats(
            solve_time_us=(t1 - t0) * 1e-3,
            iterations=int(solver.get("iter_count", -1)),
            status=str(solver.get("return_status", "")),
            fallback=not success,
            e_int=self.e_int,
        )
        return float(u[0, 0]), float(u[1, 0]), stats
