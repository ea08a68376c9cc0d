"""Stability and impedance of the generator unit at each load level of a scenario.

For every load level (a segment of the scenario's ``[[load]]`` profile) and controller:

- the closed loop linearised at its steady state (``linearise``): the eigenvalues of the
  loop lifted to one outer period with the load on the bus, their damping, frequency and
  group (bus, current loop, integrator);
- the output impedance Z_out(f) at the DC-bus terminals of the source alone (the load
  replaced by its steady current) and the v_dc loop gain T(f) with the load, predicted
  from the linearisation and, with ``sweep``, measured by multisine AC sweeps on the
  simulation (``ac_sweep``);
- the load's input impedance Z_in(f) (a constant-power load, −v²/P, behind its LC input
  filter if it has one), Middlebrook's minor loop Z_out/Z_in with its gain and phase
  margins, and the stability boundary: the largest constant-power load (with the same
  filter, at the same speed) for which the lifted loop's eigenvalues stay inside the unit
  circle, found by bisection on the linearisation at each power's steady state.

``analyse(scenario)`` returns it all; ``write_stability_folder`` writes the result folder
(JSON, CSV, figures) of ``pmsg-nmpc stability``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from pmsg_nmpc.analysis import ac_sweep
from pmsg_nmpc.analysis.linearise import (
    BusLoad,
    ClosedLoopModel,
    Mode,
    linearise,
    loop_gain,
    modes,
    output_impedance,
)
from pmsg_nmpc.control.outer import REGISTRY
from pmsg_nmpc.errors import ParameterError
from pmsg_nmpc.plant.loads import ConstantCurrentLoad, ConstantPowerLoad
from pmsg_nmpc.sim.scenario import Scenario

# Middlebrook's minor loop and the margins are evaluated on this many log-spaced points
# per decade from f_lo to just below the outer Nyquist frequency.
POINTS_PER_DECADE = 60
# Bisection of the stability boundary: to this share of the capability.
BOUNDARY_TOLERANCE = 2e-3


@dataclass(frozen=True)
class LoadLevel:
    """One load level: from ``t_s`` (s), ``load`` on the bus at ``speed_rpm``."""

    t_s: float
    load: BusLoad
    speed_rpm: float

    @property
    def bus_power_W(self) -> float:
        """Terminal power at v_ref (W), without the bleeder."""
        return self.load.power_W if self.load.power_W is not None else math.nan


def load_levels(scenario: Scenario) -> list[LoadLevel]:
    """The scenario's load levels: each ``[[load]]`` segment (constant power, with its
    filter, or constant current) at the speed at its start."""
    levels = []
    for t, seg in scenario.load.segments:
        if isinstance(seg, ConstantPowerLoad):
            load = BusLoad(power_W=seg.power, input_filter=seg.input_filter)
        elif isinstance(seg, ConstantCurrentLoad):
            load = BusLoad(current_A=seg.current_A)
        else:
            raise ParameterError(
                "the stability analysis takes constant-power and constant-current loads; "
                f"the load from t = {t:g} s is {type(seg).__name__}"
            )
        levels.append(LoadLevel(t, load, scenario.speed.rpm(t)))
    unique: list[LoadLevel] = []
    for level in levels:  # a pulse returns to its first level: analyse it once
        if all((u.load, u.speed_rpm) != (level.load, level.speed_rpm) for u in unique):
            unique.append(level)
    return unique


def input_impedance(load: BusLoad, v_dc: float, freqs_Hz: np.ndarray) -> np.ndarray:
    """The load's incremental input impedance Z_in(f) (Ω) at a bus at v_dc (V): a
    constant-power load is −v²/P, behind its filter R + jωL + 1/(jωC − P/v_f²); a
    constant current is an open circuit (inf)."""
    s = 2j * math.pi * np.asarray(freqs_Hz, dtype=float)
    if load.power_W is None:
        return np.full(s.shape, np.inf + 0j)
    f = load.input_filter
    if f is None:
        return np.full(s.shape, -(v_dc**2) / load.power_W + 0j)
    v_f = float(load.equilibrium(v_dc)[1])
    return f.R + s * f.L + 1.0 / (s * f.C - load.power_W / v_f**2)


@dataclass(frozen=True)
class Margins:
    """Gain margin (dB) at the phase crossings of −180° and phase margin (°) at the
    gain crossings of 0 dB of a loop gain, with their frequencies (Hz); inf (and NaN
    frequency) where the loop never crosses."""

    gain_margin_dB: float
    gain_margin_Hz: float
    phase_margin_deg: float
    crossover_Hz: float


def margins(freqs_Hz: np.ndarray, L: np.ndarray) -> Margins:
    """The margins of a loop gain L(f) (negative feedback: 1 + L), the worst crossing of
    each kind on the grid (linear interpolation between its points)."""
    mag = np.abs(L)
    phase = np.angle(L)  # (−π, π]; −180° is where the phase wraps
    gm, gm_f = math.inf, math.nan
    for k in range(len(L) - 1):
        a, b = L[k], L[k + 1]
        if a.imag * b.imag < 0 and (a.real < 0 or b.real < 0):  # crosses the negative axis
            w = a.imag / (a.imag - b.imag)
            x = a.real + w * (b.real - a.real)
            if x < 0:
                value = -20.0 * math.log10(-x)
                if value < gm:
                    gm, gm_f = value, freqs_Hz[k] + w * (freqs_Hz[k + 1] - freqs_Hz[k])
    pm, pm_f = math.inf, math.nan
    for k in range(len(L) - 1):
        if (mag[k] - 1.0) * (mag[k + 1] - 1.0) < 0:
            w = (1.0 - mag[k]) / (mag[k + 1] - mag[k])
            ph = phase[k] + w * (_wrap(phase[k + 1] - phase[k]))
            value = 180.0 - abs(math.degrees(_wrap(ph)))
            if value < pm:
                pm, pm_f = value, freqs_Hz[k] + w * (freqs_Hz[k + 1] - freqs_Hz[k])
    return Margins(gm, gm_f, pm, pm_f)


def _wrap(angle: float) -> float:
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


@dataclass(frozen=True)
class Boundary:
    """The largest constant-power load (W at the terminals) up to which the loop with the
    load's filter is stable at every power at the level's speed: the first crossing of
    the unit circle from no load (``limited_by`` "stability"), or the top of the scan,
    ``capability_W``, when it is stable all the way (``limited_by`` "capability"); the
    largest eigenvalue magnitude just below and above it; ``step_W`` the scan's step
    and ``unstable`` the scan's unstable points (W, |z|max) above the crossing: the
    stable set need not be an interval (the paper's NMPC has a window where its plan
    starts to meet the voltage limit)."""

    power_W: float
    capability_W: float
    limited_by: str
    magnitude_below: float
    magnitude_above: float
    step_W: float = math.nan
    unstable: tuple[tuple[float, float], ...] = ()


@dataclass
class LevelResult:
    """Everything about one load level and controller."""

    controller: str
    level: LoadLevel
    point: dict
    modes: list[Mode]
    stable: bool
    freqs_Hz: np.ndarray
    z_out: np.ndarray
    z_in: np.ndarray
    loop_freqs_Hz: np.ndarray
    loop: np.ndarray
    loop_margins: Margins
    middlebrook: Margins
    impedance_ratio_margin_dB: float
    boundary: Boundary | None = None
    sweep: dict = field(default_factory=dict)


def _log_grid(f_lo: float, f_hi: float) -> np.ndarray:
    n = max(int(POINTS_PER_DECADE * math.log10(f_hi / f_lo)), 8)
    return np.geomspace(f_lo, f_hi, n)


def _largest_magnitude(model: ClosedLoopModel) -> float:
    Phi, _ = model.lifted()
    return float(np.max(np.abs(np.linalg.eigvals(Phi))))


def _model_with(scenario, controller, load: BusLoad, speed_rpm: float) -> ClosedLoopModel:
    return linearise(ac_sweep.steady_state(scenario, controller, load, speed_rpm))


def capability_W(scenario: Scenario, speed_rpm: float) -> float:
    """The largest terminal power (W) the machine delivers at v_ref at this speed (the
    bleeder's share taken off)."""
    from pmsg_nmpc.sim.build import max_deliverable_power

    bus = scenario.plant_bus
    p_max = max_deliverable_power(scenario.plant_machine, speed_rpm, bus.v_ref, include_rs=True)
    return float(p_max - bus.v_ref**2 / bus.R)


def stability_boundary(
    scenario: Scenario,
    controller: str,
    level: LoadLevel,
    margin: float = 0.98,
    points: int = 25,
) -> Boundary:
    """The largest constant-power load with the level's filter (if any) up to which the
    linearised loop is stable: a scan of ``points`` powers from ``margin``/``points`` of
    the capability to ``margin`` of it (above, the controller's limits bind: no
    small-signal answer), each steady state continued from the last, then a bisection
    of the first unstable interval (to ``BOUNDARY_TOLERANCE`` of the capability). An
    unstable window narrower than the step can be missed: ``step_W`` says how fine."""
    f = level.load.input_filter
    cap = margin * capability_W(scenario, level.speed_rpm)
    step = cap / points
    grid = step * np.arange(1, points + 1)

    def magnitude(power: float, previous):
        load = BusLoad(power_W=power, input_filter=f)
        op = ac_sweep.steady_state(scenario, controller, load, level.speed_rpm, 0.04, previous)
        return _largest_magnitude(linearise(op)), op

    op = ac_sweep.steady_state(
        scenario, controller, BusLoad(power_W=grid[0], input_filter=f), level.speed_rpm
    )
    scan = []
    for power in grid:
        m, op = magnitude(float(power), op)
        scan.append((float(power), m, op))
    first = next((k for k, (_, m, _) in enumerate(scan) if m >= 1.0), None)
    if first is None:
        return Boundary(cap, cap, "capability", scan[-1][1], math.nan, step)
    unstable = tuple((p, m) for p, m, _ in scan[first:] if m >= 1.0)
    if first == 0:
        return Boundary(0.0, cap, "stability", math.nan, scan[0][1], step, unstable)
    (lo, m_lo, op_lo), (hi, m_hi, _) = scan[first - 1], scan[first]
    while hi - lo > BOUNDARY_TOLERANCE * cap:
        mid = 0.5 * (lo + hi)
        m, op_mid = magnitude(mid, op_lo)
        if m < 1.0:
            lo, m_lo, op_lo = mid, m, op_mid
        else:
            hi, m_hi = mid, m
    return Boundary(0.5 * (lo + hi), cap, "stability", m_lo, m_hi, step, unstable)


def _boundary_once(
    scenario: Scenario, controller: str, level: LoadLevel, known: dict | None
) -> Boundary:
    """``stability_boundary``, once per controller, speed and filter in ``known`` (the
    levels of one scenario share it)."""
    if known is None:
        return stability_boundary(scenario, controller, level)
    key = (controller, level.speed_rpm, level.load.input_filter)
    if key not in known:
        known[key] = stability_boundary(scenario, controller, level)
    return known[key]


def analyse_level(
    scenario: Scenario,
    controller: str,
    level: LoadLevel,
    frequencies: tuple[float, float, int] = (1.0, 2000.0, 40),
    sweep: bool = False,
    boundary: bool = True,
    boundaries: dict | None = None,
) -> LevelResult:
    """One load level with one controller (module docstring); ``boundaries`` keeps the
    boundaries already found for the same scenario."""
    f_lo, f_hi, n = frequencies
    source_load = BusLoad(current_A=level.load.dc_current(scenario.plant_bus.v_ref))
    source = _model_with(scenario, controller, source_load, level.speed_rpm)
    with_load = (
        source
        if level.load.power_W is None
        else _model_with(scenario, controller, level.load, level.speed_rpm)
    )
    v_dc = source.point["v_dc_V"]
    f_nyq = 0.5 / source.T_s_outer
    freqs = _log_grid(f_lo, f_hi)
    z_out = output_impedance(source, freqs)
    z_in = input_impedance(level.load, v_dc, freqs)
    loop_freqs = _log_grid(f_lo, min(f_hi, 0.995 * f_nyq))
    T = loop_gain(with_load, loop_freqs)
    below = freqs < f_nyq
    with np.errstate(divide="ignore", invalid="ignore"):
        minor = z_out[below] / z_in[below]
        ratio = np.abs(z_in[below]) / np.abs(z_out[below])
    md = modes(with_load)
    result = LevelResult(
        controller=controller,
        level=level,
        point=source.point,
        modes=md,
        stable=bool(md[0].magnitude < 1.0),
        freqs_Hz=freqs,
        z_out=z_out,
        z_in=z_in,
        loop_freqs_Hz=loop_freqs,
        loop=T,
        loop_margins=margins(loop_freqs, T),
        middlebrook=margins(freqs[below], minor),
        impedance_ratio_margin_dB=float(20.0 * np.log10(np.min(ratio))),
    )
    if boundary and level.load.power_W is not None:
        result.boundary = _boundary_once(scenario, controller, level, boundaries)
    if sweep:
        settings = ac_sweep.SweepSettings(f_lo=f_lo, f_hi=f_hi, n=n, window_s=1.0 / min(f_lo, 1.0))
        tones, z_meas = ac_sweep.impedance_sweep(
            scenario, controller, source_load, level.speed_rpm, settings
        )
        lg_settings = replace(settings, amplitude=ac_sweep.LOOP_GAIN_AMPLITUDE_V)
        lg_tones, t_meas = ac_sweep.loop_gain_sweep(
            scenario, controller, level.load, level.speed_rpm, lg_settings
        )
        result.sweep = {
            "tones_Hz": tones,
            "z_out": z_meas,
            "z_out_predicted": output_impedance(source, tones),
            "loop_tones_Hz": lg_tones,
            "loop": t_meas,
            "loop_predicted": loop_gain(with_load, lg_tones),
        }
    return result


def agreement(measured: np.ndarray, predicted: np.ndarray) -> tuple[float, float]:
    """Largest |20 log10 |m/p|| (dB) and |∠(m/p)| (°) over the points."""
    r = np.asarray(measured) / np.asarray(predicted)
    return float(np.max(np.abs(20 * np.log10(np.abs(r))))), float(
        np.max(np.abs(np.degrees(np.angle(r))))
    )


@dataclass
class StabilityReport:
    """``analyse``'s answer: one ``LevelResult`` per load level and controller."""

    scenario: str
    results: list[LevelResult]
    frequencies: tuple[float, float, int]
    model: str = "averaged"


def analyse(
    scenario: Scenario,
    controllers: Sequence[str] | None = None,
    frequencies: tuple[float, float, int] = (1.0, 2000.0, 40),
    sweep: bool = False,
    boundary: bool = True,
    model: str = "averaged",
) -> StabilityReport:
    """The stability analysis of every load level of ``scenario`` for each controller
    (default: the scenario's), on the ``model`` ("averaged" or "switching": the switching
    loop linearised at its own steady state, the plant averaged over the rotor angle;
    the sweeps, the boundary's scan and its steady states on that model too)."""
    if model not in ("averaged", "switching"):
        raise ParameterError(f"--model {model!r}: must be averaged or switching")
    names = list(controllers) if controllers else [scenario.controller]
    for name in names:
        if name not in REGISTRY:
            raise ParameterError(f"controller {name!r}: unknown; known: {', '.join(REGISTRY)}")
    f_lo, f_hi, n = frequencies
    if not (0 < f_lo < f_hi and int(n) >= 2):
        raise ParameterError(f"--frequencies {f_lo} {f_hi} {n}: need 0 < A < B and N ≥ 2")
    if f_lo < 0.1:
        raise ParameterError(f"--frequencies: A = {f_lo} Hz: the sweep's window is 1/A; A ≥ 0.1")
    sc = scenario.with_options(model=model)
    if model == "switching":
        _check_switching(sc)
    known: dict = {}
    results = [
        analyse_level(sc, name, level, (f_lo, f_hi, int(n)), sweep, boundary, known)
        for name in names
        for level in load_levels(sc)
    ]
    return StabilityReport(scenario.name, results, (f_lo, f_hi, int(n)), model)


def _check_switching(sc: Scenario) -> None:
    """Refuse, before any run, what the switching plant's linearisation does not cover."""
    if sc.plant_saturation is not None:
        raise ParameterError(
            "--model switching: the stability analysis linearises the switching plant without "
            "saturation; remove the scenario's saturation or use the averaged model"
        )
    if any(level.load.input_filter is not None for level in load_levels(sc)):
        raise ParameterError(
            "--model switching: a load behind an input filter is analysed on the averaged "
            "model only (the switching plant is linearised with the load at the bus terminals)"
        )


# --- the result folder ---


def _mode_rows(result: LevelResult) -> list[dict]:
    return [
        {
            "z_real": m.z.real,
            "z_imag": m.z.imag,
            "magnitude": m.magnitude,
            "s_real_per_s": m.s.real if math.isfinite(m.s.real) else None,
            "s_imag_rad_s": m.s.imag,
            "damping": m.damping,
            "frequency_Hz": m.frequency_Hz,
            "group": m.group,
        }
        for m in result.modes
    ]


def _margins_dict(m: Margins) -> dict:
    def num(x: float) -> float | None:
        return x if math.isfinite(x) else None

    return {
        "gain_margin_dB": num(m.gain_margin_dB),
        "gain_margin_Hz": num(m.gain_margin_Hz),
        "phase_margin_deg": num(m.phase_margin_deg),
        "crossover_Hz": num(m.crossover_Hz),
    }


def summary(report: StabilityReport) -> dict:
    """The report as plain JSON-able data (stability.json)."""
    levels = []
    for r in report.results:
        f = r.level.load.input_filter
        entry: dict = {
            "controller": r.controller,
            "t_s": r.level.t_s,
            "speed_rpm": r.level.speed_rpm,
            "load": {
                "power_W": r.level.load.power_W,
                "current_A": r.level.load.current_A if r.level.load.power_W is None else None,
                "filter": None if f is None else {"L_H": f.L, "C_F": f.C, "R_ohm": f.R},
            },
            "operating_point": r.point,
            "stable": r.stable,
            "largest_eigenvalue_magnitude": r.modes[0].magnitude,
            "modes": _mode_rows(r),
            "loop_gain_margins": _margins_dict(r.loop_margins),
            "middlebrook_margins": _margins_dict(r.middlebrook),
            "impedance_ratio_margin_dB": r.impedance_ratio_margin_dB,
        }
        if r.boundary is not None:
            b = r.boundary
            entry["boundary"] = {
                "largest_power_W": b.power_W,
                "capability_W": b.capability_W,
                "limited_by": b.limited_by,
                "magnitude_below": b.magnitude_below if math.isfinite(b.magnitude_below) else None,
                "magnitude_above": b.magnitude_above if math.isfinite(b.magnitude_above) else None,
                "scan_step_W": b.step_W,
                "unstable_points_W_magnitude": [list(u) for u in b.unstable],
            }
        if r.sweep:
            sw = r.sweep
            band = (sw["tones_Hz"] >= 1.0) & (sw["tones_Hz"] <= 500.0)
            entry["sweep_agreement"] = {
                "z_out_1_500Hz_dB_deg": agreement(sw["z_out"][band], sw["z_out_predicted"][band])
                if band.any()
                else None,
                "z_out_all_dB_deg": agreement(sw["z_out"], sw["z_out_predicted"]),
                "loop_gain_dB_deg": agreement(sw["loop"], sw["loop_predicted"]),
            }
        levels.append(entry)
    return {
        "scenario": report.scenario,
        "model": report.model,
        "frequencies_Hz": list(report.frequencies),
        "levels": levels,
    }


def _bode_columns(prefix: str, values: np.ndarray) -> dict[str, np.ndarray]:
    return {
        f"{prefix}_mag_dB": 20 * np.log10(np.abs(values)),
        f"{prefix}_phase_deg": np.degrees(np.angle(values)),
    }


def write_stability_folder(
    report: StabilityReport,
    out_dir: Path,
    plots: bool = True,
    maps: list[StabilityMap] | None = None,
) -> list[Path]:
    """stability.json, impedance.csv, loop_gain.csv, modes.csv, sweep.csv (with the
    sweep) and the figures, written whole (``io.result_files.write_atomically``)."""
    from pmsg_nmpc.io.result_files import json_writer, write_atomically, write_csv

    def stacked(make) -> dict[str, np.ndarray]:
        parts = [make(i, r) for i, r in enumerate(report.results)]
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

    def impedance(i: int, r: LevelResult) -> dict[str, np.ndarray]:
        n = r.freqs_Hz.size
        with np.errstate(divide="ignore"):
            cols = {
                "level": np.full(n, i, dtype=float),
                "frequency_Hz": r.freqs_Hz,
                **_bode_columns("z_out", r.z_out),
                **_bode_columns("z_in", r.z_in),
            }
        return cols

    def loop(i: int, r: LevelResult) -> dict[str, np.ndarray]:
        n = r.loop_freqs_Hz.size
        return {
            "level": np.full(n, i, dtype=float),
            "frequency_Hz": r.loop_freqs_Hz,
            **_bode_columns("loop_gain", r.loop),
        }

    def mode_table(i: int, r: LevelResult) -> dict[str, np.ndarray]:
        rows = _mode_rows(r)
        cols = {"level": np.full(len(rows), i, dtype=float)}
        for key in ("z_real", "z_imag", "magnitude", "damping", "frequency_Hz"):
            cols[key] = np.array([row[key] for row in rows], dtype=float)
        cols["s_real_per_s"] = np.array(
            [np.nan if row["s_real_per_s"] is None else row["s_real_per_s"] for row in rows]
        )
        cols["group"] = np.array(
            [float(("bus", "current loop", "integrator").index(row["group"])) for row in rows]
        )
        return cols

    data = summary(report)
    if maps:
        data["map_controllers"] = [m.controller for m in maps]
    writers = {
        "stability.json": json_writer(data),
        "impedance.csv": lambda p: write_csv(p, stacked(impedance)),
        "loop_gain.csv": lambda p: write_csv(p, stacked(loop)),
        "modes.csv": lambda p: write_csv(p, stacked(mode_table)),
    }
    if all(r.sweep for r in report.results):

        def sweep_cols(i: int, r: LevelResult) -> dict[str, np.ndarray]:
            sw = r.sweep
            return {
                "level": np.full(sw["tones_Hz"].size, i, dtype=float),
                "frequency_Hz": sw["tones_Hz"],
                **_bode_columns("z_out_sweep", sw["z_out"]),
                **_bode_columns("z_out_predicted", sw["z_out_predicted"]),
            }

        def loop_sweep_cols(i: int, r: LevelResult) -> dict[str, np.ndarray]:
            sw = r.sweep
            return {
                "level": np.full(sw["loop_tones_Hz"].size, i, dtype=float),
                "frequency_Hz": sw["loop_tones_Hz"],
                **_bode_columns("loop_gain_sweep", sw["loop"]),
                **_bode_columns("loop_gain_predicted", sw["loop_predicted"]),
            }

        writers["sweep_impedance.csv"] = lambda p: write_csv(p, stacked(sweep_cols))
        writers["sweep_loop_gain.csv"] = lambda p: write_csv(p, stacked(loop_sweep_cols))
    if plots:
        from pmsg_nmpc.analysis import stability_figures as figs

        writers["stability_zout.png"] = lambda p: figs.impedance_figure(report, p)
        writers["stability_loop_gain.png"] = lambda p: figs.loop_gain_figure(report, p)
        writers["stability_middlebrook.png"] = lambda p: figs.middlebrook_figure(report, p)
        writers["stability_poles.png"] = lambda p: figs.pole_figure(report, p)
    if maps:
        writers.update(map_writers(maps, plots))
    return write_atomically(out_dir, writers, kind="stability", run={"scenario": report.scenario})


def run_command(
    scenario: str,
    out_dir: Path,
    frequencies: tuple[float, float, int],
    sweep: bool,
    controllers: Sequence[str] | None,
    plots: bool = True,
    with_map: bool = False,
    model: str = "averaged",
) -> StabilityReport:
    """``pmsg-nmpc stability``: analyse on ``model``, write the folder, print one line per
    level; with ``with_map`` also the stability map (``default_map``, averaged model)."""
    from pmsg_nmpc.sim.scenario import load_scenario

    if with_map and model != "averaged":
        raise ParameterError("--map is computed on the averaged model: drop --model switching")
    sc = load_scenario(scenario)
    report = analyse(sc, controllers, frequencies, sweep, model=model)
    print(f"{sc.name} on the {model} model")
    maps = None
    if with_map:
        names = list(controllers) if controllers else [sc.controller]
        maps = [default_map(sc, name) for name in names]
    paths = write_stability_folder(report, out_dir, plots=plots, maps=maps)
    for r in report.results:
        b = r.boundary
        edge = ""
        if b is not None:
            word = "stable up to the capability" if b.limited_by == "capability" else "boundary"
            edge = f"; {word} {b.power_W / 1e3:.1f} kW"
        mb = r.middlebrook
        gm = "inf" if not math.isfinite(mb.gain_margin_dB) else f"{mb.gain_margin_dB:.1f} dB"
        fit = ""
        if r.sweep:
            dB, deg = agreement(r.sweep["z_out"], r.sweep["z_out_predicted"])
            fit = f"; sweep vs model |Z_out| {dB:.2f} dB, {deg:.1f}°"
        print(
            f"{_level_name(r)}: {'stable' if r.stable else 'UNSTABLE'} "
            f"(|z|max {r.modes[0].magnitude:.4f}), loop PM {r.loop_margins.phase_margin_deg:.1f}°"
            f" at {r.loop_margins.crossover_Hz:.0f} Hz, minor-loop GM {gm}, "
            f"|Z_in|/|Z_out| ≥ {r.impedance_ratio_margin_dB:.1f} dB{edge}{fit}"
        )
    print(f"wrote {out_dir} ({len(paths)} files)")
    return report


def _level_name(r: LevelResult) -> str:
    load = r.level.load
    what = f"{load.power_W / 1e3:.2f} kW" if load.power_W is not None else f"{load.current_A:g} A"
    return f"{r.controller} {what} at {r.level.speed_rpm:.0f} rpm"


@dataclass(frozen=True)
class StabilityMap:
    """The largest eigenvalue magnitude of the loop with a constant-power load (with the
    scenario's first filter, if any) over speed × power: ``magnitude[i, j]`` at
    ``speeds_rpm[i]``, ``powers_W[j]``; NaN beyond 98 % of the capability."""

    controller: str
    speeds_rpm: np.ndarray
    powers_W: np.ndarray
    magnitude: np.ndarray


def stability_map(
    scenario: Scenario,
    controller: str,
    speeds_rpm: Sequence[float] | np.ndarray,
    powers_W: Sequence[float] | np.ndarray,
) -> StabilityMap:
    """``StabilityMap`` on the averaged model: at each speed the powers in increasing
    order, each steady state continued from the last (one board per speed)."""
    sc = scenario.with_options(model="averaged")
    first = sc.load.segments[0][1]
    f = first.input_filter if isinstance(first, ConstantPowerLoad) else None
    speeds, powers = np.asarray(speeds_rpm, float), np.sort(np.asarray(powers_W, float))
    out = np.full((speeds.size, powers.size), np.nan)
    for i, rpm in enumerate(speeds):
        top = 0.98 * capability_W(sc, float(rpm))
        op = None
        for j, power in enumerate(powers):
            if not 0 < power <= top:
                continue
            load = BusLoad(power_W=float(power), input_filter=f)
            settle = 0.04 if op is not None else 0.02
            op = ac_sweep.steady_state(sc, controller, load, float(rpm), settle, op)
            out[i, j] = _largest_magnitude(linearise(op))
    return StabilityMap(controller, speeds, powers, out)


def map_writers(maps: list[StabilityMap], plots: bool = True) -> dict:
    """The writers of stability_map.csv (controller index as in stability.json's
    ``map_controllers``, speed, power, |z|max) and stability_map.png."""
    from pmsg_nmpc.io.result_files import write_csv

    def table(path: Path) -> None:
        cols: dict[str, list[float]] = {
            "controller": [],
            "speed_rpm": [],
            "power_W": [],
            "magnitude": [],
        }
        for k, m in enumerate(maps):
            for i, rpm in enumerate(m.speeds_rpm):
                for j, p in enumerate(m.powers_W):
                    for key, value in zip(cols, (k, rpm, p, m.magnitude[i, j]), strict=True):
                        cols[key].append(float(value))
        write_csv(path, {k: np.array(v) for k, v in cols.items()})

    writers: dict = {"stability_map.csv": table}
    if plots:
        from pmsg_nmpc.analysis import stability_figures as figs

        writers["stability_map.png"] = lambda p: figs.map_figure(maps, p)
    return writers


def default_map(scenario: Scenario, controller: str) -> StabilityMap:
    """The map of ``pmsg-nmpc stability --map``: 8 speeds from a quarter of the maximum to
    the maximum, constant-power loads from 5 kW to the machine's rating in 24 steps."""
    m = scenario.plant_machine
    speeds = np.linspace(0.25 * m.n_max_rpm, m.n_max_rpm, 8)
    powers = np.linspace(5e3, m.p_max, 24)
    return stability_map(scenario, controller, speeds, powers)
