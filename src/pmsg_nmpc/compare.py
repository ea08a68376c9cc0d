"""Side-by-side comparison of outer controllers on one scenario and one plant.

Each controller (``nmpc``, ``pi-id0``, ``pi-mtpa``) runs the same scenario — machine, bus,
speed, load profile, inner current loop and plant model — through the multi-rate
simulator, and the runs are reduced to the metrics below, one row per controller:

- ``i_abs_ss_A``: steady-state |i_dq| (A, = phase-current peak) per load level, the mean of
  the measured current over the last ``STEADY_WINDOW_S`` of the level (null if the run did
  not reach it);
- ``i_rms_A``: RMS phase current over the run, √(mean(i_d² + i_q²) / 2) (A);
- ``copper_loss_J``: ∫ (3/2) r_s (i_d² + i_q²) dt over the run (J);
- ``v_dc_min_V``, ``v_dc_max_V``: extremes of v_dc over the run (V);
- ``settling_time_ms`` per event: time from the load change until v_dc enters and stays in
  v_ref ± ``SETTLING_BAND`` (until the next event or the end); null if it does not;
- ``v_dc_dev_max_V`` per event: largest |v_dc - v_ref| between the event and the next;
- ``d_abs_max``: largest modulation index |d_dq| applied (1 = end of the linear range of
  sine PWM, |v_dq| = v_dc/2);
- ``regulation_lost`` and ``regulation_lost_at_s``: v_dc left [V_dc-min, V_dc-max] (the
  simulator ends the run cleanly at its floor, 0.5 V_dc-min, or ceiling, 1.25 V_dc-max);
- ``ended_early``, ``solve_time_us_mean`` / ``_max``, ``fallback_steps``, ``wall_time_s``.

Losing regulation is a result: the row says so and the other controllers still run. A
controller that cannot even be built or raises is reported in ``error`` the same way.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from pmsg_nmpc.control.baselines import BASELINE_NAMES
from pmsg_nmpc.metrics import SETTLING_BAND, settling_time
from pmsg_nmpc.params import ParameterError
from pmsg_nmpc.plant.machine import copper_loss
from pmsg_nmpc.scenario import Scenario

CONTROLLERS = ("nmpc", *BASELINE_NAMES)
STEADY_WINDOW_S = 5e-3  # last 5 ms of each load level


def parse_controllers(text: str) -> tuple[str, ...]:
    """``"nmpc,pi-id0"`` → ("nmpc", "pi-id0"); unknown or repeated names are errors."""
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    if not names:
        raise ParameterError("--controllers: give at least one of " + ", ".join(CONTROLLERS))
    unknown = [n for n in names if n not in CONTROLLERS]
    if unknown:
        raise ParameterError(
            f"--controllers: unknown {', '.join(unknown)}; known: {', '.join(CONTROLLERS)}"
        )
    if len(set(names)) != len(names):
        raise ParameterError(f"--controllers: {text!r} names a controller twice")
    return names


def default_runner(scenario: Scenario, controller: str):
    """Run ``controller`` on the scenario's plant and inner loop; returns a ``SimResult``."""
    from pmsg_nmpc.system import run_scenario

    return run_scenario(scenario, controller=controller)


@dataclass(frozen=True)
class ControllerMetrics:
    """One row of the comparison (units in the names; see the module docstring)."""

    controller: str
    i_abs_ss_A: tuple[float | None, ...]
    i_rms_A: float | None
    copper_loss_J: float | None
    v_dc_min_V: float | None
    v_dc_max_V: float | None
    settling_time_ms: tuple[float | None, ...]
    v_dc_dev_max_V: tuple[float | None, ...]
    d_abs_max: float | None
    regulation_lost: bool
    regulation_lost_at_s: float | None
    ended_early: bool
    solve_time_us_mean: float | None
    solve_time_us_max: float | None
    fallback_steps: int
    wall_time_s: float | None
    error: str | None = None


