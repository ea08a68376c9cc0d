"""Sweep throughput: a 64-run case-1 sweep on a 2-worker local Dask cluster beside the same
runs one after another in this process.

    python benchmarks/sweep_throughput.py [--runs 64] [--workers 2] [--json]

Case 1 (NMPC, averaged model, 0.1 s), the step's level over 45 → 80 kW. The serial loop
runs each point with ``pmsg_nmpc.sweep.run.run_serial`` (``run_scenario`` +
``compute_metrics``, the worker's own function) after one warm-up run; the sweep is
``run_sweep`` into a temporary folder (rows to Parquet as they arrive), timed from
submission to the last row written, after the same warm-up run on every worker (the
cluster's start-up and that warm-up are reported apart). Reports:

- ``speedup``: serial time / sweep time;
- ``overhead_in_task``: Σ (task wall time − simulation wall time) / Σ simulation wall time
  over the rows (scenario set-up, controller construction, metrics, row);
- ``overhead_total``: (sweep time × workers − Σ simulation wall time) / Σ simulation
  wall time: everything that is not simulation (scheduling, transfer, writing, idle
  workers at the end, the workers' first-run warm-up).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from pmsg_nmpc.sweep.run import dask_client, run_point, run_serial, run_sweep
from pmsg_nmpc.sweep.spec import distinct, expand, parse_sweep


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--runs", type=int, default=64)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        spec = parse_sweep(
            {
                "name": "throughput",
                "base": "case1",
                "grid": {"load.1.bus_power_kw": {"linspace": [45.0, 80.0, args.runs]}},
            },
            Path(tmp) / "throughput.toml",
        )
        runs = distinct(expand(spec))
        run_serial(runs[:1])  # warm-up: imports, first design, solver library
        t0 = time.perf_counter()
        serial_rows = run_serial(runs)
        serial_s = time.perf_counter() - t0
        t0 = time.perf_counter()
        with dask_client(workers=args.workers) as client:
            startup_s = time.perf_counter() - t0
            t0 = time.perf_counter()  # the same warm-up on every worker
            client.run(run_point, runs[0].scenario, runs[0].key)
            warm_up_s = time.perf_counter() - t0
            outcome = run_sweep(spec, Path(tmp) / "out", client, runs)
        from pmsg_nmpc.sweep.store import read_rows

        rows = read_rows(Path(tmp) / "out")
    assert len(rows) == len(runs) and not outcome.lost
    sim = sum(r["sim_wall_time_s"] for r in rows)
    task = sum(r["wall_time_s"] for r in rows)
    serial_sim = sum(r["sim_wall_time_s"] for r in serial_rows)
    result = {
        "runs": len(runs),
        "workers": outcome.workers,
        "serial_s": serial_s,
        "sweep_s": outcome.elapsed_s,
        "cluster_startup_s": startup_s,
        "speedup": serial_s / outcome.elapsed_s,
        "worker_warm_up_s": warm_up_s,
        "speedup_with_warm_up": serial_s / (outcome.elapsed_s + warm_up_s),
        "serial_overhead": (serial_s - serial_sim) / serial_sim,
        "overhead_in_task": (task - sim) / sim,
        "overhead_total": (outcome.elapsed_s * outcome.workers - sim) / sim,
        "mean_sim_s": sim / len(rows),
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return
    print(
        f"{result['runs']} runs: serial {serial_s:.1f} s, sweep on {outcome.workers} workers "
        f"{outcome.elapsed_s:.1f} s (+ {startup_s:.1f} s cluster start-up): "
        f"{result['speedup']:.2f}x ({result['speedup_with_warm_up']:.2f}x counting the workers' "
        f"warm-up of {warm_up_s:.1f} s); overhead beyond the simulation: "
        f"{100 * result['overhead_in_task']:.1f} % in the task, "
        f"{100 * result['overhead_total']:.1f} % in all (serial loop "
        f"{100 * result['serial_overhead']:.1f} %); mean simulation {result['mean_sim_s']:.3f} s"
    )


if __name__ == "__main__":
    main()
