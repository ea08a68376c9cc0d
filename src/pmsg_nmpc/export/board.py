"""The exported controller as a board: the C library (ctypes) and the FMU (FMPy) behind
the face of the Python ``DriveController`` (``control.board.Board``).

C against Python is a swap of the board in the same simulation:

    run_with(scenario, CBoard(library, scenario))     # the exported C, one call per sample
    run_with(scenario, reference_board(scenario))     # the Python board it mirrors

Plant, sensors, pre-rolls, records and metrics are the simulator's for both. ``CBoard``
makes one ctypes call per sample (``ctrl_step``), ``FmuBoard`` one ``doStep``. The one
adapter is the pre-roll's (``preroll_outer``): the C NMPC alone (``ctrl_reset_outer``,
``ctrl_outer_step``) behind the outer controller's face, which the simulator runs on
its reduced model before ``start``.

A board must be given the scenario its library was exported from: the library bakes
the designed controller in and cannot tell.
"""

from __future__ import annotations

import ctypes
import math
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from pmsg_nmpc.control.board import BoardOutput, DriveController, StartState
from pmsg_nmpc.control.nmpc.backends import SolveOutcome, WarmStart
from pmsg_nmpc.control.nmpc.embedded import EmbeddedBackend
from pmsg_nmpc.control.nmpc.formulation import NmpcParams, NmpcProblem
from pmsg_nmpc.control.outer import OuterStats
from pmsg_nmpc.control.protection import Trip
from pmsg_nmpc.export.c_library import ExportError, check_exportable
from pmsg_nmpc.plant.sensors import Measurement
from pmsg_nmpc.sim.scenario import Scenario

# The C enumerations of ctrl.h, by value.
APPLIED = ("solution", "shifted_plan", "hold")
STATUS = (
    "Solve_Succeeded",
    "Maximum_Iterations_Exceeded",
    "Search_Direction_Becomes_Too_Small",
    "Evaluation_Failed",
    "not finite",
    "time budget exceeded",
)
TRIP_CAUSES = ("none", "overcurrent", "overvoltage", "undervoltage", "measurement")


def reference_board(scenario: Scenario) -> DriveController:
    """The Python board the exported C mirrors: ``system.make_board`` with the NMPC's
    ``embedded`` backend (the exported solver's C) and its host-clock deadline off
    (``deadline_share`` 0). The exported solver has no host clock
    (its solves are bounded by the iteration cap), and without the deadline the Python
    run does not depend on this machine's speed either.

    With ``[nmpc] adapt`` the ``embedded`` backend is not a choice of ``NmpcParams`` (its
    binding passes the paper's nine parameters): the board is built with the ``sqp``
    backend and its NMPC then solves with ``LearntEmbeddedBackend``, the same solver with
    the learnt λ_m and L_q written into its problem data, as ``ctrl.c`` does."""
    from pmsg_nmpc.control.nmpc.controller import Nmpc
    from pmsg_nmpc.sim.build import make_board

    if not scenario.nmpc.adapt:
        nmpc = replace(scenario.nmpc, deadline_share=0.0, backend="embedded")
        return make_board(scenario.with_options(nmpc=nmpc))
    nmpc = replace(scenario.nmpc, deadline_share=0.0, backend="sqp")
    board = make_board(scenario.with_options(nmpc=nmpc))
    outer = board.outer
    if not isinstance(outer, Nmpc):
        raise ExportError(f"controller = {scenario.controller!r}: only the NMPC is exported")
    embedded = replace(nmpc, adapt=False, backend="embedded")
    outer.backend = LearntEmbeddedBackend(outer.problem, embedded)
    outer.backend_name = outer.backend.name
    return board


