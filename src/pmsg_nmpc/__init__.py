"""Control of interior PM synchronous generators feeding a DC microgrid.

Inner dq current loop by output regulation with SDP-tuned gains, outer nonlinear MPC on
the DC-bus voltage (Herrera, Miller and Tsao), plant models, simulator and CLI.
"""

from pmsg_nmpc.params import BusParams, MachineParams, ParameterError, bmw_i3

__all__ = ["BusParams", "MachineParams", "ParameterError", "bmw_i3"]
__version__ = "0.1.0"
