"""Command-line interface: ``pmsg-nmpc COMMAND ...``.

Powers on the command line are the positive power delivered to the DC bus, in kW;
speeds are mechanical, in rpm. Bad input ends with one line on stderr and exit status 2.
"""

from __future__ import annotations

import json
import logging
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, NoReturn


def _import_numpy_with_one_blas_thread() -> None:
    """Import numpy with one BLAS thread, unless the user sets OPENBLAS_NUM_THREADS.

    BLAS reads the variable once, when loaded. The commands' numpy matrices are a few
    dozen rows, too small for BLAS to share out, and starting its worker threads costs
    ≈ 0.06 s of CPU per command. Only numpy's BLAS: scipy loads its own later, where it
    is needed, with the user's setting, since SLSQP's last digits (the largest
    deliverable power) depend on that one's thread count.
    """
    if "OPENBLAS_NUM_THREADS" in os.environ or "numpy" in sys.modules:
        return
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    try:
        import numpy  # noqa: F401
    finally:
        del os.environ["OPENBLAS_NUM_THREADS"]


_import_numpy_with_one_blas_thread()

import typer  # noqa: E402

from pmsg_nmpc.errors import PmsgNmpcError  # noqa: E402
from pmsg_nmpc.params import (  # noqa: E402
    MachineParams,
    ParameterError,
    bmw_i3,
    is_number,
    load_machine,
)

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    help="Control of interior PM synchronous generators feeding a DC microgrid.",
)


def fail(message: str) -> NoReturn:
    """End the command with a one-line error and exit status 2."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code=2)


def fail_requirements(failed: list[str], why: list[str] | None = None) -> NoReturn:
    """End a run whose requirements did not hold: each on stderr (then ``why``: the
    loads beyond capability), exit status 1."""
    for line in failed:
        typer.echo(f"requirement failed: {line}", err=True)
    for line in why or []:
        typer.echo(line, err=True)
    raise typer.Exit(code=1)


NoReportOption = Annotated[
    bool, typer.Option("--no-report", help="Skip report.html (docs/reports.md).")
]
ReportOnlyOption = Annotated[
    bool,
    typer.Option(
        "--report-only", help="Exit 0 even when a run's requirements fail (report them only)."
    ),
]


def machine_from_option(path: Path | None) -> MachineParams:
    """The machine of ``--machine FILE.toml``, or the BMW i3 of Table I."""
    if path is None:
        return bmw_i3()
    try:
        return load_machine(path)
    except ParameterError as exc:
        fail(str(exc))


MachineOption = Annotated[
    Path | None,
    typer.Option(
        "--machine",
        # "\\[" keeps the brackets: the help is rich markup, where [machine] is a style tag
        help="TOML file with a \\[machine] table (default: BMW i3, Table I).",
    ),
]
JsonOption = Annotated[bool, typer.Option("--json", help="Print one JSON object instead.")]


def require_positive(flag: str, value: float, unit: str) -> None:
    """Fail unless ``value`` is a positive finite number."""
    if not (is_number(value) and value > 0):
        fail(f"{flag} = {value}: must be a positive finite number ({unit})")


def require_speed(speed_rpm: float, machine: MachineParams, flag: str = "--speed-rpm") -> None:
    """Fail unless 0 < speed ≤ the machine's n_max_rpm."""
    if not (is_number(speed_rpm) and 0 < speed_rpm <= machine.n_max_rpm):
        fail(f"{flag} = {speed_rpm}: must be in (0, {machine.n_max_rpm:g}] rpm (n_max_rpm)")


def print_json(obj: object) -> None:
    typer.echo(json.dumps(obj, indent=2))


def _grid(report_only: bool, command: Callable[[], list[str]]) -> None:
    """A grid command (``pmsg_nmpc.grid.run``): its errors, its failed requirements."""
    try:
        failed = command()
    except PmsgNmpcError as exc:
        fail(str(exc))
    if failed and not report_only:
        fail_requirements(failed)


