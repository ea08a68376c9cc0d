"""The embedded NMPC solver (native/embedded_nmpc.c, backend "embedded") against the
codegen backend and against its own derivatives: its SQP converges to the codegen
solutions, and its real-time iteration (the board's scheme, one QP per call) keeps the
closed loop close to the converged one, every applied input within the limits."""

from __future__ import annotations

import ctypes
import math
from dataclasses import replace

import numpy as np
import pytest

from pmsg_nmpc.analysis.solver_benchmark import CASES, _Recorder
from pmsg_nmpc.control.nmpc import embedded
from pmsg_nmpc.control.nmpc.controller import Nmpc
from pmsg_nmpc.control.nmpc.formulation import TUNED, NmpcParams, build_problem
from pmsg_nmpc.params import BusParams, bmw_i3
from pmsg_nmpc.plant.loads import ConstantPowerLoad, LoadProfile
from pmsg_nmpc.sim.loop import run_reduced_loop

MACHINE, BUS = bmw_i3(), BusParams()


def _hooked_solver(params: NmpcParams, monkeypatch: pytest.MonkeyPatch):
    monkeypatch.setattr(embedded, "CFLAGS", (*embedded.CFLAGS, "-DENMPC_TEST_HOOKS"))
    solver = embedded.EmbeddedSolver(build_problem(MACHINE, BUS, params), params)
    fn = solver._lib.enmpc_debug_linearize
    fn.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int] + [ctypes.c_void_p] * 4
    return solver, fn


@pytest.mark.parametrize("lag", [0.0, 66.6e-6])
@pytest.mark.parametrize("with_multipliers", [False, True])
def test_exact_hessian_is_the_derivative_of_the_gradient(lag, with_multipliers, monkeypatch):
    # The SQP's exact Hessian (dynamics' second derivatives through the adjoint, the
    # rows' curvature) against central differences of its Lagrangian gradient, at a
    # point away from the solution with the low point below v* (the lag's term active).
    params = NmpcParams(current_lag=lag)
    solver, fn = _hooked_solver(params, monkeypatch)
    rng = np.random.default_rng(1)
    p = np.array([530.0, 0.01, 100.0, MACHINE.omega_r(7000), 1.0, -60.0, -130.0, 0.0, 0.0])
    z = np.concatenate([np.tile([-80.0, -150.0], 10) + rng.normal(0, 10, 20), rng.random(10)])
    mu = rng.random(40) if with_multipliers else np.zeros(40)

    def linearize(z, mode):
        f, g, h = ctypes.c_double(), np.zeros(30), np.zeros((30, 30))
        data = (p.ctypes.data, z.ctypes.data, mu.ctypes.data)
        out = (ctypes.byref(f), g.ctypes.data, h.ctypes.data)
        fn(ctypes.addressof(solver.params), *data, mode, ctypes.addressof(solver._work), *out)
        return f.value, g, h

    f, g, h = linearize(z, 2)
    step = 1e-5
    fd_grad, fd_hess = np.zeros(30), np.zeros((30, 30))
    for i in range(30):
        up, down = z.copy(), z.copy()
        up[i] += step
        down[i] -= step
        (f_up, g_up, _), (f_down, g_down, _) = linearize(up, 0), linearize(down, 0)
        fd_grad[i] = (f_up - f_down) / (2 * step)
        fd_hess[:, i] = (g_up - g_down) / (2 * step)
    if not with_multipliers:  # the Lagrangian gradient is the cost's
        # central differences of a cost of ~1e4: rounding ~1e-16 * 1e4 / 1e-5
        assert np.abs(fd_grad - g).max() < 1e-5 * np.abs(g).max()
    # truncation O(step²) and rounding of the gradient: 1e-7 of the largest entry
    assert np.abs(fd_hess - h).max() < 1e-7 * np.abs(h).max()


