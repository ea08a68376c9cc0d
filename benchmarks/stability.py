"""The stability analysis measured: its CPU time and its agreement with the simulation.

    python benchmarks/stability.py cpu [--repeats 3]
        CPU time (user + system of the child process) of ``pmsg-nmpc stability case1``
        without and with ``--sweep``, on the averaged and the switching model,
        interleaved, medians.
    python benchmarks/stability.py agreement [--model averaged|switching]
        Z_out predicted against the AC sweep from 1 Hz to 500 Hz (and to 2 kHz) at the
        paper's four load levels for nmpc, nmpc-tuned and pi-mtpa; the loop gain likewise.
    python benchmarks/stability.py modes
        The slowest eigenvalues against the poles a matrix pencil fits to a small step.
    python benchmarks/stability.py gain
        The NMPCs' KKT gain against finite differences of the controller's own step at
        the paper's four load levels: central differences with steps h and 2h, and the
        two combined, 2 D(2h) - D(h), which cancels the error of a kink beside the point.
    python benchmarks/stability.py boundary
        The stability boundary with two filters and two capacitors per controller, each
        checked by simulation at 95 % and 105 % of it.

Each prints a Markdown table (docs/stability.md quotes them).
"""

from __future__ import annotations

import argparse
import math
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from dataclasses import replace

import numpy as np

from pmsg_nmpc.analysis import ac_sweep
from pmsg_nmpc.analysis.linearise import (
    BusLoad,
    linearise,
    loop_gain,
    modes,
    nmpc_step_jacobian,
    outer_step_fd,
    output_impedance,
)
from pmsg_nmpc.analysis.stability import LoadLevel, agreement, stability_boundary
from pmsg_nmpc.plant.loads import LcInputFilter
from pmsg_nmpc.sim.scenario import load_scenario

CONTROLLERS = ("nmpc", "nmpc-tuned", "pi-mtpa")
# The paper's four load levels (total DC power at v_ref, kW) and their speeds (rpm).
LEVELS = ((34.0, 8000.0), (43.5, 7000.0), (62.25, 7000.0), (81.0, 8000.0))
# Two filters resonating above the outer loop's Nyquist frequency (F1 2.25 kHz, F4
# 1.59 kHz), where only the bus capacitor and the current loop answer them, and two below
# it (F2 876 Hz, F3 356 Hz), where the outer loop holds their resonance.
FILTERS = {
    "F1: 50 µH, 100 µF, 0.1 Ω": LcInputFilter(50e-6, 100e-6, 0.1),
    "F2: 100 µH, 330 µF, 0.05 Ω": LcInputFilter(100e-6, 330e-6, 0.05),
    "F3: 200 µH, 1000 µF, 0.05 Ω": LcInputFilter(200e-6, 1000e-6, 0.05),
    "F4: 100 µH, 100 µF, 0.1 Ω": LcInputFilter(100e-6, 100e-6, 0.1),
}
CAPACITORS = (1e-3, 0.5e-3)


def _load(bus_power_kw: float, sc) -> BusLoad:
    power = 1e3 * bus_power_kw - sc.bus.v_ref**2 / sc.bus.R
    return BusLoad(current_A=power / sc.bus.v_ref)


def cpu(repeats: int) -> None:
    def child_cpu(args: list[str]) -> float:
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        with tempfile.TemporaryDirectory() as tmp:
            subprocess.run(
                ["pmsg-nmpc", "stability", "case1", "--out", f"{tmp}/out", *args],
                check=True,
                stdout=subprocess.DEVNULL,
            )
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)

    variants = {  # the options, and the target CPU (none for the switching model)
        "without --sweep": ([], "≤ 3 s"),
        "with --sweep": (["--sweep"], "≤ 30 s"),
        "--model switching": (["--model", "switching"], "–"),
        "--model switching --sweep": (["--model", "switching", "--sweep"], "–"),
    }
    runs: dict[str, list[float]] = {name: [] for name in variants}
    for _ in range(repeats):
        for name, (options, _) in variants.items():
            runs[name].append(child_cpu(options))
    print("| `pmsg-nmpc stability case1` | target CPU | median CPU (s) | runs (s) |")
    print("| --- | --- | --- | --- |")
    for name, values in runs.items():
        target = variants[name][1]
        listed = ", ".join(f"{v:.2f}" for v in values)
        print(f"| {name} | {target} | **{statistics.median(values):.2f}** | {listed} |")