def is_default_out(out: Path, default: str) -> bool:
    """True when ``--out`` names the default folder, relative or absolute (``results``,
    ``./results``, ``$PWD/results``): the run then gets its own folder inside it."""
    return os.path.realpath(out) == os.path.realpath(default)


@app.command()
def optimal(
    speed_rpm: Annotated[float, typer.Option("--speed-rpm", help="Mechanical speed (rpm).")],
    power_kw: Annotated[
        float, typer.Option("--power-kw", help="Positive power delivered to the DC bus (kW).")
    ],
    vdc: Annotated[float, typer.Option("--vdc", help="Bus voltage (V).")] = 540.0,
    include_rs: Annotated[
        bool, typer.Option("--include-rs", help="Deliver the power after copper loss.")
    ] = False,
    machine: MachineOption = None,
    as_json: JsonOption = False,
) -> None:
    """Minimum-current operating point (eq. optstatic), solved globally."""
    from pmsg_nmpc.control.optimal import InfeasibleOperatingPoint, optimal_currents

    m = machine_from_option(machine)
    require_speed(speed_rpm, m)
    require_positive("--power-kw", power_kw, "kW")
    require_positive("--vdc", vdc, "V")
    try:
        o = optimal_currents(m, speed_rpm, power_kw * 1e3, vdc, include_rs)
    except InfeasibleOperatingPoint as exc:
        fail(str(exc))
    result = {
        "speed_rpm": speed_rpm,
        "power_kW": power_kw,
        "v_dc_V": vdc,
        "include_rs": include_rs,
        "i_d_A": o.i_d,
        "i_q_A": o.i_q,
        "i_abs_A": o.i_abs,
        "v_abs_V": o.v_abs,
        "v_limit_V": vdc / 2,
        "binding": o.binding,
    }
    if as_json:
        print_json(result)
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"Static optimum at {speed_rpm:g} rpm, {power_kw:g} kW, {vdc:g} V")
    table.add_column("quantity")
    table.add_column("value", justify="right")
    for name, unit in (("i_d", "A"), ("i_q", "A"), ("i_abs", "A"), ("v_abs", "V")):
        table.add_row(f"{name} ({unit})", f"{result[f'{name}_{unit}']:.2f}")
    table.add_row("v_dc/2 (V)", f"{vdc / 2:.2f}")
    table.add_row("binding limit", o.binding)
    Console().print(table)


MAX_MAP_POINTS = 200  # per axis: 40 000 global optima at most


@app.command("map")
def map_command(
    speed_rpm_range: Annotated[
        tuple[float, float] | None,
        typer.Option(
            "--speed-rpm-range",
            help="Speed range (rpm). Default: 1000/11400 to 1 × the machine's n_max_rpm "
            "(1000 to 11400 for the BMW i3).",
        ),
    ] = None,
    power_kw_range: Annotated[
        tuple[float, float] | None,
        typer.Option(
            "--power-kw-range",
            help="Power range (kW). Default: 0.04 to 1 × the machine's p_max "
            "(5 to 125 for the BMW i3).",
        ),
    ] = None,
    points: Annotated[int, typer.Option("--points", help="Grid points per axis.")] = 25,
    vdc: Annotated[float, typer.Option("--vdc", help="Bus voltage (V).")] = 540.0,
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("results/map"),
    machine: MachineOption = None,
) -> None:
    """Optimum over a speed × power grid: map.csv and map.png (|i|, binding, infeasible)."""
    import numpy as np
    from rich.progress import Progress

    from pmsg_nmpc.analysis.operating_map import operating_map, write_map
    from pmsg_nmpc.io.result_files import check_target

    m = machine_from_option(machine)
    # the defaults are the BMW i3's ranges as fractions of its n_max_rpm and p_max
    s0, s1 = speed_rpm_range or (m.n_max_rpm * 1000.0 / 11400.0, m.n_max_rpm)
    p0, p1 = power_kw_range or (m.p_max * 5.0 / 125e3, m.p_max / 1e3)
    if not (all(map(is_number, (s0, s1, p0, p1))) and 0 < s0 < s1 and 0 < p0 < p1):
        fail("need finite 0 < A < B for --speed-rpm-range and --power-kw-range")
    require_speed(s1, m, "--speed-rpm-range B")
    require_positive("--vdc", vdc, "V")
    if not 2 <= points <= MAX_MAP_POINTS:
        fail(f"--points = {points}: must be in [2, {MAX_MAP_POINTS}]")
    try:
        check_target(out)  # before the grid is computed
    except ParameterError as exc:
        fail(str(exc))
    speeds, powers = np.linspace(s0, s1, points), np.linspace(p0, p1, points)
    with Progress(transient=True) as bar:
        task = bar.add_task("static optimum", total=points * points)
        grid = operating_map(m, speeds, powers, vdc, progress=lambda: bar.advance(task))
    try:  # map.csv and map.png (with its power-limit curve), replacing the folder whole
        write_map(out, m, grid, speeds, powers, vdc)
    except ParameterError as exc:
        fail(str(exc))
    typer.echo(f"wrote {out / 'map.csv'} and {out / 'map.png'}")


