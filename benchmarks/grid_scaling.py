"""Cost of a grid run against its number of units: real-time factor and cost per unit.

A bus of G generators (the BMW i3 machine at 4000 rpm, each on its own feeder), B
batteries and L constant-power loads on two bus sections joined by a tie, the averaged
model, droop sharing; G = 1, 2, 4, 8 (with B = 0, 1, 1, 2 and L = 2, 4, 8, 16), each
run ``--duration`` s after a ``--preroll`` s grid pre-roll, ``--repeats`` times, the
median CPU time (``time.process_time``, everything included: building the boards, the
pre-rolls, the run). Each grid runs twice, interleaved: with its samples in C (the
default of ``simulate_grid``) and in the Python loop (``compiled=False``, the same
numbers). Beside them, in the same process, the one-generator run of case 1
(``run_scenario``) over the same duration: the peer. With ``--backend`` (one or more of
the NMPC's backends, e.g. ``codegen embedded``) every generator's ``[nmpc] backend`` and
case 1's are set to each in turn, the runs of every backend interleaved in one process.
``--model switching`` gives every generator (and case 1) the switching plant; such a
grid runs in the Python loop whatever ``compiled`` says, so its runs are not repeated
with ``compiled=False``.

    python benchmarks/grid_scaling.py [--controller pi-mtpa] [--duration 0.2] [--no-python]
    python benchmarks/grid_scaling.py --controller nmpc --backend codegen embedded
    python benchmarks/grid_scaling.py --controller nmpc --backend codegen embedded --shipped

``--shipped``: instead, the shipped grids (``microgrid/*``) with ``--controller`` on every
generator, droop and coordinated sharing, once per backend: per event the pilot node's
dip, the lowest node, the settling time and the level it settles at (``pmsg-nmpc
compare``'s table), and the CPU time of each run.

Real-time factor: simulated seconds (the duration) per CPU second.
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import replace

from pmsg_nmpc.grid.model import grid_from_table
from pmsg_nmpc.grid.simulate import simulate_grid
from pmsg_nmpc.sim.build import run_scenario
from pmsg_nmpc.sim.scenario import load_scenario

MACHINE = {
    "L_d": 0.090e-3, "L_q": 0.255e-3, "lambda_m": 0.0385, "r_s": 5.3e-3, "poles": 12,
    "i_peak": 400.0, "n_max_rpm": 11400.0, "t_max": 250.0, "p_max": 125e3,
}  # fmt: skip
SIZES = ((1, 0, 2), (2, 1, 4), (4, 1, 8), (8, 2, 16))


def bus(
    n_gen: int,
    n_bat: int,
    n_loads: int,
    controller: str,
    duration: float,
    preroll: float,
    backend: str | None = None,
):
    """The benchmark's grid: 40 kW of load per generator, spread over the loads; with
    ``backend`` every generator's NMPC solves with it."""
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
        if backend is not None:
            data["unit"][-1]["nmpc"] = {"backend": backend}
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
    ap.add_argument(
        "--backend", nargs="+", default=[None], help="the NMPC's backend(s), e.g. codegen embedded"
    )
    ap.add_argument("--model", default=None, help="every generator's rectifier model")
    ap.add_argument("--shipped", action="store_true", help="the shipped grids' events instead")
    args = ap.parse_args()
    backends = args.backend
    if args.shipped:
        return shipped(args.controller, backends)
    cases, grids = {}, {}
    for be in backends:
        case1 = load_scenario("case1").with_options(
            duration=args.duration, controller=args.controller, model=args.model
        )
        if be is not None:
            case1 = replace(case1, nmpc=replace(case1.nmpc, backend=be))
        cases[be] = case1
        for sizes in SIZES:
            grids[be, sizes] = bus(
                *sizes, args.controller, args.duration, args.preroll, backend=be
            ).with_model(args.model)
        simulate_grid(grids[be, SIZES[0]])  # warm: compiled steps, designs on disk
    loops = (True,) if args.no_python or args.model == "switching" else (True, False)
    times: dict = {(key, c): [] for key in grids for c in loops}
    times |= {("case1", be): [] for be in backends}
    for _ in range(args.repeats):  # interleaved: the machine's phases hit every size
        for be in backends:
            times["case1", be].append(cpu(lambda c=cases[be]: run_scenario(c)))
            for sizes in SIZES:
                for c in loops:
                    grid = grids[be, sizes]
                    times[(be, sizes), c].append(
                        cpu(lambda g=grid, c=c: simulate_grid(g, compiled=c))
                    )
    med = {k: statistics.median(v) for k, v in times.items()}
    for be in backends:
        print(f"controller {args.controller}, backend {be or 'the default'}, model "
              f"{args.model or 'averaged'}, "
              f"{args.duration:g} s runs, grid pre-roll {args.preroll:g} s, medians of "
              f"{args.repeats} (CPU s)")  # fmt: skip
        c1 = med["case1", be]
        print("| generators + batteries + loads | CPU (s) | real-time factor | CPU per unit "
              "(s per simulated s) | Python loop: CPU (s) | real-time factor |")  # fmt: skip
        print("|---|---|---|---|---|---|")
        print(f"| case 1 (simulate, 1 generator) | {c1:.2f} | {args.duration / c1:.2f} | "
              f"{c1 / args.duration:.2f} | | |")  # fmt: skip
        for sizes in SIZES:
            m, units = med[(be, sizes), True], sizes[0] + sizes[1]
            py = med.get(((be, sizes), False))
            tail = "| |" if py is None else f"| {py:.2f} | {args.duration / py:.2f} |"
            print(f"| {' + '.join(map(str, sizes))} | {m:.2f} | {args.duration / m:.2f} | "
                  f"{m / args.duration / units:.2f} {tail}")  # fmt: skip
        print()


