"""A sweep's results folder: ``runs/`` (a Parquet dataset, one row per run),
``points.parquet`` (the current sweep file's points), optional
``timeseries/<key>.parquet``, ``sweep.json`` and the figures of the report.

Rows are written in chunks, each chunk a new Parquet file ``runs/part-<time>-<pid>-<hex>
.parquet`` written under a hidden temporary name in the same folder, flushed to disk and
renamed into place (atomic): a chunk is whole or absent, whatever stops the writer. A run's
``key`` (SHA-256 of the resolved scenario and the package version) identifies it: a key
already in the dataset is never written again, and reading keeps the first row of a key
(so even two writers racing on one folder cannot make a key count twice).

Every chunk has one schema, :data:`RUN_SCHEMA`, fixed from the definition of the metrics
(``pmsg_nmpc.sim.metrics``), whatever the values: a column is null where a run has no
value, never of another type, and the per-event and per-level metrics are typed list
columns (``events``, ``levels``: lists of structs), so runs with more events or levels
fit the same schema. The dataset is read whole by pandas, pyarrow, polars or DuckDB
themselves. A row is about its run only (its key): which points of the sweep file ran it
is ``points.parquet`` (``point``, ``key``, ``param.<path>``, ``capability_kw.<K>``),
rewritten at every invocation, so the point numbers are always the current file's.

Columns of a row (``docs/envelope.md``):

- ``key``, ``status`` (ok, regulation lost, tripped, infeasible, error), ``message`` (the
  error's line, else empty), ``wall_time_s`` (the run on its worker: load, simulate,
  metrics), ``sim_wall_time_s`` (the simulation alone), ``worker`` (its address),
  ``version``, ``scenario_json`` (the resolved scenario), ``warnings`` (what the run
  warned about, e.g. a start not in steady state);
- the verdict (``pmsg_nmpc.sim.requirements``, as in ``metrics.json``): ``verdict.passed``
  (null where the run did not happen: infeasible, error), ``verdict.failed`` (the names
  of the failed requirements), ``verdict_json`` (every check: passed, margin, detail);
- every scalar metric under its name; nested tables with dots (``outer_solve_us.p99``,
  ``regulation.held``); ``events`` and ``levels`` (one struct per event and per level the
  run reached); the trips as JSON text ``trips_json`` with ``n_trips``;
- derived: ``v_ref_V``, ``dip_V`` (v_ref − min v_dc), ``overshoot_V`` (max v_dc − v_ref),
  ``settling_ms`` (the slowest event's ±1 % settling; null if any event did not settle),
  ``settled``, ``holds_bus`` (status ok);
- a grid sweep's (``grid.sweep.grid_row``): ``grid.energy_balance`` (relative) and
  ``grid.metrics_json`` (the run's metrics.json); ``v_dc_min_V``, ``v_dc_max_V`` are the
  lowest and highest node voltage.

:func:`read_rows` gives the rows as dicts with the point's number and parameters
(``point``, ``param.<path>``: the first point of the current sweep file with that key)
and the events and levels as indexed keys (``events.0.settling_time_ms``,
``levels.1.i_abs_ss_A``).
"""

from __future__ import annotations

import hashlib
import json
import os
import secrets
import time
from pathlib import Path
from typing import Any, cast

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pmsg_nmpc.io.result_files import fsync_dir, json_safe
from pmsg_nmpc.params import ParameterError

RUNS = "runs"
TIMESERIES = "timeseries"
SWEEP_JSON = "sweep.json"
POINTS = "points.parquet"
SWEEP_FORMAT = "pmsg-nmpc sweep folder"


def _fsync(path: Path) -> None:
    with path.open("rb") as fh:
        os.fsync(fh.fileno())