@pytest.mark.parametrize("lag", [0.0, 66.6e-6])
def test_the_qp_step_is_the_kkt_point_of_its_qp(lag, monkeypatch):
    # The QP solver (on H^-1, its rows' H^-1 a_i from the sensitivity chain, the slack
    # bounds' structural zeros skipped) against the KKT conditions of the QP it was given,
    # checked in numpy from that QP's own data: at 11000 rpm (the voltage ellipse binds)
    # from random points, multipliers and slacks (some zero: their bounds start in the
    # set), v_dc across and beyond the bus bounds (bus rows with their slacks and
    # bounds). Each point is solved with a new Hessian, then a nearby one on the inverse
    # the first left (the real-time iteration's kept factor). The QP stops at violations
    # of 1e4 eps on its scaled rows; measured: rows and complementarity within 2e-13 of
    # their norms, stationarity 2e-16 relative (H^-1's condition number is 10-25 here).
    # 1e-9 bounds them with a wide margin; a wrong Gram entry or row of H^-1 fails it
    # (tried: a slack entry of the Gram halved, a column of the sensitivity chain left out).
    params = NmpcParams(current_lag=lag)
    solver, _ = _hooked_solver(params, monkeypatch)
    fn = solver._lib.enmpc_debug_qp
    fn.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int] + [ctypes.c_void_p] * 7
    rng = np.random.default_rng(3)
    omega = MACHINE.omega_r(11000)
    solved = active_bus = 0
    h = np.zeros((30, 30))
    for _ in range(40):
        v_dc = rng.uniform(400.0, 690.0)  # the bus bounds: 420 and 670 V
        p = np.array([v_dc, 0.01, rng.uniform(0, 400), omega, 1.0, -150.0, -200.0, 0.0, 0.0])
        z = np.concatenate(
            [np.tile([-150.0, -200.0], 10) + rng.normal(0, 40, 20), rng.uniform(0, 2, 10)]
        )
        z[20:][rng.random(10) < 0.5] = 0.0
        mu = rng.uniform(0, 1, 40) * (rng.random(40) < 0.5)
        for kept in (0, 1):
            if kept:
                z = z + rng.normal(0, 2, 30) * np.r_[np.ones(20), np.zeros(10)]
            g, a, c = np.zeros(30), np.zeros((40, 30)), np.zeros(40)
            dz, mu_qp = np.zeros(30), np.zeros(40)
            ptrs = (p.ctypes.data, z.ctypes.data, mu.ctypes.data, kept)
            outs = (h.ctypes.data, g.ctypes.data, a.ctypes.data, c.ctypes.data)
            rc = fn(ctypes.addressof(solver.params), *ptrs, ctypes.addressof(solver._work),
                    *outs, dz.ctypes.data, mu_qp.ctypes.data)  # fmt: skip
            if rc != 1:  # cut by its bound, or (linearised rows) infeasible: not judged
                break
            solved += 1
            norm = np.linalg.norm(a, axis=1)
            rows = a @ dz + c
            assert np.all(mu_qp >= 0.0)
            assert np.all(rows <= 1e-9 * norm)  # feasible
            assert np.all(np.abs(mu_qp * rows) <= 1e-9 * norm * (1.0 + mu_qp))  # complementary
            stationarity = h @ dz + g + a.T @ mu_qp
            scale = max(np.abs(g).max(), np.abs(a.T @ mu_qp).max(), np.abs(h @ dz).max())
            assert np.abs(stationarity).max() <= 1e-9 * scale
            active_bus += int(np.any(mu_qp[20:30] > 0))
    # most points solve, both ways, some with a bus row active
    assert solved >= 60 and active_bus >= 5, (solved, active_bus)


