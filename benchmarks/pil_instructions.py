"""Instructions per call of the exported controller on the emulated Cortex-M targets.

Runs ``pmsg-nmpc pil`` (export, cross-compile, QEMU -icount shift=0 in closed loop with
the plant) for case 1, case 2 and the three ``limits/`` scenarios on each target and
prints the table of docs/deployment.md: per target and scenario, the current loop's
sample (ctrl_step without the NMPC) and the NMPC's sample (ctrl_step with it): median and
max and the cold first NMPC step; against the host's SIL run of the same C (CBoard),
the largest duty difference; and the target's NMPC answers against the host's converged
solution of the same NLP: the largest |Δu| where the answer met the tolerances, the
median and largest |Δu| of the real-time iterations in closed loop (after the
pre-roll), and how many of those lie outside the current circle or the voltage ellipse.

    python benchmarks/pil_instructions.py [--targets cortex-m7 cortex-m4f] [--json]
        [--opt=-O2]

``--opt`` replaces the optimisation flags of the firmware build (default
``export.pil.OPT_FLAGS``, ``-O3 -funroll-loops``; the host library's are ``-O2``).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from pmsg_nmpc.export import pil
from pmsg_nmpc.export.board import CBoard
from pmsg_nmpc.export.c_library import compile_shared
from pmsg_nmpc.sim.build import run_with
from pmsg_nmpc.sim.scenario import load_scenario, shipped_limit_cases

SCENARIOS = ("case1", "case2", *shipped_limit_cases())


def measure(name: str, target: pil.Target) -> dict:
    sc = load_scenario(name)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        on_target, board, _ = pil.run_on_target(sc, target, d)
        library = compile_shared(d, d / "libctrl.so", precision=target.precision)
        host = run_with(sc, CBoard(library, sc))
    summary = pil.instruction_summary(board.calls, board.instructions_per_tick)
    summary["against_host"] = pil.host_comparison(board, sc)
    n = min(len(on_target.data), len(host.data))
    summary["max_duty_difference_vs_sil"] = max(
        float(np.max(np.abs(on_target[c][:n] - host[c][:n]))) for c in ("d_d", "d_q")
    )
    summary["trips"] = [t.cause for t in on_target.trips]
    summary["trips_sil"] = [t.cause for t in host.trips]
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", nargs="+", default=list(pil.TARGETS))
    parser.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    parser.add_argument("--json", action="store_true")
    parser.add_argument(
        "--opt", help="optimisation flags of the firmware build (default -O3 -funroll-loops)"
    )
    args = parser.parse_args()
    if args.opt:
        pil.OPT_FLAGS = tuple(args.opt.split())  # what build_firmware compiles with
    rows = []
    for tname in args.targets:
        for name in args.scenarios:
            s = measure(name, pil.TARGETS[tname])
            rows.append({"target": tname, "scenario": name, **s})
            if not args.json:
                cl, nm, host = s["sample"], s["sample_nmpc"], s["against_host"]
                nan = float("nan")
                print(
                    f"| {tname} | {name} | {cl['median']:.0f} | {cl['max']:.0f} | "
                    f"{nm['median']:.0f} | {nm['max']:.0f} | "
                    f"{s.get('cold_first_nmpc_step', nan):.0f} | "
                    f"{s['max_duty_difference_vs_sil']:.1e} | "
                    f"{host.get('max_du_converged_A', nan):.1e} | "
                    f"{host.get('median_du_cut_closed_loop_A', nan):.1e} | "
                    f"{host.get('max_du_cut_closed_loop_A', nan):.2g} | "
                    f"{host.get('cut_outside_limits', -1)} |",
                    flush=True,
                )
    if args.json:
        print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
