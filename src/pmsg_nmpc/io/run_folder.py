"""Run a scenario with a progress bar and write its result files and metrics table."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from pmsg_nmpc.io.result_files import (
    check_target,
    json_writer,
    timeseries_writers,
    write_atomically,
    write_csv,
)
from pmsg_nmpc.sim.build import run_scenario
from pmsg_nmpc.sim.metrics import compute_metrics, phase_quantities
from pmsg_nmpc.sim.requirements import Check, beyond_capability, evaluate, verdict
from pmsg_nmpc.sim.result import SimResult, timeseries_columns
from pmsg_nmpc.sim.scenario import Scenario

if TYPE_CHECKING:
    from pmsg_nmpc.plant.switching import SwitchingRecord


def run_with_progress(
    scenario: Scenario,
    console: Console,
    waveform_window: tuple[float, float] | None = None,
    record_every: int = 1,
) -> SimResult:
    """Run the scenario; a progress bar appears once the run has taken over a second.
    The switching model also records ``waveform_window`` (s, s); the data keep every
    ``record_every``-th inner sample."""
    with Progress(
        TextColumn(f"[bold]{scenario.name}[/] ({scenario.model})"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f} %"),
        TimeRemainingColumn(),
        console=console,
        transient=True,
        auto_refresh=False,
    ) as bar:
        task = bar.add_task("run", total=1.0, visible=False)
        start = time.perf_counter()

        def progress(fraction: float) -> None:
            if time.perf_counter() - start > 1.0:
                bar.update(task, completed=fraction, visible=True)
                bar.refresh()

        return run_scenario(
            scenario, progress=progress, waveform_window=waveform_window, record_every=record_every
        )


def figure_writers(result: SimResult, scenario: Scenario) -> dict:
    """Writers of the paper's figures (Fig. 4a/5a and 4b/5b) and of the drive's power,
    torque and speed with the current limit and the trips."""
    from pmsg_nmpc.io.figures import plot_dq_and_bus, plot_phase, plot_power_torque_speed

    label = f"{scenario.name}: {scenario.description}"
    i_abc, d_abc = phase_quantities(result)
    machine = scenario.plant_machine
    return {
        "dq_currents_vdc.png": lambda p: plot_dq_and_bus(
            result, scenario.bus, p, label, scenario.requirements
        ),
        "phase_currents_duties.png": lambda p: plot_phase(result["t"], i_abc, d_abc, p, label),
        "power_torque_speed.png": lambda p: plot_power_torque_speed(result, machine, p, label),
    }


def _trips_text(trips: list[dict]) -> str:
    if not trips:
        return "none"
    units = {"overcurrent": " A", "overvoltage": " V", "undervoltage": " V"}
    # a "measurement" trip's value is the sample that was not a number (None in JSON)
    return "; ".join(
        f"{tr['cause']} at {1e3 * tr['t_s']:.2f} ms "
        f"({'not finite' if tr['value'] is None else format(tr['value'], '.0f')}"
        f"{units.get(tr['cause'], '')})"
        + ("" if tr["restarted_s"] is None else f", restarted at {1e3 * tr['restarted_s']:.2f} ms")
        for tr in trips
    )


def _settling_text(settling_ms: float | None) -> str:
    return "not settled" if settling_ms is None else f"{settling_ms:.2f}"


def print_metrics(metrics: dict, console: Console) -> None:
    if metrics["simulated_s"] == 0.0:
        console.print(f"regulation lost: {metrics['regulation']['reason']}")
        return
    table = Table(title="metrics")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    rows = [
        ("v_dc min / max (V)", f"{metrics['v_dc_min_V']:.2f} / {metrics['v_dc_max_V']:.2f}"),
        *[
            (
                f"event at {e['t_s'] * 1e3:g} ms: extreme (V), settling ±1 % (ms)",
                f"{e['v_dc_extreme_V']:.2f}, {_settling_text(e['settling_time_ms'])}",
            )
            for e in metrics["events"]
        ],
        ("final i_d, i_q (A)", f"{metrics['i_d_final_A']:.2f}, {metrics['i_q_final_A']:.2f}"),
        ("max |d_dq|, max |i_dq| (A)", f"{metrics['d_abs_max']:.4f}, {metrics['i_abs_max_A']:.1f}"),
        *(
            [
                (
                    "PWM ripple p-p d / q, last 5 ms (A)",
                    "{d:.2f} / {q:.2f}".format(**metrics["i_ripple_pp_A"]),
                ),
                ("phase-current THD, last 5 ms (%)", f"{metrics['i_thd_pct']:.2f}"),
            ]
            if metrics.get("i_ripple_pp_A")
            else []
        ),
        ("phase current rms (A)", f"{metrics['i_rms_A']:.2f}"),
        ("copper loss (J)", f"{metrics['copper_loss_J']:.3f}"),
        (
            "outer solve median / p99 / max (µs)",
            " / ".join(
                "—" if x is None else f"{x:.0f}" for x in metrics["outer_solve_us"].values()
            ),
        ),
        ("outer fallbacks", str(metrics["outer_fallbacks"])),
        ("outer steps over their period", str(metrics["outer_deadline_misses"])),
        (
            "regulation lost",
            "no"
            if not metrics["regulation_lost"]
            else f"at {1e3 * metrics['regulation_lost_at_s']:.2f} ms"
            + (f" (run ended: {metrics['end_reason']})" if metrics["end_reason"] else ""),
        ),
        ("protection trips", _trips_text(metrics["trips"])),
        ("wall time (s)", f"{metrics['wall_time_s']:.2f}"),
    ]
    for name, value in rows:
        table.add_row(name, value)
    console.print(table)
    if metrics["outer_deadline_misses"]:
        console.print(
            f"warning: {metrics['outer_deadline_misses']} outer steps took longer than their "
            f"period (max {metrics['outer_solve_us']['max']:.0f} µs): not real-time as tuned"
        )


def default_waveform_window(scenario: Scenario) -> tuple[float, float]:
    """2 ms around the first load event, or the last 2 ms of a run without events."""
    events = [t for t in scenario.load.event_times if t < scenario.duration]
    if events:
        return max(events[0] - 1e-3, 0.0), min(events[0] + 1e-3, scenario.duration)
    return max(scenario.duration - 2e-3, 0.0), scenario.duration


def waveform_writers(
    record: SwitchingRecord, result: SimResult, window: tuple[float, float], plots: bool
) -> dict[str, Callable[[Path], None]]:
    """waveform.csv (every switching interval inside the window) and its PWM figure."""
    wf = record.waveform
    keep = (wf.t >= window[0]) & (wf.t <= window[1])
    cols = {name: values[keep] for name, values in wf.columns().items()}

    def csv(path: Path) -> None:
        write_csv(path, cols)

    writers: dict[str, Callable[[Path], None]] = {"waveform.csv": csv}
    if plots:
        from pmsg_nmpc.io.figures import plot_pwm_phase_currents

        writers["phase_currents_pwm.png"] = lambda p: plot_pwm_phase_currents(
            result, cols, p, f"PWM phase currents, {1e3 * window[0]:g}–{1e3 * window[1]:g} ms"
        )
    return writers


def result_metrics(result: SimResult, scenario: Scenario, wall_time_s: float | None = None) -> dict:
    """The metrics.json of a run of ``scenario``: ``compute_metrics`` on what the plant
    is, and the scenario's name, model and controller; ``wall_time_s`` is the run's
    (default: the simulation's own, ``result.wall_time_s``)."""
    metrics = compute_metrics(result, scenario.plant_machine, scenario.plant_bus)
    metrics["wall_time_s"] = float(result.wall_time_s if wall_time_s is None else wall_time_s)
    metrics["scenario"] = scenario.name
    metrics["model"] = scenario.model
    metrics["controller"] = scenario.controller
    return metrics


def write_result_folder(
    result: SimResult,
    scenario: Scenario,
    path: str | Path,
    *,
    plots: bool = True,
    waveform_window: tuple[float, float] | None = None,
    metrics: dict | None = None,
    report: bool = True,
) -> list[Path]:
    """Write the result folder of a run of ``scenario`` at ``path``, the files of
    ``pmsg-nmpc simulate``, whole or not at all; their paths, manifest.json last.

    timeseries.csv and .mat, metrics.json (``metrics``, default ``result_metrics``),
    the figures unless ``plots`` is false, report.html unless ``report`` is false,
    and, with ``waveform_window`` (s, s) on a switching run that recorded it,
    waveform.csv (and its figure). ``path`` is replaced
    whole, or refused with a ParameterError when it is not a result folder
    (:func:`pmsg_nmpc.io.result_files.write_atomically`); a writer's error leaves it as
    it was.
    """
    if metrics is None:
        metrics = result_metrics(result, scenario)
    run = {
        "scenario": scenario,
        "plots": plots,
        "waveform_window_s": None if waveform_window is None else list(waveform_window),
        "record_every": result.record_every,
    }
    # the derived columns (phase quantities, P_e, torque) once, for the files and the report
    columns = timeseries_columns(result, scenario.plant_machine)
    writers = timeseries_writers(result, scenario.plant_machine, run, columns)
    if plots:
        writers |= figure_writers(result, scenario)
    if waveform_window is not None and result.switching is not None:
        writers |= waveform_writers(result.switching, result, waveform_window, plots)
    writers["metrics.json"] = json_writer(metrics)
    if report:  # report.html: docs/reports.md
        from pmsg_nmpc.io.report import REPORT, simulate_report_writer

        writers[REPORT] = simulate_report_writer(result, scenario, metrics, run, columns)
    return write_atomically(Path(path), writers, kind="simulate", run=run)


def run_and_write(
    scenario: Scenario,
    out_dir: Path,
    plots: bool = True,
    waveform_window: tuple[float, float] | None = None,
    record_every: int = 1,
    report: bool = True,
) -> dict:
    """Run, write timeseries.csv/.mat, metrics.json (and figures) atomically, print table.

    With ``waveform_window`` (s, s) and the switching model also waveform.csv and the
    PWM phase-current figure of that window; ``record_every`` K keeps every K-th inner
    sample in the time series (and the metrics computed from them). ``out_dir`` is
    replaced whole (see :func:`pmsg_nmpc.io.result_files.write_atomically`); it is checked
    before the run, so a bad folder is a ParameterError before any simulation time is
    spent.
    """
    check_target(out_dir)
    console = Console(stderr=False)
    wall0 = time.perf_counter()
    result = run_with_progress(scenario, console, waveform_window, record_every)
    # the wall time of the whole run: design, build, simulation
    metrics = result_metrics(result, scenario, wall_time_s=time.perf_counter() - wall0)
    checks = evaluate(
        result, metrics, scenario.requirements, scenario.plant_machine, scenario.plant_bus
    )
    metrics["verdict"] = verdict(checks, beyond_capability(scenario))
    files = write_result_folder(
        result,
        scenario,
        out_dir,
        plots=plots,
        waveform_window=waveform_window,
        metrics=metrics,
        report=report,
    )
    print_metrics(metrics, console)
    print_verdict(checks, console, metrics["verdict"]["beyond_capability"])
    console.print(f"wrote {', '.join(str(f) for f in files)}")
    return metrics


def print_verdict(checks: list[Check], console: Console, beyond: list[str] | None = None) -> None:
    """The requirements, each with pass or fail, its worst margin and when, and the load
    levels beyond the machine's capability."""
    table = Table(title="requirements")
    for column in ("requirement", "result", "worst margin", "at (ms)", "what"):
        table.add_column(column, overflow="fold")
    for c in checks:
        margin = "" if c.margin is None else f"{c.margin:.3g} {c.unit}".strip()
        at = "" if c.at_s is None else f"{1e3 * c.at_s:.2f}"
        table.add_row(c.name, "pass" if c.passed else "FAIL", margin, at, c.detail)
    console.print(table)
    for line in beyond or []:
        console.print(line)
    passed = all(c.passed for c in checks)
    console.print(f"verdict: {'every requirement met' if passed else 'requirements failed'}")
