"""The NMPC beside the two PI baselines on case 2 (81 kW needs flux weakening).

python examples/comparison.py
"""

import pmsg_nmpc as pn

scenario = pn.load_scenario("case2")  # 8000 rpm, 34 kW -> 81 kW at 40 ms -> 34 kW at 80 ms
comparison = pn.run_comparison(scenario, ["nmpc", "pi-id0"])
for row in comparison.rows:
    steady = ", ".join("—" if i is None else f"{i:.1f}" for i in row.i_abs_ss_A)
    lost = f"lost at {1e3 * row.regulation_lost_at_s:.1f} ms" if row.regulation_lost else "held"
    print(
        f"{row.controller:8} steady |i| per level (A): {steady}; regulation {lost}; "
        f"v_dc {row.v_dc_min_V:.1f}–{row.v_dc_max_V:.1f} V"
    )
