"""DC bus: capacitor C with bleeder R, fed by the bridge and drained by the load."""

from __future__ import annotations

from pmsg_nmpc.params import BusParams


def bus_voltage_derivative(v_dc, i_bridge, i_load, bus: BusParams):
    """dv_dc/dt (V/s) from C dv_dc/dt = i_bridge - v_dc/R - i_L.

    Parameters
    ----------
    v_dc : float
        Bus voltage (V).
    i_bridge : float
        Current the bridge delivers into the DC node (A).
    i_load : float
        Load current (A).
    """
    return (i_bridge - v_dc / bus.R - i_load) / bus.C


def averaged_bridge_current(d_d, d_q, i_d, i_q):
    """DC current (A) the averaged bridge delivers to the DC node.

    Power balance of the lossless bridge: v_dc i_bridge = -(3/2)(v_d i_d + v_q i_q) with
    v_dq = d_dq v_dc / 2, so i_bridge = -(3/4)(d_d i_d + d_q i_q). This is the
    energy-consistent form of the paper's eq. (1) (DESIGN.md: sign resolved).
    """
    return -0.75 * (d_d * i_d + d_q * i_q)