def _replay_pair(params: NmpcParams, case: tuple[float, tuple[float, float]], steps: int = 40):
    """The closed loop driven by codegen; the embedded solver's SQP (iterations to tol,
    not the real-time iteration) replays its measurements."""
    reference = Nmpc(MACHINE, BUS, replace(params, backend="codegen"))
    other = Nmpc(MACHINE, BUS, replace(params, backend="embedded"))
    other.backend = embedded.EmbeddedBackend(other.problem, other.params, rti=False)
    other.reset()
    speed, powers = case
    before, after = (ConstantPowerLoad.from_bus_power(power, BUS) for power in powers)
    load = LoadProfile.step(before, after, (steps // 2) * params.T_s)
    recorder = _Recorder(reference)
    run_reduced_loop(recorder, MACHINE, BUS, speed, load, steps * params.T_s)
    rows = []
    for meas, ref in zip(recorder.measurements, recorder.rows, strict=True):
        i_d, i_q, st = other.step(*meas)
        rows.append((ref, (i_d, i_q, st)))
    return rows


@pytest.mark.parametrize("tuned", [False, True], ids=["paper", "tuned"])
@pytest.mark.parametrize("case", CASES, ids=["case1", "case2"])
def test_embedded_gives_the_codegen_solutions(case, tuned):
    # Both solve the same NLP to tol = 1e-6 (KKT residuals); each is within ~1e-5 A of
    # IPOPT, so 1e-4 A bounds their difference with a margin of 5. Every step must
    # converge (no deadline in simulations) and both must agree on every step.
    params = NmpcParams()
    if tuned:
        params = replace(params, current_lag=66.6e-6, **TUNED)
    rows = _replay_pair(params, case)
    for (ref_d, ref_q, _, _, ref_ok, ref_early, _), (i_d, i_q, st) in rows:
        assert st.status == "Solve_Succeeded", st
        assert ref_ok and not ref_early
        assert abs(i_d - ref_d) < 1e-4 and abs(i_q - ref_q) < 1e-4


def _applicable(u, p) -> bool:
    """u within the current circle and the voltage ellipse at the measured v_dc (the
    solver's relative tolerance, 1e-6)."""
    m = MACHINE
    flux = (m.L_q * u[1]) ** 2 + (m.L_d * u[0] + m.lambda_m) ** 2
    reach = 0.5 * p[0]
    in_circle = u[0] ** 2 + u[1] ** 2 <= m.i_peak**2 * (1 + 1e-6)
    return in_circle and (p[4] * p[3]) ** 2 * flux <= reach**2 * (1 + 1e-6)


@pytest.mark.parametrize("tuned", [False, True], ids=["paper", "tuned"])
@pytest.mark.parametrize("case", CASES, ids=["case1", "case2"])
def test_real_time_iteration_stays_close_to_the_converged_loop(case, tuned):
    # Each backend drives its own closed loop (reduced model, both cold at t = 0, the
    # load step at 10 ms). From the load step on, measured: the dips 0.1-0.4 V apart, the
    # references at most 6.8 A apart (the first steps after the step, while the
    # iteration catches up) and 0.04 A apart over the last 10 ms. The bounds are those
    # with a margin: 1 V, 10 A, 0.1 A. (The cold start itself differs more: the real-time
    # iteration starts from its own guess, codegen from the static optimum.)
    params = NmpcParams()
    if tuned:
        params = replace(params, current_lag=66.6e-6, **TUNED)
    speed, powers = case
    before, after = (ConstantPowerLoad.from_bus_power(power, BUS) for power in powers)
    load = LoadProfile.step(before, after, 20 * params.T_s)
    runs = {}
    for backend in ("codegen", "embedded"):
        nmpc = Nmpc(MACHINE, BUS, replace(params, backend=backend))
        runs[backend] = run_reduced_loop(nmpc, MACHINE, BUS, speed, load, 80 * params.T_s)
    ref, rti = runs["codegen"], runs["embedded"]
    assert all(s.applied == "solution" and s.iterations == 1 for s in rti.stats)
    step = 20
    assert abs(ref.v_dc[step:].min() - rti.v_dc[step:].min()) < 1.0
    du = np.maximum(np.abs(ref.i_d_ref - rti.i_d_ref), np.abs(ref.i_q_ref - rti.i_q_ref))
    assert du[step:].max() < 10.0 and du[-20:].max() < 0.1
    omega = MACHINE.omega_r(speed)
    for k in range(len(rti.t)):
        p = (rti.v_dc[k], 0.0, 0.0, omega, 1.0)
        assert _applicable((rti.i_d_ref[k], rti.i_q_ref[k]), p)


def test_a_qp_cut_by_its_bound_applies_a_feasible_input_and_continues_its_working_set():
    # Case 2's step to 81 kW from the 34 kW plan: the QP needs several active-set changes
    # (beyond the ellipse rows it starts with). Allowed one change per call, each call
    # that is cut returns its start with u_0 in the limits and hands its working set to
    # the next call, which continues it: within a few calls a QP completes.
    params = NmpcParams()
    problem = build_problem(MACHINE, BUS, params)
    solver = embedded.EmbeddedSolver(problem, params)
    solver.params.max_qp_iter = 2  # one change, then the check
    omega = MACHINE.omega_r(8000)
    i_before = ConstantPowerLoad.from_bus_power(34e3, BUS).current(540.0)
    i_after = ConstantPowerLoad.from_bus_power(81e3, BUS).current(540.0)
    solver.p[:] = (540.0, 0.0, i_before, omega, 1.0, 0.0, 0.0, 0.0, 0.0)
    solver.inputs[0][:] = problem.initial_guess(540.0, 0.0, (0.0, -80.0))
    into, warm = 0, None
    for _ in range(40):  # settle on the 34 kW plan
        solver(into, warm)
        into, warm = 1 - into, into
    solver.p[2] = i_after
    cut = []
    for _ in range(12):
        status, _ = solver(into, warm)
        u = solver.outputs[into][0][:2]
        assert status in (embedded.CONVERGED, embedded.MAX_ITER)
        assert _applicable(u, solver.p)
        cut.append(solver.stats.qp_cut)
        into, warm = 1 - into, into
    assert 1 in cut and 0 in cut[cut.index(1) :]  # cut, then a QP completes


def test_non_finite_parameters_are_a_failed_solve_not_an_exception():
    params = replace(NmpcParams(), backend="embedded")
    nmpc = Nmpc(MACHINE, BUS, params)
    omega = MACHINE.omega_r(7000)
    nmpc.step(540.0, 100.0, omega)
    backend = nmpc.backend
    for bad in (math.nan, math.inf, -math.inf):
        for k in range(4):
            p = [540.0, 0.0, 100.0, omega, 1.0, -60.0, -130.0]
            p[k] = bad
            out = backend.solve(None, (*p, 0.0, 0.0))
            assert not out.success and out.status == "Not_Finite"
    i_d, i_q, st = nmpc.step(math.nan, 100.0, omega)
    assert st.fallback and math.isfinite(i_d + i_q)


def test_limit_pulls_an_input_into_the_circle_and_the_ellipse():
    params = NmpcParams()
    solver = embedded.EmbeddedSolver(build_problem(MACHINE, BUS, params), params)
    lib = solver._lib
    lib.enmpc_limit.argtypes = [ctypes.c_void_p] * 3
    lib.enmpc_applicable.argtypes = [ctypes.c_void_p] * 3 + [ctypes.c_double]
    omega = MACHINE.omega_r(8000)
    p = np.array([540.0, 0.0, 150.0, omega, 1.0, 0.0, 0.0, 0.0, 0.0])
    rng = np.random.default_rng(3)
    for _ in range(200):
        u = rng.uniform(-600, 600, 2)
        inside = lib.enmpc_applicable(ctypes.addressof(solver.params), p.ctypes.data,
                                      u.ctypes.data, 0.0)  # fmt: skip
        before = u.copy()
        assert lib.enmpc_limit(ctypes.addressof(solver.params), p.ctypes.data, u.ctypes.data)
        assert lib.enmpc_applicable(ctypes.addressof(solver.params), p.ctypes.data,
                                    u.ctypes.data, 1e-9)  # fmt: skip
        if inside:
            assert np.array_equal(u, before)