class LearntEmbeddedBackend:
    """The ``embedded`` backend for the adaptive NLP (eleven parameters: the paper's nine,
    then the learnt λ_m and L_q): before each solve the two are written into the
    solver's problem data (``enmpc_params_t``), which the solver's prediction, limits
    and cold start read; the nine go to the solver as they do without adaptation. It is
    what ``ctrl.c`` does with its copy of the problem data."""

    name = "embedded"

    def __init__(self, problem: NmpcProblem, params: NmpcParams) -> None:
        self._inner = EmbeddedBackend(problem, params)
        self._data = self._inner._c.params  # the ctypes enmpc_params_t the solver reads

    def accept(self, outcome: SolveOutcome) -> None:
        self._inner.accept(outcome)

    def solve(self, start: WarmStart | None, p: Sequence[float]) -> SolveOutcome:
        self._data.lambda_m, self._data.L_q = p[9], p[10]
        return self._inner.solve(start, p[:9])


class _OuterResult(ctypes.Structure):
    """ctrl_outer_result_t."""

    _fields_ = [
        ("i_ref", ctypes.c_double * 2),
        ("e_int", ctypes.c_double),
        ("solve_time_us", ctypes.c_double),
        ("iterations", ctypes.c_int),
        ("status", ctypes.c_int),
        ("applied", ctypes.c_int),
        ("fallback", ctypes.c_int),
    ]


def _structs(real: Any) -> tuple[Any, Any, Any]:
    """ctrl_meas_t, ctrl_out_t and ctrl_start_t with their ctrl_real fields in ``real``."""
    meas = type(
        "CtrlMeas",
        (ctypes.Structure,),
        {"_fields_": [("i_abc", real * 3), ("theta", real), ("omega_r", real),
                      ("v_dc", real), ("i_load", real)]},
    )  # fmt: skip
    out = type(
        "CtrlOut",
        (ctypes.Structure,),
        {"_fields_": [("d_abc", real * 3), ("d_dq", real * 2), ("i_ref", real * 2),
                      ("gates_on", ctypes.c_int), ("d_now", real * 2),
                      ("i_load", ctypes.c_double), ("outer_ran", ctypes.c_int)]},
    )  # fmt: skip
    start = type(
        "CtrlStart",
        (ctypes.Structure,),
        {"_fields_": [("k", ctypes.c_long), ("v_dc", real), ("i_dq", real * 2),
                      ("d_dq", real * 2), ("i_ref", ctypes.c_double * 2),
                      ("outer_warm", ctypes.c_int), ("steady", ctypes.c_int)]},
    )  # fmt: skip
    return meas, out, start


def _stats(iterations: int, status: int, applied: int, e_int: float, us: float) -> OuterStats:
    # solve_time_us: the wall time of the call that ran the NMPC, seen from Python (ctypes
    # included); the C library measures its solve only with CTRL_NOW_US defined.
    return OuterStats(
        solve_time_us=us if iterations >= 0 else 0.0,
        iterations=int(iterations),
        status=STATUS[status],
        fallback=applied != 0,
        applied=APPLIED[applied],
        e_int=float(e_int),
        early_return=status == 1,  # cut by the iteration bound (a real-time iteration)
    )


class PrerollOuter:
    """The C NMPC alone (``ctrl_reset_outer``, ``ctrl_outer_step``) on a board's controller
    state, behind the ``OuterController`` face: what ``Board.preroll_outer`` returns for
    the simulator's reduced-model pre-roll."""

    def __init__(self, lib: ctypes.CDLL, state: ctypes.c_void_p, T_s: float) -> None:
        self._lib, self._state, self.T_s = lib, state, T_s
        lib.ctrl_reset_outer.argtypes = [ctypes.c_void_p, ctypes.c_double]
        lib.ctrl_outer_step.argtypes = [ctypes.c_void_p, *(3 * [ctypes.c_double])]
        lib.ctrl_outer_result.argtypes = [ctypes.c_void_p]
        lib.ctrl_outer_result.restype = ctypes.POINTER(_OuterResult)
        self.result = lib.ctrl_outer_result(state).contents  # a view into the state

    def reset(self) -> None:
        self._lib.ctrl_reset_outer(self._state, 0.0)

    def step(self, v_dc: float, i_L: float, omega_r: float) -> tuple[float, float, OuterStats]:
        t0 = time.perf_counter_ns()
        self._lib.ctrl_outer_step(self._state, v_dc, i_L, omega_r)
        us = (time.perf_counter_ns() - t0) * 1e-3
        r = self.result
        stats = _stats(r.iterations, r.status, r.applied, r.e_int, us)
        return float(r.i_ref[0]), float(r.i_ref[1]), stats


