"""Processor-in-the-loop: the exported controller cross-compiled for a Cortex-M and run
under QEMU in closed loop with the plant (``pmsg-nmpc pil``). Needs arm-none-eabi-gcc,
newlib and qemu-system-arm, which CI installs (.ci/run): there the tests must run."""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest

from pmsg_nmpc.export import pil
from pmsg_nmpc.export.board import CBoard
from pmsg_nmpc.export.c_library import compile_shared
from pmsg_nmpc.sim.build import run_with
from pmsg_nmpc.sim.scenario import load_scenario

HAVE_TOOLS = all(shutil.which(t) for t in ("arm-none-eabi-gcc", "qemu-system-arm"))
if not HAVE_TOOLS and os.environ.get("CI"):
    pytest.fail(f"CI must provide the PIL tools: {pil.INSTALL_HINT}", pytrace=False)
pytestmark = pytest.mark.skipif(not HAVE_TOOLS, reason=pil.INSTALL_HINT)


@pytest.fixture(scope="module")
def firmware(tmp_path_factory):
    """case1's controller built for each target (the firmware and the host library)."""
    sc = load_scenario("case1")
    built = {}
    for name, target in pil.TARGETS.items():
        d = tmp_path_factory.mktemp(name)
        elf = pil.build_firmware(sc, target, d)
        built[name] = (elf, compile_shared(d, d / "libctrl.so", precision=target.precision))
    return sc, built


def test_one_tick_is_forty_instructions(firmware) -> None:
    # The SysTick at the MPS2 core clock of 25 MHz under -icount shift=0 (1 ns per
    # instruction): a loop of 200 000 instructions reads 5000 ticks (±1 tick, and the
    # call's few instructions around the loop).
    sc, built = firmware
    for name, target in pil.TARGETS.items():
        fw = pil.Firmware(built[name][0], target)
        try:
            assert abs(fw.calibrate(100_000) - pil.INSTRUCTIONS_PER_TICK) < 0.05
        finally:
            fw.close()


@pytest.mark.parametrize("target", list(pil.TARGETS))
def test_pil_closed_loop_is_the_host_c_library(firmware, target) -> None:
    """The firmware on the emulated target gives the duties of the same C compiled for
    the host (SIL, CBoard) over case 1: to 1e-9 in double; in float to 1e-3 of a duty
    (float's rounding differs between the host's and the target's libm and FPU)."""
    sc, built = firmware
    elf, library = built[target]
    board = pil.PilBoard(elf, sc, pil.TARGETS[target])
    try:
        on_target = run_with(sc, board)
    finally:
        board.close()
    host = run_with(sc, CBoard(library, sc))
    tol = 1e-9 if pil.TARGETS[target].precision == "double" else 1e-3
    for col in ("d_d", "d_q"):
        assert np.max(np.abs(on_target[col] - host[col])) <= tol
    assert on_target.trips == host.trips == ()
    kinds = {kind for kind, _, _ in board.calls}
    assert kinds == {"sample", "sample_nmpc", "preroll_nmpc"}
    samples = [kind for kind, _, _ in board.calls if kind != "preroll_nmpc"]
    ratio = round(sc.nmpc.T_s / sc.current_loop.T_s)
    assert samples.count("sample_nmpc") * ratio == len(samples) >= len(on_target.data)


@pytest.mark.parametrize("target", list(pil.TARGETS))
def test_a_compensated_pil_loop_samples_as_the_host(tmp_path, target) -> None:
    """With the dead time compensated the board samples t_d/2 after the carrier peak and
    the simulator integrates each period with the duty the firmware left for it (its
    d_next): the firmware's duties are the host's C (SIL) on the 4 µs ramp down, to 1e-9
    in double and 1e-3 in float as above. Sampled at the carrier peak they had differed
    by 0.12."""
    sc = load_scenario("faults/dead_time_4us_ramp_down").with_options(duration=0.02)
    assert sc.current_loop.dead_time_comp_s == 4e-6
    t = pil.TARGETS[target]
    on_target, board, _ = pil.run_on_target(sc, t, tmp_path)
    assert board.sample_delay == 2e-6
    host = run_with(
        sc, CBoard(compile_shared(tmp_path, tmp_path / "libctrl.so", precision=t.precision), sc)
    )
    assert len(on_target.data) == len(host.data) > 0
    tol = 1e-9 if t.precision == "double" else 1e-3
    for col in ("d_d", "d_q"):
        assert np.max(np.abs(on_target[col] - host[col])) <= tol
    assert on_target.trips == host.trips == ()


def test_pil_command_writes_the_simulate_files_and_the_counts(tmp_path, monkeypatch) -> None:
    import sys

    from pmsg_nmpc.cli import main

    out = tmp_path / "pil"
    argv = ["pmsg-nmpc", "pil", "case1", "--target", "cortex-m7", "--out", str(out), "--no-plots"]
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as end:
        main()
    assert end.value.code in (0, None)
    names = {p.name for p in out.iterdir()}
    assert {"timeseries.csv", "timeseries.mat", "metrics.json", "manifest.json"} <= names
    assert {"instructions.csv", "instructions.json", "instructions.png"} <= names
    summary = json.loads((out / "instructions.json").read_text())
    assert summary["target"] == "cortex-m7"
    assert summary["sample_nmpc"]["calls"] == 220  # 0.11 s of 0.5 ms steps
    assert 0 < summary["sample"]["median"] < summary["sample_nmpc"]["median"]
    # every NMPC step either met the tolerance on the target, and then it is the host's
    # converged solution of the same NLP (the tolerance, 1e-6 on the KKT residuals, is
    # ~1e-5 A), or it is a real-time iteration (one QP) whose applied input lies in the
    # current circle and the voltage ellipse
    host = summary["against_host"]
    assert host["host_not_converged"] == 0
    assert host["steps_converged"] + host["steps_cut"] == 620  # 400 pre-roll, 220 closed loop
    assert host["steps_converged"] > 0 and host["max_du_converged_A"] < 1e-4
    assert host["steps_cut"] > 0 and host["cut_outside_limits"] == 0


def test_without_the_tools_the_command_says_what_to_install(monkeypatch) -> None:
    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(pil.PilError, match="apt-get install gcc-arm-none-eabi"):
        pil.tools()
