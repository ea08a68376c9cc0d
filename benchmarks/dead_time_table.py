"""The dead-time compensation's steady-state current errors: docs/current_loop.md's table.

For each row of the table, the mean of i − i* (A, d and q, the sampled currents) over the
row's window: the last 5 ms of the run, or 35–40 ms for case 1's first level (43.5 kW);
``faults/dead_time_3us`` (case 1 on the switching model at 7000 rpm) and
``faults/dead_time_4us_ramp_down`` (ending at 43.5 kW, 5000 rpm), with the bridge's dead
time and the law's compensation both set to the row's t_d. ``--off`` adds the
uncompensated column and ``--integral`` the compensated one with ``integral_action``.

    python benchmarks/dead_time_table.py [--off] [--integral]
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np

from pmsg_nmpc import load_scenario, run_scenario

CASE1 = "faults/dead_time_3us"
RAMP = "faults/dead_time_4us_ramp_down"
ALL = ("nmpc", "nmpc-tuned", "pi-mtpa", "pi-id0")
THREE = ("nmpc", "nmpc-tuned", "pi-mtpa")
FIRST_LEVEL = (0.035, 0.04)  # s: case 1's 43.5 kW level, before the step at 40 ms
END = (-5e-3, 0.0)  # the last 5 ms
# (scenario, t_d, controllers, windows)
ROWS = (
    (CASE1, 3e-6, ALL, (FIRST_LEVEL, END)),
    (RAMP, 4e-6, ALL, (END,)),
    (CASE1, 1e-6, THREE, (FIRST_LEVEL, END)),
    (CASE1, 2e-6, THREE, (FIRST_LEVEL, END)),
    (RAMP, 1e-6, THREE, (END,)),
    (RAMP, 2e-6, THREE, (END,)),
)


def steady_error(name: str, controller: str, t_d: float, comp: float, windows, integral=False):
    """Mean i_d − i_d*, i_q − i_q* (A) over each window of one run."""
    sc = load_scenario(name).with_options(dead_time=t_d)
    cl = dataclasses.replace(sc.current_loop, dead_time_comp_s=comp, integral_action=integral)
    r = run_scenario(dataclasses.replace(sc, current_loop=cl), controller)
    t, end = r["t"], r["t"][-1]
    out = []
    for a, b in windows:
        if a < 0:
            a, b = end + a, end + 1.0
        w = (t >= a) & (t < b)
        out.append(
            (
                float(np.mean(r["i_d"][w] - r["i_d_ref"][w])),
                float(np.mean(r["i_q"][w] - r["i_q_ref"][w])),
            )
        )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--off", action="store_true", help="also the uncompensated column")
    parser.add_argument("--integral", action="store_true", help="also with integral_action")
    args = parser.parse_args()
    print("| scenario | t_d (µs) | controller | window | compensated | off | + integral |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for name, t_d, controllers, windows in ROWS:
        for controller in controllers:
            on = steady_error(name, controller, t_d, t_d, windows)
            off = steady_error(name, controller, t_d, 0.0, windows) if args.off else None
            both = None
            if args.integral:
                both = steady_error(name, controller, t_d, t_d, windows, True)
            for n, window in enumerate(windows):
                label = "end" if window == END else f"{window[0] * 1e3:g}–{window[1] * 1e3:g} ms"
                cells = [
                    "({:.2f}, {:.2f})".format(*x[n]) if x is not None else ""
                    for x in (on, off, both)
                ]
                row = f"| {name} | {t_d * 1e6:g} | {controller} | {label} | "
                print(row + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
