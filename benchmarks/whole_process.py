"""CPU time and peak memory of whole `pmsg-nmpc` commands, this tree against another.

    python benchmarks/whole_process.py --before DIR [--repeats 5] [--only simulate,optimal]
        [--no-bytecode-cache]
    python benchmarks/whole_process.py --long [--before DIR]   # the 10 s runs, once each

Each command runs as a fresh process (``python -m pmsg_nmpc.cli ...``) with the caches
warm (one unmeasured run first); CPU = user + system time of the child
(``resource.getrusage(RUSAGE_CHILDREN)``), peak RSS from the same (``ru_maxrss``). With
``--before DIR`` (the ``src`` folder of another checkout, e.g. a git worktree of the
commit before) each repeat runs that tree, then this one, interleaved, and the table
gives both medians and their ratio. Output folders go to a temporary directory.

The children run as Python runs by default: the warm-up run leaves the modules' bytecode
in ``__pycache__`` and the measured runs load it. An environment that sets
``PYTHONDONTWRITEBYTECODE`` (as some containers do) makes every process compile every
module of the project from source again (≈ 0.1 s of CPU per command); the benchmark
removes it from the children's environment, and ``--no-bytecode-cache`` sets it instead,
to measure that case.
"""

from __future__ import annotations

import argparse
import math
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE_SRC = Path(__file__).resolve().parents[1] / "src"

COMMANDS = {
    "simulate": ["simulate", "case1", "--out", "{out}"],
    "simulate --no-plots": ["simulate", "case1", "--no-plots", "--out", "{out}"],
    "optimal": ["optimal", "--speed-rpm", "7000", "--power-kw", "43.5"],
    "tune-current": ["tune-current"],
    "map": ["map", "--out", "{out}"],
    # --report-only: pi-id0 fails case 1's requirements (it loses the bus), which is exit 1
    "compare": ["compare", "case1", "--report-only", "--out", "{out}"],
}
LONG = {
    "10 s averaged": ["simulate", "case1", "--duration", "10", "--no-plots", "--out", "{out}"],
    "10 s switching": [
        "simulate", "case1", "--model", "switching", "--duration", "10", "--no-plots",
        "--out", "{out}",
    ],
    # the commit before refuses switching runs over 5 s
    "5 s switching": [
        "simulate", "case1", "--model", "switching", "--duration", "5", "--no-plots",
        "--out", "{out}",
    ],
}  # fmt: skip


def run(src: Path, args: list[str], out: Path, bytecode_cache: bool = True) -> tuple[float, float]:
    """(CPU s, peak RSS MiB) of one command in a fresh process on the tree ``src``."""
    env = dict(os.environ, PYTHONPATH=str(src))
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    if not bytecode_cache:
        env["PYTHONDONTWRITEBYTECODE"] = "1"
    argv = [sys.executable, "-m", "pmsg_nmpc.cli", *(a.format(out=out) for a in args)]
    # A child of its own per command: RUSAGE_CHILDREN then covers exactly this one
    # (the grandchild's counters reach us when it is reaped).
    code = (
        "import resource, subprocess, sys; "
        "r = subprocess.run(sys.argv[1:], stdout=subprocess.DEVNULL); "
        "u = resource.getrusage(resource.RUSAGE_CHILDREN); "
        "print(u.ru_utime + u.ru_stime, u.ru_maxrss, r.returncode)"
    )
    res = subprocess.run([sys.executable, "-c", code, *argv], env=env, capture_output=True)
    cpu, rss_kib, rc = res.stdout.split()
    if int(rc) != 0:
        raise SystemExit(f"failed ({rc}): {' '.join(argv)}")
    return float(cpu), float(rss_kib) / 1024.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--before", type=Path, help="src folder of the tree to compare with")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--only", help="comma-separated command names (default: all)")
    ap.add_argument("--long", action="store_true", help="the 10 s runs instead, once each")
    ap.add_argument(
        "--no-bytecode-cache",
        action="store_true",
        help="children with PYTHONDONTWRITEBYTECODE=1: every module compiled in every run",
    )
    args = ap.parse_args()
    table = LONG if args.long else COMMANDS
    names = args.only.split(",") if args.only else list(table)
    trees = {"after": HERE_SRC} | ({"before": args.before.resolve()} if args.before else {})
    repeats = 1 if args.long else args.repeats
    cache = not args.no_bytecode_cache
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "out"
        print(f"{'command':22} {'tree':7} {'median CPU s':>12} {'min':>6} {'peak RSS MiB':>13}")
        for name in names:
            cmd = table[name]
            if not args.long:
                for src in trees.values():
                    run(src, cmd, out, cache)  # warm: solver, design cache, bytecode
            cpu: dict[str, list[float]] = {k: [] for k in trees}
            rss: dict[str, list[float]] = {k: [] for k in trees}
            for _ in range(repeats):
                for tree in ("before", "after"):
                    if tree in trees:
                        try:
                            c, m = run(trees[tree], cmd, out, cache)
                        except SystemExit as exc:  # e.g. a duration the tree refuses
                            print(f"{name:22} {tree:7} {exc}", flush=True)
                            c, m = math.nan, math.nan
                        cpu[tree].append(c)
                        rss[tree].append(m)
            for tree in trees:
                print(
                    f"{name:22} {tree:7} {statistics.median(cpu[tree]):12.2f} "
                    f"{min(cpu[tree]):6.2f} {statistics.median(rss[tree]):13.0f}",
                    flush=True,
                )
            if "before" in trees:
                ratio = statistics.median(cpu["after"]) / statistics.median(cpu["before"])
                print(f"{name:22} after/before CPU {ratio:.2f}", flush=True)


if __name__ == "__main__":
    main()