@app.command()
def simulate(
    scenario: Annotated[
        str, typer.Argument(help="A shipped scenario (case1, case2) or a scenario TOML file.")
    ],
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("results"),
    model: Annotated[
        str | None, typer.Option("--model", help="Plant model: averaged or switching.")
    ] = None,
    duration: Annotated[
        float | None, typer.Option("--duration", help="Simulated time (s).")
    ] = None,
    no_plots: Annotated[bool, typer.Option("--no-plots", help="Skip the figures.")] = False,
    waveform: Annotated[
        bool,
        typer.Option("--waveform", help="Switching model: also write waveform.csv (PWM)."),
    ] = False,
    waveform_window: Annotated[
        tuple[float, float] | None,
        typer.Option("--waveform-window", help="Window of waveform.csv (s s); implies --waveform."),
    ] = None,
    record_every: Annotated[
        int,
        typer.Option("--record-every", help="Keep every K-th 25 µs sample (long runs)."),
    ] = 1,
    report_only: ReportOnlyOption = False,
    no_report: NoReportOption = False,
) -> None:
    """Closed-loop simulation: timeseries.csv/.mat, metrics.json and the paper's figures.

    Exit status: 0 when every requirement of the scenario holds, 1 when the run completed
    and a requirement failed (each named on stderr), 2 for bad input."""
    from pmsg_nmpc.grid import run as grid_run
    from pmsg_nmpc.io.run_folder import default_waveform_window, run_and_write
    from pmsg_nmpc.sim.scenario import load_scenario

    if grid_run.is_grid_source(scenario):  # a microgrid ([[unit]]): docs/microgrid.md
        default_out, plots = is_default_out(out, "results"), not no_plots
        args = (scenario, out, default_out, duration, plots, record_every, typer.echo, model)
        return _grid(report_only, lambda: grid_run.simulate_command(*args))
    try:
        sc = load_scenario(scenario).with_options(model=model, duration=duration)
    except ParameterError as exc:
        fail(str(exc))
    window = None
    if waveform or waveform_window is not None:
        if sc.model != "switching":
            fail("--waveform needs the switching model (--model switching)")
        window = waveform_window or default_waveform_window(sc)
        if not (all(map(is_number, window)) and 0 <= window[0] < window[1] <= sc.duration):
            fail(
                f"--waveform-window {window[0]} {window[1]}: need 0 <= A < B <= the run's "
                f"duration, {sc.duration:g} s"
            )
    if record_every < 1:
        fail(f"--record-every {record_every}: must be a whole number ≥ 1")
    out_dir = out / sc.name if is_default_out(out, "results") else out
    metrics = run_and_write(
        sc,
        out_dir,
        plots=not no_plots,
        waveform_window=window,
        record_every=record_every,
        report=not no_report,
    )
    checks = metrics["verdict"]["checks"]
    failed = [f"{c['name']}: {c['detail']}" for c in checks if not c["passed"]]
    if failed and not report_only:
        fail_requirements(failed, metrics["verdict"]["beyond_capability"])


