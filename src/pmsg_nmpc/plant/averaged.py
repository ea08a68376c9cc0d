"""Averaged plant: machine + sine-PWM bridge averaged over a carrier period + DC bus.

State x = (v_dc, i_d, i_q) in (V, A, A); input u = (d_d, d_q), the dq modulation indices
(v_dq = d_dq v_dc / 2, eq. 3); ω_r (rad/s) and the load current i_L (A) are exogenous.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

import pmsg_nmpc.native.kernels as kernels
from pmsg_nmpc.params import BusParams, MachineParams
from pmsg_nmpc.plant.bus import averaged_bridge_current, bus_voltage_derivative
from pmsg_nmpc.plant.diode_bridge import DEFAULT_MAX_STEP, DiodeBridge
from pmsg_nmpc.plant.machine import current_derivative
from pmsg_nmpc.plant.rk4 import rk4


def averaged_derivative(
    x, d_dq, omega_r: float, i_load: float, machine: MachineParams, bus: BusParams
) -> np.ndarray:
    """State derivative dx/dt of the averaged plant (V/s, A/s, A/s)."""
    v_dc, i_d, i_q = x
    d_d, d_q = d_dq
    di_d, di_q = current_derivative(i_d, i_q, 0.5 * d_d * v_dc, 0.5 * d_q * v_dc, omega_r, machine)
    dv = bus_voltage_derivative(v_dc, averaged_bridge_current(d_d, d_q, i_d, i_q), i_load, bus)
    return np.array([dv, di_d, di_q])


class AveragedPlant:
    """The averaged plant advanced over one control interval with held duties.

    The load current is evaluated from the load (a function of v_dc) inside the
    integrator, so constant-power and resistive loads are exact within RK4 accuracy.
    RK4 with 2 substeps per 25 µs: the fastest dynamics are the rotation, ω_r T ≤ 0.18
    rad per interval at 11400 rpm, giving a local error ~ (0.09)^5/120 ≈ 5e-8 relative.
    """

    substeps = 2
    gates_off_max_step = DEFAULT_MAX_STEP

    def __init__(self, machine: MachineParams, bus: BusParams) -> None:
        self.machine = machine
        self.bus = bus
        lib = kernels.library()
        self._advance_c = None if lib is None else lib.pmsg_averaged_advance
        m = machine
        self._constants = np.array([m.r_s, m.L_d, m.L_q, m.lambda_m, bus.R, bus.C])
        self._x = np.zeros(3)
        self._addresses = tuple(
            kernels.double_pointer(a.ctypes.data) for a in (self._constants, self._x)
        )

    def set_machine(self, machine: MachineParams) -> None:
        """The machine from the next ``advance`` on (a temperature profile moves its λ_m
        and r_s over a run: ``plant.temperature.TemperatureProfilePlant``)."""
        self.machine = machine
        m = machine
        self._constants[:4] = (m.r_s, m.L_d, m.L_q, m.lambda_m)

    def advance(
        self,
        x: np.ndarray,
        d_dq: tuple[float, float],
        theta: float,
        omega_r: float,
        load_current: Callable[[float], float],
        dt: float,
        gates_on: bool = True,
    ) -> np.ndarray:
        """State after dt (s) with duties d_dq held; load_current(v_dc) gives i_L (A).

        ``theta`` (electrical rotor angle at the start of the interval, rad) is part of
        every plant's face; the averaged model, written in the rotor frame, ignores it
        under PWM. With ``gates_on=False`` the duties are ignored and the bridge is a
        diode rectifier (``plant.diode_bridge``, steps ≤ ``gates_off_max_step``), the
        same code and result as the switching plant's gates-off mode.

        Under PWM, when ``load_current`` is the ``current`` method of one of the loads of
        ``plant.loads``, the compiled ``pmsg_averaged_advance`` (``pmsg_nmpc.kernels``)
        does the same RK4 steps when the library was there at construction; the code
        below is its reference and runs for any other load.
        """
        if not gates_on:
            bridge = DiodeBridge(self.machine, self.bus, self.gates_off_max_step)
            return np.array(bridge.advance(x, theta, omega_r, load_current, dt))
        compiled = self._advance_c
        load = kernels.kernel_load(load_current) if compiled is not None else None
        if compiled is not None and load is not None:
            constants, state = self._addresses
            self._x[:] = x
            compiled(constants, state, d_dq[0], d_dq[1], omega_r, *load, dt, self.substeps)
            return self._x.copy()

        def f(s: np.ndarray) -> np.ndarray:
            return averaged_derivative(s, d_dq, omega_r, load_current(s[0]), self.machine, self.bus)

        return rk4(f, np.asarray(x, dtype=float), dt, self.substeps)
