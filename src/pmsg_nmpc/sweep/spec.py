"""Sweep files: a base scenario, grid axes and random draws, expanded to one run per point.

A sweep file is TOML::

    name = "envelope"                 # optional; default: the file's stem
    description = "..."
    base = "case1"                    # a shipped scenario or a path (relative to this file)
    seed = 1                          # random draws (default 0)
    samples = 1000                    # draws per grid point (needs [random]; default 1)
    keep_timeseries = false           # every run's time series under timeseries/<key>.parquet
    keep_worst = 5                    # ... or only of the N worst runs by worst_metric
    worst_metric = "dip_V"            # a numeric column of the runs; larger is worse

    [set]                             # fixed edits, applied to every point
    duration_s = 0.08

    [grid]                            # axes: every combination is a point
    "speed.speed_rpm" = [1000, 2000, 3000]
    controller = ["nmpc", "pi-mtpa"]
    "nmpc.N" = {linspace = [5, 15, 3]}

    [random]                          # draws, the same draw k at every grid point
    "plant.machine.L_q" = "±20%"      # relative uniform around the base value
    "bus.C" = {uniform = [0.8e-3, 1.2e-3]}
    "plant.bus.R" = {normal = [10e3, 500.0]}

    [report]                          # optional: the figures of sweep-report
    kind = "map"                      # "map" (two grid axes) or "distribution"

Keys of ``[set]``, ``[grid]`` and ``[random]`` are dotted paths into the base scenario's
TOML data (``load.1.bus_power_kw``: the second ``[[load]]``; a missing table such as
``plant.machine`` is created). The grid axis ``base`` lists base scenarios instead of the
top-level ``base``. One helper key is not a scenario key: ``load.K.bus_power_fraction``
sets segment K's ``bus_power_kw`` to that fraction of the capability edge,
:func:`capability_kw` (the largest power the plant's machine delivers to the bus at v_ref
at the segment's start speed, copper loss included).

A point is the base data deep-copied, edited (``[set]``, then the grid values, then the
draws, then the helper keys) and loaded with the scenario loader, so every point gets the
validation of a scenario file; a point that fails names itself. Errors are one-line
:class:`ParameterError`.
"""

from __future__ import annotations

import copy
import difflib
import hashlib
import itertools
import json
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pmsg_nmpc.params import ParameterError, is_number, read_toml
from pmsg_nmpc.sim.scenario import (
    SHIPPED,
    TOP_LEVEL_KEYS,
    Scenario,
    _scenario_from,
    scenario_keys,
    shipped_faults,
)

_TOP_KEYS = {
    "name", "description", "base", "seed", "samples", "keep_timeseries", "keep_worst",
    "worst_metric", "set", "grid", "random", "report",
}  # fmt: skip
_REPORT_KEYS = {"kind", "x", "y", "edge", "group", "metrics"}
REPORT_KINDS = ("map", "distribution", "table")
_RELATIVE = re.compile(r"\s*(?:±|\+-|\+/-)\s*(\d+(?:\.\d*)?(?:[eE][+-]?\d+)?)\s*%\s*")
_FRACTION = "bus_power_fraction"
MAX_POINTS = 100_000


def capability_kw(scenario: Scenario, t_s: float) -> float:
    """The capability edge at time ``t_s`` (kW): the largest power the plant's machine
    delivers to the bus at v_ref at the speed of that time, copper loss included
    (``pmsg_nmpc.max_deliverable_power``, memoised per process)."""
    from pmsg_nmpc.sim.build import max_deliverable_power

    bus = scenario.plant_bus
    speed = scenario.speed.rpm(t_s)
    return 1e-3 * max_deliverable_power(scenario.plant_machine, speed, bus.v_ref, True)


@dataclass(frozen=True)
class Axis:
    """A grid axis (``values``) or a random draw (``kind`` uniform, normal or relative)."""

    path: str
    values: tuple = ()
    kind: str = "grid"
    a: float = 0.0
    b: float = 0.0


@dataclass
class Point:
    """One run: its index, the values of the axes, the resolved scenario and its key."""

    index: int
    params: dict[str, Any]
    scenario: Any  # a Scenario, or what the point's runner takes (a base kind's)
    key: str
    extra: dict[str, Any] = field(default_factory=dict)  # e.g. capability_kw.1
    # the task that runs it in a worker, run_point's arguments (None: sweep.run.run_point)
    runner: Callable[..., dict[str, Any]] | None = None


