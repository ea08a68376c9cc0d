"""Running a sweep on Dask: one task per distinct run, rows written as results arrive.

The driver (:func:`run_sweep`) expands the sweep file, skips the keys already in the
results folder, submits one ``distributed`` task per remaining run (task key
``pmsg-nmpc-run-<key>``, ``retries=RETRIES``) and writes each result as it completes
(:class:`~pmsg_nmpc.sweep.store.RunStore`: chunks of ``CHUNK_ROWS`` rows or
``CHUNK_SECONDS``). A worker that dies costs its runs in flight only: the scheduler gives
them to another worker (at most ``ALLOWED_FAILURES`` deaths per run on a local cluster;
a run that exhausts them is reported as lost and has no row, so the next invocation runs
it). A key is written once; rerunning the same command resumes.

Each task (:func:`run_point`) runs in the worker process: ``run_scenario`` and
``compute_metrics`` (the plant's machine and bus, as ``metrics.json``). The per-problem
work that runs share (current-loop design, capability search) is memoised per process in
``pmsg_nmpc.sim.build``.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from distributed.diagnostics.plugin import WorkerPlugin

from pmsg_nmpc.errors import InfeasibleOperatingPoint
from pmsg_nmpc.params import ParameterError
from pmsg_nmpc.sim.scenario import Scenario
from pmsg_nmpc.sweep.spec import Point, SweepSpec, describe, distinct, expand
from pmsg_nmpc.sweep.store import (
    SWEEP_FORMAT,
    SWEEP_JSON,
    RunStore,
    check_row,
    check_sweep_folder,
    flat_row,
    metric_columns,
    read_rows,
    runs_table,
    status_of,
    write_json_atomically,
    write_points,
)

RETRIES = 2
ALLOWED_FAILURES = 2
CHUNK_ROWS = 16
CHUNK_SECONDS = 10.0
CONNECT_TIMEOUT_S = 20


def _worker_address() -> str:
    try:
        from distributed import get_worker

        return str(get_worker().address)
    except (ImportError, ValueError):
        return "local"


class _Captured(logging.Handler):
    """The package's warnings logged by one thread during its run, kept for its row; a
    filter on the package logger's other handlers and the root logger's, so that they do
    not print them too."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.thread = threading.get_ident()
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        if record.thread == self.thread:
            self.lines.append(record.getMessage())

    def others_filter(self, record: logging.LogRecord) -> bool:
        return record.thread != self.thread or record.levelno < logging.WARNING


@contextmanager
def _captured_warnings() -> Iterator[list[str]]:
    """Keep the package's warnings of this thread's run: not printed where it runs (its
    row carries them, and the driver prints them with the point they are about)."""
    logger = logging.getLogger("pmsg_nmpc")
    handler = _Captured()
    others = [*logger.handlers, *logging.getLogger().handlers]
    for other in others:
        other.addFilter(handler.others_filter)
    logger.addHandler(handler)
    try:
        yield handler.lines
    finally:
        logger.removeHandler(handler)
        for other in others:
            other.removeFilter(handler.others_filter)


def run_point(scenario: Scenario, key: str, keep_timeseries: bool = False) -> dict[str, Any]:
    """One run (in a worker): its row (:data:`~pmsg_nmpc.sweep.store.RUN_SCHEMA`).

    With ``keep_timeseries`` the row carries ``_timeseries`` (the ``timeseries.csv``
    table as an array); the driver writes it and drops it from the row.
    """
    import json

    from pmsg_nmpc import __version__
    from pmsg_nmpc.io.result_files import json_safe, plain_json, timeseries_table
    from pmsg_nmpc.sim.build import run_scenario
    from pmsg_nmpc.sim.metrics import compute_metrics
    from pmsg_nmpc.sim.requirements import evaluate, verdict

    start = time.perf_counter()
    row: dict[str, Any] = {
        "key": key,
        "status": "ok",
        "message": "",
        "worker": _worker_address(),
        "version": __version__,
        "scenario_json": json.dumps(plain_json(scenario), sort_keys=True),
    }
    machine, bus = scenario.plant_machine, scenario.plant_bus
    series = None
    with _captured_warnings() as warnings:
        try:
            result = run_scenario(scenario)
            metrics = compute_metrics(result, machine, bus)
            checks = evaluate(result, metrics, scenario.requirements, machine, bus)
            columns = metric_columns(metrics, bus.v_ref)
            check_row(columns)  # a metric without its column is an error row, not a crash
        except InfeasibleOperatingPoint as exc:
            row |= {"status": "infeasible", "message": str(exc), "sim_wall_time_s": None}
        except Exception as exc:  # a run that fails is a row that says why
            row |= {"status": "error", "message": f"{type(exc).__name__}: {exc}"}
            row["sim_wall_time_s"] = None
        else:
            row["status"] = status_of(metrics)
            row["sim_wall_time_s"] = result.wall_time_s
            row |= columns
            judged = verdict(checks)
            row["verdict.passed"] = judged["passed"]
            row["verdict.failed"] = [c["name"] for c in judged["checks"] if not c["passed"]]
            row["verdict_json"] = json.dumps(json_safe(judged["checks"]))
            if keep_timeseries:
                series = timeseries_table(result, machine)
    row["warnings"] = warnings
    row["holds_bus"] = row["status"] == "ok"
    row["wall_time_s"] = time.perf_counter() - start
    if series is not None:
        row["_timeseries"] = series
    return row


