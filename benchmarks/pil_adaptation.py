"""What the flux estimator (``[nmpc] adapt``) costs on the emulated Cortex-M targets.

Runs the processor-in-the-loop of ``pmsg-nmpc pil`` (export, cross-compile, QEMU
-icount shift=0 in closed loop with the plant) on case 2 with a plant whose λ_m is 15 %
low and L_q 15 % high, three ways on each target: without adaptation, with it as
exported (the estimator in the slow period: ``CTRL_ADAPT_EVERY_SAMPLE`` 0) and with the
estimator in every fast step (``-DCTRL_ADAPT_EVERY_SAMPLE=1``, the Python board's
timing). Prints, per run, the instructions of a sample without the NMPC (the current
loop's task: median, p99, max and how many samples reach that max) and of a sample with
it (median, max), and the largest duty difference from the same C compiled for the host
(SIL; float against float on the M4F). Then the adaptive export split as on a board whose
NMPC does not fit in a PWM period (docs/deployment.md): ``ctrl_step_fast`` timed alone,
``ctrl_step_slow`` after it at a period's first sample, outside the count (the firmware's
message loop changed for this run only): the fast step at the other samples, at a
period's first sample (the hand-over, and a renewal of the current loop's machine with
the model the slow task built), and the very first one after ``ctrl_start``, which
builds the current loop's model.

    python benchmarks/pil_adaptation.py [--targets cortex-m7 cortex-m4f]
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np

from pmsg_nmpc.export import pil
from pmsg_nmpc.export.board import CBoard
from pmsg_nmpc.export.c_library import C_FILES, STRICT_FLAGS, compile_shared
from pmsg_nmpc.sim.build import run_with
from pmsg_nmpc.sim.scenario import Scenario, load_scenario

EVERY_SAMPLE = "-DCTRL_ADAPT_EVERY_SAMPLE=1"
# The split in pil_main.c's message loop: the fast step inside the SysTick reads, the slow
# step after them (reported as the NMPC's sample, with its result).
SPLIT = (
    (
        "        (void)ctrl_step(&pil_state, &pil_meas, &pil_out);",
        "        split_slow = pil_state.phase == 0;\n"
        "        (void)ctrl_step_fast(&pil_state, &pil_meas, &pil_out);",
    ),
    (
        "    after = SYST_CVR;\n",
        "    after = SYST_CVR;\n"
        "    if (cmd == PIL_STEP && split_slow) {\n"
        "      ctrl_step_slow(&pil_state, &pil_meas);\n"
        "      pil_out.outer_ran = 1;\n"
        "    }\n",
    ),
    ("static int pil_fd_in, pil_fd_out;", "static int pil_fd_in, pil_fd_out, split_slow;"),
)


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
            on_target, board, _ = pil.run_on_target(sc, target, d)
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


def split_firmware(sc: Scenario, target: pil.Target, d: Path) -> Path:
    """The firmware with the split message loop (SPLIT), built as pil.build_firmware
    builds it."""
    pil.build_firmware(sc, target, d)
    text = (d / "pil_main.c").read_text()
    for old, new in SPLIT:
        assert text.count(old) == 1, f"pil_main.c no longer has {old!r}"
        text = text.replace(old, new)
    (d / "pil_main.c").write_text(text)
    gcc, _ = pil.tools()
    flags = [*STRICT_FLAGS, *pil.OPT_FLAGS, *target.cflags, f"-DCTRL_FLOAT={target.precision}"]
    subprocess.run([gcc, *flags, "-c", str(d / "pil_main.c"), "-o", str(d / "pil_main.o")],
                   check=True)  # fmt: skip
    objects = [str(d / f"{Path(n).stem}.o") for n in (*C_FILES, "pil_main.c", "pil_startup.c")]
    elf = d / "pil_split.elf"
    subprocess.run(
        [gcc, *target.cflags, "-nostartfiles", "--specs=nosys.specs",
         "-T", str(d / "pil_link.ld"), *objects, "-lm", "-o", str(elf)],
        check=True,
    )  # fmt: skip
    return elf


def measure_split(sc: Scenario, target: pil.Target) -> dict:
    """The split's fast steps (instructions): at the other samples, at a period's first
    sample after the first, and the first after ctrl_start."""
    with tempfile.TemporaryDirectory() as tmp:
        elf = split_firmware(sc, target, Path(tmp))
        board = pil.PilBoard(elf, sc, target)
        try:
            run_with(sc, board)
        finally:
            board.close()
    steps = [(kind, ticks * pil.INSTRUCTIONS_PER_TICK) for kind, ticks, _ in board.calls
             if kind != "preroll_nmpc"]  # fmt: skip
    other = np.array([n for kind, n in steps if kind == "sample"], dtype=float)
    start = np.array([n for kind, n in steps[1:] if kind == "sample_nmpc"], dtype=float)
    return {"other": other, "start": start, "first": steps[0][1]}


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
    print()
    print(
        "| target | split, fast step: other samples median | max "
        "| period's first sample median | p99 | max | the first after ctrl_start |"
    )
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")
    for name in args.targets:
        s = measure_split(scenario(True), pil.TARGETS[name])
        o, f = s["other"], s["start"]
        print(
            f"| {name} | {np.median(o):.0f} | {o.max():.0f} | {np.median(f):.0f} "
            f"| {np.percentile(f, 99):.0f} | {f.max():.0f} | {s['first']:.0f} |",
            flush=True,
        )


if __name__ == "__main__":
    main()
