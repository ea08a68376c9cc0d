"""``pmsg-nmpc pil``: processor-in-the-loop, the exported controller on an emulated Cortex-M.

The controller of a scenario is exported (``export_c``), cross-compiled with
arm-none-eabi-gcc and newlib for the target (``TARGETS``: a Cortex-M7 with its
double-precision FPU, the controller in double; a Cortex-M4F with a single-precision
FPU, the controller in float) with the firmware of ``templates/pil_*`` (reset handler,
linker script, the message loop of ``pil_main.c``), and run under qemu-system-arm on an
MPS2 board model with ``-icount shift=0``: every guest instruction advances the virtual
clock by 1 ns, so the SysTick (at the board's 25 MHz core clock) counts one tick per
``INSTRUCTIONS_PER_TICK`` = 40 instructions. ``PilBoard`` is the board face of the
simulator (the same as ``CBoard``'s): one semihosting message each way per sample, so
the project's plant runs in closed loop with the firmware, and each call's ticks are
recorded. Resolution: 40 instructions per count (a count of n ticks is between 40 (n - 1)
and 40 (n + 1) instructions); ``calibrate`` checks the 40 on a loop of known length.

The result folder has the files of ``simulate`` plus ``instructions.csv`` (every call:
what it was and its instructions), ``instructions.json`` (their distribution) and
``instructions.png`` (its histogram).
"""

from __future__ import annotations

import math
import shutil
import struct
import subprocess
import tempfile
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

import numpy as np

from pmsg_nmpc.control.board import BoardOutput, StartState
from pmsg_nmpc.control.outer import OuterStats
from pmsg_nmpc.control.protection import Trip
from pmsg_nmpc.export.board import APPLIED, STATUS, TRIP_CAUSES
from pmsg_nmpc.export.c_library import (
    C_FILES,
    STRICT_FLAGS,
    ExportError,
    check_exportable,
    export_c,
)
from pmsg_nmpc.plant.sensors import Measurement
from pmsg_nmpc.sim.scenario import Scenario

if TYPE_CHECKING:
    from pmsg_nmpc.sim.result import SimResult

INSTALL_HINT = (
    "install the ARM toolchain and QEMU (Debian/Ubuntu: apt-get install gcc-arm-none-eabi "
    "libnewlib-arm-none-eabi qemu-system-arm)"
)
FIRMWARE_FILES = ("pil_startup.c", "pil_main.c", "pil_link.ld")
# The board build's optimisation, not the host library's -O2: on the Cortex-M targets the
# solver's short dense loops unrolled take 4-9 % fewer instructions per NMPC step
# (docs/deployment.md, measured with benchmarks/pil_instructions.py --opt), for about
# 20 kB more code (embedded_nmpc.o 15 kB -> 36 kB on the M7).
OPT_FLAGS = ("-O3", "-funroll-loops")
# The MPS2 boards' core clock (QEMU's SYSCLK) and -icount shift=0 (1 ns per instruction).
CORE_CLOCK_HZ = 25e6
INSTRUCTIONS_PER_TICK = 40
N_IN, N_OUT = 11, 18  # doubles per message (pil_main.c PIL_IN, PIL_OUT)
QUIT, START, STEP, RESET_OUTER, OUTER_STEP, CALIBRATE = range(6)


class PilError(ExportError):
    """The processor-in-the-loop run cannot be built or run (a missing tool, QEMU died)."""


@dataclass(frozen=True)
class Target:
    """A Cortex-M target: compiler flags, QEMU machine and CPU, controller precision."""

    name: str
    cflags: tuple[str, ...]
    machine: str
    cpu: str
    precision: str