@dataclass
class SweepSpec:
    """A parsed sweep file."""

    path: Path
    name: str
    description: str
    bases: tuple[str, ...]
    grid: tuple[Axis, ...]
    random: tuple[Axis, ...]
    fixed: dict[str, Any]
    seed: int
    samples: int
    keep_timeseries: bool
    keep_worst: int
    worst_metric: str
    report: dict[str, Any]
    raw: dict[str, Any]

    @property
    def where(self) -> str:
        return str(self.path)


def run_key(scenario: Any) -> str:
    """SHA-256 of the fully resolved scenario (sorted-key JSON) and the package version."""
    from pmsg_nmpc import __version__
    from pmsg_nmpc.io.result_files import plain_json

    text = json.dumps(plain_json(scenario), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(f"{text}\npmsg-nmpc {__version__}".encode()).hexdigest()


def _flatten_table(table: dict, where: str, leaf_keys: set[str], prefix: str = "") -> dict:
    """Nested TOML tables (``speed.speed_rpm = ...`` unquoted) as dotted paths."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        path = f"{prefix}.{key}" if prefix else str(key)
        if isinstance(value, dict) and not (value and set(value) <= leaf_keys):
            if not value:
                raise ParameterError(f"{where}: {path}: empty table")
            out |= _flatten_table(value, where, leaf_keys, path)
        else:
            out[path] = value
    return out


def _axis_size(path: str, value: Any, where: str) -> int:
    """The number of values of a grid axis, from its TOML value alone (nothing expanded)."""
    if isinstance(value, dict):  # {linspace = [a, b, n]}
        spec: Any = value.get("linspace")
        ok = isinstance(spec, list) and len(spec) == 3 and all(map(is_number, spec))
        if set(value) != {"linspace"} or not ok or spec[2] != int(spec[2]) or spec[2] < 1:
            raise ParameterError(
                f"{where}: [grid] {path} = {value!r}: must be a list of values or "
                "{linspace = [start, stop, count]}"
            )
        return int(spec[2])
    if isinstance(value, list) and value:
        return len(value)
    raise ParameterError(f"{where}: [grid] {path} = {value!r}: must be a non-empty list")


def _grid_axis(path: str, value: Any, where: str) -> Axis:
    """A grid axis (its size already checked by :func:`_axis_size` and the cap)."""
    if isinstance(value, dict):
        a, b, n = value["linspace"]
        values = tuple(float(x) for x in np.linspace(a, b, int(n)))
    else:
        values = tuple(value)  # tables or arrays as values (e.g. speed.points) are allowed
    if len({json.dumps(v, sort_keys=True) for v in values}) != len(values):
        raise ParameterError(f"{where}: [grid] {path}: repeated values")
    numbers = [v for v in values if is_number(v)]
    if numbers and any(isinstance(v, float) for v in numbers):  # one column type
        values = tuple(float(v) if is_number(v) else v for v in values)
    if path == "base" and not all(isinstance(v, str) for v in values):
        raise ParameterError(f"{where}: [grid] base: must list scenario names or paths")
    return Axis(path, values)


def _random_axis(path: str, value: Any, where: str) -> Axis:
    bad = (
        f'{where}: [random] {path} = {value!r}: must be "±P%", {{uniform = [a, b]}} or '
        "{normal = [mean, std]}"
    )
    if isinstance(value, str):
        match = _RELATIVE.fullmatch(value)
        if match is None:
            raise ParameterError(bad)
        p = float(match.group(1)) / 100.0
        if not 0 < p < 1:
            raise ParameterError(f"{where}: [random] {path} = {value!r}: P must be in (0, 100)")
        return Axis(path, kind="relative", a=p)
    if not isinstance(value, dict) or len(value) != 1:
        raise ParameterError(bad)
    ((kind, args),) = value.items()
    if kind not in ("uniform", "normal"):
        raise ParameterError(bad)
    if not (isinstance(args, list) and len(args) == 2 and all(map(is_number, args))):
        raise ParameterError(bad)
    a, b = float(args[0]), float(args[1])
    if kind == "uniform" and not a < b:
        raise ParameterError(f"{where}: [random] {path}: uniform needs a < b")
    if kind == "normal" and not b > 0:
        raise ParameterError(f"{where}: [random] {path}: normal needs std > 0")
    return Axis(path, kind=kind, a=a, b=b)


def _unknown(where: str, path: str, key: str, table: str, allowed: Any) -> ParameterError:
    allowed = sorted(allowed)
    near = difflib.get_close_matches(key, allowed, n=1, cutoff=0.6)
    hint = f" (did you mean {near[0]}?)" if near else ""
    return ParameterError(
        f"{where}: key {path!r}: unknown key {key} in {table}{hint}; allowed: {', '.join(allowed)}"
    )


def check_path(path: str, where: str) -> None:
    """ParameterError naming an unknown key of a dotted path into a scenario, with the
    keys allowed there and the nearest one; a path may go on inside a value
    (``speed.points.0``) or stop at a table (``speed``, its values tables)."""
    keys = scenario_keys()
    parts = path.split(".")
    top = parts[0]
    if top not in keys[""]:
        raise _unknown(where, path, top, "the scenario's top level", keys[""])
    if top in TOP_LEVEL_KEYS or len(parts) == 1:
        return
    if top == "load":
        if not parts[1].isdigit():
            raise ParameterError(
                f"{where}: key {path!r}: load.{parts[1]}: the segment's index, 0 for the first "
                "[[load]], must come after load."
            )
        if len(parts) > 2 and parts[2] not in (*keys["load"], _FRACTION):
            raise _unknown(where, path, parts[2], "[[load]]", (*keys["load"], _FRACTION))
        return
    if top == "plant":
        if parts[1] not in keys["plant"]:
            raise _unknown(where, path, parts[1], "[plant]", keys["plant"])
        table, rest = f"plant.{parts[1]}", parts[2:]
    elif top == "sensors":
        if parts[1] not in keys["sensors"]:
            raise _unknown(where, path, parts[1], "[sensors]", keys["sensors"])
        if parts[1] == "seed":
            return
        table, rest = "sensors.<channel>", parts[2:]
    else:
        table, rest = top, parts[1:]
    if rest and rest[0] not in keys[table]:
        shown = f"[sensors.{parts[1]}]" if table == "sensors.<channel>" else f"[{table}]"
        raise _unknown(where, path, rest[0], shown, keys[table])


def _int_key(data: dict, key: str, where: str, default: int, low: int) -> int:
    value = data.get(key, default)
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ParameterError(f"{where}: {key} = {value!r}: must be an integer >= {low}")
    return value


def load_sweep(source: str | Path) -> SweepSpec:
    """Parse a sweep file (see the module docstring); ParameterError on any problem."""
    path = Path(source)
    if path.suffix != ".toml":
        raise ParameterError(f"sweep file {source!r}: must be a .toml file")
    return parse_sweep(read_toml(path), path)


def parse_sweep(data: dict, path: Path) -> SweepSpec:
    """A sweep spec from the TOML data of the file at ``path``."""
    where = str(path)
    unknown = sorted(set(data) - _TOP_KEYS)
    if unknown:
        raise ParameterError(
            f"{where}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(_TOP_KEYS))}"
        )
    for key in ("set", "grid", "random", "report"):
        if not isinstance(data.get(key, {}), dict):
            raise ParameterError(f"{where}: [{key}] must be a table")
    grid_data = _flatten_table(data.get("grid", {}), where, {"linspace"})
    samples = _int_key(data, "samples", where, 1, 1)
    # the cap first, from the axes' sizes: a huge axis is refused before any value is made
    sizes = {p: _axis_size(p, v, where) for p, v in grid_data.items()}
    n_points = math.prod(sizes.values()) * samples
    if n_points > MAX_POINTS:
        shown = " × ".join(f"{n} ({p})" for p, n in sizes.items())
        shown += f" × {samples} samples" if samples > 1 else ""
        raise ParameterError(
            f"{where}: {n_points} points ({shown}): at most {MAX_POINTS} per sweep; split it "
            "into several sweep files"
        )
    grid = tuple(_grid_axis(p, v, where) for p, v in grid_data.items())
    random = tuple(
        _random_axis(p, v, where)
        for p, v in _flatten_table(data.get("random", {}), where, {"uniform", "normal"}).items()
    )
    fixed = _flatten_table(data.get("set", {}), where, set())
    base_axis = [a for a in grid if a.path == "base"]
    if "base" in data and base_axis:
        raise ParameterError(f"{where}: give base either at the top level or as a [grid] axis")
    if base_axis:
        bases = tuple(base_axis[0].values)
    elif isinstance(data.get("base"), str):
        bases = (data["base"],)
    else:
        raise ParameterError(f"{where}: base = {data.get('base')!r}: name a base scenario")
    paths = [a.path for a in grid] + [a.path for a in random]
    twice = sorted({p for p in paths if paths.count(p) > 1} | (set(paths) & set(fixed)))
    if twice:
        raise ParameterError(f"{where}: {', '.join(twice)}: set by more than one axis or [set]")
    other_kind = base_kind(bases, path)
    for p in [*paths, *fixed]:
        if p == "base" or other_kind:  # another kind's keys are checked as it expands
            continue
        if p.startswith("base.") or any(not part for part in p.split(".")):
            raise ParameterError(f"{where}: key {p!r}: not a dotted path into the scenario")
        check_path(p, where)
    seed = _int_key(data, "seed", where, 0, 0)
    if "samples" in data and not random:
        raise ParameterError(f"{where}: samples = {samples}: needs draws in [random]")
    keep_ts = data.get("keep_timeseries", False)
    if not isinstance(keep_ts, bool):
        raise ParameterError(f"{where}: keep_timeseries = {keep_ts!r}: must be true or false")
    keep_worst = _int_key(data, "keep_worst", where, 0, 0)
    worst_metric = data.get("worst_metric", "dip_V")
    if not isinstance(worst_metric, str) or not worst_metric:
        raise ParameterError(f"{where}: worst_metric = {worst_metric!r}: must be a column name")
    report = dict(data.get("report", {}))
    unknown = sorted(set(report) - _REPORT_KEYS)
    if unknown:
        raise ParameterError(f"{where}: [report] unknown key(s) {', '.join(unknown)}")
    if report.get("kind", "table") not in REPORT_KINDS:
        raise ParameterError(
            f"{where}: [report] kind = {report['kind']!r}: must be one of {', '.join(REPORT_KINDS)}"
        )
    for key in ("name", "description"):
        if key in data and not isinstance(data[key], str):
            raise ParameterError(f"{where}: {key} = {data[key]!r}: must be a string")
    return SweepSpec(
        path=path,
        name=data.get("name", path.stem),
        description=data.get("description", ""),
        bases=bases,
        grid=tuple(a for a in grid if a.path != "base"),
        random=random,
        fixed=fixed,
        seed=seed,
        samples=samples,
        keep_timeseries=keep_ts,
        keep_worst=keep_worst,
        worst_metric=worst_metric,
        report=report,
        raw=data,
    )


@dataclass(frozen=True)
class BaseKind:
    """Another kind of base than a one-generator scenario (a grid: ``grid.sweep``
    registers it): ``takes(base, sweep file)`` says whether a base is of the kind,
    ``expand(spec, model)`` makes the sweep's points, each with its ``runner``. Its
    [set], [grid] and [random] keys are the kind's, checked as it expands."""

    name: str
    takes: Callable[[str, Path], bool]
    expand: Callable[[SweepSpec, str | None], list[Point]]


BASE_KINDS: list[BaseKind] = []


def register_base_kind(kind: BaseKind) -> None:
    if kind.name not in {k.name for k in BASE_KINDS}:
        BASE_KINDS.append(kind)


def base_kind(bases: tuple[str, ...], path: Path) -> BaseKind | None:
    """The registered kind of the bases, None for scenarios; a mix is refused."""
    for kind in BASE_KINDS:
        taken = {kind.takes(b, path) for b in bases if isinstance(b, str)}
        if len(taken) > 1:
            raise ParameterError(f"{path}: base: {kind.name} and other scenarios in one sweep")
        if taken == {True}:
            return kind
    return None


def _base_data(base: str, spec: SweepSpec) -> tuple[dict, str]:
    """The TOML data of a base scenario and the name it is loaded under."""
    from importlib import resources

    if base in SHIPPED or base in shipped_faults():
        text_file = resources.files("pmsg_nmpc.sim.scenarios") / f"{base}.toml"
        with resources.as_file(text_file) as p:
            return _files_from(read_toml(p), p.parent), base
    path = Path(base)
    if not path.is_absolute():
        path = spec.path.parent / path
    if path.suffix != ".toml":
        raise ParameterError(
            f"{spec.where}: base {base!r}: not a shipped scenario ({', '.join(SHIPPED)}, "
            "faults/<name>) nor a .toml file"
        )
    return _files_from(read_toml(path), path.parent), str(path)


def _files_from(data: dict, folder: Path) -> dict:
    """The base's data with its relative file names (a flux map) taken from its own
    folder, as loading it alone would: its points are loaded from the sweep file's."""
    saturation = data.get("plant", {}).get("saturation")
    if isinstance(saturation, dict) and isinstance(saturation.get("flux_map"), str):
        name = Path(saturation["flux_map"]).expanduser()
        if not name.is_absolute():
            saturation["flux_map"] = str((folder / name).resolve())
    return data


def _parts(path: str) -> list[str | int]:
    return [int(p) if p.isdigit() else p for p in path.split(".")]


def get_path(data: Any, path: str) -> Any:
    """The value at a dotted path (KeyError/IndexError/TypeError where there is none)."""
    node = data
    for part in _parts(path):
        node = node[part]
    return node


def set_path(data: dict, path: str, value: Any, where: str) -> None:
    """Set the value at a dotted path; missing tables are created, list indices must exist."""
    parts = _parts(path)
    node: Any = data
    for k, part in enumerate(parts):
        last = k == len(parts) - 1
        here = ".".join(map(str, parts[: k + 1]))
        if isinstance(node, list):
            if not isinstance(part, int) or not 0 <= part < len(node):
                raise ParameterError(
                    f"{where}: {path}: {here} is not an index of a list of {len(node)}"
                )
        elif isinstance(node, dict):
            if isinstance(part, int):
                part = str(part)
            if not last and part not in node:
                node[part] = {}
        else:
            raise ParameterError(f"{where}: {path}: {here} is inside a value, not a table")
        if last:
            node[part] = copy.deepcopy(value)
        else:
            node = node[part]


def _base_value(path: str, data: dict, scenario: Scenario, where: str) -> float:
    """The base's numeric value at ``path`` (for a relative draw)."""
    parts = path.split(".")
    if len(parts) == 3 and parts[0] == "plant" and parts[1] in ("machine", "bus"):
        params = scenario.plant_machine if parts[1] == "machine" else scenario.plant_bus
        value = getattr(params, parts[2], None)
    elif len(parts) == 2 and parts[0] in ("machine", "bus"):
        value = getattr(scenario.machine if parts[0] == "machine" else scenario.bus, parts[1], None)
    else:
        try:
            value = get_path(data, path)
        except (KeyError, IndexError, TypeError):
            value = None
    if not is_number(value):
        raise ParameterError(
            f"{where}: [random] {path}: a relative draw needs a number in the base, found {value!r}"
        )
    return float(value)


def point_label(params: dict) -> str:
    """A point's parameters as one line: ``path=value, ...``."""
    shown = []
    for key, value in params.items():
        text = f"{value:.6g}" if isinstance(value, float) else json.dumps(value)
        shown.append(f"{key}={text}")
    return ", ".join(shown)


def _draws(spec: SweepSpec) -> np.ndarray:
    """(samples, random axes) draws: uniform in [0, 1) for uniform/relative, N(0, 1)."""
    rng = np.random.default_rng(spec.seed)
    out = np.empty((spec.samples, len(spec.random)))
    for j, axis in enumerate(spec.random):  # one stream per axis, in file order
        sub = np.random.default_rng(rng.integers(0, 2**63))
        out[:, j] = (
            sub.standard_normal(spec.samples) if axis.kind == "normal" else sub.random(spec.samples)
        )
    return out


def build_point(
    index: int,
    base_data: dict,
    base_where: str,
    base_scenario: Scenario,
    edits: list[tuple[str, Any]],
    draws: list[tuple[Axis, float]],
    spec: SweepSpec,
    model: str | None = None,
    params: dict | None = None,
) -> Point:
    """Apply a point's edits to a deep copy of the base data and load it."""
    params = dict(params or {})
    data = copy.deepcopy(base_data)
    where = f"{spec.where} point #{index}"
    for path, value in edits:
        set_path(data, path, value, where)
    for axis, u in draws:
        if axis.kind == "relative":
            value = _base_value(axis.path, base_data, base_scenario, where) * (
                1.0 + axis.a * (2.0 * u - 1.0)
            )
        elif axis.kind == "uniform":
            value = axis.a + (axis.b - axis.a) * u
        else:
            value = axis.a + axis.b * u
        params[axis.path] = value
        set_path(data, axis.path, value, where)
    label = f"{where} ({point_label(params)})"
    extra: dict[str, Any] = {}
    fractions = _pop_fractions(data, label)
    if fractions:
        first = _load(data, label, model, spec.path.parent)
        for k, fraction in fractions.items():
            t_s = first.load.segments[k][0]
            edge = capability_kw(first, t_s)
            segment = data["load"][k]
            segment.pop("power_kw", None)
            segment["bus_power_kw"] = fraction * edge
            extra[f"capability_kw.{k}"] = edge
            params[f"load.{k}.bus_power_kw"] = fraction * edge
    scenario = _load(data, label, model, spec.path.parent)
    return Point(index, params, scenario, run_key(scenario), extra)


def _pop_fractions(data: dict, where: str) -> dict[int, float]:
    loads = data.get("load")
    out: dict[int, float] = {}
    if not isinstance(loads, list):
        return out
    for k, segment in enumerate(loads):
        if isinstance(segment, dict) and _FRACTION in segment:
            value = segment.pop(_FRACTION)
            if not (is_number(value) and value > 0):
                raise ParameterError(
                    f"{where}: load.{k}.{_FRACTION} = {value!r}: must be a positive number"
                )
            if segment.get("type") != "constant_power":
                raise ParameterError(
                    f'{where}: load.{k}.{_FRACTION}: needs type = "constant_power"'
                )
            out[k] = float(value)
    return out


def _load(data: dict, where: str, model: str | None, folder: Path) -> Scenario:
    try:
        scenario = _scenario_from(data, where, folder=folder)
        return scenario.with_options(model=model)
    except ParameterError as exc:
        msg = str(exc)
        raise ParameterError(msg if msg.startswith(where) else f"{where}: {msg}") from None


def expand(spec: SweepSpec, model: str | None = None) -> list[Point]:
    """Every point of the sweep (grid × draws, grid in file order, draws innermost),
    each loaded and validated; ParameterError naming the first point that fails."""
    other_kind = base_kind(spec.bases, spec.path)
    if other_kind is not None:
        return other_kind.expand(spec, model)
    draws = _draws(spec)
    points: list[Point] = []
    multi_base = len(spec.bases) > 1
    for base in spec.bases:
        base_data, base_where = _base_data(base, spec)
        base_edit = copy.deepcopy(base_data)
        for path, value in spec.fixed.items():
            set_path(base_edit, path, value, f"{spec.where} [set]")
        if "name" not in base_edit:
            base_edit["name"] = re.sub(r"[^A-Za-z0-9._-]", "_", Path(base_where).stem)
        plain = copy.deepcopy(base_edit)
        _pop_fractions(plain, f"{spec.where} [set]")
        base_scenario = _load(plain, f"{spec.where} base {base}", model, spec.path.parent)
        for combo in itertools.product(*(a.values for a in spec.grid)):
            grid_params = {"base": base} if multi_base else {}
            grid_params |= {a.path: v for a, v in zip(spec.grid, combo, strict=True)}
            edits = [(a.path, v) for a, v in zip(spec.grid, combo, strict=True)]
            for k in range(spec.samples):
                row_draws = [(a, float(draws[k, j])) for j, a in enumerate(spec.random)]
                params = grid_params | ({"sample": k} if spec.random else {})
                points.append(
                    build_point(
                        len(points), base_edit, base_where, base_scenario, edits, row_draws,
                        spec, model, params,
                    )
                )  # fmt: skip
    return points


def distinct(points: list[Point]) -> list[Point]:
    """The points with distinct keys (the first of each), in order."""
    seen: set[str] = set()
    out = []
    for p in points:
        if p.key not in seen:
            seen.add(p.key)
            out.append(p)
    return out


def describe(spec: SweepSpec) -> dict[str, Any]:
    """The spec as plain JSON (recorded in sweep.json)."""
    return {
        "file": str(spec.path),
        "name": spec.name,
        "description": spec.description,
        "bases": list(spec.bases),
        "grid": {a.path: list(a.values) for a in spec.grid},
        "random": {a.path: {"kind": a.kind, "a": a.a, "b": a.b} for a in spec.random},
        "set": spec.fixed,
        "seed": spec.seed,
        "samples": spec.samples,
        "keep_timeseries": spec.keep_timeseries,
        "keep_worst": spec.keep_worst,
        "worst_metric": spec.worst_metric,
        "report": spec.report,
        "toml": spec.raw,
    }
