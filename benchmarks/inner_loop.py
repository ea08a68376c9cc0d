"""Simulator cost per 25 µs sample and real-time factor, this tree against another.

    python benchmarks/inner_loop.py --before DIR [--repeats 3] [--duration 1.0]

For each model (averaged, switching) a fresh process runs case 1 for ``--duration``
simulated seconds (caches warm, one short unmeasured run first) and reports the CPU time
of the run (``time.process_time`` around ``run_scenario``, pre-rolls included), the
simulator's loop time per recorded sample (everything: pre-rolls and NMPC included), the
inner loop's time per sample (plant, current loop, protection and the simulator's own
work: the loop less its reduced-model pre-roll and its outer-controller steps, over the
full-loop samples) and the real-time factor (simulated seconds per CPU second). The
trees run interleaved: ``--before`` (the ``src`` folder of another checkout), this
tree, and this tree with ``PMSG_NMPC_COMPILED=0`` (its Python references). Medians
over the repeats.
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

# The child times the simulator's loop apart from what is not the inner loop: the
# reduced-model pre-roll (run_reduced_loop) and the outer controller's steps (the NMPC),
# both wrapped with a timer (≈ 0.1 µs per call, once per 0.5 ms outer period).
CHILD = """
import json, sys, time
try:
    from pmsg_nmpc.sim import build as system
    from pmsg_nmpc.sim import loop as sim
    from pmsg_nmpc.sim.scenario import load_scenario
except ImportError:  # a tree from before the package's folders (sim.py, system.py)
    from pmsg_nmpc import sim, system
    from pmsg_nmpc.scenario import load_scenario
spent = {"loop": 0.0, "reduced": 0.0, "outer": 0.0}
clock = time.process_time  # CPU time: the machine may be busy with other work
simulate = sim.simulate
def timed_simulate(*a, **k):
    t0 = clock()
    out = simulate(*a, **k)
    spent["loop"] += clock() - t0
    return out
sim.simulate = timed_simulate
system.simulate = timed_simulate
reduced = sim.run_reduced_loop
def timed_reduced(*a, **k):
    t0 = clock()
    out = reduced(*a, **k)
    spent["reduced"] += clock() - t0
    spent["outer"] = 0.0  # the reduced loop's outer steps are counted in it
    return out
sim.run_reduced_loop = timed_reduced
make_outer = system.make_outer_loop
def timed_outer(*a, **k):
    outer = make_outer(*a, **k)
    step = outer.step
    def timed_step(*s):
        t0 = clock()
        out = step(*s)
        spent["outer"] += clock() - t0
        return out
    outer.step = timed_step
    return outer
system.make_outer_loop = timed_outer
sc = load_scenario("case1").with_options(model=sys.argv[1], duration=float(sys.argv[2]))
system.run_scenario(sc.with_options(duration=0.005))
spent.update(loop=0.0, reduced=0.0, outer=0.0)
c0 = time.process_time()
r = system.run_scenario(sc)
cpu = time.process_time() - c0
samples = len(r.data) + round(sim.PREROLL_FULL_S / r.T_s_inner)
inner = spent["loop"] - spent["reduced"] - spent["outer"]
print(json.dumps({"cpu": cpu, "loop_us": 1e6 * spent["loop"] / len(r.data),
                  "inner_us": 1e6 * inner / samples}))
"""


def measure(src: Path, model: str, duration: float, compiled: bool = True) -> dict:
    env = dict(os.environ, PYTHONPATH=str(src), PMSG_NMPC_COMPILED="1" if compiled else "0")
    out = subprocess.run(
        [sys.executable, "-c", CHILD, model, str(duration)],
        env=env,
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, help="src folder of the tree to compare with")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--duration", type=float, default=1.0)
    args = ap.parse_args()
    variants = {"after": (HERE_SRC, True), "after, Python": (HERE_SRC, False)}
    if args.before:
        variants = {"before": (args.before.resolve(), True), **variants}
    print(
        f"{'model':10} {'tree':14} {'CPU s':>7} {'loop µs/sample':>15} {'inner µs/sample':>16}"
        f" {'sim s / CPU s':>14}"
    )
    for model in ("averaged", "switching"):
        runs: dict[str, list[dict]] = {k: [] for k in variants}
        for _ in range(args.repeats):
            for name, (src, compiled) in variants.items():
                runs[name].append(measure(src, model, args.duration, compiled))
        for name, rs in runs.items():
            cpu = statistics.median(r["cpu"] for r in rs)
            loop = statistics.median(r["loop_us"] for r in rs)
            inner = statistics.median(r["inner_us"] for r in rs)
            print(
                f"{model:10} {name:14} {cpu:7.2f} {loop:15.1f} {inner:16.1f}"
                f" {args.duration / cpu:14.2f}"
            )
        if "before" in runs:
            for key in ("loop_us", "inner_us"):
                b = statistics.median(r[key] for r in runs["before"])
                a = statistics.median(r[key] for r in runs["after"])
                print(f"{model:10} {key} before/after: {b / a:.2f}×", flush=True)


if __name__ == "__main__":
    main()