@dataclass(frozen=True)
class Comparison:
    """Metrics of every controller and the runs behind them (None where a run failed)."""

    scenario: str
    model: str
    level_starts_s: tuple[float, ...]
    level_power_kW: tuple[float, ...]
    event_times_s: tuple[float, ...]
    rows: tuple[ControllerMetrics, ...]
    results: dict

    def as_json(self) -> dict:
        return {
            "scenario": self.scenario,
            "model": self.model,
            "level_starts_s": list(self.level_starts_s),
            "level_power_kW": list(self.level_power_kW),
            "event_times_s": list(self.event_times_s),
            "settling_band": SETTLING_BAND,
            "steady_window_s": STEADY_WINDOW_S,
            "controllers": [_json_row(r) for r in self.rows],
        }


def _json_row(row: ControllerMetrics) -> dict:
    out = asdict(row)
    for key, value in out.items():
        if isinstance(value, tuple):
            out[key] = list(value)
    return out


def level_bus_power(scenario: Scenario) -> tuple[float, ...]:
    """Total DC power (kW) of each load level at v_ref, the bleeder included."""
    v = scenario.bus.v_ref
    return tuple(
        (load.current(v) * v + v**2 / scenario.bus.R) / 1e3 for _, load in scenario.load.segments
    )


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def compute_metrics(name: str, scenario: Scenario, result) -> ControllerMetrics:
    """Reduce one ``SimResult`` to its comparison row."""
    bus, machine = scenario.bus, scenario.machine
    t, v = result["t"], result["v_dc"]
    if not len(t):  # the run ended at its first sample
        return _failed_row(name, scenario, None, result)
    i_d, i_q = result["i_d"], result["i_q"]
    i_sq = i_d**2 + i_q**2
    dt = result.T_s_inner
    t_end_run = t[-1] + dt
    bounds = [s for s, _ in scenario.load.segments] + [scenario.duration]

    i_abs_ss = []
    for end in bounds[1:]:
        window = (t >= end - STEADY_WINDOW_S) & (t < end)
        reached = t_end_run >= end - 0.5 * dt and window.any()
        i_abs_ss.append(float(np.mean(np.sqrt(i_sq[window]))) if reached else None)

    settling, deviation = [], []
    for event, next_bound in zip(bounds[1:-1], bounds[2:], strict=True):
        window = (t >= event) & (t < next_bound)
        if not window.any():
            settling.append(None)
            deviation.append(None)
            continue
        deviation.append(float(np.abs(v[window] - bus.v_ref).max()))
        ts = settling_time(t[window], v[window], event, bus.v_ref)
        # not settled: still outside the band at the end of the window, or the run ended
        complete = t_end_run >= next_bound - 0.5 * dt
        settling.append(1e3 * ts if complete and math.isfinite(ts) else None)

    solve_times = np.array([s.solve_time_us for s in result.outer_stats], dtype=float)
    return ControllerMetrics(
        controller=name,
        i_abs_ss_A=tuple(i_abs_ss),
        i_rms_A=_finite(math.sqrt(np.mean(i_sq) / 2.0)),
        copper_loss_J=_finite(float(np.sum(copper_loss(i_d, i_q, machine)) * dt)),
        v_dc_min_V=_finite(float(v.min())),
        v_dc_max_V=_finite(float(v.max())),
        settling_time_ms=tuple(settling),
        v_dc_dev_max_V=tuple(deviation),
        d_abs_max=_finite(float(np.nanmax(np.hypot(result["d_d"], result["d_q"])))),
        regulation_lost=result.regulation_lost_at is not None,
        regulation_lost_at_s=result.regulation_lost_at,
        ended_early=bool(result.ended_early),
        solve_time_us_mean=float(solve_times.mean()) if solve_times.size else None,
        solve_time_us_max=float(solve_times.max()) if solve_times.size else None,
        fallback_steps=int(sum(bool(getattr(s, "fallback", False)) for s in result.outer_stats)),
        wall_time_s=float(result.wall_time_s),
    )


