"""Software in the loop: the exported C controller, loaded with ctypes, in the simulator.

``CController`` owns one ``ctrl_state_t`` of a compiled library. Three thin adapters
present it through the faces ``sim.simulate`` calls (``CurrentLoop``, ``OuterController``
and the protection's ``reset``/``update``/``trips``), so that the project's simulator,
plants and metrics run unchanged with the C controller in place of the Python one:
``simulate_c(scenario, library)`` is ``system.run_scenario`` with the C pieces.
"""

from __future__ import annotations

import ctypes
import time
from pathlib import Path

from pmsg_nmpc.control.outer import OuterStats
from pmsg_nmpc.control.protection import Trip
from pmsg_nmpc.export.c_library import check_exportable
from pmsg_nmpc.scenario import Scenario
from pmsg_nmpc.sim import SimResult, simulate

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
        self._d = (real * 2)()
        self._abc = (real * 3)()
        self.T_s_fast, self.T_s_slow, self.delay = T_s_fast, T_s_slow, delay
        lib.ctrl_init(self.state)
        self.outer_result = lib.ctrl_outer_result(self.state).contents


class CCurrentLoop:
    """The C current loop behind the simulator's ``CurrentLoop`` face."""

    def __init__(self, c: CController) -> None:
        self.c = c
        self.delay = c.delay

    def reset(self, i_dq=(0.0, 0.0), d_dq=(0.0, 0.0)) -> None:
        self.c.lib.ctrl_reset_current(self.c.state, i_dq[0], i_dq[1], d_dq[0], d_dq[1])

    def step(self, i_dq, v_dc: float, omega_r: float, i_dq_ref) -> tuple[float, float]:
        # The C loop uses the references its NMPC published; the simulator passes the
        # same ones (those the outer adapter returned): a difference is a wiring error.
        published = tuple(self.c.outer_result.i_ref)
        if tuple(float(x) for x in i_dq_ref) != published:
            raise AssertionError(f"references {i_dq_ref} differ from the C's {published}")
        d = self.c._d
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
        abc = self.c._abc
        abc[0], abc[1], abc[2] = i_abc
        on = bool(self.c.lib.ctrl_protection_update(self.c.state, abc, v_dc))
        if not on and not self.trips:
            self.trips.append(Trip(t, "tripped", float("nan")))
        return on


def simulate_c(scenario: Scenario, library: Path) -> SimResult:
    """``system.run_scenario`` with the C controller of ``library`` in place of the Python
    controller (the scenario must be the one the library was exported from)."""
    from pmsg_nmpc.sensors import Sensors
    from pmsg_nmpc.system import check_initial_operating_point, make_plant

    check_exportable(scenario)
    if scenario.initial_state == "steady":
        check_initial_operating_point(scenario)
    T_s = scenario.current_loop.T_s
    c = CController(library, T_s, scenario.nmpc.T_s, scenario.current_loop.delay)
    return simulate(
        make_plant(scenario),
        CCurrentLoop(c),
        COuter(c),
        scenario.plant_machine,
        scenario.plant_bus,
        scenario.speed.rpm,
        scenario.load,
        scenario.duration,
        T_s_inner=T_s,
        record_switching=scenario.model == "switching",
        sensors=None if scenario.sensors.is_ideal else Sensors(scenario.sensors, T_s),
        protection=CProtection(c),  # type: ignore[arg-type]
        start_v_dc=scenario.start_v_dc,
    )
