"""Software in the loop: the exported C controller, loaded with ctypes, in the simulator.

``CController`` owns one ``ctrl_state_t`` of a compiled library. Thin adapters present
it through the faces ``sim.simulate`` calls (``CurrentLoop``, ``OuterController``, the
protection's ``reset``/``update``/``trips`` and the load observer's ``reset``/``update``/
``i_L``), so that the project's simulator,
plants and metrics run unchanged with the C controller in place of the Python one:
``simulate_c(scenario, library)`` is ``system.run_scenario`` with the C pieces.
"""

from __future__ import annotations

import ctypes
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pmsg_nmpc.control.outer import OuterStats
from pmsg_nmpc.control.protection import Trip
from pmsg_nmpc.export.c_library import check_exportable
from pmsg_nmpc.scenario import Scenario
from pmsg_nmpc.sim import SimResult

APPLIED = ("solution", "shifted_plan", "hold")
STATUS = (
    "Solve_Succeeded",
    "Maximum_Iterations_Exceeded",
    "Search_Direction_Becomes_Too_Small",
    "Evaluation_Failed",
    "not finite",
    "time budget exceeded",
)
TRIP_CAUSES = (None, "overcurrent", "overvoltage", "undervoltage")


class _OuterResult(ctypes.Structure):
    _fields_ = [
        ("i_ref", ctypes.c_double * 2),
        ("e_int", ctypes.c_double),
        ("solve_time_us", ctypes.c_double),
        ("iterations", ctypes.c_int),
        ("status", ctypes.c_int),
        ("applied", ctypes.c_int),
        ("fallback", ctypes.c_int),
    ]


class CController:
    """One controller state of a compiled library (``c_library.compile_shared``)."""

    def __init__(self, library: Path, T_s_fast: float, T_s_slow: float, delay: int) -> None:
        lib = ctypes.CDLL(str(library))
        self.lib = lib
        real = {4: ctypes.c_float, 8: ctypes.c_double}[lib.ctrl_real_size()]
        self.real = real
        lib.ctrl_state_size.restype = ctypes.c_ulong
        self._state = ctypes.create_string_buffer(lib.ctrl_state_size())
        self.state = ctypes.cast(self._state, ctypes.c_void_p)
        ptr = ctypes.c_void_p
        lib.ctrl_init.argtypes = [ptr]
        lib.ctrl_reset_current.argtypes = [ptr, real, real, real, real]
        lib.ctrl_reset_outer.argtypes = [ptr, ctypes.c_double]
        lib.ctrl_reset_protection.argtypes = [ptr]
        lib.ctrl_protection_update.argtypes = [ptr, ctypes.POINTER(real), real]
        lib.ctrl_outer_step.argtypes = [ptr, ctypes.c_double, ctypes.c_double, ctypes.c_double]
        lib.ctrl_current_step.argtypes = [ptr, real, real, real, real, ctypes.POINTER(real)]
        lib.ctrl_outer_result.argtypes = [ptr]
        lib.ctrl_outer_result.restype = ctypes.POINTER(_OuterResult)
        lib.ctrl_fallback_count.argtypes = [ptr]
        lib.ctrl_fallback_count.restype = ctypes.c_long
        lib.ctrl_trip_cause.argtypes = [ptr]
        lib.ctrl_trip_value.argtypes = [ptr]
        lib.ctrl_trip_value.restype = ctypes.c_double
        lib.ctrl_reset_load_observer.argtypes = [ptr, real, real]
        lib.ctrl_load_observer_update.argtypes = [
            ptr,
            real,
            ctypes.POINTER(real),
            ctypes.POINTER(real),
        ]
        lib.ctrl_load_estimate.argtypes = [ptr]
        lib.ctrl_load_estimate.restype = real
        lib.ctrl_current_reference.argtypes = [ptr, real, ctypes.POINTER(ctypes.c_double)]
        lib.ctrl_reset_feedforward.argtypes = [ptr]
        lib.ctrl_voltage_scale_update.argtypes = [
            ptr,
            ctypes.POINTER(real),
            real,
            ctypes.POINTER(real),
            real,
        ]
        lib.ctrl_voltage_scale.argtypes = [ptr]
        lib.ctrl_voltage_scale.restype = ctypes.c_double
        lib.ctrl_reset_voltage_scale.argtypes = [ptr]
        self.ref_buf = (ctypes.c_double * 2)()
        self.d_buf = (real * 2)()
        self.abc_buf = (real * 3)()
        self.T_s_fast, self.T_s_slow, self.delay = T_s_fast, T_s_slow, delay
        lib.ctrl_init(self.state)
        self.outer_result = lib.ctrl_outer_result(self.state).contents

    def current_reference(self, v_dc: float) -> tuple[float, float]:
        """The references the C current loop uses at this sample (A)."""
        self.lib.ctrl_current_reference(self.state, v_dc, self.ref_buf)
        return float(self.ref_buf[0]), float(self.ref_buf[1])


