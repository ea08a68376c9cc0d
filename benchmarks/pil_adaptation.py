"""What the flux estimator (``[nmpc] adapt``) costs on the emulated Cortex-M targets.

Runs the processor-in-the-loop of ``pmsg-nmpc pil`` (export, cross-compile, QEMU
-icount shift=0 in closed loop with the plant) on case 2 with a plant whose λ_m is 15 %
low and L_q 15 % high, three ways on each target: without adaptation, with it as
exported (the estimator in the slow period: ``CTRL_ADAPT_EVERY_SAMPLE`` 0) and with the
estimator in every fast step (``-DCTRL_ADAPT_EVERY_SAMPLE=1``, the Python board's
timing). Prints, per run, the instructions of a sample without the NMPC (the current
loop's task: median, p99, max and how many samples reach that max) and of a sample with
it (median, max), and the largest duty difference from the same C compiled for the host
(SIL; float against float on the M4F).

    python benchmarks/pil_adaptation.py [--targets cortex-m7 cortex-m4f]
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from pmsg_nmpc.export import pil
from pmsg_nmpc.export.board import CBoard
from pmsg_nmpc.export.c_library import compile_shared
from pmsg_nmpc.sim.build import run_with
from pmsg_nmpc.sim.scenario import Scenario, load_scenario

EVERY_SAMPLE = "-DCTRL_ADAPT_EVERY_SAMPLE=1"


def scenario(adapt: bool) -> Scenario:
    sc = load_scenario("case2")
    changes = (("lambda_m", "-15%"), ("L_q", "+15%"))
    return replace(sc, nmpc=replace(sc.nmpc, adapt=adapt), plant_machine_changes=changes)


def measure(sc: Scenario, target: pil.Target, extra: tuple[str, ...]) -> dict:
    flags = pil.OPT_FLAGS
    pil.OPT_FLAGS = (*flags, *extra)  # the firmware's build reads it at the call
    try:
        with tempfile.TemporaryDirectory() as tmp:
            d = Path(tmp)
            elf = pil.build_firmware(sc, target, d)
            board = pil.PilBoard(elf, sc, target)
            try:
                on_target = run_with(sc, board)
            finally:
                board.close()
            library = compile_shared(d, d / "libctrl.so", target.precision, extra)
            host = run_with(sc, CBoard(library, sc))
    finally:
        pil.OPT_FLAGS = flags
    summary = pil.instruction_summary(board.calls, board.instructions_per_tick)
    ticks = [t for kind, t, _ in board.calls if kind == "sample"]
    summary["sample"]["at_max"] = ticks.count(max(ticks))
    n = min(len(on_target.data), len(host.data))
    summary["pil_sil"] = max(
        float(np.max(np.abs(on_target[c][:n] - host[c][:n]))) for c in ("d_d", "d_q")
    )
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", nargs="+", default=["cortex-m7", "cortex-m4f"])
    args = parser.parse_args()
    runs = (
        ("fixed", scenario(False), ()),
        ("adapt (slow period)", scenario(True), ()),
        ("adapt (every sample)", scenario(True), (EVERY_SAMPLE,)),
    )
    print(
        "| target | run | sample median | p99 | max | samples at max "
        "| NMPC sample median | max | PIL − SIL |"
    )
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name in args.targets:
        target = pil.TARGETS[name]
        for label, sc, extra in runs:
            s = measure(sc, target, extra)
            a, b = s["sample"], s["sample_nmpc"]
            print(
                f"| {name} | {label} | {a['median']:.0f} | {a['p99']:.0f} | {a['max']:.0f} "
                f"| {a['at_max']} of {a['calls']} | {b['median']:.0f} | {b['max']:.0f} "
                f"| {s['pil_sil']:.1e} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