def agreement_table(model: str) -> None:
    base = load_scenario("case1").with_options(model=model)
    settings = ac_sweep.SweepSettings()
    print(
        "| controller | load (kW) | rpm | Z_out 1–300 Hz: dB, ° | Z_out 1–500 Hz: dB, ° "
        "| Z_out 1 Hz–2 kHz: dB, ° | loop gain 1 Hz–1 kHz: dB, ° | CPU of the sweeps (s) |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for controller in CONTROLLERS:
        for kw, rpm in LEVELS:
            source = _load(kw, base)
            model_source = linearise(ac_sweep.steady_state(base, controller, source, rpm))
            cpl = BusLoad(power_W=source.current_A * base.bus.v_ref)
            model_cpl = linearise(ac_sweep.steady_state(base, controller, cpl, rpm))
            t0 = time.process_time()
            tones, z = ac_sweep.impedance_sweep(base, controller, source, rpm, settings)
            lg_settings = replace(settings, amplitude=ac_sweep.LOOP_GAIN_AMPLITUDE_V)
            lg_tones, lg = ac_sweep.loop_gain_sweep(base, controller, cpl, rpm, lg_settings)
            spent = time.process_time() - t0
            zp = output_impedance(model_source, tones)
            cells = [agreement(z[tones <= top], zp[tones <= top]) for top in (300.0, 500.0)]
            cells.append(agreement(z, zp))
            cells.append(agreement(lg, loop_gain(model_cpl, lg_tones)))
            text = " | ".join(f"{dB:.2f}, {deg:.1f}" for dB, deg in cells)
            print(f"| {controller} | {kw:g} | {rpm:.0f} | {text} | {spent:.1f} |", flush=True)


def modes_table() -> None:
    sc = load_scenario("case1")
    print(
        "| controller | load (kW) | step | model (NMPC gain) | slowest mode: model s (1/s) "
        "| fitted (1/s) | difference | next: model | fitted |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for controller in CONTROLLERS:
        for kw, rpm in LEVELS[1:3]:
            load = _load(kw, sc)
            op_models = {}
            for step in (1.0, -1.0):
                fitted, tail = fit_step(sc, controller, load, rpm, step)
                # the tuned NMPC's gain has two branches (docs/stability.md): the model
                # of the side the response's tail lies on
                side = "mean" if controller != "nmpc-tuned" else ("above" if tail > 0 else "below")
                label = "point" if controller == "nmpc" else side
                if side not in op_models:
                    op = ac_sweep.steady_state(sc, controller, load, rpm)
                    op_models[side] = linearise(op, nmpc_side=side)
                md = [m for m in modes(op_models[side]) if math.isfinite(m.s.real)]
                slow = md[0].s
                near = fitted[np.argmin(np.abs(fitted - slow))]
                rest = [m.s for m in md[1:] if abs(m.s - slow) > 1e-6 * abs(slow)]
                nxt = rest[0] if rest else complex("nan")
                near2 = fitted[np.argmin(np.abs(fitted - nxt))] if rest else complex("nan")
                print(
                    f"| {controller} | {kw:g} | {step:+g} A | {label} | {_c(slow)} | {_c(near)} | "
                    f"{abs(near - slow) / abs(slow):.1%} | {_c(nxt)} | {_c(near2)} |",
                    flush=True,
                )


def _c(s: complex) -> str:
    if not np.isfinite(s):
        return "–"
    return f"{s.real:.1f}" if abs(s.imag) < 1e-6 else f"{s.real:.1f} ± {abs(s.imag):.1f}j"


def fit_step(
    sc, controller: str, load: BusLoad, rpm: float, step: float, order: int = 3
) -> tuple[np.ndarray, float]:
    """Poles a matrix pencil fits to v_dc at the outer samples after a step of ``step``
    A, and the sign of the response's tail (v_dc - v_ref 20–40 ms after the step)."""
    r = ac_sweep.step_response(sc, controller, load, rpm, step, 0.08, t_step=0.005)
    t, v = r[:, 0], r[:, 1]
    k0 = int(np.searchsorted(t, 0.005 - 1e-9))
    idx = np.arange(k0, len(t), 20)
    ts, vs = t[idx], v[idx]
    y = vs[1:] - vs[-1]
    tail = float(np.mean(v[(t > 0.025) & (t < 0.045)] - sc.bus.v_ref))
    return ac_sweep.fit_modes(ts[1:101], y[:100], order), tail


# Steps of the finite differences (v_dc V, i_L A, e_int V·s, i_d*_-1 A, i_q*_-1 A): far
# above the solver's tolerance over the step, far below the signals.
FD_STEPS = np.array([0.05, 0.05, 1e-4, 0.1, 0.1])


def gain_table() -> None:
    sc = load_scenario("case1")
    print("| controller | load (kW) | rpm | D(h) | D(2h) | 2 D(2h) - D(h) | largest entry |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for controller in ("nmpc", "nmpc-tuned"):
        for kw, rpm in LEVELS:
            load = _load(kw, sc)
            op = ac_sweep.steady_state(sc, controller, load, rpm)
            outer, omega = op.board.outer, op.omega_r
            kkt = nmpc_step_jacobian(outer, op.v_dc, load.current_A, omega)[:2]
            d1, d2 = (
                outer_step_fd(outer, op.v_dc, load.current_A, omega, k * FD_STEPS)[:2]
                for k in (1.0, 2.0)
            )
            scale = float(np.max(np.abs(kkt)))
            cells = [float(np.max(np.abs(kkt - d))) / scale for d in (d1, d2, 2 * d2 - d1)]
            print(
                f"| {controller} | {kw:g} | {rpm:.0f} | {cells[0]:.1e} | {cells[1]:.1e} | "
                f"**{cells[2]:.1e}** | {scale:.3g} |",
                flush=True,
            )


def boundary_table() -> None:
    base = load_scenario("case1")
    print(
        "| controller | C (mF) | filter | boundary (kW) | at 95 %: model σ (1/s), hold (s), "
        "v_dc swing first → last 25 ms (V) | at 105 % | the scan's first unstable point "
        "above a stable one past 105 % | 95 % settles, 105 % grows | every run as its σ says |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for controller in ("nmpc", "pi-mtpa"):
        for C in CAPACITORS:
            sc = base if C == base.bus.C else replace(base, bus=replace(base.bus, C=C))
            for name, f in FILTERS.items():
                level = LoadLevel(0.0, BusLoad(power_W=40e3, input_filter=f), 7000.0)
                b = stability_boundary(sc, controller, level, points=70)
                cells = []
                sigmas = []
                ok = b.limited_by == "stability"
                as_model = True
                for frac, should_grow in ((0.95, False), (1.05, True)):
                    sigma, duration, first, last, lost = verify(sc, controller, f, frac * b.power_W)
                    grows = lost or last > first
                    ok = ok and grows == should_grow
                    as_model = as_model and grows == (sigma > 0)
                    tail = "bus lost" if lost else f"{last:.3g}"
                    cells.append(f"{sigma:+.1f}, {duration:.2f}, {first:.3g} → {tail}")
                    sigmas.append(sigma)
                inside = "–"
                if b.unstable and sigmas[1] < 0:
                    # a window: 105 % is past it; the first unstable point of the scan
                    p_in = b.unstable[0][0]
                    sigma, duration, first, last, lost = verify(sc, controller, f, p_in)
                    as_model = as_model and (lost or last > first) == (sigma > 0)
                    tail = "bus lost" if lost else f"{last:.3g}"
                    inside = f"{p_in / 1e3:.1f} kW: {sigma:+.1f}, {first:.3g} → {tail}"
                print(
                    f"| {controller} | {1e3 * C:g} | {name} | {b.power_W / 1e3:.1f} "
                    f"({b.limited_by}) | {cells[0]} | {cells[1]} | {inside} | "
                    f"{'yes' if ok else 'no'} | {'yes' if as_model else 'no'} |",
                    flush=True,
                )


# The kick that tests the boundary: the load's power up by this share for one outer
# period (0.5 ms), from the steady state at the power tested. Near the boundary the
# filter's resonance rings: 0.1 % gives a swing of about 75 mV (1 % gave ten times it).
KICK = 0.001


def verify(sc, controller, f, power: float) -> tuple[float, float, float, float, bool]:
    """The model's growth rate σ = ln|z|max / T_s,o (1/s) with the filtered load at
    ``power``, and a run from the steady state at that power (where the linearisation
    was taken) kicked at 5 ms by ``KICK`` of the power for one outer period, then held
    long enough for σ to act (3/|σ|, 0.1–1 s): the v_dc swing (half of max - min) over
    the 25 ms after the kick and the last 25 ms, and whether the bus was lost (outside
    [v_min, v_max], or the run ended)."""
    load = BusLoad(power_W=power, input_filter=f)
    op = ac_sweep.steady_state(sc, controller, load, 7000.0)
    model = linearise(op)
    Phi, _ = model.lifted()
    sigma = math.log(float(np.max(np.abs(np.linalg.eigvals(Phi))))) / model.T_s_outer
    hold = min(max(3.0 / max(abs(sigma), 1e-9), 0.1), 1.0)
    t_kick, t_back = 0.005, 0.005 + model.T_s_outer
    schedule = [
        (0.0, load),
        (t_kick, BusLoad(power_W=(1.0 + KICK) * power, input_filter=f)),
        (t_back, load),
    ]
    r = ac_sweep.run_from(op, sc, schedule, t_back + hold)
    t, v = r[:, 0], r[:, 1]

    def swing(mask: np.ndarray) -> float:
        return 0.5 * float(v[mask].max() - v[mask].min()) if mask.any() else math.nan

    first = swing((t >= t_back) & (t < t_back + 0.025))
    last = swing(t >= t[-1] - 0.025)
    lost = bool(
        np.any(v < sc.bus.v_min) or np.any(v > sc.bus.v_max) or t[-1] < t_back + hold - 1e-3
    )
    return sigma, hold, first, last, lost


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("what", choices=("cpu", "agreement", "modes", "gain", "boundary"))
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--model", default="averaged", choices=("averaged", "switching"))
    args = parser.parse_args()
    if args.what == "cpu":
        cpu(args.repeats)
    elif args.what == "agreement":
        agreement_table(args.model)
    elif args.what == "modes":
        modes_table()
    elif args.what == "gain":
        gain_table()
    else:
        boundary_table()
    sys.stdout.flush()


if __name__ == "__main__":
    main()