TARGETS = {
    "cortex-m7": Target(
        "cortex-m7",
        ("-mcpu=cortex-m7", "-mthumb", "-mfpu=fpv5-d16", "-mfloat-abi=hard"),
        "mps2-an500",
        "cortex-m7",
        "double",
    ),
    "cortex-m4f": Target(
        "cortex-m4f",
        ("-mcpu=cortex-m4", "-mthumb", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard"),
        "mps2-an386",
        "cortex-m4",
        "float",
    ),
}


def tools() -> tuple[str, str]:
    """(arm-none-eabi-gcc, qemu-system-arm), or ``PilError`` saying what to install."""
    gcc, qemu = shutil.which("arm-none-eabi-gcc"), shutil.which("qemu-system-arm")
    if gcc is None or qemu is None:
        missing = [n for n, p in (("arm-none-eabi-gcc", gcc), ("qemu-system-arm", qemu)) if not p]
        raise PilError(f"{' and '.join(missing)} not found: {INSTALL_HINT}")
    return gcc, qemu


def build_firmware(scenario: Scenario, target: Target, directory: Path) -> Path:
    """Export the controller into ``directory``, cross-compile it with the firmware and
    link it; the ELF's path. Every file passes the strict flags (-Werror)."""
    gcc, _ = tools()
    directory = Path(directory)
    export_c(scenario, directory, example=False)
    for name in FIRMWARE_FILES:
        text = resources.files("pmsg_nmpc.export").joinpath("templates", name).read_text()
        (directory / name).write_text(text)
    flags = [*STRICT_FLAGS, *OPT_FLAGS, *target.cflags, f"-DCTRL_FLOAT={target.precision}"]
    objects = []
    for name in (*C_FILES, "pil_main.c", "pil_startup.c"):
        obj = directory / f"{Path(name).stem}.o"
        _run([gcc, *flags, "-c", str(directory / name), "-o", str(obj)])
        objects.append(str(obj))
    elf = directory / "pil.elf"
    _run(
        [gcc, *target.cflags, "-nostartfiles", "--specs=nosys.specs",
         "-T", str(directory / "pil_link.ld"), *objects, "-lm", "-o", str(elf)]
    )  # fmt: skip
    return elf


def _run(command: list[str]) -> None:
    proc = subprocess.run(command, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise PilError(f"{' '.join(command)} failed: {proc.stderr.strip()[:2000]}")


class Firmware:
    """The firmware running under QEMU: ``call(command, *args)`` sends one message and
    returns the reply (PIL_OUT floats; the first, the call's SysTick ticks)."""

    def __init__(self, elf: Path, target: Target) -> None:
        _, qemu = tools()
        command = [
            qemu, "-M", target.machine, "-cpu", target.cpu, "-display", "none", "-monitor",
            "none", "-serial", "none", "-icount", "shift=0", "-semihosting-config",
            "enable=on,target=native", "-kernel", str(elf),
        ]  # fmt: skip
        # No chardev for the semihosting console: the guest's SYS_READ then reads QEMU's
        # own stdin (blocking), which a stdio chardev would read (and drain) too.
        self._stderr = tempfile.TemporaryFile()  # noqa: SIM115 (closed by close())
        self.proc = subprocess.Popen(
            command, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr
        )
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self._in: IO[bytes] = self.proc.stdin
        self._out: IO[bytes] = self.proc.stdout
        self._pack = struct.Struct(f"<{N_IN}d")
        self._unpack = struct.Struct(f"<{N_OUT}d")

    def call(self, command: int, *args: float) -> tuple[float, ...]:
        values = (float(command), *map(float, args))
        message = self._pack.pack(*values, *([0.0] * (N_IN - len(values))))
        try:
            self._in.write(message)
            self._in.flush()
            reply = self._out.read(self._unpack.size)
        except (BrokenPipeError, OSError) as exc:
            raise PilError(f"QEMU stopped: {self._error()}") from exc
        if len(reply) != self._unpack.size:
            raise PilError(f"QEMU stopped: {self._error()}")
        return self._unpack.unpack(reply)

    def _error(self) -> str:
        self._stderr.seek(0)
        return self._stderr.read().decode(errors="replace").strip()[:2000] or "no message"

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self._in.write(self._pack.pack(float(QUIT), *([0.0] * (N_IN - 1))))
                self._in.close()
                self.proc.wait(timeout=10)
            except (OSError, subprocess.TimeoutExpired):
                self.proc.kill()
                self.proc.wait()
        self._stderr.close()

    def calibrate(self, turns: int = 100_000) -> float:
        """Instructions per SysTick tick measured on a loop of 2 ``turns`` instructions."""
        ticks = self.call(CALIBRATE, turns)[0]
        return 2.0 * turns / ticks


def _stats(reply: tuple[float, ...], us: float) -> OuterStats:
    iterations = int(reply[11])
    return OuterStats(
        solve_time_us=us if iterations >= 0 else 0.0,
        iterations=iterations,
        status=STATUS[int(reply[12])],
        fallback=int(reply[13]) != 0,
        applied=APPLIED[int(reply[13])],
        e_int=float(reply[10]),
        early_return=int(reply[12]) == 1,  # cut by the iteration bound
    )


class _PilOuter:
    """The firmware's NMPC alone (``ctrl_reset_outer``, ``ctrl_outer_step``) behind the
    outer controller's face, for the simulator's reduced-model pre-roll."""

    def __init__(self, board: PilBoard, T_s: float) -> None:
        self._board, self.T_s = board, T_s

    def reset(self) -> None:
        self._board.firmware.call(RESET_OUTER, 0.0)

    def step(self, v_dc: float, i_L: float, omega_r: float) -> tuple[float, float, OuterStats]:
        t0 = time.perf_counter_ns()
        reply = self._board.firmware.call(OUTER_STEP, v_dc, i_L, omega_r)
        us = (time.perf_counter_ns() - t0) * 1e-3
        self._board.record("preroll_nmpc", reply)
        self._board.record_nmpc(v_dc, i_L, omega_r, reply)
        return float(reply[8]), float(reply[9]), _stats(reply, us)


class PilBoard:
    """The firmware of ``scenario``'s controller under QEMU as a board (the face of
    ``CBoard``): ``start`` is ``ctrl_start`` and ``step`` one ``ctrl_step`` on the target.
    ``calls`` records each call's kind ("sample", "sample_nmpc": a sample whose
    ``ctrl_step`` ran the NMPC, "preroll_nmpc": a pre-roll NMPC step), its ticks and
    NMPC iterations. ``close()`` stops QEMU."""

    def __init__(self, elf: Path, scenario: Scenario, target: Target) -> None:
        check_exportable(scenario)
        self.target = target
        self.firmware = Firmware(elf, target)
        self.instructions_per_tick = self.firmware.calibrate()
        self.T_s = scenario.current_loop.T_s
        self.T_s_outer = scenario.nmpc.T_s
        self.delay = scenario.current_loop.delay
        # the ADC's instant after the carrier peak, as the C board's (CBoard.sample_delay)
        self.sample_delay = 0.5 * scenario.current_loop.dead_time_comp_s
        self._d_next = (0.0, 0.0)
        self._outer = _PilOuter(self, self.T_s_outer)
        self._trips: list[Trip] = []
        self._k = 0
        self._e_int = math.nan
        self.calls: list[tuple[str, int, int]] = []
        # every NMPC step: (the NLP's parameters p, the input applied, status, iterations)
        self.nmpc_steps: list[tuple[tuple[float, ...], tuple[float, float], int, int]] = []
        self._v_ref = scenario.bus.v_ref
        self._last_u = (0.0, 0.0)

    def record_nmpc(self, v_dc: float, i_L: float, omega_r: float, r: tuple) -> None:
        """Keep the NLP's parameters of an NMPC step (as ctrl_outer_step builds them:
        e_int before the step, the last references, kappa 1, u° 0) and its answer."""
        e_before = r[10] - self.T_s_outer * (self._v_ref - v_dc)
        p = (v_dc, e_before, i_L, omega_r, 1.0, *self._last_u, 0.0, 0.0)
        self._last_u = (float(r[8]), float(r[9]))
        self.nmpc_steps.append((p, self._last_u, int(r[12]), int(r[11])))

    def record(self, kind: str, reply: tuple[float, ...]) -> None:
        iterations = int(reply[11]) if kind != "sample" else -1
        self.calls.append((kind, int(reply[0]), iterations))

    @property
    def trips(self) -> tuple[Trip, ...]:
        return tuple(self._trips)

    @property
    def d_next(self) -> tuple[float, float]:
        """The duty the last ``ctrl_step`` on the target left for the next interval (its
        d_dq, as ``CBoard.d_next``; zeros with the gates off)."""
        return self._d_next

    def preroll_outer(self) -> _PilOuter:
        self._outer.reset()
        self._last_u = (0.0, 0.0)
        return self._outer

    def start(self, state: StartState) -> None:
        k = round(state.t_s / self.T_s)
        self.firmware.call(
            START, k, state.v_dc, *state.i_dq, *state.d_dq, *state.i_ref,
            int(state.outer_warm), int(state.steady),
        )  # fmt: skip
        self._k = k
        self._trips = []
        self._e_int = math.nan

    def step(self, m: Measurement) -> BoardOutput:
        t0 = time.perf_counter_ns()
        r = self.firmware.call(STEP, *m.i_abc, m.theta, m.omega_r, m.v_dc, m.i_load)
        us = (time.perf_counter_ns() - t0) * 1e-3
        outer_ran = bool(r[7])
        self._d_next = (r[16], r[17])
        self.record("sample_nmpc" if outer_ran else "sample", r)
        k = self._k
        self._k = k + 1
        stats = None
        if outer_ran:
            stats = _stats(r, us)
            self._e_int = stats.e_int
            self.record_nmpc(m.v_dc, r[5], m.omega_r, r)
        gates = bool(r[6])
        if not gates and not self._trips:
            self._trips.append(Trip(k * self.T_s, TRIP_CAUSES[int(r[14])], float(r[15])))
        return BoardOutput((r[1], r[2]), gates, (r[3], r[4]), r[5], self._e_int, stats)

    def close(self) -> None:
        self.firmware.close()


def host_comparison(board: PilBoard, scenario: Scenario) -> dict[str, Any]:
    """Each NMPC step of the target against the converged solution of the same NLP on the
    host (the embedded solver's SQP in double, up to 100 iterations, started from the
    target's answer): the largest |Δu| over the steps the target converged and over the
    steps its bound cut (a real-time iteration's answer: one QP), their median (also over
    the closed loop alone, without the pre-roll, whose first steps are cold), how many of
    each, and how many cut answers lie outside the current circle or the voltage ellipse
    at the measured v_dc (relative 1e-6, the solver's check)."""
    from dataclasses import replace

    from pmsg_nmpc.control.nmpc.embedded import CONVERGED, EmbeddedSolver
    from pmsg_nmpc.control.nmpc.formulation import build_problem

    if scenario.nmpc.learn_voltage:
        return {"skipped": "learn_voltage: the target's kappa is not reported"}
    params = replace(scenario.nmpc, max_iter=100)
    problem = build_problem(scenario.machine, scenario.bus, params)
    host = EmbeddedSolver(problem, params, rti=False)
    m, margin = scenario.machine, params.voltage_margin
    converged: list[float] = []
    cut: list[float] = []
    cut_closed_loop: list[float] = []  # after the pre-roll (its first steps are cold)
    preroll = sum(1 for kind, _, _ in board.calls if kind == "preroll_nmpc")
    outside = not_converged = 0
    for step, (p, u, status, _) in enumerate(board.nmpc_steps):
        if not all(map(math.isfinite, p)):
            continue
        host.inputs[0][:] = problem.initial_guess(p[0], p[1], u)
        host.inputs[1][:] = 0.0
        host.inputs[2][:] = 0.0
        host.p[:] = p
        rc, _ = host(0, None)
        if status == 1:  # CTRL_STATUS_MAX_ITER: the answer is applied, it must be feasible
            flux = (m.L_q * u[1]) ** 2 + (m.L_d * u[0] + m.lambda_m) ** 2
            reach = (1.0 - margin) * 0.5 * p[0]
            circle = u[0] ** 2 + u[1] ** 2 <= m.i_peak**2 * (1.0 + 1e-6)
            outside += not (circle and (p[4] * p[3]) ** 2 * flux <= reach**2 * (1.0 + 1e-6))
        if rc != CONVERGED:
            not_converged += 1
            continue
        du = float(np.max(np.abs(host.outputs[0][0][:2] - np.array(u))))
        (cut if status == 1 else converged).append(du)
        if status == 1 and step >= preroll:
            cut_closed_loop.append(du)
    return {
        "steps_converged": len(converged),
        "max_du_converged_A": max(converged, default=math.nan),
        "steps_cut": len(cut),
        "max_du_cut_A": max(cut, default=math.nan),
        "median_du_cut_A": float(np.median(cut)) if cut else math.nan,
        "max_du_cut_closed_loop_A": max(cut_closed_loop, default=math.nan),
        "median_du_cut_closed_loop_A": (
            float(np.median(cut_closed_loop)) if cut_closed_loop else math.nan
        ),
        "cut_outside_limits": outside,
        "host_not_converged": not_converged,
    }


def instruction_summary(calls: list[tuple[str, int, int]], per_tick: float) -> dict[str, Any]:
    """The distribution of the recorded calls' instructions, by kind: count, median,
    99th percentile and max; and the first pre-roll NMPC step (the cold start)."""
    summary: dict[str, Any] = {
        "instructions_per_tick": INSTRUCTIONS_PER_TICK,
        "instructions_per_tick_measured": per_tick,
        "resolution_instructions": INSTRUCTIONS_PER_TICK,
    }
    for kind in ("sample", "sample_nmpc", "preroll_nmpc"):
        counts = np.array([t for k, t, _ in calls if k == kind], dtype=float)
        counts *= INSTRUCTIONS_PER_TICK
        iterations = [i for k, _, i in calls if k == kind]
        if counts.size == 0:
            continue
        summary[kind] = {
            "calls": int(counts.size),
            "median": float(np.median(counts)),
            "p99": float(np.percentile(counts, 99)),
            "max": float(counts.max()),
            "iterations_max": int(max(iterations)),
        }
    cold = [t for k, t, _ in calls if k == "preroll_nmpc"]
    if cold:
        summary["cold_first_nmpc_step"] = float(cold[0] * INSTRUCTIONS_PER_TICK)
    return summary


def instruction_writers(calls: list[tuple[str, int, int]], summary: dict, title: str) -> dict:
    """Writers of instructions.csv, instructions.json and instructions.png."""
    from pmsg_nmpc.io.result_files import json_writer

    def write_csv(path: Path) -> None:
        lines = ["call,kind,instructions,iterations"]
        for n, (kind, ticks, iterations) in enumerate(calls):
            lines.append(f"{n},{kind},{ticks * INSTRUCTIONS_PER_TICK},{iterations}")
        path.write_text("\n".join(lines) + "\n")

    def write_png(path: Path) -> None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
        for ax, kinds, label in (
            (axes[0], ("sample",), "samples without the NMPC (current loop, protection)"),
            (axes[1], ("sample_nmpc",), "samples with the NMPC step"),
        ):
            counts = [t * INSTRUCTIONS_PER_TICK for k, t, _ in calls if k in kinds]
            if counts:
                ax.hist(counts, bins=50, color="tab:blue")
                ax.axvline(float(np.median(counts)), color="k", ls="--", label="median")
                ax.axvline(float(max(counts)), color="tab:red", ls=":", label="max")
                ax.legend()
            ax.set_xlabel("instructions per ctrl_step")
            ax.set_ylabel("samples")
            ax.set_title(label, fontsize=9)
        fig.suptitle(title, fontsize=10)
        fig.tight_layout()
        fig.savefig(path, dpi=120)
        plt.close(fig)

    return {
        "instructions.csv": write_csv,
        "instructions.json": json_writer(summary),
        "instructions.png": write_png,
    }


def run_on_target(
    scenario: Scenario, target: Target, directory: Path
) -> tuple[SimResult, PilBoard, float]:
    """``scenario`` in closed loop with its firmware, built in ``directory`` for
    ``target``: the result, the board (closed; its calls kept) and the loop's wall time
    (s, the build left out)."""
    from pmsg_nmpc.sim.build import run_with

    board = PilBoard(build_firmware(scenario, target, directory), scenario, target)
    try:
        wall0 = time.perf_counter()
        result = run_with(scenario, board)  # type: ignore[arg-type]
        return result, board, time.perf_counter() - wall0
    finally:
        board.close()


def run_pil(
    scenario: Scenario, target: Target, out_dir: Path, plots: bool = True
) -> tuple[dict, dict]:
    """Run ``scenario`` with its exported controller on ``target`` under QEMU and write
    the result folder at ``out_dir``: the metrics and the instruction summary."""
    from pmsg_nmpc.io.result_files import (
        check_target,
        json_writer,
        timeseries_writers,
        write_atomically,
    )
    from pmsg_nmpc.io.run_folder import figure_writers, result_metrics
    from pmsg_nmpc.sim.requirements import evaluate, verdict

    tools()
    check_target(out_dir)
    with tempfile.TemporaryDirectory(prefix="pmsg-nmpc-pil-") as tmp:
        result, board, wall = run_on_target(scenario, target, Path(tmp))
    metrics = result_metrics(result, scenario, wall_time_s=wall)
    checks = evaluate(
        result, metrics, scenario.requirements, scenario.plant_machine, scenario.plant_bus
    )
    metrics["verdict"] = verdict(checks)
    summary = instruction_summary(board.calls, board.instructions_per_tick)
    summary["target"] = target.name
    summary["against_host"] = host_comparison(board, scenario)
    metrics["pil"] = {"target": target.name, "instructions": summary}
    run = {"scenario": scenario, "plots": plots, "pil_target": target.name}
    writers = timeseries_writers(result, scenario.plant_machine, run)
    if plots:
        writers |= figure_writers(result, scenario)
    writers["metrics.json"] = json_writer(metrics)
    title = f"{scenario.name} on {target.name} (QEMU {target.machine}, -icount shift=0)"
    writers |= instruction_writers(board.calls, summary, title)
    write_atomically(Path(out_dir), writers, kind="pil", run=run)
    return metrics, summary


def pil_command(
    scenario_name: str,
    target_name: str,
    out: Path,
    plots: bool = True,
) -> None:
    """The body of ``pmsg-nmpc pil``: run, write the folder, print the instruction table.
    (The board's solver is a real-time iteration, one QP per NMPC step: ``[nmpc]
    max_iter`` does not bound it.)"""
    from rich.console import Console
    from rich.table import Table

    from pmsg_nmpc.sim.scenario import load_scenario

    if target_name not in TARGETS:
        raise PilError(f"--target {target_name}: one of {', '.join(TARGETS)}")
    target = TARGETS[target_name]
    scenario = load_scenario(scenario_name)
    default = Path(out).resolve() == Path("results/pil").resolve()
    out_dir = out / target.name / scenario.name if default else out
    metrics, summary = run_pil(scenario, target, out_dir, plots=plots)
    table = Table(title=f"{scenario.name} on {target.name}: instructions per call (±40)")
    for col in ("call", "count", "median", "p99", "max", "SQP iterations max"):
        table.add_column(col, justify="left" if col == "call" else "right")
    names = {
        "sample": "ctrl_step, current loop + protection",
        "sample_nmpc": "ctrl_step with the NMPC step",
        "preroll_nmpc": "NMPC step in the pre-roll",
    }
    for kind, label in names.items():
        if kind in summary:
            s = summary[kind]
            table.add_row(
                label, str(s["calls"]), f"{s['median']:.0f}", f"{s['p99']:.0f}",
                f"{s['max']:.0f}",
                str(s["iterations_max"]) if s["iterations_max"] >= 0 else "—",  # no solver
            )  # fmt: skip
    console = Console()
    console.print(table)
    if "cold_first_nmpc_step" in summary:
        console.print(f"cold first NMPC step: {summary['cold_first_nmpc_step']:.0f} instructions")
    host = summary["against_host"]
    if "steps_cut" in host:
        console.print(
            f"against the host's converged solutions: {host['steps_converged']} steps "
            f"converged on the target, |Δu| ≤ {host['max_du_converged_A']:.2e} A; "
            f"{host['steps_cut']} real-time iterations (one QP each), |Δu| median "
            f"{host['median_du_cut_A']:.2e} A, ≤ {host['max_du_cut_A']:.2e} A (closed "
            f"loop: median {host['median_du_cut_closed_loop_A']:.2e} A, ≤ "
            f"{host['max_du_cut_closed_loop_A']:.2e} A); "
            f"{host['cut_outside_limits']} outside the current circle or the voltage ellipse"
        )
    console.print(f"wrote {out_dir}")