@app.command()
def compare(
    scenario: Annotated[
        str, typer.Argument(help="A shipped scenario (case1, case2) or a scenario TOML file.")
    ],
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("results/compare"),
    model: Annotated[
        str | None,
        typer.Option("--model", help="Plant model: averaged or switching (default: scenario's)."),
    ] = None,
    controllers: Annotated[
        str, typer.Option("--controllers", help="Comma-separated outer controllers to compare.")
    ] = "nmpc,nmpc-tuned,pi-id0,pi-mtpa",
    report_only: ReportOnlyOption = False,
    no_report: NoReportOption = False,
) -> None:
    """Run outer controllers side by side: comparison.csv/.json, overlay figures, a table.

    Exit status 1 when any controller's run fails a requirement (unless --report-only)."""
    from rich.console import Console

    from pmsg_nmpc.analysis.compare import (
        TABLE_WIDTH,
        parse_controllers,
        print_comparison,
        run_comparison,
        write_outputs,
    )
    from pmsg_nmpc.grid import run as grid_run
    from pmsg_nmpc.io.result_files import check_target
    from pmsg_nmpc.sim.build import check_initial_operating_point
    from pmsg_nmpc.sim.scenario import load_scenario

    if grid_run.is_grid_source(scenario):  # the sharing laws side by side: docs/microgrid.md
        given = None if controllers == "nmpc,nmpc-tuned,pi-id0,pi-mtpa" else controllers
        default_out = is_default_out(out, "results/compare")
        args = (scenario, out, default_out, given, True, typer.echo, model)
        return _grid(report_only, lambda: grid_run.compare_command(*args))

    try:
        names = parse_controllers(controllers)
        sc = load_scenario(scenario).with_options(model=model)
    except ParameterError as exc:
        fail(str(exc))
    out_dir = out / f"{sc.name}_{sc.model}" if is_default_out(out, "results/compare") else out
    try:  # before the runs: a folder that cannot be written, a first load beyond reach
        check_target(out_dir)
        check_initial_operating_point(sc)
    except PmsgNmpcError as exc:
        fail(str(exc))
    status = Console(stderr=True)
    comparison = run_comparison(
        sc, names, on_start=lambda name: status.print(f"running {name} on the {sc.model} model")
    )
    paths = write_outputs(comparison, out_dir, scenario=sc, report=not no_report)
    terminal = Console()  # piped: TABLE_WIDTH; in a narrower terminal the cells wrap
    width = min(terminal.width, TABLE_WIDTH) if terminal.is_terminal else TABLE_WIDTH
    print_comparison(comparison, Console(width=width))
    status.print("wrote " + ", ".join(str(p) for p in paths))
    failed = [f"{r.controller}: {line}" for r in comparison.rows for line in r.failed]
    if failed and not report_only:
        fail_requirements(failed)


@app.command()
def faults() -> None:
    """List the shipped fault library: run one with `pmsg-nmpc simulate faults/NAME`."""
    from rich.console import Console
    from rich.table import Table

    from pmsg_nmpc.sim.scenario import load_scenario, shipped_faults

    table = Table(title="fault library (pmsg-nmpc simulate faults/NAME)")
    table.add_column("name", no_wrap=True)
    table.add_column("model")
    table.add_column("what happens")
    for name in shipped_faults():
        sc = load_scenario(name)
        table.add_row(name, sc.model, sc.description)
    Console(width=140).print(table)