class CCurrentLoop:
    """The C current loop behind the simulator's ``CurrentLoop`` face."""

    def __init__(self, c: CController) -> None:
        self.c = c
        self.delay = c.delay

    def reset(self, i_dq=(0.0, 0.0), d_dq=(0.0, 0.0)) -> None:
        self.c.lib.ctrl_reset_current(self.c.state, i_dq[0], i_dq[1], d_dq[0], d_dq[1])

    def step(self, i_dq, v_dc: float, omega_r: float, i_dq_ref) -> tuple[float, float]:
        # The C loop uses the references its NMPC published (with the load feed-forward);
        # the simulator passes the same ones (those the adapters returned): a difference
        # is a wiring error.
        in_use = self.c.current_reference(v_dc)
        if tuple(float(x) for x in i_dq_ref) != in_use:
            raise AssertionError(f"references {i_dq_ref} differ from the C's {in_use}")
        d = self.c.d_buf
        self.c.lib.ctrl_current_step(self.c.state, i_dq[0], i_dq[1], v_dc, omega_r, d)
        return float(d[0]), float(d[1])


class COuter:
    """The C NMPC behind the simulator's ``OuterController`` face."""

    def __init__(self, c: CController) -> None:
        self.c = c
        self.T_s = c.T_s_slow

    def reset(self) -> None:
        self.c.lib.ctrl_reset_outer(self.c.state, 0.0)

    def step(self, v_dc: float, i_L: float, omega_r: float) -> tuple[float, float, OuterStats]:
        # solve_time_us: the wall time of the whole C step seen from Python (ctypes
        # included); the C library measures its solve only with CTRL_NOW_US defined.
        t0 = time.perf_counter_ns()
        self.c.lib.ctrl_outer_step(self.c.state, v_dc, i_L, omega_r)
        elapsed = (time.perf_counter_ns() - t0) * 1e-3
        r = self.c.outer_result
        stats = OuterStats(
            solve_time_us=elapsed if r.iterations >= 0 else 0.0,
            iterations=int(r.iterations),
            status=STATUS[r.status],
            fallback=bool(r.fallback),
            applied=APPLIED[r.applied],
            e_int=float(r.e_int),
        )
        return float(r.i_ref[0]), float(r.i_ref[1]), stats


class CProtection:
    """The C protection behind the face ``simulate`` calls (``reset``, ``update``, ``trips``)."""

    def __init__(self, c: CController) -> None:
        self.c = c
        self.trips: list[Trip] = []

    def reset(self) -> None:
        self.c.lib.ctrl_reset_protection(self.c.state)
        self.trips = []

    def update(self, t: float, i_abc: tuple[float, float, float], v_dc: float) -> bool:
        abc = self.c.abc_buf
        abc[0], abc[1], abc[2] = i_abc
        lib, state = self.c.lib, self.c.state
        on = bool(lib.ctrl_protection_update(state, abc, v_dc))
        if not on and not self.trips:  # the C protection does not restart: one trip at most
            cause = TRIP_CAUSES[lib.ctrl_trip_cause(state)]
            self.trips.append(Trip(t, str(cause), float(lib.ctrl_trip_value(state))))
        return on


class CLoadObserver:
    """The C load observer behind the face ``simulate`` calls (``reset``, ``update``, ``i_L``)."""

    def __init__(self, c: CController) -> None:
        self.c = c
        self._i = (c.real * 2)()
        self._d = (c.real * 2)()

    def reset(self, v_dc: float, i_L: float = 0.0) -> None:
        self.c.lib.ctrl_reset_load_observer(self.c.state, v_dc, i_L)

    def update(self, v_dc_measured: float, i_dq_measured, d_dq_applied) -> None:
        self._i[0], self._i[1] = i_dq_measured
        self._d[0], self._d[1] = d_dq_applied
        self.c.lib.ctrl_load_observer_update(self.c.state, v_dc_measured, self._i, self._d)

    @property
    def i_L(self) -> float:
        return float(self.c.lib.ctrl_load_estimate(self.c.state))