def point_params(point: Point) -> dict[str, Any]:
    """A point as a row of points.parquet: its number, key, parameters, helper values."""
    return (
        {"point": point.index, "key": point.key}
        | {f"param.{k}": v for k, v in point.params.items()}
        | point.extra
    )


def point_row(point: Point, row: dict[str, Any]) -> dict[str, Any]:
    """The worker's row as :func:`~pmsg_nmpc.sweep.store.read_rows` gives it: stored
    through the runs schema, with the point's number and parameters."""
    kept = {k: v for k, v in row.items() if k not in ("_timeseries", "_timeseries_columns")}
    stored = runs_table([kept]).to_pylist()[0]
    return flat_row(stored, point_params(point))


def _warm_up() -> None:
    """Import the simulation's modules in a worker (before the clock of the first run)."""
    import pmsg_nmpc.control.baselines  # noqa: F401
    import pmsg_nmpc.control.nmpc.controller  # noqa: F401
    import pmsg_nmpc.sim.build  # noqa: F401
    import pmsg_nmpc.sim.metrics  # noqa: F401


@contextmanager
def _workers_ignore_sigint() -> Iterator[None]:
    """SIGINT ignored while the local workers are started, so they inherit that: Ctrl-C
    (SIGINT to the terminal's whole process group) interrupts the driver alone, which
    stores its rows and closes the cluster, instead of each worker printing a traceback."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


class IgnoreSigint(WorkerPlugin):
    """On every worker of a local cluster, also one the nanny restarts after a death (it
    does not inherit the ignored SIGINT of the first start): SIGINT ignored."""

    name = "pmsg-nmpc-ignore-sigint"

    def setup(self, worker: Any) -> None:
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.SIG_IGN)


@contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None) -> Iterator[Any]:
    """A ``distributed.Client``: connected to ``scheduler``, or to a new ``LocalCluster``
    on 127.0.0.1 with ``workers`` worker processes (default: one per core) of one thread.
    """
    import dask
    from distributed import Client, LocalCluster

    if workers is not None and workers < 1:
        raise ParameterError(f"--workers = {workers}: must be at least 1")
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=CONNECT_TIMEOUT_S)
        except (OSError, TimeoutError, ValueError) as exc:
            raise ParameterError(f"--scheduler {scheduler}: cannot connect ({exc})") from None
        try:
            yield client
        finally:
            client.close()
        return
    n = workers or os.cpu_count() or 1
    with (
        dask.config.set({"distributed.scheduler.allowed-failures": ALLOWED_FAILURES}),
        _workers_ignore_sigint(),
    ):
        cluster = LocalCluster(
            n_workers=n,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address=None,
            silence_logs=logging.ERROR,
        )
    try:
        client = Client(cluster)
        try:
            client.register_plugin(IgnoreSigint())
            yield client
        finally:
            client.close()
    finally:
        cluster.close()


@dataclass
class SweepOutcome:
    """What a sweep invocation did."""

    points: int
    runs: int
    skipped: int
    computed: list[str] = field(default_factory=list)
    lost: dict[str, str] = field(default_factory=dict)
    timeseries: list[str] = field(default_factory=list)
    elapsed_s: float = 0.0
    workers: int = 0


def plan(spec: SweepSpec, model: str | None = None) -> tuple[list[Point], list[Point]]:
    """(all points, distinct runs) of the sweep; ParameterError before any run."""
    points = expand(spec, model)
    return points, distinct(points)


def write_sweep_json(out: Path, spec: SweepSpec, points: list[Point], runs: list[Point]) -> None:
    """points.parquet (the current points), then sweep.json recording its checksum."""
    from pmsg_nmpc import __version__

    points_sha256 = write_points(out, [point_params(p) for p in points])
    write_json_atomically(
        {
            "format": SWEEP_FORMAT,
            "version": __version__,
            "updated_utc": datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
            "spec": describe(spec),
            "points": len(points),
            "runs": len(runs),
            "keys": [p.key for p in runs],
            "points_sha256": points_sha256,
        },
        out / SWEEP_JSON,
    )


def run_sweep(
    spec: SweepSpec,
    out: Path,
    client: Any,
    runs: list[Point],
    points: list[Point] | None = None,
    on_result: Callable[[dict[str, Any]], None] | None = None,
    chunk_rows: int = CHUNK_ROWS,
    chunk_seconds: float = CHUNK_SECONDS,
) -> SweepOutcome:
    """Run every run of ``runs`` not yet in ``out`` on the client's cluster.

    ``on_result(row)`` is called in the driver after each row is stored (a progress bar;
    it may raise, e.g. KeyboardInterrupt: the rows so far are written, the rest cancelled).
    """
    from distributed import as_completed

    from pmsg_nmpc.io.result_files import TIMESERIES_COLUMNS

    out = Path(out)
    check_sweep_folder(out)
    store = RunStore(out, chunk_rows, chunk_seconds)
    out.mkdir(parents=True, exist_ok=True)
    store.prepare()
    write_sweep_json(out, spec, points or runs, runs)
    keep_ts = spec.keep_timeseries
    todo = [
        p for p in runs if p.key not in store.keys or (keep_ts and not store.has_timeseries(p.key))
    ]
    outcome = SweepOutcome(
        points=len(points or runs), runs=len(runs), skipped=len(runs) - len(todo)
    )
    start = time.perf_counter()
    client.run(_warm_up)
    outcome.workers = len(client.scheduler_info().get("workers", {}))
    by_key = {p.key: p for p in runs}

    def submit(batch: list[Point], want_ts: bool) -> list[Any]:
        return [
            client.submit(
                p.runner or run_point, p.scenario, p.key, want_ts,
                key=f"pmsg-nmpc-run-{p.key}", retries=RETRIES, pure=False,
            )
            for p in batch
        ]  # fmt: skip

    def collect(futures: list[Any]) -> None:
        for future in as_completed(futures):
            key = future.key.removeprefix("pmsg-nmpc-run-")
            if future.status != "finished":
                outcome.lost[key] = _lost_reason(future)
                future.release()
                continue
            row = future.result()
            future.release()
            table = row.pop("_timeseries", None)
            columns = row.pop("_timeseries_columns", TIMESERIES_COLUMNS)  # a grid's own
            if table is not None:
                store.write_timeseries(key, tuple(columns), table)
                outcome.timeseries.append(key)
            if store.add(row):  # a new row (not the rerun of a worst run for its series)
                outcome.computed.append(key)
                if on_result is not None:
                    on_result(point_row(by_key[key], row))

    futures: list[Any] = []
    try:
        futures = submit(todo, keep_ts)
        collect(futures)
        store.flush()
        if spec.keep_worst and not keep_ts:
            worst = worst_keys(read_rows(out), spec.worst_metric, spec.keep_worst, set(by_key))
            missing = [by_key[k] for k in worst if not store.has_timeseries(k)]
            futures = submit(missing, True)
            collect(futures)
    finally:
        for f in futures:
            if not f.done():
                f.cancel()
        store.flush()
        outcome.elapsed_s = time.perf_counter() - start
    return outcome


def _lost_reason(future: Any) -> str:
    try:
        exc = future.exception(timeout=1)
    except Exception as err:  # cancelled, or the scheduler is gone
        return f"{type(err).__name__}: {err}"
    return f"{type(exc).__name__}: {exc}"


def worst_keys(rows: list[dict], metric: str, n: int, keys: set[str]) -> list[str]:
    """The keys of the ``n`` rows (among ``keys``) with the largest ``metric``."""
    scored = [
        (r[metric], r["key"])
        for r in rows
        if r["key"] in keys and isinstance(r.get(metric), int | float) and r[metric] == r[metric]
    ]
    if rows and metric not in rows[0] and not scored:
        raise ParameterError(f"worst_metric = {metric!r}: not a numeric column of the runs")
    scored.sort(key=lambda s: (-s[0], s[1]))
    return [k for _, k in scored[:n]]


def run_serial(runs: list[Point], keep_timeseries: bool = False) -> list[dict[str, Any]]:
    """The same rows computed one after another in this process (no cluster)."""
    return [point_row(p, (p.runner or run_point)(p.scenario, p.key, keep_timeseries)) for p in runs]