@app.command("tune-current")
def tune_current(
    speed_rpm: Annotated[
        float | None,
        typer.Option(
            "--speed-rpm",
            help="Mechanical speed of the step test (rpm). Default: 7000/11400 of the "
            "machine's n_max_rpm (7000 for the BMW i3).",
        ),
    ] = None,
    integral: Annotated[
        bool, typer.Option("--integral", help="Add the integral (disturbance) action.")
    ] = False,
    machine: MachineOption = None,
    as_json: JsonOption = False,
) -> None:
    """Design the 25 µs current loop (SDP gains) and step-test it on the averaged plant at 540 V."""
    from pmsg_nmpc.control.current_loop import CurrentLoopParams
    from pmsg_nmpc.sim.step_response import tuning_report

    m = machine_from_option(machine)
    if speed_rpm is None:  # the BMW i3's 7000 rpm as a fraction of its n_max_rpm
        speed_rpm = m.n_max_rpm * 7000.0 / 11400.0
    if not 0 <= speed_rpm <= m.n_max_rpm:
        fail(f"--speed-rpm = {speed_rpm}: must be in [0, {m.n_max_rpm:g}] rpm")
    report = tuning_report(m, speed_rpm, CurrentLoopParams(integral_action=integral))
    if as_json:
        print_json(report)
        return
    from rich.console import Console
    from rich.table import Table

    def poles(pairs: list[list[float]]) -> str:
        return ", ".join(f"{re:.3f}{im:+.3f}j" for re, im in pairs)

    table = Table(title=f"Current loop, T_s = 25 µs, delay 1, step test at {speed_rpm:g} rpm")
    table.add_column("quantity")
    table.add_column("d axis", justify="right")
    table.add_column("q axis", justify="right")
    k_d, k_q = report["K_d"], report["K_q"]
    table.add_row(
        "K (V/A, V/V)", ", ".join(f"{k:.4g}" for k in k_d), ", ".join(f"{k:.4g}" for k in k_q)
    )
    table.add_row("T (V/A)", f"{report['T_d']:.4g}", f"{report['T_q']:.4g}")
    table.add_row("closed-loop poles", poles(report["poles_d"]), poles(report["poles_q"]))
    table.add_row(
        "observer gain", f"{report['observer_gain_d']:.3f}", f"{report['observer_gain_q']:.3f}"
    )
    table.add_row(
        "settling, 2 % (samples)",
        str(report["settling_samples_d"]),
        str(report["settling_samples_q"]),
    )
    table.add_row(
        "overshoot (%)", f"{report['overshoot_pct_d']:.2f}", f"{report['overshoot_pct_q']:.2f}"
    )
    table.add_row(
        "cross-coupling (%)",
        f"{report['cross_coupling_pct_d']:.2f}",
        f"{report['cross_coupling_pct_q']:.2f}",
    )
    console = Console()
    console.print(table)
    a, b = report["step_point_a_A"], report["step_point_b_A"]
    console.print(
        f"spectral radius {report['spectral_radius']:.4f}; steps between "
        f"({a[0]:.1f}, {a[1]:.1f}) A and ({b[0]:.1f}, {b[1]:.1f}) A, "
        f"peak |d| {report['peak_duty']:.3f}"
    )


bench_app = typer.Typer(no_args_is_help=True, help="Benchmarks of the controllers' solvers.")
app.add_typer(bench_app, name="bench")


@bench_app.command("nmpc")
def bench_nmpc(
    steps: Annotated[
        int, typer.Option("--steps", help="Outer steps of the closed loop (0.5 ms each).")
    ] = 40,
    as_json: Annotated[
        bool,
        typer.Option("--json", help="Print a JSON list (backend, median_us, p99_us, ...)."),
    ] = False,
) -> None:
    """Time the NMPC backends (and do-mpc + IPOPT if installed) on the two cases' loops.

    Reduced model as plant; 7000 rpm, 43.5 → 62.25 kW and 8000 rpm, 34 → 81 kW (DC power
    to the bus), the step halfway; every backend solves the same measurements. Reports
    median, p99 and max solve time (µs), iterations, the largest |Δu| from IPOPT (A),
    the solves past the deadline (0.5 T_s), early returns and the Python around the solver.
    """
    if steps < 2:
        fail(f"--steps = {steps}: must be at least 2")
    from pmsg_nmpc.analysis.solver_benchmark import benchmark_nmpc, median_ratio

    results = benchmark_nmpc(steps=steps)
    if as_json:
        print_json([r.__dict__ for r in results])
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(
        title=f"NMPC solvers, closed loops of {steps} steps "
        "(7000 rpm, 43.5 → 62.25 kW; 8000 rpm, 34 → 81 kW)"
    )
    cols: tuple[str, ...] = ("backend", "median µs", "p99 µs", "max µs", "iterations")
    cols += ("max |Δu| (A)", "deadline misses", "early returns", "Python µs")
    for col in cols:
        table.add_column(col, justify="left" if col == "backend" else "right")
    for r in results:
        table.add_row(
            r.backend,
            f"{r.median_us:.1f}",
            f"{r.p99_us:.1f}",
            f"{r.max_us:.1f}",
            f"{r.iterations_median:g} (max {r.iterations_max})",
            f"{r.max_du_A:.2e}",
            str(r.deadline_misses),
            str(r.early_returns),
            f"{r.python_us_median:.1f}",
        )
    console = Console()
    console.print(table)
    ratio = median_ratio(results, "do-mpc", "codegen")
    if ratio == ratio:  # not NaN: both were run
        console.print(f"do-mpc / codegen median ratio: {ratio:.1f}")