def track_trips(
    trips: list[Trip], gates: bool, t: float, last_trip: Callable[[], tuple[str, float]]
) -> None:
    """The trips of an exported board, which keeps only its last one: a trip recorded at
    the sample its gates go off (``last_trip()``: its cause and value), its restart at the
    sample they come back on."""
    last = trips[-1] if trips else None
    if not gates and (last is None or last.restarted_s is not None):
        cause, value = last_trip()
        trips.append(Trip(t, cause, value))
    elif gates and last is not None and last.restarted_s is None:
        trips[-1] = Trip(last.t_s, last.cause, last.value, t)


class CBoard:
    """The compiled C library of ``scenario``'s controller (``c_library.compile_shared``,
    double or float) as a board: ``start`` is ``ctrl_start``, ``step`` one ``ctrl_step``.

    The C protection restarts as the Python one does (``restart_after_s``).
    """

    def __init__(self, library: Path, scenario: Scenario) -> None:
        check_exportable(scenario)
        lib = ctypes.CDLL(str(library))
        real = {4: ctypes.c_float, 8: ctypes.c_double}[lib.ctrl_real_size()]
        lib.ctrl_state_size.restype = ctypes.c_ulong
        self._buffer = ctypes.create_string_buffer(lib.ctrl_state_size())
        state = ctypes.cast(self._buffer, ctypes.c_void_p)
        ptr = ctypes.c_void_p
        lib.ctrl_init.argtypes = [ptr]
        lib.ctrl_start.argtypes = [ptr, ptr]
        lib.ctrl_step.argtypes = [ptr, ptr, ptr]
        lib.ctrl_trip_cause.argtypes = [ptr]
        lib.ctrl_trip_value.argtypes = [ptr]
        lib.ctrl_trip_value.restype = ctypes.c_double
        lib.ctrl_init(state)
        self.lib, self.state = lib, state
        self.T_s, self.T_s_outer = scenario.current_loop.T_s, scenario.nmpc.T_s
        self.delay = scenario.current_loop.delay
        # the ADC's instant after the carrier peak, as the Python board's current loop
        self.sample_delay = 0.5 * scenario.current_loop.dead_time_comp_s
        meas_t, out_t, start_t = _structs(real)
        self.meas, self.out, self._start = meas_t(), out_t(), start_t()
        self.meas_ref = ctypes.cast(ctypes.pointer(self.meas), ptr)
        self.out_ref = ctypes.cast(ctypes.pointer(self.out), ptr)
        self._outer = PrerollOuter(lib, state, self.T_s_outer)
        self._trips: list[Trip] = []
        self._k = 0
        self._e_int = math.nan

    @property
    def trips(self) -> tuple[Trip, ...]:
        return tuple(self._trips)

    @property
    def d_next(self) -> tuple[float, float]:
        """The duty the last ``ctrl_step`` left for the next interval (its d_dq: with
        CTRL_DELAY 1 that of the next period; zeros with the gates off)."""
        return float(self.out.d_dq[0]), float(self.out.d_dq[1])

    @property
    def flux_estimate(self) -> tuple[float, float]:
        """The C's flux estimator (λ_m in V·s, L_q in H; ``ctrl_flux_estimate``): with
        ``[nmpc] adapt`` what it has learnt, else the model's values."""
        out = (ctypes.c_double * 2)()
        fn = self.lib.ctrl_flux_estimate
        fn.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_double)]
        fn(self.state, out)
        return float(out[0]), float(out[1])

    def preroll_outer(self) -> PrerollOuter:
        self._outer.reset()
        return self._outer

    def start(self, state: StartState) -> None:
        s = self._start
        s.k = round(state.t_s / self.T_s)
        s.v_dc = state.v_dc
        s.i_dq[0], s.i_dq[1] = state.i_dq
        s.d_dq[0], s.d_dq[1] = state.d_dq
        s.i_ref[0], s.i_ref[1] = state.i_ref
        s.outer_warm, s.steady = int(state.outer_warm), int(state.steady)
        self.lib.ctrl_start(self.state, ctypes.byref(s))
        self._k = s.k
        self._trips = []
        self._e_int = math.nan  # none before the NMPC's first step

    def step(self, m: Measurement) -> BoardOutput:
        self.load(m)
        t0 = time.perf_counter_ns()
        self.lib.ctrl_step(self.state, self.meas_ref, self.out_ref)
        us = (time.perf_counter_ns() - t0) * 1e-3
        return self.output(bool(self.out.outer_ran), us)

    def load(self, m: Measurement) -> None:
        """Write the measurement into the C's ctrl_meas_t."""
        c = self.meas
        c.i_abc[0], c.i_abc[1], c.i_abc[2] = m.i_abc
        c.theta, c.omega_r, c.v_dc, c.i_load = m.theta, m.omega_r, m.v_dc, m.i_load

    def output(self, outer_ran: bool, us: float) -> BoardOutput:
        """The sample's BoardOutput from the C's ctrl_out_t (``outer_ran``: the NMPC ran
        at this sample, in a call that took ``us`` µs)."""
        k = self._k
        self._k = k + 1
        out, stats = self.out, None
        if outer_ran:
            r = self._outer.result
            stats = _stats(r.iterations, r.status, r.applied, r.e_int, us)
            self._e_int = stats.e_int
        gates = bool(out.gates_on)
        lib, state = self.lib, self.state
        track_trips(
            self._trips,
            gates,
            k * self.T_s,
            lambda: (TRIP_CAUSES[lib.ctrl_trip_cause(state)], lib.ctrl_trip_value(state)),
        )
        return BoardOutput(
            (float(out.d_now[0]), float(out.d_now[1])),
            gates,
            (float(out.i_ref[0]), float(out.i_ref[1])),
            float(out.i_load),
            self._e_int,
            stats,
        )


