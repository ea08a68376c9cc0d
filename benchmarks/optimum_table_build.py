"""The static optimum's table build (``OptimumTable``), this tree against another.

    python benchmarks/optimum_table_build.py --before DIR [--repeats 3] [--builds 20]

An adapting controller rebuilds its optimum table whenever the learnt machine has moved
(``flux_estimator.RELEARN``), so the build's cost is paid many times a run. For each tree
(``--before``: the ``src`` folder of another checkout; this tree) a fresh process
reports, as CPU time (``time.process_time``; the machine may be busy with other work):

- one build of the BMW i3's table, median of ``--builds`` builds, each of a machine
  with λ_m and L_q moved by a further 0.1 % (so nothing is cached);
- the adaptive warm-up (``faults/warm_up`` as shipped: ``nmpc-tuned``, ``[nmpc] adapt``,
  the current loop's integral action), one run: its number of table builds, their CPU
  time, and the run's CPU time (pre-roll included).

The trees run interleaved, ``--repeats`` rounds; medians over the rounds.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

HERE_SRC = Path(__file__).resolve().parents[1] / "src"

CHILD = """
import json, sys, time
from dataclasses import replace
from pmsg_nmpc.control import optimum_table as ot
from pmsg_nmpc.params import bmw_i3
from pmsg_nmpc.sim.build import make_board, run_with
from pmsg_nmpc.sim.scenario import load_scenario
clock = time.process_time
builds = int(sys.argv[1])
m = bmw_i3()
ot.OptimumTable(m)  # imports and first-call costs
times = []
for k in range(builds):
    step = 1e-3 * (k + 1)
    moved = replace(m, lambda_m=m.lambda_m * (1 - step), L_q=m.L_q * (1 + step))
    t0 = clock()
    ot.OptimumTable(moved)
    times.append(clock() - t0)
spent = {"builds": 0, "build_s": 0.0}
init = ot.OptimumTable.__init__
def timed_init(self, machine):
    t0 = clock()
    init(self, machine)
    spent["builds"] += 1
    spent["build_s"] += clock() - t0
ot.OptimumTable.__init__ = timed_init
sc = load_scenario("faults/warm_up")
t0 = clock()
board = make_board(sc, sc.controller)
run_with(sc, board)
run_s = clock() - t0
times.sort()
print(json.dumps({"build_ms": 1e3 * times[len(times) // 2], "run_s": run_s, **spent}))
"""


def measure(src: Path, builds: int) -> dict:
    env = os.environ | {"PYTHONPATH": str(src)}
    out = subprocess.run(
        [sys.executable, "-c", CHILD, str(builds)], env=env, check=True, capture_output=True
    )
    return json.loads(out.stdout.decode().strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, help="src folder of the tree to compare with")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--builds", type=int, default=20)
    args = ap.parse_args()
    trees = {"after": HERE_SRC}
    if args.before:
        trees = {"before": args.before.resolve(), **trees}
    runs: dict[str, list[dict]] = {k: [] for k in trees}
    for _ in range(args.repeats):
        for name, src in trees.items():
            runs[name].append(measure(src, args.builds))
    print("| tree | one build (ms) | warm-up: builds | their CPU (s) | the run's CPU (s) |")
    print("| --- | --- | --- | --- | --- |")
    for name, rs in runs.items():

        def med(key: str, rs: list[dict] = rs) -> float:
            return statistics.median(r[key] for r in rs)

        print(
            f"| {name} | {med('build_ms'):.1f} | {med('builds'):.0f} | {med('build_s'):.2f} "
            f"| {med('run_s'):.2f} |"
        )
    if "before" in runs:
        b, a = runs["before"], runs["after"]
        for key in ("build_ms", "build_s", "run_s"):
            ratio = statistics.median(r[key] for r in b) / statistics.median(r[key] for r in a)
            print(f"{key} before/after: {ratio:.2f}×")


if __name__ == "__main__":
    main()