class _StderrLines(logging.Handler):
    """One line per message on the current stderr: "note: ..." or "warning: ..."."""

    def emit(self, record: logging.LogRecord) -> None:
        kind = "warning" if record.levelno >= logging.WARNING else "note"
        print(f"{kind}: {record.getMessage()}", file=sys.stderr)


def show_library_messages() -> None:
    """Print the package's notes (e.g. a solver build) and warnings on stderr."""
    logger = logging.getLogger("pmsg_nmpc")
    if not any(isinstance(h, _StderrLines) for h in logger.handlers):
        logger.addHandler(_StderrLines())
    logger.setLevel(logging.INFO)


@app.command()
def sweep(
    spec_file: Annotated[Path, typer.Argument(help="A sweep file (TOML, docs/envelope.md).")],
    out: Annotated[Path, typer.Option("--out", help="Results folder (resumed if it exists).")],
    scheduler: Annotated[
        str | None,
        typer.Option("--scheduler", help="Address of a running Dask scheduler (tcp://host:port)."),
    ] = None,
    workers: Annotated[
        int | None,
        typer.Option("--workers", help="Local cluster: worker processes (default: one per core)."),
    ] = None,
    model: Annotated[
        str | None, typer.Option("--model", help="Plant model of every run: averaged or switching.")
    ] = None,
    report_only: ReportOnlyOption = False,
) -> None:
    """Run a sweep or Monte Carlo on Dask: one Parquet row per run under OUT/runs/, resumable.

    Exit status 1 when any run fails its requirements (unless --report-only) or was lost.
    A base with [[unit]] tables sweeps a grid (docs/microgrid.md)."""
    import pmsg_nmpc.grid.sweep  # noqa: F401  (registers the grid bases)
    from pmsg_nmpc.sweep.command import sweep_main

    try:
        failed = sweep_main(spec_file, out, scheduler, workers, model)
    except PmsgNmpcError as exc:
        fail(str(exc))
    if failed and not report_only:
        fail_requirements(failed)


@app.command("sweep-report")
def sweep_report(
    out: Annotated[Path, typer.Argument(help="A sweep's results folder.")],
    no_report: NoReportOption = False,
) -> None:
    """Summary table and figures of a sweep's results folder, without rerunning."""
    from pmsg_nmpc.sweep.command import report_main

    try:
        report_main(out, report=not no_report)
    except PmsgNmpcError as exc:
        fail(str(exc))


@app.command()
def report(
    folder: Annotated[Path, typer.Argument(help="A simulate, compare, stability or sweep folder.")],
) -> None:
    """Write FOLDER/report.html, one page to open offline in a browser (docs/reports.md)."""
    from pmsg_nmpc.io.report import PAGE_BUILDERS, write_report
    from pmsg_nmpc.sweep.report import sweep_page

    try:  # a new kind of folder: its page builder here
        path = write_report(folder, PAGE_BUILDERS | {"sweep": sweep_page})
    except PmsgNmpcError as exc:
        fail(str(exc))
    typer.echo(f"wrote {path}")


