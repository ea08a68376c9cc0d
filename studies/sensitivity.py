"""Sensitivity of the closed loop to a plant that is not the model.

    python studies/sensitivity.py [--cases case1,case2] [--model averaged]
                                  [--integral] [--voltage-margin M] [--learn-voltage]

Every controller is designed from the nominal BMW i3 and bus; the plant gets one
parameter changed by ±20 % (L_d, L_q, λ_m, r_s of the machine, C of the bus). Per run:
the bus range, the largest dip after the events, the slowest ±1 % settling, the v_dc
error at the end of each load level (the integral state's work), and the steady-state
current against the plant's own optimum (the price of designing on the wrong model).
``--integral`` turns on the current loop's integral action, ``--voltage-margin`` the
NMPC's margin on the voltage ellipse, ``--learn-voltage`` the NMPC's ellipse scaled by the
measured voltage requirement (all off by default, as in the paper).
Prints a Markdown table.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

from pmsg_nmpc import compute_metrics, load_scenario, optimal_currents, run_scenario

CHANGES = [("machine", k) for k in ("L_d", "L_q", "lambda_m", "r_s")] + [("bus", "C")]


def level_rows(scenario, metrics):
    """(v_dc error at the level's end (V), |i| steady minus the plant's optimum (A))."""
    plant, bus = scenario.plant_machine, scenario.plant_bus
    rows = []
    for level in metrics["levels"]:
        load = scenario.load.at(level["t_start_s"])
        power = bus.v_ref * load.current(bus.v_ref) + bus.v_ref**2 / bus.R
        v_end = level["v_dc_end_V"]
        opt = optimal_currents(plant, scenario.speed.rpm(level["t_start_s"]), power, v_end, True)
        rows.append((v_end - bus.v_ref, level["i_abs_ss_A"] - opt.i_abs))
    return rows


def study(
    case: str,
    model: str,
    table: str,
    key: str,
    change: str,
    integral: bool,
    margin: float,
    learn: bool,
):
    base = load_scenario(case).with_options(model=model)
    base = base.with_options(
        current_loop=replace(base.current_loop, integral_action=integral),
        nmpc=replace(base.nmpc, voltage_margin=margin, learn_voltage=learn),
    )
    field = "plant_machine_changes" if table == "machine" else "plant_bus_changes"
    scenario = base.with_options(**{field: ((key, change),)})
    result = run_scenario(scenario)
    metrics = compute_metrics(result, scenario.plant_machine, scenario.plant_bus)
    return scenario, metrics


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="case1,case2")
    ap.add_argument("--model", default="averaged")
    ap.add_argument("--integral", action="store_true")
    ap.add_argument("--voltage-margin", type=float, default=0.0)
    ap.add_argument("--learn-voltage", action="store_true")
    args = ap.parse_args()
    print(
        "| case | plant change | v_dc range (V) | largest dip (V) | slowest settling (ms) "
        "| v_dc error at level ends (V) | |i| − plant optimum at level ends (A) |"
    )
    print("|---|---|---|---|---|---|---|")
    for case in args.cases.split(","):
        for table, key in CHANGES:
            for change in ("-20%", "+20%"):
                scenario, m = study(
                    case,
                    args.model,
                    table,
                    key,
                    change,
                    args.integral,
                    args.voltage_margin,
                    args.learn_voltage,
                )
                levels = level_rows(scenario, m)
                dips = [e["v_dc_dev_max_V"] for e in m["events"]]
                settle = [e["settling_time_ms"] for e in m["events"]]
                worst = "not settled" if None in settle else f"{max(settle):.1f}"
                print(
                    f"| {case} | {key} {change} | {m['v_dc_min_V']:.1f}–{m['v_dc_max_V']:.1f} "
                    f"| {max(dips):.1f} | {worst} "
                    f"| {', '.join(f'{e:+.3f}' for e, _ in levels)} "
                    f"| {', '.join(f'{d:+.2f}' for _, d in levels)} |"
                )


if __name__ == "__main__":
    main()