class CLoadFeedforward:
    """The C load feed-forward behind the face ``simulate`` calls (``reset``, ``latch``,
    ``reference``)."""

    def __init__(self, c: CController) -> None:
        self.c = c

    def reset(self) -> None:
        self.c.lib.ctrl_reset_feedforward(self.c.state)

    def latch(self, i_L_estimate: float, i_d_ref: float, omega_r: float) -> None:
        pass  # the C NMPC step latches its own references and estimate

    def reference(self, i_ref, i_L_estimate: float, v_dc: float) -> tuple[float, float]:
        return self.c.current_reference(v_dc)


class CVoltageScale:
    """The C estimate of κ behind the face ``simulate`` calls (``reset``, ``update``)."""

    def __init__(self, c: CController) -> None:
        self.c = c
        self._i = (c.real * 2)()
        self._d = (c.real * 2)()

    def reset(self) -> None:
        self.c.lib.ctrl_reset_voltage_scale(self.c.state)

    def update(self, i_dq_measured, v_dc_measured: float, d_dq_applied, omega_r: float) -> None:
        self._i[0], self._i[1] = i_dq_measured
        self._d[0], self._d[1] = d_dq_applied
        lib = self.c.lib
        lib.ctrl_voltage_scale_update(self.c.state, self._i, v_dc_measured, self._d, omega_r)

    @property
    def value(self) -> float:
        return float(self.c.lib.ctrl_voltage_scale(self.c.state))


def python_reference(scenario: Scenario) -> SimResult:
    """``system.run_scenario`` of the Python controller the C one mirrors: the same
    scenario with the solver's host-clock deadline off. The exported solver has no host
    clock (its solves are bounded by the iteration cap), and without the deadline the
    Python run does not depend on this machine's speed either."""
    from dataclasses import replace

    from pmsg_nmpc.system import run_scenario

    return run_scenario(scenario.with_options(nmpc=replace(scenario.nmpc, deadline_share=0.0)))


def simulate_c(scenario: Scenario, library: Path) -> SimResult:
    """``system.run_scenario`` with the C controller of ``library`` in place of the Python
    controller (the scenario must be the one the library was exported from)."""
    from pmsg_nmpc.system import Controllers, run_with

    check_exportable(scenario)
    c = CController(
        library, scenario.current_loop.T_s, scenario.nmpc.T_s, scenario.current_loop.delay
    )
    unmeasured = not scenario.load_measured
    controllers = Controllers(
        CCurrentLoop(c),
        COuter(c),
        CProtection(c),  # type: ignore[arg-type]
        CLoadObserver(c) if unmeasured else None,  # type: ignore[arg-type]
        CLoadFeedforward(c) if unmeasured else None,  # type: ignore[arg-type]
        CVoltageScale(c) if scenario.nmpc.learn_voltage else None,  # type: ignore[arg-type]
    )
    return run_with(scenario, controllers)


def _struct_types(real: Any) -> tuple[Any, Any]:
    """ctrl_meas_t and ctrl_out_t with fields in ctrl_real."""
    meas = type(
        "Meas",
        (ctypes.Structure,),
        {"_fields_": [("i_abc", real * 3), ("theta", real), ("omega_r", real),
                      ("v_dc", real), ("i_load", real)]},
    )  # fmt: skip
    out = type(
        "Out",
        (ctypes.Structure,),
        {"_fields_": [("d_abc", real * 3), ("d_dq", real * 2), ("i_ref", real * 2),
                      ("gates_on", ctypes.c_int)]},
    )  # fmt: skip
    return meas, out


