"""Inner dq current loop: design (SDP gains, regulator equations, observer) and controller.

from pmsg_nmpc.control.current_loop import CurrentController, design_current_loop
controller = CurrentController(design_current_loop(machine))
d_d, d_q = controller.step(i_dq, v_dc, omega_r, i_dq_ref)   # every T_s = 25 µs
"""

from pmsg_nmpc.control.current_loop.controller import CurrentController
from pmsg_nmpc.control.current_loop.design import (
    AxisDesign,
    CurrentLoopDesign,
    CurrentLoopParams,
    axis_design_model,
    axis_zoh_model,
    coupled_zoh_model,
    decoupling_matrices,
    design_current_loop,
)

__all__ = [
    "AxisDesign",
    "CurrentController",
    "CurrentLoopDesign",
    "CurrentLoopParams",
    "axis_design_model",
    "axis_zoh_model",
    "coupled_zoh_model",
    "decoupling_matrices",
    "design_current_loop",
]