def write_table_atomically(table: pa.Table, path: Path) -> None:
    """Write a Parquet file under a hidden temporary name beside ``path``, then rename it."""
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        pq.write_table(table, tmp, compression="zstd")
        _fsync(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    fsync_dir(path.parent)


def write_json_atomically(obj: object, path: Path) -> None:
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}-{secrets.token_hex(4)}"
    try:
        tmp.write_text(json.dumps(json_safe(obj), indent=2, allow_nan=False) + "\n")
        _fsync(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def check_sweep_folder(out: Path) -> Path:
    """ParameterError unless ``out`` is absent, empty or a sweep folder of ours."""
    where = f"--out {out}"
    if out.exists():
        if not out.is_dir():
            raise ParameterError(f"{where}: is a file, not a folder; choose another folder")
        entries = set(os.listdir(out)) - {".DS_Store"}
        if entries and not (out / SWEEP_JSON).is_file():
            raise ParameterError(
                f"{where}: exists and is not a pmsg-nmpc sweep folder (no {SWEEP_JSON}); "
                "choose another folder"
            )
        if entries:
            try:
                data = json.loads((out / SWEEP_JSON).read_text())
            except (OSError, ValueError):
                data = None
            if not isinstance(data, dict) or data.get("format") != SWEEP_FORMAT:
                raise ParameterError(f"{where}: {SWEEP_JSON} is not a pmsg-nmpc sweep record")
        if not os.access(out, os.W_OK | os.X_OK):
            raise ParameterError(f"{where}: the folder is not writable; choose another folder")
    return out


_F, _I, _S, _B = pa.float64(), pa.int64(), pa.string(), pa.bool_()
EVENT = pa.struct(
    [("t_s", _F), ("v_dc_extreme_V", _F), ("v_dc_dev_max_V", _F), ("settling_time_ms", _F)]
)
RIPPLE = pa.struct([("d", _F), ("q", _F)])  # the switching model's PWM ripple of i_d, i_q
LEVEL = pa.struct(
    [
        *((name, _F) for name in ("t_start_s", "t_end_s", "i_d_end_A", "i_q_end_A")),
        *((name, _F) for name in ("i_abs_end_A", "v_dc_end_V", "i_abs_ss_A", "d_abs_max")),
        ("i_ripple_pp_A", RIPPLE),  # switching model only
        ("i_thd_pct", _F),  # switching model only
    ]
)
# the metrics of ``compute_metrics`` other than events, levels and trips, flattened
METRIC_FIELDS: tuple[tuple[str, pa.DataType], ...] = (
    *((name, _F) for name in ("v_dc_min_V", "v_dc_max_V", "i_d_final_A", "i_q_final_A")),
    *((name, _F) for name in ("d_abs_max", "i_abs_max_A", "i_rms_A", "copper_loss_J")),
    *((f"outer_solve_us.{s}", _F) for s in ("median", "p99", "max")),
    ("outer_fallbacks", _I),
    ("outer_early_returns", _I),
    ("outer_early_fallbacks", _I),
    ("outer_deadline_misses", _I),
    ("steady_start", _B),
    ("regulation.held", _B),
    ("regulation.reason", _S),
    ("regulation.lost_at_s", _F),
    ("regulation_lost", _B),
    ("regulation_lost_at_s", _F),
    ("ended_early", _B),
    ("end_reason", _S),
    ("simulated_s", _F),
    ("i_ripple_pp_A.d", _F),  # switching model only: the last level's
    ("i_ripple_pp_A.q", _F),
    ("i_thd_pct", _F),
)
_NOT_STORED = {"wall_time_s"}  # the simulation's, stored as sim_wall_time_s
RUN_SCHEMA = pa.schema(
    [
        ("key", _S),
        ("status", _S),
        ("message", _S),
        ("worker", _S),
        ("version", _S),
        ("scenario_json", _S),
        ("wall_time_s", _F),
        ("sim_wall_time_s", _F),
        ("warnings", pa.list_(_S)),
        ("verdict.passed", _B),
        ("verdict.failed", pa.list_(_S)),
        ("verdict_json", _S),
        *METRIC_FIELDS,
        ("events", pa.list_(EVENT)),
        ("levels", pa.list_(LEVEL)),
        ("trips_json", _S),
        ("n_trips", _I),
        ("v_ref_V", _F),
        ("dip_V", _F),
        ("overshoot_V", _F),
        ("settling_ms", _F),
        ("settled", _B),
        ("holds_bus", _B),
        ("grid.energy_balance", _F),  # a grid sweep's (docs/microgrid.md)
        ("grid.metrics_json", _S),
    ]
)
_LISTS = ("events", "levels")  # the list columns read_rows gives as indexed keys


class SchemaError(ValueError):
    """A row with a column :data:`RUN_SCHEMA` does not define (a metric added without its
    column): a defect of the package, not of the sweep file."""


def _check_struct(items: list, struct: pa.StructType, what: str) -> None:
    names = {struct.field(i).name for i in range(struct.num_fields)}
    for item in items:
        extra = sorted(set(item) - names)
        if extra:
            raise SchemaError(f"{what} {', '.join(extra)}: not in the sweep's schema")


def check_row(row: dict) -> None:
    """SchemaError unless every column of ``row`` is one of :data:`RUN_SCHEMA`."""
    extra = sorted(set(row) - set(RUN_SCHEMA.names))
    if extra:
        raise SchemaError(f"column(s) {', '.join(extra)}: not in the sweep's schema")
    _check_struct(row.get("events") or [], EVENT, "events:")
    _check_struct(row.get("levels") or [], LEVEL, "levels:")


def runs_table(rows: list[dict]) -> pa.Table:
    """Rows as a table of :data:`RUN_SCHEMA` (absent columns null; SchemaError on any
    column it does not define)."""
    for row in rows:
        check_row(row)
    return pa.Table.from_pylist(rows, schema=RUN_SCHEMA)


def _flatten(prefix: str, obj: Any, out: dict[str, Any]) -> None:
    if isinstance(obj, dict):
        for k, v in obj.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    elif isinstance(obj, list | tuple):
        for i, v in enumerate(obj):
            _flatten(f"{prefix}.{i}", v, out)
    else:
        out[prefix] = obj


def metric_columns(metrics: dict, v_ref: float) -> dict[str, Any]:
    """The metrics of a run as flat columns, with the derived ones (module docstring)."""
    metrics = dict(metrics)
    trips = metrics.pop("trips", [])
    out: dict[str, Any] = {}
    safe = cast(dict, json_safe({k: v for k, v in metrics.items() if k not in _NOT_STORED}))
    lists = {name: safe.pop(name, []) for name in _LISTS}
    _flatten("", safe, out)
    out |= lists
    out["trips_json"] = json.dumps(json_safe(trips))
    out["n_trips"] = len(trips)
    v_min, v_max = metrics.get("v_dc_min_V"), metrics.get("v_dc_max_V")
    out["v_ref_V"] = v_ref
    out["dip_V"] = None if v_min is None else v_ref - v_min
    out["overshoot_V"] = None if v_max is None else v_max - v_ref
    settling = [e.get("settling_time_ms") for e in metrics.get("events", [])]
    out["settled"] = bool(settling) and all(s is not None for s in settling)
    out["settling_ms"] = max(settling) if out["settled"] else None  # type: ignore[type-var]
    return out


def status_of(metrics: dict) -> str:
    """tripped (any trip), regulation lost, else ok."""
    if metrics.get("trips"):
        return "tripped"
    if metrics.get("regulation_lost"):
        return "regulation lost"
    return "ok"


class RunStore:
    """The results folder of a sweep: rows in, keys known, chunks out."""

    def __init__(self, out: Path, chunk_rows: int = 16, chunk_seconds: float = 10.0) -> None:
        self.out = Path(out)
        self.runs = self.out / RUNS
        self.timeseries = self.out / TIMESERIES
        self.chunk_rows = chunk_rows
        self.chunk_seconds = chunk_seconds
        self._buffer: list[dict] = []
        self._last_flush = time.monotonic()
        self.keys: set[str] = set(read_keys(self.out))
        self.written = 0

    def prepare(self) -> None:
        self.runs.mkdir(parents=True, exist_ok=True)
        for stale in self.runs.glob(".*.tmp-*"):  # a writer killed between write and rename
            pid = stale.name.rsplit("-", 2)[-2]
            if pid.isdigit() and not _alive(int(pid)):
                stale.unlink(missing_ok=True)

    def has_timeseries(self, key: str) -> bool:
        return (self.timeseries / f"{key}.parquet").is_file()

    def add(self, row: dict) -> bool:
        """Buffer a row (False, dropped, if its key is in the dataset); flush when due."""
        if row["key"] in self.keys:
            return False
        check_row(row)
        self.keys.add(row["key"])
        self._buffer.append(row)
        if (
            len(self._buffer) >= self.chunk_rows
            or time.monotonic() - self._last_flush >= self.chunk_seconds
        ):
            self.flush()
        return True

    def flush(self) -> None:
        """Write the buffered rows as one new Parquet file (atomic)."""
        self._last_flush = time.monotonic()
        if not self._buffer:
            return
        table = runs_table(self._buffer)
        name = f"part-{time.strftime('%Y%m%dT%H%M%S')}-{os.getpid()}-{secrets.token_hex(4)}"
        write_table_atomically(table, self.runs / f"{name}.parquet")
        self.written += len(self._buffer)
        self._buffer = []

    def write_timeseries(self, key: str, columns: tuple[str, ...], table: np.ndarray) -> Path:
        self.timeseries.mkdir(parents=True, exist_ok=True)
        path = self.timeseries / f"{key}.parquet"
        arrow = pa.table({name: table[:, k] for k, name in enumerate(columns)})
        write_table_atomically(arrow, path)
        return path


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except OSError:
        return True
    return True


def _part_files(out: Path) -> list[Path]:
    folder = Path(out) / RUNS
    if not folder.is_dir():
        return []
    return sorted(p for p in folder.glob("part-*.parquet") if p.is_file())


def read_table(out: Path) -> pa.Table | None:
    """Every row of the dataset (the first of each key), or None if there is none;
    ParameterError naming a chunk of another schema (written by another version)."""
    tables = []
    for path in _part_files(out):
        table = pq.read_table(path)
        if not table.schema.equals(RUN_SCHEMA, check_metadata=False):
            raise ParameterError(
                f"{path}: not the runs schema of this version of pmsg-nmpc (written by "
                "another version); move the folder aside, or delete its runs/ to recompute"
            )
        tables.append(table)
    if not tables:
        return None
    table = pa.concat_tables(tables)
    keys = table.column("key").to_pylist()
    first: dict[str, int] = {}
    for i, k in enumerate(keys):
        first.setdefault(k, i)
    if len(first) != len(keys):
        table = table.take(sorted(first.values()))
    return table


def read_keys(out: Path) -> list[str]:
    """The keys in the dataset (each once)."""
    keys: dict[str, None] = {}
    for p in _part_files(out):
        for k in pq.read_table(p, columns=["key"]).column("key").to_pylist():
            keys[k] = None
    return list(keys)


def _param_type(values: list) -> pa.DataType:
    """The column type of a point parameter, from all its values: bool, int64, float64,
    string, or JSON text for tables, arrays and mixed values."""
    present = [v for v in values if v is not None]
    if present and all(isinstance(v, bool) for v in present):
        return _B
    if present and all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return _I
    if all(isinstance(v, int | float) and not isinstance(v, bool) for v in present):
        return _F
    if all(isinstance(v, str) for v in present):
        return _S
    return _S  # JSON text (points_table)


def points_table(points: list[dict]) -> pa.Table:
    """The points (``point``, ``key``, then their parameters and helper values) as a table
    with one type per column (:func:`_param_type`; JSON text where not a scalar type)."""
    names: dict[str, None] = {"point": None, "key": None}
    for p in points:
        names |= dict.fromkeys(p)
    columns = {}
    for name in names:
        values = [p.get(name) for p in points]
        kind = _I if name == "point" else _S if name == "key" else _param_type(values)
        scalar = all(v is None or isinstance(v, bool | int | float | str) for v in values)
        if kind == _S and not scalar:
            values = [None if v is None else json.dumps(v, sort_keys=True) for v in values]
        columns[name] = pa.array(values, type=kind)
    return pa.table(columns)


def write_points(out: Path, points: list[dict]) -> str:
    """Write ``points.parquet`` (atomic); its SHA-256, recorded in sweep.json."""
    path = Path(out) / POINTS
    write_table_atomically(points_table(points), path)
    return hashlib.sha256(path.read_bytes()).hexdigest()


def read_points(out: Path) -> dict[str, dict]:
    """Key → the first point of the current sweep file with that key (its number,
    parameters and helper values); ParameterError if points.parquet is not the one
    sweep.json records (an invocation stopped while starting: rerun it)."""
    path = Path(out) / POINTS
    if not path.is_file():
        return {}
    record_path = Path(out) / SWEEP_JSON
    if record_path.is_file():
        want = read_sweep_json(out).get("points_sha256")
        if want is not None and hashlib.sha256(path.read_bytes()).hexdigest() != want:
            raise ParameterError(
                f"{path}: not the points {SWEEP_JSON} records (the last sweep invocation "
                "stopped while starting); rerun the sweep command"
            )
    first: dict[str, dict] = {}
    for row in pq.read_table(path).to_pylist():
        first.setdefault(row["key"], row)
    return first


def flat_row(row: dict, point: dict | None = None) -> dict:
    """A stored row as :func:`read_rows` gives it: the point's number and parameters
    first (``point`` None if no point of the current sweep file has its key), the events
    and levels as indexed keys."""
    out: dict[str, Any] = {"key": row["key"], "point": None}
    if point is not None:
        out |= point
    for name, value in row.items():
        if name in _LISTS:
            _flatten(name, value or [], out)
        else:
            out[name] = value
    return out


def read_rows(out: Path) -> list[dict]:
    """The dataset as a list of row dicts (the first row of each key; :func:`flat_row`)."""
    table = read_table(out)
    if table is None:
        return []
    points = read_points(out)
    return [flat_row(r, points.get(r["key"])) for r in table.to_pylist()]


def read_sweep_json(out: Path) -> dict:
    path = Path(out) / SWEEP_JSON
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ParameterError(f"{out}: not a sweep folder (no {SWEEP_JSON})") from None
    except (OSError, ValueError) as exc:
        raise ParameterError(f"{path}: cannot be read ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != SWEEP_FORMAT:
        raise ParameterError(f"{path}: not a pmsg-nmpc sweep record")
    return data