class CStepper:
    """The whole C controller as one call per sample (``ctrl_step``), as a board (or the
    FMU) runs it: ``start`` from a state, then ``step(i_abc, theta, omega_r, v_dc,
    i_load) -> (d_d, d_q)``, the duty to apply from the next sample on."""

    def __init__(self, library: Path, scenario: Scenario) -> None:
        sc = scenario
        self.c = CController(library, sc.current_loop.T_s, sc.nmpc.T_s, sc.current_loop.delay)
        meas_t, out_t = _struct_types(self.c.real)
        self.meas, self.out = meas_t(), out_t()
        self.c.lib.ctrl_step.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
        self._meas_ptr = ctypes.cast(ctypes.pointer(self.meas), ctypes.c_void_p)
        self._out_ptr = ctypes.cast(ctypes.pointer(self.out), ctypes.c_void_p)

    def start(self, start: StepwiseStart) -> None:
        lib, state = self.c.lib, self.c.state
        lib.ctrl_init(state)
        lib.ctrl_reset_current(state, *start.i_dq, *start.d_dq)
        lib.ctrl_reset_outer(state, start.e_int)
        lib.ctrl_reset_load_observer(state, start.v_dc, start.i_load)

    def step(self, i_abc, theta: float, omega_r: float, v_dc: float, i_load: float):
        m = self.meas
        m.i_abc[0], m.i_abc[1], m.i_abc[2] = i_abc
        m.theta, m.omega_r, m.v_dc, m.i_load = theta, omega_r, v_dc, i_load
        self.c.lib.ctrl_step(self.c.state, self._meas_ptr, self._out_ptr)
        return float(self.out.d_dq[0]), float(self.out.d_dq[1])

    @property
    def fallbacks(self) -> int:
        """NMPC steps since ``start`` whose references were not a solution."""
        return int(self.c.lib.ctrl_fallback_count(self.c.state))


@dataclass(frozen=True)
class StepwiseStart:
    """Where a stepwise run starts: bus voltage (V), currents (A), the duty being applied,
    the NMPC's integral state (V·s) and the load current (A, the load observer's start)."""

    v_dc: float
    i_dq: tuple[float, float]
    d_dq: tuple[float, float]
    e_int: float
    i_load: float


def steady_start(scenario: Scenario, library: Path) -> StepwiseStart:
    """The start of ``simulate``'s first pre-roll: the C NMPC on the reduced model at the
    first load for ``PREROLL_REDUCED_S``; the duty that holds its last references."""
    from pmsg_nmpc.plant.loads import LoadProfile
    from pmsg_nmpc.plant.machine import steady_state_duty
    from pmsg_nmpc.sim import PREROLL_REDUCED_S, run_reduced_loop

    sc = scenario
    c = CController(library, sc.current_loop.T_s, sc.nmpc.T_s, sc.current_loop.delay)
    outer = COuter(c)
    outer.reset()
    first = LoadProfile.constant(sc.load.at(0.0))
    pre = run_reduced_loop(
        outer, sc.plant_machine, sc.plant_bus, sc.speed.rpm(0.0), first, PREROLL_REDUCED_S
    )
    i_dq = (float(pre.i_d_ref[-1]), float(pre.i_q_ref[-1]))
    omega = sc.plant_machine.omega_r(sc.speed.rpm(0.0))
    d_dq = steady_state_duty(i_dq[0], i_dq[1], omega, pre.v_dc_end, sc.plant_machine)
    i_load = first.at(0.0).current(pre.v_dc_end)
    return StepwiseStart(pre.v_dc_end, i_dq, d_dq, float(pre.stats[-1].e_int), i_load)


def run_stepwise(scenario: Scenario, controller, start: StepwiseStart, duration: float):
    """Close the loop of a one-call-per-sample controller (``CStepper`` or an FMU) around
    the scenario's plant: true signals measured, the duty returned at sample k applied
    over [k+1, k+2] (the one-sample delay), speed and load as in ``simulate``. Returns
    an (n, 4) array of t (s), v_dc (V), i_d, i_q (A) per sample and the (n, 2) duties
    applied over each sample."""
    from pmsg_nmpc.sensors import dq_to_abc
    from pmsg_nmpc.system import make_plant

    sc = scenario
    plant, m = make_plant(sc), sc.plant_machine
    T_s = sc.current_loop.T_s
    ratio = round(sc.nmpc.T_s / T_s)
    n = round(duration / T_s)
    controller.start(start)
    x = np.array([start.v_dc, *start.i_dq])
    d_pending = start.d_dq
    theta, omega = 0.0, 0.0
    rows = np.zeros((n, 4))
    duties = np.zeros((n, 2))
    for k in range(n):
        t = k * T_s
        if k % ratio == 0:
            omega = m.omega_r(sc.speed.rpm(t))
        seg = sc.load.at(t + 0.5 * T_s)
        v_dc, i_d, i_q = float(x[0]), float(x[1]), float(x[2])
        d_new = controller.step(dq_to_abc(i_d, i_q, theta), theta, omega, v_dc, seg.current(v_dc))
        d_apply, d_pending = d_pending, d_new
        rows[k] = (t, v_dc, i_d, i_q)
        duties[k] = d_apply
        x = plant.advance(x, d_apply, theta, omega, seg.current, T_s)
        theta = (theta + omega * T_s) % (2.0 * math.pi)
    return rows, duties