def _failed_row(name: str, scenario: Scenario, error: str | None, result=None) -> ControllerMetrics:
    """Row of a run that produced no samples (``result``) or raised (``error``)."""
    n_levels = len(scenario.load.segments)
    none = (None,) * (n_levels - 1)
    return ControllerMetrics(
        controller=name,
        i_abs_ss_A=(None,) * n_levels,
        i_rms_A=None,
        copper_loss_J=None,
        v_dc_min_V=None,
        v_dc_max_V=None,
        settling_time_ms=none,
        v_dc_dev_max_V=none,
        d_abs_max=None,
        regulation_lost=True,
        regulation_lost_at_s=None if result is None else result.regulation_lost_at,
        ended_early=True,
        solve_time_us_mean=None,
        solve_time_us_max=None,
        fallback_steps=0,
        wall_time_s=None if result is None else float(result.wall_time_s),
        error=error,
    )


def run_comparison(
    scenario: Scenario,
    controllers: Sequence[str] = CONTROLLERS,
    runner: Callable | None = None,
    on_start: Callable[[str], None] | None = None,
) -> Comparison:
    """Run every controller on the scenario (its ``model``) and collect the metrics.

    ``runner(scenario, controller) -> SimResult`` runs one closed loop (default:
    :func:`pmsg_nmpc.system.run_scenario`); ``on_start(name)`` is called before each run.
    """
    runner = default_runner if runner is None else runner
    rows, results = [], {}
    for name in controllers:
        if on_start is not None:
            on_start(name)
        try:
            result = runner(scenario.with_options(controller=name), name)
        except (ArithmeticError, ValueError, RuntimeError) as exc:  # reported, not raised
            rows.append(_failed_row(name, scenario, f"{type(exc).__name__}: {exc}"))
            results[name] = None
            continue
        rows.append(compute_metrics(name, scenario, result))
        results[name] = result
    return Comparison(
        scenario=scenario.name,
        model=scenario.model,
        level_starts_s=tuple(s for s, _ in scenario.load.segments),
        level_power_kW=level_bus_power(scenario),
        event_times_s=tuple(s for s, _ in scenario.load.segments[1:]),
        rows=tuple(rows),
        results=results,
    )


def csv_columns(comparison: Comparison) -> list[str]:
    """Flat CSV header: per-level and per-event keys carry the start time (s)."""
    cols = ["controller"]
    cols += [f"i_abs_ss_A@{t:g}s" for t in comparison.level_starts_s]
    cols += ["i_rms_A", "copper_loss_J", "v_dc_min_V", "v_dc_max_V"]
    cols += [f"settling_time_ms@{t:g}s" for t in comparison.event_times_s]
    cols += [f"v_dc_dev_max_V@{t:g}s" for t in comparison.event_times_s]
    cols += [
        "d_abs_max", "regulation_lost", "regulation_lost_at_s", "ended_early",
        "solve_time_us_mean", "solve_time_us_max", "fallback_steps", "wall_time_s", "error",
    ]  # fmt: skip
    return cols


def _csv_values(row: ControllerMetrics) -> list:
    values: list = [row.controller, *row.i_abs_ss_A, row.i_rms_A, row.copper_loss_J]
    values += [row.v_dc_min_V, row.v_dc_max_V, *row.settling_time_ms, *row.v_dc_dev_max_V]
    values += [row.d_abs_max, row.regulation_lost, row.regulation_lost_at_s, row.ended_early]
    values += [row.solve_time_us_mean, row.solve_time_us_max, row.fallback_steps]
    values += [row.wall_time_s, row.error]
    return ["" if v is None else v for v in values]


def write_outputs(comparison: Comparison, out_dir: Path) -> list[Path]:
    """comparison.csv, comparison.json and the overlay figures; returns the paths."""
    out_dir.mkdir(parents=True, exist_ok=True)
    csv_path = out_dir / "comparison.csv"
    with csv_path.open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(csv_columns(comparison))
        for row in comparison.rows:
            writer.writerow(_csv_values(row))
    json_path = out_dir / "comparison.json"
    json_path.write_text(json.dumps(comparison.as_json(), indent=2) + "\n")
    return [csv_path, json_path, *plot_overlays(comparison, out_dir)]


