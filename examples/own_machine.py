"""Your own machine from Python: its static optimum, then case 1's load step on it.

python examples/own_machine.py
"""

from dataclasses import replace

import pmsg_nmpc as pn

# A machine of your own: SI units, speeds in rpm. Here the BMW i3 with 20 % more magnet
# flux and a lower current limit, as an example.
machine = replace(pn.bmw_i3(), lambda_m=1.2 * 0.0385, i_peak=350.0)

point = pn.optimal_currents(machine, speed_rpm=6000.0, power=50e3, v_dc=540.0, include_rs=True)
print(
    f"50 kW at 6000 rpm: i_d = {point.i_d:.1f} A, i_q = {point.i_q:.1f} A, "
    f"|i| = {point.i_abs:.1f} A, binding limit: {point.binding}"
)
print(
    f"largest deliverable power at 6000 rpm: "
    f"{pn.max_deliverable_power(machine, 6000.0, 540.0, include_rs=True) / 1e3:.1f} kW"
)

# Case 1's speed and load step on this machine, 60 ms; every controller is designed
# from the scenario's machine.
scenario = pn.load_scenario("case1").with_options(machine=machine, duration=0.06)
try:
    result = pn.run_scenario(scenario)
except pn.ParameterError as exc:  # e.g. a speed above the machine's n_max_rpm
    raise SystemExit(f"error: {exc}") from None
metrics = pn.compute_metrics(result, scenario.machine, scenario.bus)
print(
    f"v_dc stays within {metrics['v_dc_min_V']:.1f}–{metrics['v_dc_max_V']:.1f} V; "
    f"final currents {metrics['i_d_final_A']:.1f} / {metrics['i_q_final_A']:.1f} A"
)
