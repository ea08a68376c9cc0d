"""The real-time static optimum (``pi-mtpa``'s allocation) against the global search.

    python benchmarks/static_optimum.py [--points N] [--seed S] [--json]

N random operating points over the BMW i3's envelope (speed 500 rpm to n_max, v_dc in
the bus bounds 420–670 V, power up to 5 % beyond the deliverable maximum). Per method:
median, p99 and max wall time of one call (µs) and, for the table, the largest distance
(A) from the global search's point. Then ``PiBaseline.step`` of ``pi-mtpa`` (the whole
real-time step) on the same points, and the table's build time.
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np

from pmsg_nmpc.control.baselines import MtpaAllocation, PiBaseline
from pmsg_nmpc.control.optimal import deliverable_optimum, max_deliverable_power
from pmsg_nmpc.control.optimum_table import OptimumTable
from pmsg_nmpc.params import BusParams, bmw_i3


def stats(times_us: list[float]) -> dict:
    t = np.array(times_us)
    return {
        "median_us": float(np.median(t)),
        "p99_us": float(np.percentile(t, 99)),
        "max_us": float(t.max()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=300)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    m, bus = bmw_i3(), BusParams()
    t0 = time.perf_counter()
    table = OptimumTable(m)
    build_s = time.perf_counter() - t0
    rng = np.random.default_rng(args.seed)
    points = []
    while len(points) < args.points:
        speed = float(rng.uniform(500.0, m.n_max_rpm))
        v_dc = float(rng.uniform(bus.v_min, bus.v_max))
        p_max = max_deliverable_power(m, speed, v_dc, include_rs=True)
        if p_max > 0:
            points.append((speed, v_dc, float(rng.uniform(1e-3, 1.05)) * p_max))
    exact_t, table_t, error = [], [], 0.0
    for speed, v_dc, power in points:
        w = m.omega_r(speed)
        t0 = time.perf_counter_ns()
        ex = deliverable_optimum(m, speed, power, v_dc, include_rs=True)
        t1 = time.perf_counter_ns()
        tb = table.solve(power, v_dc, w, m.r_s)
        t2 = time.perf_counter_ns()
        exact_t.append((t1 - t0) * 1e-3)
        table_t.append((t2 - t1) * 1e-3)
        if ex is not None and tb is not None:
            error = max(error, math.hypot(ex[0].i_d - tb.i_d, ex[0].i_q - tb.i_q))
    pi = PiBaseline("pi-mtpa", MtpaAllocation(m), bus)
    step_t = []
    for speed, v_dc, power in points:
        i_load = (power - v_dc**2 / bus.R) / v_dc
        pi.reset()
        step_t.append(pi.step(v_dc, i_load, m.omega_r(speed))[2].solve_time_us)
    report = {
        "points": len(points),
        "table_build_s": build_s,
        "global_search": stats(exact_t),
        "table": stats(table_t) | {"max_error_A": error},
        "pi_mtpa_step": stats(step_t),
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return
    print(f"{len(points)} points; table built in {build_s * 1e3:.1f} ms")
    for key in ("global_search", "table", "pi_mtpa_step"):
        r = report[key]
        print(
            f"{key:>14}: median {r['median_us']:.1f} µs, p99 {r['p99_us']:.1f}, "
            f"max {r['max_us']:.1f}"
        )
    print(f"largest distance table - global search: {error:.2e} A")


if __name__ == "__main__":
    main()