def plot_overlays(comparison: Comparison, out_dir: Path) -> list[Path]:
    """comparison_v_dc.png and comparison_currents.png: every controller overlaid."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = {k: r for k, r in comparison.results.items() if r is not None and len(r["t"])}
    title = f"{comparison.scenario} ({comparison.model} model)"
    paths = []

    fig, ax = plt.subplots(figsize=(8, 4), constrained_layout=True)
    for k, (name, r) in enumerate(runs.items()):
        ax.plot(r["t"] * 1e3, r["v_dc"], color=f"C{k}", lw=1.0, label=name)
        if r.regulation_lost_at is not None:
            ax.axvline(r.regulation_lost_at * 1e3, color=f"C{k}", ls=":", lw=0.8)
    for t in comparison.event_times_s:
        ax.axvline(t * 1e3, ls="--", lw=0.6, color="0.6")
    ax.set_xlabel("t (ms)")
    ax.set_ylabel("v_dc (V)")
    ax.set_title(f"{title}: bus voltage (dashed: load events; dotted: regulation lost)")
    ax.legend(fontsize=8)
    path = out_dir / "comparison_v_dc.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    paths.append(path)

    fig, (ax_d, ax_q) = plt.subplots(2, 1, figsize=(8, 6), sharex=True, constrained_layout=True)
    for k, (name, r) in enumerate(runs.items()):
        color = f"C{k}"
        ax_d.plot(r["t"] * 1e3, r["i_d"], color=color, lw=1.0, label=name)
        ax_d.plot(r["t"] * 1e3, r["i_d_ref"], color=color, lw=0.8, ls="--")
        ax_q.plot(r["t"] * 1e3, r["i_q"], color=color, lw=1.0, label=name)
        ax_q.plot(r["t"] * 1e3, r["i_q_ref"], color=color, lw=0.8, ls="--")
    ax_d.set_ylabel("i_d (A)")
    ax_q.set_ylabel("i_q (A)")
    ax_q.set_xlabel("t (ms)")
    ax_d.set_title(f"{title}: dq currents (solid) and references (dashed)")
    ax_d.legend(fontsize=8)
    path = out_dir / "comparison_currents.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    paths.append(path)
    return paths


def _fmt(value, spec: str = ".1f") -> str:
    if value is None:
        return "—"
    if isinstance(value, bool):
        return "yes" if value else "no"
    return format(value, spec)


def comparison_table(comparison: Comparison):
    """A rich Table of the main metrics."""
    from rich.table import Table

    table = Table(title=f"{comparison.scenario} on the {comparison.model} model")
    table.add_column("controller", no_wrap=True)
    for p in comparison.level_power_kW:
        table.add_column(f"|i| ss (A)\n{p:g} kW", justify="right")
    table.add_column("i_rms\n(A)", justify="right")
    table.add_column("Cu loss\n(J)", justify="right")
    table.add_column("v_dc min\n(V)", justify="right")
    table.add_column("v_dc max\n(V)", justify="right")
    for t in comparison.event_times_s:
        table.add_column(f"settle (ms)\n@{t:g} s", justify="right")
    table.add_column("|d|\nmax", justify="right")
    table.add_column("regulation\nlost")
    for r in comparison.rows:
        lost = _fmt(r.regulation_lost)
        if r.regulation_lost and r.regulation_lost_at_s is not None:
            lost = f"at {r.regulation_lost_at_s * 1e3:.1f} ms"
        if r.error:
            lost = f"error: {r.error}"
        table.add_row(
            r.controller,
            *(_fmt(x) for x in r.i_abs_ss_A),
            _fmt(r.i_rms_A),
            _fmt(r.copper_loss_J, ".2f"),
            _fmt(r.v_dc_min_V),
            _fmt(r.v_dc_max_V),
            *(_fmt(x, ".2f") for x in r.settling_time_ms),
            _fmt(r.d_abs_max, ".3f"),
            lost,
        )
    return table
