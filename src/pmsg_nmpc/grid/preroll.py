"""Each generator's reduced-model pre-roll with its bus integrated in C.

``reduced_preroll`` is ``sim.loop.run_reduced_loop`` (the outer controller closed
around the reduced model, eq. vdcsimp) with each outer period's RK4 of the bus in
``network.c`` (``grid_reduced_step``: the same operations in the same order, compiled
with ``-ffp-contract=off``): the same numbers (``tests/test_grid_compiled.py``) at a
fraction of the cost; a grid pre-rolls every generator this way before it starts.
Without the compiled step it is ``run_reduced_loop`` itself.
"""

from __future__ import annotations

import ctypes
import math

import numpy as np

from pmsg_nmpc.control.outer import OuterController
from pmsg_nmpc.grid.network import _library, load_args
from pmsg_nmpc.params import BusParams, MachineParams
from pmsg_nmpc.plant.bus import reduced_bus_derivative
from pmsg_nmpc.plant.loads import LoadProfile
from pmsg_nmpc.plant.rk4 import rk4
from pmsg_nmpc.sim.loop import ReducedLoopResult, run_reduced_loop

SUBSTEPS = 20  # run_reduced_loop's default


def reduced_preroll(
    controller: OuterController,
    machine: MachineParams,
    bus: BusParams,
    speed_rpm: float,
    load: LoadProfile,
    duration: float,
) -> ReducedLoopResult:
    """``run_reduced_loop(controller, machine, bus, speed_rpm, load, duration)``."""
    lib = _library()
    if lib is None:
        return run_reduced_loop(controller, machine, bus, speed_rpm, load, duration)
    T_s = controller.T_s
    omega_r = machine.omega_r(speed_rpm)
    n = int(round(duration / T_s))
    plant = (ctypes.c_double * 6)(machine.r_s, machine.L_d, machine.L_q, machine.lambda_m,
                                  bus.R, bus.C)  # fmt: skip
    v_c = ctypes.c_double()
    v = bus.v_ref
    rows = np.zeros((n, 5))
    stats = []
    for k in range(n):
        t = k * T_s
        seg = load.at(t)
        i_load = seg.current(v)
        i_d, i_q, st = controller.step(v, i_load, omega_r)
        rows[k] = (t, v, i_d, i_q, i_load)
        stats.append(st)
        v_c.value = v
        kind, value, knee = load_args(seg)
        if lib.grid_reduced_step(plant, ctypes.byref(v_c), i_d, i_q, omega_r, kind, value,
                                 knee, T_s, SUBSTEPS) == 0:  # fmt: skip
            v = v_c.value
        else:  # a stage at a zero bus: the Python step, as run_reduced_loop takes it

            def f(x, i_d=i_d, i_q=i_q, seg=seg):
                return reduced_bus_derivative(x, i_d, i_q, omega_r, seg.current(x), machine, bus)

            try:
                v = rk4(f, v, T_s, SUBSTEPS)
            except ZeroDivisionError:
                v = 0.0
        if not v > 0.0:
            rows, v = rows[: k + 1], math.nan
            break
    return ReducedLoopResult(
        t=rows[:, 0].copy(),
        v_dc=rows[:, 1].copy(),
        i_d_ref=rows[:, 2].copy(),
        i_q_ref=rows[:, 3].copy(),
        i_load=rows[:, 4].copy(),
        stats=tuple(stats),
        v_dc_end=float(v),
    )
