"""Time to write a long run's files (timeseries.csv, timeseries.mat, metrics.json),
this tree against another.

    python benchmarks/write_files.py --before DIR [--duration 10] [--repeats 3]

A fresh process per tree simulates case 1 (averaged) for ``--duration`` s, then times
``write_atomically`` of the files ``simulate --no-plots`` writes but report.html (wall and
CPU of that call alone, median over the repeats in the same process; the CPU is the
process's, the manifest's hashing threads included) and prints the files' sizes.
``--before`` is the ``src`` folder of another checkout; the trees run one after the
other.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

HERE_SRC = Path(__file__).resolve().parents[1] / "src"

CHILD = """
import json, statistics, sys, tempfile, time
from pathlib import Path
from pmsg_nmpc.sim.metrics import compute_metrics
from pmsg_nmpc.io.result_files import json_writer, timeseries_writers, write_atomically
from pmsg_nmpc.sim.scenario import load_scenario
from pmsg_nmpc.sim.build import run_scenario
sc = load_scenario("case1").with_options(duration=float(sys.argv[1]))
result = run_scenario(sc)
metrics = compute_metrics(result, sc.plant_machine, sc.plant_bus)
walls, cpus = [], []
with tempfile.TemporaryDirectory() as tmp:
    for _ in range(int(sys.argv[2])):
        w0, c0 = time.perf_counter(), time.process_time()
        writers = timeseries_writers(result, sc.plant_machine, {"scenario": sc})
        writers["metrics.json"] = json_writer(metrics)
        files = write_atomically(Path(tmp) / "out", writers, kind="simulate")
        walls.append(time.perf_counter() - w0)
        cpus.append(time.process_time() - c0)
    sizes = {f.name: f.stat().st_size for f in files}
print(json.dumps({"wall": statistics.median(walls), "cpu": statistics.median(cpus),
                  "sizes": sizes}))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, help="src folder of the tree to compare with")
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    trees = ({"before": args.before.resolve()} if args.before else {}) | {"after": HERE_SRC}
    for name, src in trees.items():
        env = dict(os.environ, PYTHONPATH=str(src))
        out = subprocess.run(
            [sys.executable, "-c", CHILD, str(args.duration), str(args.repeats)],
            env=env,
            capture_output=True,
            text=True,
            check=True,
        )
        r = json.loads(out.stdout.strip().splitlines()[-1])
        mb = {k: round(v / 1e6, 1) for k, v in r["sizes"].items()}
        print(f"{name:7} write wall {r['wall']:.2f} s, CPU {r['cpu']:.2f} s; sizes MB {mb}")


if __name__ == "__main__":
    main()
