"""Cost of a grid run against its number of units: real-time factor and cost per unit.

A bus of G generators (the BMW i3 machine at 4000 rpm, each on its own feeder), B
batteries and L constant-power loads on two bus sections joined by a tie, the averaged
model, droop sharing; G = 1, 2, 4, 8 (with B = 0, 1, 1, 2 and L = 2, 4, 8, 16), each
run ``--duration`` s after a ``--preroll`` s grid pre-roll, ``--repeats`` times, the
median CPU time (``time.process_time``, everything included: building the boards, the
pre-rolls, the run). Each grid runs twice, interleaved: with its samples in C (the
default of ``simulate_grid``) and in the Python loop (``compiled=False``, the same
numbers). Beside them, in the same process, the one-generator run of case 1
(``run_scenario``) over the same duration: the peer.

    python benchmarks/grid_scaling.py [--controller pi-mtpa] [--duration 0.2] [--no-python]

Real-time factor: simulated seconds (the duration) per CPU second.
"""

from __future__ import annotations

import argparse
import statistics
import time

from pmsg_nmpc.grid.model import grid_from_table
from pmsg_nmpc.grid.simulate import simulate_grid
from pmsg_nmpc.sim.build import run_scenario
from pmsg_nmpc.sim.scenario import load_scenario

MACHINE = {
    "L_d": 0.090e-3, "L_q": 0.255e-3, "lambda_m": 0.0385, "r_s": 5.3e-3, "poles": 12,
    "i_peak": 400.0, "n_max_rpm": 11400.0, "t_max": 250.0, "p_max": 125e3,
}  # fmt: skip
SIZES = ((1, 0, 2), (2, 1, 4), (4, 1, 8), (8, 2, 16))


def bus(n_gen: int, n_bat: int, n_loads: int, controller: str, duration: float, preroll: float):
    """The benchmark's grid: 40 kW of load per generator, spread over the loads."""
    sections = ("a", "b")
    data: dict = {
        "name": f"bus_{n_gen}",
        "duration_s": duration,
        "grid": {"preroll_s": preroll, "restoration": True, "pilot_node": "a"},
        "node": [
            {"name": s, "C": 2e-3, "R": 20e3, "damper_R_ohm": 0.1, "damper_C": 4e-3}
            for s in sections
        ],
        "cable": [{"name": "tie", "from": "a", "to": "b", "R_ohm": 5e-3, "L_H": 5e-6}],
        "unit": [],
        "load": [],
    }
    for k in range(n_gen):
        name = f"g{k + 1}"
        data["unit"].append({
            "name": name, "type": "generator", "controller": controller, "rating_kw": 80.0,
            "droop_V_per_kW": 0.2, "machine": MACHINE, "bus": {"C": 1e-3, "R": 10e3},
            "speed": {"speed_rpm": 4000.0},
            "sensors": {"load_current": {"filter_cutoff_hz": 300.0}},
        })  # fmt: skip
        data["cable"].append({
            "name": f"feeder{k + 1}", "from": name, "to": sections[k % 2], "R_ohm": 10e-3,
            "L_H": 10e-6,
        })  # fmt: skip
    for k in range(n_bat):
        data["unit"].append({"name": f"battery{k + 1}", "type": "battery", "node": sections[k % 2]})
    per_load = 40.0 * n_gen / n_loads
    for k in range(n_loads):
        data["load"].append({
            "name": f"load{k + 1}", "node": sections[k % 2],
            "segment": [
                {"t_s": 0.0, "type": "constant_power", "power_kw": per_load},
                {"t_s": duration / 2, "type": "constant_power", "power_kw": 1.5 * per_load},
            ],
        })  # fmt: skip
    return grid_from_table(data, f"benchmark bus of {n_gen} generators")


def cpu(fn) -> float:
    t0 = time.process_time()
    fn()
    return time.process_time() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="pi-mtpa")
    ap.add_argument("--duration", type=float, default=0.2)
    ap.add_argument("--preroll", type=float, default=0.05)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-python", action="store_true", help="skip the Python loop's runs")
    args = ap.parse_args()
    case1 = load_scenario("case1").with_options(duration=args.duration, controller=args.controller)
    grids = {sizes: bus(*sizes, args.controller, args.duration, args.preroll) for sizes in SIZES}
    simulate_grid(grids[SIZES[0]])  # warm: compiled steps, designs on disk
    loops = (True,) if args.no_python else (True, False)
    times: dict = {(sizes, c): [] for sizes in SIZES for c in loops}
    times["case1"] = []
    for _ in range(args.repeats):  # interleaved: the machine's phases hit every size
        times["case1"].append(cpu(lambda: run_scenario(case1)))
        for sizes, grid in grids.items():
            for c in loops:
                times[sizes, c].append(cpu(lambda g=grid, c=c: simulate_grid(g, compiled=c)))
    print(f"controller {args.controller}, {args.duration:g} s runs, grid pre-roll "
          f"{args.preroll:g} s, medians of {args.repeats} (CPU s)")  # fmt: skip
    med = {k: statistics.median(v) for k, v in times.items()}
    c1 = med["case1"]
    print("| generators + batteries + loads | CPU (s) | real-time factor | CPU per unit "
          "(s per simulated s) | Python loop: CPU (s) | real-time factor |")  # fmt: skip
    print("|---|---|---|---|---|---|")
    print(f"| case 1 (simulate, 1 generator) | {c1:.2f} | {args.duration / c1:.2f} | "
          f"{c1 / args.duration:.2f} | | |")  # fmt: skip
    for sizes in SIZES:
        m, units = med[sizes, True], sizes[0] + sizes[1]
        py = med.get((sizes, False))
        tail = "| |" if py is None else f"| {py:.2f} | {args.duration / py:.2f} |"
        print(f"| {' + '.join(map(str, sizes))} | {m:.2f} | {args.duration / m:.2f} | "
              f"{m / args.duration / units:.2f} {tail}")  # fmt: skip


if __name__ == "__main__":
    main()
