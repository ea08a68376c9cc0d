"""Agreement of the exported C controller with the Python controller (docs/deployment.md).

    python benchmarks/sil_agreement.py [--faults]

For case1 and case2 on the averaged and switching models: the same simulation
(``system.run_with``) with the Python board the C mirrors
(``export.board.reference_board``) and with the C board (``export.board.CBoard``),
double and float builds. Prints the largest difference over every sample of the duties
(double vs Python) and of v_dc and the currents (float vs double), the fallback
counts (the comparison holds for runs without fallbacks) and whether every NMPC step took
the same SQP iterations. With ``--faults``, also every scenario of the shipped fault
library (double build): the duties, the load estimate (without a load sensor), the
iterations, the fallbacks and the trips of both.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from pmsg_nmpc.errors import PmsgNmpcError
from pmsg_nmpc.export import export_c
from pmsg_nmpc.export.board import CBoard, reference_board
from pmsg_nmpc.export.c_library import compile_shared
from pmsg_nmpc.sim.build import run_with
from pmsg_nmpc.sim.scenario import load_scenario, shipped_faults


def python_run(sc):
    return run_with(sc, reference_board(sc))


def c_run(sc, library: Path):
    return run_with(sc, CBoard(library, sc))


def same_iterations(a, b) -> str:
    return (
        "equal"
        if [s.iterations for s in a.outer_stats] == [s.iterations for s in b.outer_stats]
        else "differ"
    )


def largest(a, b, cols) -> float:
    """Largest difference over the samples both runs have (a run that trips or loses the
    bus earlier ends earlier)."""
    n = min(len(a.data), len(b.data))
    return max(float(np.max(np.abs(a[c][:n] - b[c][:n]))) for c in cols)


def faults(tmp: Path) -> None:
    print(
        "\n| fault | max |Δd| | max |Δi_L estimate| | iterations | fallbacks Python / C "
        "| trips Python / C (cause, t ms) |"
    )
    print("| --- | ---: | ---: | --- | --- | --- |")
    for name in shipped_faults():
        sc = load_scenario(name)
        d = tmp / name.replace("/", "_")
        try:
            export_c(sc, d, example=False)
        except PmsgNmpcError as exc:  # e.g. nmpc-tuned: only the NMPC with u° = 0 is exported
            print(f"| {name} | not exported: {exc} | | | | |")
            continue
        py, c = python_run(sc), c_run(sc, compile_shared(d, d / "libctrl.so"))
        estimate = "—" if sc.load_measured else f"{largest(py, c, ('i_load_ctrl',)):.1e}"
        counts = [
            "+".join(
                f"{sum(s.applied == a for s in r.outer_stats)} {a}"
                for a in sorted({s.applied for s in r.outer_stats if s.fallback})
            )
            or "0"
            for r in (py, c)
        ]
        trips = [", ".join(f"{t.cause} {1e3 * t.t_s:.3f}" for t in r.trips) or "—" for r in (py, c)]
        print(
            f"| {name} | {largest(py, c, ('d_d', 'd_q')):.1e} | {estimate} "
            f"| {same_iterations(py, c)} "
            f"| {' / '.join(map(str, counts))} | {' / '.join(trips)} |"
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--faults", action="store_true", help="also the fault library")
    args = ap.parse_args()
    print(
        "| case | model | max |Δd| C double vs Python | max |Δv_dc| float vs double (V) "
        "| max |Δi_d|, |Δi_q| float vs double (A) | iterations | fallbacks Python / C / C float |"
    )
    print("| --- | --- | ---: | ---: | ---: | --- | --- |")
    with tempfile.TemporaryDirectory() as tmp:
        for case in ("case1", "case2"):
            d = Path(tmp) / case
            export_c(load_scenario(case), d, example=False)
            lib = compile_shared(d, d / "libctrl.so")
            lib_f = compile_shared(d, d / "libctrl_f.so", precision="float")
            for model in ("averaged", "switching"):
                sc = load_scenario(case).with_options(model=model)
                py, c, f = python_run(sc), c_run(sc, lib), c_run(sc, lib_f)
                counts = [sum(s.fallback for s in r.outer_stats) for r in (py, c, f)]
                print(
                    f"| {case} | {model} | {largest(py, c, ('d_d', 'd_q')):.1e} "
                    f"| {largest(c, f, ('v_dc',)):.1e} | {largest(c, f, ('i_d', 'i_q')):.1e} "
                    f"| {same_iterations(py, c)} "
                    f"| {' / '.join(map(str, counts))} |"
                )
        if args.faults:
            faults(Path(tmp))


if __name__ == "__main__":
    main()