class FmuBoard:
    """The FMU of ``scenario``'s controller (``fmu.export_fmu``) as a board, through FMPy's
    FMI 2.0 slave: ``start`` initialises the instance with the start state as its
    parameters (the experiment starts at ``t_s``), ``step`` is one ``doStep`` of T_s.

    The pre-roll drives the instance's controller state before initialisation through the
    FMU binary's ``pmsg_nmpc_fmu_controller`` (not part of FMI); ``start`` then sets
    ``nmpc_warm``. Needs FMPy (the ``test`` extra); ``close()`` frees the instance.

    With the dead time compensated it samples as ``CBoard``: ``sample_delay`` t_d/2 after
    the carrier peak, the next period integrated with ``d_next`` (the FMU's ``d_d``,
    ``d_q`` after the step), which is what an FMI master must do too.
    """

    def __init__(self, fmu_path: Path, scenario: Scenario) -> None:
        from fmpy import extract, read_model_description
        from fmpy.fmi2 import FMU2Slave

        check_exportable(scenario)
        if scenario.current_loop.delay != 1:
            raise ExportError("the FMU implements the one-sample delay only")
        md = read_model_description(str(fmu_path))
        self._unzipped = tempfile.TemporaryDirectory(prefix="pmsg-nmpc-fmu-")
        extract(str(fmu_path), self._unzipped.name)
        self.fmu = FMU2Slave(
            guid=md.guid,
            unzipDirectory=self._unzipped.name,
            modelIdentifier=md.coSimulation.modelIdentifier,
            instanceName="board",
        )
        vr = {v.name: v.valueReference for v in md.modelVariables}

        def refs(*names: str) -> list[int]:
            return [vr[n] for n in names]

        self._inputs = refs("i_a", "i_b", "i_c", "theta", "omega_r", "v_dc", "i_load")
        self._start_reals = refs(
            "i_d0", "i_q0", "d_d0", "d_q0", "i_d_ref0", "i_q_ref0", "e_int0", "v_dc0"
        )
        self._start_integers = refs("nmpc_warm", "steady")
        self._reals = refs(
            "d_d_applied", "d_q_applied", "i_d_ref", "i_q_ref", "i_load_used", "e_int",
            "trip_value", "d_d", "d_q",
        )  # fmt: skip
        self._integers = refs(
            "gates_on", "nmpc_ran", "nmpc_iterations", "nmpc_status", "nmpc_applied", "trip_cause"
        )
        self.T_s, self.T_s_outer = scenario.current_loop.T_s, scenario.nmpc.T_s
        self.delay = 1
        # the ADC's instant after the carrier peak, as the C board's (CBoard.sample_delay)
        self.sample_delay = 0.5 * scenario.current_loop.dead_time_comp_s
        self._d_next = (0.0, 0.0)
        self.fmu.instantiate()
        self._initialized = False
        lib = self.fmu.dll
        lib.pmsg_nmpc_fmu_controller.argtypes = [ctypes.c_void_p]
        lib.pmsg_nmpc_fmu_controller.restype = ctypes.c_void_p
        state = ctypes.c_void_p(lib.pmsg_nmpc_fmu_controller(self.fmu.component))
        self._outer = PrerollOuter(lib, state, self.T_s_outer)
        self._trips: list[Trip] = []
        self._k = 0
        self._e_int = math.nan

    @property
    def trips(self) -> tuple[Trip, ...]:
        return tuple(self._trips)

    @property
    def d_next(self) -> tuple[float, float]:
        """The duty the last ``doStep`` left for the next period (the outputs ``d_d``,
        ``d_q``: ctrl_out_t.d_dq, as ``CBoard.d_next``; zeros with the gates off)."""
        return self._d_next

    def preroll_outer(self) -> PrerollOuter:
        self._uninitialize()
        self._outer.reset()
        return self._outer

    def _uninitialize(self) -> None:
        if self._initialized:  # back to the instantiated state, the controller at ctrl_init
            self.fmu.reset()
            self._initialized = False

    def start(self, state: StartState) -> None:
        self._uninitialize()
        f = self.fmu
        f.setupExperiment(startTime=state.t_s)
        f.enterInitializationMode()
        f.setReal(self._start_reals, [*state.i_dq, *state.d_dq, *state.i_ref, 0.0, state.v_dc])
        f.setInteger(self._start_integers, [int(state.outer_warm), int(state.steady)])
        f.exitInitializationMode()
        self._initialized = True
        self._k = round(state.t_s / self.T_s)
        self._trips = []
        self._e_int = math.nan

    def step(self, m: Measurement) -> BoardOutput:
        f, k = self.fmu, self._k
        self._k = k + 1
        f.setReal(self._inputs, [*m.i_abc, m.theta, m.omega_r, m.v_dc, m.i_load])
        t0 = time.perf_counter_ns()
        f.doStep(currentCommunicationPoint=k * self.T_s, communicationStepSize=self.T_s)
        us = (time.perf_counter_ns() - t0) * 1e-3
        d_d, d_q, i_d_ref, i_q_ref, i_load, e_int, trip_value, d_d_next, d_q_next = f.getReal(
            self._reals
        )
        self._d_next = (d_d_next, d_q_next)
        gates, ran, iterations, status, applied, cause = f.getInteger(self._integers)
        stats = None
        if ran:
            stats = _stats(iterations, status, applied, e_int, us)
            self._e_int = stats.e_int
        track_trips(
            self._trips, bool(gates), k * self.T_s, lambda: (TRIP_CAUSES[cause], trip_value)
        )
        return BoardOutput((d_d, d_q), bool(gates), (i_d_ref, i_q_ref), i_load, self._e_int, stats)

    def close(self) -> None:
        """Free the instance and its unzipped files."""
        self.fmu.terminate()
        self.fmu.freeInstance()
        self._unzipped.cleanup()
