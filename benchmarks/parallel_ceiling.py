"""How much two processes gain on this machine, without any scheduler: the ceiling for a
sweep on 2 workers.

    python benchmarks/parallel_ceiling.py [--runs 16]

Runs case 1 (NMPC, averaged model) ``runs`` times in this process, then ``runs / 2`` times
in each of two independent processes started together (``concurrent.futures``, no Dask,
no result writing), each after one warm-up run. Prints the serial time, each process's
time and their ratio: what two identical, independent simulations gain over one after
the other here.
"""

from __future__ import annotations

import argparse
import time
from concurrent.futures import ProcessPoolExecutor


def simulate(runs: int) -> float:
    """Wall time (s) of ``runs`` case-1 runs after one warm-up run."""
    import pmsg_nmpc as pn

    scenario = pn.load_scenario("case1")
    pn.run_scenario(scenario)
    start = time.perf_counter()
    for _ in range(runs):
        pn.run_scenario(scenario)
    return time.perf_counter() - start


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=16)
    args = ap.parse_args()
    serial = simulate(args.runs)
    with ProcessPoolExecutor(2) as pool:
        halves = list(pool.map(simulate, [args.runs // 2, args.runs - args.runs // 2]))
    print(
        f"{args.runs} runs: serial {serial:.2f} s; two processes {halves[0]:.2f} / "
        f"{halves[1]:.2f} s: {serial / max(halves):.2f}x"
    )


if __name__ == "__main__":
    main()