def shipped(controller: str, backends: list[str | None]) -> None:
    """The shipped grids' event table with each backend, side by side."""
    from pmsg_nmpc.grid.metrics import energy_balance, grid_checks, grid_metrics
    from pmsg_nmpc.grid.model import load_grid, shipped_grids
    from pmsg_nmpc.grid.run import event_table
    from pmsg_nmpc.sim.requirements import verdict

    print(f"controller {controller} on every generator; per event: pilot dip (V), lowest "
          "node (V), settling ±1 % (ms), pilot settles at (V)")  # fmt: skip
    print("| grid | sharing | backend | event (s) | pilot dip (V) | lowest node (V) | "
          "settling (ms) | settles at (V) | CPU (s) | energy balance | verdict |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in shipped_grids():
        for sharing in ("droop", "coordinated"):
            for be in backends:
                grid = load_grid(name)
                grid = replace(grid, params=replace(grid.params, sharing=sharing))
                units = []
                for u in grid.generators:
                    sc = replace(u.scenario, controller=controller)
                    if be is not None:
                        sc = replace(sc, nmpc=replace(sc.nmpc, backend=be))
                    units.append(replace(u, scenario=sc))
                grid = replace(grid, generators=tuple(units))
                t0 = time.process_time()
                result = simulate_grid(grid)
                used = time.process_time() - t0
                balance = energy_balance(result)["relative"]
                passed = verdict(grid_checks(result, grid_metrics(result)))["passed"]
                word = "passed" if passed else "FAILED"
                for row in event_table(result):
                    print(f"| {name} | {sharing} | {be or 'default'} | {row['t_s']:.3f} | "
                          f"{_f(row['pilot_dip_V'])} | {_f(row['lowest_node_V'])} | "
                          f"{_f(row['settling_ms'])} | {_f(row['pilot_steady_V'])} | "
                          f"{used:.2f} | {balance:.1e} | {word} |")  # fmt: skip


def _f(value: float | None) -> str:
    return "—" if value is None else f"{value:.1f}"


if __name__ == "__main__":
    main()