@app.command("export-c")
def export_c_command(
    scenario: Annotated[
        str, typer.Argument(help="A shipped scenario (case1, case2) or a scenario TOML file.")
    ],
    out: Annotated[Path, typer.Option("--out", help="Output folder of the C sources.")],
) -> None:
    """The scenario's whole controller as a standalone C99 library (docs/deployment.md)."""
    from pmsg_nmpc.export import export_c
    from pmsg_nmpc.sim.scenario import load_scenario

    try:
        library = export_c(load_scenario(scenario), out)
    except PmsgNmpcError as exc:
        fail(str(exc))
    typer.echo("wrote " + ", ".join(str(p) for p in library.files))


@app.command("export-fmu")
def export_fmu_command(
    scenario: Annotated[
        str, typer.Argument(help="A shipped scenario (case1, case2) or a scenario TOML file.")
    ],
    out: Annotated[Path, typer.Option("--out", help="The FMU file to write (.fmu).")],
) -> None:
    """The scenario's controller as an FMI 2.0 co-simulation FMU (docs/deployment.md)."""
    from pmsg_nmpc.export.fmu import export_fmu
    from pmsg_nmpc.sim.scenario import load_scenario

    try:
        path = export_fmu(load_scenario(scenario), out)
    except PmsgNmpcError as exc:
        fail(str(exc))
    typer.echo(f"wrote {path}")


@app.command()
def pil(
    scenario: Annotated[str, typer.Argument(help="A shipped scenario or a scenario TOML file.")],
    target: Annotated[str, typer.Option("--target", help="cortex-m7 or cortex-m4f.")] = "cortex-m7",
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("results/pil"),
    no_plots: Annotated[bool, typer.Option("--no-plots", help="Skip the figures.")] = False,
) -> None:
    """Processor-in-the-loop: the exported controller on an emulated Cortex-M (QEMU), in
    closed loop with the plant; the files of simulate plus the instruction counts."""
    from pmsg_nmpc.export.pil import pil_command

    try:
        pil_command(scenario, target, out, plots=not no_plots)
    except PmsgNmpcError as exc:
        fail(str(exc))


@app.command()
def stability(
    scenario: Annotated[str, typer.Argument(help="A shipped scenario or a scenario TOML file.")],
    out: Annotated[Path, typer.Option("--out", help="Output folder.")] = Path("results/stability"),
    frequencies: Annotated[
        tuple[float, float, int],
        typer.Option("--frequencies", help="From A to B Hz, about N points (A B N)."),
    ] = (1.0, 2000.0, 40),
    sweep: Annotated[bool, typer.Option("--sweep", help="Also measure by AC sweep.")] = False,
    controllers: Annotated[
        str | None, typer.Option("--controllers", help="Comma-separated (default: scenario's).")
    ] = None,
    no_plots: Annotated[bool, typer.Option("--no-plots", help="Skip the figures.")] = False,
    with_map: Annotated[bool, typer.Option("--map", help="Also map speed × power.")] = False,
    model: Annotated[
        str,
        typer.Option(
            "--model", help="averaged, or switching (the switching loop, at its own point)."
        ),
    ] = "averaged",
    no_report: NoReportOption = False,
) -> None:
    """Eigenvalues, Z_out and loop gain (model; --sweep: and AC sweep), Middlebrook with the
    load's impedance, margins and the stability boundary, per load level."""
    from pmsg_nmpc.analysis.stability import run_command

    out_dir = out / Path(scenario).stem if is_default_out(out, "results/stability") else out
    names = [c.strip() for c in controllers.split(",")] if controllers else None
    try:
        run_command(scenario, out_dir, frequencies, sweep, names, not no_plots, with_map, model)
        if not no_report:  # report.html, listed in the folder's manifest
            from pmsg_nmpc.io.report import write_report

            print(f"wrote {write_report(out_dir)}")
    except PmsgNmpcError as exc:
        fail(str(exc))


def main() -> None:
    """Console-script entry point."""
    show_library_messages()
    try:
        app()
    except PmsgNmpcError as exc:  # bad input found deep inside a command
        typer.echo(f"error: {exc}", err=True)
        sys.exit(2)


if __name__ == "__main__":
    main()
