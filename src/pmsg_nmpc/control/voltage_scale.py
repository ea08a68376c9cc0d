"""How much more voltage the machine really needs than the controller's model says.

The NMPC keeps its current references inside the voltage ellipse of its model,
|v_model(i)| ≤ v_dc/2. With the real flux linkage or inductances off by 20 %, the real
machine needs more (or less) voltage for the same currents: at the ellipse the modulator
saturates, the currents cannot follow, and the bus loop can limit-cycle on the voltage
limit (docs/robustness.md). ``VoltageScale`` measures the ratio

    κ = |v_applied| / |v_model(i_measured)|

at every inner sample, from what the controller knows (the duty it applied over the last
interval, v_applied = d v_dc / 2 with sine PWM, the measured currents and v_dc, the
speed), with v_model the model's steady-state stator voltage for the measured currents
(r_s included, so κ = 1 on an exact model at steady state), and low-pass filters it. The
NMPC then plans on the ellipse κ |v_model(i)| ≤ v_dc/2: the voltage limit of the machine
it actually drives, at the operating point it is at.

The filter's time constant is 2 ms: slower than the current loop (≈ 0.25 ms), so that the
L di/dt of a current transient averages out, and faster than the bus loop's settling
(3–10 ms), so that κ is known while the references approach the limit (1 ms and 5 ms
settled case 2 with a 20 % error no better: docs/robustness.md). κ is kept inside
[0.5, 2]: a ratio outside means a transient or a fault, not a parameter error. Below 5 %
of v_dc (near standstill) it is not updated.
"""

from __future__ import annotations

import math

from pmsg_nmpc.params import MachineParams
from pmsg_nmpc.plant.machine import steady_state_voltage

TIME_CONSTANT_S = 2e-3
KAPPA_RANGE = (0.5, 2.0)


class VoltageScale:
    """Low-pass estimate of κ = |v_applied| / |v_model(i)|; ``value`` is the estimate.

    Call ``update`` once per inner sample with the measured dq currents (A) and v_dc (V)
    of that sample, the duty applied over the interval that ended there and ω_r (rad/s).
    """

    def __init__(self, machine: MachineParams, T_s: float) -> None:
        self.machine = machine
        self._alpha = -math.expm1(-T_s / TIME_CONSTANT_S)  # exact first-order ZOH step
        self.reset()

    def reset(self) -> None:
        """Back to the model's own voltage, κ = 1."""
        self.value = 1.0

    def update(
        self,
        i_dq_measured: tuple[float, float],
        v_dc_measured: float,
        d_dq_applied: tuple[float, float],
        omega_r: float,
    ) -> None:
        v_d, v_q = steady_state_voltage(*i_dq_measured, omega_r, self.machine)
        v_model = math.hypot(v_d, v_q)
        v_applied = 0.5 * v_dc_measured * math.hypot(*d_dq_applied)
        # Below 5 % of the bus voltage (near standstill) the ratio measures the bridge's
        # drops, not the machine, and the voltage limit is far: keep κ. Likewise for a
        # non-finite sample.
        if not (v_model > 0.05 * v_dc_measured and math.isfinite(v_applied)):
            return
        low, high = KAPPA_RANGE
        kappa = min(max(v_applied / v_model, low), high)
        self.value += self._alpha * (kappa - self.value)
